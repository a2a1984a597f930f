"""Tip-sample forces and the frequency shift of the Akiyama tuning-fork probe.

The simulation engine measures the tip-sample interaction the way the paper's
instrument does (Section II-A): the probe oscillates at its resonance, a PLL
tracks the resonance and its VCO input voltage ``Vsh`` gives the frequency
shift ``Delta-f = Ktf Vsh`` with ``Ktf = Delta-f_max / Ur`` (eq. 1). This module
supplies the physics behind that number and nothing else: the force on the
tip as a function of the gap, the finite-amplitude frequency shift, a
precomputed table that a compiled loop reads once per sample, and the
landmarks of the curve that the supervisor's thresholds refer to.

Conventions (SI everywhere)
---------------------------
``d``
    Tip-sample gap, m: from the tip's rest position (centre of its
    oscillation) to the sample surface. ``d > 0`` apart; ``d`` decreases as
    the Z actuator extends toward the sample. The instantaneous distance
    during the oscillation is ``d + A cos(2 pi f0 t)``.
force
    N on the tip, positive = repulsive (pushes the tip away from the sample).
``Delta-f``
    Hz, negative for an attractive interaction (paper, Section VI-B2).

The model
---------
* Electrostatics of the biased tip (Hudlet et al. [5]): spherical apex
  plus the conical body, whose force gradient decays as ``1/gap``; the
  cone is what makes the interaction reach tens of nanometres (the paper
  charges the tip for that reason, Section I, ref. [15] there). The sample
  is a thin dielectric film on a grounded conductor, which adds its
  equivalent vacuum gap ``t / eps_r`` in series with the air gap.
* van der Waals attraction of a sphere and a half-space (Hamaker).
* DMT contact below the interatomic distance ``a0``: Hertzian repulsion
  plus the adhesion, continuous with the free-space force at ``a0``
  (the vdW + DMT model of Garcia and Perez [4]).
* The frequency shift is the Giessibl weighted average of the force over one
  oscillation cycle [2], [3], integrated by Gauss-Legendre quadrature in the
  phase angle, split where the oscillation touches the sample (the force's
  derivative has a kink there), so it stays accurate in periodic contact.

Why not the sphere alone: with the paper's tip radius (< 15 nm) and the
curve scaled to the paper's -0.8 Hz at the inflection, the sphere-plane force
reaches -0.1 Hz less than 8 nm before the oscillation touches, whatever the
bias: its value at contact swamps its tail. The long range the paper's
landing relies on needs the conical body of the tip, and the cone only shows
once the sphere's ``1/gap`` singularity at contact is removed, here by the
dielectric film.

Calibration of the bundled probe (``data/probe/akiyama.json``)
--------------------------------------------------------------
Every number of the file has its source in its ``notes``; the derivation is
``docs/probe.md``. Landmarks of Delta-f(d) on the default table
(``curve_landmarks(load_probe())``), with A = 20 nm and a0 = 0.165 nm, so that
the oscillation starts touching the sample at d = A + a0 = 20.165 nm:

===============================================  ==========  ========
landmark                                         gap d       Delta-f
===============================================  ==========  ========
detection level (attractive force detected)      108.5 nm    -0.10 Hz
contact threshold (paper, Sections VI-B2, VII)   28.7 nm     -0.40 Hz
inflection: free space / periodic contact        20.17 nm    -0.80 Hz
crash limit (retract at once)                    19.95 nm    -1.00 Hz
minimum (adhesive periodic contact)              19.00 nm    -1.23 Hz
back to 0: repulsion dominates (hard contact)    16.3 nm      0
global abort                                     12.6 nm     +5 Hz
===============================================  ==========  ========

Delta-f decreases monotonically from the end of the table down to the
minimum, and steepens monotonically from the contact threshold down to the
inflection. The contact threshold lies 8.6 nm above the touch gap A + a0 (issue
9 asks at least 7 nm: a landing that trails the true curve by the PLL lag
keeps 5 nm). Detection comes 80 nm before the contact threshold. The slope at
the contact threshold, where the force controller works, is 1.48e7 Hz/m
(the shipped force PID was tuned on 2e7 Hz/m).

The stiffness is the one number fitted to an anchor against the datasheet:
k = 1370 N/m puts the inflection at the paper's -0.80 Hz; the Akiyama
cantilever's datasheet stiffness of a few N/m (5 N/m) would give -222 Hz
there with the same forces. Giessibl's k is the effective stiffness of the
tracked coupled mode, in which the quartz fork (of order 1e3 N/m per prong)
stores most of the energy.

The PLL and the hysteresis of Fig. 19
-------------------------------------
:mod:`afm.simulation.pll` models the measurement as a loop: the resonator's
phase (time constant ``Q / (pi f0)`` = 6.4 ms), a PI loop filter and VCO
(type-2 loop, natural frequency 50 Hz, damping 0.707) and a first-order
Delta-f output filter of 10 Hz; order 3, unity DC gain. Its group delay at DC,
``pll_time_constant_s`` = 15.9 ms + 1.6 ms = 17.5 ms, is what a slow ramp
sees; ``pll_bandwidth_hz`` = 9.09 Hz is the first-order lag with the same
delay (:func:`pll_alpha` is its exact discretisation, for a quick model; the
engine runs the loop itself). That lag alone makes the approach-retract hysteresis of
Fig. 19: for a 200 nm sine around the detection point, down to the contact
threshold, the loop at 5 rad/s has 9.9 times the area of the loop at 0.5
rad/s; the branches are 0.079 Hz apart at 5 rad/s (4x the 0.02 Hz rms noise:
visible) and 0.009 Hz apart at 0.5 rad/s (within the noise); the first-order
lag gives the same within 3 %. A force loop with the paper's minimum response
time of 0.1 s crosses over at 3 / 0.1 s = 30 rad/s, where the PLL costs
atan(30 x 17.5 ms) = 28 deg of phase: a faster loop would ride the
measurement lag, the paper's reason for the 0.1 s limit.

The lag also delays what the supervisor sees during an approach: at a speed
v the measured Delta-f trails the true one by v x 17.5 ms of gap, 1.75 nm at
100 nm/s. With the 8.6 nm static margin the landing keeps 5 nm above the touch
gap up to about 200 nm/s near the contact threshold; faster, the tip reaches
the periodic-contact region before the supervisor sees -0.4 Hz. The crash
guard (:mod:`afm.simulation.guard`) holds any plan to 61 nm/s once the probe
feels the sample, whatever the plan asks.

References
----------
.. [1] A. Cailliez, M. Boudaoud, Y. Liang, S. Regnier, "Robust hybrid control
   of an atomic force microscope for the characterization of interaction
   force regions at the nanoscale", 2021: Sections II-A (probe, PLL, eq. 1),
   VI-B2 (Protocol II, Fig. 17), VII (Fig. 19, force PID).
.. [2] F. J. Giessibl, "Forces and frequency shifts in atomic-resolution
   dynamic-force microscopy", Phys. Rev. B 56, 16010 (1997).
.. [3] J. E. Sader, S. P. Jarvis, "Accurate formulas for interaction force and
   energy in frequency modulation force spectroscopy", Appl. Phys. Lett. 84,
   1801 (2004).
.. [4] R. Garcia, R. Perez, "Dynamic atomic force microscopy methods",
   Surf. Sci. Rep. 47, 197 (2002); J. N. Israelachvili, "Intermolecular and
   Surface Forces", 3rd ed., Academic Press (2011), ch. 13 (Hamaker
   sphere-plane force, a0 = 0.165 nm).
.. [5] S. Hudlet, M. Saint Jean, C. Guthmann, J. Berger, "Evaluation of the
   capacitive force between an atomic force microscopy tip and a metallic
   surface", Eur. Phys. J. B 2, 5 (1998).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Literal

import numba
import numpy as np
from pydantic import ConfigDict, Field, model_validator

from afm.documents import read_json, validate_document
from afm.errors import ModelFileError
from afm_shared.schemas.inputs import InputModel

PROBE_FORMAT = "afm-probe/1"

#: vacuum permittivity, F/m (CODATA 2018)
EPSILON_0 = 8.8541878128e-12

ForceRegion = Literal["free", "attractive", "contact"]

# Quadrature of the cycle integral in the phase angle th (see delta_f_of_gap):
# Gauss-Legendre on panels. The free part of the cycle is split where the force
# varies fastest, at the lower turning point (or the contact point): its
# scale there is a0 in gap, i.e. ~sqrt(a0 / A) in phase, so the last
# _NEAR_WIDTH * sqrt(a0 / A) radians get a panel of their own. The contact part
# gets one panel (the Hertz term's (a0 - s)^1.5 onset sits at its end). Against
# a 4000-node composite rule this holds 2e-10 relative at the bundled 20 nm
# amplitude and 3e-8 from 1 nm to 1 um, through the contact kink (the tests
# hold 1e-7).
_GL_FAR = np.polynomial.legendre.leggauss(48)
_GL_NEAR = np.polynomial.legendre.leggauss(32)
_GL_CONTACT = np.polynomial.legendre.leggauss(64)
_NEAR_WIDTH = 6.0
# Gaps per vectorised block: bounds the temporaries to a few MB.
_CHUNK = 4096
# Upper bound on the table size (a 2 um table at 0.02 nm has 1e5 points).
_MAX_TABLE_POINTS = 5_000_000


class ProbeParams(InputModel):
    """Validated content of an ``afm-probe/1`` file: every physical parameter of the probe chain.

    Oscillator
        ``f0_hz`` resonance the PLL tracks; ``k_n_per_m`` effective stiffness
        of that mode referred to the tip; ``amplitude_m`` oscillation
        amplitude A.
    Tip and sample
        ``tip_radius_m`` apex radius R; ``cone_half_angle_deg`` and
        ``cone_height_m`` of the tip body; ``hamaker_j`` Hamaker constant;
        ``interatomic_distance_m`` a0 (contact distance of the DMT model);
        ``effective_modulus_pa`` E* of the tip-sample contact; ``bias_v`` and
        ``contact_potential_v`` (the electrostatic force goes with
        ``(bias - contact potential)^2``); ``dielectric_thickness_m`` and
        ``dielectric_permittivity`` of the sample film on its grounded
        conductor (thickness 0: a conducting sample).
    PLL / VCO chain (paper eq. 1; the loop is :mod:`afm.simulation.pll`)
        ``ur_v`` VCO input span Ur; ``delta_f_span_hz`` Delta-f_max (the
        measurement saturates at +-span); ``quality_factor`` Q of the tracked
        resonance (sets the resonator's phase time constant ``Q / (pi f0)``);
        ``pll_natural_frequency_hz`` and ``pll_damping`` of the phase loop;
        ``output_filter_bandwidth_hz`` of the Delta-f output low-pass;
        ``noise_hz_rms`` rms of Delta-f at the PLL output (within its
        bandwidth); ``drift_hz_per_s`` slow drift. ``pll_time_constant_s``
        and ``pll_bandwidth_hz`` are derived: the DC group delay of the whole
        chain and the first-order lag with the same delay.
    Supervisor thresholds (suggested defaults, Hz)
        ``detection_hz`` attractive force detected; ``contact_threshold_hz``
        (paper: -0.4); ``crash_limit_hz`` retract at once;
        ``abort_abs_hz`` global guard on ``|Delta-f|``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    format: str
    name: str = Field(min_length=1)
    notes: dict[str, str] = Field(default_factory=dict, description="'summary' or a field name -> where it comes from")
    # oscillator
    f0_hz: float = Field(gt=1e3, le=1e7)
    k_n_per_m: float = Field(gt=0, le=1e6)
    amplitude_m: float = Field(gt=0)
    # tip and sample
    tip_radius_m: float = Field(gt=0)
    cone_half_angle_deg: float = Field(gt=0, lt=90)
    cone_height_m: float = Field(gt=0)
    hamaker_j: float = Field(gt=0)
    interatomic_distance_m: float = Field(gt=0)
    effective_modulus_pa: float = Field(gt=0, le=1e12)
    bias_v: float = Field(ge=-100, le=100)
    contact_potential_v: float = Field(ge=-10, le=10)
    dielectric_thickness_m: float = Field(ge=0, le=1e-3)
    dielectric_permittivity: float = Field(ge=1, le=1e4)
    # PLL / VCO chain
    ur_v: float = Field(gt=0, le=1e3)
    delta_f_span_hz: float = Field(gt=0, le=1e5)
    quality_factor: float = Field(ge=1, le=1e7)
    pll_natural_frequency_hz: float = Field(gt=0)
    pll_damping: float = Field(ge=0.2, le=5)
    output_filter_bandwidth_hz: float = Field(gt=0)
    noise_hz_rms: float = Field(ge=0)
    drift_hz_per_s: float = Field(ge=-10, le=10)
    # supervisor thresholds
    detection_hz: float = Field(lt=0)
    contact_threshold_hz: float = Field(lt=0)
    crash_limit_hz: float = Field(lt=0)
    abort_abs_hz: float = Field(gt=0)

    @model_validator(mode="before")
    @classmethod
    def _legacy_fields(cls, data: object) -> object:
        if isinstance(data, dict) and "pll_bandwidth_hz" in data:
            raise ValueError(
                "pll_bandwidth_hz is no longer a file field: the PLL is a loop (afm.simulation.pll); give "
                "quality_factor, pll_natural_frequency_hz, pll_damping and output_filter_bandwidth_hz instead "
                "(pll_bandwidth_hz is now derived from them)"
            )
        return data

    @model_validator(mode="after")
    def _consistent(self) -> ProbeParams:
        if self.format != PROBE_FORMAT:
            raise ValueError(f"format must be {PROBE_FORMAT!r}, got {self.format!r}")
        unknown = sorted(set(self.notes) - set(type(self).model_fields) - {"summary"})
        if unknown:
            raise ValueError(f"notes name unknown fields {unknown} (keys are 'summary' or field names)")
        # Unit slips (nm or um typed as m) give numbers far outside these.
        for name, upper in (
            ("amplitude_m", 1e-6),
            ("tip_radius_m", 1e-6),
            ("interatomic_distance_m", 1e-9),
        ):
            if getattr(self, name) > upper:
                raise ValueError(f"{name} = {getattr(self, name)} m is implausible (above {upper} m; is it in nm?)")
        if not 1e-22 <= self.hamaker_j <= 1e-17:
            raise ValueError(f"hamaker_j = {self.hamaker_j} J is implausible (expected 1e-22..1e-17 J; is it in zJ?)")
        if not 10 * self.tip_radius_m <= self.cone_height_m <= 1e-3:
            raise ValueError("cone_height_m must lie between 10 tip radii and 1 mm")
        for name in ("pll_natural_frequency_hz", "output_filter_bandwidth_hz"):
            if getattr(self, name) > self.f0_hz / 10:
                raise ValueError(
                    f"{name} = {getattr(self, name)} Hz is above f0/10: a PLL needs several cycles of "
                    "the oscillation per measurement"
                )
        if (
            2.0 * self.pll_damping * 2.0 * math.pi * self.pll_natural_frequency_hz
            <= 1.0 / self.resonator_time_constant_s
        ):
            raise ValueError(
                f"pll_damping = {self.pll_damping} at pll_natural_frequency_hz = {self.pll_natural_frequency_hz} Hz "
                f"needs a negative proportional gain: the resonator alone (quality_factor = {self.quality_factor}, "
                f"phase time constant {self.resonator_time_constant_s:.3g} s) damps the loop more than that; raise "
                "the natural frequency or the damping"
            )
        if self.output_filter_bandwidth_hz > self.pll_natural_frequency_hz:
            raise ValueError(
                f"output_filter_bandwidth_hz = {self.output_filter_bandwidth_hz} Hz is above "
                f"pll_natural_frequency_hz = {self.pll_natural_frequency_hz} Hz: the output filter is meant to "
                "smooth the loop's output, not to pass its ringing"
            )
        # The thresholds are met in this order as the tip approaches.
        if not self.detection_hz > self.contact_threshold_hz > self.crash_limit_hz > -self.abort_abs_hz:
            raise ValueError(
                "thresholds must satisfy 0 > detection_hz > contact_threshold_hz > crash_limit_hz > -abort_abs_hz, "
                f"got {self.detection_hz}, {self.contact_threshold_hz}, {self.crash_limit_hz}, -{self.abort_abs_hz}"
            )
        if self.abort_abs_hz >= self.delta_f_span_hz:
            raise ValueError(
                f"abort_abs_hz = {self.abort_abs_hz} Hz must be below delta_f_span_hz = {self.delta_f_span_hz} Hz: "
                "the measurement saturates at the span, so a larger guard could never trip"
            )
        if abs(self.detection_hz) < 3 * self.noise_hz_rms:
            raise ValueError(
                f"|detection_hz| = {abs(self.detection_hz)} Hz is less than 3x noise_hz_rms = {self.noise_hz_rms} Hz: "
                "noise alone would trigger the detection"
            )
        return self

    @property
    def delta_v(self) -> float:
        """Electrostatic driving voltage ``bias - contact potential``, V."""
        return self.bias_v - self.contact_potential_v

    @property
    def dielectric_gap_m(self) -> float:
        """Equivalent vacuum gap of the sample film, ``t / eps_r``, m (series capacitor)."""
        return self.dielectric_thickness_m / self.dielectric_permittivity

    @property
    def periodic_contact_gap_m(self) -> float:
        """Gap ``A + a0`` below which the oscillation touches the sample once per cycle, m."""
        return self.amplitude_m + self.interatomic_distance_m

    @property
    def resonator_time_constant_s(self) -> float:
        """Phase (and amplitude) time constant of the driven resonance, ``Q / (pi f0) = 2Q / w0``, s."""
        return self.quality_factor / (math.pi * self.f0_hz)

    @property
    def pll_time_constant_s(self) -> float:
        """Lag of the measured Delta-f behind the true one at low frequency, s.

        The group delay at DC of the whole chain of :mod:`afm.simulation.pll`
        (the sum of its time constants): ``1 / (2 pi f_o) + 1 / (tau_r wn^2)``
        with the output filter's bandwidth ``f_o``, the resonator's phase time
        constant ``tau_r`` and the loop's natural frequency ``wn`` (rad/s).
        """
        wn = 2.0 * math.pi * self.pll_natural_frequency_hz
        return 1.0 / (2.0 * math.pi * self.output_filter_bandwidth_hz) + 1.0 / (self.resonator_time_constant_s * wn**2)

    @property
    def setpoint_range_hz(self) -> tuple[float, float]:
        """Force setpoints the loop accepts (Hz): the region a landing characterises, contact threshold to detection.

        Deeper than the contact threshold the landing measured nothing (the force PID is scheduled on that curve),
        the crash guard holds the tip back (its freeze level is 2 estimate sigmas beyond the threshold) and its trip
        is near (docs/crash-guard.md): a setpoint there could not be reached, or would retract the tip.
        """
        return self.contact_threshold_hz, self.detection_hz

    @property
    def pll_bandwidth_hz(self) -> float:
        """Bandwidth ``1 / (2 pi pll_time_constant_s)`` of the first-order lag with the chain's DC delay, Hz.

        What :func:`pll_alpha` and :func:`pll_input_noise_std_hz` use for an
        engine that models the PLL as a single first-order lag.
        """
        return 1.0 / (2.0 * math.pi * self.pll_time_constant_s)


def default_probe_path() -> Path:
    """Path of the bundled Akiyama probe file."""
    return Path(str(resources.files("afm") / "data" / "probe" / "akiyama.json"))


def load_probe(path: str | Path | None = None) -> ProbeParams:
    """Read and validate a probe file.

    Parameters
    ----------
    path : str or Path, optional
        An ``afm-probe/1`` JSON file. Default: the bundled Akiyama probe.

    Returns
    -------
    ProbeParams

    Raises
    ------
    ModelFileError
        The file is missing, not JSON, or inconsistent; the message names the
        offending field.
    """
    p = Path(path) if path is not None else default_probe_path()
    return parse_probe(read_json(p, "probe file", ModelFileError), source=str(p))


def parse_probe(raw: object, source: str = "<data>") -> ProbeParams:
    """Validate an already-parsed probe document (see :func:`load_probe`).

    Parameters
    ----------
    raw : object
        The parsed JSON document.
    source : str
        Where it came from, to start error messages with.

    Returns
    -------
    ProbeParams

    Raises
    ------
    ModelFileError
        ``raw`` is not a JSON object or a field is missing, unknown or
        inconsistent; the message starts with ``source`` and names the field.
    """
    return validate_document(raw, ProbeParams, ModelFileError, source, "a probe file")


# --- forces -------------------------------------------------------------------


@dataclass(frozen=True)
class _ForceTerms:
    """Coefficients of the force law, computed once per call from a :class:`ProbeParams`."""

    a0: float
    amplitude: float
    el_gap0: float  # dielectric equivalent gap added to the air gap, m
    c_el: float  # pi eps0 dV^2, N
    apex_r_delta: float  # R * delta (Hudlet apex numerator), m^2
    delta: float  # R (1 - sin theta): apex-cone junction height, m
    cone_k2: float  # 1 / ln(tan(theta/2))^2
    cone_height: float
    cone_corr: float  # R cos^2(theta) / sin(theta), m
    vdw: float  # 2 H R^3 / 3, J m^2
    two_r: float
    hertz: float  # 4/3 E* sqrt(R), N / m^1.5
    f_a0: float  # free-space force at a0 (adhesion + electrostatics at contact), N


def _terms(p: ProbeParams) -> _ForceTerms:
    r = p.tip_radius_m
    theta = math.radians(p.cone_half_angle_deg)
    delta = r * (1.0 - math.sin(theta))
    partial = _ForceTerms(
        a0=p.interatomic_distance_m,
        amplitude=p.amplitude_m,
        el_gap0=p.dielectric_gap_m,
        c_el=math.pi * EPSILON_0 * p.delta_v**2,
        apex_r_delta=r * delta,
        delta=delta,
        cone_k2=1.0 / math.log(math.tan(theta / 2.0)) ** 2,
        cone_height=p.cone_height_m,
        cone_corr=r * math.cos(theta) ** 2 / math.sin(theta),
        vdw=2.0 * p.hamaker_j * r**3 / 3.0,
        two_r=2.0 * r,
        hertz=4.0 / 3.0 * p.effective_modulus_pa * math.sqrt(r),
        f_a0=0.0,
    )
    f_a0 = float(_free_force(np.array([p.interatomic_distance_m]), partial)[0])
    return replace(partial, f_a0=f_a0)


def _free_force(s: np.ndarray, t: _ForceTerms) -> np.ndarray:
    """Force for ``s >= a0`` (clamped at a0 below): electrostatics + van der Waals, N."""
    s = np.maximum(s, t.a0)
    # Electrostatics through the series dielectric: a film of thickness t and
    # permittivity eps_r acts as t/eps_r of extra vacuum gap.
    x = s + t.el_gap0
    xd = x + t.delta
    # Hudlet et al. [5], spherical apex: pi eps0 dV^2 R^2 (1 - sin th) / (x (x + R (1 - sin th))).
    apex = t.apex_r_delta / (x * xd)
    # Hudlet et al. [5], conical body: K^2 [ln(L/x') - 1 + R cos^2 th / (sin th x')] with x' = x + delta.
    # Its logarithm is written in the finite-height form ln(1 + L/x') - L/(L + x'), equal to ln(L/x') - 1
    # to O(x'/L), so that the cone's force stays attractive and decays at gaps comparable with L instead
    # of changing sign at x' = L/e. The gradient, all that Delta-f sees, is Hudlet's 1/x' for x' << L.
    cone = t.cone_k2 * (np.log1p(t.cone_height / xd) - t.cone_height / (t.cone_height + xd) + t.cone_corr / xd)
    # Hamaker sphere-plane, exact for any s/R: -(2 H R^3) / (3 s^2 (s + 2R)^2) -> -H R / (6 s^2) for s << R.
    vdw = t.vdw / (s * (s + t.two_r)) ** 2
    return -(t.c_el * (apex + cone) + vdw)


def _contact_force(s: np.ndarray, t: _ForceTerms) -> np.ndarray:
    """DMT force for ``s <= a0``: free-space force at a0 (adhesion) + Hertz, N."""
    indentation = np.maximum(t.a0 - s, 0.0)
    return t.f_a0 + t.hertz * indentation * np.sqrt(indentation)


def tip_force(d: float | np.ndarray, p: ProbeParams) -> float | np.ndarray:
    """Force of the sample on the tip at a tip-sample distance ``d``.

    Parameters
    ----------
    d : float or array_like
        Instantaneous tip-sample distance, m (negative: the tip indents the
        sample by ``a0 - d``).
    p : ProbeParams

    Returns
    -------
    float or ndarray
        Force, N; positive repulsive, negative attractive. Same shape as ``d``.

    Notes
    -----
    For ``d >= a0``, with ``dV = bias - contact potential`` and the
    electrostatic gap ``x = d + t/eps_r``:

    * apex [5]: ``-pi eps0 dV^2 R^2 (1 - sin th) / (x (x + R(1 - sin th)))``,
      the sphere-plane force (``-pi eps0 dV^2 R / x`` for ``x << R``);
    * cone [5]: ``-pi eps0 dV^2 K^2 [ln(1 + L/x') - L/(L + x') + R cos^2 th
      / (sin th x')]``, ``K = 1/ln(tan(th/2))``, ``x' = x + R(1 - sin th)``;
    * van der Waals [4]: ``-2 H R^3 / (3 d^2 (d + 2R)^2)``.

    For ``d < a0`` (DMT [4]): the force at ``a0`` (adhesion ``~ -H R/(6 a0^2)``
    plus electrostatics at contact) plus the Hertz repulsion
    ``4/3 E* sqrt(R) (a0 - d)^1.5``; continuous at ``d = a0``.

    References
    ----------
    See the module docstring: [4] Garcia and Perez (2002), Israelachvili
    (2011); [5] Hudlet et al. (1998).

    Examples
    --------
    >>> p = load_probe()
    >>> a0 = p.interatomic_distance_m
    >>> f = tip_force(np.array([10e-9, a0 + 1e-15, a0 - 1e-15, a0 - 5e-9]), p)
    >>> bool(f[0] < 0), bool(abs(f[1] - f[2]) < 1e-3 * abs(f[1])), bool(f[3] > 0)
    (True, True, True)
    """
    t = _terms(p)
    s = np.asarray(d, dtype=float)
    out = np.where(s >= t.a0, _free_force(s, t), _contact_force(s, t))
    return float(out) if out.ndim == 0 else out


# --- frequency shift ----------------------------------------------------------


def _panel(d, lo, hi, rule, branch, t: _ForceTerms) -> np.ndarray:
    """Gauss-Legendre of ``F(d + A cos th) cos th`` over ``[lo, hi]`` (scalars, or one bound per gap)."""
    x, w = rule
    lo, hi = np.asarray(lo), np.asarray(hi)
    half = 0.5 * (hi - lo)
    c = np.cos((0.5 * (hi + lo))[..., None] + half[..., None] * x)
    return half * ((branch(d[:, None] + t.amplitude * c, t) * c) @ w)


def _cycle_integral(d: np.ndarray, t: _ForceTerms) -> np.ndarray:
    """``J(d) = integral_0^pi F(d + A cos th) cos th dth`` for a 1-D block of gaps, N."""
    # Phase at which the oscillation reaches the contact distance: d + A cos th_k = a0. For
    # th < th_k the tip is free, beyond it in contact; th_k = pi when it never touches.
    th_k = np.arccos(np.clip((t.a0 - d) / t.amplitude, -1.0, 1.0))
    near = _NEAR_WIDTH * math.sqrt(t.a0 / t.amplitude)
    out = np.empty_like(d)
    free = th_k >= np.pi
    if free.any():
        # Never touching: the same panels (and cosines) for every gap.
        split = np.pi - min(0.5 * np.pi, near)
        d_free = d[free]
        out[free] = _panel(d_free, 0.0, split, _GL_FAR, _free_force, t) + _panel(
            d_free, split, np.pi, _GL_NEAR, _free_force, t
        )
    touching = ~free
    if touching.any():
        d_touch, tk = d[touching], th_k[touching]
        split = tk - np.minimum(0.5 * tk, near)
        out[touching] = (
            _panel(d_touch, 0.0, split, _GL_FAR, _free_force, t)
            + _panel(d_touch, split, tk, _GL_NEAR, _free_force, t)
            + _panel(d_touch, tk, np.pi, _GL_CONTACT, _contact_force, t)
        )
    return out


def delta_f_of_gap(d: float | np.ndarray, p: ProbeParams) -> float | np.ndarray:
    """Frequency shift of the oscillating probe at a gap ``d``.

    Parameters
    ----------
    d : float or array_like
        Gap from the tip's rest position to the sample, m.
    p : ProbeParams

    Returns
    -------
    float or ndarray
        Delta-f, Hz (negative: attractive). Same shape as ``d``.

    Notes
    -----
    Giessibl's first-order perturbation result [2], valid for any amplitude A
    as long as ``|Delta-f| << f0``:

    ``Delta-f(d) = -f0 / (k A^2) <F(d + q) q>``, ``q = A cos(2 pi f0 t)``,

    i.e. ``Delta-f = -f0/(pi k A) integral_{-1}^{1} F(d + A u) u / sqrt(1-u^2) du``.
    With ``u = cos th`` the weight becomes ``cos th dth`` on ``[0, pi]``, which
    is integrated by Gauss-Legendre on the free and on the contact part of the
    cycle separately (the force's derivative jumps where the oscillation meets
    the contact distance a0), with a panel of its own for the fast-varying
    force near the lower turning point. An attraction that grows toward the sample gives
    a negative shift; for ``A -> 0`` the result tends to ``-(f0 / 2k) dF/dd``
    (force gradient), and for ``A`` much larger than the force's range to the
    Sader-Jarvis large-amplitude limit [3].

    References
    ----------
    [2] Giessibl (1997); [3] Sader and Jarvis (2004); see the module docstring.

    Examples
    --------
    >>> p = load_probe()
    >>> bool(delta_f_of_gap(1e-6, p) < 0), bool(delta_f_of_gap(5e-9, p) > 0)
    (True, True)
    """
    t = _terms(p)
    arr = np.asarray(d, dtype=float)
    flat = arr.ravel()
    j = np.empty_like(flat)
    for start in range(0, flat.size, _CHUNK):
        j[start : start + _CHUNK] = _cycle_integral(flat[start : start + _CHUNK], t)
    out = (-p.f0_hz / (math.pi * p.k_n_per_m * p.amplitude_m)) * j.reshape(arr.shape)
    return float(out) if out.ndim == 0 else out


# --- table for the per-sample loop --------------------------------------------


@dataclass(frozen=True)
class DeltaFTable:
    """Delta-f on a uniform grid of gaps, for :func:`table_lookup`.

    Attributes
    ----------
    d_min_m : float
        First gap of the grid, m.
    step_m : float
        Grid step, m.
    values_hz : ndarray
        Delta-f at ``d_min_m + i * step_m``, Hz (read-only).
    """

    d_min_m: float
    step_m: float
    values_hz: np.ndarray

    @property
    def d_max_m(self) -> float:
        """Last gap of the grid, m."""
        return self.d_min_m + self.step_m * (self.values_hz.size - 1)

    @property
    def gaps_m(self) -> np.ndarray:
        """The grid of gaps, m."""
        return self.d_min_m + self.step_m * np.arange(self.values_hz.size)

    def lookup(self, d: float | np.ndarray) -> float | np.ndarray:
        """:func:`table_lookup` at each gap of ``d`` (same shape), Hz."""
        arr = np.asarray(d, dtype=float)
        out = np.empty(arr.size)
        _table_lookup_many(self.d_min_m, self.step_m, self.values_hz, arr.ravel(), out)
        return float(out[0]) if arr.ndim == 0 else out.reshape(arr.shape)


def delta_f_table(
    p: ProbeParams, d_min_m: float = -10e-9, d_max_m: float = 2e-6, step_m: float = 0.02e-9
) -> DeltaFTable:
    """Precompute :func:`delta_f_of_gap` on a uniform grid of gaps.

    Parameters
    ----------
    p : ProbeParams
    d_min_m, d_max_m : float
        Range of gaps, m. The default reaches 10 nm into the sample (far past
        the global abort) and 2 um out, beyond which Delta-f is below a fifth
        of the noise and :func:`table_lookup` continues it analytically.
    step_m : float
        Grid step, m. The default 0.02 nm resolves the periodic-contact
        region, where Delta-f changes by 3 Hz/nm: linear interpolation stays
        within 0.0015 Hz of :func:`delta_f_of_gap` everywhere (at the kink
        of periodic contact onset), a tenth of the noise.

    Returns
    -------
    DeltaFTable
        ``d_max_m`` is the last grid point: ``d_min_m + step_m * round((d_max_m - d_min_m) / step_m)``.

    Raises
    ------
    ValueError
        A non-finite or inconsistent range, more than 5e6 points, a range
        that ends before free space (``d_max_m <= A + a0``) or goes past a
        third of the cone height (where the cone formula of
        :func:`tip_force` is no longer an asymptotic of the real tip).

    Notes
    -----
    The default table (1e5 gaps) takes about 0.5 s.
    """
    if not all(math.isfinite(v) for v in (d_min_m, d_max_m, step_m)):
        raise ValueError("d_min_m, d_max_m and step_m must be finite")
    if step_m <= 0 or d_max_m <= d_min_m:
        raise ValueError(f"need step_m > 0 and d_max_m > d_min_m, got {step_m=}, {d_min_m=}, {d_max_m=}")
    n = round((d_max_m - d_min_m) / step_m) + 1
    if n > _MAX_TABLE_POINTS:
        raise ValueError(f"the table would have {n} points (more than {_MAX_TABLE_POINTS}); use a larger step_m")
    if d_max_m <= p.periodic_contact_gap_m:
        raise ValueError(
            f"d_max_m = {d_max_m} m must lie beyond the periodic-contact gap A + a0 = {p.periodic_contact_gap_m} m: "
            "the table has to reach free space, where its far-field continuation holds"
        )
    if d_max_m + p.amplitude_m + p.dielectric_gap_m > p.cone_height_m / 3:
        raise ValueError(
            f"d_max_m = {d_max_m} m reaches beyond a third of cone_height_m = {p.cone_height_m} m, "
            "where the cone's force law no longer holds"
        )
    values = np.asarray(delta_f_of_gap(d_min_m + step_m * np.arange(n), p), dtype=float)
    values.flags.writeable = False
    return DeltaFTable(d_min_m=float(d_min_m), step_m=float(step_m), values_hz=values)


@numba.njit(cache=True, nogil=True, inline="always")
def table_lookup(d_min: float, step: float, values: np.ndarray, d: float) -> float:
    """Delta-f at gap ``d`` from a table (compiled; no allocation).

    Parameters
    ----------
    d_min, step : float
        ``DeltaFTable.d_min_m`` and ``DeltaFTable.step_m``, m.
    values : ndarray
        ``DeltaFTable.values_hz``, Hz (contiguous float64).
    d : float
        Gap, m.

    Returns
    -------
    float
        Linear interpolation inside the grid; ``values[0]`` below it (deep
        indentation: the global abort has long tripped); beyond the last gap
        ``d_max``, the far-field law ``values[-1] * d_max / d``: the conical
        tip's force gradient decays as ``1/d`` [5], so Delta-f keeps falling
        continuously to 0 during a coarse approach from far away (within
        0.002 Hz of :func:`delta_f_of_gap` for the default table). NaN for a
        NaN gap.

    Notes
    -----
    A handful of floating-point operations: a few ns inside another compiled
    function (the engine's loop); about 1 us per call from Python (dispatch),
    where :meth:`DeltaFTable.lookup` is the vectorised form.
    """
    if d != d:
        return d
    x = (d - d_min) / step
    if x <= 0.0:
        return values[0]
    last = values.size - 1
    if x >= last:
        return values[last] * ((d_min + step * last) / d)
    i = int(x)
    f = x - i
    return values[i] + f * (values[i + 1] - values[i])


@numba.njit(cache=True, nogil=True)
def _table_lookup_many(d_min, step, values, d, out):  # pragma: no cover - compiled
    for i in range(d.size):
        out[i] = table_lookup(d_min, step, values, d[i])


# --- measurement chain ----------------------------------------------------------


def pll_alpha(bandwidth_hz: float, dt_s: float) -> float:
    """Gain of the discrete first-order low-pass ``y += alpha (x - y)`` of bandwidth ``bandwidth_hz``.

    Parameters
    ----------
    bandwidth_hz : float
        -3 dB bandwidth of the PLL's Delta-f output, Hz.
    dt_s : float
        Sample period, s.

    Returns
    -------
    float
        ``alpha = 1 - exp(-2 pi f dt)``: the exact discretisation (step
        invariant) of ``tau y' = x - y`` with ``tau = 1/(2 pi f)``.

    Examples
    --------
    >>> round(pll_alpha(10.0, 2e-5), 8)
    0.00125585
    """
    if not (math.isfinite(bandwidth_hz) and bandwidth_hz > 0):
        raise ValueError(f"bandwidth_hz must be positive and finite, got {bandwidth_hz}")
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be positive and finite, got {dt_s}")
    return -math.expm1(-2.0 * math.pi * bandwidth_hz * dt_s)


def pll_input_noise_std_hz(p: ProbeParams, dt_s: float) -> float:
    """Std of the white noise to add to Delta-f *before* the PLL low-pass, per sample, Hz.

    Parameters
    ----------
    p : ProbeParams
    dt_s : float
        Sample period, s.

    Returns
    -------
    float
        ``noise_hz_rms * sqrt((2 - alpha) / alpha)``: the filter
        ``y += alpha (x - y)`` turns white noise of variance ``s^2`` into
        ``alpha s^2 / (2 - alpha)``, so the measured Delta-f then has the
        file's rms at any sample rate (a density of
        ``noise_hz_rms / sqrt(pi f_bw / 2)`` Hz/sqrt(Hz) over the
        equivalent noise bandwidth).
    """
    alpha = pll_alpha(p.pll_bandwidth_hz, dt_s)
    return p.noise_hz_rms * math.sqrt((2.0 - alpha) / alpha)


def ktf_hz_per_v(p: ProbeParams) -> float:
    """VCO gain ``Ktf = Delta-f_max / Ur`` of paper eq. (1), Hz/V.

    Parameters
    ----------
    p : ProbeParams

    Returns
    -------
    float
        ``Delta-f = Ktf Vsh`` with ``Vsh`` in ``[-Ur, Ur]``, so the measured
        Delta-f saturates at ``+-delta_f_span_hz``.

    Examples
    --------
    >>> ktf_hz_per_v(load_probe())
    1.0
    """
    return p.delta_f_span_hz / p.ur_v


# --- landmarks of the curve -----------------------------------------------------


@dataclass(frozen=True)
class CurveLandmarks:
    """Gaps (m) and values (Hz) of the characteristic points of Delta-f(d).

    Levels that the curve does not reach give ``nan``. Between ``d_max`` and
    ``minimum_gap_m`` the curve is monotonic, so each level is met once there.

    Attributes
    ----------
    periodic_contact_gap_m : float
        ``A + a0``: below it the oscillation touches the sample (analytic).
    detection_gap_m, contact_threshold_gap_m, crash_gap_m : float
        Where Delta-f reaches the file's ``detection_hz``,
        ``contact_threshold_hz`` and ``crash_limit_hz``.
    inflection_gap_m, inflection_hz : float
        Inflection of Delta-f(d): the steepest point, at the boundary between
        free space and periodic contact (paper Fig. 17).
    minimum_gap_m, minimum_hz : float
        Minimum of Delta-f (the adhesive periodic contact).
    repulsive_gap_m : float
        Largest gap below the minimum where Delta-f is back to 0: from there on
        repulsion dominates the cycle.
    slope_at_contact_threshold_hz_per_m : float
        ``dDelta-f/dd`` at the contact threshold: the steepest slope between
        detection and the contact threshold, where the force controller works
        (in ``z = -d`` its sign flips: the PID's ``slope_hz_per_m``).
    """

    periodic_contact_gap_m: float
    detection_gap_m: float
    contact_threshold_gap_m: float
    inflection_gap_m: float
    inflection_hz: float
    crash_gap_m: float
    minimum_gap_m: float
    minimum_hz: float
    repulsive_gap_m: float
    slope_at_contact_threshold_hz_per_m: float


def _crossing(gaps: np.ndarray, values: np.ndarray, level: float) -> float:
    """Gap where increasing ``values`` (over increasing ``gaps``) cross ``level``; nan outside."""
    if not values[0] <= level <= values[-1]:
        return math.nan
    return float(np.interp(level, values, gaps))


def curve_landmarks(p: ProbeParams, table: DeltaFTable | None = None) -> CurveLandmarks:
    """Locate detection, contact threshold, inflection, crash limit and minimum on Delta-f(d).

    Parameters
    ----------
    p : ProbeParams
    table : DeltaFTable, optional
        Default: ``delta_f_table(p)``.

    Returns
    -------
    CurveLandmarks

    Raises
    ------
    ModelFileError
        Delta-f(d) is not monotonic between its minimum and the end of the
        table: the thresholds of the file would be met more than once.
    """
    tbl = table if table is not None else delta_f_table(p)
    v, gaps, step = tbl.values_hz, tbl.gaps_m, tbl.step_m
    i_min = int(np.argmin(v))
    branch_v, branch_d = v[i_min:], gaps[i_min:]
    # Far out the increments are tiny (1e-8 Hz per step at 2 um); only a real decrease counts.
    falling = np.diff(branch_v) < -1e-12 * np.abs(branch_v).max()
    if falling.any():
        bad = gaps[i_min + int(np.argmax(falling))]
        raise ModelFileError(
            f"{p.name}: Delta-f(d) is not monotonic above its minimum (at d = {bad:.4g} m); "
            "the thresholds would be met more than once"
        )
    slope = np.gradient(v, step)
    # The inflection is the steepest point of the branch. It sits where periodic contact starts: the
    # force's derivative jumps there, so Delta-f's slope has a cusp and its second derivative changes
    # sign through a singularity. A grid point next to a cusp is off by up to half a step in gap (0.03
    # Hz here); the steepest table segment brackets the cusp, so its midpoint is the estimate.
    i_inf = i_min + int(np.argmax(np.diff(branch_v)))
    d_thr = _crossing(branch_d, branch_v, p.contact_threshold_hz)
    below = np.nonzero(v[: i_min + 1] >= 0.0)[0]
    if below.size:
        i0 = int(below[-1])
        d_rep = float(np.interp(0.0, [v[i0 + 1], v[i0]], [gaps[i0 + 1], gaps[i0]]))
    else:
        d_rep = math.nan
    return CurveLandmarks(
        periodic_contact_gap_m=p.periodic_contact_gap_m,
        detection_gap_m=_crossing(branch_d, branch_v, p.detection_hz),
        contact_threshold_gap_m=d_thr,
        inflection_gap_m=float(gaps[i_inf] + 0.5 * step),
        inflection_hz=float(0.5 * (v[i_inf] + v[i_inf + 1])),
        crash_gap_m=_crossing(branch_d, branch_v, p.crash_limit_hz),
        minimum_gap_m=float(gaps[i_min]),
        minimum_hz=float(v[i_min]),
        repulsive_gap_m=d_rep,
        slope_at_contact_threshold_hz_per_m=float(np.interp(d_thr, gaps, slope)) if math.isfinite(d_thr) else math.nan,
    )


def inflection_point(p: ProbeParams, table: DeltaFTable | None = None) -> tuple[float, float]:
    """Inflection of Delta-f(d): the boundary between free space and periodic contact (paper Fig. 17).

    Parameters
    ----------
    p : ProbeParams
    table : DeltaFTable, optional
        Default: ``delta_f_table(p)``.

    Returns
    -------
    d_m : float
        Gap of the inflection, m (to the table's step; it coincides with
        ``A + a0``, where the oscillation starts touching the sample).
    delta_f_hz : float
        Delta-f there, Hz (paper: -0.8 Hz).
    """
    marks = curve_landmarks(p, table)
    return marks.inflection_gap_m, marks.inflection_hz


def check_thresholds(p: ProbeParams, marks: CurveLandmarks) -> None:
    """Check the file's thresholds against its own curve.

    Detection and contact threshold must be met in free space (above the
    inflection), the crash limit between the inflection and the minimum
    (beyond the free-space/periodic-contact boundary, before hard contact),
    and the global abort only in hard contact.

    Parameters
    ----------
    p : ProbeParams
    marks : CurveLandmarks
        From :func:`curve_landmarks` for ``p``.

    Raises
    ------
    ModelFileError
        Naming every threshold that is out of place.
    """
    problems = []
    if not math.isfinite(marks.detection_gap_m):
        problems.append(f"detection_hz = {p.detection_hz} Hz is never reached above the inflection")
    if not p.contact_threshold_hz > marks.inflection_hz:
        problems.append(
            f"contact_threshold_hz = {p.contact_threshold_hz} Hz must lie above the inflection "
            f"({marks.inflection_hz:.3g} Hz): it is meant to trip before periodic contact"
        )
    if not marks.inflection_hz > p.crash_limit_hz > marks.minimum_hz:
        problems.append(
            f"crash_limit_hz = {p.crash_limit_hz} Hz must lie between the inflection ({marks.inflection_hz:.3g} Hz) "
            f"and the minimum ({marks.minimum_hz:.3g} Hz) of Delta-f"
        )
    if not -p.abort_abs_hz < marks.minimum_hz:
        problems.append(f"abort_abs_hz = {p.abort_abs_hz} Hz would trip before the minimum of Delta-f")
    if problems:
        raise ModelFileError(f"{p.name}: " + "; ".join(problems))


def force_region(d: float, p: ProbeParams, table: DeltaFTable | None = None) -> ForceRegion:
    """Interaction region at a gap ``d`` (for the UI's colour).

    Parameters
    ----------
    d : float
        Gap, m.
    p : ProbeParams
    table : DeltaFTable, optional
        Read Delta-f from the table instead of integrating it (faster).

    Returns
    -------
    {"free", "attractive", "contact"}
        ``"contact"`` when the oscillation touches the sample (``d < A + a0``)
        or Delta-f is at or beyond the contact threshold (the paper's
        supervisor considers the tip in contact from -0.4 Hz on, Section
        VII-A); otherwise ``"attractive"`` when Delta-f is at or beyond the
        detection level; otherwise ``"free"``. On the monotonic free branch
        this gives three intervals: free above the detection gap, attractive
        down to the contact-threshold gap, contact below it.

    Examples
    --------
    >>> p = load_probe()
    >>> [force_region(d, p) for d in (500e-9, 50e-9, 21e-9, 10e-9)]
    ['free', 'attractive', 'contact', 'contact']
    """
    d = float(d)
    if not math.isfinite(d):
        raise ValueError(f"the gap must be finite, got {d}")
    if d < p.periodic_contact_gap_m:
        return "contact"
    df = table.lookup(d) if table is not None else delta_f_of_gap(d, p)
    if df <= p.contact_threshold_hz:
        return "contact"
    if df <= p.detection_hz:
        return "attractive"
    return "free"
