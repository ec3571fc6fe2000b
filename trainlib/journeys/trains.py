"""Train models for journeys: TTOBench train files and the thesis's freight train, in SI units.

A :class:`TrainModel` carries what the journey step model needs (docs: the journeys contract;
TTOBench = Kouzoupis, Pendharkar, Corman, Oper. Res. Forum 4:67, 2023, trains/README.md):

* effective mass m_e = m (1 + rho), rho the rotating-mass factor as a fraction;
* Davis resistance R(v) = r0 + r1 v + r2 v^2 (N, v in m/s);
* traction force F_t <= min(F_t_max, P_t_max / v), regenerative force F_r <= min(F_r_max, P_r_max / v),
  pneumatic force F_p <= F_p_max, acceleration within [-max_decel, max_accel];
* energy drawn from the supply E = W_t / eta_t - eta_r W_r + P_aux t (ms-eetc's definition:
  Kouzoupis, Pendharkar, Corman, Transp. Res. C 2023).

TTOBench gives kN, kW, km/h, % and Davis coefficients with v in km/h: r1 in kN/(km/h),
r2 in kN/(km/h)^2; :func:`read_ttobench_train` converts them, :func:`train_to_ttobench` back.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..physics import KMH, TrainParams
from ..readers import load_json
from ..route import DATA_DIR

NO_LIMIT_KN = 1.0e6
"""A TTOBench force of this many kN or more stands for "no limit" (math.inf in a TrainModel):
:func:`train_to_ttobench` writes it for an infinite force (TTOBench has no field for "none"),
and :func:`read_ttobench_train` reads it back as math.inf. 1e6 kN is ~570 m/s^2 on 1750 t."""
TRAINS_DIR = DATA_DIR / "ttobench" / "trains"
"""The TTOBench trains copied into the repository (BSD-2, unchanged)."""
FREIGHT_SERVICE_DECEL_MPS2 = 0.3
"""Service braking of the thesis's freight train (the thesis has no brake; our choice, a typical
freight service deceleration): pneumatic force 0.3 m/s^2 x mass and max_decel 0.3 m/s^2."""


@dataclass(frozen=True)
class TrainModel:
    """A train in SI units (see the module docstring for the model)."""

    name: str
    """Identifier (TTOBench ``metadata.id``)."""
    mass_kg: float
    """Static mass m, kg."""
    rho: float
    """Rotating-mass factor as a fraction (0.06 = 6 %); m_e = m (1 + rho)."""
    max_traction_power_w: float
    """P_t_max, W."""
    max_traction_force_n: float
    """F_t_max, N (math.inf where none)."""
    max_regen_power_w: float
    """P_r_max, W (0 where the train has no regenerative brake)."""
    max_regen_force_n: float
    """F_r_max, N (0 where the train has no regenerative brake)."""
    max_pneumatic_force_n: float
    """F_p_max, N."""
    max_accel_mps2: float
    """Largest acceleration, m/s^2 (math.inf where not given)."""
    max_decel_mps2: float
    """Largest deceleration (positive), m/s^2 (math.inf where not given)."""
    max_speed_mps: float
    """The train's own maximum speed, m/s."""
    r0_n: float
    """Davis constant term, N."""
    r1_n_per_mps: float
    """Davis linear term, N/(m/s)."""
    r2_n_per_mps2: float
    """Davis quadratic term, N/(m/s)^2."""
    eta_traction: float
    """Traction efficiency supply -> wheel, fraction."""
    eta_regen: float
    """Regeneration efficiency wheel -> supply, fraction."""
    aux_power_w: float = 0.0
    """Auxiliary power drawn all the time (standing included), W."""
    length_m: float = 0.0
    """Train length, m (information only: the model is a point mass)."""
    source: str = ""
    """File or constructor the train came from."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.type == "str" or f.name in ("name", "source"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) or v < 0:
                raise ValueError(f"train {self.name}: {f.name} must be a number >= 0, got {v!r}")
            object.__setattr__(self, f.name, float(v))
        for name in ("mass_kg", "max_traction_power_w", "max_speed_mps", "eta_traction", "eta_regen"):
            if not (0 < getattr(self, name) < math.inf):
                raise ValueError(f"train {self.name}: {name} must be positive and finite, got {getattr(self, name)}")
        for name in ("eta_traction", "eta_regen"):
            if getattr(self, name) > 1:
                raise ValueError(f"train {self.name}: {name} is a fraction <= 1, got {getattr(self, name)}")
        for name in ("max_accel_mps2", "max_decel_mps2", "max_traction_force_n"):
            if getattr(self, name) == 0:
                raise ValueError(f"train {self.name}: {name} must be positive (math.inf for no limit)")
        for name in ("rho", "max_regen_power_w", "max_regen_force_n", "max_pneumatic_force_n", "r0_n",
                     "r1_n_per_mps", "r2_n_per_mps2", "aux_power_w", "length_m"):
            if getattr(self, name) == math.inf:
                raise ValueError(f"train {self.name}: {name} must be finite")

    @property
    def effective_mass_kg(self) -> float:
        """m_e = m (1 + rho), kg."""
        return self.mass_kg * (1.0 + self.rho)

    @property
    def has_regen(self) -> bool:
        return self.max_regen_power_w > 0 and self.max_regen_force_n > 0

    def resistance_n(self, speed_mps):
        """Davis resistance R(v) = r0 + r1 v + r2 v^2, N (vectorised)."""
        v = np.asarray(speed_mps, float)
        return self.r0_n + (self.r1_n_per_mps + self.r2_n_per_mps2 * v) * v

    def traction_limit_n(self, speed_mps):
        """min(F_t_max, P_t_max / v), N (F_t_max at v = 0; vectorised)."""
        return _force_limit(self.max_traction_force_n, self.max_traction_power_w, speed_mps)

    def regen_limit_n(self, speed_mps):
        """min(F_r_max, P_r_max / v), N (0 without regeneration; vectorised)."""
        if not self.has_regen:
            return np.zeros_like(np.asarray(speed_mps, float))
        return _force_limit(self.max_regen_force_n, self.max_regen_power_w, speed_mps)

    def replace(self, **changes) -> "TrainModel":
        return dataclasses.replace(self, **changes)

    def without_regen(self) -> "TrainModel":
        """A copy with no regenerative brake (power and force 0)."""
        return self.replace(max_regen_power_w=0.0, max_regen_force_n=0.0)


def _force_limit(force_n: float, power_w: float, speed_mps):
    v = np.asarray(speed_mps, float)
    with np.errstate(divide="ignore"):
        by_power = np.where(v > 0, power_w / np.where(v > 0, v, 1.0), np.inf)
    return np.minimum(force_n, by_power)


# ---------------------------------------------------------------------------------------------
# TTOBench train files

_KN = 1000.0
_FIELDS = {  # TTOBench field: (TrainModel field, unit, factor to SI (% is divided by 100), required, default SI)
    "mass": ("mass_kg", "kg", 1.0, True, None),
    "rho": ("rho", "%", 0.01, False, 0.0),
    "max traction power": ("max_traction_power_w", "kW", 1000.0, True, None),
    "max traction force": ("max_traction_force_n", "kN", _KN, True, None),
    "max reg braking power": ("max_regen_power_w", "kW", 1000.0, False, 0.0),
    "max reg braking force": ("max_regen_force_n", "kN", _KN, False, 0.0),
    "max pn braking force": ("max_pneumatic_force_n", "kN", _KN, False, 0.0),
    "max acceleration": ("max_accel_mps2", "m/s^2", 1.0, False, math.inf),
    "max deceleration": ("max_decel_mps2", "m/s^2", 1.0, False, math.inf),
    "max speed": ("max_speed_mps", "km/h", KMH, True, None),
    "rolling resistance r0": ("r0_n", "kN", _KN, True, None),
    "rolling resistance r1": ("r1_n_per_mps", "kN/(km/h)", _KN * 3.6, True, None),
    "rolling resistance r2": ("r2_n_per_mps2", "kN/(km/h)^2", _KN * 3.6 * 3.6, True, None),
    "efficiency traction": ("eta_traction", "%", 0.01, False, 1.0),
    "efficiency reg brake": ("eta_regen", "%", 0.01, False, 1.0),
    "length": ("length_m", "m", 1.0, False, 0.0),
    "auxiliary power": ("aux_power_w", "kW", 1000.0, False, 0.0),
}
_POSITIVE = {"mass", "max traction power", "max traction force", "max speed", "max acceleration",
             "max deceleration", "efficiency traction", "efficiency reg brake"}
_NO_LIMIT_OK = {"max traction force"}
_OMIT_AT_DEFAULT = {"max acceleration", "max deceleration", "length", "auxiliary power"}


def _read_field(path, doc: dict, key: str):
    attr, unit, factor, required, default = _FIELDS[key]
    if key not in doc:
        if required:
            raise ValueError(f"{path}: field '{key}': missing (required, in {unit})")
        return default
    sec = doc[key]
    if not isinstance(sec, dict) or "value" not in sec:
        raise ValueError(f"{path}: field '{key}': expected {{\"unit\": \"{unit}\", \"value\": number}}, got {sec!r}")
    if sec.get("unit") != unit:
        raise ValueError(f"{path}: field '{key}': unit {sec.get('unit')!r}, expected {unit!r}")
    v = sec["value"]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{path}: field '{key}': expected a finite number, got {v!r}")
    if v < 0 or (v == 0 and key in _POSITIVE):
        raise ValueError(f"{path}: field '{key}': must be {'positive' if key in _POSITIVE else '>= 0'}, got {v!r}")
    if key.startswith("efficiency") and v > 100:
        raise ValueError(f"{path}: field '{key}': an efficiency in % is at most 100, got {v!r}")
    if key in _NO_LIMIT_OK and v >= NO_LIMIT_KN:
        return math.inf
    return float(v) / 100.0 if unit == "%" else float(v) * factor


def read_ttobench_train(path) -> TrainModel:
    """Read a TTOBench train JSON (trains/README.md) into a :class:`TrainModel` (SI).

    Required: mass (kg), max traction power (kW), max traction force (kN; >= NO_LIMIT_KN = none),
    max speed (km/h), rolling resistance r0 (kN), r1 (kN/(km/h)), r2 (kN/(km/h)^2).
    Optional: rho (%, 0), max reg braking power (kW) / force (kN) (absent or 0: no regeneration, both 0),
    max pn braking force (kN, 0), max acceleration / deceleration (m/s^2, no limit), length (m, 0),
    efficiency traction / reg brake (%; **absent means 100 %**; every TTOBench train gives them), and
    ``auxiliary power`` (kW; not a TTOBench field, written by :func:`train_to_ttobench` when non-zero).
    Every problem: ``ValueError("<file>: field '<name>': <what>")``.
    """
    path = Path(path)
    doc = load_json(path)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: a TTOBench train is a JSON object, got {type(doc).__name__}")
    if "stops" in doc or "timing points" in doc:
        raise ValueError(f"{path}: field 'mass': missing; this looks like a TTOBench track or journey, not a train")
    kw = {_FIELDS[k][0]: _read_field(path, doc, k) for k in _FIELDS}
    if kw["max_regen_power_w"] == 0 or kw["max_regen_force_n"] == 0:
        kw["max_regen_power_w"] = kw["max_regen_force_n"] = 0.0
    meta = doc.get("metadata", {})
    name = meta.get("id") if isinstance(meta, dict) and isinstance(meta.get("id"), str) else path.stem
    return TrainModel(name=name, source=str(path), **kw)


def train_to_ttobench(train: TrainModel) -> dict:
    """The TTOBench train JSON document of a train (units as TTOBench; inverse of read_ttobench_train).

    An infinite traction force is written as NO_LIMIT_KN kN; no regeneration as power and force 0;
    infinite acceleration/deceleration limits are left out (TTOBench: optional); auxiliary power, not a
    TTOBench field, is written as ``auxiliary power`` (kW) only when non-zero.
    """
    doc = {"metadata": {"id": train.name, "library version": "TTOBench v1.5", "created by": "trainlib",
                        "description": f"written by trainlib.journeys.train_to_ttobench from {train.source or train.name}"}}
    for key, (attr, unit, factor, required, default) in _FIELDS.items():
        v = getattr(train, attr)
        if key in _OMIT_AT_DEFAULT and v == default:
            continue
        doc[key] = {"unit": unit, "value": NO_LIMIT_KN if v == math.inf else v * 100.0 if unit == "%" else v / factor}
    return doc


def freight_train(params: TrainParams | None = None) -> TrainModel:
    """The thesis's freight train (trainlib.physics.TrainParams, thesis 2.2, 3.3) as a TrainModel.

    r0 = mu m g, r1 = 0, r2 = rho_air C_d A / 2 (the thesis's friction and air terms, Eqs. 14-15,
    per unit horizontal distance), rho = 0, P_t_max = the top power level (1600 kW), no force limit,
    no regeneration, efficiencies 1, no auxiliaries, max speed = params.max_speed_kmh.
    Braking: the thesis has none; our choice is a freight service brake of
    FREIGHT_SERVICE_DECEL_MPS2 = 0.3 m/s^2: pneumatic force 0.3 m/s^2 x m and max_decel 0.3 m/s^2.
    """
    p = TrainParams() if params is None else params
    m = p.mass_kg
    return TrainModel(name="trainlib_freight", mass_kg=m, rho=0.0,
                      max_traction_power_w=float(max(p.power_levels_kw)) * 1000.0, max_traction_force_n=math.inf,
                      max_regen_power_w=0.0, max_regen_force_n=0.0,
                      max_pneumatic_force_n=FREIGHT_SERVICE_DECEL_MPS2 * m, max_accel_mps2=math.inf,
                      max_decel_mps2=FREIGHT_SERVICE_DECEL_MPS2, max_speed_mps=p.max_speed_mps,
                      r0_n=p.mu * m * p.g_mps2, r1_n_per_mps=0.0, r2_n_per_mps2=0.5 * p.rho_kgm3 * p.cd * p.area_m2,
                      eta_traction=1.0, eta_regen=1.0, source="trainlib.physics.TrainParams (thesis 3.3)")


def load_train(spec) -> TrainModel:
    """``"freight"`` (the thesis's train), a TTOBench train file, or the id of a train in data/ttobench/trains."""
    if isinstance(spec, str) and spec == "freight":
        return freight_train()
    path = Path(spec)
    if not path.exists() and (TRAINS_DIR / f"{spec}.json").exists():
        path = TRAINS_DIR / f"{spec}.json"
    if not path.exists():
        raise ValueError(f"{spec}: no such train file (or 'freight', or an id in {TRAINS_DIR})")
    return read_ttobench_train(path)


__all__ = ["FREIGHT_SERVICE_DECEL_MPS2", "NO_LIMIT_KN", "TRAINS_DIR", "TrainModel", "freight_train", "load_train",
           "read_ttobench_train", "train_to_ttobench"]
