"""``fieldroll demo``: the main job end to end on an embedded default, with no files outside the project.

Simulates a 60 s field log with the embedded procedural texture (the paper's set-up: camera 15 deg down,
3.6 km/h, terrain roll over the range of its Table 1), replays it through vision and the four estimators,
evaluates against the level-ruler truth, writes the HTML report, and prints the paper-style summary.
"""

from __future__ import annotations

import argparse
import os
import time

HELP = "simulate a field log, replay, evaluate and report it (the main job on an embedded default)"
EXAMPLE = "fieldroll demo -o demo_out"


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--out", "--output", default="demo_out", metavar="DIR",
                   help="output folder (default %(default)s)")
    p.add_argument("--duration-s", type=float, default=60.0, help="simulated duration, s (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="simulation seed (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--force", action="store_true", help="overwrite the outputs of an earlier demo in DIR")


def run(args: argparse.Namespace) -> int:
    import contextlib
    import sys

    from tools.cli import CliError, main, usage_errors
    from tools.common import print_json
    from tools.report import write_report
    from tools.simulator import SimConfig, simulate, truth_csv_path

    raw = os.path.join(args.out, "field.mcap")
    replayed = os.path.join(args.out, "field_replayed.mcap")
    report_dir = os.path.join(args.out, "report")
    truth_csv = truth_csv_path(raw)
    with usage_errors():  # --duration-s / --seed checked before anything is written
        sim_cfg = SimConfig(duration_s=args.duration_s, seed=args.seed)
    earlier = [p for p in (raw, truth_csv, replayed, report_dir) if os.path.lexists(p)]
    if earlier and not args.force:  # checked before any work: nothing of an earlier demo is touched
        raise CliError(f"{earlier[0]}: exists (an earlier demo in {args.out}); pass --force to overwrite")
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    sim = simulate(sim_cfg, raw, force=True)
    t_sim = time.perf_counter() - t0
    # with --json, stdout carries only the demo's one JSON object: the replay's own lines go to stderr
    with contextlib.redirect_stdout(sys.stderr) if args.json else contextlib.nullcontext():
        rc = main(["replay", raw, "-o", replayed, "--force"])
    if rc in (130, 143):  # interrupted or terminated inside the replay (it said so): the demo's exit status too
        return rc
    if rc != 0:
        raise CliError(f"replay of {raw} failed (exit {rc})")
    t_replay = time.perf_counter() - t0 - t_sim
    rep = write_report([replayed], report_dir, force=True)
    ev = rep["numbers"]["logs"][0]["evaluate"]  # the report evaluated the log: exactly `fieldroll evaluate --json`
    total = time.perf_counter() - t0
    summary = {
        "log": raw, "replayed": replayed, "report": rep["files"][0],
        "sim_s": t_sim, "replay_s": t_replay, "total_s": total, "sim_duration_s": sim.duration_s,
        "estimators": {e: {k: m.get(k) for k in ("n", "mean_abs_deg", "max_abs_deg", "min_abs_deg")}
                       for e, m in ev["estimators"].items()},
        "floor": ev.get("floor"),
    }
    if args.json:
        print_json(summary)
        return 0
    print(f"simulated {sim.duration_s:.0f} s field log -> {raw} ({t_sim:.1f} s)")
    print(f"replayed  -> {replayed} ({t_replay:.1f} s)")
    print(f"absolute roll error at {ev['n_truth']} level-ruler points (deg), as the paper's Table 1:")
    print(f"  {'estimator':10s} {'mean':>7s} {'max':>7s} {'min':>7s}")
    print(f"  {'paper':10s} {0.61:7.2f} {0.97:7.2f} {0.08:7.2f}   (vision only, field test)")
    for e in ("vision", "imu", "fused", "smoothed"):
        m = ev["estimators"].get(e)
        if m:
            print(f"  {e:10s} {m['mean_abs_deg']:7.2f} {m['max_abs_deg']:7.2f} {m['min_abs_deg']:7.2f}")
    fl = ev.get("floor")
    if isinstance(fl, dict) and fl.get("mean_abs_deg") is not None:
        print(f"  vibration floor (exact instantaneous roll): mean {fl['mean_abs_deg']:.2f}, "
              f"max {fl.get('max_abs_deg', float('nan')):.2f}")
    print(f"report: {rep['files'][0]}  (total {total:.1f} s)")
    return 0
