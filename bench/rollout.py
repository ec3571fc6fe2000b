"""Decision-time search on top of the route-general policy: a one-step rollout (issue 12, measured only).

    python bench/rollout.py [--policy models/general] [--workers 2] [--generated 50] [--groups G ...] [--csv FILE]

At every segment boundary each power level the shield allows is tried on the next segment, and the
policy (shielded) then drives from there to the end; the level whose whole trip is cheapest and on
time is driven (Bertsekas, "Rollout algorithms for discrete optimization", 2013; the policy's own
level is always among the candidates, a *fortified* rollout, so on a deterministic course the trip
is never dearer than the policy's own).  The cost is one policy trip per level per decision, so one
decision takes milliseconds, not the issue's <= 1 ms: this is a measurement of how far the policy's
own mistakes are from the optimum, not the shipped driver.

The instances are bench/generalisation.py's fixed suite; the policy is not retrained and nothing is
chosen on the suite.  Last line JSON: the suite summary of the policy alone and with the rollout.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from trainlib.general import Course, DriveState, drive, observe  # noqa: E402
from trainlib.general_training import (benchmark_suite, build_instance, gap_summary, load_policy,  # noqa: E402
                                       solve_instance)

sys.path.insert(0, str(REPO / "bench"))
from generalisation import run_suite  # noqa: E402


def rollout_drive(policy, course: Course) -> dict:
    """The fortified one-step rollout of ``policy`` (module doc) from the standing start: energy (kWh),
    arrival (s), on time, the levels driven and the median time per decision (ms)."""
    p = course.params
    i, v, t, e = 0, p.v_floor_mps, 0.0, 0.0
    levels, dec = [], []
    while i < course.n:
        t0 = time.perf_counter()
        obs, pv = observe(course, i, v, t, policy.config.obs)
        best = (np.inf, course.shield(int(policy.act(obs)), t, pv))        # the policy's own level
        for a in range(course.n_levels):
            if course.shield(a, t, pv) != a:                                 # could not be on time
                continue
            st = DriveState(i + 1, float(pv["v_mps"][a]), t + float(pv["t_s"][a]), e + float(pv["energy_j"][a]))
            trip = drive(policy, course, st)                                 # (at the end: st's own totals)
            if trip["on_time"] and trip["energy_kwh"] < best[0]:
                best = (trip["energy_kwh"], a)
        a = best[1]
        dec.append((time.perf_counter() - t0) * 1e3)
        levels.append(a)
        v, t, e, i = float(pv["v_mps"][a]), t + float(pv["t_s"][a]), e + float(pv["energy_j"][a]), i + 1
    return {"energy_kwh": e / 3.6e6, "arrival_s": t, "on_time": t <= course.t_max_s + 1e-9,
            "levels": np.asarray(levels, dtype=np.int64), "decision_ms": float(np.median(dec))}


_POLICY = {}


def evaluate(task) -> dict:
    """One suite instance (a worker task): the policy alone, with the rollout, and the exact optimum."""
    import torch

    torch.set_num_threads(1)
    group, spec, policy_dir = task
    if policy_dir not in _POLICY:
        _POLICY[policy_dir] = load_policy(policy_dir).frozen()
    policy = _POLICY[policy_dir]
    params = policy.config.params
    inst = build_instance(spec, params)
    course, opt = solve_instance(inst, params)
    alone = drive(policy, course)
    ro = rollout_drive(policy, course)
    return {"group": group, "instance": inst.label, "slack": inst.slack, "mass_t": inst.mass_kg / 1000.0,
            "n_segments": course.n, "optimum_kwh": opt.energy_kwh, "policy_kwh": alone["energy_kwh"],
            "policy_gap_pct": 100.0 * (alone["energy_kwh"] / opt.energy_kwh - 1.0), "rollout_kwh": ro["energy_kwh"],
            "rollout_gap_pct": 100.0 * (ro["energy_kwh"] / opt.energy_kwh - 1.0), "rollout_on_time": ro["on_time"],
            "policy_decision_ms": alone["observe_ms"] + alone["network_ms"], "rollout_decision_ms": ro["decision_ms"]}


def main(argv=None) -> int:
    import pandas as pd

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=None, help="policy folder (default: models/general)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--generated", type=int, default=50)
    ap.add_argument("--groups", nargs="+", default=["generated", "default", "ttobench"],
                    choices=["generated", "default", "ttobench"], help="suite groups (default: all)")
    ap.add_argument("--csv", default=None, help="write the per-instance table here (must not exist)")
    args = ap.parse_args(argv)
    if args.csv and Path(args.csv).exists():
        print(f"error: {args.csv}: exists; not overwritten", file=sys.stderr)
        return 2
    tasks = [(g, s, args.policy) for g, s in benchmark_suite(args.generated) if g in args.groups]
    t0 = time.perf_counter()
    rows = run_suite(evaluate, tasks, args.workers)
    df = pd.DataFrame(rows)
    if args.csv:
        df.to_csv(args.csv, index=False)
    print(df.groupby("group")[["policy_gap_pct", "rollout_gap_pct"]].median().to_string())
    out = {"n_instances": len(df), "rollout_on_time_share": float(df["rollout_on_time"].mean()),
           "policy": gap_summary(df["policy_gap_pct"]), "rollout": gap_summary(df["rollout_gap_pct"]),
           "policy_decision_ms": float(df["policy_decision_ms"].median()),
           "rollout_decision_ms": float(df["rollout_decision_ms"].median()),
           "suite_seconds": round(time.perf_counter() - t0, 1)}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
