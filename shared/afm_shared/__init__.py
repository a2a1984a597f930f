"""Code shared by the AFM backend (``afm``) and the browser UI (``afm_ui``).

Only schemas (pydantic models), units, protocol constants and the rule for
the data folder (:mod:`afm_shared.paths`) live here: both sides import it,
neither side's implementation does.
"""

__version__ = "0.1.0"
