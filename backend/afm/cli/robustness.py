"""``afm robustness``: the Monte-Carlo robustness report of a design, on a Dask cluster or locally."""

from __future__ import annotations

import json
import time
from pathlib import Path

from afm.children import MAX_WORKERS
from afm.errors import AFMError


def register(sub) -> None:
    p = sub.add_parser("robustness", help="robustness report: Monte-Carlo, box limits, beyond the box (Dask)")
    p.add_argument("--design", type=Path, help="design document (default: the bundled paper design)")
    p.add_argument("--n", type=int, default=1000, help="random models in the box, and as many beyond it (default 1000)")
    p.add_argument("--seed", type=int, default=1, help="seed of the draw and of the simulations (default 1)")
    p.add_argument("--widen", type=float, default=0.2, help="'beyond the box': widen each range by this fraction")
    p.add_argument("--no-hybrid", action="store_true", help="linear analysis only (no Protocol I and landing runs)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="an existing Dask scheduler")
    where.add_argument("--local", action="store_true", help="no Dask: compute in this process")
    p.add_argument("--workers", type=int, default=2, help="workers of the local Dask cluster (default 2)")
    p.add_argument("--out", type=Path, required=True, help="output folder: report.md, study.json, PNG histograms")
    p.set_defaults(run=run_robustness_cmd)


def run_robustness_cmd(args) -> int:
    from afm.design import load_design
    from afm.studies.robustness import dask_map, histograms, local_map, report_markdown, run_study

    if not 1 <= args.n <= 10_000_000:
        raise AFMError(f"--n must be between 1 and 10000000, got {args.n}")
    if not 0 <= args.widen <= 5:
        raise AFMError(f"--widen must be between 0 and 5, got {args.widen}")
    if not 1 <= args.workers <= MAX_WORKERS:
        raise AFMError(f"--workers must be between 1 and {MAX_WORKERS}, got {args.workers}")
    if args.scheduler is not None and not args.scheduler.startswith("tcp://"):
        raise AFMError(f"--scheduler must look like tcp://HOST:PORT, got {args.scheduler!r}")
    doc = load_design(args.design)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.local:
        study = run_study(doc, args.n, args.seed, widen=args.widen, hybrid=not args.no_hybrid, mapper=local_map)
        where = "this process"
    else:
        from distributed import Client, LocalCluster

        if args.scheduler:
            try:
                client = Client(args.scheduler, timeout=10)
            except OSError as exc:
                raise AFMError(f"cannot reach the Dask scheduler {args.scheduler}: {exc}") from None
            cluster = None
            where = args.scheduler
        else:
            cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True, dashboard_address=None)
            client = Client(cluster)
            where = f"a local Dask cluster of {args.workers} worker(s)"
        try:
            study = run_study(
                doc, args.n, args.seed, widen=args.widen, hybrid=not args.no_hybrid, mapper=dask_map(client)
            )
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    elapsed = time.perf_counter() - t0
    study["wall_time_s"] = elapsed
    study["computed_on"] = where
    (args.out / "study.json").write_text(json.dumps(study, allow_nan=False))
    histograms(study, args.out)
    (args.out / "report.md").write_text(report_markdown(study))
    n_models = sum(len(v) for v in study["models"].values())
    print(f"{n_models} models in {elapsed:.1f} s on {where}; report in {args.out / 'report.md'}")
    for name, s in study["summary"].items():
        print(
            f"{name}: "
            + "; ".join(f"{c} {v['fraction_pass'] * 100:.1f} % in spec" for c, v in s.items() if "fraction_pass" in v)
        )
    return 0
