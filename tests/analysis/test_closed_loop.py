"""The one closed-loop builder (``afm_shared.closed_loop``) against python-control's own interconnection."""

import control
import numpy as np
import pytest

from afm.analysis import stack_closed_loops
from afm.design import controller_from_doc


@pytest.mark.parametrize("name", ["c1", "c2"])
def test_the_closed_loops_are_python_controls_positive_feedback_on_every_model(grid, paper_design, name):
    # the product's convention is positive feedback, u = Cc xc + Dcy y: python-control's feedback(G, K, sign=+1)
    ctl = controller_from_doc(getattr(paper_design, name))
    stack = stack_closed_loops(grid, ctl)
    for i, model in enumerate(grid.models):
        plant = control.ss(model.A, model.B, model.C, np.zeros((1, 1)))
        ref = control.feedback(plant, ctl.feedback_ss(), sign=+1)
        mine, theirs = np.sort_complex(np.linalg.eigvals(stack.A[i])), np.sort_complex(ref.poles())
        assert mine == pytest.approx(theirs, rel=1e-6, abs=1e-3), (name, i)
