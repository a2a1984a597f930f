"""The identification experiments the product runs on its own instrument, and the records they give.

The experiments are a plan like the landings (``identification``,
``data/protocols/experiments/identification.json``), run from the retracted state:

1. ``clearance``: controller 1 extends the fine stage slowly over the
   experiments' whole range while the probe watches; a force detected there
   means the sample is within that range (``too-close``: the plan withdraws,
   and :func:`records_from_samples` refuses to fit anything and says to
   withdraw the coarse stage first);
2. ``dynamics``: controller 1 holds an offset while a random-phase multisine
   (a plan's ``excitation``) is added to its voltage: the small-signal
   record for the modes and the delay;
3. ``hysteresis-*``: slow ramps up and down between several extremes: the
   quasi-static record whose local slopes bound the static gain;
4. ``withdraw``: back to 0.

The loop's safety rules hold throughout (the crash guard, the travel and
voltage limits, the watchdogs) and a retract stops the experiments at once.
The records are cut from every sample the loop recorded in those phases (on
the simulator from the run's records, on a live target from its telemetry
ring, which receives every sample), written as ``afm-record-csv/1`` files
and read back with the checks a lab's own records get
(:func:`afm.identification.records.read_record`): a record with a gap,
saturation or no excitation is refused, never fitted.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from afm.identification.records import IdentificationError, Record, read_records, write_record

#: the bundled plan of the default experiment set
PLAN = "identification"
DYNAMICS_PHASE = "dynamics"
HYSTERESIS_PHASES = "hysteresis-"
TOO_CLOSE_PHASE = "too-close"
#: the hysteresis record keeps every 5th sample (10 kHz of a 50 kHz loop): its ramps are slow, and every 2 V slope
#: window still holds tens of samples
HYSTERESIS_DECIMATION = 5


def records_from_samples(
    time_s: np.ndarray,
    u_v: np.ndarray,
    z_m: np.ndarray,
    phase: np.ndarray,
    phase_names: list[str],
    folder: Path,
    *,
    stage: str = "stage 1",
    settle_s: float = 0.1,
) -> list[Record]:
    """The dynamics and hysteresis records of one run of the plan, written into ``folder`` and read back checked.

    Parameters
    ----------
    time_s, u_v, z_m, phase : ndarray
        Every sample of the run: time, applied voltage, measured position and
        the phase code (an index into ``phase_names``).
    phase_names : list of str
        The run's phases, as the loop numbers them.
    folder : Path
        Where ``dynamics.csv`` and ``hysteresis.csv`` go (the operator's evidence).
    settle_s : float
        Left out at the start of the dynamics record: the loop's transient
        when the excitation starts (its first period).

    Raises
    ------
    IdentificationError
        The plan found the sample within its range, or a record is missing,
        has a gap (samples lost on the way) or fails the record checks.
    """
    names = np.asarray(phase_names, dtype=object)
    codes = np.asarray(phase, dtype=np.int64)
    if (codes < 0).any() or (codes >= names.size).any():
        raise IdentificationError("the run's phase codes do not match its phase names")
    at = names[codes]
    if (at == TOO_CLOSE_PHASE).any():
        raise IdentificationError(
            "the probe felt the sample within the experiments' range (phase 'clearance'): nothing was excited; "
            "withdraw the coarse stage (or the sample) by at least the fine travel and run the experiments again"
        )
    folder.mkdir(parents=True, exist_ok=True)
    dyn = np.flatnonzero(at == DYNAMICS_PHASE)
    dyn = dyn[time_s[dyn] >= time_s[dyn[0]] + settle_s] if dyn.size else dyn
    hys = np.flatnonzero(np.char.startswith(at.astype(str), HYSTERESIS_PHASES))[::HYSTERESIS_DECIMATION]
    paths = []
    for experiment, idx in (("dynamics", dyn), ("hysteresis", hys)):
        if idx.size == 0:
            seen = ", ".join(dict.fromkeys(at.astype(str))) or "none"
            raise IdentificationError(
                f"the run has no {experiment} samples: the experiments did not complete "
                f"({time_s.size} samples, phases {seen})"
            )
        if np.any(np.diff(idx) != (HYSTERESIS_DECIMATION if experiment == "hysteresis" else 1)):
            raise IdentificationError(f"the {experiment} samples are not contiguous: the run was interrupted")
        paths.append(
            write_record(folder / f"{experiment}.csv", experiment, stage, time_s[idx], u_v[idx], z_m[idx],
                         source="the identification plan, run by the product on its instrument")
        )  # fmt: skip
    return read_records(paths)


def run_on_simulator(config, design, folder: Path, stage: str = "stage 1") -> tuple[list[Record], float]:
    """Run the plan on a simulator (as fast as it computes) and cut its records; returns them and the run's time (s).

    ``config`` is the simulated instrument (its hidden actuator is the truth), ``design`` the controllers,
    ``stage`` the name the records give the stage (runs on several stages of one reference are combined by it).
    """
    from afm.plans.plan import load_plan
    from afm.plans.supervisor import Supervisor
    from afm.simulation import kernel as kn
    from afm.simulation.engine import Simulator

    sim = Simulator(design, config=config)
    run = Supervisor(sim, load_plan(PLAN)).run()
    if run.state != "done":
        raise IdentificationError(f"the identification plan did not complete: {run.message}")
    r = run.records
    recs = records_from_samples(
        r[:, kn.C_T], r[:, kn.C_U], r[:, kn.C_Z], r[:, kn.C_PHASE], run.phase_names, folder, stage=stage
    )
    return recs, float(r[-1, kn.C_T] - r[0, kn.C_T])


def start_on_target(target) -> tuple[int, float]:
    """Start the plan on a live target (online, tip retracted).

    Returns the telemetry cursor to read its samples from and the loop time
    it started at: samples before it (from the cursor on) belong to what ran
    before, whose phase codes name other phases.

    Raises
    ------
    IdentificationError
        The target refused (the tip not retracted, offline): the message says why.
    """
    from afm.targets.target import CommandRefused, TargetOffline

    cursor = target.telemetry.head
    try:
        target.land(PLAN)
    except (CommandRefused, TargetOffline) as exc:
        raise IdentificationError(f"the target did not start the experiments: {exc}") from None
    return cursor, target.state().time_s  # the state as the command left it: the plan's first instant


def collect_from_target(
    target, started: tuple[int, float], folder: Path, stage: str = "stage 1", *, timeout_s: float = 120.0
) -> tuple[list[Record], float]:
    """Read every sample of a started run from the target's telemetry ring until the plan ends; cut its records.

    Returns the records and the run's time on the instrument (s).

    Raises
    ------
    IdentificationError
        The run faulted or was retracted before it completed, samples were lost, or it did not finish
        within ``timeout_s`` (then the tip is retracted).
    """
    from afm_shared.schemas.loop import TELEMETRY_COLUMNS

    ring = target.telemetry
    cursor, t_start = started
    blocks, lost = [], 0
    deadline = time.monotonic() + timeout_s
    while True:
        rows, cursor, dropped = ring.read(cursor)
        lost += dropped
        blocks.append(rows)
        st = target.state()
        if st.mode == "fault":
            raise IdentificationError(f"the experiments ended in a fault: {st.last_fault}")
        if st.mode == "retracted":  # every phase of the plan runs extended or withdrawing: retracted is its end
            break
        if time.monotonic() > deadline:
            target.retract("identification time limit")
            raise IdentificationError(f"the experiments did not finish within {timeout_s:g} s: retracted")
        time.sleep(0.02)
    rows, cursor, dropped = ring.read(cursor)  # what arrived with the last state
    lost += dropped
    data = np.vstack([*blocks, rows])
    if lost:
        raise IdentificationError(f"{lost} samples of the run were lost before they were read: run it again")
    col = {c: i for i, c in enumerate(TELEMETRY_COLUMNS)}
    names = st.phase_names
    data = data[(data[:, col["t_s"]] >= t_start) & (data[:, col["phase"]] < len(names))]
    recs = records_from_samples(
        data[:, col["t_s"]],
        data[:, col["u_v"]],
        data[:, col["z_m"]],
        data[:, col["phase"]],
        names,
        folder,
        stage=stage,
    )
    return recs, float(data[-1, col["t_s"]] - data[0, col["t_s"]])


def run_on_target(
    target, folder: Path, stage: str = "stage 1", *, timeout_s: float = 120.0
) -> tuple[list[Record], float]:
    """Run the plan on a live target (the simulated AFM or a board over ``afm-target/1``) and cut its records.

    :func:`start_on_target`, then :func:`collect_from_target`: every sample of
    the run read from the target's telemetry ring as it goes.
    """
    return collect_from_target(target, start_on_target(target), folder, stage, timeout_s=timeout_s)
