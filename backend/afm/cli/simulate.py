"""``afm simulate`` and ``afm sweep``: protocols and characterisation sweeps on the simulated AFM.

``afm simulate PROTOCOL --out DIR`` writes, per model, ``run-NNN.csv``:
comment lines (``# afm simulate: protocol ...; final state ...``, ``# model:
...``, ``# units: ...``), then the header ``time_s, z_ref_m, z_m, delta_f_hz,
u_v, controller, phase, z_true_m, gap_m, coarse_m`` (SI units; ``z_m`` is the
measured position, ``z_true_m`` and ``gap_m`` what only a simulator knows;
``controller`` is c1, c2 or force) and one row per recorded sample; then
``summary.json`` (every run's switches, per-phase step metrics, Delta-f
margin, the margin to the sample ``min_true_gap_m``, ``touch_gap_m``,
``margin_m``, ``touched``, where the stage ended (``end_state``,
``retracted``), events; over the runs the spread (min/median/max) of the
detection time, min true gap, margin and switch jump) and, with
``--report``, ``positions.png`` (paper Fig. 13). With ``--models grid`` or
``montecarlo:N`` run i has its own noise seed,
:func:`afm.plans.runs.run_seed` of the settings' seed and i (a
single nominal run uses the settings' seed).
``afm sweep`` writes the approach/retract CSV of
:func:`afm_shared.sweep_csv.write_sweep_csv`.

Exit status: 0 every run completed; 1 a run ran but failed (diverged, or ended
in a safety fault such as the crash limit; a landing or sweep that did not
complete); 2 bad input, refused before anything runs.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from afm.cli import check_output_file, in_option_names
from afm.cli.progress import ProgressPrinter
from afm.errors import AFMError, RunIncomplete


def register(sub) -> None:
    p = sub.add_parser("simulate", help="run a protocol on the simulated AFM (one model, the grid or Monte-Carlo)")
    p.add_argument("protocol", help="protocol-i, protocol-ii, protocol-iii, or a protocol file (JSON)")
    p.add_argument("--design", type=Path, help="design document (default: the bundled paper design)")
    p.add_argument("--models", default="nominal", help="nominal | grid | montecarlo:N (default nominal)")
    p.add_argument("--seed", type=int, default=0, help="seed of the Monte-Carlo draw")
    p.add_argument("--sim", type=Path, help="simulation settings, afm-sim/1 (default: every effect on)")
    p.add_argument("--linear", action="store_true", help="every nonlinear effect off (the paper's Fig. 13 setting)")
    p.add_argument("--no-compensators", action="store_true", help="switch without the bumpless compensators")
    p.add_argument("--decimation", type=int, default=10, help="write one sample in N to the CSV (default 10)")
    p.add_argument("--max-time", type=float, help="limit of simulated time per run, s")
    p.add_argument("--report", action="store_true", help="also write positions.png (like the paper's Fig. 13)")
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run_simulate_cmd)

    s = sub.add_parser("sweep", help="land on the simulated AFM and record one force-distance characterisation")
    s.add_argument("--design", type=Path, help="design document (default: the bundled paper design)")
    s.add_argument("--omega", type=float, help="angular frequency of the sine, rad/s")
    s.add_argument("--amplitude", type=float, help="sine amplitude A, m (the reference spans 2A); or --range")
    s.add_argument("--range", type=float, dest="range_m", help="peak-to-peak range 2A of the sine, m; or --amplitude")
    s.add_argument("--cycles", type=int, default=3, help="number of cycles (default 3)")
    s.add_argument(
        "--center",
        type=float,
        help="centre of the sine, m (default: top of the sine at the contact threshold found by the landing)",
    )
    s.add_argument("--sim", type=Path, help="simulation settings, afm-sim/1")
    s.add_argument("--seed", type=int, help="seed of the simulated noise (default: the settings' seed)")
    s.add_argument("--out", type=Path, help="CSV file to write (required unless --paper-fig19)")
    s.add_argument(
        "--report",
        type=Path,
        metavar="DIR",
        help="also write DIR/sweep.png (Delta-f against z, both branches, like Fig. 19) and DIR/sweep.json",
    )
    s.add_argument(
        "--paper-fig19",
        action="store_true",
        help="run the six sweeps of Fig. 19 (ranges 1 um, 200 nm, 150 nm at 0.5 and 5 rad/s) into --report DIR",
    )
    s.set_defaults(run=run_sweep_cmd)


def _models(spec: str, design, seed: int):
    from afm.design.document import model_from_doc, models_from_doc
    from afm.model.grid import sample_box

    if spec == "nominal":
        return [model_from_doc(design.c2.nominal)]
    if spec == "grid":
        return list(models_from_doc(design))
    if spec.startswith("montecarlo:"):
        try:
            n = int(spec.split(":", 1)[1])
        except ValueError:
            raise AFMError(f"--models {spec!r}: expected montecarlo:N with an integer N") from None
        if not 1 <= n <= 100000:
            raise AFMError(f"--models montecarlo:N needs 1 <= N <= 100000, got {n}")
        return list(sample_box(design.actuator, n, seed))
    raise AFMError(f"--models must be nominal, grid or montecarlo:N, got {spec!r}")


def run_simulate_cmd(args) -> int:
    import numpy as np

    from afm.design import load_design
    from afm.plans import load_plan
    from afm.plans.runs import config_for_run, run_plan, write_run_csv
    from afm.plans.summary import spreads
    from afm.simulation.config import load_sim_config

    if args.decimation < 1 or args.decimation > 10000:
        raise AFMError(f"--decimation must be between 1 and 10000, got {args.decimation}")
    if args.max_time is not None and not (0 < args.max_time <= 1e5):
        raise AFMError(f"--max-time must be a positive number of seconds, got {args.max_time}")
    if args.seed < 0:
        raise AFMError(f"--seed must be >= 0, got {args.seed}")
    if args.out.exists() and not args.out.is_dir():
        raise AFMError(f"--out {args.out} exists and is not a folder")
    protocol = load_plan(args.protocol)
    design = load_design(args.design)
    protocol.check_travel(design.actuator.limits.fine_travel_m)
    config = load_sim_config(args.sim)
    if args.linear:
        config = config.linear()
    models = _models(args.models, design, args.seed)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AFMError(f"cannot create the output folder {args.out}: {exc}") from None
    progress = ProgressPrinter(args.quiet, interval_s=0.0)
    runs, results = [], []
    t0 = time.perf_counter()
    status = 0
    for i, model in enumerate(models):
        run_config = config if args.models == "nominal" else config_for_run(config, i)
        res, summary = run_plan(
            design,
            protocol,
            model,
            run_config,
            compensators=not args.no_compensators,
            decimation=args.decimation,
            max_time_s=args.max_time,
        )
        csv = args.out / f"run-{i:03d}.csv"
        write_run_csv(csv, res, model)
        summary["model"] = {
            "index": i,
            "label": model.label(),
            "fundamental_hz": model.fundamental_hz,
            "static_gain_m_per_v": model.static_gain_m_per_v,
            "delay_s": model.delay_s,
        }
        summary["seed"] = run_config.seed
        summary["csv"] = csv.name
        runs.append(summary)
        results.append(res)
        if summary["final_state"] in ("diverged", "fault"):
            status = 1
        progress(
            (i + 1) / len(models),
            f"{model.label()}: {summary['final_state']}, max switch jump {summary['max_switch_jump_v'] * 1e3:.2f} mV",
        )
    agg = {
        "protocol": protocol.name,
        "design": design.name,
        "models": args.models,
        "n_runs": len(runs),
        "wall_time_s": time.perf_counter() - t0,
        "max_switch_jump_v": max(r["max_switch_jump_v"] for r in runs),
        "crash_limit_crossed_in_any_run": any(r["crash_limit_crossed"] for r in runs),
        "final_states": {s: sum(r["final_state"] == s for r in runs) for s in {r["final_state"] for r in runs}},
        "min_delta_f_hz": float(np.min([r["min_delta_f_hz"] for r in runs])),
        "base_seed": config.seed,
        "n_touched": sum(r["touched"] for r in runs),
        "n_not_retracted": sum(r["retracted"] is False for r in runs),
        "spread": spreads(runs),
        "runs": runs,
    }
    (args.out / "summary.json").write_text(json.dumps(agg, indent=1, allow_nan=False))
    if args.report:
        from afm.plans.runs import positions_figure

        positions_figure(results, args.out / "positions.png", protocol.name)
    print(
        f"{len(runs)} run(s) of {protocol.name} in {agg['wall_time_s']:.1f} s: states {agg['final_states']}; "
        f"largest switch jump {agg['max_switch_jump_v'] * 1e3:.2f} mV; crash limit crossed: "
        f"{agg['crash_limit_crossed_in_any_run']}; results in {args.out}"
    )
    sp = agg["spread"]
    if sp["min_true_gap_m"] is not None:
        det = sp["detection_time_s"]
        if det is None:
            det_txt = "none"
        else:  # ms below a second, s beyond (a woodpecker approach takes minutes: not "777982.9 ms")
            scale, unit, digits = (1e3, "ms", 1) if det["max"] < 1.0 else (1.0, "s", 2)
            det_txt = "/".join(f"{det[k] * scale:.{digits}f}" for k in ("min", "median", "max")) + f" {unit}"
        g, m = sp["min_true_gap_m"], sp["margin_m"]
        print(
            f"over the runs (min/median/max): detection {det_txt}; min true gap {g['min'] * 1e9:.2f}/"
            f"{g['median'] * 1e9:.2f}/{g['max'] * 1e9:.2f} nm; margin to the touch gap "
            f"({runs[0]['touch_gap_m'] * 1e9:.3f} nm) {m['min'] * 1e9:.2f}/{m['median'] * 1e9:.2f}/"
            f"{m['max'] * 1e9:.2f} nm; touched in {agg['n_touched']} run(s)"
        )
    for r in runs:
        if r["final_state"] in ("diverged", "fault"):
            print(f"afm simulate: run {r['model']['index']} ({r['model']['label']}): {r['message']}", file=sys.stderr)
    return status


#: cycles of each --paper-fig19 sweep: ~25 s at 0.5 rad/s, ~12.6 s at 5 rad/s
FIG19_CYCLES = {0.5: 2, 5.0: 10}
#: --paper-fig19: the simulated sample starts this far from the retracted tip, so that the -0.4 Hz point lies
#: ~1.13 um out on the 1.5 um fine travel and the 1 um range fits below it (the default 1 um puts it at 0.98 um)
FIG19_INITIAL_GAP_M = 1.15e-6


#: the sweep request's fields and the options of ``afm sweep`` that give them (its messages name the options)
SWEEP_OPTIONS = {
    "omega_rad_s": "--omega", "amplitude_m": "--amplitude", "range_m": "--range", "cycles": "--cycles",
    "center_m": "--center",
}  # fmt: skip


def _sweep_request(omega, amplitude, range_m, cycles, center, options=SWEEP_OPTIONS):
    from pydantic import ValidationError

    from afm.documents import format_validation_error
    from afm_shared.schemas import SweepRequest

    raw = {"omega_rad_s": omega, "amplitude_m": amplitude, "range_m": range_m, "cycles": cycles, "center_m": center}
    try:
        return SweepRequest(**{k: v for k, v in raw.items() if v is not None})
    except ValidationError as exc:
        raise AFMError(in_option_names(format_validation_error(exc, root="the sweep"), options)) from None


def run_sweep_cmd(args) -> int:
    from afm.design import load_design
    from afm.plans.plan import PlanError
    from afm.plans.sweep import (
        FIG19_OMEGAS_RAD_S,
        FIG19_RANGES_M,
        fig19_figure,
        land_and_run_sweep,
    )
    from afm.simulation.config import load_sim_config
    from afm.simulation.engine import SimulationDiverged

    if args.seed is not None and args.seed < 0:
        raise AFMError(f"--seed must be >= 0, got {args.seed}")
    if args.paper_fig19:
        if args.report is None:
            raise AFMError("--paper-fig19 writes its figure, JSON and CSVs into --report DIR: give --report")
        if args.amplitude is not None or args.range_m is not None or args.omega is not None:
            raise AFMError("--paper-fig19 sets the sizes and speeds itself: leave out --omega, --amplitude, --range")
        options = {"center_m": "--center"}  # the sizes and speeds are the paper's, not options given
        reqs = [
            _sweep_request(w, None, r, FIG19_CYCLES[w], args.center, options)
            for w in FIG19_OMEGAS_RAD_S
            for r in FIG19_RANGES_M
        ]
    else:
        if args.omega is None:
            raise AFMError("--omega is required (or --paper-fig19)")
        if args.out is None:
            raise AFMError("--out is required (or --paper-fig19 with --report DIR)")
        options = SWEEP_OPTIONS
        reqs = [_sweep_request(args.omega, args.amplitude, args.range_m, args.cycles, args.center)]
    check_output_file(args.out)
    if args.report is not None and args.report.exists() and not args.report.is_dir():
        raise AFMError(f"--report {args.report} exists and is not a folder")
    design = load_design(args.design)
    config = load_sim_config(args.sim)
    if args.seed is not None:
        config = config.model_copy(update={"seed": args.seed})
    if args.paper_fig19:
        config = config.model_copy(
            update={"sample": config.sample.model_copy(update={"initial_gap_m": FIG19_INITIAL_GAP_M})}
        )
    if args.report is not None:
        try:
            args.report.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise AFMError(f"cannot create the report folder {args.report}: {exc}") from None
    runs = []
    for req in reqs:
        try:
            run = land_and_run_sweep(design, req, config)
        except (RunIncomplete, SimulationDiverged) as exc:  # it ran, and failed: not a bad input
            print(f"afm sweep: {exc}", file=sys.stderr)
            return 1
        except PlanError as exc:  # a size that does not fit where the tip landed: named as the user gave it
            raise PlanError(in_option_names(str(exc), options)) from None
        runs.append(run)
        h = run.hysteresis
        print(
            f"sweep of {req.cycles} cycle(s) at {req.omega_rad_s:g} rad/s, amplitude {req.amplitude_m * 1e9:.0f} nm "
            f"(range {req.peak_to_peak_m * 1e9:.0f} nm): {run.columns['time_s'].size} samples, steepest slope "
            f"{run.max_slope_hz_per_m:.3g} Hz/m, loop area {run.loop_area_hz_m:.3g} Hz m, branch separation "
            f"{h.separation_hz * 1e3:.1f} mHz = {h.separation_sigma:.2f} sigma of the {h.noise_std_hz * 1e3:.1f} mHz "
            f"free-space noise (the PLL's lag predicts {h.lag_separation_hz * 1e3:.1f} mHz = "
            f"{h.lag_separation_sigma:.2f} sigma); margin to touching {run.margin_m * 1e9:.2f} nm"
        )
    if args.out is not None and not args.paper_fig19:
        args.out.write_text(runs[0].text)
        print(f"written to {args.out}")
    if args.report is not None:
        name = "fig19" if args.paper_fig19 else "sweep"
        entries = []
        for r in runs:
            e = r.report()
            if args.paper_fig19:
                csv = args.report / f"sweep-{e['omega_rad_s']:g}rad-{e['range_m'] * 1e9:.0f}nm.csv"
                csv.write_text(r.text)
                e["csv"] = csv.name
            entries.append(e)
        fig19_figure(runs, args.report / f"{name}.png")
        doc = {
            "format": "afm-sweep-report/1",
            "design": design.name,
            "figure": f"{name}.png",
            "size_convention": "range_m is the peak-to-peak range 2A (the paper's 'range displacement'); "
            "amplitude_m the sine amplitude A",
            "separation_definition": "largest approach - retract difference of the branch means in z bins of one "
            "detrended sweep, divided by the std of Delta-f about its branch means over the farthest 30 % of z",
            "lag_separation_definition": "the separation a pure delay of the PLL's DC lag predicts: "
            "2 |dDelta-f/dz| |v| lag, from the mean curve's slope and mean speed per bin, largest over those bins",
            "sweeps": entries,
        }
        (args.report / f"{name}.json").write_text(json.dumps(doc, indent=1, allow_nan=False))
        print(f"report: {args.report / (name + '.png')}, {args.report / (name + '.json')}")
    return 0
