"""Rolling plots of the live loop: position and reference, Delta-f, control voltage.

The window (10 s at 1 kHz: 10,000 samples) is decimated by min/max to
1,500 points per chart (more than a pair per pixel column of the panel;
VISER-NOTES: beyond a few thousand points the browser redraws less often)
and pushed whole at every render tick; viser keeps only the newest unsent
data per chart, so a slow browser never builds a backlog.

The x axis is the time before the newest sample, on a fixed range
(-window, 0): the chart never has to rescale as the window slides (viser's
client keeps an auto x range relative to the previous data, which lags a
sliding window), and a zoom stays where the operator put it. Events are
stamped in loop time in the texts.
"""

from __future__ import annotations

import html

import numpy as np
import viser
import viser.uplot as up

from .. import display as d
from ..state import CONTACT_HZ, CTRL, DETECTION_HZ, LiveView
from ..tab import Tab

_CONTROLLER_BY_CODE = {0: "none", 1: "c1", 2: "c2", 3: "force"}
_EMPTY = np.zeros(2)


def _chart(
    gui: viser.GuiApi, title: str, y_label: str, series: list[up.Series], window_s: float
) -> viser.GuiUplotHandle:
    return gui.add_uplot(
        data=tuple(np.array([-window_s, 0.0]) if i == 0 else _EMPTY for i in range(len(series) + 1)),
        series=(up.Series(label="t (s)"), *series),
        title=title,
        scales={"x": up.Scale(time=False, range=(-window_s, 0.0)), "y": up.Scale(auto=True)},
        axes=(up.Axis(label="time before now (s)"), up.Axis(label=y_label, size=60)),
        legend=up.Legend(show=True, live=False),
        height=200,
    )


class LivePlots:
    def __init__(self, tab: Tab):
        self._tab = tab
        gui = tab.gui
        window_s = tab.model.window_s
        self._online = gui.add_html("")
        self.position = _chart(
            gui,
            "Position",
            "nm",
            [
                up.Series(label="z", stroke=d.BLUE, width=1.5),
                up.Series(label="z ref", stroke=d.GREY, width=1, dash=(6.0, 4.0)),
            ],
            window_s,
        )
        self.delta_f = _chart(
            gui,
            "Delta-f",
            "Hz",
            [
                up.Series(label="Delta-f", stroke=d.ORANGE, width=1.5),
                up.Series(label=f"detection {DETECTION_HZ:g} Hz", stroke=d.YELLOW, width=1, dash=(4.0, 4.0)),
                up.Series(label=f"contact {CONTACT_HZ:g} Hz", stroke=d.RED, width=1, dash=(4.0, 4.0)),
                up.Series(label="crash limit", stroke=d.PURPLE, width=1, dash=(2.0, 3.0)),
            ],
            window_s,
        )
        self.voltage = _chart(gui, "Control voltage", "V", [up.Series(label="U", stroke=d.PURPLE, width=1.5)], window_s)

    def refresh(self, view: LiveView) -> None:
        """Push the window (every tick)."""
        if view.t_s.size >= 2:
            t = view.t_s - view.t_s[-1]
            ones = np.ones_like(t)
            self.position.data = (t, view.z_nm, view.z_ref_nm)
            st = self._tab.model.state
            crash = st.limits.crash_delta_f_hz if st is not None else CONTACT_HZ
            self.delta_f.data = (t, view.delta_f_hz, DETECTION_HZ * ones, CONTACT_HZ * ones, crash * ones)
            self.voltage.data = (t, view.u_v)
        self._online.content = online_html(view, self._tab.model.state)


def online_html(view: LiveView, state) -> str:
    """Online controller of the newest sample and the protocol phase, as text and colour.

    The phase comes from the loop state, not the samples' phase codes: between
    protocols the codes index a list that the state has already replaced.
    """
    if view.latest is None:
        return ""
    ctl = _CONTROLLER_BY_CODE.get(int(view.latest[CTRL]), "none")
    text, colour = d.CONTROLLER_STYLE[ctl]
    phase = (state.phase if state is not None else None) or "-"
    return (
        f'<div style="font-size:0.9em">online {d.badge(text, colour)} &middot; phase <b>{html.escape(phase)}</b></div>'
    )


def add_live_plots(tab: Tab) -> LivePlots:
    return LivePlots(tab)
