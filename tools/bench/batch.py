"""``fieldroll bench batch``: Dask scheduling overhead for a batch of short logs, against the in-process run.

Steps (every number lands in ``OUT/bench.json``):

1. simulate ``--logs`` logs of ``--duration-s`` (seeds 0..N-1) into ``OUT/logs`` (kept: a rerun reuses them);
2. the batch in-process with ``--force`` (replay stack imported first, so no task pays the imports);
3. the same batch on a ``LocalCluster`` of ``--workers`` single-threaded processes with ``--force``;
4. a no-op task round trip on the same cluster (the scheduler's own cost per task).

Overhead of the distributed run = ``workers * run_s - sum(task work_s)``, as a fraction of the work: the time the
workers were not working, split from the tasks' wall-clock stamps into head (run start to first task), gaps
(between tasks: scheduling, serialisation, result transfer) and tail (last task to the end of the run: load
imbalance). Start-up (cluster + worker imports) is reported separately: it is paid once per batch, not per log.
Storage: each task reads the input twice (content hash, replay), writes the replayed log and reads it back once
(evaluate); the bench reports those bytes per second of work, the demand each worker puts on shared storage.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

HELP = "batch benchmark: Dask scheduling overhead on short logs vs the in-process run, storage demand"
EXAMPLE = "fieldroll bench batch --logs 20 --duration-s 10 --workers 2 --out out/bench_batch"


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--logs", type=int, default=20, help="number of simulated logs (default %(default)s)")
    p.add_argument("--duration-s", type=float, default=10.0,
                   help="simulated length of each log, s (default %(default)s)")
    p.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (default %(default)s)")
    p.add_argument("--noop-tasks", type=int, default=200,
                   help="no-op tasks timed for the scheduler's per-task cost (default %(default)s)")
    p.add_argument("-o", "--out", "--output", dest="out", default="out/bench_batch", metavar="DIR",
                   help="output folder (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print the numbers as one JSON object")


def _noop(i: int) -> int:
    return i


def make_logs(folder: str, n: int, duration_s: float) -> list[str]:
    """Simulated logs ``sim_<seed>.mcap``; an existing file is reused (its metadata names its parameters)."""
    from tools.simulator import SimConfig, simulate

    os.makedirs(folder, exist_ok=True)
    paths = []
    for seed in range(n):
        p = os.path.join(folder, f"sim_{seed:03d}_{duration_s:g}s.mcap")
        if not os.path.exists(p):
            simulate(SimConfig(duration_s=duration_s, seed=seed), p)
        paths.append(p)
    return paths


def _io_bytes(doc: dict[str, Any]) -> tuple[int, int]:
    """(bytes read, bytes written) by the tasks that ran: the input twice (hash, replay), the outputs written once
    and read back once (evaluate)."""
    read = written = 0
    for p in doc["run"]["per_log"]:
        if p["status"] == "done":
            read += 2 * p["input_bytes"] + p["output_bytes"]
            written += p["output_bytes"]
    return read, written


def timeline(doc: dict[str, Any]) -> dict[str, Any]:
    """Where the workers' time went in one run (s, summed over workers): ``head`` (run start to a worker's first
    task), ``gaps`` (between a worker's consecutive tasks: scheduling, result transfer), ``tail`` (a worker's last
    task to the end of the run: load imbalance when fewer tasks than workers are left)."""
    rn = doc["run"]
    by_worker: dict[str, list[tuple[float, float]]] = {}
    for p in rn["per_log"]:
        t = p["timing_s"]
        by_worker.setdefault(p["worker"], []).append((t["start_unix"], t["end_unix"]))
    head = gaps = tail = 0.0
    for spans in by_worker.values():
        spans.sort()
        head += spans[0][0] - rn["run_start_unix"]
        gaps += sum(max(0.0, b[0] - a[1]) for a, b in zip(spans, spans[1:], strict=False))
        tail += rn["run_end_unix"] - spans[-1][1]
    return {"workers_used": len(by_worker), "head_s": head, "gaps_s": gaps, "tail_s": tail,
            "tasks_per_worker": sorted(len(v) for v in by_worker.values())}


def run(args: argparse.Namespace) -> int:
    from tools import batch as b
    from tools.cli import CliError, UsageError
    from tools.common import dumps_json, print_json

    if args.logs < 1 or args.workers < 1:
        raise UsageError("--logs and --workers must be >= 1")
    try:
        import distributed  # noqa: F401
    except ImportError as e:
        raise CliError("the batch bench needs Dask: pip install 'fieldroll[batch]'") from e
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    logs = make_logs(os.path.join(args.out, "logs"), args.logs, args.duration_s)
    sim_s = time.perf_counter() - t0

    b._warm_worker()  # the in-process run must not charge the first task for importing the replay stack
    inproc = b.run_batch(logs, os.path.join(args.out, "out_inproc"), force=True, show_progress=not args.json)
    dask = b.run_batch(logs, os.path.join(args.out, "out_dask"), scheduler="local", workers=args.workers,
                       force=True, show_progress=not args.json)

    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True, dashboard_address=None,
                      host="127.0.0.1") as cluster, Client(cluster) as client:
        client.gather(client.map(_noop, range(args.workers), pure=False))  # connections up
        t1 = time.perf_counter()
        client.gather(client.map(_noop, range(args.noop_tasks), pure=False))
        noop_ms = 1e3 * (time.perf_counter() - t1) / args.noop_tasks

    ri, rd = inproc["run"], dask["run"]
    n = rd["workers"]
    overhead_s = n * rd["run_s"] - rd["work_s_sum"]
    tl = timeline(dask)
    read_b, written_b = _io_bytes(dask)
    log_s = args.logs * args.duration_s
    out = {
        "logs": args.logs, "duration_s": args.duration_s, "workers": n, "cpu_count": os.cpu_count(),
        "load_avg_1min_at_end": os.getloadavg()[0],
        "simulate_s": sim_s,
        "identical_results": inproc["results"] == dask["results"],
        "n_failed": [inproc["results"]["n_failed"], dask["results"]["n_failed"]],
        "in_process": {"run_s": ri["run_s"], "work_s_sum": ri["work_s_sum"], "total_s": ri["total_s"],
                       "x_real_time": log_s / ri["run_s"]},
        "dask": {"startup_s": rd["startup_s"], "run_s": rd["run_s"], "work_s_sum": rd["work_s_sum"],
                 "total_s": rd["total_s"], "x_real_time": log_s / rd["run_s"]},
        "overhead_s": overhead_s,
        "overhead_fraction_of_work": overhead_s / rd["work_s_sum"],
        "overhead_breakdown": tl,
        "scheduling_fraction_of_work": (tl["head_s"] + tl["gaps_s"]) / rd["work_s_sum"],
        "work_inflation_dask_vs_in_process": rd["work_s_sum"] / ri["work_s_sum"],
        "speedup_vs_in_process": ri["run_s"] / rd["run_s"],
        "speedup_incl_startup": ri["run_s"] / (rd["run_s"] + rd["startup_s"]),
        "noop_task_ms": noop_ms,
        "storage": {"read_bytes": read_b, "written_bytes": written_b,
                    "mb_per_work_s": (read_b + written_b) / 1e6 / rd["work_s_sum"],
                    "input_mb_per_log_hour": sum(p["input_bytes"] for p in rd["per_log"]) / 1e6 / log_s * 3600},
    }
    with open(os.path.join(args.out, "bench.json"), "w", encoding="utf-8") as f:
        f.write(dumps_json(out) + "\n")
    if args.json:
        print_json(out)
        return 0
    print(f"{args.logs} logs x {args.duration_s:g} s, {n} workers on {os.cpu_count()} CPUs "
          f"(load {out['load_avg_1min_at_end']:.1f}; timings on a shared machine are noisy)")
    print(f"  in-process: {ri['run_s']:.1f} s run, {ri['work_s_sum']:.1f} s work")
    print(f"  dask:       {rd['run_s']:.1f} s run (+{rd['startup_s']:.1f} s start-up), {rd['work_s_sum']:.1f} s work; "
          f"speed-up {out['speedup_vs_in_process']:.2f}x")
    print(f"  overhead:   {overhead_s:.2f} s = {100 * out['overhead_fraction_of_work']:.1f}% of the work "
          f"(goal < 5%): head {tl['head_s']:.2f} s, gaps {tl['gaps_s']:.2f} s, tail {tl['tail_s']:.2f} s; "
          f"no-op task {noop_ms:.2f} ms")
    print(f"  storage:    {out['storage']['mb_per_work_s']:.1f} MB/s per busy worker "
          f"({read_b / 1e6:.0f} MB read, {written_b / 1e6:.0f} MB written)")
    print(f"  identical results in-process and on Dask: {out['identical_results']}")
    return 0
