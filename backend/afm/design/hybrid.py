"""The hybrid controller of paper Fig. 2 as objects: what a synthesis gives and what the simulator runs.

A :class:`~afm_shared.schemas.DesignDocument` is the record of a synthesis
(its spec, the actuator, every model's analysis, the search history): what
the store keeps and the wire uploads. :class:`HybridController` is the same
design as the product's objects, the ones a notebook changes by hand:
controllers 1 and 2 (:class:`~afm.model.Controller`), the compensators that
drive each while it is offline (Section V), the force PID and the
H-infinity baseline. ``run_design`` returns one; ``from_document`` reads
one from a document; ``Simulator(hybrid)`` runs it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from afm.design.document import compensators_from_doc, controller_from_doc
from afm.model.controller import Controller
from afm.synthesis.compensator import Compensator
from afm_shared.schemas import DesignDocument

if TYPE_CHECKING:  # the PID's module brings the step analysis (scipy): imported where a PID is made
    from afm.synthesis.pid import ForcePID

#: the switched controllers, by the name the plans, the selector and the document use (the simulator's online
#: index is the position here)
SWITCHED = ("c1", "c2")
_MATRICES = ("Ac", "Bcy", "Bcr", "Cc", "Dcy", "Dcr", "Bcu")


@dataclass(frozen=True)
class HybridController:
    """Controllers 1 and 2, their bumpless-switch compensators, the force PID, the H-infinity baseline.

    Parameters
    ----------
    c1, c2 : Controller
        Controller 1 (slow, far from the sample) and controller 2 (fast,
        inside the force region), paper Sections IV and VI.
    compensators : mapping of str to Compensator
        By the controller each drives while it is offline (``"c2"``: Cp1,
        ``"c1"``: Cp2), paper Section V.
    force_pid : ForcePID
        The force controller's PID at the spec's slope (retuned on the
        measured curve when a landing has one).
    hinf : Controller or None
        The H-infinity baseline, for comparison (``None``: disabled in the spec).
    document : DesignDocument
        The synthesis these objects come from: its spec, actuator limits and
        analysis, which a simulation also reads (limits, the crash guard).

    Examples
    --------
    A design read from the shipped document, controller 2 at half gain, run
    by the simulator in place of the designed one:

    >>> from dataclasses import replace
    >>> from afm.design import load_design
    >>> hybrid = HybridController.from_document(load_design())
    >>> soft = replace(hybrid.c2, Cc=0.5 * hybrid.c2.Cc, Dcy=0.5 * hybrid.c2.Dcy, Dcr=0.5 * hybrid.c2.Dcr)
    >>> mine = replace(hybrid, c2=soft)
    >>> mine.changed_by_hand(), hybrid.to_document() is hybrid.document
    (['c2'], True)
    """

    c1: Controller
    c2: Controller
    compensators: Mapping[str, Compensator]
    force_pid: ForcePID
    hinf: Controller | None
    document: DesignDocument

    def __post_init__(self) -> None:
        if set(self.compensators) != set(SWITCHED):
            raise ValueError(
                f"compensators must be given for the controllers they drive, {' and '.join(SWITCHED)}; "
                f"got {sorted(self.compensators)}"
            )

    @classmethod
    def from_document(cls, doc: DesignDocument) -> HybridController:
        """The objects of a design document (``load_design()``, a stored design)."""
        from afm.synthesis.pid import ForcePID

        return cls(
            c1=controller_from_doc(doc.c1),
            c2=controller_from_doc(doc.c2),
            compensators=compensators_from_doc(doc),
            force_pid=ForcePID(**doc.force_pid.model_dump()),
            hinf=controller_from_doc(doc.hinf) if doc.hinf is not None else None,
            document=doc,
        )

    @property
    def controllers(self) -> dict[str, Controller]:
        """The switched controllers by name: ``{"c1": c1, "c2": c2}``."""
        return {"c1": self.c1, "c2": self.c2}

    def changed_by_hand(self) -> list[str]:
        """The names of the switched controllers and compensators that differ from the document's."""
        doc = self.document
        comps = compensators_from_doc(doc)
        changed = [c for c in SWITCHED if not _same_controller(getattr(self, c), controller_from_doc(getattr(doc, c)))]
        return changed + [f"compensator of {c}" for c in SWITCHED if self.compensators[c] != comps[c]]

    def to_document(self) -> DesignDocument:
        """The design document of the synthesis: what ``save_design`` writes and ``afm serve`` loads.

        Raises
        ------
        ValueError
            A controller or compensator was changed by hand: the document
            records a synthesis and its analysis on every model, which a
            changed controller does not have (analyse it with
            :func:`afm.analyse`, simulate it with ``Simulator(hybrid)``).
        """
        changed = self.changed_by_hand()
        if changed:
            raise ValueError(
                f"{', '.join(changed)} changed by hand: a design document records a synthesis and its analysis; "
                "analyse the changed controller with afm.analyse, simulate it with Simulator(hybrid)"
            )
        return self.document


def _same_controller(a: Controller, b: Controller) -> bool:
    def same(x: np.ndarray | None, y: np.ndarray | None) -> bool:
        return (x is None and y is None) or (x is not None and y is not None and np.array_equal(x, y))

    return all(same(getattr(a, m), getattr(b, m)) for m in _MATRICES)
