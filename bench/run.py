"""Run every benchmark and print one table. Results go to bench/results/*.json.

Usage: ``make bench`` (or ``python bench/run.py [--quick]``).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one-core figures

import bench_identification
import bench_security
import bench_service
import bench_simulation
import bench_studies
import bench_synthesis
import bench_ui
from common import RESULTS, machine

#: where the simulated loop ran in a telemetry scaling row (bench_service.scaling's ``loop``)
LOOP_WHERE = {"thread": "loop in the service's process", "process": "loop in its own process"}


def _row(name: str, r: dict) -> str:
    return f"| {name} | {r['median_s']:.4g} | {r['min_s']:.4g} | {r['max_s']:.4g} | {r['runs']} |"


def main() -> None:
    quick = "--quick" in sys.argv
    m = machine()
    out: list[str] = []
    say = out.append
    say(f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}; {time.strftime('%Y-%m-%d')}")
    say("")
    say("| benchmark | median (s) | min (s) | max (s) | runs |")
    say("|---|---|---|---|---|")
    s = bench_synthesis.main(quick)
    n = s["paper_preset_workers"]
    say(
        _row(
            f"paper preset end to end (c1, c2, Cp1, Cp2, PID, H-inf, 90-model analysis), {n} scoring process(es)",
            s["paper_preset_end_to_end"],
        )
    )
    say(_row("same in one process", s["paper_preset_one_process"]))
    say(_row("90-model step analysis of one controller (ours)", s["step_analysis_90_models"]))
    say(_row("same with python-control (ss, step_response, step_info)", s["python_control_step_analysis_90_models"]))
    m = bench_simulation.main(quick)
    say(_row("one simulated second, nonlinear hybrid loop, every effect on", m["one_simulated_second_all_effects"]))
    say(_row("Protocol I on the 90 grid models", m["protocol_i_90_models"]))
    say(_row("linear closed loop, 0.1 s (ours)", m["linear_loop_0p1s_ours"]))
    peer = m["linear_loop_0p1s_python_control_input_output_response"]
    say(_row("same with python-control input_output_response", peer))
    say("")
    say(f"- analysis speed-up vs python-control (same run): {s['analysis_speedup_vs_python_control']:.0f}x")
    ev, peer_s = s["paper_preset_eigenvalue_work"], s["python_control_step_analysis_90_models"]["median_s"]
    design_ratio = s["paper_preset_end_to_end"]["median_s"] / peer_s
    serial_ratio = s["paper_preset_one_process"]["median_s"] / peer_s
    say(
        f"- the paper preset's design against one python-control 90-model analysis (same run): {design_ratio:.1f}x "
        f"with {n} scoring process(es), {serial_ratio:.1f}x in one"
    )
    shapes = ", ".join(f"{k} {v['s']:.2f} s in {v['calls']} calls" for k, v in list(ev["by_shape"].items())[:3])
    say(
        f"- what bounds the design instead: its candidates' stability checks (each one stopped once the candidate "
        f"is known to lose), LAPACK's eigenvalues "
        f"{ev['eigvals_s']:.2f} s of {ev['design_s']:.2f} s in one process ({ev['eigvals_calls']} calls; {shapes}), "
        f"alone {ev['eigvals_s'] / peer_s:.1f}x one python-control analysis, {ev['eigvals_s'] / peer_s / n:.1f}x "
        f"shared by {n} processes at best: a floor for this search, which only scoring fewer candidates lowers"
    )
    say(
        f"- simulation: real-time factor {m['real_time_factor']:.0f}x; speed-up vs python-control "
        f"{m['speedup_vs_python_control']:.0f}x; {m['per_sample_s'] * 1e9:.0f} ns per sample, "
        f"{m['ratio_to_lower_bound']:.0f}x the arithmetic lower bound "
        f"({m['state_update_macs_per_sample']} multiply-adds at {m['core_fma_per_s'] / 1e9:.0f} G/s)"
    )
    by_effect = ", ".join(f"{k} {v * 1e9:.0f}" for k, v in m["per_sample_s_by_effect"].items())
    say(f"- ns per sample by effect (each one off in turn): {by_effect}")
    fl, bound = m["per_sample_s_floors"], m["lower_bound_per_sample_s"]
    floor = (fl["noise"] + fl["linear_core"]) / bound
    say(
        f"- what bounds a sample instead: the engine's two normal deviates {fl['noise'] * 1e9:.0f} ns; the online "
        f"controller and the plant closing the loop alone, in the kernel's code {fl['linear_core'] * 1e9:.0f} ns; "
        f"together {floor:.1f}x the arithmetic bound before the offline controller, the PLL, the estimator, the "
        "hysteresis and the supervision (each sample's state depends on the last one's: the chain's latency "
        "bounds a sample, not its multiply-adds)"
    )
    idf = bench_identification.main(quick)
    say(
        f"- identification, the default experiment set (the 'identification' plan): "
        f"{idf['experiments_on_the_instrument_s']:.1f} s on the instrument; on the simulator as fast as it computes "
        f"{idf['experiments_on_the_simulator']['median_s']:.2f} s, the fit {idf['fit']['median_s']:.2f} s; "
        f"afm identify --target tcp:// against the emulator at real time "
        f"{idf['identify_over_tcp_real_time_wall_s']:.1f} s whole (connection, upload, experiments, fit)"
    )
    st = bench_studies.main(quick)
    say(
        f"- robustness study throughput: linear analysis {st['linear_models_per_s_one_process']:.0f} models/s in one "
        f"process, {st['linear_models_per_s_per_dask_worker']:.0f} per Dask worker; with the hybrid runs "
        f"{st['hybrid_models_per_s_one_process']:.2f} models/s, {st['hybrid_models_per_s_per_dask_worker']:.2f} "
        "per Dask worker"
    )
    v = bench_service.main(quick)
    say(f"- backend idle RSS {v['backend_idle_rss_mb']:.0f} MB")
    for r in v["slow_clients_rss"]:
        say(
            f"- backend RSS with {r['clients']} slow clients of the loop's full rate (the simulated loop at "
            f"{r['sim_speed']:g}x, each reading a quarter of its frames) for {r['seconds']:g} s: peak "
            f"{r['peak_rss_mb']:.0f} MB, at the end {r['last_rss_mb']:.0f} MB (idle {r['idle_rss_mb']:.0f})"
        )
    for t in v["telemetry"]:

        def spread(key: str, unit: str, t=t) -> str:
            m = t[key]
            return f"{m['median']:.1f} {unit} ({m['min']:.1f}-{m['max']:.1f})"

        say(
            f"- telemetry to {t['clients']} client(s) at {t['rate_hz_requested']:.0f} Hz, median (min-max) of "
            f"{t['runs']} runs: slowest client {spread('rate_hz_min', 'Hz')}; latency of the oldest sample of a "
            f"frame p50 {spread('latency_p50_ms', 'ms')}, p95 {spread('latency_p95_ms', 'ms')}, "
            f"p99 {spread('latency_p99_ms', 'ms')}; overflow {t['any_overflow']}"
        )
    for g in v["telemetry_scaling"]:
        say(
            f"- telemetry scaling (cap raised, {LOOP_WHERE[g.get('loop', 'thread')]}), {g['clients']} "
            f"{g.get('encoding', 'json')} client(s) at 1 kHz for "
            f"{g['seconds']:.0f} s: slowest "
            f"{g['rate_hz_min']:.0f} Hz, age of the oldest sample p50 {g['age_p50_ms']:.1f} ms, p95 "
            f"{g['age_p95_ms']:.1f} ms, p99 {g['age_p99_ms']:.1f} ms; loop deadline misses {g['deadline_misses']}"
        )
    y = v["synthesis"]
    say(
        f"- loop deadline misses (more than 5 ms behind real time) during {y['window_s']:.0f} s of paper-preset "
        f"synthesis jobs run back to back ({y['jobs_done']} done, each on {y['design_workers']} scoring process(es)): "
        f"{y['deadline_misses']} (worst lateness since the service started, telemetry runs included: "
        f"{y['worst_lateness_s'] * 1e3:.1f} ms)"
    )
    sec = bench_security.main(quick)
    for name, what in (
        ("idle", "no attacker"),
        ("client_cap", "the telemetry client cap reached at 1 kHz (as many again refused and retrying)"),
        ("full_attack", "4+4 connections posting 30 MB bodies, 200 telemetry clients at 1 kHz, 50 slowloris"),
    ):
        r = sec[name]
        say(
            f"- retract at 20 Hz for {sec['window_s']:.0f} s, {what}: {r['answered_200']}/{r['retracts']} answered, "
            f"latency p50 {r['latency_p50_ms']:.1f} ms, p99 {r['latency_p99_ms']:.1f} ms, max "
            f"{r['latency_max_ms']:.1f} ms; audit {r['audit']}; loop deadline misses {r['deadline_misses']}"
        )
    u = bench_ui.main(quick)
    for name, r in u["conditions"].items():
        c, dl = r["click_to_command_ms"], r["click_delivery_ms"]
        say(
            f"- browser UI (Chromium, 10 s window of 1 kHz telemetry), {name}: {r['update_rate_hz']:.1f} chart "
            f"updates/s; click to backend command median {c['median']:.1f} ms, p95 {c['p95']:.1f} ms "
            f"({c['runs']} clicks); click delivery by the browser median {dl['median']:.0f} ms, max {dl['max']:.0f} ms"
        )
    f = u["fresh_tabs_loaded"]
    say(
        f"- a fresh tab beside one CPU-bound process ({f['tabs']} tabs): open {max(f['open_s']):.1f} s, "
        f"log in {max(f['log_in_s']):.1f} s, take control {max(f['take_control_s']):.1f} s at most"
    )
    say(f"- UI process RSS peak {u['frontend_rss_mb']['peak_mb']:.0f} MB")
    text = "\n".join(out) + "\n"
    print(text, end="")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "table.md").write_text(text)
    print(f"written: {RESULTS / 'table.md'} and bench/results/*.json")


if __name__ == "__main__":
    main()
