"""Robustness studies of a design: many models, linear analysis and full nonlinear runs.

A study draws its models up front from the seed (the continuous box, its
corners, and a box widened beyond the identified ranges), cuts them into
chunks and maps a pure function over the chunks. The map is local (one
process) or a Dask cluster (a local one by default, or an existing
scheduler): the chunks are the same and the result is the same, bit for
bit, whoever computes them.

For each model of a set it records:

* linear analysis of c1, c2 and the H-infinity baseline (stability, each
  spec, margins, stability as implemented with the true delay);
* with ``hybrid``: Protocol I (hybrid, position-triggered switches) and
  the Protocol II landing, with every nonlinear effect of the simulator
  on and the model's dynamics, gain (its own hysteresis around it) and
  delay, and its own noise: model ``j`` of a set gets the seed
  :func:`afm.plans.runs.run_seed` (study seed, set offset + ``j``),
  whatever the chunking. Each run reports the margin to the sample
  (``min_true_gap_m``, ``touch_gap_m``, ``margin_m``, ``touched``), the
  detection time and where the stage ended; each set the spread
  (min/median/max) of detection time, min true gap, margin and switch jump.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from afm.design.build import analyse
from afm.design.document import controller_from_doc, parse_design
from afm.model.grid import box_corners, sample_box
from afm.model.plant import ModelSet, actuator_model
from afm.plans.summary import spread
from afm_shared.schemas import DesignDocument

STUDY_FORMAT = "afm-robustness/1"
CHUNK = 50


@dataclass(frozen=True)
class ModelPoint:
    """A model of a study by its parameters (cheap to send to a worker)."""

    fundamental_hz: float
    static_gain_m_per_v: float
    delay_s: float


def study_sets(doc: DesignDocument, n: int, seed: int, widen: float) -> dict[str, list[ModelPoint]]:
    """The model sets of a study: random in the box, its corners, random beyond it."""
    params = doc.actuator

    def points(ms: ModelSet) -> list[ModelPoint]:
        return [ModelPoint(m.fundamental_hz, m.static_gain_m_per_v, m.delay_s) for m in ms]

    sets = {
        "box": points(sample_box(params, n, seed)),
        "corners": points(box_corners(params, 0.0, widen_fundamental=True)),
    }
    if widen > 0:
        sets[f"beyond_{round(widen * 100)}pct"] = points(sample_box(params, n, seed + 1, widen))
    return sets


def _analyse_chunk(doc_json: str, points: Sequence[ModelPoint], hybrid: bool, seed: int, first: int = 0) -> list[dict]:
    """Everything measured on one chunk of models (runs in a worker; pure).

    Model ``k`` of the chunk runs with the noise seed ``run_seed(seed, first + k)``.
    """
    doc = parse_design(json.loads(doc_json), "study design")
    params = doc.actuator
    ms = ModelSet.of([actuator_model(params, p.fundamental_hz, p.static_gain_m_per_v, p.delay_s) for p in points])
    impl = doc.spec.implementation
    dt = 1.0 / impl.sample_rate_hz if impl.check_true_delay else None
    out: list[dict] = [
        {"fundamental_hz": p.fundamental_hz, "static_gain_m_per_v": p.static_gain_m_per_v, "delay_s": p.delay_s}
        for p in points
    ]
    ctls = {"c1": (doc.c1, doc.spec.c1.specs), "c2": (doc.c2, doc.spec.c2.specs)}
    if doc.hinf is not None:
        ctls["hinf"] = (doc.hinf, doc.spec.c2.specs)
    for name, (cdoc, spec) in ctls.items():
        an, chk, (gm, pm, _) = analyse(ms, controller_from_doc(cdoc), spec, doc.spec.analysis_steps, dt)
        for i, row in enumerate(out):
            st = bool(an.stable[i])
            row[name] = {
                "stable": st,
                "implemented_stable": None if chk.implemented_radius is None else bool(chk.implemented_radius[i] < 1),
                "passes": bool(chk.passes[i]),
                "overshoot_ok": st and bool(an.overshoot_pct[i] <= spec.overshoot_max_pct),
                "settling_ok": st and bool(an.settling_time_s[i] <= spec.settling_time_max_s),
                "voltage_ok": st and bool(an.peak_u_v[i] <= spec.u_max_v),
                "overshoot_pct": _num(an.overshoot_pct[i]) if st else None,
                "settling_time_s": _num(an.settling_time_s[i]) if st else None,
                "gain_margin_db": _num(gm[i]) if st else None,
                "phase_margin_deg": _num(pm[i]) if st else None,
            }
    if hybrid:
        from afm.plans import load_plan
        from afm.plans.runs import run_plan, run_seed
        from afm.simulation.config import load_sim_config

        base = load_sim_config()
        protocols = {"protocol_i": load_plan("protocol-i"), "landing": load_plan("protocol-ii")}
        for i, m in enumerate(ms):
            cfg = base.model_copy(update={"seed": run_seed(seed, first + i)})
            for key, proto in protocols.items():
                _res, s = run_plan(doc, proto, m, cfg, decimation=50)
                phases = {p["phase"]: p for p in s["phases"]}
                out[i][key] = {
                    "final_state": s["final_state"],
                    "max_switch_jump_v": s["max_switch_jump_v"],
                    "crash_limit_crossed": s["crash_limit_crossed"],
                    "min_delta_f_hz": s["min_delta_f_hz"],
                    "min_gap_m": s["min_gap_m"],
                    "min_true_gap_m": s["min_true_gap_m"],
                    "touch_gap_m": s["touch_gap_m"],
                    "margin_m": s["margin_m"],
                    "touched": s["touched"],
                    "detection_time_s": s["detection_time_s"],
                    "retracted": s["retracted"],
                    "end_z_true_m": s["end_state"]["z_true_m"],
                    "remanence_m": s["end_state"]["remanence_m"],
                    "seed": cfg.seed,
                    "c2_overshoot_pct": phases.get("c2_sine", {}).get("overshoot_pct"),
                    "c2_settling_time_s": phases.get("c2_sine", {}).get("settling_time_s"),
                    "landed": key == "landing" and s["landing_time_s"] is not None,
                }
    return out


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


Mapper = Callable[[Callable, list], list]


def local_map(fn: Callable, items: list) -> list:
    return [fn(*it) for it in items]


def dask_map(client) -> Mapper:
    """A mapper over a ``distributed.Client``: one task per chunk, results in order."""

    def run(fn: Callable, items: list) -> list:
        futures = client.map(fn, *zip(*items, strict=True), pure=True)
        return client.gather(futures)

    return run


def run_study(
    doc: DesignDocument,
    n: int,
    seed: int,
    *,
    widen: float = 0.2,
    hybrid: bool = True,
    mapper: Mapper = local_map,
    chunk: int = CHUNK,
    progress: Callable[[float, str], None] | None = None,
) -> dict:
    """The whole study (``afm-robustness/1``): per-model results and summaries per set.

    Parameters
    ----------
    doc : DesignDocument
    n : int
        Random models drawn in the box (and as many beyond it).
    seed : int
        Draw of the models and of the simulations' noise: same seed, same result.
    widen : float
        The beyond-the-box set widens every range by this fraction on both sides.
    hybrid : bool
        Also run Protocol I and the landing with every nonlinear effect on.
    mapper : callable
        :func:`local_map` or :func:`dask_map`: how chunks are computed.
    chunk : int
        Models per task (the unit of distribution; it does not change the result).
    """
    sets = study_sets(doc, n, seed, widen)
    doc_json = doc.model_dump_json()
    items, owners = [], []
    for name, pts in sets.items():
        for k in range(0, len(pts), chunk):
            # the noise seed of a model depends on the set and its place in it, not on the chunking
            items.append((doc_json, pts[k : k + chunk], hybrid, seed, _set_offset(name) + k))
            owners.append(name)
    if progress:
        progress(0.0, f"{sum(len(p) for p in sets.values())} models in {len(items)} chunks")
    results = mapper(_analyse_chunk, items)
    per_set: dict[str, list[dict]] = {name: [] for name in sets}
    for name, rows in zip(owners, results, strict=True):
        per_set[name].extend(rows)
    return {
        "format": STUDY_FORMAT, "design": doc.name, "n": n, "seed": seed, "widen": widen, "hybrid": hybrid,
        "summary": {name: summarize_set(rows) for name, rows in per_set.items()},
        "models": per_set,
    }  # fmt: skip


def _set_offset(name: str) -> int:
    return {"box": 0, "corners": 100_000_000}.get(name, 200_000_000)


def summarize_set(rows: list[dict]) -> dict:
    """Fractions meeting each criterion and the worst values, per controller and per run."""
    out: dict[str, dict] = {}
    n = len(rows)
    for name in ("c1", "c2", "hinf"):
        if name not in rows[0]:
            continue
        r = [x[name] for x in rows]

        def frac(key: str, r=r) -> float:
            return sum(bool(x[key]) for x in r) / n

        def worst(key: str, fn, r=r):
            vals = [x[key] for x in r if x[key] is not None]
            return fn(vals) if vals else None

        out[name] = {
            "fraction_stable": frac("stable"),
            "fraction_implemented_stable": None if r[0]["implemented_stable"] is None else frac("implemented_stable"),
            "fraction_pass": frac("passes"),
            "fraction_overshoot_ok": frac("overshoot_ok"),
            "fraction_settling_ok": frac("settling_ok"),
            "fraction_voltage_ok": frac("voltage_ok"),
            "worst_overshoot_pct": worst("overshoot_pct", max),
            "worst_settling_time_s": worst("settling_time_s", max),
            "min_gain_margin_db": worst("gain_margin_db", min),
            "min_phase_margin_deg": worst("phase_margin_deg", min),
        }
    for key in ("protocol_i", "landing"):
        if key not in rows[0]:
            continue
        r = [x[key] for x in rows]
        out[key] = {
            "fraction_done": sum(x["final_state"] == "done" for x in r) / n,
            "fraction_crash_limit_crossed": sum(x["crash_limit_crossed"] for x in r) / n,
            "max_switch_jump_v": max(x["max_switch_jump_v"] for x in r),
            "min_delta_f_hz": min(x["min_delta_f_hz"] for x in r),
            "min_gap_m": min(x["min_gap_m"] for x in r if x["min_gap_m"] is not None),
            "min_true_gap_m": min((x["min_true_gap_m"] for x in r if x["min_true_gap_m"] is not None), default=None),
            "touch_gap_m": r[0]["touch_gap_m"],
            "fraction_touched": sum(x["touched"] for x in r) / n,
            "fraction_retracted": sum(bool(x["retracted"]) for x in r) / n,
            "max_end_z_true_m": max(x["end_z_true_m"] for x in r),
            "spread": {
                "detection_time_s": spread(x["detection_time_s"] for x in r),
                "min_true_gap_m": spread(x["min_true_gap_m"] for x in r),
                "margin_m": spread(x["margin_m"] for x in r),
                "max_switch_jump_v": spread(x["max_switch_jump_v"] for x in r),
            },
        }
        if key == "landing":
            out[key]["fraction_landed"] = sum(x["landed"] for x in r) / n
        else:
            c2 = [x["c2_overshoot_pct"] for x in r if x["c2_overshoot_pct"] is not None]
            out[key]["worst_c2_overshoot_pct"] = max(c2) if c2 else None
    return out


def histograms(study: dict, folder) -> list:
    """PNG histograms of the margins and step metrics, one figure per set."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    metrics = (
        ("overshoot_pct", "overshoot (%)"),
        ("settling_time_s", "settling time (s)"),
        ("gain_margin_db", "gain margin (dB)"),
        ("phase_margin_deg", "phase margin (deg)"),
    )
    for set_name, rows in study["models"].items():
        fig, axes = plt.subplots(2, 4, figsize=(15, 6.5))
        for row_i, ctl in enumerate(("c1", "c2")):
            for col, (key, label) in enumerate(metrics):
                vals = np.array([r[ctl][key] for r in rows if r[ctl][key] is not None], dtype=float)
                ax = axes[row_i, col]
                if vals.size:
                    ax.hist(vals, bins=40, color="tab:blue" if ctl == "c1" else "tab:orange")
                ax.set_title(f"{ctl}: {label}", fontsize=9)
                ax.grid(True, alpha=0.3)
        fig.suptitle(f"{set_name}: {len(rows)} models")
        fig.tight_layout()
        p = folder / f"{set_name}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
    return written


def _margin_lines(p: dict) -> list[str]:
    """The margin to the sample, the spreads over the runs and where the stage ended (a run set's summary)."""
    if "spread" not in p:
        return []
    sp = p["spread"]

    def mmm(key: str, scale: float, unit: str, digits: int = 2) -> str:
        v = sp.get(key)
        if v is None:
            return "n/a"
        return "/".join(f"{v[k] * scale:.{digits}f}" for k in ("min", "median", "max")) + f" {unit}"

    return [
        "",
        f"Margin to the sample (min true gap - touch gap {p['touch_gap_m'] * 1e9:.3f} nm, min/median/max): "
        f"{mmm('margin_m', 1e9, 'nm')}; touched in {p['fraction_touched'] * 100:.1f} %; min true gap "
        f"{mmm('min_true_gap_m', 1e9, 'nm')}; detection {mmm('detection_time_s', 1e3, 'ms', 1)}; switch jump "
        f"{mmm('max_switch_jump_v', 1e3, 'mV')}; at the end retracted as far as the drive goes in "
        f"{p['fraction_retracted'] * 100:.1f} %, the stage at most {p['max_end_z_true_m'] * 1e9:.1f} nm out "
        "(the hysteresis' remanence: a 0..100 V amplifier cannot remove it)",
    ]


def report_markdown(study: dict) -> str:
    """A table per set: fractions and worst values."""
    lines = [f"# Robustness of design '{study['design']}'", "",
             f"Seed {study['seed']}; {study['n']} random models in the box and as many "
             f"{study['widen'] * 100:g} % beyond it; the corners of the box. Produced by "
             f"`afm robustness --n {study['n']} --seed {study['seed']}`.", ""]  # fmt: skip
    for set_name, s in study["summary"].items():
        lines += [f"## {set_name} ({len(study['models'][set_name])} models)", "",
                  "| | stable | stable as implemented | all specs | overshoot | settling | voltage | "
                  "worst overshoot | worst settling | min GM | min PM |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for ctl in ("c1", "c2", "hinf"):
            if ctl not in s:
                continue
            c = s[ctl]

            def pct(v):
                return "n/a" if v is None else f"{v * 100:.1f} %"

            def val(v, scale=1.0, unit=""):
                return "n/a" if v is None else f"{v * scale:.2f}{unit}"

            lines.append(
                f"| {ctl} | {pct(c['fraction_stable'])} | {pct(c['fraction_implemented_stable'])} | "
                f"{pct(c['fraction_pass'])} | {pct(c['fraction_overshoot_ok'])} | {pct(c['fraction_settling_ok'])} | "
                f"{pct(c['fraction_voltage_ok'])} | {val(c['worst_overshoot_pct'], 1, ' %')} | "
                f"{val(c['worst_settling_time_s'], 1e3, ' ms')} | {val(c['min_gain_margin_db'], 1, ' dB')} | "
                f"{val(c['min_phase_margin_deg'], 1, ' deg')} |"
            )
        for key, title in (
            ("protocol_i", "Protocol I (hybrid, every nonlinear effect)"),
            ("landing", "Protocol II landing (every nonlinear effect)"),
        ):
            if key in s:
                p = s[key]
                extra = (
                    f"landed {p['fraction_landed'] * 100:.1f} %"
                    if key == "landing"
                    else f"worst c2 overshoot {p['worst_c2_overshoot_pct']:.2f} %"
                    if p.get("worst_c2_overshoot_pct") is not None
                    else ""
                )
                lines += [
                    "",
                    f"{title}: finished {p['fraction_done'] * 100:.1f} %; {extra}; crash limit crossed in "
                    f"{p['fraction_crash_limit_crossed'] * 100:.1f} %; largest switch jump "
                    f"{p['max_switch_jump_v'] * 1e3:.1f} mV; min Delta-f {p['min_delta_f_hz']:.3f} Hz; "
                    f"min true gap {p['min_gap_m'] * 1e9:.1f} nm",
                ]
                lines += _margin_lines(p)
        lines += ["", f"![{set_name}]({set_name}.png)", ""]
    return "\n".join(lines) + "\n"
