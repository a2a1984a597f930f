"""The 3D view: the tuning-fork probe and its tip above the sample.

Schematic, not to scale: one scene unit is one micrometre of fine-stage
travel. The probe hangs from a frame whose height follows the live
position; the tip's colour is the force region read from Delta-f (free
space, attractive, contact, crash limit). The instrument cannot know the
sample's height before it has felt it, so the sample is drawn at the end
of the fine travel until the force is detected, then at the contact point
(or the detection point until contact is reached), with the attractive
region as a translucent layer above it. Position, region and sample all
come from the loop state's :class:`afm_ui.state.TipView`, like the status
line: the scene and the texts never disagree.

Each tab has its own scene, built only when its operator asks for it
(:class:`SceneToggle`, off as a tab opens) and taken down when the view is
hidden again. Without a GPU the browser draws WebGL in software, and a
scene that is merely hidden by CSS still costs its shader compilation and
a burst of renders at every change of the probe: measured with headless
Chromium on the 2-core machine, one CPU-bound process beside it, six
fresh tabs whose hidden scene held the probe took 5-40 s (four of them
over 20 s) to log in; without scene content 1-3 s (``bench/bench_ui.py``
measures fresh tabs, and clicks with the view hidden and shown).
"""

from __future__ import annotations

import numpy as np
import viser

from .. import display as d
from ..state import LoopModel, TipView
from ..tab import Tab

UNIT_M = 1e-6  # one scene unit per micrometre
SAMPLE_SIZE = 3.0
TIP_HEIGHT = 0.35


def _cone(radius: float, height: float, n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A cone with its apex at the origin, pointing down (-z)."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rim = np.column_stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n, height)])
    vertices = np.vstack([[0.0, 0.0, 0.0], rim, [0.0, 0.0, height]]).astype(np.float32)
    apex, top = 0, n + 1
    faces = []
    for i in range(n):
        a, b = 1 + i, 1 + (i + 1) % n
        faces.append((apex, b, a))  # side, facing outward
        faces.append((top, a, b))  # base
    return vertices, np.array(faces, dtype=np.uint32)


#: mesh options: no shadows. The browser renders the scene only when it changes, and in
#: software (no GPU on the lab PCs) a shadow pass doubles each render's cost.
_FLAT = {"cast_shadow": False, "receive_shadow": False}


class ProbeScene:
    """One tab's 3D view, changed only when something visibly moved.

    Each change of the scene makes the browser render continuously for a
    moment (viser's settle window, 250 ms), in software on machines without
    a GPU, at the expense of the plots. So the probe moves only by more than
    ``deadband`` scene units (10 nm, twice the encoder's step), at most
    ``max_hz`` times a second, and its label changes only with it: a probe
    held still costs the browser nothing.

    Parameters
    ----------
    scene : viser.SceneApi
        The tab's scene (``client.scene``): other tabs never receive it.
    """

    def __init__(self, scene: viser.SceneApi, max_hz: float = 10.0, deadband: float = 0.01):
        self._min_period, self._deadband = 1.0 / max_hz, deadband
        self._last_t = -1e9
        self._height: float | None = None
        self._shown_z = 0.0
        self._sample = scene.add_box(
            "/sample",
            color=(150, 135, 120),
            dimensions=(SAMPLE_SIZE, SAMPLE_SIZE, 0.12),
            position=(0, 0, -0.06),
            **_FLAT,
        )
        self._region = scene.add_box(
            "/sample/force_region",
            color=d.REGION_STYLE["attractive"][2],
            dimensions=(SAMPLE_SIZE * 0.98, SAMPLE_SIZE * 0.98, 0.05),
            opacity=0.25,
            position=(0, 0, 0.085),
            visible=False,
            **_FLAT,
        )
        self._sample_label = scene.add_label("/sample/label", "", position=(-SAMPLE_SIZE / 2, -SAMPLE_SIZE / 2, 0.1))
        self._probe = scene.add_frame("/probe", show_axes=False, position=(0, 0, 1.5))
        # tuning fork: two quartz prongs on a base, the tip glued under the front prong
        fork = [
            scene.add_box(
                "/probe/base", color=(70, 70, 80), dimensions=(0.9, 0.35, 0.35), position=(0.2, 0, 1.75), **_FLAT
            )
        ]
        for name, x in (("front", 0.0), ("back", 0.4)):
            fork.append(
                scene.add_box(
                    f"/probe/prong_{name}",
                    color=(215, 220, 230),
                    dimensions=(0.16, 0.3, 1.35),
                    position=(x, 0, 1.0),
                    **_FLAT,
                )
            )
        # the front prong ends at z = 0.325: the tip spans 0 (its apex, the frame's origin) to TIP_HEIGHT
        vertices, faces = _cone(0.08, TIP_HEIGHT)
        self._tip = scene.add_mesh_simple(
            "/probe/tip", vertices, faces, color=d.REGION_STYLE["free"][2], flat_shading=True, side="double", **_FLAT
        )
        self._label = scene.add_label("/probe/label", "", position=(0.35, 0.0, 0.2))
        self._nodes = [self._sample, self._region, self._sample_label, self._probe, *fork, self._tip, self._label]

    def remove(self) -> None:
        """Take the scene out of the tab, children first."""
        for handle in reversed(self._nodes):
            handle.remove()

    def refresh(self, model: LoopModel, now: float) -> None:
        """Move and colour the probe (``now``: monotonic seconds); cheap when nothing changed."""
        tip = model.tip()
        if tip is None or now - self._last_t < self._min_period:
            return
        self._last_t = now
        z, region = tip.z_m, tip.region
        height = tip_height(tip.surface_m, z)
        if self._height is None or abs(height - self._height) >= self._deadband:
            self._height, self._shown_z = height, z
            self._probe.position = (0.0, 0.0, height)
        # viser sends a property only when its value changed: these cost nothing while nothing moves
        self._tip.color = d.REGION_STYLE[region][2]
        self._label.text = probe_label(self._shown_z, tip)
        if tip.detection_z_m is not None and tip.contact_z_m is not None:
            band = max(tip.contact_z_m - tip.detection_z_m, 0.0) / UNIT_M
            self._region.visible = True
            self._region.dimensions = (SAMPLE_SIZE * 0.98, SAMPLE_SIZE * 0.98, max(band, 0.005))
            self._region.position = (0.0, 0.0, 0.06 + band / 2)
        else:
            self._region.visible = False
        self._sample_label.text = sample_text(tip)


def probe_label(z_m: float, tip: TipView) -> str:
    """The probe's label in the scene: the position it is drawn at, and the status line's phrase for the tip."""
    return f"z {d.length(z_m)} | {tip.where()}"


def sample_text(tip: TipView) -> str:
    """The sample's label: where it was felt, or that it was not (the same :class:`TipView` as the status)."""
    if not tip.felt:
        return "sample: not felt yet (beyond the fine travel)"
    what = "contact threshold" if tip.contact_z_m is not None else "force detected"
    return f"sample: {what} at z = {d.length(tip.surface_m)}"


def tip_height(surface_m: float, z_m: float) -> float:
    """Height of the tip's apex above the drawn sample, scene units; a little below 0 shows pressing in."""
    return max((surface_m - z_m) / UNIT_M, -0.05)


#: hides viser's 3D canvas (three.js marks its canvas with ``data-engine``; the charts' canvases stay);
#: ``!important`` because react-three-fiber styles the canvas inline
HIDE_SCENE_CSS = "<style>canvas[data-engine]{display:none !important}</style>"


def configure_scene(server: viser.ViserServer) -> None:
    """What every tab's view shares: z up, and the camera a tab opens with (looking at the probe)."""
    server.scene.set_up_direction("+z")
    server.initial_camera.position = (3.2, -3.6, 1.8)
    server.initial_camera.look_at = (0.0, 0.0, 0.7)


class SceneToggle:
    """A tab's "Show 3D view" switch: the tab has a scene only while it is on (off at first).

    The switch only records the wish (viser calls it on a thread of its
    own); :meth:`refresh`, on the UI's render loop, builds or removes the
    tab's :class:`ProbeScene` to match and moves the probe, so the scene is
    touched from one thread. The page's CSS that hides the empty canvas is
    the tab's own (an HTML element carrying a style).
    """

    def __init__(self, tab: Tab):
        self._client_scene = tab.client.scene
        gui = tab.gui
        self._style = gui.add_html(HIDE_SCENE_CSS)
        self.checkbox = gui.add_checkbox(
            "Show 3D view",
            initial_value=False,
            hint="the probe above the sample; without a GPU the browser draws it in software, which slows the page",
        )
        self.checkbox.on_update(lambda _: self._apply())
        self.scene: ProbeScene | None = None

    @property
    def shown(self) -> bool:
        return bool(self.checkbox.value)

    def _apply(self) -> None:
        self._style.content = "" if self.checkbox.value else HIDE_SCENE_CSS

    def refresh(self, model: LoopModel, now: float) -> None:
        """Build or take down the tab's scene to match the switch, and move the probe if shown."""
        if self.shown and self.scene is None:
            self.scene = ProbeScene(self._client_scene)
        elif not self.shown and self.scene is not None:
            self.scene.remove()
            self.scene = None
        if self.scene is not None:
            self.scene.refresh(model, now)


def add_scene_toggle(tab: Tab) -> SceneToggle:
    return SceneToggle(tab)
