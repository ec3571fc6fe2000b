"""Route-general policies side by side on the *validation* instances of a training config (issue 12).

    python bench/validation.py POLICY_DIR [POLICY_DIR ...] [--config configs/general.toml] [--workers 2] [--search]

How a policy is chosen without looking at the test suite: every candidate drives the same
validation instances (route seeds from :data:`trainlib.generator.VALIDATION_SEEDS`, drawn from the
config's training distribution by :func:`trainlib.general_training.validation_instance`, never
trained on and never part of ``bench/generalisation.py``'s suite), each against its exact optimum
(``trainlib.optimal``, default settings, as in the suite).  Prints a table per policy; the last line
is JSON: {policy: {"mean_gap_pct", "median_gap_pct", "p95_gap_pct", "max_gap_pct", "on_time_share"}}.
``--search``
adds, per policy, ``NAME +search``: the policy driven as ``python -m trainlib drive`` drives it, with
what it is told of slack, mass and grades searched before departure, the trip improved by rollout and polished
(:func:`trainlib.general.drive_searched`).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from trainlib import general_training as gt  # noqa: E402
from trainlib.general import Course, drive, drive_searched  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policies", nargs="+", help="policy folders (as models/general)")
    ap.add_argument("--config", default=str(REPO / "configs" / "general.toml"))
    ap.add_argument("--instances", type=int, default=None, help="validation instances (default: the config's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--search", action="store_true",
                    help="also each policy with what it is told searched before departure (as drive does)")
    args = ap.parse_args(argv)
    cfg = gt.load_config(args.config)
    n = args.instances or cfg.validation_instances
    policies = {p: gt.load_policy(p) for p in args.policies}
    if args.workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.workers) as pool:
            optima = gt.validation_optima(cfg, n, pool)
    else:
        optima = gt.validation_optima(cfg, n)
    out = {}
    for name, pol in policies.items():
        courses = [Course.from_instance(gt.validation_instance(cfg, k), pol.config.params) for k in range(n)]
        for label, driver in [(name, drive)] + [(f"{name} +search", drive_searched)] * args.search:
            g = gt.gaps_pct(pol, courses, optima, driver)
            out[label] = {**gt.gap_summary(g), "on_time_share": float(np.isfinite(g).mean())}
            print(f"{label}: " + ", ".join(f"{k} {v:.3f}" for k, v in out[label].items()))
    print(json.dumps({k: {m: (v if math.isfinite(v) else None) for m, v in d.items()} for k, d in out.items()},
                     allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
