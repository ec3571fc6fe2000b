"""DQN training with model selection, run directories, and the trained run's evaluation and advice.

The whole algorithm is :func:`train`, top to bottom (CleanRL style; thesis 2.4-2.5); what is not the
algorithm is a small helper it calls (Stable-Baselines3 style): :func:`evaluate` (greedy trips by
:func:`trainlib.env.rollout`), :func:`run_episode` (step 2's inner loop), :func:`select_model` (Eq. 32), :func:`save_checkpoint` /
:func:`load_checkpoint`, :class:`Stopwatch` (timing probes), :func:`write_run` and
:func:`write_run_figures`.  The env is :func:`trainlib.wrappers.make_env` of the config's ``[env]``.

1. seeding block: ``numpy.random.default_rng(seed)`` (exploration, replay sampling),
   ``torch.manual_seed(seed)`` (initial weights, dropout), ``env.reset(seed=seed)`` (mass,
   boundary noise);
2. per episode k = 0..N-1: eps_k and alpha_k by Eqs. (24)-(25), (30)-(31); one
   epsilon-greedy action per segment; each transition into the ring replay buffer; once the
   buffer holds a batch, one Huber-loss gradient step (Adam) per environment step
   (Eqs. 26-29), plus a soft target update (Eq. 23) if configured;
3. target copy every ``target_every`` episodes (when not soft);
4. every ``eval_every`` episodes a greedy evaluation at the nominal mass without boundary noise;
   the policy weights of each evaluation are kept;
5. at the end, model selection by R*_i = R_i + the centred moving average (window w) of the
   evaluation rewards (Eq. 32); the selected weights are saved as ``model.pt``.

A checkpoint (``checkpoint.pt``: networks, optimiser, buffer, every RNG state, history and the
evaluation snapshots) is written every ``checkpoint_every`` episodes; ``train(..., resume=True)``
continues from it and ends bit-identical to an uninterrupted run.

Run folders (beyond the thesis): a folder is trained into under an exclusive lock
(``.train.lock``); every file is written atomically (a unique temporary name in the folder, then
``os.replace``); ``summary.json`` comes last and records the sha256 of the model, config and
boundaries files and a fingerprint of the route the run was trained on (grid, heights, speed
limits, stops), so :func:`load_run` refuses a folder whose files do not belong together, a route
file that changed since training, or a boundaries file that does not match the model.  The
``train`` command refuses a folder holding a run unless ``--resume`` or ``--overwrite`` is given.
"""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import math
import shutil
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import optimal
from .fileio import atomic_write_text, atomic_writer, load_torch, sha256_file
from tqdm.auto import tqdm

from .dqn import (NStepAccumulator, QNetwork, ReplayBuffer, epsilon_greedy, greedy_action, halflife_decay, learn_step,
                  soft_update, store_transition)
from .env import EnvConfig, Rollout, TrainPowerEnv, rollout
from .wrappers import make_env
from .physics import TrainParams, check_t_max, simulate_trip
from .route import RawRoute, Route, SpeedZone, build_route

REPO_DIR = Path(__file__).resolve().parents[1]
CONFIG_DIR = REPO_DIR / "configs"
RUNS_DIR = REPO_DIR / "runs"


@dataclass(frozen=True)
class TrainConfig:
    """One experiment: route, environment, agent and training loop (thesis 3.6-3.10)."""

    name: str = "baseline"
    """Experiment name (run directory name by default)."""
    description: str = ""
    """Free text: which thesis section and figure the experiment reproduces."""
    route: str | dict = "default"
    """"default" (data/kybartai_paneriai), a route file/folder path, or an inline table of points."""
    route_sigma_m: float | None = 1000.0
    """Gaussian smoothing sigma of the route in metres (thesis 3.1); 0 (or None) interpolates linearly."""
    route_srtm_dir: str | None = None
    """Folder of SRTM .hgt tiles filling the heights of a CSV/GPX route that has none (None: the file's own)."""
    episodes: int = 3000
    """Number of training episodes N (thesis 3.6)."""
    seed: int = 0
    """Seed of every random draw of the run."""
    gamma: float = 0.99
    """Discount factor gamma (Eq. 21; thesis 3.6)."""
    buffer_size: int = 1000
    """Replay buffer capacity in transitions (thesis 3.6)."""
    batch_size: int = 128
    """Replay batch size; learning starts once the buffer holds one batch (thesis 3.6)."""
    eps_max: float = 1.0
    """Initial exploration rate epsilon_max (Eq. 24; thesis 3.6)."""
    eps_halflives: float = 8.0
    """Number of epsilon half-lives over the N episodes (Eq. 25; thesis 3.6)."""
    lr_max: float = 1e-4
    """Initial Adam learning rate alpha_max (Eq. 30; thesis 3.6)."""
    lr_halflives: float = 2.0
    """Number of learning-rate half-lives over the N episodes (Eq. 31; thesis 3.6)."""
    target_update: str = "copy"
    """Target network update: "copy" every target_every episodes or "soft" with tau per learning step (Eq. 23)."""
    target_every: int = 20
    """Episodes between target copies (thesis 3.6)."""
    tau: float = 0.0016
    """Soft update rate tau per learning step (Eq. 23; thesis 3.9)."""
    hidden: int = 128
    """Width of both hidden layers (thesis 2.4)."""
    dropout: float = 0.0
    """Dropout probability between the hidden layers of the policy network (thesis 3.9)."""
    eval_every: int = 10
    """Episodes between greedy evaluation runs (thesis 2.5)."""
    selection_window: int = 10
    """Window w of the centred moving average of evaluation rewards in Eq. (32)."""
    checkpoint_every: int = 250
    """Episodes between checkpoints (the last episode always checkpoints)."""
    torch_threads: int = 1
    """torch.set_num_threads during training (1 is fastest for a 128-wide MLP here)."""
    # --- learner options beyond the thesis (all OFF by default: the defaults are the thesis's DQN) ---
    double_dqn: bool = False
    """Double-DQN target: the policy net picks argmax_a' Q(s', a'), the target net values it (van Hasselt 2016); thesis: False."""
    n_step: int = 1
    """n of n-step returns stored in the replay buffer, bootstrapped with gamma^n (Sutton & Barto 7.1); thesis: 1."""
    selection_masses: tuple = ()
    """Mass factors evaluated besides the nominal mass at every evaluation; Eq. (32) then ranks the mean reward over all; thesis: () (nominal only)."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """Environment settings: state, lookahead, reward, segmentation, noise, mass randomisation."""
    params: TrainParams = field(default_factory=TrainParams)
    """Train parameters (thesis 3.3)."""

    def __post_init__(self) -> None:
        for name in ("gamma", "eps_max", "eps_halflives", "lr_max", "lr_halflives", "tau", "dropout"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"TrainConfig.{name} must be a finite number, got {v!r}")
        if self.route_sigma_m is not None and (isinstance(self.route_sigma_m, bool) or not isinstance(
                self.route_sigma_m, (int, float)) or not (math.isfinite(self.route_sigma_m) and self.route_sigma_m >= 0)):
            raise ValueError(f"TrainConfig.route_sigma_m must be a number >= 0 (0: no smoothing), got {self.route_sigma_m!r}")
        ints = ("episodes", "buffer_size", "batch_size", "target_every", "hidden", "eval_every",
                "selection_window", "checkpoint_every", "torch_threads", "n_step")
        for name in ints:
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"TrainConfig.{name} must be a positive integer, got {v!r}")
        if self.batch_size > self.buffer_size:
            raise ValueError(f"TrainConfig.batch_size ({self.batch_size}) exceeds buffer_size ({self.buffer_size})")
        for name, rule, ok in (("gamma", "lie in (0, 1]", lambda v: 0 < v <= 1), ("eps_max", "lie in [0, 1]", lambda v: 0 <= v <= 1),
                               ("eps_halflives", "be >= 0", lambda v: v >= 0), ("lr_halflives", "be >= 0", lambda v: v >= 0),
                               ("lr_max", "be positive", lambda v: v > 0), ("tau", "lie in (0, 1]", lambda v: 0 < v <= 1),
                               ("dropout", "lie in [0, 1)", lambda v: 0 <= v < 1)):
            if not ok(getattr(self, name)):
                raise ValueError(f"TrainConfig.{name} must {rule}, got {getattr(self, name)!r}")
        if self.target_update not in ("copy", "soft"):
            raise ValueError(f"TrainConfig.target_update must be 'copy' or 'soft', got {self.target_update!r}")
        if not isinstance(self.double_dqn, bool):
            raise ValueError(f"TrainConfig.double_dqn must be true or false, got {self.double_dqn!r}")
        if not (isinstance(self.selection_masses, tuple)
                and all(isinstance(f, (int, float)) and not isinstance(f, bool) and 0.5 <= f <= 2.0
                        for f in self.selection_masses)):
            raise ValueError(f"TrainConfig.selection_masses must be a list of mass factors in [0.5, 2], "
                             f"got {self.selection_masses!r}")
        if not (isinstance(self.seed, int) and not isinstance(self.seed, bool) and 0 <= self.seed < 2 ** 32):
            raise ValueError(f"TrainConfig.seed must be an integer in [0, 2^32), got {self.seed!r}")
        if self.route_srtm_dir is not None and not isinstance(self.route_srtm_dir, str):
            raise ValueError(f"TrainConfig.route_srtm_dir must be a folder name, got {self.route_srtm_dir!r}")

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["env"] = self.env.to_dict()
        d["params"] = self.params.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "config") -> "TrainConfig":
        """Build from a (TOML or JSON) mapping; an unknown key raises ValueError naming source and key."""
        d = dict(d)
        for key, off in RETIRED_KEYS.items():        # the config.json of runs trained while they were options
            if key in d and d.pop(key) != off:
                raise ValueError(f"{source}: {key} is no longer an option (git checkout 552e11b to train with it)")
        check_config_keys(d, source)
        env = d.pop("env", {})
        params = d.pop("params", {})
        if isinstance(d.get("selection_masses"), list):
            d["selection_masses"] = tuple(d["selection_masses"])
        try:
            env = EnvConfig.from_dict(env, source)
            return cls(env=env, params=TrainParams.from_dict(params), **d)
        except (TypeError, ValueError) as exc:
            msg = str(exc)
            raise ValueError(msg if msg.startswith(f"{source}:") else f"{source}: {msg}") from exc


RETIRED_KEYS = {"dueling": False, "grad_clip": None, "reward_scale": 1.0, "eps_min": 0.0, "lr_min": 0.0}
"""Learner options of earlier runs (docs/history.md) a file may still hold at their thesis value."""


def check_config_keys(d: dict, source: str, extra: tuple = ()) -> None:
    """Refuse an unknown key of an experiment mapping (top level, ``[env]``, ``[params]``), naming source and key."""
    known = {f.name for f in dataclasses.fields(TrainConfig)} | set(RETIRED_KEYS)
    for key in d:
        if key not in known and key not in extra:
            raise ValueError(f"{source}: unknown key {key!r} (known: {sorted(known)})")
    tables = {"env": EnvConfig.file_keys(), "params": [f.name for f in dataclasses.fields(TrainParams)]}
    for table, names in tables.items():
        sub = d.get(table, {})
        if not isinstance(sub, dict):
            raise ValueError(f"{source}: '{table}' must be a table")
        for key in sub:
            if key not in names:
                raise ValueError(f"{source}: unknown key '{table}.{key}' (known: {sorted(names)})")


def _read_toml(path: Path) -> dict:
    if path.is_dir():
        raise ValueError(f"{path}: is a folder; give an experiment TOML file (e.g. configs/final.toml)")
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ValueError(f"{path}: config file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a UTF-8 TOML file (byte {exc.start}: {exc.reason})") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the config ({exc.strerror or type(exc).__name__})") from None


MERGED_TABLES = ("env", "params")
"""Tables a file merges key by key into its base's; any other key (``route`` too) replaces the base's value."""


def merge_experiment(merged: dict, d: dict) -> dict:
    """A file's keys over its base's: ``[env]``/``[params]`` key by key, any other key replaced."""
    for key, value in d.items():
        if key in MERGED_TABLES and isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


def read_config_file(path, _chain: tuple = (), check=check_config_keys, merge=merge_experiment) -> dict:
    """The mapping of an experiment file with its ``base`` chain applied (``name`` not set).

    ``base = "final.toml"`` (relative to the file) makes the file state only what it changes:
    ``merge(base's mapping, file's)`` (default :func:`merge_experiment`).  Chains are allowed,
    cycles refused.  A relative ``route``/``route_srtm_dir`` is resolved against the file that
    states it.  Every problem is a ``ValueError`` naming the file (``check(d, source, extra)``
    refuses unknown keys).
    """
    path = Path(path)
    d = _read_toml(path)
    check(d, str(path), extra=("base",))
    for key in ("route", "route_srtm_dir"):
        value = d.get(key)
        if isinstance(value, str) and not (key == "route" and value == "default"):
            p = Path(value)
            d[key] = str(p if p.is_absolute() else (path.parent / p).resolve())
    if "base" not in d:
        return d
    base = d.pop("base")
    if not isinstance(base, str) or not base:
        raise ValueError(f"{path}: base must name another experiment file (relative to this one), got {base!r}")
    base_path = Path(base) if Path(base).is_absolute() else path.parent / base
    chain = _chain + (path.resolve(),)
    if base_path.resolve() in chain:
        names = " -> ".join(p.name for p in chain + (base_path.resolve(),))
        raise ValueError(f"{path}: base chain is a cycle ({names})")
    try:
        merged = read_config_file(base_path, chain, check, merge)
    except ValueError as exc:
        raise ValueError(f"{path}: base {base!r}: {exc}") from None
    merged.pop("name", None)                         # a name belongs to its file
    return merge(merged, d)


def load_config(path) -> TrainConfig:
    """Read a TOML experiment file (top-level TrainConfig keys, ``[env]``, ``[params]``, ``route``, ``base``).

    The file's ``base`` chain is applied (:func:`read_config_file`); the name defaults to the
    file's stem.  A relative route path is resolved against the TOML file that states it.
    """
    path = Path(path)
    d = read_config_file(path)
    d.setdefault("name", path.stem)
    return TrainConfig.from_dict(d, source=str(path))


def build_config_route(config: TrainConfig) -> Route:
    """The route of an experiment: the default route, a file/folder, or inline points."""
    spec = config.route
    sigma = config.route_sigma_m
    if isinstance(spec, dict):
        known = {"name", "distance_m", "elevation_m", "zones", "default_limit_kmh"}
        for key in spec:
            if key not in known:
                raise ValueError(f"config {config.name}: unknown key 'route.{key}' (known: {sorted(known)})")
        zones = tuple(SpeedZone(float(a), float(b), float(c)) for a, b, c in spec.get("zones", []))
        raw = RawRoute(name=spec.get("name", config.name), source=f"config {config.name} [route]",
                       distance_m=np.asarray(spec["distance_m"], float),
                       elevation_m=np.asarray(spec["elevation_m"], float), zones=zones,
                       default_limit_kmh=float(spec.get("default_limit_kmh", 90.0)))
        from .route import MIN_ROUTE_LENGTH_M

        if raw.length_m < MIN_ROUTE_LENGTH_M:
            raise ValueError(f"{raw.source}: the route is {raw.length_m:g} m long; at least {MIN_ROUTE_LENGTH_M:g} m")
        return build_route(raw, sigma_m=sigma, ds_m=config.params.step_m)
    from .readers import default_route, load_route

    if spec == "default" and config.route_srtm_dir is None:
        return default_route(sigma_m=sigma, ds_m=config.params.step_m)
    return load_route(None if spec == "default" else spec, sigma_m=sigma, ds_m=config.params.step_m,
                      srtm_dir=config.route_srtm_dir)


# ---------------------------------------------------------------------------
# run folders: fingerprints, atomic writes, the lock
# ---------------------------------------------------------------------------

RUN_FILES = ("checkpoint.pt", "model.pt", "last_model.pt", "config.json", "boundaries.csv", "history.csv",
             "summary.json", "recommendation.csv", "comparison.json")
"""Files a run folder may hold (``--overwrite`` removes these and ``figures/``, nothing else)."""
_LOCK = ".train.lock"


def _sha256_array(a) -> str:
    """sha256 of an array rounded to 1e-6 (m, m/s), so float noise in the last bits does not count."""
    return hashlib.sha256(np.ascontiguousarray(np.round(np.asarray(a, float), 6)).tobytes()).hexdigest()


def route_fingerprint(route: Route) -> dict:
    """What a run was trained on: the route's grid, heights, step speed limits and stops, as sha256."""
    return {"name": route.name, "source": route.raw.source, "length_m": round(route.length_m, 6),
            "n_grid": int(route.x_m.size), "sigma_m": route.sigma_m,
            "sha256": {"x_m": _sha256_array(route.x_m), "elevation_m": _sha256_array(route.elevation_m),
                       "speed_limit_mps": _sha256_array(route.step_speed_limit_mps),
                       "stops_m": _sha256_array(np.asarray(route.stops_m, float))}}


def route_changes(recorded: dict, route: Route) -> list[str]:
    """What differs between a recorded fingerprint and ``route`` (empty if nothing)."""
    now = route_fingerprint(route)
    out = []
    if recorded.get("length_m") != now["length_m"]:
        out.append(f"length {recorded.get('length_m')} m -> {now['length_m']} m")
    if recorded.get("n_grid") != now["n_grid"]:
        out.append(f"grid points {recorded.get('n_grid')} -> {now['n_grid']}")
    for key, label in (("x_m", "grid positions"), ("elevation_m", "heights"),
                       ("speed_limit_mps", "speed limits"), ("stops_m", "stops")):
        if recorded.get("sha256", {}).get(key) != now["sha256"][key] and not (key == "x_m" and out):
            out.append(f"{label} changed")
    return out


def _sha256_file(path: Path) -> str:
    return sha256_file(path, what="run file")        # in chunks, bounded


def atomic_torch_save(obj, path) -> Path:
    """``torch.save`` through :func:`trainlib.fileio.atomic_writer` (a kill mid-write keeps the old file)."""
    with atomic_writer(path, "wb") as fh:
        torch.save(obj, fh)
    return Path(path)


def run_folder_state(out: Path) -> list[str]:
    """Names of the run files present in ``out`` (empty: a fresh or empty folder)."""
    if not out.exists():
        return []
    return [n for n in RUN_FILES if (out / n).exists()] + (["figures/"] if (out / "figures").is_dir() else [])


def _clear_run(out: Path) -> None:
    for n in RUN_FILES:
        if (out / n).exists():
            (out / n).unlink()
    if (out / "figures").is_dir():
        shutil.rmtree(out / "figures")


def _lock(out: Path):
    from filelock import FileLock, Timeout

    lock = FileLock(str(out / _LOCK), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise ValueError(f"{out}: another training is writing into this folder (lock {out / _LOCK} is held); "
                         f"wait for it or choose another --out") from None
    return lock


def _config_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    keys = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            keys += _config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            keys.append(f"{prefix}{k}")
    return keys


# ---------------------------------------------------------------------------
# the helpers the loop calls: acting, storing, evaluation, checkpoints, model selection, timing
# ---------------------------------------------------------------------------

def greedy_trip(policy: QNetwork, env, mass_kg: float | None = None) -> Rollout:
    """One greedy trip (:func:`trainlib.env.rollout`) at ``mass_kg`` (default nominal), no boundary noise (thesis 2.5)."""
    was_training = policy.training
    policy.eval()
    try:
        return rollout(env, lambda obs: greedy_action(policy, obs), mass_kg)
    finally:
        policy.train(was_training)


def evaluate(policy: QNetwork, eval_env, cfg: TrainConfig) -> tuple[dict, Rollout]:
    """The greedy evaluation of an evaluation episode: its history fields and the nominal trip (thesis 2.5).

    With ``selection_masses`` (beyond the thesis) also the mean reward over the nominal and those masses.
    """
    trip = greedy_trip(policy, eval_env)
    fields = {"eval_reward": trip.reward, "eval_energy_kwh": trip.energy_kwh, "eval_arrival_s": trip.arrival_s}
    if cfg.selection_masses:
        m0 = cfg.params.mass_kg
        rewards = [trip.reward] + [greedy_trip(policy, eval_env, m0 * f).reward for f in cfg.selection_masses]
        fields["eval_reward_masses"] = float(np.mean(rewards))
    return fields, trip


def selection_scores(eval_rewards, window: int = 10) -> np.ndarray:
    """R*_i = R_i + centred moving average of the evaluation rewards (thesis Eq. 32).

    The window covers evaluations i - w//2 .. i + (w-1)//2 (pandas ``rolling(w, center=True)``);
    near the ends it is truncated to the evaluations that exist.
    """
    r = np.asarray(eval_rewards, float)
    n = r.size
    lo = np.maximum(np.arange(n) - window // 2, 0)
    hi = np.minimum(np.arange(n) + (window - 1) // 2, n - 1)
    c = np.concatenate([[0.0], np.cumsum(r)])
    return r + (c[hi + 1] - c[lo]) / (hi - lo + 1)


def select_model(history: list[dict], cfg: TrainConfig) -> tuple[list[dict], np.ndarray, int]:
    """Eq. (32) over the evaluation rows of ``history`` (their ``selection_score`` is filled in).

    Returns the evaluation rows, their scores and the index of the selected one.
    """
    eval_rows = [r for r in history if not math.isnan(r["eval_reward"])]
    if not eval_rows:
        raise ValueError(f"run {cfg.name}: {cfg.episodes} episodes give no evaluation (eval_every={cfg.eval_every})")
    ranked = "eval_reward_masses" if cfg.selection_masses else "eval_reward"
    scores = selection_scores([r[ranked] for r in eval_rows], cfg.selection_window)
    for r, s in zip(eval_rows, scores):
        r["selection_score"] = float(s)
    return eval_rows, scores, int(np.argmax(scores))


HISTORY_FIELDS = ("episode", "reward", "loss", "eps", "alpha", "steps", "energy_kwh", "arrival_s", "mass_kg",
                  "eval_reward", "eval_energy_kwh", "eval_arrival_s", "eval_reward_masses", "selection_score")


def history_row(k: int, reward: float, losses: list, eps: float, alpha: float, n_steps: int, last_info: dict,
                mass_kg: float) -> dict:
    """One line of history.csv (the evaluation columns NaN until :func:`evaluate` and :func:`select_model`)."""
    return {"episode": k, "reward": reward, "loss": float(np.mean(losses)) if losses else math.nan,
            "eps": eps, "alpha": alpha, "steps": n_steps, "energy_kwh": last_info["energy_j"] / 3.6e6,
            "arrival_s": last_info["time_s"], "mass_kg": mass_kg,
            "eval_reward": math.nan, "eval_energy_kwh": math.nan, "eval_arrival_s": math.nan,
            "eval_reward_masses": math.nan, "selection_score": math.nan}


def schedules(cfg: TrainConfig, k: int) -> tuple[float, float]:
    """eps_k (Eqs. 24-25) and alpha_k (Eqs. 30-31) of episode k."""
    return (float(halflife_decay(k, cfg.eps_max, cfg.episodes, cfg.eps_halflives)),
            float(halflife_decay(k, cfg.lr_max, cfg.episodes, cfg.lr_halflives)))


class Stopwatch:
    """Timing probes of the loop (summary.json ``timing_s``): ``start()``, then ``lap(name)`` adds the time since."""

    NAMES = ("physics_s", "learn_s", "act_s", "eval_s")

    def __init__(self, totals: dict | None = None):
        self.totals = dict(totals) if totals is not None else {k: 0.0 for k in self.NAMES}
        self._t = time.perf_counter()

    def start(self) -> None:
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.totals[name] += now - self._t
        self._t = now


@dataclass(eq=False)
class Learner:
    """What the loop trains and a checkpoint saves: the networks, the optimiser, the replay buffer
    (and the n-step accumulator, flushed at every episode end)."""

    policy: QNetwork
    target: QNetwork
    optimizer: torch.optim.Optimizer
    buffer: ReplayBuffer
    nstep: NStepAccumulator | None = None

    @classmethod
    def create(cls, cfg: TrainConfig, n_obs: int, n_act: int) -> "Learner":
        """Fresh networks (the target a copy of the policy), Adam at alpha_max, an empty buffer (thesis 2.4)."""
        policy = QNetwork(n_obs, n_act, cfg.hidden, cfg.dropout)
        target = QNetwork(n_obs, n_act, cfg.hidden, 0.0)
        target.load_state_dict(policy.state_dict())
        target.eval()
        optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.lr_max, fused=True)   # fused: ~15 % faster on CPU
        return cls(policy, target, optimizer, ReplayBuffer(cfg.buffer_size, n_obs, discounts=cfg.n_step > 1),
                   NStepAccumulator(cfg.n_step, cfg.gamma) if cfg.n_step > 1 else None)


def run_episode(cfg: TrainConfig, env, obs, learner: Learner, eps: float, rng, clock: "Stopwatch"):
    """One training episode from ``obs`` (just reset): an epsilon-greedy action per segment, each transition
    stored, one learning step (Eqs. 26-29; plus a soft target update, Eq. 23) per step once the buffer
    holds a batch.  Returns (reward, losses, steps, last info)."""
    policy, target, buffer = learner.policy, learner.target, learner.buffer
    ep_reward, losses, done, n_steps = 0.0, [], False, 0
    while not done:
        clock.start()
        action = epsilon_greedy(policy, obs, eps, rng, int(env.action_space.n), eval_mode=cfg.dropout > 0)
        clock.lap("act_s")
        next_obs, reward, done, _, info = env.step(action)
        clock.lap("physics_s")
        store_transition(buffer, learner.nstep, obs, action, reward, next_obs, done)
        if buffer.size >= cfg.batch_size:                                        # Eqs. (26)-(29)
            losses.append(learn_step(policy, target, learner.optimizer, buffer.sample(rng, cfg.batch_size), cfg.gamma,
                                     double=cfg.double_dqn))
            if cfg.target_update == "soft":
                soft_update(target, policy, cfg.tau)                              # Eq. (23)
        clock.lap("learn_s")
        obs = next_obs
        ep_reward += reward
        n_steps += 1
    return ep_reward, losses, n_steps, info


def _rng_state_json(rng: np.random.Generator) -> str:
    return json.dumps(rng.bit_generator.state)


def _set_rng_state(rng: np.random.Generator, s: str) -> None:
    rng.bit_generator.state = json.loads(s)


def _config_json(cfg: TrainConfig) -> str:
    return json.dumps(cfg.to_dict(), sort_keys=True, default=float)


def save_checkpoint(path: Path, cfg: TrainConfig, fingerprint: dict, learner: Learner, rng, env,
                    history: list, snapshots: list, next_episode: int, clock: Stopwatch) -> None:
    """``checkpoint.pt``: everything :func:`load_checkpoint` needs to continue bit-identically."""
    atomic_torch_save({"config": _config_json(cfg),
                       "policy": learner.policy.state_dict(), "target": learner.target.state_dict(),
                       "optimizer": learner.optimizer.state_dict(), "buffer": learner.buffer.state_dict(),
                       "numpy_rng": _rng_state_json(rng), "torch_rng": torch.get_rng_state(),
                       "env_rng": _rng_state_json(env.np_random), "history": json.dumps(history),
                       "snapshots": snapshots, "episode": next_episode, "timing": json.dumps(clock.totals),
                       "route": json.dumps(fingerprint)}, path)


def load_checkpoint(path: Path, cfg: TrainConfig, route: Route, fingerprint: dict, learner: Learner, rng,
                    env) -> tuple[list, list, int, Stopwatch]:
    """Restore a :func:`save_checkpoint` into ``learner``, ``rng`` and ``env``; refuse another config or route.

    Returns the history, the evaluation snapshots, the next episode and the timing so far.
    """
    if not path.exists():
        raise ValueError(f"{path}: no checkpoint to resume from")
    try:
        ck = torch.load(path, weights_only=True)
    except Exception as exc:           # truncated or foreign file: torch raises several kinds
        raise ValueError(f"{path}: unreadable checkpoint ({type(exc).__name__}); "
                         f"pass --overwrite to start over") from None
    now = _config_json(cfg)
    if ck["config"] != now:
        diff = _config_diff(json.loads(ck["config"]), json.loads(now))
        raise ValueError(f"{path}: checkpoint was written by a different configuration "
                         f"(differs in {', '.join(diff[:8])}{' ...' if len(diff) > 8 else ''})")
    if "route" in ck and json.loads(ck["route"]).get("sha256") != fingerprint["sha256"]:
        changed = route_changes(json.loads(ck["route"]), route)
        raise ValueError(f"{path}: the route changed since the checkpoint ({'; '.join(changed)})")
    learner.policy.load_state_dict(ck["policy"])
    learner.target.load_state_dict(ck["target"])
    learner.optimizer.load_state_dict(ck["optimizer"])
    learner.buffer.load_state_dict(ck["buffer"])
    _set_rng_state(rng, ck["numpy_rng"])
    torch.set_rng_state(ck["torch_rng"])
    _set_rng_state(env.np_random, ck["env_rng"])
    return json.loads(ck["history"]), ck["snapshots"], int(ck["episode"]), Stopwatch(json.loads(ck["timing"]))


# ---------------------------------------------------------------------------
# the training loop
# ---------------------------------------------------------------------------

def train(config: TrainConfig, out_dir=None, *, route: Route | None = None, boundaries_m=None,
          resume: bool = False, stop_after: int | None = None, progress: bool | None = None,
          reference_dir=None, figures: bool = True, on_eval=None, overwrite: bool = True) -> dict:
    """Train a DQN agent (thesis 2.4-2.5) and write the run directory; returns the summary dict.

    ``route``/``boundaries_m`` override the config's route and segmentation (tests).
    ``resume=True`` continues from ``out_dir/checkpoint.pt``.  ``stop_after=k`` stops after
    episode k (a checkpoint is written), as if interrupted.  ``reference_dir``: a run whose
    loss/reward curves are overlaid on the figure.  ``on_eval(episode, row, policy, eval_env)`` is
    called after every greedy evaluation (a callback beside the loop, e.g. an Optuna pruner, which
    may raise to stop the run).  A folder that already holds a run (:data:`RUN_FILES`) is
    replaced (its run files removed first, so it is never a mix of two runs) when ``overwrite``
    (the default for library callers), else refused; the ``train`` command passes
    ``overwrite=False`` unless ``--overwrite``.  The folder is locked while training.
    """
    cfg = config
    out = Path(out_dir) if out_dir is not None else RUNS_DIR / cfg.name
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder; give a run folder for --out")
    if cfg.episodes < cfg.eval_every:
        raise ValueError(f"run {cfg.name}: {cfg.episodes} episodes give no evaluation (eval_every="
                         f"{cfg.eval_every}); train at least {cfg.eval_every} episodes")
    route = route if route is not None else build_config_route(cfg)
    out.mkdir(parents=True, exist_ok=True)
    lock = _lock(out)
    try:
        present = run_folder_state(out)
        if not resume and present:
            if not overwrite:
                raise ValueError(f"{out}: already holds a run ({', '.join(present)}); pass --resume to continue "
                                 f"it or --overwrite to replace it (or choose another --out)")
            _clear_run(out)
        return _train_locked(cfg, out, route, boundaries_m, resume, stop_after, progress, reference_dir,
                             figures, on_eval)
    finally:
        lock.release()


def _train_locked(cfg: TrainConfig, out: Path, route: Route, boundaries_m, resume, stop_after, progress,
                  reference_dir, figures, on_eval) -> dict:
    """The algorithm, top to bottom (module doc); every side task is a helper it calls."""
    torch.set_num_threads(cfg.torch_threads)

    # --- seeding: every random draw of the run comes from these three ---------------------------
    rng = np.random.default_rng(cfg.seed)                 # exploration and replay sampling
    torch.manual_seed(cfg.seed)                           # initial weights, dropout masks
    env = make_env(route, cfg.env, cfg.params, boundaries_m=boundaries_m)   # mass, boundary noise: reset(seed) below
    nominal_m = env.unwrapped.nominal_boundaries_m
    eval_env = make_env(route, cfg.env, cfg.params, boundaries_m=nominal_m)
    check_t_max(cfg.env.t_max_s, route, cfg.params, boundaries_m=nominal_m, what=f"run {cfg.name}: env.t_max_s")

    learner = Learner.create(cfg, int(env.observation_space.shape[0]), int(env.action_space.n))   # thesis 2.4
    policy, target, optimizer = learner.policy, learner.target, learner.optimizer
    fingerprint = route_fingerprint(route)
    ckpt_path = out / "checkpoint.pt"
    history, snapshots, start, clock = [], [], 0, Stopwatch()   # snapshots: policy weights at every evaluation
    if resume:
        history, snapshots, start, clock = load_checkpoint(ckpt_path, cfg, route, fingerprint, learner, rng, env)

    n_ep = cfg.episodes
    end = n_ep if stop_after is None else min(n_ep, int(stop_after))
    t_wall = time.perf_counter()
    bar = tqdm(range(start, end), total=n_ep, initial=start, desc=cfg.name, unit="ep",
               disable=None if progress is None else not progress, mininterval=1.0)
    for k in bar:
        eps, alpha = schedules(cfg, k)                                               # Eqs. (24)-(25), (30)-(31)
        for group in optimizer.param_groups:
            group["lr"] = alpha
        obs, info0 = env.reset(seed=cfg.seed if k == 0 else None)
        ep_reward, losses, n_steps, info = run_episode(cfg, env, obs, learner, eps, rng, clock)
        if cfg.target_update == "copy" and (k + 1) % cfg.target_every == 0:
            target.load_state_dict(policy.state_dict())
        row = history_row(k, ep_reward, losses, eps, alpha, n_steps, info, info0["mass_kg"])
        if (k + 1) % cfg.eval_every == 0:
            clock.start()
            fields, trip = evaluate(policy, eval_env, cfg)
            clock.lap("eval_s")
            row.update(fields)
            snapshots.append({kk: v.detach().clone() for kk, v in policy.state_dict().items()})
            bar.set_postfix(eval_R=f"{trip.reward:.3f}", E=f"{trip.energy_kwh:.0f}kWh",
                            t=f"{trip.arrival_s:.0f}s", refresh=False)
            if on_eval is not None:
                on_eval(k, row, policy, eval_env)
        history.append(row)
        if (k + 1) % cfg.checkpoint_every == 0 or k + 1 == end:
            save_checkpoint(ckpt_path, cfg, fingerprint, learner, rng, env, history, snapshots, k + 1, clock)
    bar.close()
    wall = time.perf_counter() - t_wall

    if len(history) < n_ep:                                  # interrupted on purpose (stop_after)
        return {"status": "interrupted", "episodes_done": len(history), "run_dir": str(out)}
    eval_rows, scores, best = select_model(history, cfg)                             # Eq. (32)
    summary = write_run(out, cfg, route, env.unwrapped, eval_env, learner, history, snapshots, eval_rows, scores,
                        best, fingerprint, timing=clock.totals, wall_s=wall, episodes_run=n_ep - start)
    if figures:
        write_run_figures(out, route, cfg, nominal_m, summary["eval"], reference_dir)
    return summary


def write_run(out: Path, cfg: TrainConfig, route: Route, env: TrainPowerEnv, eval_env, learner: Learner,
              history: list, snapshots: list, eval_rows: list, scores, best: int, fingerprint: dict, *,
              timing: dict, wall_s: float, episodes_run: int) -> dict:
    """The finished run folder: model.pt (the selected snapshot), last_model.pt, config.json, boundaries.csv,
    history.csv and, last, summary.json (with the sha256 of the files that belong together); returns the summary."""
    policy = learner.policy
    selected = eval_rows[best]
    atomic_torch_save(snapshots[best], out / "model.pt")
    atomic_torch_save(policy.state_dict(), out / "last_model.pt")
    policy.load_state_dict(snapshots[best])
    ev = greedy_trip(policy, eval_env).summary()

    atomic_write_text(out / "config.json", json.dumps(cfg.to_dict(), indent=2, default=float))
    bbuf = io.StringIO()
    np.savetxt(bbuf, env.nominal_boundaries_m, header="boundary_m", comments="", fmt="%.6f")
    atomic_write_text(out / "boundaries.csv", bbuf.getvalue())
    write_history(out / "history.csv", history)
    summary = {
        "name": cfg.name, "status": "done", "episodes": cfg.episodes, "seed": cfg.seed,
        "n_segments": env.n_segments, "obs_dim": int(eval_env.observation_space.shape[0]),
        "selected_episode": int(selected["episode"]),
        "selected_eval_reward": float(selected["eval_reward"]), "selection_score": float(scores[best]),
        "eval": ev,
        "best_eval_reward": float(max(r["eval_reward"] for r in eval_rows)),
        "final_eval_reward": float(eval_rows[-1]["eval_reward"]),
        "wall_s": round(wall_s, 2), "episodes_per_s": round(episodes_run / wall_s, 3) if wall_s > 0 else None,
        "timing_s": {k: round(v, 3) for k, v in timing.items()},
        "torch_threads": cfg.torch_threads,
        "route": fingerprint,
        "files_sha256": {n: _sha256_file(out / n) for n in ("model.pt", "config.json", "boundaries.csv")},
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=float))
    return summary


def write_history(path: Path, history: list[dict]) -> None:
    fh = io.StringIO(newline="")
    w = csv.DictWriter(fh, fieldnames=HISTORY_FIELDS)
    w.writeheader()
    for row in history:
        w.writerow({k: ("" if isinstance(row[k], float) and math.isnan(row[k]) else row[k]) for k in HISTORY_FIELDS})
    atomic_write_text(path, fh.getvalue())


def read_history(path) -> dict[str, np.ndarray]:
    """history.csv as columns of floats (empty cells, and columns an older run lacks, are NaN)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) if r.get(k, "") not in ("", None) else math.nan for r in rows])
            for k in HISTORY_FIELDS}


def write_run_figures(out: Path, route: Route, cfg: TrainConfig, boundaries_m, ev: dict, reference_dir=None) -> list[Path]:
    from .plots import save
    from .plots.training import plot_learning_curves, plot_trip_profile

    ref = None
    if reference_dir is not None and (Path(reference_dir) / "history.csv").exists():
        ref = read_history(Path(reference_dir) / "history.csv")
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    paths = [save(plot_learning_curves(read_history(out / "history.csv"), reference=ref, title=cfg.name),
                  fig_dir / "loss_reward.png")]
    trip = simulate_trip(route, np.asarray(ev["levels_kw"]) * 1000.0, cfg.params, t_max_s=cfg.env.t_max_s,
                         boundaries_m=boundaries_m)
    paths.append(save(plot_trip_profile(trip, route=route, t_max_s=cfg.env.t_max_s,
                                        title=f"{cfg.name}: selected model"), fig_dir / "trip.png"))
    return paths


# ---------------------------------------------------------------------------
# using a trained run
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class TrainedRun:
    """A finished run directory loaded back: config, route, nominal boundaries, selected policy."""

    path: Path
    config: TrainConfig
    route: Route
    boundaries_m: np.ndarray
    policy: QNetwork

    def env(self):
        """The run's configured env (:func:`trainlib.wrappers.make_env`) on the run's nominal boundaries."""
        return make_env(self.route, self.config.env, self.config.params, boundaries_m=self.boundaries_m)


def _read_json(path: Path, what: str):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: line {exc.lineno}, column {exc.colno}: invalid JSON ({exc.msg}); "
                         f"the {what} is damaged") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {exc.start}); the {what} is damaged") from None


def load_run(run_dir, route: Route | None = None) -> TrainedRun:
    """Read config.json, boundaries.csv and model.pt (``torch.load(weights_only=True)``).

    A run with a ``summary.json`` that records its files and route (every run trained since
    run fingerprints exist) is checked: the model, config and boundaries files must be the ones
    the run wrote, and the route (rebuilt from the config, or ``route``) must be the one it was
    trained on; otherwise a ``ValueError`` names what changed.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ValueError(f"{run_dir}: not a run folder" + (" (it is a file)" if run_dir.exists() else " (not found)"))
    for name in ("config.json", "boundaries.csv", "model.pt"):
        if not (run_dir / name).exists():
            raise ValueError(f"{run_dir}: missing {name} (not a finished run directory)")
    cfg_json = _read_json(run_dir / "config.json", "run's configuration")
    if not isinstance(cfg_json, dict):
        raise ValueError(f"{run_dir / 'config.json'}: expected a JSON object")
    cfg = TrainConfig.from_dict(cfg_json, source=str(run_dir / "config.json"))
    summary = _read_json(run_dir / "summary.json", "run's summary") if (run_dir / "summary.json").exists() else {}
    recorded = summary.get("files_sha256", {}) if isinstance(summary, dict) else {}
    for name, sha in recorded.items():
        if (run_dir / name).exists() and _sha256_file(run_dir / name) != sha:
            raise ValueError(f"{run_dir / name}: is not the file this run wrote (its sha256 differs from the one "
                             f"in summary.json); the folder mixes two runs or the file was edited")
    route = route if route is not None else build_config_route(cfg)
    if isinstance(summary, dict) and isinstance(summary.get("route"), dict):
        changed = route_changes(summary["route"], route)
        if changed:
            raise ValueError(f"{run_dir}: the route ({route.raw.source}) differs from the one this run was trained "
                             f"on: {'; '.join(changed)}; retrain, or restore the route file")
    try:
        b = np.loadtxt(run_dir / "boundaries.csv", skiprows=1, ndmin=1)
    except ValueError as exc:
        raise ValueError(f"{run_dir / 'boundaries.csv'}: unreadable ({exc})") from None
    n_seg = summary.get("n_segments") if isinstance(summary, dict) else None
    if n_seg is not None and b.size - 1 != n_seg:
        raise ValueError(f"{run_dir / 'boundaries.csv'}: holds {b.size - 1} segments, the model was trained on "
                         f"{n_seg}")
    env = make_env(route, cfg.env, cfg.params, boundaries_m=b)
    n_obs = int(env.observation_space.shape[0])
    policy = QNetwork(n_obs, env.action_space.n, cfg.hidden, cfg.dropout)
    state = load_torch(run_dir / "model.pt", "model")      # empty, truncated or foreign: one line
    try:
        policy.load_state_dict(state)
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise ValueError(f"{run_dir / 'model.pt'}: does not fit the run's network ({n_obs} inputs, "
                         f"{env.action_space.n} actions, {cfg.hidden} hidden): "
                         f"{' '.join(str(exc).split())[:160]}") from None
    policy.eval()
    return TrainedRun(run_dir, cfg, route, env.unwrapped.nominal_boundaries_m, policy)


def evaluate_run(run: TrainedRun, mass_kg: float | None = None) -> dict:
    """Greedy trip of the selected model at ``mass_kg`` (default nominal): reward, energy, arrival, flags."""
    trip = greedy_trip(run.policy, run.env(), mass_kg)
    return {**trip.summary(), "mass_kg": run.config.params.mass_kg if mass_kg is None else float(mass_kg),
            "t_max_s": run.config.env.t_max_s, "in_window": trip.in_window, "punishments": trip.punishments}


def recommend(run: TrainedRun, mass_kg: float | None = None, with_optimum: bool = True) -> dict:
    """The driver's advice: one row per segment plus arrival and energy, beside the exact optimum."""
    trip = greedy_trip(run.policy, run.env(), mass_kg)
    b = run.boundaries_m
    rows = []
    for i, info in enumerate(trip.infos):
        rows.append({"segment": i, "start_km": b[i] / 1000.0, "end_km": b[i + 1] / 1000.0,
                     "power_kw": info["power_kw"], "speed_end_kmh": info["speed_mps"] * 3.6,
                     "time_end_s": info["time_s"], "energy_end_kwh": info["energy_j"] / 3.6e6})
    out = {"mass_kg": run.config.params.mass_kg if mass_kg is None else float(mass_kg),
           "arrival_s": trip.arrival_s, "energy_kwh": trip.energy_kwh, "reward": trip.reward,
           "punishments": trip.punishments,
           "rows": rows, "optimum": None}
    if with_optimum:
        res = optimal.solve(run.route, b, params=run.config.params, t_max_s=run.config.env.t_max_s,
                            mass_kg=out["mass_kg"])
        levels = np.asarray(res.levels_kw, float)
        for r, lv in zip(rows, levels):
            r["optimal_power_kw"] = float(lv)
        out["optimum"] = {"energy_kwh": float(res.energy_kwh), "arrival_s": float(res.arrival_s),
                          **optimal.gap_fields(trip.energy_kwh, float(res.energy_kwh))}
    return out


def write_recommendation_csv(rec: dict, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = ["segment", "start_km", "end_km", "power_kw", "speed_end_kmh", "time_end_s", "energy_end_kwh"]
    if rec["rows"] and "optimal_power_kw" in rec["rows"][0]:
        fields.append("optimal_power_kw")
    fh = io.StringIO(newline="")
    w = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    for r in rec["rows"]:
        w.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write_text(path, fh.getvalue())
    return path


def format_recommendation(rec: dict) -> str:
    opt = rec["optimum"]
    head = f"{'seg':>3} {'start km':>9} {'end km':>9} {'power kW':>9} {'v end km/h':>10} {'t end s':>9}"
    head += f" {'opt kW':>7}" if opt else ""
    lines = [head]
    for r in rec["rows"]:
        line = (f"{r['segment']:>3} {r['start_km']:>9.3f} {r['end_km']:>9.3f} {r['power_kw']:>9.0f} "
                f"{r['speed_end_kmh']:>10.1f} {r['time_end_s']:>9.0f}")
        if opt:
            line += f" {r.get('optimal_power_kw', float('nan')):>7.0f}"
        lines.append(line)
    lines.append(f"arrival {rec['arrival_s']:.0f} s, energy {rec['energy_kwh']:.1f} kWh, "
                 f"punishments {rec['punishments']} (mass {rec['mass_kg'] / 1000:.0f} t)")
    if opt:
        lines.append(f"exact optimum: arrival {opt['arrival_s']:.0f} s, energy {opt['energy_kwh']:.1f} kWh; "
                     + (f"agent uses {opt['gap_pct']:+.2f} %" if opt.get("gap_pct") is not None
                        else f"agent uses {opt['gap_kwh']:+.1f} kWh more (the optimum needs 0 kWh)"))
    return "\n".join(lines)
