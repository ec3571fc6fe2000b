"""Hyper-parameter and seed studies on Optuna (beyond the thesis: its limitation 4).

The thesis chose its hyper-parameters by pairwise comparisons because training "already took an
excessive amount of time"; this module runs the same choice as an Optuna study that can be started,
stopped, resumed and spread over many processes and machines.  It is tooling, not science: the
science is :func:`trainlib.training.train` and :func:`trainlib.optimal.solve`.

A **study file** (``configs/studies/*.toml``) names ``base`` (a training config, relative to the study
file) and ``[overrides]`` to it; ``[space.KNOB]``, one Optuna distribution per knob (a TrainConfig field
such as ``lr_max``, an ``env.`` field or ``seed``: ``type = "float"``/``"int"`` with ``low``, ``high``,
optional ``log`` or ``step``, or ``"categorical"`` with ``choices``); the ``seeds`` each trial averages
over, ``episodes`` per seed, ``masses`` (factors of the nominal mass), ``trials``; ``[pruner]``
(``kind = "median"`` with MedianPruner's options, or ``"none"``; ``report_every`` evaluations) and
``[sampler]`` (``"tpe"`` or ``"grid"``; ``seed``).

The **objective** is the mean gap in percent of the selected model's energy to the exact optimum (same
segmentation and mass) over the trial's seeds x masses.  A trial whose greedy trip arrives after t_max
at any seed or mass FAILS (``user_attrs["late"]`` says where).  Every ``report_every``-th greedy
evaluation reports the nominal-mass gap (infinite when late) to the pruner, which may PRUNE the trial.

**Storage**: Optuna's journal file ``runs/studies/NAME/journal.log`` (workers on one machine), or
``--storage postgresql://USER@HOST:PORT/DB`` (many machines).  A dead worker's RUNNING trial is failed
and queued again with its parameters by Optuna's ``RetryHeartbeatStaleTrialCallback``: on a database
after Optuna's heartbeat goes stale; on the journal file, which has no heartbeat, as soon as a worker on
the same host sees that the trial's ``host:pid:start`` process is gone.  The retry continues each seed
from the dead attempt's last ``checkpoint.pt``, bit-identically.

**Budget**: ``trials`` holds exactly, with any number of workers.  A worker starts a trial only while it
holds a lock (a file lock in the study folder; on PostgreSQL an advisory lock) from counting the trials
to Optuna's ``ask``, so two workers never both see room for one more.  A retry replaces its dead
attempt and always runs.  ``--workers`` is at most :data:`WORKERS_PER_CPU` x the CPU count.  A study's
name is a folder name (:data:`NAME_RE`) and every file it writes resolves inside its folder.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import math
import os
import re
import socket
import time
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .env import EnvConfig
from .fileio import atomic_write_text, atomic_writer, resolve_inside
from .physics import TrainParams
from .training import REPO_DIR, RUNS_DIR, TrainConfig, read_config_file

STUDIES_DIR = RUNS_DIR / "studies"
"""Default root of the study folders (ignored by git): runs/studies/NAME/."""
FIGURES_DIR = REPO_DIR / "figures"
"""Default destination of study-report figures."""
PRUNERS = ("median", "none")
SAMPLERS = ("tpe", "grid")
WORKERS_PER_CPU = 4
"""``--workers`` is at most this many per CPU (``os.cpu_count()``); each worker trains one trial at a time."""
HEARTBEAT_S, MAX_RETRY = 60, 2
"""Database heartbeat interval (stale after twice that) and how often a dead worker's trial is retried."""
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")
"""A study name: 1-100 letters, digits, '_', '-', '.', the first a letter or digit (never '.', '..' or a path)."""
_TOP_KEYS = {"name", "description", "base", "overrides", "space", "seeds", "episodes", "masses", "trials",
             "objective", "pruner", "sampler"}
_KNOB_KEYS = {"float": {"type", "low", "high", "log", "step"}, "int": {"type", "low", "high", "log", "step"},
              "categorical": {"type", "choices"}}


class StudyFileError(ValueError):
    """A study file that cannot be run (the message names the file and key)."""


class TrialFailed(Exception):
    """A trial whose value is a failure (late arrival, impossible knob combination): state FAIL."""


def check_name(name) -> str:
    """``name`` if it is a study name (:data:`NAME_RE`), else a one-line ValueError (study and study-report)."""
    if not (isinstance(name, str) and NAME_RE.fullmatch(name)):
        raise ValueError(f"study name {name!r}: use 1-100 letters, digits, '_', '-' or '.', the first a letter or "
                         f"digit (a folder name, not a path)")
    return name


def study_dir(name: str, root=None) -> Path:
    """The folder of study ``name`` under ``root`` (default runs/studies); it must resolve inside ``root``."""
    return resolve_inside(STUDIES_DIR if root in (None, "") else root, check_name(name), f"study {name}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# ---------------------------------------------------------------------------
# study files
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Knob:
    """One searched knob, as the study file states it; :meth:`distribution` is Optuna's."""

    name: str
    kind: str
    low: float | int | None = None
    high: float | int | None = None
    log: bool = False
    step: float | int | None = None
    choices: tuple = ()

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    def distribution(self):
        import optuna.distributions as od

        if self.kind == "categorical":
            return od.CategoricalDistribution(self.choices)
        cls = od.FloatDistribution if self.kind == "float" else od.IntDistribution
        step = 1 if self.step is None and self.kind == "int" else self.step
        return cls(self.low, self.high, log=self.log, step=step)

    def grid(self) -> list:
        """The values a grid visits (categorical choices or an int range without log)."""
        if self.kind == "categorical":
            return list(self.choices)
        if self.kind == "int" and not self.log:
            return list(range(self.low, self.high + 1, self.step or 1))
        raise ValueError(f"knob {self.name}: a grid needs an int range without log or categorical choices")


@dataclass(frozen=True)
class StudySpec:
    """A parsed, checked study file."""

    name: str
    source: str
    base: TrainConfig
    """The training config every trial starts from (base file + overrides, episodes set)."""
    knobs: tuple[Knob, ...]
    seeds: tuple[int, ...] = (0,)
    masses: tuple[float, ...] = (0.9, 1.0, 1.1)
    trials: int = 16
    objective: str = "gap_to_optimum_pct"
    pruner: dict = dataclasses.field(default_factory=lambda: {"kind": "median", "report_every": 1})
    sampler: dict = dataclasses.field(default_factory=lambda: {"kind": "tpe", "seed": 0})
    description: str = ""

    def __post_init__(self) -> None:
        check_name(self.name)

    @property
    def episodes(self) -> int:
        return self.base.episodes

    def identity(self) -> dict:
        """Everything that defines the study's trials (not ``trials``, ``name`` or ``source``)."""
        return {"base": self.base.to_dict(), "knobs": [k.to_dict() for k in self.knobs], "seeds": list(self.seeds),
                "masses": list(self.masses), "objective": self.objective, "pruner": self.pruner,
                "sampler": self.sampler}

    def identity_sha(self) -> str:
        return hashlib.sha1(json.dumps(self.identity(), sort_keys=True, default=float).encode()).hexdigest()[:16]

    def to_dict(self) -> dict:
        return {**self.identity(), "name": self.name, "source": self.source, "trials": self.trials,
                "description": self.description}

    @classmethod
    def from_dict(cls, d: dict) -> "StudySpec":
        """Rebuild from :meth:`to_dict` (worker processes, study-report)."""
        return cls(**{k: d[k] for k in ("name", "source", "trials", "objective", "pruner", "sampler")},
                   base=TrainConfig.from_dict(d["base"], source=f"study {d['name']} base"),
                   knobs=tuple(Knob(**{**k, "choices": tuple(k["choices"])}) for k in d["knobs"]),
                   seeds=tuple(d["seeds"]), masses=tuple(d["masses"]), description=d.get("description", ""))

    def grid(self) -> list[dict]:
        """Every point of a grid study (knob name -> value), in product order."""
        return [dict(zip([k.name for k in self.knobs], p)) for p in itertools.product(*(k.grid() for k in self.knobs))]

    def trial_config(self, params: dict, seed: int, name: str) -> TrainConfig:
        """The TrainConfig of one trial at one seed (raises ValueError on an impossible combination)."""
        return apply_knobs(self.base, params).replace(seed=int(seed), name=name)

    def trial_seeds(self, params: dict) -> tuple[int, ...]:
        return (int(params["seed"]),) if "seed" in params else self.seeds


def knob_names() -> list[str]:
    """Every knob a study file may search."""
    skip = ("name", "description", "route", "episodes", "env", "params", "seed", "torch_threads", "checkpoint_every")
    return (["seed"] + [f.name for f in dataclasses.fields(TrainConfig) if f.name not in skip]
            + [f"env.{k}" for k in EnvConfig.file_keys()])


def apply_knobs(config: TrainConfig, params: dict) -> TrainConfig:
    """``config`` with ``params`` (knob name -> value) applied; ``env.X`` goes to the EnvConfig."""
    top = {k: v for k, v in params.items() if not k.startswith("env.")}
    env = {k[4:]: v for k, v in params.items() if k.startswith("env.")}
    if env:
        top["env"] = EnvConfig.from_dict({**config.env.to_dict(), **env})
    return config.replace(**top) if top else config


def _parse_knob(src: str, knob: str, d, base: TrainConfig) -> Knob:
    """One ``[space.KNOB]`` table: keys and types here, the range by Optuna's distribution (a range Optuna would
    adjust is refused), both ends of it (types included) by TrainConfig's own checks."""
    where = f"{src}: space.{knob}"
    if knob not in knob_names():
        raise StudyFileError(f"{src}: unknown knob 'space.{knob}' (known: {', '.join(knob_names())})")
    kind = d.get("type") if isinstance(d, dict) else None
    if kind not in _KNOB_KEYS:
        raise StudyFileError(f"{where}.type must be one of 'float', 'int', 'categorical', got {kind!r}")
    for key in set(d) - _KNOB_KEYS[kind]:
        raise StudyFileError(f"{where}: unknown key {key!r} for a {kind} distribution (known: {sorted(_KNOB_KEYS[kind])})")
    if kind == "categorical":
        choices = d.get("choices")
        if not isinstance(choices, list) or len(set(map(repr, choices))) != len(choices):
            raise StudyFileError(f"{where}.choices must be a list of distinct values, got {choices!r}")
        k = Knob(knob, kind, choices=tuple(choices))
    else:
        low, high, log, step = d.get("low"), d.get("high"), d.get("log", False), d.get("step")
        check = _is_int if kind == "int" else _is_num
        if not (check(low) and check(high) and (step is None or check(step)) and isinstance(log, bool)):
            raise StudyFileError(f"{where}: a {kind} distribution needs low and high (and step) "
                                 f"{'integers' if kind == 'int' else 'finite numbers'}, log true or false; got "
                                 f"{low!r}, {high!r}, {step!r}, {log!r}")
        cast = int if kind == "int" else float
        k = Knob(knob, kind, low=cast(low), high=cast(high), log=log, step=None if step is None else cast(step))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            k.distribution()
    except (ValueError, UserWarning) as exc:
        raise StudyFileError(f"{where}{'.choices' if kind == 'categorical' else ''}: {exc}") from None
    ends = list(k.choices) if kind == "categorical" else [k.low, k.high]
    if knob == "seed" and not all(_is_int(v) for v in ends):
        raise StudyFileError(f"{where}: seeds must be integers")
    for value in ends if knob != "seed" else ():
        try:
            apply_knobs(base, {knob: value})
        except (TypeError, ValueError) as exc:
            raise StudyFileError(f"{where}: value {value!r} gives an invalid configuration: {exc}") from None
    return k


def _study_base(src: str, d: dict, path: Path) -> TrainConfig:
    """The base config (its own base chain), ``[overrides]`` merged key by key into [env]/[params], episodes."""
    if not isinstance(d.get("base"), str):
        raise StudyFileError(f"{src}: 'base' must name a training config (path relative to the study file)")
    base_path = (path.parent / d["base"]).resolve()
    if not base_path.is_file():
        raise StudyFileError(f"{src}: base: {base_path} not found")
    try:
        merged = {"name": base_path.stem, **read_config_file(base_path)}
    except ValueError as exc:
        raise StudyFileError(f"{src}: base: {exc}") from None
    overrides = d.get("overrides", {})
    if not isinstance(overrides, dict):
        raise StudyFileError(f"{src}: 'overrides' must be a table of TrainConfig keys")
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    tables = {"env": set(EnvConfig.file_keys()), "params": {f.name for f in dataclasses.fields(TrainParams)}}
    for key, value in overrides.items():
        if key not in known:
            raise StudyFileError(f"{src}: unknown key 'overrides.{key}' (known: {sorted(known)})")
        if key in tables:
            if not isinstance(value, dict):
                raise StudyFileError(f"{src}: 'overrides.{key}' must be a table")
            for k in set(value) - tables[key]:
                raise StudyFileError(f"{src}: unknown key 'overrides.{key}.{k}' (known: {sorted(tables[key])})")
            value = {**merged.get(key, {}), **value}
        elif key == "route" and isinstance(value, str) and value != "default":
            value = str((path.parent / value).resolve())
        merged[key] = value
    if "episodes" in d:
        if not (_is_int(d["episodes"]) and d["episodes"] >= 1):
            raise StudyFileError(f"{src}: 'episodes' must be a positive integer, got {d['episodes']!r}")
        merged["episodes"] = d["episodes"]
    try:
        return TrainConfig.from_dict(merged, source=f"{src}: base {base_path.name}")
    except ValueError as exc:
        raise StudyFileError(str(exc)) from None


def _study_options(src: str, d: dict, key: str, kinds: tuple, defaults: dict) -> dict:
    """[pruner] or [sampler]: a kind and integer options, checked by building the Optuna object."""
    opts = d.get(key, {})
    if not isinstance(opts, dict):
        raise StudyFileError(f"{src}: {key!r} must be a table")
    opts = {**defaults, **opts}
    if opts["kind"] not in kinds:
        raise StudyFileError(f"{src}: {key}.kind must be one of {kinds}, got {opts['kind']!r}")
    for k, v in opts.items():
        if k != "kind" and not (_is_int(v) and v >= (k == "report_every")):
            raise StudyFileError(f"{src}: {key}.{k} must be an integer >= {int(k == 'report_every')}, got {v!r}")
    try:
        (make_pruner(opts) if key == "pruner" else make_sampler(opts, 0))
    except TypeError as exc:            # an option the kind does not take
        bad = re.search(r"argument '(\w+)'", str(exc))
        raise StudyFileError(f"{src}: unknown key '{key}.{bad and bad.group(1)}' for kind {opts['kind']!r}") from None
    except ValueError as exc:
        raise StudyFileError(f"{src}: {key}: {exc}") from None
    return opts


def load_study_file(path, *, name: str | None = None) -> StudySpec:
    """Read and check a study file; every problem raises :class:`StudyFileError` naming file and key."""
    path, src = Path(path), str(path)
    try:
        d = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise StudyFileError(f"{src}: study file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise StudyFileError(f"{src}: invalid TOML: {exc}") from None
    for key in set(d) - _TOP_KEYS:
        raise StudyFileError(f"{src}: unknown key {key!r} (known: {sorted(_TOP_KEYS)})")
    study_name = d.get("name", path.stem) if name is None else name
    try:
        check_name(study_name)
    except ValueError as exc:
        raise StudyFileError(f"{src}: {'name' if name is None else '--name'}: {exc}") from None
    base = _study_base(src, d, path)
    space = d.get("space", {})
    if not (isinstance(space, dict) and space):
        raise StudyFileError(f"{src}: 'space' must be a table of knobs")
    knobs = []
    for knob, kd in space.items():         # [space.env.energy_scale] is the TOML table env -> energy_scale
        nested = knob == "env" and isinstance(kd, dict) and kd and "type" not in kd
        knobs += [_parse_knob(src, f"env.{s}", skd, base) for s, skd in kd.items()] if nested else [
            _parse_knob(src, knob, kd, base)]
    if any(k.name == "seed" for k in knobs) and "seeds" in d:
        raise StudyFileError(f"{src}: 'seeds' and 'space.seed' exclude each other (a seed knob is one seed per trial)")
    seeds, masses = d.get("seeds", [base.seed]), d.get("masses", [0.9, 1.0, 1.1])
    if not (isinstance(seeds, list) and seeds and all(map(_is_int, seeds))) or len(set(seeds)) != len(seeds):
        raise StudyFileError(f"{src}: 'seeds' must be a non-empty list of distinct integers, got {seeds!r}")
    if not (isinstance(masses, list) and all(_is_num(m) and 0.5 <= m <= 2.0 for m in masses) and 1.0 in masses):
        raise StudyFileError(f"{src}: 'masses' must be mass factors in [0.5, 2] with the nominal 1.0, got {masses!r}")
    if d.get("objective", "gap_to_optimum_pct") != "gap_to_optimum_pct":
        raise StudyFileError(f"{src}: 'objective' must be 'gap_to_optimum_pct', got {d['objective']!r}")
    if not isinstance(d.get("description", ""), str):
        raise StudyFileError(f"{src}: 'description' must be a string")
    pruner = _study_options(src, d, "pruner", PRUNERS, {"kind": "median", "report_every": 1})
    sampler = _study_options(src, d, "sampler", SAMPLERS, {"kind": "tpe", "seed": 0})
    spec = StudySpec(name=study_name, source=src, base=base, knobs=tuple(knobs), seeds=tuple(seeds),
                     masses=tuple(float(m) for m in masses), pruner=pruner, sampler=sampler,
                     description=d.get("description", ""))
    try:
        size = len(spec.grid()) if sampler["kind"] == "grid" else None
    except ValueError as exc:
        raise StudyFileError(f"{src}: space: {exc}") from None
    trials = d.get("trials", size or 16)
    if not (_is_int(trials) and 1 <= trials <= (size or trials)):
        raise StudyFileError(f"{src}: 'trials' must be a positive integer{'' if size is None else f' up to the grid size {size}'}"
                             f", got {trials!r}")
    return dataclasses.replace(spec, trials=trials)


def seed_study_spec(config, seeds, *, episodes: int | None = None, name: str | None = None,
                    masses=(0.9, 1.0, 1.1)) -> StudySpec:
    """A seed study of one training config (a TOML path or a TrainConfig): one trial per seed (grid sampler,
    no pruning), each assessed like a study trial (gap to the optimum per mass, saving against 800 kW)."""
    from .training import load_config

    base = config if isinstance(config, TrainConfig) else load_config(config)
    base = base if episodes is None else base.replace(episodes=int(episodes))
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seed study: seeds must be distinct and non-empty, got {seeds}")
    source = f"config {config.name}" if isinstance(config, TrainConfig) else str(config)
    return StudySpec(name=f"{base.name}_seeds" if name is None else name, source=source, base=base,
                     knobs=(Knob("seed", "categorical", choices=tuple(seeds)),), seeds=(),
                     masses=tuple(float(m) for m in masses), trials=len(seeds), pruner={"kind": "none", "report_every": 1},
                     sampler={"kind": "grid", "seed": 0}, description=f"seed study of {source}")


# ---------------------------------------------------------------------------
# storage, sampler, pruner, the budget lock
# ---------------------------------------------------------------------------

def retry_callback(max_retry: int = MAX_RETRY):
    """Optuna's ``RetryHeartbeatStaleTrialCallback`` (a failed trial queued again with its parameters, and
    ``failed_trial``/``retry_history``), handed the trial without its user attributes: a retry starts clean."""
    import optuna

    retry = getattr(optuna.storages, "RetryHeartbeatStaleTrialCallback", None) or optuna.storages.RetryFailedTrialCallback
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        retry = retry(max_retry=max_retry)

    def callback(study, trial) -> None:
        trial = copy.deepcopy(trial)
        trial.user_attrs = {}
        retry(study, trial)
    return callback


def _db_url(url: str) -> str:
    import importlib.util

    if url.startswith("postgresql://") and importlib.util.find_spec("psycopg") is None \
            and importlib.util.find_spec("psycopg2") is not None:
        return "postgresql+psycopg2://" + url[len("postgresql://"):]     # SQLAlchemy >= 2.1 defaults to psycopg 3
    return url


def make_storage(url: str | None, folder: Path):
    """Optuna storage: the journal file ``folder/journal.log`` (default) or PostgreSQL with heartbeats."""
    import optuna

    if url in (None, ""):
        folder.mkdir(parents=True, exist_ok=True)
        return optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(folder / "journal.log")))
    if not url.startswith("postgresql"):
        raise ValueError(f"--storage {url!r}: expected a postgresql://USER@HOST:PORT/DB URL")
    arg = ("heartbeat_stale_trial_callback" if hasattr(optuna.storages, "RetryHeartbeatStaleTrialCallback")
           else "failed_trial_callback")                  # Optuna < 4.9
    for attempt in range(4):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return optuna.storages.RDBStorage(_db_url(url), heartbeat_interval=HEARTBEAT_S,
                                                  grace_period=2 * HEARTBEAT_S, **{arg: retry_callback()})
        except Exception as exc:  # sqlalchemy raises its own errors: one line, not a traceback
            if attempt == 3:      # workers starting together on an empty database race to create the tables
                raise ValueError(f"--storage {url}: cannot connect: {str(exc).splitlines()[0]}") from None
            time.sleep(1.0 + attempt)


class AdvisoryLock:
    """A PostgreSQL session advisory lock on its own connection: one holder on every machine; the server
    releases it when the holder's connection ends (a killed worker never keeps it)."""

    def __init__(self, url: str, name: str):
        import sqlalchemy

        self.engine = sqlalchemy.create_engine(_db_url(url), poolclass=sqlalchemy.pool.NullPool)
        self.key = int.from_bytes(hashlib.sha1(f"trainlib study {name}".encode()).digest()[:8], "big", signed=True)

    def acquire(self) -> None:
        import sqlalchemy

        self.conn = self.engine.connect()
        self.conn.execute(sqlalchemy.text("SELECT pg_advisory_lock(:k)"), {"k": self.key})

    def release(self) -> None:
        import sqlalchemy

        try:
            self.conn.execute(sqlalchemy.text("SELECT pg_advisory_unlock(:k)"), {"k": self.key})
        finally:
            self.conn.close()


def budget_lock(url: str | None, folder: Path, name: str):
    """The lock a worker holds while it claims a trial: an advisory lock on PostgreSQL, else a file lock."""
    from filelock import FileLock

    return AdvisoryLock(url, name) if url else FileLock(str(folder / "budget.lock"))


def make_sampler(sampler: dict, seed: int):
    """Grid points are queued trials (:func:`claim`), never sampled; TPE with the constant liar for workers."""
    import optuna

    kw = {k: v for k, v in sampler.items() if k not in ("kind", "seed")}
    if sampler["kind"] == "grid":
        return optuna.samplers.RandomSampler(seed=seed, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                 # constant_liar is experimental
        return optuna.samplers.TPESampler(seed=seed, constant_liar=True, **kw)


def make_pruner(pruner: dict):
    import optuna

    kw = {k: v for k, v in pruner.items() if k not in ("kind", "report_every")}
    return optuna.pruners.MedianPruner(**kw) if pruner["kind"] == "median" else optuna.pruners.NopPruner(**kw)


def connect(spec: StudySpec, storage_url: str | None, root):
    """The study and its storage (created if new); a different study file under the same name is refused."""
    import optuna

    folder = study_dir(spec.name, root)
    storage = make_storage(storage_url, folder)
    study = optuna.create_study(study_name=spec.name, storage=storage, direction="minimize", load_if_exists=True,
                                sampler=make_sampler(spec.sampler, 0), pruner=make_pruner(spec.pruner))
    sha = study.user_attrs.get("spec_sha")
    if sha is None:
        study.set_user_attr("spec_sha", spec.identity_sha())
        study.set_user_attr("spec", json.loads(json.dumps(spec.to_dict(), default=float)))
    elif sha != spec.identity_sha():
        raise ValueError(f"{spec.source}: study {spec.name!r} already exists in {storage_url or folder / 'journal.log'} "
                         f"with another study file (search space, base config, seeds or budget differ); pass --name "
                         f"to start a new study")
    return study, storage


def open_study(spec: StudySpec, storage_url: str | None = None, root=None):
    """Create the study (or load it by name); a different study file under the same name is refused."""
    return connect(spec, storage_url, root)[0]


def load_spec_from_study(name: str, storage_url: str | None = None, root=None) -> tuple[StudySpec, object]:
    """The spec a study was created with and the study itself (for study-report)."""
    import optuna

    folder = study_dir(name, root)
    if storage_url in (None, "") and not (folder / "journal.log").exists():
        raise ValueError(f"study {name!r}: no {folder / 'journal.log'} (pass --storage URL for a database study)")
    try:
        study = optuna.load_study(study_name=name, storage=make_storage(storage_url, folder))
    except KeyError:
        raise ValueError(f"study {name!r}: not found in {storage_url or folder / 'journal.log'}") from None
    if "spec" not in study.user_attrs:
        raise ValueError(f"study {name!r}: was not created by trainlib (no spec)")
    return StudySpec.from_dict(study.user_attrs["spec"]), study


# ---------------------------------------------------------------------------
# trial bookkeeping: dead workers, counts, claims
# ---------------------------------------------------------------------------

def _start_time(pid: int) -> str:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return ""
    return "Z" if fields[0] in ("Z", "X") else fields[19]


def worker_token() -> str:
    """``host:pid:start`` of this process (start time from /proc so a reused pid is not mistaken)."""
    return f"{socket.gethostname()}:{os.getpid()}:{_start_time(os.getpid())}"


def token_alive(token: str) -> bool | None:
    """Whether the process of a token is alive (None: another host, cannot tell)."""
    host, pid, start = (token.rsplit(":", 2) + ["", ""])[:3]
    if host != socket.gethostname() or not pid.isdigit():
        return None
    if start or _start_time(int(pid)) == "Z":
        return _start_time(int(pid)) == start
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


def reap_dead_trials(study, storage) -> list[int]:
    """Fail the RUNNING trials of dead processes on this host (``dead_worker``) and queue them again."""
    import optuna
    from optuna.trial import TrialState

    reaped, study_id = [], storage.get_study_id_from_name(study.study_name)
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if "worker" not in t.user_attrs or token_alive(t.user_attrs["worker"]) is not False:
            continue
        trial_id = storage.get_trial_id_from_study_id_trial_number(study_id, t.number)
        try:
            storage.set_trial_user_attr(trial_id, "dead_worker", t.user_attrs["worker"])
            if storage.set_trial_state_values(trial_id, state=TrialState.FAIL):      # once only
                retry_callback()(study, storage.get_trial(trial_id))
                reaped.append(t.number)
        except optuna.exceptions.UpdateFinishedTrialError:
            pass
    return reaped


def counted_trials(trials) -> dict:
    """Counts by outcome: complete, pruned, failed, retried (a dead attempt queued again), running, waiting;
    ``finished`` = complete + pruned + failed: one per chain (a trial and its retries) that has ended."""
    retried = {n for t in trials for n in t.system_attrs.get("retry_history", [])}
    out = dict.fromkeys(("complete", "pruned", "failed", "retried", "running", "waiting"), 0)
    for t in trials:
        key = t.state.name.lower() if t.state.name != "FAIL" else ("retried" if t.number in retried else "failed")
        out[key] = out.get(key, 0) + 1
    return {**out, "finished": out["complete"] + out["pruned"] + out["failed"]}


def claim(study, storage, spec: StudySpec, budget: int) -> bool:
    """Whether this worker may start a trial (under the budget lock, which it holds on through ``ask``).

    Dead workers' trials are queued again first.  A queued retry always runs (it replaces a counted attempt);
    else a new trial starts only while finished + running + queued retries < ``budget``.  A grid study queues
    its next unvisited point here (product order)."""
    from optuna.trial import TrialState

    reap_dead_trials(study, storage)
    trials = study.get_trials(deepcopy=False)
    waiting = [t for t in trials if t.state == TrialState.WAITING]
    retries = sum("failed_trial" in t.system_attrs for t in waiting)
    if waiting and retries == len(waiting):
        return True
    c = counted_trials(trials)
    if c["finished"] + c["running"] + retries >= budget:
        return False
    if spec.sampler["kind"] == "grid" and not waiting:
        taken = [t.system_attrs.get("fixed_params", t.params) for t in trials if "failed_trial" not in t.system_attrs]
        study.enqueue_trial(next(p for p in spec.grid() if p not in taken))
    return True


def claim_and_run(study, storage, spec: StudySpec, budget: int, lock, objective, after=None) -> int:
    """Run ``objective`` trials until the budget is reached; returns how many this process ran.  The lock is held
    from :func:`claim` through Optuna's stale-trial check and ``ask`` (in ``study.optimize``) until the trial is
    RUNNING with this worker's token, and released before the objective starts."""
    ran = 0
    while True:
        lock.acquire()
        held = [True]

        def start(trial):
            trial.set_user_attr("worker", worker_token())
            lock.release()
            held[0] = False
            return objective(trial)

        try:
            if not claim(study, storage, spec, budget):
                return ran
            study.optimize(start, n_trials=1, catch=(TrialFailed,), gc_after_trial=False)
        finally:
            if held[0]:
                lock.release()
        ran += 1
        if after is not None:
            after()


# ---------------------------------------------------------------------------
# the objective
# ---------------------------------------------------------------------------

class OptimumCache:
    """Exact optima (trainlib.optimal.solve) per route, segmentation, params, t_max and mass, in memory and as
    JSON files in the study folder's ``optima/`` (shared by its workers; a solve takes seconds)."""

    def __init__(self, folder: Path | None = None):
        self.folder, self._memo = folder, {}

    def get(self, config: TrainConfig, route, boundaries_m, mass_kg: float) -> dict:
        """``{"energy_kwh", "arrival_s"}`` of the least-energy schedule arriving by t_max."""
        from . import optimal

        h = hashlib.sha1(json.dumps({"route": config.route, "sigma": config.route_sigma_m, "mass_kg": float(mass_kg),
                                     "params": config.params.to_dict(), "t_max_s": config.env.t_max_s},
                                    sort_keys=True, default=float).encode())
        h.update(np.ascontiguousarray(np.asarray(boundaries_m, float)).tobytes())
        key = h.hexdigest()[:20]
        path = None if self.folder is None else resolve_inside(self.folder, f"optima/{key}.json", "optimum cache")
        if key not in self._memo and path is not None and path.exists():
            self._memo[key] = json.loads(path.read_text())
        if key not in self._memo:
            opt = optimal.solve(route, np.asarray(boundaries_m, float), config.params, t_max_s=config.env.t_max_s,
                                mass_kg=float(mass_kg), progress=False)
            self._memo[key] = {"energy_kwh": float(opt.energy_kwh), "arrival_s": float(opt.arrival_s)}
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_text(path, json.dumps(self._memo[key]))
        return self._memo[key]


def gap_pct(energy_kwh: float, optimum_kwh: float) -> float:
    """Energy above the exact optimum in percent (:func:`trainlib.optimal.gap_pct`; an objective needs a number:
    inf where the optimum needs 0 kWh and the run does not)."""
    from .optimal import gap_pct as pct

    g = pct(energy_kwh, optimum_kwh)
    return math.inf if g is None else g


def assess_run(run_dir, masses, cache: OptimumCache) -> dict:
    """The selected model of a finished run at each mass factor: energy, arrival, late?, gap to the optimum;
    and the saving against the constant-800 kW trip at the nominal mass (thesis 3.11: 4.7 %)."""
    from .baselines import constant_power
    from .training import evaluate_run, load_run

    run = load_run(run_dir)
    cfg, rows = run.config, []
    for f in masses:
        ev = evaluate_run(run, cfg.params.mass_kg * f)
        opt = cache.get(cfg, run.route, run.boundaries_m, cfg.params.mass_kg * f)
        rows.append({"mass_factor": float(f), "energy_kwh": float(ev["energy_kwh"]), "arrival_s": float(ev["arrival_s"]),
                     "late": bool(ev["arrival_s"] > cfg.env.t_max_s), "in_window": bool(ev["in_window"]),
                     "punishments": int(ev["punishments"]), "optimum_kwh": opt["energy_kwh"],
                     "gap_pct": gap_pct(ev["energy_kwh"], opt["energy_kwh"])})
    c800 = float(constant_power(run.route, 800.0, cfg.params, cfg.env.t_max_s)["energy_kwh"])
    nominal = next(r for r in rows if r["mass_factor"] == 1.0)
    return {"masses": rows, "constant_800kw_kwh": c800, "saving_vs_800kw_pct": 100.0 * (1.0 - nominal["energy_kwh"] / c800)}


def _eval_record(row) -> dict:
    """The greedy evaluation of one history row (``first_eval`` of a trial's seed)."""
    return {"episode": int(row["episode"]), "energy_kwh": float(row["eval_energy_kwh"]),
            "arrival_s": float(row["eval_arrival_s"]), "reward": float(row["eval_reward"])}


class Objective:
    """``objective(trial)``: train the trial's config at each seed, return the mean gap to the optimum."""

    def __init__(self, spec: StudySpec, study, folder: Path, sampler_seed: int | None = None):
        self.spec, self.study, self.folder, self.sampler_seed = spec, study, Path(folder), sampler_seed
        self.cache = OptimumCache(self.folder)
        self.current = None            # the trial being run (for a clean Ctrl-C)

    def run_dir(self, number: int, seed: int) -> Path:
        return resolve_inside(self.folder, f"trials/{number:05d}/seed{seed}", f"study {self.spec.name}")

    def carry_over(self, number: int, retry_history, seed: int) -> dict | None:
        """A retried trial continues its dead attempt's training at ``seed``: the latest earlier attempt's run
        folder holding a ``checkpoint.pt`` is copied, so ``train(..., resume=True)`` carries on bit-identically.
        Returns the evaluations already done and the first of them (None: nothing to continue)."""
        import shutil

        import torch

        new = self.run_dir(number, seed)
        for old in (self.run_dir(int(p), seed) for p in reversed(list(retry_history))):
            if (old / "checkpoint.pt").exists() and not new.exists():
                shutil.copytree(old, new)
                ck = json.loads(torch.load(new / "checkpoint.pt", weights_only=True)["history"])
                evals = [r for r in ck if not math.isnan(float(r.get("eval_energy_kwh", math.nan)))]
                return {"from_trial": int(old.parent.name), "episode": len(ck), "n_eval": len(evals),
                        "first_eval": _eval_record(evals[0]) if evals else None}
        return None

    def train_seed(self, trial, i: int, cfg: TrainConfig, per_seed: list, retry_history) -> dict:
        """Train seed ``i`` of a trial, reporting to the pruner, and assess it into ``per_seed[i]``."""
        import optuna

        from .training import train

        info, state, every = per_seed[i], {"n_eval": 0, "optimum": None}, self.spec.pruner["report_every"]
        carried = self.carry_over(trial.number, retry_history, cfg.seed)
        if carried is not None:
            info["resumed"] = {k: carried[k] for k in ("from_trial", "episode")}
            state["n_eval"] = carried["n_eval"]
            info.update({"first_eval": carried["first_eval"]} if carried["first_eval"] else {})

        def on_eval(episode, row, policy, eval_env):
            state["n_eval"] += 1
            if state["n_eval"] == 1:
                info["first_eval"] = _eval_record({**row, "episode": episode})
                trial.set_user_attr("seeds", per_seed[:i + 1])
            if state["n_eval"] % every:
                return
            if state["optimum"] is None:
                env = eval_env.unwrapped
                state["optimum"] = self.cache.get(cfg, env.route, env.nominal_boundaries_m, cfg.params.mass_kg)["energy_kwh"]
            g = math.inf if row["eval_arrival_s"] > cfg.env.t_max_s else gap_pct(row["eval_energy_kwh"], state["optimum"])
            step = i * cfg.episodes + int(episode) + 1
            trial.report(g, step)
            if trial.should_prune():
                info["pruned_at_episode"] = int(episode)
                trial.set_user_attr("seeds", per_seed[:i + 1])
                raise optuna.TrialPruned(f"gap {g:.2f} % at step {step}")

        train(cfg, Path(info["run_dir"]), progress=False, figures=False, on_eval=on_eval, resume=carried is not None)
        info.update(assess_run(info["run_dir"], self.spec.masses, self.cache))
        trial.set_user_attr("seeds", per_seed[:i + 1])
        return info

    def __call__(self, trial) -> float:
        self.current = trial
        if self.sampler_seed is not None:
            trial.set_user_attr("sampler_seed", self.sampler_seed)
        params = {}
        for k in self.spec.knobs:
            d = k.distribution()
            params[k.name] = (trial.suggest_categorical(k.name, d.choices) if k.kind == "categorical" else
                              getattr(trial, f"suggest_{k.kind}")(k.name, d.low, d.high, log=d.log, step=d.step))
        system = next(t for t in self.study.get_trials(deepcopy=False) if t.number == trial.number).system_attrs
        attempt = int(system.get("failed_trial", trial.number))   # a retry keeps its first attempt's name
        knobs, seeds = {k: v for k, v in params.items() if k != "seed"}, self.spec.trial_seeds(params)
        try:
            configs = [self.spec.trial_config(knobs, s, f"{self.spec.name}_t{attempt}_s{s}") for s in seeds]
        except (TypeError, ValueError) as exc:
            trial.set_user_attr("invalid", str(exc))
            raise TrialFailed(f"trial {trial.number}: impossible combination: {exc}") from None
        per_seed = [{"seed": s, "run_dir": str(self.run_dir(trial.number, s))} for s in seeds]
        late = []
        for i, cfg in enumerate(configs):
            res = self.train_seed(trial, i, cfg, per_seed, system.get("retry_history", []))
            late += [f"seed {cfg.seed} mass x{r['mass_factor']:g}: arrival {r['arrival_s']:.0f} s > t_max "
                     f"{cfg.env.t_max_s:.0f} s" for r in res["masses"] if r["late"]]
        gaps = [r["gap_pct"] for s in per_seed for r in s["masses"]]
        trial.set_user_attr("gap_pct_mean", float(np.mean(gaps)))
        trial.set_user_attr("saving_vs_800kw_pct_mean", float(np.mean([s["saving_vs_800kw_pct"] for s in per_seed])))
        if late:
            trial.set_user_attr("late", late)
            raise TrialFailed(f"trial {trial.number}: late arrival ({'; '.join(late)})")
        return float(np.mean(gaps))


# ---------------------------------------------------------------------------
# workers
# ---------------------------------------------------------------------------

def _quiet_optuna() -> None:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    optuna.logging.disable_default_handler()
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)


def max_workers() -> int:
    """The most ``--workers`` a study takes here: :data:`WORKERS_PER_CPU` x ``os.cpu_count()``."""
    return WORKERS_PER_CPU * (os.cpu_count() or 1)


def run_worker(spec_dict: dict, storage_url: str | None, root, trials: int, index: int = 0,
               progress: bool | None = None) -> dict:
    """One worker: run trials until the study's budget of ``trials`` is reached (:func:`claim_and_run`)."""
    from optuna.trial import TrialState
    from tqdm.auto import tqdm

    _quiet_optuna()
    spec = StudySpec.from_dict(spec_dict)
    study, storage = connect(spec, storage_url, root)
    # the sampler seed mixes the file's seed with host, worker, pid and the trials held, so no two workers
    # (here or on other machines) draw the same parameters; each trial records it
    seed = int(np.random.SeedSequence([spec.sampler["seed"], int(hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8], 16),
                                       index, os.getpid(), len(study.get_trials(deepcopy=False))]).generate_state(1)[0])
    study.sampler = make_sampler(spec.sampler, seed)
    objective = Objective(spec, study, study_dir(spec.name, root), sampler_seed=seed)
    bar = tqdm(total=trials, desc=f"{spec.name} worker {index}", unit="trial", position=index,
               disable=None if progress is None else not progress, leave=True)

    def tick() -> None:
        counts = counted_trials(study.get_trials(deepcopy=False))
        best = [t.value for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))]
        bar.n = min(counts["finished"], trials)
        bar.set_postfix(best=f"{min(best):.2f}%" if best else "-", pruned=counts["pruned"], failed=counts["failed"])

    tick()
    try:
        ran = claim_and_run(study, storage, spec, trials, budget_lock(storage_url, objective.folder, spec.name),
                            objective, tick)
    except KeyboardInterrupt:            # a stopped worker loses at most its running trial: queue it again
        if objective.current is not None:
            frozen = next(t for t in study.get_trials() if t.number == objective.current.number)
            if frozen.state == TrialState.FAIL:
                retry_callback()(study, frozen)
        raise
    finally:
        bar.close()
    return {"worker": index, "trials_run": ran}


def _spawned_worker(args) -> None:
    run_worker(*args)


def _worker_context():
    """Workers fork from a fork server that imported torch, numba and trainlib once (a fresh interpreter per
    worker spends ~10 s importing); "spawn" where there is no fork server."""
    import multiprocessing as mp

    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["trainlib.study", "trainlib.training", "trainlib.optimal", "trainlib.baselines",
                                "torch._dynamo", "optuna.storages.journal", "filelock", "tqdm.auto"])
    return ctx


def run_study(spec: StudySpec, *, trials: int | None = None, workers: int = 1, storage: str | None = None,
              root=None, progress: bool | None = None) -> dict:
    """Run (or continue) a study with ``workers`` processes on this machine; returns :func:`study_summary`."""
    trials = spec.trials if trials is None else int(trials)
    if trials < 1:
        raise ValueError(f"--trials must be a positive integer, got {trials}")
    if spec.sampler["kind"] == "grid" and trials > len(spec.grid()):
        raise ValueError(f"{spec.source}: --trials {trials} exceeds the grid's {len(spec.grid())} points")
    if not 1 <= workers <= max_workers():
        raise ValueError(f"--workers {workers}: must be 1 to {max_workers()} here ({WORKERS_PER_CPU} per CPU, "
                         f"{os.cpu_count()} CPUs: each worker trains one trial at a time)")
    _quiet_optuna()
    open_study(spec, storage, root)              # create it once, check the name against the file
    t0 = time.perf_counter()
    args = (spec.to_dict(), storage, None if root is None else str(root), trials)
    if workers == 1:
        run_worker(*args, 0, progress)
    else:
        ctx = _worker_context()
        procs = [ctx.Process(target=_spawned_worker, args=(args + (i, progress),)) for i in range(workers)]
        for p in procs:
            p.start()
        try:
            for p in procs:
                p.join()
        except KeyboardInterrupt:
            for p in procs:
                p.join(timeout=30)
            raise
        bad = [i for i, p in enumerate(procs) if p.exitcode != 0]
        if bad:
            raise RuntimeError(f"study {spec.name}: worker(s) {bad} exited with codes {[procs[i].exitcode for i in bad]}")
    return {**study_summary(open_study(spec, storage, root)), "wall_s": round(time.perf_counter() - t0, 2),
            "workers": workers}


def study_summary(study) -> dict:
    """Counts by outcome, the best trial and its parameters."""
    trials = study.get_trials(deepcopy=False)
    try:
        best = study.best_trial
    except ValueError:
        best = None
    return {"name": study.study_name, "trials": len(trials), **counted_trials(trials),
            "numbers": sorted(t.number for t in trials), "best_number": best and best.number,
            "best_value": best and best.value, "best_params": best and best.params}


# ---------------------------------------------------------------------------
# results: table, best configuration, figures
# ---------------------------------------------------------------------------

def trials_table(study):
    """One row per trial (Optuna's ``trials_dataframe``): state, ``gap_pct`` (the objective, COMPLETE only), the
    gap a pruned trial last reported, parameters, saving against 800 kW, late arrivals, pruning, retry of."""
    import pandas as pd

    df = study.trials_dataframe(attrs=("number", "state", "value", "duration", "params", "user_attrs", "system_attrs"))
    if df.empty:
        return df
    col = lambda name: df[name] if name in df else pd.Series(None, index=df.index, dtype=object)  # noqa: E731
    seeds = col("user_attrs_seeds").map(lambda s: s if isinstance(s, list) else [])
    return pd.DataFrame({"number": df["number"], "state": df["state"],
                         "gap_pct": df["value"].where(df["state"] == "COMPLETE"),
                         "last_reported_gap_pct": df["value"].where(df["state"] == "PRUNED"),
                         **{c[len("params_"):]: df[c] for c in df if c.startswith("params_")},
                         "saving_vs_800kw_pct": col("user_attrs_saving_vs_800kw_pct_mean"),
                         "late": col("user_attrs_late").map(lambda v: "; ".join(v) if isinstance(v, list) else None),
                         "pruned_at_episode": seeds.map(lambda s: next((x["pruned_at_episode"] for x in s
                                                                        if "pruned_at_episode" in x), None)),
                         "retry_of": col("system_attrs_failed_trial"),
                         "seconds": pd.to_timedelta(df["duration"]).dt.total_seconds()}).set_index("number")


def seed_table(study, saving_target_pct: float = 4.7):
    """One row per assessed seed of a seed study (or any study): trial, seed, nominal-mass energy and arrival,
    saving against constant 800 kW and whether it reaches ``saving_target_pct`` (the thesis's 4.7 %; a late
    trip never does), gap to the optimum at each mass and their mean."""
    import pandas as pd

    rows = []
    for t in study.get_trials(deepcopy=False):
        for s in (s for s in t.user_attrs.get("seeds", []) if "masses" in s):
            nominal = next(r for r in s["masses"] if r["mass_factor"] == 1.0)
            late = any(r["late"] for r in s["masses"])
            rows.append({"trial": t.number, "state": t.state.name, "seed": s["seed"],
                         "energy_kwh": nominal["energy_kwh"], "arrival_s": nominal["arrival_s"],
                         "saving_vs_800kw_pct": s["saving_vs_800kw_pct"],
                         "reaches_target": bool(s["saving_vs_800kw_pct"] >= saving_target_pct and not late),
                         "late": late, "gap_pct_mean": float(np.mean([r["gap_pct"] for r in s["masses"]])),
                         **{f"gap_pct_x{r['mass_factor']:g}": r["gap_pct"] for r in s["masses"]}})
    return pd.DataFrame(rows)


def plot_seed_gaps(table, ax=None):
    """Distribution over seeds of the gap to the exact optimum at the nominal mass, and the saving against
    constant 800 kW with the thesis's 4.7 % marked (``table`` from :func:`seed_table`; ``ax``: two axes)."""
    import matplotlib.pyplot as plt

    axes = plt.subplots(1, 2, figsize=(10, 3.6))[1] if ax is None else np.atleast_1d(ax)
    if axes.size < 2:
        raise ValueError("plot_seed_gaps: needs two axes (gap, saving)")
    gap, saving = np.asarray(table["gap_pct_x1"], float), np.asarray(table["saving_vs_800kw_pct"], float)
    bins = max(4, min(12, len(gap)))
    axes[0].hist(gap, bins=bins, color="tab:blue", edgecolor="white")
    axes[0].set(xlabel="gap to the exact optimum at 1750 t (%)", ylabel="seeds")
    axes[1].hist(saving, bins=bins, color="tab:green", edgecolor="white")
    axes[1].axvline(4.7, color="k", ls="--", label="thesis: 4.7 %")
    axes[1].set_xlabel("saving against constant 800 kW (%)")
    axes[1].legend()
    axes[0].figure.suptitle(f"{len(gap)} seeds")
    axes[0].figure.tight_layout()
    return axes[0].figure


def to_toml(d: dict, comment: str = "") -> str:
    """A (nested) mapping as TOML (tomli_w), None values left out, ``comment`` as leading ``#`` lines."""
    import tomli_w

    def clean(v):
        return {k: clean(x) for k, x in v.items() if x is not None} if isinstance(v, dict) else v
    return "".join(f"# {c}\n" for c in comment.splitlines()) + tomli_w.dumps(clean(d))


def config_toml(config: TrainConfig, out_path, comment: str = "") -> str:
    """TOML text that ``load_config(out_path)`` reads back as ``config`` (route paths relative to it)."""
    d, defaults = config.to_dict(), TrainConfig().to_dict()
    if "route_sigma_m" in d and d["route_sigma_m"] is None:
        d["route_sigma_m"] = 0.0                  # 0 and None both interpolate linearly (TrainConfig doc)
    for key in [k for k, v in d.items() if v is None and defaults.get(k) is not None]:
        raise ValueError(f"cannot write {key} = None as TOML")
    if isinstance(d["route"], str) and d["route"] != "default":
        d["route"] = os.path.relpath(d["route"], Path(out_path).resolve().parent)
    return to_toml(d, comment)


def export_best(spec: StudySpec, study, out_path, *, force: bool = False) -> dict:
    """Write the best trial's configuration (at its first seed) as a TOML for ``python -m trainlib train``."""
    try:
        best = study.best_trial
    except ValueError:
        raise ValueError(f"study {spec.name}: no completed trial yet, so no best configuration") from None
    out_path = Path(out_path)
    cfg = spec.trial_config({k: v for k, v in best.params.items() if k != "seed"}, spec.trial_seeds(best.params)[0],
                            f"{spec.name}_best")
    text = config_toml(cfg, out_path, comment=(
        f"Best configuration of study {spec.name} (trial {best.number}: mean gap {best.value:.3f} % to the exact "
        f"optimum over seeds {list(spec.trial_seeds(best.params))} x masses {list(spec.masses)}, "
        f"{cfg.episodes} episodes).\nParameters: {json.dumps(best.params, default=float)}\n"
        f"Written by: python -m trainlib study-report {spec.name}; train it with\n"
        f"  python -m trainlib train {out_path.name}"))
    if out_path.exists() and out_path.read_text() != text and not force:
        raise ValueError(f"{out_path}: exists with other content; pass --force to overwrite it or --out another file")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_path, text)
    return {"path": str(out_path), "trial": best.number, "value": best.value, "params": best.params, "seed": cfg.seed}


def _optuna_figure(plot: str, study, target_name: str):
    import matplotlib
    import optuna.visualization.matplotlib as ovm

    with warnings.catch_warnings(), matplotlib.rc_context():       # optuna sets the ggplot style globally
        warnings.simplefilter("ignore")
        ax = getattr(ovm, plot)(study, target_name=target_name)
    return np.ravel(ax)[0].figure


def plot_history(study):
    """Optimisation history (optuna.visualization.matplotlib): each completed trial's gap and the best so far."""
    return _optuna_figure("plot_optimization_history", study, "mean gap to the optimum (%)")


def plot_importances(study):
    """Parameter importances over the completed trials (Optuna's default, deterministic PED-ANOVA evaluator)."""
    return _optuna_figure("plot_param_importances", study, "mean gap (%)")


def plot_slices(study):
    """Per-parameter slices: each completed trial's gap against each knob's value."""
    return _optuna_figure("plot_slice", study, "mean gap (%)")


def write_figures(study, folder, prefix: str) -> dict:
    """Save ``folder/PREFIX_{history,importances,slices}.png``; a figure the trials cannot support yet (e.g.
    importances with fewer than two completed trials) is listed under ``skipped`` with the reason."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from optuna.trial import TrialState

    Path(folder).mkdir(parents=True, exist_ok=True)
    done = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
    out = {"written": [], "skipped": {}}
    for name, fn, need in (("history", plot_history, 1), ("importances", plot_importances, 2), ("slices", plot_slices, 1)):
        try:
            if done < need:
                raise ValueError(f"needs {need} completed trial(s), the study has {done}")
            fig = fn(study)
        except (ValueError, RuntimeError) as exc:
            out["skipped"][name] = str(exc).splitlines()[0]
            continue
        with atomic_writer(Path(folder) / f"{prefix}_{name}.png", "wb") as fh:
            fig.savefig(fh, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        out["written"].append(str(Path(folder) / f"{prefix}_{name}.png"))
    return out


def report(name: str, *, storage: str | None = None, root=None, out=None, figures_dir=None,
           force: bool = False) -> dict:
    """Table, best TOML and figures of a study (what ``study-report`` prints and writes)."""
    _quiet_optuna()
    spec, study = load_spec_from_study(name, storage, root)
    summary = study_summary(study)
    best = export_best(spec, study, out or study_dir(name, root) / "best.toml", force=force) if summary["complete"] else None
    figs = write_figures(study, FIGURES_DIR if figures_dir in (None, "") else figures_dir, f"study_{name}")
    return {"summary": summary, "table": trials_table(study), "best": best, "figures": figs, "spec": spec}
