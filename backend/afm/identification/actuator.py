"""From fitted records to an ``afm-actuator/1`` model: the uncertainty box of the paper's G(Delta), with its evidence.

How the box is made (paper Section II-C, where the authors identified three
actuators of one reference, the hysteresis' slopes and the encoder delay):

- ``actuators``: one entry per stage, its fundamental the mean of its
  dynamics records;
- ``modes``: frequency ratios, damping ratios and participations, the mean
  over the stages' fits that agree (their spread is in the evidence). Stages
  of one reference share their mode pattern: a fit whose mode lies more than
  :data:`MODE_RATIO_TOLERANCE` from the stages' median ratio, or a mode the
  median ratio puts beyond the record's excited band, is not used and a note
  says so (a 3-mode fit of a record that sees only two modes places its third
  where the missing one's in-band tail fits best: confident and wrong); a
  mode no fit supports is an error;
- ``static_gain_m_per_v``: the smallest and largest local slope of the
  hysteresis records (the multilinear curve's pieces bound the gain); with
  no hysteresis record, the small-signal gains of the dynamics records, and
  the evidence says the large-signal range was not measured;
- ``delay_s``: the smallest and largest fitted delay, each widened by its
  95 % interval;
- ``nominal``: as the paper's, the stiffest stage with the softest gain and
  the longest delay (the slowest closed loop);
- ``limits``: the amplifier and travel of a base actuator file: they are not
  identified.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afm.identification.dynamics import DynamicsFit, fit_dynamics
from afm.identification.hysteresis import HysteresisFit, fit_hysteresis
from afm.identification.records import IdentificationError, Record
from afm.model.actuator import ACTUATOR_FORMAT, ActuatorFile, parse_actuator

#: a fitted mode ratio this far (relative) from the stages' median is another mode, or none: not used
MODE_RATIO_TOLERANCE = 0.1
#: a fitted resonance counts only if the record's excited band goes past it by this many of its half-power
#: bandwidths (``zeta f`` each side): its peak seen on both flanks. At the band's edge the response beyond it (a mode
#: there, or none) decides the fit: on the bundled stage at a 50 kHz loop rate (its third mode at 31.5 kHz, beyond
#: Nyquist) the three-mode fit put one at 18.6 kHz, damping 0.079 (truth 0.010): the 18.8 kHz band's top lies 0.12
#: of a half-power bandwidth above it; the real modes the identification tests fit near their bands' tops clear 2
PEAK_FLANKS = 2.0


@dataclass(frozen=True)
class Identification:
    """The identified model and what it rests on."""

    actuator: ActuatorFile
    dynamics: list[DynamicsFit]
    hysteresis: list[HysteresisFit]
    notes: list[str]

    def evidence(self) -> dict:
        """Every fit's values, intervals and residuals as plain JSON data (SI units)."""
        return {
            "dynamics": [
                {
                    "record": d.record, "stage": d.stage, "band_hz": list(d.response.band_hz),
                    "bins": int(d.response.frequency_hz.size), "residual_rms": d.residual_rms,
                    "static_gain_m_per_v": [d.static_gain_m_per_v, d.static_gain_ci],
                    "delay_s": [d.delay_s, d.delay_ci_s],
                    "modes": [
                        {"frequency_hz": [m.frequency_hz, m.frequency_ci_hz], "damping_ratio": [m.damping_ratio,
                         m.damping_ci], "participation": [m.participation, m.participation_ci]}
                        for m in d.modes
                    ],
                }
                for d in self.dynamics
            ],
            "hysteresis": [
                {"record": h.record, "stage": h.stage, "slope_min_m_per_v": h.slope_min_m_per_v,
                 "slope_max_m_per_v": h.slope_max_m_per_v, "windows": int(h.slopes_m_per_v.size), "runs": h.runs,
                 "u_range_v": list(h.u_range_v)}
                for h in self.hysteresis
            ],
            "notes": self.notes,
        }  # fmt: skip


def identify(records: list[Record], base: ActuatorFile, *, n_modes: int = 3, name: str | None = None) -> Identification:
    """Fit every record and make the actuator model of the stages they measured.

    Parameters
    ----------
    records : list of Record
        At least one dynamics record; hysteresis records for the static gain's range.
    base : ActuatorFile
        Where the limits (amplifier, travel, encoder) come from.
    n_modes : int
        Modes to fit in each dynamics record.

    Raises
    ------
    IdentificationError
        No dynamics record, or a record that cannot be fitted (the message
        says which and why).
    """
    dyn = [fit_dynamics(r, n_modes) for r in records if r.experiment == "dynamics"]
    hys = [fit_hysteresis(r) for r in records if r.experiment == "hysteresis"]
    if not dyn:
        raise IdentificationError("no dynamics record: the modes and the delay need one (a small-signal excitation)")
    notes: list[str] = []
    stages = sorted({d.stage for d in dyn})
    per_stage = {s: [d for d in dyn if d.stage == s] for s in stages}
    fundamentals = {s: float(np.mean([d.fundamental_hz for d in ds])) for s, ds in per_stage.items()}
    ratios = np.array([[m.frequency_hz / d.fundamental_hz for m in d.modes] for d in dyn])
    damping = np.array([[m.damping_ratio for m in d.modes] for d in dyn])
    part = np.array([[m.participation for m in d.modes] for d in dyn])
    used = _agreeing_modes(dyn, ratios, notes)
    ratio_mean = np.array([ratios[used[:, i], i].mean() for i in range(n_modes)])
    damping_mean = np.array([damping[used[:, i], i].mean() for i in range(n_modes)])
    part_mean = np.array([part[used[:, i], i].mean() for i in range(n_modes)])
    part_mean /= part_mean.sum()
    if hys:
        g_min = min(h.slope_min_m_per_v for h in hys)
        g_max = max(h.slope_max_m_per_v for h in hys)
    else:
        g_min = min(d.static_gain_m_per_v for d in dyn)
        g_max = max(d.static_gain_m_per_v for d in dyn)
        notes.append(
            "no hysteresis record: the static-gain range is the small-signal gains of the dynamics records, "
            "narrower than the large-signal range a robust design must cover; measure quasi-static sweeps"
        )
    d_min = max(min(d.delay_s - d.delay_ci_s for d in dyn), 1e-7)
    d_max = max(d.delay_s + d.delay_ci_s for d in dyn)
    stiffest = max(range(len(stages)), key=lambda i: fundamentals[stages[i]])
    raw = {
        "format": ACTUATOR_FORMAT,
        "name": name or f"identified from {len(records)} record(s) of {len(stages)} stage(s)",
        "notes": (
            f"Identified by afm identify from {len(dyn)} dynamics and {len(hys)} hysteresis record(s): modes by a "
            "frequency-response fit, the gain range from the hysteresis slopes, the delay range from the fitted "
            f"delays and their 95 % intervals. Limits from {base.name!r}. " + " ".join(notes)
        ).strip(),
        "actuators": [{"name": s, "fundamental_hz": fundamentals[s]} for s in stages],
        "modes": [
            {
                "frequency_ratio": 1.0 if i == 0 else float(ratio_mean[i]),
                "damping_ratio": float(damping_mean[i]),
                "participation": float(part_mean[i]),
            }
            for i in range(n_modes)
        ],
        # one small-signal record gives one gain: a grid of one value, not a made-up range
        "static_gain_m_per_v": {
            "min": g_min,
            "max": g_max,
            "count": base.static_gain_m_per_v.count if g_max > g_min else 1,
        },
        "delay_s": {"min": d_min, "max": d_max, "count": base.delay_s.count},
        "nominal": {"actuator": stiffest + 1, "static_gain_m_per_v": g_min, "delay_s": d_max},
        "limits": base.limits.model_dump(),
    }
    # the participations sum to 1 only to rounding: the schema checks to 1e-6
    raw["modes"][-1]["participation"] = 1.0 - sum(m["participation"] for m in raw["modes"][:-1])
    return Identification(parse_actuator(raw, source="the identified model"), dyn, hys, notes)


def _agreeing_modes(dyn: list[DynamicsFit], ratios: np.ndarray, notes: list[str]) -> np.ndarray:
    """Which fit supports which mode (records x modes, bool); says in ``notes`` what is left out and why.

    Raises
    ------
    IdentificationError
        A mode that no record supports.
    """
    median = np.median(ratios, axis=0)
    used = np.ones(ratios.shape, bool)
    for k, d in enumerate(dyn):
        top = d.response.band_hz[1]
        for i in range(1, ratios.shape[1]):
            expected_hz = median[i] * d.fundamental_hz
            if expected_hz > top:
                used[k, i] = False
                notes.append(
                    f"{d.stage} ({d.record}): mode {i + 1} is expected at {expected_hz:.0f} Hz "
                    f"({median[i]:.2f} x {d.fundamental_hz:.0f} Hz), beyond the record's excited band "
                    f"(up to {top:.0f} Hz): its fit is not used"
                )
            elif (m := d.modes[i]).frequency_hz * (1 + PEAK_FLANKS * m.damping_ratio) > top:
                used[k, i] = False
                notes.append(
                    f"{d.stage} ({d.record}): mode {i + 1} fitted at {m.frequency_hz:.0f} Hz (damping "
                    f"{m.damping_ratio:.3f}), at the top of the record's excited band (up to {top:.0f} Hz): its peak "
                    "is not seen on both sides, and the response beyond the band (a mode there, or none) decides "
                    "such a fit: not used"
                )
            elif abs(ratios[k, i] / median[i] - 1) > MODE_RATIO_TOLERANCE:
                used[k, i] = False
                notes.append(
                    f"{d.stage} ({d.record}): mode {i + 1} fitted at ratio {ratios[k, i]:.2f}, the stages' median "
                    f"is {median[i]:.2f}: another mode or none, not used"
                )
    for i in np.flatnonzero(~used.any(axis=0)):
        raise IdentificationError(
            f"mode {i + 1} is not identifiable from these records: no fit agrees with the stages' median ratio "
            f"{median[i]:.2f} inside its band (the notes: {'; '.join(notes)}); fit fewer modes (--modes "
            f"{i}) or excite higher"
        )
    return used
