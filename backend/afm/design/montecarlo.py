"""Monte-Carlo analysis of a design on random models of the continuous box."""

from __future__ import annotations

import numpy as np

from afm.design.build import analyse
from afm.design.document import controller_from_doc
from afm.model.grid import sample_box
from afm.model.plant import ModelSet
from afm_shared.schemas import DesignDocument

MC_FORMAT = "afm-montecarlo/1"


def _metrics(an, chk, margins, i: int) -> dict:
    gm, pm, _ = margins
    st = bool(an.stable[i])

    def val(a):
        return float(a[i]) if st and np.isfinite(a[i]) else None

    return {
        "stable": st,
        "passes": bool(chk.passes[i]),
        "violations": chk.reasons[i],
        "max_real_pole_rad_s": float(an.max_real_pole[i]),
        "overshoot_pct": val(an.overshoot_pct),
        "settling_time_s": val(an.settling_time_s),
        "static_error": val(an.static_error),
        "peak_u_v": val(an.peak_u_v),
        "gain_margin_db": val(gm),
        "phase_margin_deg": val(pm),
    }


def _summary(an, chk, margins, spec) -> dict:
    gm, pm, _ = margins
    s = an.stable
    n = an.n_models

    def frac(mask) -> float:
        return float(np.sum(mask)) / n

    with np.errstate(invalid="ignore"):
        return {
            "fraction_stable": frac(s),
            "fraction_pass": frac(chk.passes),
            "fraction_overshoot_ok": frac(s & (an.overshoot_pct <= spec.overshoot_max_pct)),
            "fraction_settling_ok": frac(s & (an.settling_time_s <= spec.settling_time_max_s)),
            "fraction_static_error_ok": frac(s & (an.static_error <= spec.static_error_max)),
            "fraction_voltage_ok": frac(s & (an.peak_u_v <= spec.u_max_v)),
            "worst_overshoot_pct": float(np.max(an.overshoot_pct[s])) if s.any() else None,
            "worst_settling_time_s": float(np.max(an.settling_time_s[s]))
            if s.any() and np.isfinite(an.settling_time_s[s]).all()
            else None,
            "worst_peak_u_v": float(np.max(an.peak_u_v[s])) if s.any() else None,
            "min_gain_margin_db": float(np.min(gm[s])) if s.any() else None,
            "min_phase_margin_deg": float(np.nanmin(pm[s])) if s.any() and np.isfinite(pm[s]).any() else None,
        }


def monte_carlo(doc: DesignDocument, n: int, seed: int, widen: float = 0.0, models: ModelSet | None = None) -> dict:
    """Analyse c1, c2 (and the H-infinity baseline) on ``n`` random models.

    Parameters
    ----------
    doc : DesignDocument
    n : int
        Number of models drawn uniformly from the uncertainty box of the
        design's actuator file.
    seed : int
        Seed: the same seed draws the same models.
    widen : float
        Widen the box by this fraction of each range on both sides (0.2 = 20 % beyond).

    Returns
    -------
    dict
        ``afm-montecarlo/1`` document: every model with its parameters,
        matrices and metrics, and per-controller summaries.
    """
    params = doc.actuator
    ms = models if models is not None else sample_box(params, n, seed, widen)
    ctls = {"c1": (doc.c1, doc.spec.c1.specs), "c2": (doc.c2, doc.spec.c2.specs)}
    if doc.hinf is not None:
        ctls["hinf"] = (doc.hinf, doc.spec.c2.specs)
    results = {}
    for name, (cdoc, spec) in ctls.items():
        impl = doc.spec.implementation
        dt = 1.0 / impl.sample_rate_hz if impl.check_true_delay else None
        an, chk, margins = analyse(ms, controller_from_doc(cdoc), spec, doc.spec.analysis_steps, dt)
        results[name] = (an, chk, margins, spec)
    out_models = []
    for i, m in enumerate(ms):
        entry = {
            "index": i,
            "fundamental_hz": m.fundamental_hz,
            "static_gain_m_per_v": m.static_gain_m_per_v,
            "delay_s": m.delay_s,
            "A": m.A.tolist(),
            "B": m.B.tolist(),
            "C": m.C.tolist(),
        }
        for name, (an, chk, margins, _spec) in results.items():
            entry[name] = _metrics(an, chk, margins, i)
        out_models.append(entry)
    return {
        "format": MC_FORMAT,
        "design": doc.name,
        "n_models": len(ms),
        "seed": seed,
        "widen": widen,
        "summary": {name: _summary(an, chk, margins, spec) for name, (an, chk, margins, spec) in results.items()},
        "models": out_models,
    }
