"""``afm design`` and ``afm analyze``."""

from __future__ import annotations

import json
import time
from pathlib import Path

from afm.children import MAX_WORKERS, usable_cores
from afm.cli import check_output_file
from afm.cli.progress import ProgressPrinter
from afm.errors import AFMError


def register(sub) -> None:
    p = sub.add_parser("design", help="synthesise the hybrid controller and write its design document")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--preset", help="a bundled spec: paper")
    src.add_argument("--spec", type=Path, help="a design spec file (JSON, format afm-design-spec/1)")
    p.add_argument(
        "--actuator",
        type=Path,
        metavar="FILE",
        help="design on this actuator model (afm-actuator/1, e.g. from afm identify) instead of the spec's",
    )
    p.add_argument("--out", type=Path, help="write the design document (JSON) here")
    p.add_argument("--report", type=Path, metavar="DIR", help="write PNG figures (pole maps, step responses)")
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="processes for the synthesis (default: the cores this process may use): with 2 or more, c2 is "
        "synthesised beside c1 and they share the scoring of their candidates; the design does not depend on it",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(run=run_design_cmd)

    a = sub.add_parser("analyze", help="Monte-Carlo analysis of a design on random models of the box")
    a.add_argument("design", type=Path, help="design document (from afm design)")
    a.add_argument("--montecarlo", type=int, required=True, metavar="N", help="number of random models")
    a.add_argument("--seed", type=int, default=0, help="seed of the model draw (default 0)")
    a.add_argument(
        "--widen", type=float, default=0.0, help="widen the box by this fraction on each side (0.2 = 20 %% beyond)"
    )
    a.add_argument("--out", type=Path, required=True, help="write the Monte-Carlo document (JSON) here")
    a.set_defaults(run=run_analyze_cmd)


def run_design_cmd(args) -> int:
    from afm.design import load_preset, load_spec, run_design, save_design
    from afm.design.report import write_report
    from afm.design.spec import on_actuator_file

    workers = usable_cores() if args.workers is None else args.workers
    if not 1 <= workers <= MAX_WORKERS:
        raise AFMError(f"--workers must be between 1 and {MAX_WORKERS}, got {workers}")
    check_output_file(args.out)
    spec = load_preset(args.preset) if args.preset else load_spec(args.spec)
    if args.actuator is not None:
        spec = on_actuator_file(spec, args.actuator)
    t0 = time.perf_counter()
    doc = run_design(spec, workers=workers, progress=ProgressPrinter(args.quiet)).to_document()
    elapsed = time.perf_counter() - t0
    print("\n".join(doc.summary))
    print(f"synthesis and analysis took {elapsed:.1f} s ({workers} process{'es' if workers > 1 else ''})")
    if args.out:
        save_design(doc, args.out)
        print(f"design written to {args.out}")
    if args.report:
        for p in write_report(doc, args.report):
            print(f"figure written to {p}")
    if not (doc.c1.meets_specs and doc.c2.meets_specs):
        print("WARNING: the design does not meet every specification on every model (see above)")
        return 1
    return 0


def run_analyze_cmd(args) -> int:
    from afm.design import load_design
    from afm.design.montecarlo import monte_carlo

    if args.montecarlo < 1 or args.montecarlo > 1_000_000:
        raise AFMError(f"--montecarlo must be between 1 and 1000000, got {args.montecarlo}")
    if not (0 <= args.widen <= 10):
        raise AFMError(f"--widen must be between 0 and 10, got {args.widen}")
    check_output_file(args.out)
    doc = load_design(args.design)
    mc = monte_carlo(doc, args.montecarlo, args.seed, args.widen)
    args.out.write_text(json.dumps(mc, allow_nan=False))
    for name, s in mc["summary"].items():
        print(
            f"{name}: {s['fraction_stable'] * 100:.1f} % stable, {s['fraction_pass'] * 100:.1f} % meet every spec "
            f"(overshoot {s['fraction_overshoot_ok'] * 100:.1f} %, settling {s['fraction_settling_ok'] * 100:.1f} %, "
            f"voltage {s['fraction_voltage_ok'] * 100:.1f} %)"
        )
    print(f"{mc['n_models']} models (seed {args.seed}, widen {args.widen:g}) written to {args.out}")
    return 0
