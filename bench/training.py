"""Training speed: episodes per second of the final experiment and the time split physics / learning;
environment steps per second of the route-general environment beside it (issue 12).

    python bench/training.py [--episodes 100] [--threads 1] [--config configs/final_shielded.toml]
                             [--general-steps 2000] [--num-envs 16] [--policy models/general]

Trains a short budget of the final configuration on the default route (about 52 segments per
episode, evaluation every 10 episodes, learning from the first full batch on), reports the
measured rate and extrapolates linearly to the full 5000 episodes (every episode has the same
number of segments, so the per-episode cost is flat once the buffer holds a batch).  The target
is <= 15 min for 5000 episodes on this 2-core machine.

Then, in the same run, the route-general environment (``trainlib/GeneralPower-v0``, generated
routes, shielded, with the shipped policy choosing the levels): environment steps per second of one
environment and of ``--num-envs`` environments stepping together in
:class:`trainlib.general.GeneralPowerVectorEnv` (one kernel batch for all their previews), each as
a ratio to the single-route DQN training's environment steps per second measured above (the issue-12
target is 4x).  The DAgger training's own throughput (environment steps and expert labels per
second of its wall time) is read from the policy's training.json.  The last line is JSON.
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
from trainlib.wrappers import wrapper_stack  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(Path(__file__).resolve().parents[1] / "configs" / "final_shielded.toml"))
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--full-episodes", type=int, default=5000, help="budget to extrapolate to")
    ap.add_argument("--general-steps", type=int, default=2000, help="environment steps of the general env runs")
    ap.add_argument("--num-envs", type=int, default=16, help="environments of the vector env")
    ap.add_argument("--policy", default=None, help="route-general policy folder (default: models/general)")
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
        "env_wrappers": wrapper_stack(cfg.env),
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
    out.update(general_env(args, steps / loop))
    for k, v in out.items():
        print(f"{k:>24}: {v}")
    print(json.dumps(out))
    return 0


def general_env(args, single_route_steps_per_s: float) -> dict:
    """Environment steps per second of the route-general environment, single and vectorised."""
    import torch

    from trainlib.general import GeneralEnvConfig, GeneralPowerEnv, GeneralPowerVectorEnv
    from trainlib.general_training import SHIPPED_POLICY_DIR, load_config, load_policy

    torch.set_num_threads(args.threads)
    policy = load_policy(args.policy)
    n = args.general_steps
    # the policy's own observation, on the training distribution of configs/general.toml
    train_cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "general.toml")
    env_cfg = GeneralEnvConfig(obs=policy.config.obs, distribution=train_cfg.distribution)
    env = GeneralPowerEnv(env_cfg)
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(n):
        obs, _, done, _, _ = env.step(policy.act(obs))
        if done:
            obs, _ = env.reset()
    single = n / (time.perf_counter() - t0)
    venv = GeneralPowerVectorEnv(args.num_envs, env_cfg)
    obs, _ = venv.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(max(1, n // args.num_envs)):
        obs, *_ = venv.step(policy.act_batch(obs))
    vec = max(1, n // args.num_envs) * args.num_envs / (time.perf_counter() - t0)
    info = json.loads((Path(args.policy or SHIPPED_POLICY_DIR) / "training.json").read_text())
    return {"single_route_env_steps_per_s": round(single_route_steps_per_s, 1),
            "general_env_steps_per_s": round(single, 1), "general_vector_env_steps_per_s": round(vec, 1),
            "num_envs": args.num_envs,
            "general_vector_ratio_to_single_route": round(vec / single_route_steps_per_s, 2),
            "general_single_ratio_to_single_route": round(single / single_route_steps_per_s, 2),
            "dagger_env_steps_per_s": round(info["env_steps"] / info["wall_s"], 2),
            "dagger_labels_per_s": round(info["labels"] / info["wall_s"], 2),
            "dagger_wall_s": info["wall_s"], "target_ratio": 4.0}


if __name__ == "__main__":
    raise SystemExit(main())
