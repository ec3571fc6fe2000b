"""Training speed: episodes per second of the final experiment and the time split physics / learning.

    python bench/training.py [--episodes 100] [--threads 1] [--config configs/final_shielded.toml]

Trains a short budget of the final configuration on the default route (about 52 segments per
episode, evaluation every 10 episodes, learning from the first full batch on), reports the
measured rate and extrapolates linearly to the full 5000 episodes (every episode has the same
number of segments, so the per-episode cost is flat once the buffer holds a batch).  The target
is <= 15 min for 5000 episodes on this 2-core machine.  The last line is JSON.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trainlib.training import load_config, train  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(Path(__file__).resolve().parents[1] / "configs" / "final_shielded.toml"))
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--full-episodes", type=int, default=5000, help="budget to extrapolate to")
    args = ap.parse_args()
    cfg = load_config(args.config).replace(episodes=args.episodes, torch_threads=args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        s = train(cfg, tmp, progress=False, figures=False)
        total = time.perf_counter() - t0
    tm = s["timing_s"]
    loop = s["wall_s"]
    steps = args.episodes * s["n_segments"]
    out = {
        "config": Path(args.config).name, "episodes": args.episodes, "torch_threads": args.threads,
        "n_segments": s["n_segments"], "env_steps": steps,
        "loop_s": loop, "total_s_incl_setup": round(total, 2),
        "episodes_per_s": round(args.episodes / loop, 3),
        "physics_share": round(tm["physics_s"] / loop, 3),
        "learning_share": round(tm["learn_s"] / loop, 3),
        "acting_share": round(tm["act_s"] / loop, 3),
        "evaluation_share": round(tm["eval_s"] / loop, 3),
        "physics_us_per_step": round(1e6 * tm["physics_s"] / steps, 1),
        "learn_us_per_step": round(1e6 * tm["learn_s"] / steps, 1),
        "extrapolated_full_s": round(args.full_episodes * loop / args.episodes, 1),
        "target_full_s": 900.0,
    }
    out["meets_target"] = out["extrapolated_full_s"] <= out["target_full_s"]
    for k, v in out.items():
        print(f"{k:>24}: {v}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
