"""Hyper-parameter and seed studies on Optuna (beyond the thesis: its limitation 4).

The thesis chose its hyper-parameters by pairwise comparisons because training "already took an
excessive amount of time"; this module runs the same choice as an Optuna study that can be started,
stopped, resumed and spread over many processes and machines.  It is tooling, not science: the
science is :func:`trainlib.training.train` and :func:`trainlib.optimal.solve`.

A **study file** (``configs/studies/*.toml``) names

* ``base``: a training config (relative to the study file), ``[overrides]`` fixed changes to it;
* ``[space.KNOB]``: one distribution per knob, KNOB a :class:`~trainlib.training.TrainConfig` field
  (``lr_max``), an ``env.`` field (``env.energy_scale``) or ``seed``: ``type = "float"`` / ``"int"``
  (``low``, ``high``, optional ``log`` or ``step``) or ``"categorical"`` (``choices``);
* ``seeds`` each trial averages over, ``episodes`` per seed, ``masses`` (factors of the nominal
  mass), ``trials``; ``[pruner]`` (``kind = "median"``, ``"successive_halving"`` or ``"none"``,
  ``report_every`` evaluations) and ``[sampler]`` (``"tpe"``, ``"random"``, ``"grid"``; ``seed``).

The **objective** is the mean gap in percent of the selected model's energy to the exact optimum
(:mod:`trainlib.optimal`, same segmentation and mass) over the trial's seeds x masses.  A trial whose
greedy trip arrives after t_max at any seed or mass is a FAILED trial (``user_attrs["late"]`` says
where), never averaged in.  While a seed trains, every ``report_every``-th greedy evaluation reports
its gap at the nominal mass (infinite when late) to the pruner through the ``on_eval`` callback of
``train``; a hopeless trial is PRUNED.  COMPLETE, PRUNED and FAILED trials are counted apart.

**Storage**: by default Optuna's journal file storage ``runs/studies/NAME/journal.log``, which worker
processes on one machine share safely (Optuna advises against SQLite for parallel workers);
``--storage postgresql://USER@HOST:PORT/DB`` runs the same study from many machines.  A worker records
``host:pid:start`` on its running trial; before each trial, running trials of dead processes on this
host are failed and re-queued with the same parameters (Optuna's ``RetryHeartbeatStaleTrialCallback``);
on a database, heartbeats do the same for other machines.  The retried trial continues each seed from
the dead attempt's last ``checkpoint.pt`` (``checkpoint_every`` episodes), bit-identically, so a killed
worker loses at most the episodes since its last checkpoint.  ``study`` with the same name continues a
study; a different study file under the same name is refused.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import socket
import time
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .env import EnvConfig
from .physics import TrainParams
from .training import REPO_DIR, RUNS_DIR, TrainConfig, read_config_file

STUDIES_DIR = RUNS_DIR / "studies"
"""Default root of the study folders (ignored by git): runs/studies/NAME/."""
FIGURES_DIR = REPO_DIR / "figures"
"""Default destination of study-report figures."""
OBJECTIVES = ("gap_to_optimum_pct",)
"""Objectives a study file may name (minimised)."""
PRUNERS = ("median", "successive_halving", "none")
SAMPLERS = ("tpe", "random", "grid")
_NOT_KNOBS = ("name", "description", "route", "episodes", "env", "params", "seed", "torch_threads",
              "checkpoint_every")
_TOP_KEYS = {"name", "description", "base", "overrides", "space", "seeds", "episodes", "masses", "trials",
             "objective", "pruner", "sampler", "heartbeat_s", "max_retry"}


class StudyFileError(ValueError):
    """A study file that cannot be run (the message names the file and key)."""


class TrialFailed(Exception):
    """A trial whose value is a failure (late arrival, impossible knob combination): state FAIL."""


# ---------------------------------------------------------------------------
# study files
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Knob:
    """One searched knob: a TrainConfig/EnvConfig field (or ``seed``) and its distribution."""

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
        import optuna

        if self.kind == "float":
            return optuna.distributions.FloatDistribution(self.low, self.high, log=self.log, step=self.step)
        if self.kind == "int":
            return optuna.distributions.IntDistribution(self.low, self.high, log=self.log, step=self.step or 1)
        return optuna.distributions.CategoricalDistribution(list(self.choices))

    def grid(self) -> list:
        """The values a grid sampler visits (int ranges and categorical choices only)."""
        if self.kind == "categorical":
            return list(self.choices)
        if self.kind == "int" and not self.log:
            return list(range(int(self.low), int(self.high) + 1, int(self.step or 1)))
        raise ValueError(f"knob {self.name}: a grid needs an int range without log or categorical choices")

    def extremes(self) -> list:
        return list(self.choices) if self.kind == "categorical" else [self.low, self.high]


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
    pruner: dict = field(default_factory=lambda: {"kind": "median"})
    sampler: dict = field(default_factory=lambda: {"kind": "tpe", "seed": 0})
    description: str = ""
    heartbeat_s: int = 60
    max_retry: int = 2

    @property
    def seed_knob(self) -> bool:
        return any(k.name == "seed" for k in self.knobs)

    @property
    def episodes(self) -> int:
        return self.base.episodes

    def identity(self) -> dict:
        """Everything that defines the study's trials (not ``trials``, ``name`` or ``source``)."""
        return {"base": self.base.to_dict(), "knobs": [k.to_dict() for k in self.knobs],
                "seeds": list(self.seeds), "masses": list(self.masses), "objective": self.objective,
                "pruner": self.pruner, "sampler": self.sampler}

    def identity_sha(self) -> str:
        text = json.dumps(self.identity(), sort_keys=True, default=float)
        return hashlib.sha1(text.encode()).hexdigest()[:16]

    def to_dict(self) -> dict:
        d = self.identity()
        d.update(name=self.name, source=self.source, trials=self.trials, description=self.description,
                 heartbeat_s=self.heartbeat_s, max_retry=self.max_retry)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "StudySpec":
        """Rebuild from :meth:`to_dict` (worker processes, study-report)."""
        base = TrainConfig.from_dict(d["base"], source=f"study {d['name']} base")
        knobs = tuple(Knob(**{**k, "choices": tuple(k.get("choices", ()))}) for k in d["knobs"])
        return cls(name=d["name"], source=d["source"], base=base, knobs=knobs, seeds=tuple(d["seeds"]),
                   masses=tuple(d["masses"]), trials=int(d["trials"]), objective=d["objective"],
                   pruner=dict(d["pruner"]), sampler=dict(d["sampler"]), description=d.get("description", ""),
                   heartbeat_s=int(d.get("heartbeat_s", 60)), max_retry=int(d.get("max_retry", 2)))

    def trial_config(self, params: dict, seed: int, name: str) -> TrainConfig:
        """The TrainConfig of one trial at one seed (raises ValueError on an impossible combination)."""
        return apply_knobs(self.base, params).replace(seed=int(seed), name=name)

    def trial_seeds(self, params: dict) -> tuple[int, ...]:
        return (int(params["seed"]),) if "seed" in params else self.seeds


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def knob_names() -> list[str]:
    """Every knob a study file may search."""
    top = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in _NOT_KNOBS]
    env = [f"env.{k}" for k in EnvConfig.file_keys()]
    return ["seed"] + top + env


def apply_knobs(config: TrainConfig, params: dict) -> TrainConfig:
    """``config`` with ``params`` (knob name -> value) applied; ``env.X`` goes to the EnvConfig."""
    top, env = {}, {}
    for k, v in params.items():
        if k.startswith("env."):
            env[k[4:]] = v
        else:
            top[k] = v
    if "selection_masses" in top and isinstance(top["selection_masses"], list):
        top["selection_masses"] = tuple(top["selection_masses"])
    if env:
        top["env"] = EnvConfig.from_dict({**config.env.to_dict(), **env})
    return config.replace(**top) if top else config


def _field_default(knob: str, base: TrainConfig):
    if knob == "seed":
        return base.seed
    if knob.startswith("env."):
        return base.env.to_dict()[knob[4:]]
    return getattr(base, knob)


def _parse_knob(path: str, knob: str, d, base: TrainConfig) -> Knob:
    where = f"{path}: space.{knob}"
    if knob not in knob_names():
        raise StudyFileError(f"{path}: unknown knob 'space.{knob}' (known: {', '.join(knob_names())})")
    if not isinstance(d, dict):
        raise StudyFileError(f"{where} must be a table with 'type'")
    kind = d.get("type")
    allowed = {"float": {"type", "low", "high", "log", "step"}, "int": {"type", "low", "high", "log", "step"},
               "categorical": {"type", "choices"}}
    if kind not in allowed:
        raise StudyFileError(f"{where}.type must be one of 'float', 'int', 'categorical', got {kind!r}")
    for key in d:
        if key not in allowed[kind]:
            raise StudyFileError(f"{where}: unknown key {key!r} for a {kind} distribution "
                                 f"(known: {sorted(allowed[kind])})")
    current = _field_default(knob, base)
    if kind == "categorical":
        choices = d.get("choices")
        if not (isinstance(choices, list) and choices):
            raise StudyFileError(f"{where}.choices must be a non-empty list")
        for c in choices:
            if not isinstance(c, (bool, int, float, str)):
                raise StudyFileError(f"{where}.choices: {c!r} is not a number, string or boolean")
        if len(set(map(repr, choices))) != len(choices):
            raise StudyFileError(f"{where}.choices has duplicates: {choices}")
        knob_obj = Knob(knob, "categorical", choices=tuple(choices))
    else:
        if "low" not in d or "high" not in d:
            raise StudyFileError(f"{where}: a {kind} distribution needs 'low' and 'high'")
        low, high, log, step = d["low"], d["high"], d.get("log", False), d.get("step")
        if isinstance(current, bool) or (isinstance(current, str)):
            raise StudyFileError(f"{where}: {knob} is {type(current).__name__}; use type = 'categorical'")
        if kind == "int":
            if not (_is_int(low) and _is_int(high)):
                raise StudyFileError(f"{where}: low and high of an int distribution must be integers, "
                                     f"got {low!r}, {high!r}")
            if step is not None and not (_is_int(step) and step >= 1):
                raise StudyFileError(f"{where}.step must be a positive integer, got {step!r}")
        else:
            if _is_int(current) and knob != "seed":
                raise StudyFileError(f"{where}: {knob} is an integer; use type = 'int'")
            if not (_is_num(low) and _is_num(high)):
                raise StudyFileError(f"{where}: low and high must be finite numbers, got {low!r}, {high!r}")
            low, high = float(low), float(high)
            if step is not None and not (_is_num(step) and step > 0):
                raise StudyFileError(f"{where}.step must be a positive number, got {step!r}")
        if knob == "seed" and kind != "int":
            raise StudyFileError(f"{where}: seeds are integers; use type = 'int' or 'categorical'")
        if not isinstance(log, bool):
            raise StudyFileError(f"{where}.log must be true or false, got {log!r}")
        if not low < high:
            raise StudyFileError(f"{where}: impossible range, low ({low}) must be below high ({high})")
        if log and low <= 0:
            raise StudyFileError(f"{where}: impossible range, a log distribution needs low > 0, got {low}")
        if log and step is not None and step != 1:
            raise StudyFileError(f"{where}: log and step exclude each other")
        if step is not None:
            n = (high - low) / step
            if abs(n - round(n)) > 1e-9 * max(1.0, abs(n)):
                raise StudyFileError(f"{where}: impossible range, high - low ({high - low}) is not a multiple of "
                                     f"step ({step})")
            if kind == "float":
                step = float(step)
        knob_obj = Knob(knob, kind, low=low, high=high, log=log, step=step)
    if knob != "seed":
        for value in knob_obj.extremes():        # every end of the range must give a valid config
            try:
                apply_knobs(base, {knob: value})
            except (TypeError, ValueError) as exc:
                raise StudyFileError(f"{where}: value {value!r} gives an invalid configuration: {exc}") from None
    elif any(not _is_int(v) for v in knob_obj.extremes()):
        raise StudyFileError(f"{where}: seeds must be integers")
    return knob_obj


def _merge_overrides(path: str, base_raw: dict, overrides, study_dir: Path) -> dict:
    if not isinstance(overrides, dict):
        raise StudyFileError(f"{path}: 'overrides' must be a table of TrainConfig keys")
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    sub = {"env": set(EnvConfig.file_keys()),
           "params": {f.name for f in dataclasses.fields(TrainParams)}}
    out = dict(base_raw)
    for key, value in overrides.items():
        if key not in known:
            raise StudyFileError(f"{path}: unknown key 'overrides.{key}' (known: {sorted(known)})")
        if key in sub:
            if not isinstance(value, dict):
                raise StudyFileError(f"{path}: 'overrides.{key}' must be a table")
            for k in value:
                if k not in sub[key]:
                    raise StudyFileError(f"{path}: unknown key 'overrides.{key}.{k}' (known: {sorted(sub[key])})")
            out[key] = {**out.get(key, {}), **value}
        elif key == "route" and isinstance(value, str) and value != "default":
            p = Path(value)
            out[key] = str(p if p.is_absolute() else (study_dir / p).resolve())
        else:
            out[key] = value
    return out


def _study_base(src: str, d: dict, path: Path) -> TrainConfig:
    """The study's base training config: its file's own base chain, the study's overrides and episodes."""
    if "base" not in d or not isinstance(d["base"], str):
        raise StudyFileError(f"{src}: 'base' must name a training config (path relative to the study file)")
    base_path = Path(d["base"])
    base_path = base_path if base_path.is_absolute() else (path.parent / base_path).resolve()
    if not base_path.is_file():
        raise StudyFileError(f"{src}: base: {base_path} not found")
    try:
        base_raw = read_config_file(base_path)          # the config's own base chain, routes resolved
    except ValueError as exc:
        raise StudyFileError(f"{src}: base: {exc}") from None
    base_raw.setdefault("name", base_path.stem)
    merged = _merge_overrides(src, base_raw, d.get("overrides", {}), path.parent)
    if "episodes" in d:
        if not (_is_int(d["episodes"]) and d["episodes"] >= 1):
            raise StudyFileError(f"{src}: 'episodes' must be a positive integer, got {d['episodes']!r}")
        merged["episodes"] = d["episodes"]
    try:
        base = TrainConfig.from_dict(merged, source=f"{src}: base {base_path.name}")
    except ValueError as exc:
        raise StudyFileError(str(exc)) from None
    return base


def _study_space(src: str, d: dict, base: TrainConfig) -> list:
    """The knobs of [space] (an [space.env.X] table is the env knob env.X)."""
    space = d.get("space", {})
    if not isinstance(space, dict):
        raise StudyFileError(f"{src}: 'space' must be a table of knobs")
    knobs = []
    for knob, kd in space.items():
        if knob == "env" and isinstance(kd, dict) and kd and "type" not in kd:
            for sub, skd in kd.items():        # [space.env.energy_scale] is the TOML table env -> energy_scale
                knobs.append(_parse_knob(src, f"{knob}.{sub}", skd, base))
        else:
            knobs.append(_parse_knob(src, knob, kd, base))
    if not knobs:
        raise StudyFileError(f"{src}: 'space' names no knob")
    return knobs


def _study_pruner(src: str, d: dict) -> dict:
    """[pruner]: kind and its known integer options, report_every (evaluations between reports)."""
    pruner = dict(d.get("pruner", {"kind": "median"}))
    pk = pruner.get("kind", "median")
    pruner["kind"] = pk
    p_allowed = {"median": {"n_startup_trials", "n_warmup_steps", "interval_steps", "n_min_trials"},
                 "successive_halving": {"min_resource", "reduction_factor", "min_early_stopping_rate"},
                 "none": set()}
    if pk not in p_allowed:
        raise StudyFileError(f"{src}: pruner.kind must be one of {PRUNERS}, got {pk!r}")
    for key, value in pruner.items():
        if key in ("kind",):
            continue
        if key == "report_every":
            if not (_is_int(value) and value >= 1):
                raise StudyFileError(f"{src}: pruner.report_every must be a positive integer (evaluations), got {value!r}")
            continue
        if key not in p_allowed[pk]:
            raise StudyFileError(f"{src}: unknown key 'pruner.{key}' for kind {pk!r} "
                                 f"(known: {sorted(p_allowed[pk] | {'kind', 'report_every'})})")
        if not (_is_int(value) and value >= 0) and not (key == "min_resource" and value == "auto"):
            raise StudyFileError(f"{src}: pruner.{key} must be an integer >= 0, got {value!r}")
    pruner.setdefault("report_every", 1)

    return pruner


def _study_sampler(src: str, d: dict) -> dict:
    """[sampler]: kind and its known integer options."""
    sampler = dict(d.get("sampler", {"kind": "tpe"}))
    sk = sampler.get("kind", "tpe")
    sampler["kind"] = sk
    s_allowed = {"tpe": {"seed", "n_startup_trials"}, "random": {"seed"}, "grid": {"seed"}}
    if sk not in s_allowed:
        raise StudyFileError(f"{src}: sampler.kind must be one of {SAMPLERS}, got {sk!r}")
    for key, value in sampler.items():
        if key == "kind":
            continue
        if key not in s_allowed[sk]:
            raise StudyFileError(f"{src}: unknown key 'sampler.{key}' for kind {sk!r} "
                                 f"(known: {sorted(s_allowed[sk] | {'kind'})})")
        if not (_is_int(value) and value >= 0):
            raise StudyFileError(f"{src}: sampler.{key} must be an integer >= 0, got {value!r}")
    sampler.setdefault("seed", 0)
    return sampler


def _study_trials(src: str, d: dict, knobs: list, sampler_kind: str) -> int:
    """The number of trials: default the grid's size (grid sampler) or 16; never more than the grid holds."""
    grid_size = None
    if sampler_kind == "grid":
        grid_size = 1
        for k in knobs:
            try:
                grid_size *= len(k.grid())
            except ValueError as exc:
                raise StudyFileError(f"{src}: space.{k.name}: {exc}") from None
    trials = d.get("trials", grid_size if grid_size is not None else 16)
    if not (_is_int(trials) and trials >= 1):
        raise StudyFileError(f"{src}: 'trials' must be a positive integer, got {trials!r}")
    if grid_size is not None and trials > grid_size:
        raise StudyFileError(f"{src}: 'trials' ({trials}) exceeds the grid's {grid_size} points")
    return trials


def load_study_file(path, *, name: str | None = None) -> StudySpec:
    """Read and check a study file; every problem raises :class:`StudyFileError` naming file and key."""
    path = Path(path)
    src = str(path)
    try:
        with open(path, "rb") as fh:
            d = tomllib.load(fh)
    except FileNotFoundError:
        raise StudyFileError(f"{src}: study file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise StudyFileError(f"{src}: invalid TOML: {exc}") from None
    for key in d:
        if key not in _TOP_KEYS:
            raise StudyFileError(f"{src}: unknown key {key!r} (known: {sorted(_TOP_KEYS)})")
    base = _study_base(src, d, path)
    study_name = name or d.get("name", path.stem)
    if not (isinstance(study_name, str) and study_name and all(c.isalnum() or c in "-_." for c in study_name)):
        raise StudyFileError(f"{src}: 'name' must be letters, digits, '-', '_' or '.', got {study_name!r}")
    knobs = _study_space(src, d, base)
    has_seed = any(k.name == "seed" for k in knobs)
    if has_seed and "seeds" in d:
        raise StudyFileError(f"{src}: 'seeds' and 'space.seed' exclude each other (a seed knob is one seed per trial)")
    seeds = d.get("seeds", [base.seed])
    if not (isinstance(seeds, list) and seeds and all(_is_int(s) for s in seeds)):
        raise StudyFileError(f"{src}: 'seeds' must be a non-empty list of integers, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise StudyFileError(f"{src}: 'seeds' has duplicates: {seeds}")
    masses = d.get("masses", [0.9, 1.0, 1.1])
    if not (isinstance(masses, list) and masses and all(_is_num(m) and 0.5 <= m <= 2.0 for m in masses)):
        raise StudyFileError(f"{src}: 'masses' must be a non-empty list of mass factors in [0.5, 2], got {masses!r}")
    if 1.0 not in masses:
        raise StudyFileError(f"{src}: 'masses' must contain the nominal mass 1.0, got {masses!r}")
    objective = d.get("objective", "gap_to_optimum_pct")
    if objective not in OBJECTIVES:
        raise StudyFileError(f"{src}: 'objective' must be one of {OBJECTIVES}, got {objective!r}")

    pruner = _study_pruner(src, d)
    sampler = _study_sampler(src, d)
    trials = _study_trials(src, d, knobs, sampler["kind"])
    for key in ("heartbeat_s", "max_retry"):
        if key in d and not (_is_int(d[key]) and d[key] >= (1 if key == "heartbeat_s" else 0)):
            raise StudyFileError(f"{src}: {key!r} must be a {'positive' if key == 'heartbeat_s' else 'non-negative'} "
                                 f"integer, got {d[key]!r}")
    desc = d.get("description", "")
    if not isinstance(desc, str):
        raise StudyFileError(f"{src}: 'description' must be a string")
    return StudySpec(name=study_name, source=src, base=base, knobs=tuple(knobs), seeds=tuple(seeds),
                     masses=tuple(float(m) for m in masses), trials=trials, objective=objective, pruner=pruner,
                     sampler=sampler, description=desc, heartbeat_s=int(d.get("heartbeat_s", 60)),
                     max_retry=int(d.get("max_retry", 2)))


def seed_study_spec(config, seeds, *, episodes: int | None = None, name: str | None = None,
                    masses=(0.9, 1.0, 1.1)) -> StudySpec:
    """A seed study of one training config (a TOML path or a TrainConfig): one trial per seed (grid sampler,
    no pruning), each assessed like a study trial (gap to the optimum per mass, saving against 800 kW)."""
    from .training import load_config

    if isinstance(config, TrainConfig):
        base, source = config, f"config {config.name}"
    else:
        base, source = load_config(config), str(config)
    if episodes is not None:
        base = base.replace(episodes=int(episodes))
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seed study: seeds must be distinct and non-empty, got {seeds}")
    knob = Knob("seed", "categorical", choices=tuple(seeds))
    return StudySpec(name=name or f"{base.name}_seeds", source=source, base=base,
                     knobs=(knob,), seeds=(), masses=tuple(float(m) for m in masses), trials=len(seeds),
                     pruner={"kind": "none", "report_every": 1}, sampler={"kind": "grid", "seed": 0},
                     description=f"seed study of {source}")


# ---------------------------------------------------------------------------
# storage, sampler, pruner
# ---------------------------------------------------------------------------

def study_dir(name: str, root=None) -> Path:
    return (STUDIES_DIR if root in (None, "") else Path(root)) / name


def requeue_trial(study, trial, max_retry: int = 2) -> bool:
    """Queue a failed trial again with the same parameters, fresh attributes (as Optuna's
    ``RetryHeartbeatStaleTrialCallback``, whose ``failed_trial`` / ``retry_history`` system attributes it
    writes); False once the trial has been retried ``max_retry`` times."""
    import optuna

    history = list(trial.system_attrs.get("retry_history", [])) + [trial.number]
    if len(history) > max_retry:
        return False
    system = {k: v for k, v in trial.system_attrs.items() if k not in ("failed_trial", "retry_history")}
    system.update(failed_trial=history[0], retry_history=history)
    study.add_trial(optuna.create_trial(state=optuna.trial.TrialState.WAITING, params=trial.params,
                                        distributions=trial.distributions, system_attrs=system))
    return True


def _retry_callback(max_retry: int):
    def callback(study, trial) -> None:
        requeue_trial(study, trial, max_retry)
    return callback


def make_storage(url: str | None, folder: Path, *, heartbeat_s: int = 60, max_retry: int = 2):
    """Optuna storage: the journal file ``folder/journal.log`` (default) or a database URL."""
    import optuna

    if url in (None, ""):
        folder.mkdir(parents=True, exist_ok=True)
        from optuna.storages.journal import JournalFileBackend

        return optuna.storages.JournalStorage(JournalFileBackend(str(folder / "journal.log")))
    scheme = url.split(":", 1)[0].split("+", 1)[0]
    if scheme not in ("postgresql", "mysql", "sqlite"):
        raise ValueError(f"--storage {url!r}: expected a postgresql:// (or mysql://, sqlite://) URL")
    import importlib.util
    import inspect

    given = url
    if url.startswith("postgresql://") and importlib.util.find_spec("psycopg") is None \
            and importlib.util.find_spec("psycopg2") is not None:
        url = "postgresql+psycopg2://" + url[len("postgresql://"):]   # SQLAlchemy >= 2.1 defaults to psycopg 3
    kw = {"heartbeat_interval": int(heartbeat_s), "grace_period": 2 * int(heartbeat_s)}
    cb = _retry_callback(max_retry)
    names = inspect.signature(optuna.storages.RDBStorage).parameters
    kw["heartbeat_stale_trial_callback" if "heartbeat_stale_trial_callback" in names else "failed_trial_callback"] = cb
    for attempt in range(4):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return optuna.storages.RDBStorage(url, **kw)
        except Exception as exc:  # sqlalchemy raises its own errors: one line, not a traceback
            # workers starting together on an empty database race to create Optuna's tables; the loser
            # finds them made on the next attempt
            if attempt == 3:
                raise ValueError(f"--storage {given}: cannot connect: {str(exc).splitlines()[0]}") from None
            time.sleep(1.0 + attempt)


def _worker_seed(spec: StudySpec, index: int, n_trials_before: int) -> int:
    """The sampler seed of one worker: the study file's seed mixed with host, worker index, process id and
    the trials the study held when it started, so that workers (here or on other machines) never draw
    the same parameters; each trial records it (``user_attrs["sampler_seed"]``)."""
    host = int(hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8], 16)
    ss = np.random.SeedSequence([int(spec.sampler.get("seed", 0)), host, int(index), os.getpid(),
                                 int(n_trials_before)])
    return int(ss.generate_state(1)[0])


def make_sampler(spec: StudySpec, seed: int):
    import optuna

    kind = spec.sampler["kind"]
    if kind in ("grid", "random"):        # a grid's points are queued trials (open_study), never sampled
        return optuna.samplers.RandomSampler(seed=seed)
    kw = {"n_startup_trials": spec.sampler["n_startup_trials"]} if "n_startup_trials" in spec.sampler else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")                 # constant_liar is experimental
        return optuna.samplers.TPESampler(seed=seed, constant_liar=True, **kw)


def make_pruner(spec: StudySpec):
    import optuna

    kw = {k: v for k, v in spec.pruner.items() if k not in ("kind", "report_every")}
    kind = spec.pruner["kind"]
    if kind == "median":
        return optuna.pruners.MedianPruner(**kw)
    if kind == "successive_halving":
        return optuna.pruners.SuccessiveHalvingPruner(**kw)
    return optuna.pruners.NopPruner()


def open_study(spec: StudySpec, storage_url: str | None = None, root=None, *, create: bool = True,
               sampler_seed: int = 0):
    """Create the study (or load it by name); a different study file under the same name is refused."""
    import optuna

    folder = study_dir(spec.name, root)
    storage = make_storage(storage_url, folder, heartbeat_s=spec.heartbeat_s, max_retry=spec.max_retry)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(study_name=spec.name, storage=storage, direction="minimize",
                                sampler=make_sampler(spec, sampler_seed), pruner=make_pruner(spec),
                                load_if_exists=True)
    sha = study.user_attrs.get("spec_sha")
    if sha is None and create:
        study.set_user_attr("spec_sha", spec.identity_sha())
        study.set_user_attr("spec", json.loads(json.dumps(spec.to_dict(), default=float)))
        if spec.sampler["kind"] == "grid":      # every grid point queued once: workers pop them atomically
            import itertools

            names = [k.name for k in spec.knobs]
            for combo in itertools.product(*(k.grid() for k in spec.knobs)):
                study.enqueue_trial(dict(zip(names, combo)))
    elif sha is not None and sha != spec.identity_sha():
        raise ValueError(f"{spec.source}: study {spec.name!r} already exists in "
                         f"{storage_url or folder / 'journal.log'} with another study file (search space, base "
                         f"config, seeds or budget differ); pass --name to start a new study")
    return study


def load_spec_from_study(name: str, storage_url: str | None = None, root=None) -> tuple[StudySpec, object]:
    """The spec a study was created with and the study itself (for study-report)."""
    import optuna

    folder = study_dir(name, root)
    if storage_url in (None, "") and not (folder / "journal.log").exists():
        raise ValueError(f"study {name!r}: no {folder / 'journal.log'} (pass --storage URL for a database study)")
    storage = make_storage(storage_url, folder)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        study = optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        raise ValueError(f"study {name!r}: not found in {storage_url or folder / 'journal.log'}") from None
    if "spec" not in study.user_attrs:
        raise ValueError(f"study {name!r}: was not created by trainlib (no spec)")
    spec = StudySpec.from_dict(study.user_attrs["spec"])
    return spec, study


# ---------------------------------------------------------------------------
# trial bookkeeping: who runs what, dead workers, counts
# ---------------------------------------------------------------------------

def _start_time(pid: int) -> str:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    fields = stat.rsplit(")", 1)[1].split()
    return "Z" if fields[0] in ("Z", "X") else fields[19]


def worker_token() -> str:
    """``host:pid:start`` of this process (start time from /proc so a reused pid is not mistaken)."""
    return f"{socket.gethostname()}:{os.getpid()}:{_start_time(os.getpid())}"


def token_alive(token: str) -> bool | None:
    """Whether the process of a token is alive (None: another host, cannot tell)."""
    try:
        host, pid, start = token.rsplit(":", 2)
        pid = int(pid)
    except ValueError:
        return None
    if host != socket.gethostname():
        return None
    now = _start_time(pid)
    if now == "Z":
        return False
    if start and Path("/proc").is_dir():
        return now == start
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def reap_dead_trials(study, spec: StudySpec, folder: Path) -> list[int]:
    """Fail the RUNNING trials of dead processes on this host and queue them again (same parameters).

    Serialised by a lock file in the study folder, so two workers never re-queue one trial twice.
    On a database with heartbeats, Optuna's stale-trial check handles other machines as well.
    """
    import optuna
    from filelock import FileLock
    from optuna.trial import TrialState

    folder.mkdir(parents=True, exist_ok=True)
    reaped = []
    with FileLock(str(folder / "reap.lock")):
        if optuna.storages._heartbeat.is_heartbeat_enabled(study._storage):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                optuna.storages.fail_stale_trials(study)        # other machines, by heartbeat
        for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            token = t.user_attrs.get("worker")
            if token is None or token_alive(token) is not False:
                continue
            try:
                study._storage.set_trial_user_attr(t._trial_id, "dead_worker", token)
                ok = study._storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL)
            except optuna.exceptions.UpdateFinishedTrialError:
                continue
            if ok:
                requeue_trial(study, study._storage.get_trial(t._trial_id), spec.max_retry)
                reaped.append(t.number)
    return reaped


def counted_trials(trials) -> dict:
    """Counts by outcome: complete, pruned, failed (counted), retried (a re-queued dead trial), running, waiting."""
    from optuna.trial import TrialState

    retried = set()
    for t in trials:
        retried.update(t.system_attrs.get("retry_history", []))
    out = {"complete": 0, "pruned": 0, "failed": 0, "retried": 0, "running": 0, "waiting": 0}
    for t in trials:
        if t.state == TrialState.COMPLETE:
            out["complete"] += 1
        elif t.state == TrialState.PRUNED:
            out["pruned"] += 1
        elif t.state == TrialState.FAIL:
            out["retried" if t.number in retried else "failed"] += 1
        elif t.state == TrialState.RUNNING:
            out["running"] += 1
        elif t.state == TrialState.WAITING:
            out["waiting"] += 1
    out["finished"] = out["complete"] + out["pruned"] + out["failed"]
    return out


# ---------------------------------------------------------------------------
# the objective
# ---------------------------------------------------------------------------

class OptimumCache:
    """Exact optima (trainlib.optimal.solve) per (route, segmentation, params, t_max, mass), in memory and
    as small JSON files in the study folder (a solve takes seconds on the default route)."""

    def __init__(self, folder: Path | None = None):
        self.folder = folder
        self._memo: dict[str, dict] = {}

    @staticmethod
    def key(config: TrainConfig, boundaries_m, mass_kg: float) -> str:
        text = json.dumps({"route": config.route, "sigma": config.route_sigma_m, "params": config.params.to_dict(),
                           "t_max_s": config.env.t_max_s, "mass_kg": float(mass_kg)}, sort_keys=True, default=float)
        h = hashlib.sha1(text.encode())
        h.update(np.ascontiguousarray(np.asarray(boundaries_m, float)).tobytes())
        return h.hexdigest()[:20]

    def get(self, config: TrainConfig, route, boundaries_m, mass_kg: float) -> dict:
        """``{"energy_kwh", "arrival_s"}`` of the least-energy schedule arriving by t_max."""
        from . import optimal

        key = self.key(config, boundaries_m, mass_kg)
        if key in self._memo:
            return self._memo[key]
        path = None if self.folder is None else self.folder / "optima" / f"{key}.json"
        if path is not None and path.exists():
            res = json.loads(path.read_text())
        else:
            opt = optimal.solve(route, np.asarray(boundaries_m, float), config.params, t_max_s=config.env.t_max_s,
                                mass_kg=float(mass_kg), progress=False)
            res = {"energy_kwh": float(opt.energy_kwh), "arrival_s": float(opt.arrival_s)}
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_suffix(f".{os.getpid()}.tmp")
                tmp.write_text(json.dumps(res))
                tmp.replace(path)
        self._memo[key] = res
        return res


def gap_pct(energy_kwh: float, optimum_kwh: float) -> float:
    """Energy above the exact optimum in percent."""
    return 100.0 * (float(energy_kwh) / float(optimum_kwh) - 1.0)


def assess_run(run_dir, masses, cache: OptimumCache) -> dict:
    """The selected model of a finished run at each mass factor: energy, arrival, late?, gap to the optimum;
    and the saving against the constant-800 kW trip at the nominal mass (thesis 3.11: 4.7 %)."""
    from .baselines import constant_power
    from .training import evaluate_run, load_run

    run = load_run(run_dir)
    cfg = run.config
    m0, t_max = cfg.params.mass_kg, cfg.env.t_max_s
    rows = []
    for f in masses:
        ev = evaluate_run(run, m0 * f)
        opt = cache.get(cfg, run.route, run.boundaries_m, m0 * f)
        rows.append({"mass_factor": float(f), "energy_kwh": float(ev["energy_kwh"]), "arrival_s": float(ev["arrival_s"]),
                     "late": bool(ev["arrival_s"] > t_max), "in_window": bool(ev["in_window"]),
                     "punishments": int(ev["punishments"]), "optimum_kwh": opt["energy_kwh"],
                     "gap_pct": gap_pct(ev["energy_kwh"], opt["energy_kwh"])})
    c800 = constant_power(run.route, 800.0, cfg.params, t_max)["energy_kwh"]
    nominal = next(r for r in rows if r["mass_factor"] == 1.0)
    return {"masses": rows, "constant_800kw_kwh": float(c800),
            "saving_vs_800kw_pct": 100.0 * (1.0 - nominal["energy_kwh"] / float(c800))}


def _eval_record(episode, row) -> dict:
    """The greedy evaluation of one history row (``first_eval`` of a trial's seed)."""
    return {"episode": int(episode), "energy_kwh": float(row["eval_energy_kwh"]),
            "arrival_s": float(row["eval_arrival_s"]), "reward": float(row["eval_reward"])}


def torch_load_history(path: Path) -> list:
    """The history rows a training checkpoint holds (one per episode done)."""
    import torch

    return json.loads(torch.load(path, weights_only=True)["history"])


class Objective:
    """``objective(trial)``: train the trial's config at each seed, return the mean gap to the optimum."""

    def __init__(self, spec: StudySpec, folder: Path, token: str | None = None):
        self.spec = spec
        self.folder = Path(folder)
        self.token = token or worker_token()
        self.cache = OptimumCache(self.folder)
        self.current = None            # the trial being run (for a clean Ctrl-C)
        self.sampler_seed = None

    def suggest(self, trial) -> dict:
        params = {}
        for k in self.spec.knobs:
            if k.kind == "float":
                params[k.name] = trial.suggest_float(k.name, k.low, k.high, log=k.log, step=k.step)
            elif k.kind == "int":
                params[k.name] = trial.suggest_int(k.name, k.low, k.high, log=k.log, step=k.step or 1)
            else:
                params[k.name] = trial.suggest_categorical(k.name, list(k.choices))
        return params

    def run_dir(self, number: int, seed: int) -> Path:
        return self.folder / "trials" / f"{number:05d}" / f"seed{seed}"

    def carry_over(self, number: int, retry_history, seed: int) -> dict | None:
        """A retried trial (its worker died) continues the dead attempt's training at ``seed``.

        The latest earlier attempt (``retry_history``) whose run folder holds a ``checkpoint.pt`` is
        copied into this trial's folder, so ``train(..., resume=True)`` carries on bit-identically from
        the last checkpoint instead of from episode 0.  Returns what the resumed ``on_eval`` needs
        (evaluations already done, the first of them), or None when there is nothing to continue.
        """
        import shutil

        new = self.run_dir(number, seed)
        for prior in reversed(list(retry_history)):
            old = self.run_dir(int(prior), seed)
            if not (old / "checkpoint.pt").exists() or new.exists():
                continue
            shutil.copytree(old, new)
            ck = torch_load_history(new / "checkpoint.pt")
            evals = [r for r in ck if not math.isnan(float(r.get("eval_energy_kwh", math.nan)))]
            first = _eval_record(evals[0]["episode"], evals[0]) if evals else None
            return {"from_trial": int(prior), "episode": len(ck), "n_eval": len(evals), "first_eval": first}
        return None

    def __call__(self, trial) -> float:
        import optuna

        from .training import train

        self.current = trial
        trial.set_user_attr("worker", self.token)
        if self.sampler_seed is not None:
            trial.set_user_attr("sampler_seed", self.sampler_seed)
        params = self.suggest(trial)
        spec = self.spec
        seeds = spec.trial_seeds(params)
        knobs = {k: v for k, v in params.items() if k != "seed"}
        system = trial.storage.get_trial_system_attrs(trial._trial_id)
        attempt = int(system.get("failed_trial", trial.number))   # a retry keeps its first attempt's name
        try:
            configs = [spec.trial_config(knobs, s, f"{spec.name}_t{attempt}_s{s}") for s in seeds]
        except (TypeError, ValueError) as exc:
            trial.set_user_attr("invalid", str(exc))
            raise TrialFailed(f"trial {trial.number}: impossible combination: {exc}") from None
        report_every = int(spec.pruner.get("report_every", 1))
        per_seed, late = [], []
        for i, (seed, cfg) in enumerate(zip(seeds, configs)):
            info = {"seed": seed, "run_dir": str(self.run_dir(trial.number, seed))}
            per_seed.append(info)
            state = {"n_eval": 0, "optimum": None}
            carried = self.carry_over(trial.number, system.get("retry_history", []), seed)
            if carried is not None:
                info["resumed"] = {k: carried[k] for k in ("from_trial", "episode")}
                state["n_eval"] = carried["n_eval"]
                if carried["first_eval"] is not None:
                    info["first_eval"] = carried["first_eval"]

            def on_eval(episode, row, policy, eval_env, cfg=cfg, info=info, state=state, i=i):
                state["n_eval"] += 1
                if state["n_eval"] == 1:
                    info["first_eval"] = _eval_record(episode, row)
                    trial.set_user_attr("seeds", per_seed)
                if state["n_eval"] % report_every:
                    return
                if state["optimum"] is None:
                    state["optimum"] = self.cache.get(cfg, eval_env.unwrapped.route, eval_env.unwrapped.nominal_boundaries_m,
                                                      cfg.params.mass_kg)["energy_kwh"]
                g = (math.inf if row["eval_arrival_s"] > cfg.env.t_max_s
                     else gap_pct(row["eval_energy_kwh"], state["optimum"]))
                step = i * cfg.episodes + int(episode) + 1
                trial.report(g, step)
                if trial.should_prune():
                    info["pruned_at_episode"] = int(episode)
                    trial.set_user_attr("seeds", per_seed)
                    raise optuna.TrialPruned(f"gap {g:.2f} % at step {step}")

            train(cfg, self.run_dir(trial.number, seed), progress=False, figures=False, on_eval=on_eval,
                  resume=carried is not None)
            res = assess_run(self.run_dir(trial.number, seed), spec.masses, self.cache)
            info.update(res)
            late += [f"seed {seed} mass x{r['mass_factor']:g}: arrival {r['arrival_s']:.0f} s > t_max "
                     f"{cfg.env.t_max_s:.0f} s" for r in res["masses"] if r["late"]]
            trial.set_user_attr("seeds", per_seed)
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


def run_worker(spec_dict: dict, storage_url: str | None, root, trials: int, index: int = 0,
               progress: bool | None = None) -> dict:
    """One worker: run trials until the study holds ``trials`` finished ones (complete + pruned + failed)."""
    import optuna
    from optuna.trial import TrialState
    from tqdm.auto import tqdm

    _quiet_optuna()
    spec = StudySpec.from_dict(spec_dict)
    folder = study_dir(spec.name, root)
    study = open_study(spec, storage_url, root)
    objective = Objective(spec, folder)
    n0 = len(study.get_trials(deepcopy=False))
    objective.sampler_seed = _worker_seed(spec, index, n0)
    study.sampler = make_sampler(spec, objective.sampler_seed)
    counts = counted_trials(study.get_trials(deepcopy=False))
    bar = tqdm(total=trials, initial=min(counts["finished"], trials), desc=f"{spec.name} worker {index}",
               unit="trial", position=index, disable=None if progress is None else not progress, leave=True)
    ran = 0
    try:
        while True:
            reap_dead_trials(study, spec, folder)
            counts = counted_trials(study.get_trials(deepcopy=False))
            if counts["finished"] >= trials or counts["finished"] + counts["running"] >= trials:
                break
            try:
                study.optimize(objective, n_trials=1, catch=(TrialFailed,), gc_after_trial=False)
            except KeyboardInterrupt:            # a stopped worker loses at most its running trial
                t = objective.current
                if t is not None:
                    frozen = study._storage.get_trial(t._trial_id)
                    if frozen.state == TrialState.FAIL:
                        requeue_trial(study, frozen, spec.max_retry)
                raise
            ran += 1
            counts = counted_trials(study.get_trials(deepcopy=False))
            bar.n = min(counts["finished"], trials)
            try:
                bar.set_postfix(best=f"{study.best_value:.2f}%", pruned=counts["pruned"], failed=counts["failed"],
                                refresh=False)
            except ValueError:
                pass
            bar.refresh()
    finally:
        bar.close()
    return {"worker": index, "trials_run": ran}


def _spawned_worker(args) -> None:
    run_worker(*args)


_PRELOAD = ["trainlib.study", "trainlib.training", "trainlib.optimal", "trainlib.baselines", "torch._dynamo",
            "optuna.storages.journal", "filelock", "tqdm.auto"]


def _worker_context():
    """Worker processes are forked from a clean fork server that has imported torch, numba and trainlib once
    (a fresh interpreter per worker would spend ~10 s importing); "spawn" where there is no fork server."""
    import multiprocessing as mp

    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(_PRELOAD)
    return ctx


def run_study(spec: StudySpec, *, trials: int | None = None, workers: int = 1, storage: str | None = None,
              root=None, progress: bool | None = None) -> dict:
    """Run (or continue) a study with ``workers`` processes on this machine; returns :func:`study_summary`."""
    trials = spec.trials if trials is None else int(trials)
    if trials < 1:
        raise ValueError(f"--trials must be a positive integer, got {trials}")
    if spec.sampler["kind"] == "grid":
        size = int(np.prod([len(k.grid()) for k in spec.knobs]))
        if trials > size:
            raise ValueError(f"{spec.source}: --trials {trials} exceeds the grid's {size} points")
    if workers < 1:
        raise ValueError(f"--workers must be a positive integer, got {workers}")
    _quiet_optuna()
    open_study(spec, storage, root)              # create it once, check the name against the file
    t0 = time.perf_counter()
    args = (spec.to_dict(), storage, None if root is None else str(root), trials)
    if workers == 1:
        run_worker(*args, 0, progress)
    else:
        ctx = _worker_context()
        procs = [ctx.Process(target=_spawned_worker, args=(args + (i, progress),), daemon=False)
                 for i in range(workers)]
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
            raise RuntimeError(f"study {spec.name}: worker(s) {bad} exited with codes "
                               f"{[procs[i].exitcode for i in bad]}")
    summary = study_summary(open_study(spec, storage, root))
    summary["wall_s"] = round(time.perf_counter() - t0, 2)
    summary["workers"] = workers
    return summary


def study_summary(study) -> dict:
    """Counts by outcome, the best trial and its parameters."""
    trials = study.get_trials(deepcopy=False)
    out = {"name": study.study_name, "trials": len(trials), **counted_trials(trials),
           "numbers": sorted(t.number for t in trials)}
    try:
        best = study.best_trial
        out.update(best_number=best.number, best_value=best.value, best_params=best.params)
    except ValueError:
        out.update(best_number=None, best_value=None, best_params=None)
    return out


# ---------------------------------------------------------------------------
# results: table, best configuration, figures
# ---------------------------------------------------------------------------

def trials_table(study):
    """One row per trial (pandas): number, state, objective (mean gap %, COMPLETE trials only), the last gap
    reported to the pruner, parameters, late/pruned notes."""
    import pandas as pd

    rows = []
    for t in study.get_trials(deepcopy=False):
        seeds = t.user_attrs.get("seeds", [])
        last = t.intermediate_values[max(t.intermediate_values)] if t.intermediate_values else None
        row = {"number": t.number, "state": t.state.name,
               "gap_pct": t.value if t.state.name == "COMPLETE" else None,
               "last_reported_gap_pct": last,
               **{f"{k}": v for k, v in t.params.items()},
               "saving_vs_800kw_pct": t.user_attrs.get("saving_vs_800kw_pct_mean"),
               "late": "; ".join(t.user_attrs.get("late", [])) or None,
               "pruned_at_episode": next((s["pruned_at_episode"] for s in seeds if "pruned_at_episode" in s), None),
               "retry_of": t.system_attrs.get("failed_trial"),
               "seconds": (t.datetime_complete - t.datetime_start).total_seconds()
               if t.datetime_complete and t.datetime_start else None}
        rows.append(row)
    return pd.DataFrame(rows).set_index("number") if rows else pd.DataFrame()


def seed_table(study, saving_target_pct: float = 4.7):
    """One row per finished trial of a seed study (or any study): seed, nominal-mass energy, saving against
    constant 800 kW (and whether it reaches ``saving_target_pct``, the thesis's 4.7 %), gap to the optimum at
    each mass, late arrivals.  A late trip never counts as reaching the target."""
    import pandas as pd

    rows = []
    for t in study.get_trials(deepcopy=False):
        for s in t.user_attrs.get("seeds", []):
            if "masses" not in s:
                continue
            nominal = next(r for r in s["masses"] if r["mass_factor"] == 1.0)
            late = any(r["late"] for r in s["masses"])
            row = {"trial": t.number, "state": t.state.name, "seed": s["seed"],
                   "energy_kwh": nominal["energy_kwh"], "arrival_s": nominal["arrival_s"],
                   "saving_vs_800kw_pct": s["saving_vs_800kw_pct"],
                   "reaches_target": bool(s["saving_vs_800kw_pct"] >= saving_target_pct and not late),
                   "late": late, "gap_pct_mean": float(np.mean([r["gap_pct"] for r in s["masses"]]))}
            for r in s["masses"]:
                row[f"gap_pct_x{r['mass_factor']:g}"] = r["gap_pct"]
            rows.append(row)
    return pd.DataFrame(rows)


def plot_seed_gaps(table, ax=None):
    """Distribution over seeds of the gap to the exact optimum at the nominal mass, and the saving against
    constant 800 kW with the thesis's 4.7 % marked (``table`` from :func:`seed_table`)."""
    import matplotlib.pyplot as plt

    if ax is None:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    else:
        axes = np.atleast_1d(ax)
        fig = axes[0].figure
        if axes.size < 2:
            raise ValueError("plot_seed_gaps: needs two axes (gap, saving)")
    gap, saving = np.asarray(table["gap_pct_x1"], float), np.asarray(table["saving_vs_800kw_pct"], float)
    bins = max(4, min(12, len(gap)))
    axes[0].hist(gap, bins=bins, color="tab:blue", edgecolor="white")
    axes[0].set_xlabel("gap to the exact optimum at 1750 t (%)")
    axes[0].set_ylabel("seeds")
    axes[1].hist(saving, bins=bins, color="tab:green", edgecolor="white")
    axes[1].axvline(4.7, color="k", ls="--", label="thesis: 4.7 %")
    axes[1].set_xlabel("saving against constant 800 kW (%)")
    axes[1].legend()
    fig.suptitle(f"{len(gap)} seeds")
    fig.tight_layout()
    return fig


def best_config(spec: StudySpec, trial) -> TrainConfig:
    """The configuration of a trial at its first seed (the one an exported TOML reproduces)."""
    params = {k: v for k, v in trial.params.items() if k != "seed"}
    seed = spec.trial_seeds(trial.params)[0]
    return spec.trial_config(params, seed, f"{spec.name}_best")


def _toml_value(v, key: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        r = repr(v)
        return r if any(c in r for c in ".en") else r + ".0"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x, key) for x in v) + "]"
    raise ValueError(f"cannot write {key} = {v!r} as TOML")


def to_toml(d: dict, comment: str = "") -> str:
    """A (nested) mapping as TOML: scalars first, then one ``[table]`` per mapping value; None is omitted."""
    lines = [f"# {c}" for c in comment.splitlines()] if comment else []

    def emit(table: dict, prefix: str) -> None:
        subs = []
        for k, v in table.items():
            if v is None:
                continue
            if isinstance(v, dict):
                subs.append((k, v))
            else:
                lines.append(f"{k} = {_toml_value(v, prefix + k)}")
        for k, v in subs:
            lines.append("")
            lines.append(f"[{prefix}{k}]")
            emit(v, f"{prefix}{k}.")

    emit(d, "")
    return "\n".join(lines) + "\n"


def config_toml(config: TrainConfig, out_path, comment: str = "") -> str:
    """TOML text that ``load_config(out_path)`` reads back as ``config`` (route paths relative to it)."""
    d = config.to_dict()
    defaults = TrainConfig()
    for key in ("route_sigma_m", "grad_clip"):
        if d[key] is None and getattr(defaults, key) is not None:
            if key == "route_sigma_m":
                d[key] = 0.0                      # 0 and None both interpolate linearly (TrainConfig doc)
            else:
                raise ValueError(f"cannot write {key} = None as TOML")
    d["selection_masses"] = list(d["selection_masses"])
    route = d["route"]
    if isinstance(route, str) and route != "default":
        d["route"] = os.path.relpath(route, Path(out_path).resolve().parent)
    return to_toml(d, comment)


def export_best(spec: StudySpec, study, out_path, *, force: bool = False) -> dict:
    """Write the best trial's configuration as a TOML for ``python -m trainlib train``."""
    try:
        best = study.best_trial
    except ValueError:
        raise ValueError(f"study {spec.name}: no completed trial yet, so no best configuration") from None
    cfg = best_config(spec, best)
    out_path = Path(out_path)
    text = config_toml(cfg, out_path, comment=(
        f"Best configuration of study {spec.name} (trial {best.number}: mean gap {best.value:.3f} % to the exact "
        f"optimum over seeds {list(spec.trial_seeds(best.params))} x masses {list(spec.masses)}, "
        f"{cfg.episodes} episodes).\nParameters: {json.dumps(best.params, default=float)}\n"
        f"Written by: python -m trainlib study-report {spec.name}; train it with\n"
        f"  python -m trainlib train {out_path.name}"))
    if out_path.exists() and out_path.read_text() != text and not force:
        raise ValueError(f"{out_path}: exists with other content; pass --force to overwrite it or --out another file")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(text)
    return {"path": str(out_path), "trial": best.number, "value": best.value, "params": best.params,
            "seed": cfg.seed}


def plot_history(study):
    """Optimisation history (optuna.visualization.matplotlib): each completed trial's gap and the best so far."""
    import matplotlib
    import optuna.visualization.matplotlib as ovm

    with warnings.catch_warnings(), matplotlib.rc_context():       # optuna sets the ggplot style globally
        warnings.simplefilter("ignore")
        ax = ovm.plot_optimization_history(study, target_name="mean gap to the optimum (%)")
    return ax.figure


def plot_importances(study):
    """Parameter importances over the completed trials (optuna.visualization.matplotlib with Optuna's default,
    deterministic PED-ANOVA evaluator)."""
    import matplotlib
    import optuna.visualization.matplotlib as ovm

    with warnings.catch_warnings(), matplotlib.rc_context():       # optuna sets the ggplot style globally
        warnings.simplefilter("ignore")
        ax = ovm.plot_param_importances(study, target_name="mean gap (%)")
    return ax.figure


def plot_slices(study):
    """Per-parameter slices: each completed trial's gap against each knob's value."""
    import matplotlib
    import optuna.visualization.matplotlib as ovm

    with warnings.catch_warnings(), matplotlib.rc_context():       # optuna sets the ggplot style globally
        warnings.simplefilter("ignore")
        axes = ovm.plot_slice(study, target_name="mean gap (%)")
    ax = axes.ravel()[0] if hasattr(axes, "ravel") else axes
    return ax.figure


def write_figures(study, folder, prefix: str) -> dict:
    """Save the three figures as ``folder/PREFIX_{history,importances,slices}.png``; a figure the trials cannot
    support yet (e.g. importances with fewer than two completed trials) is listed with the reason."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from optuna.trial import TrialState

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    done = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    out = {"written": [], "skipped": {}}
    for name, fn, need in (("history", plot_history, 1), ("importances", plot_importances, 2),
                           ("slices", plot_slices, 1)):
        if len(done) < need:
            out["skipped"][name] = f"needs {need} completed trial(s), the study has {len(done)}"
            continue
        try:
            fig = fn(study)
        except (ValueError, RuntimeError) as exc:
            out["skipped"][name] = str(exc).splitlines()[0]
            continue
        path = folder / f"{prefix}_{name}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        out["written"].append(str(path))
    return out


def report(name: str, *, storage: str | None = None, root=None, out=None, figures_dir=None,
           force: bool = False) -> dict:
    """Table, best TOML and figures of a study (what ``study-report`` prints and writes)."""
    _quiet_optuna()
    spec, study = load_spec_from_study(name, storage, root)
    table = trials_table(study)
    summary = study_summary(study)
    best = None
    if summary["complete"]:
        best = export_best(spec, study, out or study_dir(name, root) / "best.toml", force=force)
    figs = write_figures(study, FIGURES_DIR if figures_dir in (None, "") else figures_dir, f"study_{name}")
    return {"summary": summary, "table": table, "best": best, "figures": figs, "spec": spec}
