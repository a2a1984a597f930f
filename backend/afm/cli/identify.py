"""``afm identify``: the actuator model (``afm-actuator/1``) of a lab's own stage, from its measurement records."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from afm.cli import check_output_file
from afm.errors import AFMError


def register(sub) -> None:
    p = sub.add_parser(
        "identify",
        help="identify the actuator (modes, delay, static-gain range) from measurement records",
        description="Fit the actuator model the robust synthesis designs on from records in afm-record-csv/1 "
        "(time_s, u_v, z_m): dynamics records (small-signal excitation) give the modes and the delay, hysteresis "
        "records (quasi-static sweeps) the static gain's range. --target runs the identification experiments on the "
        "instrument and fits their records; docs/identification.md explains the method.",
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--from", dest="records", type=Path, nargs="+", metavar="CSV", help="records")
    source.add_argument(
        "--target",
        metavar="TARGET",
        help="run the experiments (the 'identification' plan) on 'sim' (the simulated AFM, --sim for its settings) "
        "or tcp://HOST:PORT (a board or afm target-emulator) with the tip retracted",
    )
    p.add_argument("--sim", type=Path, metavar="FILE", help="with --target sim: simulation settings (afm-sim/1)")
    p.add_argument(
        "--records-dir", type=Path, metavar="DIR", help="with --target: keep the experiments' records here (CSV)"
    )
    p.add_argument(
        "--stage",
        default="stage 1",
        help="with --target: the stage's name in the records (runs on several stages of one reference: one name each, "
        "then afm identify --from all their records)",
    )
    p.add_argument("--out", type=Path, required=True, help="write the identified actuator model (JSON) here")
    p.add_argument("--base", type=Path, help="actuator file the limits (amplifier, travel, encoder) come from")
    p.add_argument("--modes", type=int, default=3, help="modes to fit in each dynamics record (default 3)")
    p.add_argument("--name", help="name of the identified model")
    p.add_argument("--report", type=Path, metavar="DIR", help="write the evidence: evidence.json and PNG figures")
    p.set_defaults(run=run_identify)

    v = sub.add_parser(
        "validate",
        help="close a design's loops on the measured responses of identification records",
        description="For each dynamics record (afm-record-csv/1) and each of the design's controllers c1 and c2: the "
        "smallest distance of the loop from -1 over the record's measured band, on the measured response and on the "
        "fitted model. A measured distance well below the model's says the model overstates the robustness.",
    )
    v.add_argument("design", type=Path, help="design document (from afm design)")
    v.add_argument("--from", dest="records", type=Path, nargs="+", required=True, metavar="CSV", help="records")
    v.add_argument("--out", type=Path, help="write the comparison (JSON) here")
    v.set_defaults(run=run_validate)


def run_identify(args) -> int:
    from afm.identification import identify, read_records
    from afm.model.actuator import load_actuator

    if not 1 <= args.modes <= 10:
        raise AFMError(f"--modes must be between 1 and 10, got {args.modes}")
    check_output_file(args.out)
    base = load_actuator(args.base)
    if args.target is None:
        records = read_records(args.records)
    else:
        records = _run_experiments(args)
    t0 = time.perf_counter()
    result = identify(records, base, n_modes=args.modes, name=args.name)
    if args.target is not None:
        print(f"fit: {time.perf_counter() - t0:.1f} s")
    a = result.actuator
    args.out.write_text(json.dumps(a.model_dump(mode="json"), indent=2) + "\n")
    fs = ", ".join(f"{x.name} {x.fundamental_hz:.1f} Hz" for x in a.actuators)
    print(f"stages: {fs}")
    for i, m in enumerate(a.modes, 1):
        print(f"mode {i}: ratio {m.frequency_ratio:.3f}, damping {m.damping_ratio:.4f}, participation "
              f"{m.participation:.3f}")  # fmt: skip
    g, d = a.static_gain_m_per_v, a.delay_s
    print(f"static gain {g.min * 1e9:.2f} .. {g.max * 1e9:.2f} nm/V; delay {d.min * 1e6:.1f} .. {d.max * 1e6:.1f} us")
    for note in result.notes:
        print(f"note: {note}")
    if args.report is not None:
        from afm.identification.report import write_report

        args.report.mkdir(parents=True, exist_ok=True)
        write_report(result, args.report)
        print(f"evidence: {args.report / 'evidence.json'} and figures")
    print(f"wrote {args.out}")
    return 0


def _run_experiments(args) -> list:
    """The identification plan on the named target; its records (kept in ``--records-dir`` if given)."""
    from afm.design import load_design
    from afm.identification.experiments import run_on_simulator, run_on_target
    from afm.service.settings import SettingsError, parse_target

    if args.sim is not None and args.target != "sim":
        raise AFMError("--sim goes with --target sim (a hardware target has its own instrument)")
    if not args.stage.strip() or len(args.stage) > 64 or not args.stage.isprintable():
        raise AFMError(f"--stage must be a name of 1 to 64 printable characters, got {args.stage!r}")
    if args.records_dir is not None and args.records_dir.exists() and not args.records_dir.is_dir():
        raise AFMError(f"--records-dir {args.records_dir} exists and is not a folder")
    try:
        spec = parse_target(args.target)
    except SettingsError as exc:
        raise AFMError(f"--target: {exc}") from None
    folder = args.records_dir or Path(tempfile.mkdtemp(prefix="afm-identify-"))
    design = load_design()
    t0 = time.perf_counter()
    if spec.kind == "sim":
        from afm.simulation.config import load_sim_config

        records, run_s = run_on_simulator(load_sim_config(args.sim), design, folder, args.stage)
    else:
        from afm.targets.remote import RemoteTarget

        target = RemoteTarget(spec.host, spec.port, design, "paper-default")
        target.start()
        try:
            deadline = time.monotonic() + 30.0
            while not target.online:
                if time.monotonic() > deadline:
                    raise AFMError(f"the target at {spec.address} did not come online in 30 s: {target.last_error}")
                time.sleep(0.05)
            records, run_s = run_on_target(target, folder, args.stage)
        finally:
            target.stop()
    print(f"experiments: {run_s:.1f} s on the instrument ({time.perf_counter() - t0:.1f} s here); records in {folder}")
    return records


def run_validate(args) -> int:
    import dataclasses

    from afm.design import load_design
    from afm.design.document import controller_from_doc
    from afm.identification import read_records
    from afm.identification.validation import validate_on_records

    check_output_file(args.out)
    doc = load_design(args.design)
    records = read_records(args.records)
    checks = validate_on_records({n: controller_from_doc(getattr(doc, n)) for n in ("c1", "c2")}, records)
    for c in checks:
        print(c.line())
    if args.out is not None:
        rows = [dataclasses.asdict(c) | {"overstated": c.overstated} for c in checks]
        args.out.write_text(json.dumps({"design": doc.name, "loops": rows}, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0
