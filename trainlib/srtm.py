"""Elevations from local SRTM ``.hgt`` tiles (fills raw heights where a route file has none, thesis 2.1).

The thesis infers the height of every coordinate from a digital elevation model
(through the Google Elevation API).  Offline, the same job is done here from
SRTM tiles kept on disk:

* a tile ``N54E023.hgt`` covers latitudes 54..55 deg N and longitudes 23..24 deg E
  (``S``/``W`` for the southern/western hemispheres, named by the south-west corner);
* it is a square grid of big-endian int16 heights in metres, 1201 x 1201 (3 arc
  seconds) or 3601 x 3601 (1 arc second); row 0 is the north edge, column 0 the
  west edge, and neighbouring tiles share their edge rows/columns;
* the void value -32768 marks missing data: it is never used silently, a query
  that needs a void node raises ``ValueError`` naming the tile and the position.

Heights between grid nodes are interpolated bilinearly.  Tiles are opened with
``np.memmap`` and cached per path, so repeated queries read only the pages they touch.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

VOID = -32768
"""SRTM void (no data) value."""
TILE_SIZES = {1201: 3.0, 3601: 1.0}
"""Allowed tile sizes (samples per side) and their resolution in arc seconds."""
_SNAP = 1e-6
"""Fractional grid positions this close to a node (in cells, ~0.1 mm) are taken as the node."""


def tile_name(lat_floor: int, lon_floor: int) -> str:
    """File name of the tile whose south-west corner is (lat_floor, lon_floor), e.g. ``N54E023.hgt``."""
    ns = "N" if lat_floor >= 0 else "S"
    ew = "E" if lon_floor >= 0 else "W"
    return f"{ns}{abs(int(lat_floor)):02d}{ew}{abs(int(lon_floor)):03d}.hgt"


def tile_path(lat_floor: int, lon_floor: int, tile_dir) -> Path:
    """Path of the tile in ``tile_dir`` (upper-case name, or its lower-case spelling if only that exists)."""
    d = Path(tile_dir)
    name = tile_name(lat_floor, lon_floor)
    p = d / name
    if not p.exists() and (d / name.lower()).exists():
        return d / name.lower()
    return p


@lru_cache(maxsize=64)
def _open_tile(path_str: str, mtime_ns: int, size_bytes: int) -> np.ndarray:
    """Memory-map a tile; cached by (path, mtime, size) so a rewritten file is re-read."""
    for n in TILE_SIZES:
        if size_bytes == 2 * n * n:
            return np.memmap(path_str, dtype=">i2", mode="r", shape=(n, n))
    sizes = ", ".join(f"{n}x{n} ({2 * n * n} bytes)" for n in TILE_SIZES)
    raise ValueError(f"{path_str}: SRTM tile has {size_bytes} bytes; expected {sizes} of big-endian int16")


def read_tile(path) -> np.ndarray:
    """The (n, n) big-endian int16 height grid of one ``.hgt`` file (memory-mapped, cached); row 0 = north."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: SRTM tile not found")
    st = p.stat()
    try:
        return _open_tile(str(p.resolve()), st.st_mtime_ns, st.st_size)
    except OSError as exc:          # unreadable tile: one line naming it
        raise ValueError(f"{p}: cannot read the SRTM tile ({exc.strerror or type(exc).__name__})") from None


def elevation_at(lat_deg, lon_deg, tile_dir) -> np.ndarray:
    """Bilinearly interpolated SRTM height in metres at each (lat, lon), from tiles in ``tile_dir``.

    Vectorised over any array shape; the points may span several tiles.  Raises
    ``ValueError`` for non-finite or out-of-range coordinates, a missing tile (named),
    a tile of the wrong size, or a void (-32768) node that the interpolation needs.
    """
    lat = np.asarray(lat_deg, dtype=float)
    lon = np.asarray(lon_deg, dtype=float)
    lat, lon = np.broadcast_arrays(lat, lon)
    shape = lat.shape
    lat, lon = lat.ravel(), lon.ravel()
    bad = np.flatnonzero(~(np.isfinite(lat) & np.isfinite(lon)
                           & (np.abs(lat) <= 90.0) & (np.abs(lon) <= 180.0)))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"point {i}: ({lat[i]}, {lon[i]}) is not a valid latitude/longitude")
    tile_dir = Path(tile_dir)
    if not tile_dir.is_dir():
        raise ValueError(f"{tile_dir}: SRTM tile directory not found")

    # a point on the northern/eastern edge of the data (lat 90, lon 180) belongs to the tile below/left
    lat_f = np.minimum(np.floor(lat), 89.0).astype(np.int64)
    lon_f = np.minimum(np.floor(lon), 179.0).astype(np.int64)
    # a point on a tile edge (integer lat or lon) is also the north/east edge of the tile to the
    # south/west: use that one when the first choice is not on disk
    exists: dict[tuple[int, int], bool] = {}

    def have(la: int, lo: int) -> bool:
        if (la, lo) not in exists:
            exists[(la, lo)] = tile_path(la, lo, tile_dir).is_file()
        return exists[(la, lo)]

    on_s = (lat == lat_f) & (lat_f > -90)
    on_w = (lon == lon_f) & (lon_f > -180)
    for i in np.flatnonzero(on_s | on_w):
        la, lo = int(lat_f[i]), int(lon_f[i])
        if have(la, lo):
            continue
        for dla, dlo in ((1, 0), (0, 1), (1, 1)):
            if (dla and not on_s[i]) or (dlo and not on_w[i]):
                continue
            if have(la - dla, lo - dlo):
                lat_f[i], lon_f[i] = la - dla, lo - dlo
                break
    out = np.empty(lat.size)
    keys = lat_f * 1000 + lon_f
    for key in np.unique(keys):
        sel = np.flatnonzero(keys == key)
        la0, lo0 = int(lat_f[sel[0]]), int(lon_f[sel[0]])
        path = tile_path(la0, lo0, tile_dir)
        if not path.is_file():
            i = int(sel[0])
            raise ValueError(f"{path}: SRTM tile {tile_name(la0, lo0)} not found in {tile_dir} "
                             f"(needed for point {i} at lat {lat[i]}, lon {lon[i]})")
        grid = read_tile(path)
        n = grid.shape[0]
        # fractional row (from the north edge) and column (from the west edge)
        r = (la0 + 1.0 - lat[sel]) * (n - 1)
        c = (lon[sel] - lo0) * (n - 1)
        # snap round-off (a node given as lat/lon comes back as 600.9999999997) onto the node,
        # so a neighbouring void does not get a ~1e-13 weight
        r = np.where(np.abs(r - np.round(r)) < _SNAP, np.round(r), r)
        c = np.where(np.abs(c - np.round(c)) < _SNAP, np.round(c), c)
        r0 = np.clip(np.floor(r).astype(np.int64), 0, n - 2)
        c0 = np.clip(np.floor(c).astype(np.int64), 0, n - 2)
        fr, fc = r - r0, c - c0
        corners = (grid[r0, c0], grid[r0, c0 + 1], grid[r0 + 1, c0], grid[r0 + 1, c0 + 1])
        weights = ((1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc)
        for h, w in zip(corners, weights):
            void = (h == VOID) & (w > 0)
            if void.any():
                j = int(np.flatnonzero(void)[0])
                i = int(sel[j])
                raise ValueError(f"{path}: void (-32768) SRTM data near lat {lat[i]}, lon {lon[i]} "
                                 f"(point {i}, tile row {int(r0[j])}..{int(r0[j]) + 1}, "
                                 f"column {int(c0[j])}..{int(c0[j]) + 1}); fill the void or use another DEM")
        out[sel] = sum(w * h.astype(float) for h, w in zip(corners, weights))
    return out.reshape(shape)


def write_tile(path, heights) -> Path:
    """Write an (n, n) height grid (n = 1201 or 3601, row 0 = north) as a big-endian int16 ``.hgt`` file."""
    h = np.asarray(heights)
    if h.ndim != 2 or h.shape[0] != h.shape[1] or h.shape[0] not in TILE_SIZES:
        raise ValueError(f"{path}: an SRTM tile must be 1201x1201 or 3601x3601, got {h.shape}")
    if np.any(h != np.round(h)) or h.min() < -32768 or h.max() > 32767:
        raise ValueError(f"{path}: SRTM heights must be integers in the int16 range")
    p = Path(path)
    h.astype(">i2").tofile(p)
    return p
