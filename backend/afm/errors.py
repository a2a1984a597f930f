"""Domain errors. Each carries a message an operator or engineer can act on.

The CLI turns any of them into one line on stderr and exit status 2; the
service turns them into a 4xx response. None of them is ever a traceback.
"""


class AFMError(Exception):
    """Base class of every error the product reports to a user."""


class ModelFileError(AFMError):
    """An actuator model file that cannot be read or is inconsistent."""


class SpecError(AFMError):
    """A design spec that cannot be synthesised as given."""


class DesignFileError(AFMError):
    """A design document of the wrong shape or format."""


class SynthesisError(AFMError):
    """The synthesis could not produce a controller (not: specs unmet)."""


class RunIncomplete(AFMError):
    """A simulated run went through but did not reach its goal (no landing, an interrupted sweep): not a bad input."""
