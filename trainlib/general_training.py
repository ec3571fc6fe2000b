"""Training, saving and driving the route-general policy (beyond the thesis: limitation 3).

The expert is the exact optimum the project already has (:func:`trainlib.optimal.solve`): for any
instance and any state on it (segment, speed, elapsed time), it gives the least-energy levels for
the rest of the trip.  The policy learns to imitate it by DAgger (Ross, Gordon and Bagnell 2011,
"A reduction of imitation learning and structured prediction to no-regret online learning"):

1. seeding block: ``numpy.random.default_rng(seed)`` draws every instance and every state,
   ``torch.manual_seed(seed)`` the initial weights and the minibatches;
2. round 0: the expert's own trips on ``first_instances`` generated instances, every state
   labelled with the expert's level;
3. rounds 1..R: the current policy drives (shielded) ``instances_per_round`` new instances; at
   ``states_per_trip`` of the states *it* visits the expert replans the rest of the trip, and the
   states along that replanned continuation are labelled with its levels (the learner's own state
   distribution, which is what lets imitation recover from its own mistakes);
4. after every round the network is fitted to all labels so far (cross-entropy, Adam at a constant
   rate or, with ``lr_schedule = "cosine"``, one falling to 0 within each fit: SGDR's warm restarts,
   one per round; an ensemble, ``policy.members`` > 1, has each member fitted in turn to the same labels
   with its own minibatch order, and drives the DAgger trips together) and evaluated on a fixed
   validation set of generated instances (seeds from
   :data:`trainlib.generator.VALIDATION_SEEDS`, never trained on, never the test suite); the
   weights with the lowest mean gap to the validation optima are kept (model selection on
   validation data).

Instances are processed by ``workers`` processes; every instance's draws come from its own seed,
so the result does not depend on the scheduling.  The policy is saved as a folder: ``policy.pt``
(a torch ``state_dict``), ``config.json`` (:class:`trainlib.general.PolicyConfig`) and
``training.json`` (command, commit, seed, rounds, instances, wall time, sha256 of the weights).
"""
from __future__ import annotations

import dataclasses
import io
import json
import math
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from . import baselines, generator, optimal
from .fileio import atomic_write_bytes, atomic_write_text, load_torch, sha256_file
from .general import (SEARCH_VIEWS, Course, DriveState, ObsConfig, Policy, PolicyConfig, drive, drive_searched,
                      obs_dim, observe)
from .physics import TrainParams, simulate_trip
from .readers import default_route, load_route

REPO_DIR = Path(__file__).resolve().parents[1]
SHIPPED_POLICY_DIR = REPO_DIR / "models" / "general"
"""The policy shipped in the repository (``drive`` uses it when no ``--policy`` is given)."""

EXPERT_SOLVER = optimal.SolverConfig(n_speed=241, bucket_speed_mps=0.1, bucket_time_s=2.0, label_budget=3000)
"""Solver settings of the expert's labels (coarser than the benchmark's exact optimum, ~2x faster)."""


@dataclass(frozen=True)
class GeneralTrainConfig:
    """One training of the route-general policy (saved beside it)."""

    name: str = "general"
    """Name of the training (run folder name)."""
    seed: int = 0
    """Seed of every random draw."""
    rounds: int = 8
    """DAgger rounds after the expert-only round 0."""
    first_instances: int = 120
    """Instances whose expert trips label round 0."""
    instances_per_round: int = 80
    """Instances the policy drives in each DAgger round."""
    states_per_trip: int = 3
    """States of each policy trip at which the expert replans (labels its continuation)."""
    epochs: int = 30
    """Passes over all labels after each round."""
    batch_size: int = 256
    """Minibatch size of the fit."""
    lr: float = 1e-3
    """Adam learning rate (the first step's, under ``lr_schedule = "cosine"``)."""
    lr_schedule: str = "constant"
    """"constant", or "cosine": in every round's fit the rate falls from ``lr`` to 0 along a half cosine
    over the fit's steps (SGDR, Loshchilov and Hutter 2017, with a warm restart at each DAgger round),
    so the weights each round ends with have settled instead of carrying the last minibatches' noise."""
    validation_instances: int = 24
    """Generated validation instances (VALIDATION_SEEDS) on which the rounds are compared."""
    workers: int = 2
    """Processes that drive instances and call the expert."""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    """Network and observation."""
    distribution: generator.InstanceDistribution = field(default_factory=generator.InstanceDistribution)
    """Training (and validation) distribution of instances."""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["policy"] = self.policy.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "config") -> "GeneralTrainConfig":
        d = dict(d)
        for key, off in RETIRED_KEYS.items():   # the training.json of policies trained while they were options
            if key in d and d.pop(key) != off and off is not None:
                raise ValueError(f"{source}: {key} is no longer an option (git checkout 552e11b to train with it)")
        cfg = _from_table(cls, d, source)
        for name in ("rounds", "first_instances", "instances_per_round", "states_per_trip", "epochs",
                     "batch_size", "validation_instances", "workers"):
            v = getattr(cfg, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= (0 if name == "rounds" else 1)):
                raise ValueError(f"{source}: {name} must be a positive integer, got {v!r}")
        if not (isinstance(cfg.lr, (int, float)) and math.isfinite(cfg.lr) and cfg.lr > 0):
            raise ValueError(f"{source}: lr must be a positive number, got {cfg.lr!r}")
        if cfg.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"{source}: lr_schedule must be one of {list(LR_SCHEDULES)}, got {cfg.lr_schedule!r}")
        return cfg


RETIRED_KEYS = {"regret_weight": 0.0, "regret_clip_pct": None, "average_rounds": 0}
"""Options of earlier trainings (docs/history.md) a config may still hold at their no-op value (None: any)."""


LR_SCHEDULES = ("constant", "cosine")
"""Values of :attr:`GeneralTrainConfig.lr_schedule`."""


def cosine_lr(lr: float, step: int, n_steps: int) -> float:
    """Learning rate of minibatch ``step`` (0 .. n_steps-1) on a half cosine from ``lr`` down towards 0
    (SGDR, Loshchilov and Hutter 2017, Eq. (5) with one cycle of ``n_steps``)."""
    return 0.5 * lr * (1.0 + math.cos(math.pi * step / n_steps))


def _from_table(cls, d: dict, source: str, where: str = ""):
    """A frozen config dataclass from a TOML table, its tables (:data:`_TABLES`) built first, lists as
    tuples; an unknown key or a bad value raises ValueError naming ``source`` and the table."""
    at = f"{source}: {where}" if where else source
    known = {f.name for f in dataclasses.fields(cls)}
    if not isinstance(d, dict) or set(d) - known:
        bad = sorted(set(d) - known) if isinstance(d, dict) else d
        raise ValueError(f"{at}: unknown key(s) {bad}; known: {sorted(known)}")
    tables = _TABLES.get(cls, {})
    kw = {k: _from_table(tables[k], v, source, f"{where}.{k}".lstrip(".")) if k in tables and v is not None
          else tuple(v) if isinstance(v, list) else v for k, v in d.items()}      # (a family may be None)
    try:
        return cls(**kw)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{at}: {exc}") from None


def _merge_tables(base: dict, d: dict) -> dict:
    """``d`` over ``base``, tables (``[policy.obs]``, ``[distribution.wide]``, ...) key by key."""
    out = dict(base)
    for key, value in d.items():
        out[key] = _merge_tables(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _check_keys(d: dict, source: str, extra: tuple = (), cls=GeneralTrainConfig, where: str = "") -> None:
    """Unknown keys of one file of a ``base`` chain, named with that file (values: on the merged mapping)."""
    known = {f.name for f in dataclasses.fields(cls)} | set(extra) | (set(RETIRED_KEYS) if cls is GeneralTrainConfig else set())
    if set(d) - known:
        raise ValueError(f"{source}: {where[:-1] + ': ' if where else ''}unknown key(s) {sorted(set(d) - known)}; "
                         f"known: {sorted(known)}")
    for key, value in d.items():
        if isinstance(value, dict) and key in _TABLES.get(cls, {}):
            _check_keys(value, source, (), _TABLES[cls][key], f"{where}{key}.")


_TABLES = {GeneralTrainConfig: {"policy": PolicyConfig, "distribution": generator.InstanceDistribution},
           PolicyConfig: {"obs": ObsConfig, "params": TrainParams},
           generator.InstanceDistribution: {k: generator.GeneratorConfig for k in ("generator", "wide", "hilly")}}
"""The tables of a training config file and the dataclass each holds."""


def load_config(path) -> GeneralTrainConfig:
    """A training config file; ``base = "general.toml"`` (relative to it) makes it state only what it
    changes (tables merged key by key, :func:`trainlib.training.read_config_file`; ``name`` is not
    inherited)."""
    from .training import read_config_file

    path = Path(path)
    d = read_config_file(path, check=_check_keys, merge=_merge_tables)
    return GeneralTrainConfig.from_dict(d, str(path))


# --- the expert ------------------------------------------------------------------------------------

class Expert:
    """The exact optimum as a teacher on one course; its speed tables are built once and shared."""

    def __init__(self, course: Course, config: optimal.SolverConfig = EXPERT_SOLVER):
        self.course = course
        self.config = config
        self.problem = optimal.Problem(course.route, course.boundaries_m, course.params, None, course.mass_kg, config)

    def plan(self, state: DriveState) -> np.ndarray | None:
        """Least-energy level indices for segments state.i .. n-1 from ``state``; None if not even full
        power is on time from there."""
        c = self.course
        i = state.i
        if c.is_standing_start(i, state.v_mps, state.t_s):
            prob = self.problem
        else:
            prob = optimal.Problem(*c.rest(i), c.params, state.v_mps, c.mass_kg, self.config)
            prob._tables = tuple(a[i:] for a in self.problem.tables)       # same segments, same speed grid
        try:
            res = optimal.solve(prob.route, prob.boundaries_m, c.params, c.t_max_s - state.t_s, state.v_mps,
                                mass_kg=c.mass_kg, config=self.config, problem=prob, search=False, progress=False)
        except ValueError:
            return None
        return np.searchsorted(np.asarray(c.params.power_levels_kw), res.levels_kw)


def _label_continuation(course: Course, state: DriveState, levels: np.ndarray, obs_cfg: ObsConfig):
    """Observations and expert levels along the expert's continuation ``levels`` from ``state``."""
    X, y = [], []
    i, v, t = state.i, state.v_mps, state.t_s
    for a in levels:
        obs, pv = observe(course, i, v, t, obs_cfg)
        X.append(obs)
        y.append(int(a))
        v, t, i = float(pv["v_mps"][a]), t + float(pv["t_s"][a]), i + 1
    return X, y


def _instance(seed: int, dist: generator.InstanceDistribution, params: TrainParams, seeds: range):
    rng = np.random.default_rng(seed)
    return generator.draw_instance(rng, seeds, dist, params), rng


def collect(task: tuple) -> dict:
    """One instance's labels (a worker task): the expert's trip, or DAgger states of the policy's trip."""
    seed, cfg_dict, state_dict, states_per_trip = task
    torch.set_num_threads(1)
    cfg = GeneralTrainConfig.from_dict(cfg_dict)
    params = cfg.policy.params
    inst, rng = _instance(seed, cfg.distribution, params, generator.TRAIN_SEEDS)
    course = Course.from_instance(inst, params)
    expert = Expert(course)
    start = DriveState(0, params.v_floor_mps, 0.0, 0.0)
    X, y, n_env_steps, n_expert = [], [], 0, 0
    if state_dict is None:                                     # round 0: the expert's own trip
        plan = expert.plan(start)
        n_expert += 1
        if plan is not None:
            X, y = _label_continuation(course, start, plan, cfg.policy.obs)
    else:
        pol = Policy(cfg.policy)
        pol.net.load_state_dict(state_dict)
        trip = drive(pol, course)
        n_env_steps += course.n
        rows = trip["segments"]
        picks = np.unique(rng.choice(course.n, size=min(states_per_trip, course.n), replace=False))
        for i in picks:
            prev = rows[i - 1] if i > 0 else None
            st = start if prev is None else DriveState(int(i), prev["speed_mps"], prev["time_s"], prev["energy_j"])
            plan = expert.plan(st)
            n_expert += 1
            if plan is not None:
                xi, yi = _label_continuation(course, st, plan, cfg.policy.obs)
                X += xi
                y += yi
    return {"X": np.asarray(X, np.float32).reshape(-1, _obs_len(cfg)), "y": np.asarray(y, np.int64),
            "env_steps": n_env_steps + len(y), "expert_calls": n_expert}


def _obs_len(cfg: GeneralTrainConfig) -> int:
    return obs_dim(cfg.policy.params.n_levels, cfg.policy.obs)


# --- validation --------------------------------------------------------------------------------------

def validation_instance(cfg: GeneralTrainConfig, k: int):
    """Validation instance k: a route seed from VALIDATION_SEEDS, drawn from the training distribution."""
    rng = np.random.default_rng([cfg.seed, 1, k])
    return generator.draw_instance(rng, generator.VALIDATION_SEEDS, cfg.distribution, cfg.policy.params)


def validation_optimum(task: tuple) -> float:
    """Exact optimum energy (kWh) of validation instance k (a worker task)."""
    cfg_dict, k = task
    cfg = GeneralTrainConfig.from_dict(cfg_dict)
    return solve_instance(validation_instance(cfg, k), cfg.policy.params)[1].energy_kwh


def validation_optima(cfg: GeneralTrainConfig, n: int, pool=None, progress: bool = True) -> list[float]:
    """Exact optimum energies (kWh) of validation instances 0 .. n-1, in ``pool``'s workers if given."""
    cfg_dict = cfg.to_dict()
    return _map(pool, validation_optimum, [(cfg_dict, k) for k in range(n)], "validation optima", progress)


def solve_instance(inst, params: TrainParams | None = None, config: optimal.SolverConfig | None = None):
    """(course, exact optimum) of an instance on its combined segmentation."""
    course = Course.from_instance(inst, params)
    opt = optimal.solve(inst.route, course.boundaries_m, course.params, inst.t_max_s, mass_kg=inst.mass_kg,
                        config=config, progress=False)
    return course, opt


GAP_FLOOR_KWH = 1.0
"""Denominator floor of the validation gap: a steep, short generated descent can need no energy at
all (optimum 0 kWh); there the gap is the policy's energy in percent of 1 kWh."""


def gaps_pct(policy, courses, optima_kwh, driver=drive) -> np.ndarray:
    """Gap in percent of the policy's (shielded) trips to the optima, 100 (E - E*) / max(E*, 1 kWh);
    +inf where late.  ``driver``: :func:`trainlib.general.drive` (the policy as trained) or
    :func:`trainlib.general.drive_searched`."""
    out = []
    for c, e in zip(courses, optima_kwh):
        r = driver(policy, c)
        out.append(100.0 * (r["energy_kwh"] - e) / max(e, GAP_FLOOR_KWH) if r["on_time"] else math.inf)
    return np.asarray(out)


def gap_summary(gaps) -> dict:
    """Mean (+inf if any trip was late), median, 95th percentile and largest of :func:`gaps_pct` values."""
    g = np.asarray(gaps, float)
    return {"mean_gap_pct": float(np.mean(g)) if np.all(np.isfinite(g)) else math.inf,
            "median_gap_pct": float(np.median(g)), "p95_gap_pct": float(np.quantile(g, 0.95)),
            "max_gap_pct": float(np.max(g))}


# --- training ----------------------------------------------------------------------------------------

def fit(net: nn.Module, X: np.ndarray, y: np.ndarray, epochs: int, batch_size: int, lr: float,
        gen: torch.Generator, lr_schedule: str = "constant") -> float:
    """Fit of the level scores to the expert's levels by cross-entropy, at the rate ``lr`` or, with ``lr_schedule = "cosine"``, :func:`cosine_lr` over the fit's steps; returns the
    last epoch's mean loss."""
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    Xt, yt = torch.as_tensor(X), torch.as_tensor(y)
    loss_fn = nn.CrossEntropyLoss()
    last = math.nan
    n_steps, step = epochs * -(-Xt.shape[0] // batch_size), 0
    for _ in range(epochs):
        perm = torch.randperm(Xt.shape[0], generator=gen)
        tot, cnt = 0.0, 0
        for s in range(0, perm.numel(), batch_size):
            idx = perm[s:s + batch_size]
            if lr_schedule == "cosine":
                for group in opt.param_groups:
                    group["lr"] = cosine_lr(lr, step, n_steps)
                step += 1
            loss = loss_fn(net(Xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += loss.item() * idx.numel()
            cnt += idx.numel()
        last = tot / max(cnt, 1)
    net.eval()
    return last


def _map(pool, fn, tasks, desc: str, progress: bool):
    from tqdm.auto import tqdm

    it = map(fn, tasks) if pool is None else pool.imap(fn, tasks)
    return list(tqdm(it, total=len(tasks), desc=desc, leave=False, disable=not progress))


def train_general(cfg: GeneralTrainConfig, out_dir=None, progress: bool = True) -> dict:
    """Train the route-general policy by DAgger against the exact optimum (module doc); write ``out_dir``."""
    import multiprocessing as mp

    from tqdm.auto import tqdm

    t_wall = time.perf_counter()
    commit = _commit()                            # the code that trains (HEAD may move during training)
    torch.set_num_threads(1)
    # --- seeding ---------------------------------------------------------------------------------
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    policy = Policy(cfg.policy)
    cfg_dict = cfg.to_dict()
    pool = mp.get_context("spawn").Pool(cfg.workers) if cfg.workers > 1 else None
    try:
        # validation instances and their exact optima (model selection only on these)
        n_val = cfg.validation_instances
        val_opt = validation_optima(cfg, n_val, pool, progress)
        val_courses = [Course.from_instance(validation_instance(cfg, k), cfg.policy.params) for k in range(n_val)]

        X = np.zeros((0, _obs_len(cfg)), np.float32)
        y = np.zeros(0, np.int64)
        history, best = [], (math.inf, None, -1)
        env_steps = expert_calls = 0
        rounds = tqdm(range(cfg.rounds + 1), desc=cfg.name, disable=not progress)
        for r in rounds:
            n = cfg.first_instances if r == 0 else cfg.instances_per_round
            seeds = rng.integers(0, 2**63 - 1, size=n)
            sd = None if r == 0 else {k: v.clone() for k, v in policy.net.state_dict().items()}
            tasks = [(int(s), cfg_dict, sd, cfg.states_per_trip) for s in seeds]
            for res in _map(pool, collect, tasks, f"round {r}", progress):
                X = np.concatenate([X, res["X"]])
                y = np.concatenate([y, res["y"]])
                env_steps += res["env_steps"]
                expert_calls += res["expert_calls"]
            loss = float(np.mean([fit(net, X, y, cfg.epochs, cfg.batch_size, cfg.lr, gen, cfg.lr_schedule)
                                  for net in policy.networks]))                            # members one by one
            g = gaps_pct(policy, val_courses, val_opt)
            val = gap_summary(g)
            mean_gap = val["mean_gap_pct"]
            history.append({"round": r, "labels": int(y.size), "loss": loss, **{f"val_{k}": v for k, v in val.items()},
                            "env_steps": env_steps, "expert_calls": expert_calls,
                            "wall_s": round(time.perf_counter() - t_wall, 1)})
            rounds.set_postfix(labels=y.size, loss=f"{loss:.3f}", val_gap=f"{mean_gap:.2f}%", refresh=False)
            if mean_gap < best[0]:
                best = (mean_gap, {k: v.clone() for k, v in policy.net.state_dict().items()}, r)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    wall = time.perf_counter() - t_wall
    if best[1] is not None:
        policy.net.load_state_dict(best[1])
    summary = {"commit": commit, "name": cfg.name, "seed": cfg.seed, "rounds": cfg.rounds, "selected_round": best[2],
               "selected_val_mean_gap_pct": best[0], "labels": int(y.size), "env_steps": env_steps,
               "expert_calls": expert_calls, "wall_s": round(wall, 1),
               "validation": {"seeds": "trainlib.generator.VALIDATION_SEEDS", "instances": n_val},
               "history": history}
    if out_dir is not None:
        save_policy(policy, out_dir, cfg, summary)
    return {"policy": policy, **summary}


# --- saving and loading ----------------------------------------------------------------------------

def _sha256(path: Path) -> str:
    return sha256_file(path, what="policy")          # in chunks, bounded (a link to an endless file is refused)


def _commit() -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(REPO_DIR), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def save_policy(policy: Policy, out_dir, cfg: GeneralTrainConfig, summary: dict, overwrite: bool = False) -> Path:
    """Write ``policy.pt``, ``config.json``, ``training.json`` into ``out_dir`` (refuses to overwrite)."""
    out = Path(out_dir)
    if (out / "policy.pt").exists() and not overwrite:
        raise ValueError(f"{out}: a policy is already there (pass --overwrite to replace it)")
    out.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()                  # to a buffer: a file name would be stored in the archive (its pid)
    torch.save(policy.net.state_dict(), buf)
    atomic_write_bytes(out / "policy.pt", buf.getvalue())
    atomic_write_text(out / "config.json", json.dumps(policy.config.to_dict(), indent=2) + "\n")
    info = {"command": " ".join(["python", "-m", "trainlib"] + sys.argv[1:]) if sys.argv[0].endswith("trainlib")
            or "trainlib" in sys.argv[0] else " ".join(sys.argv), "commit": summary.get("commit") or _commit(),
            "train_config": cfg.to_dict(), "sha256_policy_pt": _sha256(out / "policy.pt"),
            **{k: v for k, v in summary.items() if k != "policy"}}
    atomic_write_text(out / "training.json", json.dumps(info, indent=2, default=float) + "\n")
    return out


def load_policy(path=None) -> Policy:
    """Load a policy folder (default: the shipped ``models/general``); checks the weights' sha256."""
    d = Path(path) if path is not None else SHIPPED_POLICY_DIR
    try:
        try:
            cfg = PolicyConfig.from_dict(json.loads((d / "config.json").read_text()))
        except (ValueError, KeyError, TypeError) as exc:           # a bad value: name the file and the field
            if isinstance(exc, json.JSONDecodeError):
                raise
            raise ValueError(f"{d / 'config.json'}: {type(exc).__name__ + ' ' if isinstance(exc, KeyError) else ''}"
                             f"{exc}") from None
        info = json.loads((d / "training.json").read_text())
        if _sha256(d / "policy.pt") != info.get("sha256_policy_pt"):
            raise ValueError(f"{d / 'policy.pt'}: sha256 does not match training.json (file changed or damaged)")
        sd = load_torch(d / "policy.pt", "policy")
        pol = Policy(cfg)
        pol.net.load_state_dict(sd)
    except ValueError:
        raise
    except (OSError, KeyError, TypeError, json.JSONDecodeError, RuntimeError, EOFError) as exc:
        raise ValueError(f"{d}: not a readable policy folder ({type(exc).__name__}: {exc})") from None
    return pol


# --- the generalisation benchmark's suite -------------------------------------------------------------

TRACKS_DIR = REPO_DIR / "data" / "ttobench" / "tracks"
"""The TTOBench tracks of the benchmark suite."""


def benchmark_suite(n_generated: int = 50) -> list[tuple[str, tuple]]:
    """The fixed test suite of bench/generalisation.py as (group, spec) pairs (instances are built from
    the specs by :func:`build_instance`): ``n_generated`` routes from TEST_SEEDS at slack ~ U(0.05, 0.8)
    and mass ~ U(0.8, 1.2) x nominal, the default route at 15 000 s, every TTOBench track at slacks
    0.1 / 0.3 / 0.6 and masses 0.9 / 1.0 / 1.1."""
    rng = np.random.default_rng(20261216)
    items = []
    for k in range(n_generated):
        s, m = float(rng.uniform(0.05, 0.8)), float(rng.uniform(0.8, 1.2))
        items.append(("generated", ("gen", generator.TEST_SEEDS.start + k, s, m)))
    items.append(("default", ("default", None, None, 1.0)))
    for path in sorted(TRACKS_DIR.glob("*.json")):
        for s in (0.1, 0.3, 0.6):
            for m in (0.9, 1.0, 1.1):
                items.append(("ttobench", ("track", str(path), s, m)))
    return items


def build_instance(spec, params: TrainParams):
    """The instance of a suite spec."""
    kind, ref, s, m = spec
    if kind == "gen":
        return generator.make_instance(generator.generate_route(ref), s, m, params)
    if kind == "default":
        r = default_route()
        return generator.Instance(r, params.mass_kg, 15000.0, 15000.0 / generator.full_power_time_s(r, params) - 1.0,
                                  "default route")
    return generator.make_instance(load_route(ref), s, m, params, label=Path(ref).stem)


def plan_floor_m(course: Course, state: DriveState, levels) -> float:
    """Distance the planned trip spends at the 0.1 m/s speed floor (a stall, issue 29 fault 2): its level
    indices ``levels`` (segments state.i ..) simulated exactly from ``state``.  The plan is the policy's
    and is reported as it is; the exact optimum beside it refuses stalls (``optimal.solve``)."""
    route, b = course.rest(state.i)
    trip = simulate_trip(route, course.levels_w[np.asarray(levels, dtype=np.int64)], course.params, state.v_mps,
                         boundaries_m=b, mass_kg=course.mass_kg)
    return trip.floor_m


_POLICIES: dict[str, Policy] = {}


def evaluate_instance(task) -> dict:
    """One suite instance (a worker task): the policy (what it is told searched before departure and
    the trip improved by rollout and polished, :func:`trainlib.general.drive_searched`; the policy as
    trained beside it, ``policy_*``, the views' pick before the rollout, ``views_*``, and the rollout's
    trip before the polish, ``rollout_*``), the exact
    optimum, best constant, heuristic.

    ``task`` = (group, spec, policy): a :class:`Policy` or a policy folder (None: the shipped one),
    loaded once per process."""
    torch.set_num_threads(1)
    group, spec, policy = task
    if not isinstance(policy, Policy):
        key = str(policy)
        if key not in _POLICIES:
            _POLICIES[key] = load_policy(policy)
        policy = _POLICIES[key]
    params = policy.config.params
    inst = build_instance(spec, params)
    course = Course.from_instance(inst, params)
    t0 = time.perf_counter()
    res = drive_searched(policy.frozen(), course)
    t_drive = time.perf_counter() - t0
    t0 = time.perf_counter()
    opt = optimal.solve(inst.route, course.boundaries_m, params, inst.t_max_s, mass_kg=inst.mass_kg, progress=False)
    t_opt = time.perf_counter() - t0
    best = baselines.best_constant_on_time(inst.route, params, inst.t_max_s, mass_kg=inst.mass_kg)["lowest_fine"]
    heur = baselines.punctual_heuristic(inst.route, course.boundaries_m, params, inst.t_max_s, mass_kg=inst.mass_kg)
    best_e = best["energy_kwh"] if best else math.nan
    return {"group": group, "instance": inst.label, "length_km": inst.route.length_m / 1000.0, "slack": inst.slack,
            "mass_t": inst.mass_kg / 1000.0, "t_max_s": inst.t_max_s, "n_segments": course.n,
            "energy_kwh": res["energy_kwh"], "arrival_s": res["arrival_s"], "on_time": bool(res["on_time"]),
            "shielded": res["shielded"], "optimum_kwh": opt.energy_kwh, "optimum_arrival_s": opt.arrival_s,
            "gap_pct": _gap(res["energy_kwh"], opt.energy_kwh),
            "best_constant_kw": best["power_kw"] if best else None, "best_constant_kwh": best_e,
            "gap_vs_best_constant_pct": _gap(res["energy_kwh"], best_e),
            "best_constant_gap_pct": _gap(best_e, opt.energy_kwh),
            "heuristic_kwh": heur["energy_kwh"], "heuristic_on_time": bool(heur["arrival_s"] <= inst.t_max_s),
            "heuristic_gap_pct": _gap(heur["energy_kwh"], opt.energy_kwh),
            "decision_ms": res["observe_ms"] + res["network_ms"], "network_ms": res["network_ms"],
            "slack_scale": res["slack_scale"], "mass_scale": res["mass_scale"], "grade_scale": res["grade_scale"],
            "search_ms": res["search_ms"], "policy_kwh": res["policy_energy_kwh"], "policy_on_time": bool(res["policy_on_time"]),
            "policy_gap_pct": _gap(res["policy_energy_kwh"], opt.energy_kwh),
            "views_kwh": res["views_energy_kwh"], "views_gap_pct": _gap(res["views_energy_kwh"], opt.energy_kwh),
            "rollout_steps": res["rollout_steps"], "rollout_kwh": res["rollout_energy_kwh"],
            "rollout_gap_pct": _gap(res["rollout_energy_kwh"], opt.energy_kwh),
            "polish_moves": res["polish_moves"], "drive_s": t_drive, "optimum_s": t_opt,
            "floor_m": plan_floor_m(course, DriveState(0, params.v_floor_mps, 0.0, 0.0), res["levels"])}



# --- command line: train-general, drive ------------------------------------------------------------

def replan_course(route, t_max_s: float, mass_kg: float, params: TrainParams, from_m: float) -> tuple[Course, int]:
    """The course with a boundary added at ``from_m`` (if it is not one already) and that boundary's index."""
    base = Course(route, t_max_s, mass_kg, params)
    b = base.boundaries_m
    if from_m <= 0:
        return base, 0
    near = np.flatnonzero(np.abs(b - from_m) < 1.0)
    if near.size:
        return base, int(near[0])
    nb = np.sort(np.append(b, from_m))
    return Course(route, t_max_s, mass_kg, params, boundaries_m=nb), int(np.searchsorted(nb, from_m))


def _gap(energy_kwh: float, optimum_kwh: float) -> float:
    """:func:`trainlib.optimal.gap_pct` as a table number (NaN where the optimum needs 0 kWh: no percentage)."""
    g = optimal.gap_pct(energy_kwh, optimum_kwh)
    return math.nan if g is None else g


def optimum_from(course: Course, state: DriveState, config: optimal.SolverConfig | None = None):
    """The exact optimum of the rest of the trip from ``state`` (None if not even full power is on time)."""
    c = course
    route, b = c.rest(state.i)
    try:
        return optimal.solve(route, b, c.params, c.t_max_s - state.t_s, state.v_mps, mass_kg=c.mass_kg,
                             config=config, progress=False)
    except ValueError:
        return None


def _finite(name: str, value, lo: float, hi: float, unit: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ValueError(f"--{name}: must lie in [{lo:g}, {hi:g}] {unit}, got {value!r}")
    return v


def _count(name: str, value, hi: int = len(SEARCH_VIEWS)) -> int:
    try:
        n = int(str(value))
    except ValueError:
        n = -1
    if not 0 <= n <= hi:
        raise ValueError(f"--{name}: must be a whole number in [0, {hi}], got {value!r}")
    return n


def plan_drive(policy=None, route=None, *, t_max_s: float | None, mass_t: float | None = None, from_km: float = 0.0,
               speed_kmh: float | None = None, elapsed_s: float | None = None, search: bool = True,
               rollout=None, polish=None) -> dict:
    """What ``python -m trainlib drive`` computes (a dict; printing is the caller's): the advice of the
    policy folder ``policy`` (None: the shipped one) on ``route`` (a path; None: the default route) for
    the time target ``t_max_s`` and ``mass_t`` tonnes (None: nominal), replanned from ``from_km`` at
    ``speed_kmh`` with ``elapsed_s`` gone; ``search=False`` drives the policy as trained, else
    :func:`trainlib.general.drive_searched` with ``rollout`` / ``polish`` (None: its defaults).  A bad
    value raises ValueError naming the drive command's flag."""
    policy = load_policy(policy)
    params = policy.config.params
    route = load_route(route)
    mass_t = _finite("mass-t", mass_t if mass_t is not None else params.mass_kg / 1000.0,
                     0.5 * params.mass_kg / 1000.0, 2.0 * params.mass_kg / 1000.0, "t (0.5-2 x the nominal train)")
    mass = mass_t * 1000.0
    if t_max_s is None:
        raise ValueError("--t-max: the time target in seconds is required")
    t_max = _finite("t-max", t_max_s, 1.0, 1e7, "s")
    from_m = _finite("from-km", from_km, 0.0, route.length_m / 1000.0, "km (the route's length)") * 1000.0
    if from_m >= route.length_m - 1.0:
        raise ValueError(f"--from-km: {from_km} is at or past the end of the route ({route.length_m / 1000:.3f} km)")
    course, i = replan_course(route, t_max, mass, params, from_m)
    if from_m > 0 or speed_kmh is not None or elapsed_s is not None:
        cap_kmh = float(course.vmax[int(course.edges[i])]) * 3.6
        v = _finite("speed-kmh", 0.0 if speed_kmh is None else speed_kmh, 0.0, cap_kmh,
                    f"km/h (the limit at {from_m / 1000:.3f} km)") / 3.6
        v = max(v, params.v_floor_mps)
        t0 = _finite("elapsed-s", 0.0 if elapsed_s is None else elapsed_s, 0.0, 1e7, "s")
        state = DriveState(i, v, t0, 0.0)
    else:
        state = DriveState(0, params.v_floor_mps, 0.0, 0.0)
    if not search:
        res = drive(policy.frozen(), course, state)
        res = {**res, "search_ms": 0.0, "policy_energy_kwh": res["energy_kwh"], "views_energy_kwh": res["energy_kwh"],
               "rollout_steps": 0, "rollout_energy_kwh": res["energy_kwh"], "polish_moves": 0}
    else:
        told = {param: _count(flag, value) for flag, param, value in (("rollout", "rollout", rollout),
                                                                      ("polish", "polished", polish))
                if value is not None}                     # the ones given, as drive_searched's arguments
        res = drive_searched(policy.frozen(), course, state, **told)
    opt = optimum_from(course, state)
    fastest = course.full_power_time_s(state.i, state.v_mps) + state.t_s
    feasible = fastest <= t_max
    rows = [{"start_km": r["start_m"] / 1000.0, "end_km": r["end_m"] / 1000.0, "power_kw": r["power_kw"],
             "speed_kmh_at_end": r["speed_mps"] * 3.6, "time_s_at_end": r["time_s"], "shielded": r["shielded"]}
            for r in res["segments"]]
    out = {"route": route.name, "t_max_s": t_max, "mass_t": mass_t, "from_km": from_m / 1000.0,
           "start_speed_kmh": state.v_mps * 3.6, "elapsed_s": state.t_s, "feasible": bool(feasible),
           "fastest_arrival_s": fastest, "energy_kwh": res["energy_kwh"], "arrival_s": res["arrival_s"],
           "on_time": bool(res["on_time"]), "floor_m": plan_floor_m(course, state, res["levels"]),
           "optimum_energy_kwh": None if opt is None else opt.energy_kwh,
           "optimum_arrival_s": None if opt is None else opt.arrival_s + state.t_s,
           **({"gap_pct": None, "gap_kwh": None, "gap_reason": "no optimum: not even full power is on time"}
              if opt is None else optimal.gap_fields(res["energy_kwh"], opt.energy_kwh)),
           "levels_kw": [r["power_kw"] for r in res["segments"]],
           "optimum_levels_kw": None if opt is None else [float(x) for x in opt.levels_kw],
           "boundaries_m": [float(x) for x in course.boundaries_m[state.i:]],
           "decision_ms": res["observe_ms"] + res["network_ms"], "network_ms": res["network_ms"],
           "slack_scale": res["slack_scale"], "mass_scale": res["mass_scale"], "grade_scale": res["grade_scale"],
           "search_ms": res["search_ms"], "views_energy_kwh": res["views_energy_kwh"],
           "rollout_steps": res["rollout_steps"], "rollout_energy_kwh": res["rollout_energy_kwh"],
           "polish_moves": res["polish_moves"],
           "policy_energy_kwh": res["policy_energy_kwh"], "segments": rows}
    return out


def format_drive(out: dict) -> str:
    import pandas as pd

    df = pd.DataFrame(out["segments"])
    if out["optimum_levels_kw"] is not None:
        df["optimum_kw"] = out["optimum_levels_kw"]
    lines = [f"route {out['route']}, t_max {out['t_max_s']:.0f} s, mass {out['mass_t']:.0f} t, from km "
             f"{out['from_km']:.3f} at {out['start_speed_kmh']:.1f} km/h, {out['elapsed_s']:.0f} s elapsed",
             df.to_string(index=False, float_format=lambda x: f"{x:.1f}")]
    if not out["feasible"]:
        lines.append(f"infeasible: even full power from here arrives at {out['fastest_arrival_s']:.1f} s > t_max "
                     f"{out['t_max_s']:.1f} s; the advice is the fastest trip")
    lines.append(f"policy: {out['energy_kwh']:.1f} kWh, arrival {out['arrival_s']:.1f} s "
                 f"({'on time' if out['on_time'] else 'LATE'}), told {out['slack_scale']:g} x the slack, "
                 f"{out['mass_scale']:g} x the mass and {out['grade_scale']:g} x the grades"
                 + (f" (searched in {out['search_ms']:.0f} ms; as trained: {out['policy_energy_kwh']:.1f} kWh)"
                    if out["search_ms"] > 0 else ""))
    if out["floor_m"] > 0:
        lines.append(f"stall: the plan crawls {out['floor_m']:.0f} m at the speed floor (the thesis's "
                     f"numerical device, not a way to drive); the exact optimum beside it never stalls")
    if out["optimum_energy_kwh"] is not None:
        gap = (f"gap {out['gap_pct']:+.2f} %" if out["gap_pct"] is not None else
               f"gap {out['gap_kwh']:+.1f} kWh (the optimum needs 0 kWh: no percentage)")
        lines.append(f"exact optimum: {out['optimum_energy_kwh']:.1f} kWh, arrival {out['optimum_arrival_s']:.1f} s; "
                     + gap)
    lines.append(f"one decision: {out['decision_ms']:.3f} ms (network {out['network_ms']:.3f} ms)")
    return "\n".join(lines)
