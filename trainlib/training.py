"""DQN training with model selection, run directories and the train/evaluate/recommend commands.

The whole algorithm is :func:`train`, top to bottom (CleanRL style; thesis 2.4-2.5):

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
import os
import shutil
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from . import optimal
from .dqn import NStepAccumulator, QNetwork, ReplayBuffer, greedy_action, halflife_decay, learn_step, soft_update
from .env import EnvConfig, TrainPowerEnv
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
    grad_clip: float | None = None
    """Clip the global L2 norm of the gradient to this value before each Adam step; thesis: None (no clipping)."""
    reward_scale: float = 1.0
    """Factor applied to every reward stored in the replay buffer (history and evaluation stay unscaled); thesis: 1."""
    eps_min: float = 0.0
    """Floor of the exploration rate: eps_k = max(eps_min, Eq. 24); thesis: 0 (no floor)."""
    dueling: bool = False
    """Dueling network head Q = V + A - mean A (Wang et al. 2016) on policy and target; thesis: False."""
    lr_min: float = 0.0
    """Floor of the learning rate: alpha_k = max(lr_min, Eq. 30); thesis: 0 (no floor)."""
    selection_masses: tuple = ()
    """Mass factors evaluated besides the nominal mass at every evaluation; Eq. (32) then ranks the mean reward over all; thesis: () (nominal only)."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """Environment settings: state, lookahead, reward, segmentation, noise, mass randomisation."""
    params: TrainParams = field(default_factory=TrainParams)
    """Train parameters (thesis 3.3)."""

    def __post_init__(self) -> None:
        for name in ("gamma", "eps_max", "eps_halflives", "lr_max", "lr_halflives", "tau", "dropout",
                     "reward_scale", "eps_min", "lr_min"):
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
        if not (0 < self.gamma <= 1):
            raise ValueError(f"TrainConfig.gamma must lie in (0, 1], got {self.gamma!r}")
        if not (0 <= self.eps_max <= 1):
            raise ValueError(f"TrainConfig.eps_max must lie in [0, 1], got {self.eps_max!r}")
        for name in ("eps_halflives", "lr_halflives"):
            if not (getattr(self, name) >= 0):
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not (self.lr_max > 0):
            raise ValueError(f"TrainConfig.lr_max must be positive, got {self.lr_max!r}")
        if self.target_update not in ("copy", "soft"):
            raise ValueError(f"TrainConfig.target_update must be 'copy' or 'soft', got {self.target_update!r}")
        if not (0 < self.tau <= 1):
            raise ValueError(f"TrainConfig.tau must lie in (0, 1], got {self.tau!r}")
        if not (0 <= self.dropout < 1):
            raise ValueError(f"TrainConfig.dropout must lie in [0, 1), got {self.dropout!r}")
        if not isinstance(self.dueling, bool):
            raise ValueError(f"TrainConfig.dueling must be true or false, got {self.dueling!r}")
        if not isinstance(self.double_dqn, bool):
            raise ValueError(f"TrainConfig.double_dqn must be true or false, got {self.double_dqn!r}")
        if self.grad_clip is not None and not (isinstance(self.grad_clip, (int, float)) and self.grad_clip > 0):
            raise ValueError(f"TrainConfig.grad_clip must be a positive number or None, got {self.grad_clip!r}")
        if not (isinstance(self.reward_scale, (int, float)) and math.isfinite(self.reward_scale) and self.reward_scale > 0):
            raise ValueError(f"TrainConfig.reward_scale must be a positive number, got {self.reward_scale!r}")
        if not (0 <= self.eps_min <= self.eps_max):
            raise ValueError(f"TrainConfig.eps_min must lie in [0, eps_max], got {self.eps_min!r}")
        if not (0 <= self.lr_min <= self.lr_max):
            raise ValueError(f"TrainConfig.lr_min must lie in [0, lr_max], got {self.lr_min!r}")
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
        known = {f.name for f in dataclasses.fields(cls)}
        for key in d:
            if key not in known:
                raise ValueError(f"{source}: unknown key {key!r} (known: {sorted(known)})")
        env = d.pop("env", {})
        if not isinstance(env, dict):
            raise ValueError(f"{source}: 'env' must be a table")
        env_known = {f.name for f in dataclasses.fields(EnvConfig)}
        for key in env:
            if key not in env_known:
                raise ValueError(f"{source}: unknown key 'env.{key}' (known: {sorted(env_known)})")
        params = d.pop("params", {})
        if not isinstance(params, dict):
            raise ValueError(f"{source}: 'params' must be a table")
        p_known = {f.name for f in dataclasses.fields(TrainParams)}
        for key in params:
            if key not in p_known:
                raise ValueError(f"{source}: unknown key 'params.{key}' (known: {sorted(p_known)})")
        if isinstance(d.get("selection_masses"), list):
            d["selection_masses"] = tuple(d["selection_masses"])
        try:
            return cls(env=EnvConfig(**env), params=TrainParams.from_dict(params), **d)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: {exc}") from exc


def load_config(path) -> TrainConfig:
    """Read a TOML experiment file (top-level TrainConfig keys, ``[env]``, ``[params]``, ``route``).

    A relative route path is resolved against the TOML file's folder.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: is a folder; give an experiment TOML file (e.g. configs/final.toml)")
    try:
        with open(path, "rb") as fh:
            d = tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ValueError(f"{path}: config file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a UTF-8 TOML file (byte {exc.start}: {exc.reason})") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the config ({exc.strerror or type(exc).__name__})") from None
    for key in ("route", "route_srtm_dir"):
        value = d.get(key)
        if isinstance(value, str) and not (key == "route" and value == "default"):
            p = Path(value)
            d[key] = str(p if p.is_absolute() else (path.parent / p).resolve())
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
    from .route import default_route, load_route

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
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to a unique temporary file beside ``path``, then rename it over ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_torch_save(obj, path) -> Path:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(path, buf.getvalue())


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
# evaluation and model selection
# ---------------------------------------------------------------------------

def run_greedy(policy: QNetwork, env: TrainPowerEnv, mass_kg: float | None = None) -> dict:
    """One greedy episode at ``mass_kg`` (default nominal) on the nominal boundaries (thesis 2.5)."""
    was_training = policy.training
    policy.eval()
    obs, _ = env.reset(options={"mass_kg": env.params.mass_kg if mass_kg is None else mass_kg, "noise": False})
    total, infos, actions = 0.0, [], []
    done = False
    while not done:
        a = greedy_action(policy, obs)
        obs, r, done, _, info = env.step(a)
        total += r
        infos.append(info)
        actions.append(a)
    policy.train(was_training)
    last = infos[-1]
    return {"reward": total, "energy_kwh": last["energy_j"] / 3.6e6, "arrival_s": last["time_s"],
            "actions": actions, "levels_kw": [i["power_kw"] for i in infos],
            "not_on_schedule": sum(i["not_on_schedule"] for i in infos),
            "already_late": sum(i["already_late"] for i in infos),
            "speed_violated": sum(i["speed_violated"] for i in infos),
            "target_time_achieved": bool(last["target_time_achieved"]), "infos": infos}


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


HISTORY_FIELDS = ("episode", "reward", "loss", "eps", "alpha", "steps", "energy_kwh", "arrival_s", "mass_kg",
                  "eval_reward", "eval_energy_kwh", "eval_arrival_s", "eval_reward_masses", "selection_score")


def _rng_state_json(rng: np.random.Generator) -> str:
    return json.dumps(rng.bit_generator.state)


def _set_rng_state(rng: np.random.Generator, s: str) -> None:
    rng.bit_generator.state = json.loads(s)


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
    torch.set_num_threads(cfg.torch_threads)

    # --- seeding: every random draw of the run comes from these three ---------------------------
    rng = np.random.default_rng(cfg.seed)                 # exploration and replay sampling
    torch.manual_seed(cfg.seed)                           # initial weights, dropout masks
    env = TrainPowerEnv(route, cfg.env, cfg.params, boundaries_m=boundaries_m)   # reset(seed) below
    eval_env = TrainPowerEnv(route, cfg.env, cfg.params, boundaries_m=env.nominal_boundaries_m)

    check_t_max(cfg.env.t_max_s, route, cfg.params, boundaries_m=env.nominal_boundaries_m,
                what=f"run {cfg.name}: env.t_max_s")
    fingerprint = route_fingerprint(route)
    n_obs, n_act = env.obs_dim, env.action_space.n
    policy = QNetwork(n_obs, n_act, cfg.hidden, cfg.dropout, dueling=cfg.dueling)
    target = QNetwork(n_obs, n_act, cfg.hidden, 0.0, dueling=cfg.dueling)
    target.load_state_dict(policy.state_dict())
    target.eval()
    optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.lr_max, fused=True)   # fused: ~15 % faster on CPU
    buffer = ReplayBuffer(cfg.buffer_size, n_obs, discounts=cfg.n_step > 1)
    nstep = NStepAccumulator(cfg.n_step, cfg.gamma) if cfg.n_step > 1 else None   # flushed at every episode end
    history: list[dict] = []
    snapshots: list[dict] = []          # policy weights at every evaluation
    start = 0
    timing = {"physics_s": 0.0, "learn_s": 0.0, "act_s": 0.0, "eval_s": 0.0}

    ckpt_path = out / "checkpoint.pt"
    if resume:
        if not ckpt_path.exists():
            raise ValueError(f"{ckpt_path}: no checkpoint to resume from")
        try:
            ck = torch.load(ckpt_path, weights_only=True)
        except Exception as exc:           # truncated or foreign file: torch raises several kinds
            raise ValueError(f"{ckpt_path}: unreadable checkpoint ({type(exc).__name__}); "
                             f"pass --overwrite to start over") from None
        now = json.dumps(cfg.to_dict(), sort_keys=True, default=float)
        if ck["config"] != now:
            diff = _config_diff(json.loads(ck["config"]), json.loads(now))
            raise ValueError(f"{ckpt_path}: checkpoint was written by a different configuration "
                             f"(differs in {', '.join(diff[:8])}{' ...' if len(diff) > 8 else ''})")
        if "route" in ck and json.loads(ck["route"]).get("sha256") != fingerprint["sha256"]:
            changed = route_changes(json.loads(ck["route"]), route)
            raise ValueError(f"{ckpt_path}: the route changed since the checkpoint ({'; '.join(changed)})")
        policy.load_state_dict(ck["policy"])
        target.load_state_dict(ck["target"])
        optimizer.load_state_dict(ck["optimizer"])
        buffer.load_state_dict(ck["buffer"])
        _set_rng_state(rng, ck["numpy_rng"])
        torch.set_rng_state(ck["torch_rng"])
        _set_rng_state(env.np_random, ck["env_rng"])
        history = json.loads(ck["history"])
        snapshots = ck["snapshots"]
        start = int(ck["episode"])
        timing = json.loads(ck["timing"])

    def checkpoint(next_episode: int) -> None:
        atomic_torch_save({"config": json.dumps(cfg.to_dict(), sort_keys=True, default=float),
                           "policy": policy.state_dict(), "target": target.state_dict(),
                           "optimizer": optimizer.state_dict(), "buffer": buffer.state_dict(),
                           "numpy_rng": _rng_state_json(rng), "torch_rng": torch.get_rng_state(),
                           "env_rng": _rng_state_json(env.np_random), "history": json.dumps(history),
                           "snapshots": snapshots, "episode": next_episode, "timing": json.dumps(timing),
                           "route": json.dumps(fingerprint)}, ckpt_path)

    from tqdm.auto import tqdm

    n_ep = cfg.episodes
    end = n_ep if stop_after is None else min(n_ep, int(stop_after))
    t_wall = time.perf_counter()
    bar = tqdm(range(start, end), total=n_ep, initial=start, desc=cfg.name, unit="ep",
               disable=None if progress is None else not progress, mininterval=1.0)
    for k in bar:
        eps = float(halflife_decay(k, cfg.eps_max, n_ep, cfg.eps_halflives))          # Eqs. (24)-(25)
        alpha = float(halflife_decay(k, cfg.lr_max, n_ep, cfg.lr_halflives))          # Eqs. (30)-(31)
        eps, alpha = max(eps, cfg.eps_min), max(alpha, cfg.lr_min)                    # optional floors (0: thesis)
        for group in optimizer.param_groups:
            group["lr"] = alpha
        obs, info0 = env.reset(seed=cfg.seed if k == 0 else None)
        ep_reward, losses, done, n_steps = 0.0, [], False, 0
        while not done:
            t0 = time.perf_counter()
            if rng.random() < eps:
                action = int(rng.integers(n_act))
            else:
                if cfg.dropout > 0:
                    policy.eval()
                action = greedy_action(policy, obs)
                if cfg.dropout > 0:
                    policy.train()
            t1 = time.perf_counter()
            next_obs, reward, done, _, info = env.step(action)
            t2 = time.perf_counter()
            r_stored = reward * cfg.reward_scale if cfg.reward_scale != 1.0 else reward
            if nstep is None:
                buffer.add(obs, action, r_stored, next_obs, done)
            else:                                  # n-step return and its discount gamma^k (k <= n)
                for tr in nstep.push(obs, action, r_stored, next_obs, done):
                    buffer.add(tr[0], tr[1], tr[2], tr[3], tr[4], discount=tr[5])
            if buffer.size >= cfg.batch_size:
                losses.append(learn_step(policy, target, optimizer, buffer.sample(rng, cfg.batch_size), cfg.gamma,
                                         double=cfg.double_dqn, grad_clip=cfg.grad_clip))
                if cfg.target_update == "soft":
                    soft_update(target, policy, cfg.tau)                              # Eq. (23)
            timing["act_s"] += t1 - t0
            timing["physics_s"] += t2 - t1
            timing["learn_s"] += time.perf_counter() - t2
            obs = next_obs
            ep_reward += reward
            n_steps += 1
        if cfg.target_update == "copy" and (k + 1) % cfg.target_every == 0:
            target.load_state_dict(policy.state_dict())
        row = {"episode": k, "reward": ep_reward, "loss": float(np.mean(losses)) if losses else math.nan,
               "eps": eps, "alpha": alpha, "steps": n_steps, "energy_kwh": info["energy_j"] / 3.6e6,
               "arrival_s": info["time_s"], "mass_kg": info0["mass_kg"],
               "eval_reward": math.nan, "eval_energy_kwh": math.nan, "eval_arrival_s": math.nan,
               "eval_reward_masses": math.nan, "selection_score": math.nan}
        if (k + 1) % cfg.eval_every == 0:
            t0 = time.perf_counter()
            ev = run_greedy(policy, eval_env)
            timing["eval_s"] += time.perf_counter() - t0
            row.update(eval_reward=ev["reward"], eval_energy_kwh=ev["energy_kwh"], eval_arrival_s=ev["arrival_s"])
            if cfg.selection_masses:                # beyond the thesis: rank by the mean over several masses
                m0 = cfg.params.mass_kg
                rs = [ev["reward"]] + [run_greedy(policy, eval_env, m0 * f)["reward"] for f in cfg.selection_masses]
                row["eval_reward_masses"] = float(np.mean(rs))
            snapshots.append({kk: v.detach().clone() for kk, v in policy.state_dict().items()})
            bar.set_postfix(eval_R=f"{ev['reward']:.3f}", E=f"{ev['energy_kwh']:.0f}kWh",
                            t=f"{ev['arrival_s']:.0f}s", refresh=False)
            if on_eval is not None:
                on_eval(k, row, policy, eval_env)
        history.append(row)
        if (k + 1) % cfg.checkpoint_every == 0 or k + 1 == end:
            checkpoint(k + 1)
    bar.close()
    wall = time.perf_counter() - t_wall

    done_episodes = len(history)
    if done_episodes < n_ep:                                  # interrupted on purpose (stop_after)
        return {"status": "interrupted", "episodes_done": done_episodes, "run_dir": str(out)}

    # --- model selection, thesis Eq. (32) -----------------------------------------------------------
    eval_rows = [r for r in history if not math.isnan(r["eval_reward"])]
    if not eval_rows:
        raise ValueError(f"run {cfg.name}: {n_ep} episodes give no evaluation (eval_every={cfg.eval_every})")
    ranked = "eval_reward_masses" if cfg.selection_masses else "eval_reward"
    scores = selection_scores([r[ranked] for r in eval_rows], cfg.selection_window)
    for r, s in zip(eval_rows, scores):
        r["selection_score"] = float(s)
    best = int(np.argmax(scores))
    selected = eval_rows[best]
    atomic_torch_save(snapshots[best], out / "model.pt")
    atomic_torch_save(policy.state_dict(), out / "last_model.pt")
    policy.load_state_dict(snapshots[best])
    ev = run_greedy(policy, eval_env)

    atomic_write_text(out / "config.json", json.dumps(cfg.to_dict(), indent=2, default=float))
    bbuf = io.StringIO()
    np.savetxt(bbuf, env.nominal_boundaries_m, header="boundary_m", comments="", fmt="%.6f")
    atomic_write_text(out / "boundaries.csv", bbuf.getvalue())
    write_history(out / "history.csv", history)
    summary = {
        "name": cfg.name, "status": "done", "episodes": n_ep, "seed": cfg.seed, "n_segments": env.n_segments,
        "obs_dim": n_obs, "selected_episode": int(selected["episode"]),
        "selected_eval_reward": float(selected["eval_reward"]), "selection_score": float(scores[best]),
        "eval": {k: v for k, v in ev.items() if k != "infos"},
        "best_eval_reward": float(max(r["eval_reward"] for r in eval_rows)),
        "final_eval_reward": float(eval_rows[-1]["eval_reward"]),
        "wall_s": round(wall, 2), "episodes_per_s": round((n_ep - start) / wall, 3) if wall > 0 else None,
        "timing_s": {k: round(v, 3) for k, v in timing.items()},
        "torch_threads": cfg.torch_threads,
        "route": fingerprint,
        "files_sha256": {n: _sha256_file(out / n) for n in ("model.pt", "config.json", "boundaries.csv")},
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=float))
    if figures:
        write_run_figures(out, route, cfg, env.nominal_boundaries_m, ev, reference_dir)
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
    from .plots.training import plot_learning_curves, plot_trip_profile

    ref = None
    if reference_dir is not None and (Path(reference_dir) / "history.csv").exists():
        ref = read_history(Path(reference_dir) / "history.csv")
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    paths = [plot_learning_curves(read_history(out / "history.csv"), fig_dir / "loss_reward.png",
                                  reference=ref, title=cfg.name)]
    trip = simulate_trip(route, np.asarray(ev["levels_kw"]) * 1000.0, cfg.params, t_max_s=cfg.env.t_max_s,
                         boundaries_m=boundaries_m)
    paths.append(plot_trip_profile(trip, fig_dir / "trip.png", boundaries_m=boundaries_m,
                                   t_max_s=cfg.env.t_max_s, title=f"{cfg.name}: selected model", route=route))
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

    def env(self) -> TrainPowerEnv:
        return TrainPowerEnv(self.route, self.config.env, self.config.params, boundaries_m=self.boundaries_m)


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
    env = TrainPowerEnv(route, cfg.env, cfg.params, boundaries_m=b)
    policy = QNetwork(env.obs_dim, env.action_space.n, cfg.hidden, cfg.dropout, dueling=cfg.dueling)
    try:
        state = torch.load(run_dir / "model.pt", weights_only=True)
    except Exception as exc:          # empty, truncated or foreign file: torch raises EOFError, RuntimeError, ...
        raise ValueError(f"{run_dir / 'model.pt'}: unreadable model file ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:120]})") from None
    try:
        policy.load_state_dict(state)
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise ValueError(f"{run_dir / 'model.pt'}: does not fit the run's network ({env.obs_dim} inputs, "
                         f"{env.action_space.n} actions, {cfg.hidden} hidden): "
                         f"{' '.join(str(exc).split())[:160]}") from None
    policy.eval()
    return TrainedRun(run_dir, cfg, route, env.nominal_boundaries_m, policy)


def evaluate_run(run: TrainedRun, mass_kg: float | None = None) -> dict:
    """Greedy trip of the selected model at ``mass_kg`` (default nominal): reward, energy, arrival, flags."""
    ev = run_greedy(run.policy, run.env(), mass_kg)
    t_max = run.config.env.t_max_s
    out = {k: v for k, v in ev.items() if k != "infos"}
    out.update(mass_kg=run.config.params.mass_kg if mass_kg is None else float(mass_kg), t_max_s=t_max,
               in_window=bool(run.config.env.early_fraction * t_max <= ev["arrival_s"] <= t_max),
               punishments=int(ev["not_on_schedule"] + ev["already_late"] + ev["speed_violated"]))
    return out


def recommend(run: TrainedRun, mass_kg: float | None = None, with_optimum: bool = True) -> dict:
    """The driver's advice: one row per segment plus arrival and energy, beside the exact optimum."""
    ev = run_greedy(run.policy, run.env(), mass_kg)
    b = run.boundaries_m
    rows = []
    for i, info in enumerate(ev["infos"]):
        rows.append({"segment": i, "start_km": b[i] / 1000.0, "end_km": b[i + 1] / 1000.0,
                     "power_kw": info["power_kw"], "speed_end_kmh": info["speed_mps"] * 3.6,
                     "time_end_s": info["time_s"], "energy_end_kwh": info["energy_j"] / 3.6e6})
    out = {"mass_kg": run.config.params.mass_kg if mass_kg is None else float(mass_kg),
           "arrival_s": ev["arrival_s"], "energy_kwh": ev["energy_kwh"], "reward": ev["reward"],
           "punishments": int(ev["not_on_schedule"] + ev["already_late"] + ev["speed_violated"]),
           "rows": rows, "optimum": None}
    if with_optimum:
        res = optimal.solve(run.route, b, params=run.config.params, t_max_s=run.config.env.t_max_s,
                            mass_kg=out["mass_kg"])
        levels = np.asarray(res.levels_kw, float)
        for r, lv in zip(rows, levels):
            r["optimal_power_kw"] = float(lv)
        out["optimum"] = {"energy_kwh": float(res.energy_kwh), "arrival_s": float(res.arrival_s),
                          "gap_pct": 100.0 * (ev["energy_kwh"] / float(res.energy_kwh) - 1.0)}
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
                     f"agent uses {opt['gap_pct']:+.2f} %")
    return "\n".join(lines)
