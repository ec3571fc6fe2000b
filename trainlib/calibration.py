"""Fit friction mu and drag C_d to a recorded trip by the thesis's grid search (Eq. 18).

Thesis 2.2 ("Resistance Parameter Estimation") and 3.3.

A recording is a table of points along the route: ``distance_m``, ``speed_mps``,
``power_kw`` and ``braking``.  Row ``i``'s power and braking flag describe the
driving from point ``i`` to point ``i + 1`` (the thesis initialises each segment
"with speed and power values from the data"); the last row's power and flag are
not used.  A segment ``i -> i+1`` is a braking segment when row ``i`` says
``braking``; braking segments are never scored (thesis 3.3, "excluding those where
braking was recorded").

Two error measures over the grid of friction coefficients mu and drag coefficients
C_d (mass m and area A fixed, thesis 3.3):

* **reset** (thesis Eq. 18, Fig. 15): every non-braking segment is simulated on its
  own from the recorded start speed at the recorded power; its simulated end speed
  is compared with the recorded end speed;
* **accumulated** (thesis Fig. 16): the simulation carries its own speed from
  segment to segment.  The braking force is not recorded, so the simulation cannot
  follow a braking segment: after one it restarts from the recorded speed at the end
  of the braking segment (a *chain* of consecutive non-braking segments is one
  continuous simulation), and braking segments are left out of the error.  The
  first chain starts from the recorded speed at its first point.

Both use the route's 50 m steps split at the recording points
(``route.steps(boundaries)``) and the compiled batch physics of
:mod:`trainlib.physics`: all grid pairs advance together; in reset mode the batch is
pairs x segments, padded with zero-length steps.  A recorded start speed below the
0.1 m/s floor (a standing start) starts the simulation at the floor (thesis 2.4).

The grid optimum is by default the pair with the lowest reset-mode error, the
thesis's criterion; the accumulated-mode optimum is reported beside it.  At 0.2 m/s
speed noise and ~417 m segments the reset mode pins mu but not C_d (drag is small
beside friction; see :func:`standard_errors`); the accumulated mode pins both.  :func:`refine`
continues from a grid optimum with :func:`scipy.optimize.minimize`.

The company's recording used in the thesis is private; the default recording is a synthetic
one whose true parameters are known, made by ``data/kybartai_paneriai/make_recorded_trip.py``
(the generator lives beside the data it makes; this module only fits).
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from .fileio import atomic_write_text, atomic_writer, require_file
from .physics import TrainParams, simulate

REQUIRED_COLUMNS = ("distance_m", "speed_mps", "power_kw", "braking")
"""Columns a recording must have."""

DEFAULT_RECORDING = Path(__file__).resolve().parent.parent / "data" / "kybartai_paneriai" / "recorded_trip.csv"
"""The synthetic recorded trip on the default route."""

_TRUE_STRINGS = {"true", "1", "yes", "t", "y"}
_FALSE_STRINGS = {"false", "0", "no", "f", "n"}
_EDGE_TOL_M = 1e-3
_CHUNK_ELEMENTS = 1 << 21          # bound on (batch x steps) per kernel call, memory only
_MAX_CHAIN_STEPS = 1024            # accumulated mode: steps per kernel call


MIN_SCORED_SEGMENTS = 10
"""Fewest non-braking recording segments a fit accepts (:meth:`Recording.check_usable`)."""


def thesis_mu_grid() -> np.ndarray:
    """Friction coefficients of the thesis grid: 0.001 .. 0.005 in steps of 0.00025 (17 values, thesis 3.3)."""
    return np.round(0.001 + 0.00025 * np.arange(17), 12)


def thesis_cd_grid() -> np.ndarray:
    """Drag coefficients of the thesis grid: 0.1 .. 1.5 in steps of 0.05 (29 values, thesis 3.3)."""
    return np.round(0.1 + 0.05 * np.arange(29), 12)


# ---------------------------------------------------------------------------
# Recordings
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Recording:
    """A recorded trip: speed and power at ordered points along the route."""

    distance_m: np.ndarray
    """Along-track position of each point (n,), strictly increasing, >= 0."""
    speed_mps: np.ndarray
    """Recorded speed at each point (n,), >= 0."""
    power_kw: np.ndarray
    """Engine power from each point to the next (n,), >= 0 (last entry unused)."""
    braking: np.ndarray
    """True where the driver braked from this point to the next (n,) (last entry unused)."""
    source: str = "<arrays>"
    """File the recording came from (named in every error)."""
    meta: dict = field(default_factory=dict)
    """Metadata, e.g. the true parameters of a synthetic recording."""
    rows: tuple = field(default=(), repr=False)
    """How each point is named in messages: ``line N (data row M)`` of the file as the route reader
    counts them; empty (arrays): ``row i``, the 0-based index."""

    def __post_init__(self) -> None:
        for name in ("distance_m", "speed_mps", "power_kw"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float))
        object.__setattr__(self, "braking", np.asarray(self.braking, dtype=bool))
        _validate_arrays(self.source, self.distance_m, self.speed_mps, self.power_kw, self.braking, self.rows)

    def row(self, i: int) -> str:
        """The name of point ``i`` in messages (:attr:`rows`)."""
        return _row(self.rows, i)

    @property
    def n_points(self) -> int:
        return int(self.distance_m.size)

    @property
    def n_segments(self) -> int:
        return self.n_points - 1

    @property
    def power_w(self) -> np.ndarray:
        return self.power_kw * 1000.0

    @property
    def braking_segments(self) -> np.ndarray:
        """Braking flag of each segment i -> i+1 (n-1,)."""
        return self.braking[:-1].copy()

    @property
    def scored_segments(self) -> np.ndarray:
        """Segments that enter the error (n-1,): all non-braking ones."""
        return ~self.braking[:-1]

    def check_route(self, route) -> None:
        """Raise ``ValueError`` naming the row if a point lies beyond the route's length."""
        length = float(route.length_m)
        bad = np.flatnonzero(self.distance_m > length + _EDGE_TOL_M)
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"{self.source}: {self.row(i)}: distance_m {self.distance_m[i]:.3f} m lies beyond the "
                             f"end of route {route.name!r} ({length:.3f} m)")

    def check_usable(self) -> None:
        """Raise ``ValueError`` unless ``MIN_SCORED_SEGMENTS`` (10) non-braking segments can be scored.

        Two parameters need at least two; a handful fits the noise (a 3-point recording lands on the
        grid's corner), so ten are required.
        """
        if self.n_segments < 2:
            raise ValueError(f"{self.source}: a recording needs at least two segments (three points) to fit "
                             f"mu and C_d, got {self.n_points} point(s) = {self.n_segments} segment(s)")
        used = int(self.scored_segments.sum())
        if used < MIN_SCORED_SEGMENTS:
            raise ValueError(f"{self.source}: only {used} of {self.n_segments} segments are free of braking; "
                             f"at least {MIN_SCORED_SEGMENTS} non-braking segments are needed to fit mu and C_d "
                             "(braking segments are excluded, thesis 3.3; the recording is too short)")

    def to_frame(self):
        import pandas as pd

        return pd.DataFrame({"distance_m": self.distance_m, "speed_mps": self.speed_mps,
                             "power_kw": self.power_kw, "braking": self.braking})

    def to_csv(self, path) -> None:
        with atomic_writer(path, "w", newline="") as fh:
            self.to_frame().to_csv(fh, index=False, float_format="%.6f")


def _row(rows, i) -> str:
    return rows[int(i)] if len(rows) > int(i) else f"row {int(i)}"


def _validate_arrays(src, x, v, p, brk, rows=()) -> None:
    n = x.size
    if x.ndim != 1 or any(a.shape != x.shape for a in (v, p, brk)):
        raise ValueError(f"{src}: distance_m, speed_mps, power_kw and braking must be 1-D of equal length, "
                         f"got {x.shape}, {v.shape}, {p.shape}, {brk.shape}")
    if n < 1:
        raise ValueError(f"{src}: the recording has no rows")
    for name, arr in (("distance_m", x), ("speed_mps", v), ("power_kw", p)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise ValueError(f"{src}: {_row(rows, bad[0])}: {name} is missing or not a finite number")
    bad = np.flatnonzero(x < -_EDGE_TOL_M)
    if bad.size:
        raise ValueError(f"{src}: {_row(rows, bad[0])}: distance_m {x[bad[0]]} m is negative")
    bad = np.flatnonzero(np.diff(x) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(f"{src}: {_row(rows, i)}: distance_m must increase strictly ({x[i - 1]} m then {x[i]} m)")
    bad = np.flatnonzero(v < 0)
    if bad.size:
        raise ValueError(f"{src}: {_row(rows, bad[0])}: speed_mps {v[bad[0]]} is negative")
    bad = np.flatnonzero(p < 0)
    if bad.size:
        raise ValueError(f"{src}: {_row(rows, bad[0])}: power_kw {p[bad[0]]} is negative")


def _parse_bool(values, src, rows=()) -> np.ndarray:
    out = np.empty(len(values), dtype=bool)
    for i, raw in enumerate(values):
        s = str(raw).strip().lower()
        if s in _TRUE_STRINGS:
            out[i] = True
        elif s in _FALSE_STRINGS:
            out[i] = False
        else:
            what = "missing" if s in ("", "nan", "none") else f"{raw!r} is not a boolean (true/false, 1/0)"
            raise ValueError(f"{src}: {_row(rows, i)}: braking {what}")
    return out


def _data_row_labels(path: Path, n_rows: int) -> tuple:
    """``line N (data row M)`` of each of the ``n_rows`` data rows pandas read (blank lines skipped, as
    pandas skips them); () if the count does not match (then messages use 0-based row indices)."""
    import csv

    lines = []
    with open(path, newline="", encoding="utf-8-sig") as fh:
        reader = csv.reader(fh)
        for cells in reader:
            if cells and any(c.strip() for c in cells):
                lines.append(reader.line_num)
    lines = lines[1:]                                # the header
    if len(lines) != n_rows:
        return ()
    return tuple(f"line {n} (data row {k})" for k, n in enumerate(lines, start=1))


def load_recording(path=None, route=None) -> Recording:
    """Read a recording CSV (columns distance_m, speed_mps, power_kw, braking) and check it.

    Rows are named as the route reader names them: ``line N (data row M)`` (file line N, 1-based; M-th
    data row below the header, 1-based; blank lines are skipped and counted as lines).  Missing
    columns, missing or non-numeric values, non-increasing distance, negative
    speed or power, and (with ``route``) a distance beyond the route's end raise
    ``ValueError`` naming the file and the row.  Metadata next to the CSV
    (same name, ``.json``) is read into ``Recording.meta``.
    """
    import pandas as pd

    path = Path(DEFAULT_RECORDING if path is None else path)
    src = str(path)
    require_file(path, missing="recording file not found")
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise ValueError(f"{src}: cannot parse as CSV: {exc}") from exc
    df.columns = [c.strip() for c in df.columns]
    rows = _data_row_labels(path, len(df))
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{src}: missing column(s) {missing}; a recording needs {list(REQUIRED_COLUMNS)}, "
                         f"found {list(df.columns)}")
    cols = {}
    for name in ("distance_m", "speed_mps", "power_kw"):
        text = df[name].str.strip()
        num = pd.to_numeric(text.where(text != ""), errors="coerce").to_numpy(float)
        bad = np.flatnonzero(~np.isfinite(num))
        if bad.size:
            i = int(bad[0])
            shown = text.iloc[i]
            what = "is missing" if shown in ("", "nan", "NaN") else f"{shown!r} is not a finite number"
            raise ValueError(f"{src}: {_row(rows, i)}: {name} {what}")
        cols[name] = num
    braking = _parse_bool(df["braking"].tolist(), src, rows)
    meta = {}
    meta_path = path.with_suffix(".json")
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{meta_path}: metadata is not valid JSON: {exc}") from exc
    rec = Recording(cols["distance_m"], cols["speed_mps"], cols["power_kw"], braking, source=src, meta=meta,
                    rows=rows)
    if route is not None:
        rec.check_route(route)
    return rec


# ---------------------------------------------------------------------------
# Segments of a recording on a route
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class RecordingSteps:
    """The route's simulation steps split at the recording points."""

    steps: object
    """:class:`trainlib.route.Steps` split at the recording points."""
    point_edge: np.ndarray
    """Index into ``steps.x_m`` of each recording point (n,)."""
    vmax_mps: np.ndarray
    """Speed limit of each step with the train's maximum applied (K,)."""
    step_power_w: np.ndarray
    """Recorded power on each step (K,), 0 outside the recording."""

    @property
    def n_steps_per_segment(self) -> np.ndarray:
        return np.diff(self.point_edge)


def recording_steps(route, recording: Recording, params: TrainParams | None = None) -> RecordingSteps:
    """Split the route's steps at the recording points (``route.steps(boundaries)``)."""
    params = params or TrainParams()
    recording.check_route(route)
    x = recording.distance_m.copy()
    length = float(route.length_m)
    lead = x[0] > _EDGE_TOL_M
    if not lead:
        x[0] = 0.0
    tail = length - x[-1] > _EDGE_TOL_M
    if not tail:
        x[-1] = length
    b = np.concatenate([[0.0] if lead else [], x, [length] if tail else []])
    steps = route.steps(b)
    point_edge = steps.segment_edges[int(lead):int(lead) + x.size].astype(np.int64)
    vmax = np.minimum(steps.vmax_mps, params.max_speed_mps)
    power = np.zeros(steps.n_steps)
    seg_of_step = np.searchsorted(point_edge, np.arange(steps.n_steps), side="right") - 1
    inside = (seg_of_step >= 0) & (seg_of_step < x.size - 1)
    power[inside] = recording.power_w[seg_of_step[inside]]
    return RecordingSteps(steps=steps, point_edge=point_edge, vmax_mps=vmax, step_power_w=power)


def _padded_segments(rs: RecordingSteps, seg_idx: np.ndarray):
    """(S, Kmax) step arrays of the chosen segments, padded with zero-length steps."""
    counts = rs.n_steps_per_segment[seg_idx]
    k_max = max(int(counts.max()), 1)
    idx = rs.point_edge[seg_idx][:, None] + np.arange(k_max)[None, :]
    valid = np.arange(k_max)[None, :] < counts[:, None]
    idx = np.where(valid, idx, 0)
    st = rs.steps
    ds = np.where(valid, st.ds_m[idx], 0.0)
    dh = np.where(valid, st.dh_m[idx], 0.0)
    vmax = np.where(valid, rs.vmax_mps[idx], 1.0)
    return ds, dh, vmax


def _start_speed(recording: Recording, params: TrainParams) -> np.ndarray:
    """Recorded speeds as simulation start speeds: the 0.1 m/s floor below it (thesis 2.4)."""
    return np.maximum(recording.speed_mps, params.v_floor_mps)


def _pairs(mu, cd):
    mu = np.atleast_1d(np.asarray(mu, float))
    cd = np.atleast_1d(np.asarray(cd, float))
    mu, cd = np.broadcast_arrays(mu, cd)
    if mu.ndim != 1:
        raise ValueError(f"mu and cd must be scalars or 1-D, got shape {mu.shape}")
    if np.any(~np.isfinite(mu) | (mu <= 0)) or np.any(~np.isfinite(cd) | (cd <= 0)):
        raise ValueError("mu and cd must be positive and finite")
    return np.ascontiguousarray(mu), np.ascontiguousarray(cd)


def _tqdm(total, desc, progress):
    return tqdm(total=total, desc=desc, disable=None if progress is None else not progress, leave=False)


def reset_end_speeds(route, recording: Recording, mu, cd, params: TrainParams | None = None,
                     segments=None, rs: RecordingSteps | None = None, progress=None) -> np.ndarray:
    """Reset mode (thesis 2.2, Fig. 4): each segment simulated from its recorded start speed and power.

    ``mu``, ``cd``: scalars or (P,) pairs.  ``segments``: indices of the segments
    to simulate (default: all non-braking ones).  Returns the simulated end speed
    (P, S) in m/s.  All pairs x segments advance in lock-step through
    :func:`trainlib.physics.simulate` (``final=True``; padded with zero-length steps).
    """
    params = params or TrainParams()
    mu, cd = _pairs(mu, cd)
    rs = rs or recording_steps(route, recording, params)
    seg = np.flatnonzero(recording.scored_segments) if segments is None else np.asarray(segments, np.int64)
    n_pairs, n_seg = mu.size, seg.size
    out = np.empty((n_pairs, n_seg))
    if n_seg == 0:
        return out
    v0_all = _start_speed(recording, params)
    counts = rs.n_steps_per_segment[seg]
    # big batches: segments of equal step count share one block (no padding waste); small
    # batches (a few pairs, e.g. refine): one block padded to the longest segment (one kernel call)
    if n_pairs * n_seg >= 20_000:
        groups = [np.flatnonzero(counts == k) for k in np.unique(counts)]
    else:
        groups = [np.arange(n_seg)]
    with _tqdm(n_pairs * n_seg, "calibration reset", progress) as bar:
        for cols in groups:
            sg = seg[cols]
            ns = sg.size
            ds, dh, vmax = _padded_segments(rs, sg)
            k_max = ds.shape[1]
            v0, p = v0_all[sg], recording.power_w[sg]
            per_chunk = max(1, _CHUNK_ELEMENTS // (ns * k_max))
            for a in range(0, n_pairs, per_chunk):
                b = min(n_pairs, a + per_chunk)
                c = b - a
                fin = simulate(
                    np.tile(v0, c), np.broadcast_to(np.tile(p, c)[:, None], (c * ns, k_max)),
                    np.tile(ds, (c, 1)), np.tile(dh, (c, 1)), np.tile(vmax, (c, 1)), params,
                    mu=np.repeat(mu[a:b], ns), cd=np.repeat(cd[a:b], ns), final=True)
                out[a:b, cols] = fin.v_mps.reshape(c, ns)
                bar.update(c * ns)
    return out


def chains(recording: Recording) -> list[tuple[int, int]]:
    """Runs of consecutive non-braking segments as (first, last) segment indices, inclusive."""
    ok = recording.scored_segments.astype(np.int8)
    d = np.diff(np.concatenate([[0], ok, [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist()))


def accumulated_speeds(route, recording: Recording, mu, cd, params: TrainParams | None = None,
                       rs: RecordingSteps | None = None, progress=None) -> np.ndarray:
    """Accumulated mode (thesis Fig. 16): simulated speed at every recording point, (P, n).

    The simulation carries its own speed along each chain of non-braking segments
    and restarts from the recorded speed after a braking segment (and at point 0),
    so at those points the returned speed equals the recorded start speed.
    All P pairs advance together through :func:`trainlib.physics.simulate`.
    """
    params = params or TrainParams()
    mu, cd = _pairs(mu, cd)
    rs = rs or recording_steps(route, recording, params)
    n_pairs = mu.size
    v_start = _start_speed(recording, params)
    out = np.tile(v_start, (n_pairs, 1))
    st = rs.steps
    runs = chains(recording)
    total = int(sum(rs.point_edge[b + 1] - rs.point_edge[a] for a, b in runs))
    with _tqdm(total, "calibration accumulated", progress) as bar:
        for a, b in runs:
            k0, k1 = int(rs.point_edge[a]), int(rs.point_edge[b + 1])
            v = np.full(n_pairs, v_start[a])
            rel = rs.point_edge[a + 1:b + 2] - k0          # step offsets of the chain's segment ends
            for lo in range(0, k1 - k0, _MAX_CHAIN_STEPS):
                hi = min(k1 - k0, lo + _MAX_CHAIN_STEPS)
                sl = slice(k0 + lo, k0 + hi)
                # power passed with one row per pair: the batch size is then explicit in every input
                power = np.broadcast_to(rs.step_power_w[sl], (n_pairs, hi - lo))
                res = simulate(v, power, st.ds_m[sl], st.dh_m[sl], rs.vmax_mps[sl], params, mu=mu, cd=cd)
                here = (rel > lo) & (rel <= hi)
                out[:, a + 1 + np.flatnonzero(here)] = res.v_mps[:, rel[here] - lo]
                v = np.ascontiguousarray(res.v_mps[:, -1])
                bar.update(hi - lo)
    return out


def rmse_mps(recorded_mps, simulated_mps, axis=-1) -> np.ndarray:
    """Eq. (18): ``sqrt(mean((v_true - v_est)^2))`` over the scored segment ends."""
    d = np.asarray(recorded_mps, float) - np.asarray(simulated_mps, float)
    return np.sqrt(np.mean(d * d, axis=axis))


def reset_rmse(route, recording, mu, cd, params=None, rs=None, progress=None) -> np.ndarray:
    """Reset-mode Eq. (18) error for each pair (P,)."""
    recording.check_usable()
    seg = np.flatnonzero(recording.scored_segments)
    v = reset_end_speeds(route, recording, mu, cd, params, segments=seg, rs=rs, progress=progress)
    return rmse_mps(recording.speed_mps[seg + 1][None, :], v)


def accumulated_rmse(route, recording, mu, cd, params=None, rs=None, progress=None) -> np.ndarray:
    """Accumulated-mode Eq. (18) error for each pair (P,), over the ends of non-braking segments."""
    recording.check_usable()
    seg = np.flatnonzero(recording.scored_segments)
    v = accumulated_speeds(route, recording, mu, cd, params, rs=rs, progress=progress)
    return rmse_mps(recording.speed_mps[seg + 1][None, :], v[:, seg + 1])


# ---------------------------------------------------------------------------
# Grid search and refinement
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Grid search over (mu, C_d): both error surfaces and the optimum (thesis 3.3)."""

    mu_grid: np.ndarray
    """Friction coefficients, the surfaces' first axis (n_mu,)."""
    cd_grid: np.ndarray
    """Drag coefficients, the surfaces' second axis (n_cd,)."""
    surface_reset_mps: np.ndarray
    """Reset-mode Eq. (18) error in m/s (n_mu, n_cd)."""
    surface_accumulated_mps: np.ndarray
    """Accumulated-mode Eq. (18) error in m/s (n_mu, n_cd)."""
    mu: float
    """Grid optimum: the mu of the lowest error of ``criterion`` (default reset mode, the thesis's)."""
    cd: float
    """Grid optimum: the C_d of the lowest error of ``criterion``."""
    rmse_reset_mps: float
    """Reset-mode error at the optimum (thesis: 0.244 m/s on its data)."""
    rmse_accumulated_mps: float
    """Accumulated-mode error at the optimum (thesis: 3.34 m/s on its data)."""
    mu_accumulated: float
    """mu of the lowest accumulated-mode error."""
    cd_accumulated: float
    """C_d of the lowest accumulated-mode error."""
    rmse_accumulated_min_mps: float
    """Lowest accumulated-mode error on the grid."""
    grid_seconds: float
    """Wall time of the whole grid, both modes (after the one-off kernel compilation)."""
    reset_seconds: float
    """Wall time of the reset-mode grid."""
    accumulated_seconds: float
    """Wall time of the accumulated-mode grid."""
    n_segments: int
    """Segments of the recording."""
    n_scored: int
    """Non-braking segments that enter the error."""
    params: TrainParams
    """Fixed parameters (mass, area, ...) used; mu and C_d come from the grid."""
    criterion: str = "reset"
    """Which error picked the optimum: "reset" (thesis) or "accumulated"."""
    source: str = "<arrays>"
    """Recording file."""
    meta: dict = field(default_factory=dict)
    """The recording's metadata (true values of a synthetic recording)."""

    @property
    def n_braking(self) -> int:
        return self.n_segments - self.n_scored

    def to_frame(self):
        """Long table: one row per grid pair with mu, cd, rmse_reset_mps, rmse_accumulated_mps."""
        import pandas as pd

        mu, cd = np.meshgrid(self.mu_grid, self.cd_grid, indexing="ij")
        return pd.DataFrame({"mu": mu.ravel(), "cd": cd.ravel(),
                             "rmse_reset_mps": self.surface_reset_mps.ravel(),
                             "rmse_accumulated_mps": self.surface_accumulated_mps.ravel()})

    def truth(self) -> tuple[float, float] | None:
        """(mu, cd) the recording was made with, if its metadata says."""
        t = self.meta.get("true_params") if isinstance(self.meta, dict) else None
        if isinstance(t, dict) and "mu" in t and "cd" in t:
            return float(t["mu"]), float(t["cd"])
        return None

    @property
    def on_grid_edge(self) -> list[str]:
        """Parameters whose optimum sits on the first or last value of its grid (the true optimum may lie
        outside the grid): e.g. ``["mu at the grid maximum 0.005"]``; empty when both are interior."""
        out = []
        for name, value, grid in (("mu", self.mu, self.mu_grid), ("cd", self.cd, self.cd_grid)):
            if grid.size < 3:
                continue
            if value == float(grid.min()):
                out.append(f"{name} at the grid minimum {value:g}")
            elif value == float(grid.max()):
                out.append(f"{name} at the grid maximum {value:g}")
        return out

    def summary(self) -> dict:
        out = {"mu": self.mu, "cd": self.cd, "rmse_reset_mps": round(self.rmse_reset_mps, 6),
               "rmse_accumulated_mps": round(self.rmse_accumulated_mps, 6),
               "grid_seconds": round(self.grid_seconds, 4),
               "mu_accumulated": self.mu_accumulated, "cd_accumulated": self.cd_accumulated,
               "rmse_accumulated_min_mps": round(self.rmse_accumulated_min_mps, 6),
               "reset_seconds": round(self.reset_seconds, 4),
               "accumulated_seconds": round(self.accumulated_seconds, 4),
               "n_pairs": int(self.mu_grid.size * self.cd_grid.size),
               "n_segments": self.n_segments, "n_scored": self.n_scored, "criterion": self.criterion,
               "recording": self.source}
        out["mass_kg"], out["area_m2"] = self.params.mass_kg, self.params.area_m2
        t = self.truth()
        if t is not None:
            out["true_mu"], out["true_cd"] = t
        out["on_grid_edge"] = self.on_grid_edge
        return out

    def to_dict(self) -> dict:
        """Summary, the train parameters and both surfaces with their axes (JSON-able)."""
        return {**self.summary(), "params": self.params.to_dict(), "mu_grid": self.mu_grid.tolist(),
                "cd_grid": self.cd_grid.tolist(), "surface_reset_mps": self.surface_reset_mps.tolist(),
                "surface_accumulated_mps": self.surface_accumulated_mps.tolist()}

    def save(self, path) -> Path:
        """Write :meth:`to_dict` as JSON (atomically: a failure keeps the old file)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=1) + "\n")


_WARM: set[int] = set()
"""Batch sizes whose kernels this process has compiled or loaded."""


def warm_up_kernels(batches=(1, 8)) -> float:
    """Compile (or load from numba's cache) the batch kernels once per process; returns the seconds.

    A batch of one runs the scalar kernel, of 8 the lane kernel (full and final each).
    :func:`grid_search` calls it before starting its clock, so ``grid_seconds`` times the
    grid, not the one-off compilation.
    """
    t0 = time.perf_counter()
    params = TrainParams()
    for b in batches:
        if b not in _WARM:
            args = (np.full(b, 10.0), np.full((b, 2), 4e5), np.full(2, 50.0), np.zeros(2), np.full(2, 25.0), params)
            simulate(*args, mu=np.full(b, 0.003), cd=np.full(b, 0.8))
            simulate(*args, mu=np.full(b, 0.003), cd=np.full(b, 0.8), final=True)
            _WARM.add(b)
    return time.perf_counter() - t0


def grid_search(route, recording: Recording, params: TrainParams | None = None, mu_grid=None, cd_grid=None,
                criterion: str = "reset", progress=None) -> CalibrationResult:
    """Grid search of mu and C_d with mass and area fixed (thesis 2.2, 3.3, Eq. 18).

    Default grids are the thesis's: mu 0.001..0.005 step 0.00025 (17), C_d
    0.1..1.5 step 0.05 (29), 493 pairs.  Every pair is scored in reset mode and
    in accumulated mode (see the module docstring); all pairs advance together
    through the batch physics.  The optimum (``mu``, ``cd``) is the lowest error of
    ``criterion``: "reset" (the thesis's Eq. 18 criterion, default) or "accumulated";
    the accumulated-mode optimum is always reported as ``mu_accumulated``, ``cd_accumulated``.

    Identifiability (measured on the default recording, 433 segments of ~417 m,
    0.2 m/s noise): reset mode pins mu to a fraction of a grid step but leaves C_d
    poorly determined (drag is ~2 kN against ~47 kN of friction), while accumulated
    mode, where a parameter error drifts the speed over whole chains, pins both.
    """
    if criterion not in ("reset", "accumulated"):
        raise ValueError(f"criterion must be 'reset' or 'accumulated', got {criterion!r}")
    params = params or TrainParams()
    mu_grid = thesis_mu_grid() if mu_grid is None else np.asarray(mu_grid, float)
    cd_grid = thesis_cd_grid() if cd_grid is None else np.asarray(cd_grid, float)
    if mu_grid.ndim != 1 or cd_grid.ndim != 1 or mu_grid.size < 1 or cd_grid.size < 1:
        raise ValueError("mu_grid and cd_grid must be non-empty 1-D arrays")
    recording.check_route(route)
    recording.check_usable()
    warm_up_kernels()
    t0 = time.perf_counter()
    rs = recording_steps(route, recording, params)
    mu, cd = np.meshgrid(mu_grid, cd_grid, indexing="ij")
    shape = mu.shape
    surf_reset = reset_rmse(route, recording, mu.ravel(), cd.ravel(), params, rs=rs,
                            progress=progress).reshape(shape)
    t1 = time.perf_counter()
    surf_acc = accumulated_rmse(route, recording, mu.ravel(), cd.ravel(), params, rs=rs,
                                progress=progress).reshape(shape)
    t2 = time.perf_counter()
    ia, ja = np.unravel_index(int(np.argmin(surf_acc)), shape)
    i, j = np.unravel_index(int(np.argmin(surf_reset if criterion == "reset" else surf_acc)), shape)
    return CalibrationResult(
        mu_grid=mu_grid, cd_grid=cd_grid, surface_reset_mps=surf_reset, surface_accumulated_mps=surf_acc,
        mu=float(mu_grid[i]), cd=float(cd_grid[j]), rmse_reset_mps=float(surf_reset[i, j]),
        rmse_accumulated_mps=float(surf_acc[i, j]), mu_accumulated=float(mu_grid[ia]),
        cd_accumulated=float(cd_grid[ja]), rmse_accumulated_min_mps=float(surf_acc[ia, ja]),
        grid_seconds=t2 - t0, reset_seconds=t1 - t0, accumulated_seconds=t2 - t1,
        n_segments=recording.n_segments, n_scored=int(recording.scored_segments.sum()), params=params,
        criterion=criterion, source=recording.source, meta=dict(recording.meta))


def standard_errors(route, recording: Recording, mu: float, cd: float, params: TrainParams | None = None,
                    mode: str = "reset", h_mu: float = 1e-6, h_cd: float = 1e-3) -> dict:
    """Gauss-Newton standard errors of (mu, C_d) at a pair: ``cov = s^2 (J^T J)^-1``.

    ``J`` is the central finite-difference Jacobian of the simulated scored end speeds
    with respect to (mu, C_d) and ``s`` the RMSE there (iid residuals assumed; in
    accumulated mode they are only nearly so).  Returns se_mu, se_cd, their
    correlation and se_cd_given_mu (C_d's standard error with mu known).
    """
    params = params or TrainParams()
    if mode not in ("reset", "accumulated"):
        raise ValueError(f"mode must be 'reset' or 'accumulated', got {mode!r}")
    recording.check_usable()
    rs = recording_steps(route, recording, params)
    seg = np.flatnonzero(recording.scored_segments)
    m = np.array([mu, mu + h_mu, mu - h_mu, mu, mu])
    c = np.array([cd, cd, cd, cd + h_cd, cd - h_cd])
    if mode == "reset":
        v = reset_end_speeds(route, recording, m, c, params, segments=seg, rs=rs, progress=False)
    else:
        v = accumulated_speeds(route, recording, m, c, params, rs=rs, progress=False)[:, seg + 1]
    jac = np.stack([(v[1] - v[2]) / (2 * h_mu), (v[3] - v[4]) / (2 * h_cd)], axis=1)
    resid = recording.speed_mps[seg + 1] - v[0]
    s2 = float(np.mean(resid * resid))
    cov = s2 * np.linalg.inv(jac.T @ jac)
    se = np.sqrt(np.diag(cov))
    rho = float(cov[0, 1] / (se[0] * se[1]))
    return {"mode": mode, "mu": float(mu), "cd": float(cd), "rmse_mps": math.sqrt(s2), "se_mu": float(se[0]),
            "se_cd": float(se[1]), "corr": rho, "se_cd_given_mu": float(se[1] * math.sqrt(max(0.0, 1 - rho * rho)))}


@dataclass(frozen=True)
class RefineResult:
    """Continuous minimum of one mode's Eq. (18) error near a grid optimum."""

    mu: float
    """Refined friction coefficient."""
    cd: float
    """Refined drag coefficient."""
    rmse_mps: float
    """Error at the refined pair."""
    mode: str
    """"reset" or "accumulated"."""
    start_mu: float
    """Starting mu (the grid optimum)."""
    start_cd: float
    """Starting C_d."""
    start_rmse_mps: float
    """Error at the start."""
    nfev: int
    """Error evaluations used."""
    success: bool
    """The minimiser's convergence flag."""
    message: str
    """The minimiser's message."""

    def summary(self) -> dict:
        return dataclasses.asdict(self)


def refine(route, recording: Recording, start=None, params: TrainParams | None = None, mode: str = "reset",
           method: str = "Nelder-Mead", mu_step: float = 0.00025, cd_step: float = 0.05,
           xatol: float = 1e-3, fatol: float = 1e-9, maxiter: int = 400) -> RefineResult:
    """Continuous minimisation of the Eq. (18) error from a grid optimum (``scipy.optimize.minimize``).

    ``start``: a :class:`CalibrationResult` (its optimum for ``mode``) or a
    ``(mu, cd)`` pair.  The variables are scaled by the grid steps so one unit is
    one grid step; ``xatol`` is in those units.
    """
    from scipy.optimize import minimize

    params = params or TrainParams()
    if mode not in ("reset", "accumulated"):
        raise ValueError(f"mode must be 'reset' or 'accumulated', got {mode!r}")
    recording.check_route(route)
    recording.check_usable()
    if start is None:
        start = grid_search(route, recording, params)
    if isinstance(start, CalibrationResult):
        mu0, cd0 = (start.mu, start.cd) if mode == "reset" else (start.mu_accumulated, start.cd_accumulated)
    else:
        mu0, cd0 = (float(s) for s in start)
    rs = recording_steps(route, recording, params)
    fun = reset_rmse if mode == "reset" else accumulated_rmse

    def f(z):
        mu, cd = z[0] * mu_step, z[1] * cd_step
        if mu <= 0 or cd <= 0:
            return np.inf
        return float(fun(route, recording, mu, cd, params, rs=rs, progress=False)[0])

    z0 = np.array([mu0 / mu_step, cd0 / cd_step])
    f0 = f(z0)
    res = minimize(f, z0, method=method, options={"xatol": xatol, "fatol": fatol, "maxiter": maxiter,
                                                  "initial_simplex": [z0, z0 + [0.5, 0], z0 + [0, 0.5]]}
                   if method == "Nelder-Mead" else {"maxiter": maxiter})
    z = res.x if res.fun <= f0 else z0
    return RefineResult(mu=float(z[0] * mu_step), cd=float(z[1] * cd_step), rmse_mps=float(min(res.fun, f0)),
                        mode=mode, start_mu=mu0, start_cd=cd0, start_rmse_mps=f0, nfev=int(res.nfev),
                        success=bool(res.success), message=str(res.message))
