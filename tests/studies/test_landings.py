"""The landings study (``python -m afm.studies.landings``): where each landing detected the force, how close it came."""

from __future__ import annotations

import pytest

from afm.plans.plan import load_plan, with_exit_hold
from afm.studies.landings import main

pytestmark = pytest.mark.slow


def test_the_study_says_where_each_landing_detected_and_how_close_it_came(capsys):
    out = main(["--n", "4", "--seed", "0"])
    assert '"margin"' in capsys.readouterr().out  # printed, as the docs quote it
    d, m = out["detection"], out["margin"]
    assert out["final_states"] == {"landed": 4} and d["detected"] == 4
    # detected on the attractive tail, closer than where its noise used to trigger (367 nm at the worst)
    assert 40e-9 < d["min_m"] <= d["median_m"] <= d["p99_m"] <= d["max_m"] < 200e-9, d
    assert m["touched"] == 0 and 0 < m["min_m"] <= m["p1_m"] <= m["median_m"] < 15e-9, m
    assert m["touch_gap_m"] == pytest.approx(20.165e-9)


def test_a_detection_hold_changes_the_detection_exits_only():
    plan = load_plan("protocol-iii")
    changed = with_exit_hold(plan, 0.123, lambda ph, e: e.event == "contact_detected")
    pairs = [
        (a, b) for p, q in zip(plan.phases, changed.phases, strict=True) for a, b in zip(p.exits, q.exits, strict=True)
    ]
    detection = [(a, b) for a, b in pairs if a.event == "contact_detected"]
    assert detection and all(b.when.hold_s == 0.123 != a.when.hold_s for a, b in detection)
    assert all(a == b for a, b in pairs if a.event != "contact_detected")
    assert plan == load_plan("protocol-iii")  # the plan itself is left as it was


@pytest.mark.parametrize("bad", ["-1", "nan", "inf"])
def test_a_detection_hold_that_is_not_a_duration_is_refused(bad, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--n", "1", "--detection-hold-s", bad])
    assert exc.value.code == 2 and "--detection-hold-s" in capsys.readouterr().err
