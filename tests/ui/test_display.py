"""What the operator reads: units, labels, error sentences, status lines."""

from __future__ import annotations

import html

import pytest

from afm_shared.schemas import HealthResponse, SwitchInfo
from afm_ui import display as d
from afm_ui.display import length, region_label
from afm_ui.panels.controls import landing_step, switch_html
from afm_ui.panels.probe_scene import probe_label, sample_text, tip_height
from afm_ui.panels.status import instrument_html, lease_html, link_html, loop_html, tip_html
from afm_ui.state import Connection, tip_view
from afm_ui.tab import tab_name

from .test_state import loop_state


def test_lengths_are_nm_below_a_micrometre_and_um_above():
    assert d.length(512.3e-9) == "512.3 nm"
    assert d.length(1.2e-6) == "1.200 um"
    assert d.length(None) == "-"
    assert d.nm(1e-9) == pytest.approx(1.0)


def test_voltage_jumps_are_millivolts():
    assert d.voltage_jump(0.00266) == "2.66 mV"
    assert d.hz(-0.4) == "-0.400 Hz" and d.volts(26.67) == "26.67 V"


def test_the_selector_speaks_the_papers_words():
    assert tuple(d.SELECTOR_LABELS.values()) == ("Controller 2", "Force control")
    assert d.SELECTOR_POSITIONS["Force control"] == "force"


def test_every_loop_mode_and_controller_has_a_label_and_colour():
    modes = ("retracted", "approaching", "landing", "in_contact_region", "force_control", "sweeping", "retracting")
    for mode in (*modes, "fault", "offline"):
        text, colour = d.MODE_STYLE[mode]
        assert text and colour.startswith("#")
    assert d.controller_label("c2") == "Controller 2" and d.mode_label("nonsense") == "nonsense"


@pytest.mark.parametrize(
    ("status", "body", "expected"),
    [
        (409, {"detail": "control is held by 'x' until 12:00 (20 s left)"}, "Refused: control is held by 'x'"),
        (401, {"detail": "invalid operator token"}, "refused this UI's operator token (invalid operator token)"),
        (404, {"detail": "no sweep with id 'q'"}, "Not found: no sweep with id 'q'."),
        (503, {"detail": "the sim target is offline"}, "The instrument is not available"),
        (500, "Internal Server Error", "The backend failed (HTTP 500): Internal Server Error."),
        (
            422,
            {
                "detail": [
                    {"loc": ["body", "delta_f_hz"], "msg": "setpoint -3 Hz is outside the safe range", "type": "v"}
                ],
                "message": "body.delta_f_hz: ...",
            },
            "Invalid value: Delta-f setpoint: setpoint -3 Hz is outside the safe range.",
        ),
        (
            422,
            {
                "detail": [
                    {"loc": ["body", "spec", "c1", "specs", "overshoot_max_pct"], "msg": "too small", "type": "v"}
                ]
            },
            "Invalid value: spec.c1.specs.overshoot_max_pct: too small.",
        ),
    ],
)
def test_backend_refusals_become_operator_sentences(status, body, expected):
    assert expected in d.describe_failure(status, body)


def test_badges_escape_their_text():
    assert "&lt;b&gt;" in d.badge("<b>", "#000")


def test_tab_names_are_valid_client_names_and_unique_per_ui():
    name = tab_name("lab pc/3", 8080, 12)
    assert name == "ui-lab-pc-3:8080-tab-12"
    assert len(tab_name("h" * 200, 8080, 1)) <= 64
    assert tab_name("h", 8080, 1) != tab_name("h", 8081, 1)


def _health(**kw) -> HealthResponse:
    base = dict(status="ok", version="0", target_kind="sim", target_online=True, loop_mode="retracted",
                loop_rate_hz=50_000.0, deadline_misses=0, worst_lateness_s=0.0, uptime_s=1.0)  # fmt: skip
    return HealthResponse(**{**base, **kw})


def test_the_status_says_whether_the_loop_runs_on_the_simulator_and_at_what_pace_or_on_a_target():
    assert instrument_html(None) == ""  # until the backend said
    own = instrument_html(_health())
    assert 'data-kind="sim"' in own and "Simulated AFM (in the service&#x27;s process), real time" in own
    assert d.ORANGE not in own
    fast = instrument_html(_health(loop_process=True, target_address="127.0.0.1:40001", sim_speed=4.0))
    assert "Simulated AFM (in a process of its own), 4x real time &middot; 50 kHz loop" in fast
    assert d.ORANGE in fast  # its seconds are not the wall clock's
    board = instrument_html(_health(target_kind="tcp", target_address="[fd00::5]:5020", loop_rate_hz=20_000.0))
    assert 'data-kind="tcp"' in board and "Instrument at [fd00::5]:5020 &middot; 20 kHz loop" in board
    assert "Simulated" not in board


def test_status_lines_say_who_holds_control_and_whether_the_backend_is_there():
    assert 'data-up="1"' in link_html(True, Connection(connected=True), "http://b")
    lost = link_html(False, Connection(message="the backend refuses connections", attempts=3, retry_in_s=1.0), "x")
    assert 'data-up="0"' in lost and "Reconnecting by itself (attempt 3" in lost
    assert "You hold control" in lease_html("me", "me", True)
    assert "control is held by other" in lease_html("other", "me", True)
    assert "log in with the operator token" in lease_html(None, "me", False)
    html = loop_html(loop_state(mode="force_control", online_controller="force", phase="force"))
    assert 'data-mode="force_control"' in html and "Force control" in html and 'data-controller="force"' in html


def test_landing_progress_goes_through_three_steps():
    def step(**changes):
        st = loop_state(**changes)
        return landing_step(st, tip_view(st))

    assert step() is None
    approach = step(mode="approaching")
    assert approach[0] < 50 and approach[2] and approach[3].startswith("1/3")
    char = step(mode="landing", contact_detected=True, detection_z_m=9.45e-7)
    assert "force detected at z = 945.0 nm" in char[3]
    done = step(
        mode="in_contact_region", contact_detected=True, detection_z_m=9.45e-7, threshold_z_m=9.75e-7, z_m=8.45e-7
    )
    assert done[0] == 100 and not done[2] and "contact threshold at z = 975.0 nm" in done[3]
    assert "free space, 130.0 nm before the contact point" in done[3]
    fault = step(mode="fault", last_fault="crash <limit>")
    assert "crash &lt;limit&gt;" in fault[3]


#: the situations of issue 11 where the texts contradicted each other: (state changes, region, phrase)
SITUATIONS = {
    "idle": (dict(), "free", "sample not felt yet"),
    "landing, after the detection": (
        dict(mode="landing", z_m=9.55e-7, delta_f_hz=-0.15, contact_detected=True, detection_z_m=8.55e-7),
        "attractive", "100.0 nm past the detection point"),
    "landed": (
        dict(mode="in_contact_region", z_m=7.55e-7, contact_detected=True, detection_z_m=8.55e-7,
             threshold_z_m=9.75e-7), "free", "220.0 nm before the contact point"),
    "after a sweep": (
        dict(mode="in_contact_region", z_m=8.4e-7, delta_f_hz=-0.01, contact_detected=True, detection_z_m=8.55e-7,
             threshold_z_m=9.75e-7), "free", "135.0 nm before the contact point"),
    "force control": (
        dict(mode="force_control", z_m=9.5e-7, delta_f_hz=-0.2, contact_detected=True, detection_z_m=8.55e-7,
             threshold_z_m=9.75e-7), "attractive", "25.0 nm before the contact point"),
    "after a retract": (
        dict(mode="retracted", z_m=0.0, detection_z_m=8.55e-7, threshold_z_m=9.75e-7), "free",
        "975.0 nm before the contact point"),
    "after a fault": (
        dict(mode="fault", z_m=2e-8, delta_f_hz=-0.02, last_fault="crash limit", detection_z_m=8.55e-7,
             threshold_z_m=9.75e-7), "free", "955.0 nm before the contact point"),
}  # fmt: skip


@pytest.mark.parametrize("situation", list(SITUATIONS))
def test_the_status_line_the_readouts_and_the_scene_say_the_same_about_the_tip(situation):
    changes, region, phrase = SITUATIONS[situation]
    st = loop_state(**changes)
    tip = tip_view(st)
    status = loop_html(st) + tip_html(tip)
    label = probe_label(st.z_m, tip)  # the scene's probe label
    assert tip.region == region and phrase in tip.where()
    assert f'data-testid="tip" data-region="{region}"' in status and html.escape(tip.where()) in status
    assert phrase in label and region_label(region) in label
    assert f'data-mode="{st.mode}"' in status
    # the sample is drawn where the texts say it was felt
    if tip.felt:
        assert length(tip.surface_m) in sample_text(tip)
        assert tip_height(tip.surface_m, st.z_m) == pytest.approx(max(tip.to_surface_m / 1e-6, -0.05))
    else:
        assert "not felt yet" in sample_text(tip) and "not felt yet" in status


def test_the_switch_line_shows_the_voltage_jump():
    html = switch_html(SwitchInfo(time_s=7.98, from_controller="c2", to_controller="force", jump_v=5.6e-5))
    assert "Controller 2 &rarr; Force control" in html and "0.06 mV" in html and 'data-jump-v="5.6e-05"' in html
    assert switch_html(None) == ""
