#!/usr/bin/env python3
"""Which tasks can the scripted expert do? Runs the worker's EXPERT request (seeded random
reset, the expert, LIBERO's success check; no rendering, no replay) for a few seeds of every
task of the given suites and prints one line per attempt and a table per task.

  .venv/bin/python scripts/sim/expert_sweep.py [--suites libero_spatial,libero_object]
                                               [--tasks 0,3] [--seeds 2] [--seed 0] [--jobs 2]

`--seed S --seeds N` runs seeds S..S+N-1, the seeds `fram-eval collect --seed S` tries first.
With --json FILE the attempts are also written as JSON lines. Exit status 1 when any task had
no success.
"""
import argparse
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from drive import WorkerClient  # noqa: E402

OPEN, EXPERT, LIST = 2, 9, 7
R_OPEN, R_EXPERT, R_LIST = 102, 109, 107


def run_tasks(tasks, seeds, max_steps, python, log):
    """One worker process runs `tasks` [(suite, id, name)] one after the other."""
    w = WorkerClient(python=python, quiet=True)
    out = []
    try:
        w.hello()
        for suite, tid, name in tasks:
            w.request(OPEN, {"suite": suite, "task_id": tid, "image_size": 64, "seed": seeds[0]},
                      expect=R_OPEN)
            for s in seeds:
                t0 = time.perf_counter()
                try:
                    meta, _ = w.request(EXPERT, {"seed": s, "max_steps": max_steps}, expect=R_EXPERT)
                    r = {"suite": suite, "task_id": tid, "task": name, "seed": s,
                         "success": bool(meta["success"]), "steps": meta["steps"],
                         "phase": meta.get("phase", ""), "s": round(time.perf_counter() - t0, 1)}
                except RuntimeError as e:  # an unsupported goal, or a worker error
                    r = {"suite": suite, "task_id": tid, "task": name, "seed": s,
                         "success": False, "steps": 0, "phase": f"error: {e}", "s": 0.0}
                log(r)
                out.append(r)
    finally:
        w.close()
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suites", default="libero_spatial,libero_object")
    ap.add_argument("--tasks", help="only these task ids (comma-separated)")
    ap.add_argument("--seeds", type=int, default=2, help="seeds per task")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--max-steps", type=int, default=400)
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    ap.add_argument("--json", help="also write the attempts here (JSON lines)")
    args = ap.parse_args()
    suites = args.suites.split(",")
    lister = WorkerClient(python=sys.executable, quiet=True)
    try:
        lister.hello()
        meta, _ = lister.request(LIST, {"suites": suites}, expect=R_LIST)
    finally:
        lister.close()
    only = {int(t) for t in args.tasks.split(",")} if args.tasks else None
    tasks = [(t["suite"], int(t["task_id"]), t["name"]) for t in meta["tasks"]
             if only is None or int(t["task_id"]) in only]
    if not tasks:
        sys.exit("expert_sweep: no task selected")
    seeds = list(range(args.seed, args.seed + args.seeds))
    jobs = max(1, min(args.jobs, len(tasks)))
    shards = [tasks[i::jobs] for i in range(jobs)]
    sink = open(args.json, "w") if args.json else None

    def log(r):
        ok = "ok  " if r["success"] else "FAIL"
        print(f"{ok} {r['suite']} {r['task_id']:2d} seed {r['seed']}: {r['steps']} steps, "
              f"{r['phase']} ({r['s']} s)", flush=True)
        if sink:
            sink.write(json.dumps(r) + "\n")
            sink.flush()

    with ThreadPoolExecutor(jobs) as ex:
        results = [r for part in ex.map(lambda s: run_tasks(s, seeds, args.max_steps, sys.executable, log), shards)
                   for r in part]
    print()
    print("| suite | task | successes | mean steps (successes) | task name |")
    print("|---|---|---|---|---|")
    failed = 0
    for suite, tid, name in tasks:
        rs = [r for r in results if r["suite"] == suite and r["task_id"] == tid]
        ok = [r for r in rs if r["success"]]
        failed += not ok
        steps = f"{sum(r['steps'] for r in ok) / len(ok):.0f}" if ok else "–"
        print(f"| {suite} | {tid} | {len(ok)}/{len(rs)} | {steps} | {name} |")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
