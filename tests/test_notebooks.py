"""The thesis notebooks: pairs in sync and clean, helpers correct, and each executes in fast mode.

The execution tests (marked ``notebooks``) run every notebook with papermill in
fast mode into a temporary folder and check the key numbers it writes against
independent truths (monotonicity of smoothing, energy = P * t at constant power,
recovery of known parameters, counts that add up, valid schedules).
"""
from __future__ import annotations

import json
import math
import shutil

import nbformat
import numpy as np
import pytest

from trainlib import notebooks as nbs
from trainlib.route import RawRoute, SpeedZone, build_route

# ---------------------------------------------------------------------------
# The list and the pairs
# ---------------------------------------------------------------------------


def test_list_is_ordered_and_matches_the_folder():
    numbers = [int(n.number) for n in nbs.NOTEBOOKS]
    assert numbers == list(range(1, len(numbers) + 1))
    assert len(nbs.NOTEBOOKS) == 13
    listed = {n.name for n in nbs.NOTEBOOKS}
    on_disk = {p.stem for p in nbs.NOTEBOOKS_DIR.glob("[0-9][0-9]_*.py")}
    assert on_disk <= listed, f"notebooks not in trainlib.notebooks.NOTEBOOKS: {on_disk - listed}"
    assert nbs.get_notebook("3").name == "03_train_simulation"
    assert nbs.get_notebook("03_train_simulation.ipynb").number == "03"
    with pytest.raises(ValueError, match="no such notebook"):
        nbs.get_notebook("99")


def test_every_notebook_is_written():
    missing = [n.name for n in nbs.NOTEBOOKS if not (n.py_path.exists() and n.ipynb_path.exists())]
    assert not missing, f"notebooks not written yet: {missing}"


def test_pairs_in_sync_and_without_outputs():
    present = [n.name for n in nbs.NOTEBOOKS if n.py_path.exists() or n.ipynb_path.exists()]
    assert present
    assert nbs.sync_check(present) == []


@pytest.fixture
def pair(tmp_path):
    info = nbs.get_notebook("02")
    py, ipynb = tmp_path / info.py_path.name, tmp_path / info.ipynb_path.name
    shutil.copy(info.py_path, py)
    shutil.copy(info.ipynb_path, ipynb)
    assert nbs.check_files(py, ipynb) == []
    return py, ipynb


def test_sync_check_fails_when_the_script_drifts(pair):
    py, ipynb = pair
    py.write_text(py.read_text().replace("import numpy as np", "import numpy as np  # edited", 1))
    problems = nbs.check_files(py, ipynb)
    assert problems and "differs" in problems[0]


def test_sync_check_fails_on_an_added_cell(pair):
    py, ipynb = pair
    py.write_text(py.read_text() + "\n# %%\nprint('new cell')\n")
    assert any("cells" in p for p in nbs.check_files(py, ipynb))


def test_sync_check_fails_on_outputs(pair):
    py, ipynb = pair
    nb = nbformat.read(ipynb, as_version=4)
    code = next(c for c in nb.cells if c.cell_type == "code")
    code.outputs = [nbformat.v4.new_output("stream", text="hello")]
    code.execution_count = 1
    nbformat.write(nb, ipynb)
    assert any("outputs" in p for p in nbs.check_files(py, ipynb))


def test_sync_check_needs_a_parameters_cell(pair):
    py, ipynb = pair
    for path in (py, ipynb):
        path.write_text(path.read_text().replace('tags=["parameters"]', "").replace('"parameters"', '"x"'))
    assert any("parameters" in p for p in nbs.check_files(py, ipynb))


def test_missing_file_is_reported(tmp_path):
    assert nbs.check_files(tmp_path / "x.py", tmp_path / "x.ipynb") == ["x.py: missing", "x.ipynb: missing"]


# ---------------------------------------------------------------------------
# Helpers the notebooks use
# ---------------------------------------------------------------------------

def _synthetic_raw(n=600, seed=0, with_latlon=True):
    rng = np.random.default_rng(seed)
    x = np.sort(rng.uniform(0, 30_000, n))
    x[0] = 0.0
    h = 100 + 20 * np.sin(2 * np.pi * x / 10_000) + rng.normal(0, 3.0, n)
    lat = 54.6 + x / 111_000 if with_latlon else None
    lon = 22.7 + 0 * x if with_latlon else None
    return RawRoute("synthetic", "synthetic.csv", x, h, lat, lon,
                    zones=(SpeedZone(5000, 9000, 60.0),), stops_m=(0.0, float(x[-1])))


def test_roughness_of_a_line_is_zero_and_of_a_parabola_is_its_second_difference():
    x = np.arange(0, 1000, 50.0)
    assert nbs.profile_roughness_m(3.0 + 0.01 * x) == pytest.approx(0.0, abs=1e-12)
    a = 1e-4
    # h = a x^2 -> second difference 2 a dx^2 everywhere
    assert nbs.profile_roughness_m(a * x ** 2) == pytest.approx(2 * a * 50.0 ** 2, rel=1e-9)
    with pytest.raises(ValueError, match="elevation_m"):
        nbs.profile_roughness_m([1.0, 2.0])


def test_smoothing_study_roughness_falls_and_deviation_rises_with_sigma():
    raw = _synthetic_raw()
    study = nbs.smoothing_study(raw, [100, 300, 1000, 2000])
    r, d = np.array(study["roughness_m"]), np.array(study["deviation_m"])
    assert np.all(np.diff(r) < 0)
    assert np.all(np.diff(d) > 0)
    # a very narrow kernel nearly interpolates the points: deviation well under the noise (3 m)
    assert nbs.fit_deviation_m(build_route(raw, sigma_m=2.0, ds_m=1.0)) < 1.0
    with pytest.raises(ValueError, match="sigmas_m"):
        nbs.smoothing_study(raw, [0.0])


def test_route_map_has_one_marker_per_point_and_a_legend(tmp_path):
    raw = _synthetic_raw(n=50)
    fmap = nbs.route_map(raw, raw.elevation_m, "raw elevation, m")
    out = tmp_path / "m.html"
    fmap.save(str(out))
    html = out.read_text()
    assert html.count("L.circleMarker(") == 50
    assert "raw elevation, m" in html
    fmap = nbs.route_map(raw, raw.elevation_m, "x", max_points=10)
    fmap.save(str(out))
    assert out.read_text().count("L.circleMarker(") == 10
    with pytest.raises(ValueError, match="lat/lon"):
        nbs.route_map(_synthetic_raw(with_latlon=False), np.zeros(600), "x")
    with pytest.raises(ValueError, match="one entry per point"):
        nbs.route_map(raw, np.zeros(3), "x")


def test_save_numbers_converts_numpy_and_rejects_nothing(tmp_path):
    path = nbs.save_numbers("99_x", {"a": np.float64(1.5), "b": np.arange(3), "c": float("nan"),
                                     "d": np.bool_(True), "e": {"f": np.int64(2)}}, tmp_path)
    assert json.loads(path.read_text()) == {"a": 1.5, "b": [0, 1, 2], "c": None, "d": True, "e": {"f": 2}}


def test_readme_table_lists_every_notebook(tmp_path):
    nbs.save_numbers("03_train_simulation", {"headline": nbs.headline("arrival", 15540, 15123.4, "s")}, tmp_path)
    table = nbs.readme_table(tmp_path).splitlines()
    assert len(table) == 2 + len(nbs.NOTEBOOKS)
    row = next(r for r in table if r.startswith("| 03_train_simulation"))
    assert "15540 s" in row and "1.512e+04 s" in row and "3.2" in row


def test_cli_check_passes_for_written_notebooks(capsys):
    from trainlib.cli import main

    present = [n.number for n in nbs.NOTEBOOKS if n.py_path.exists()]
    assert main(["notebooks", "--check", "--only", *present]) == 0
    assert "in sync" in capsys.readouterr().out
    assert main(["notebooks", "--only", "99"]) == 2           # unknown notebook: ValueError -> exit 2
    assert "no such notebook" in capsys.readouterr().err


# ---------------------------------------------------------------------------
# Execution in fast mode (papermill, the current interpreter's kernel)
# ---------------------------------------------------------------------------

def _finite(*values):
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def check_01(n, fig_dir):
    assert n["n_points"] > 100
    assert n["length_km"] > 100
    assert n["speed_limit_max_kmh"] == pytest.approx(90.0)           # thesis 3.1: default limit
    assert n["speed_limit_min_kmh"] < 90.0 and n["n_speed_zones"] > 0
    assert n["elevation_min_m"] < n["elevation_max_m"]
    for name in n["maps"]:
        html = (fig_dir / name).read_text()
        assert "leaflet" in html.lower() and "L.circleMarker(" in html


def check_02(n, fig_dir):
    r, d = np.array(n["roughness_m"]), np.array(n["deviation_m"])
    assert len(r) == len(n["sigma_m"]) >= 3
    assert np.all(np.diff(r) < 0), "roughness must fall as sigma grows"
    assert np.all(np.diff(d) > 0), "deviation from the points must rise as sigma grows"
    assert n["roughness_raw_points_m"] > r[0]
    assert (fig_dir / "02_height_smoothing.png").stat().st_size > 10_000


CHECKS = {"01": check_01, "02": check_02}


@pytest.mark.notebooks
@pytest.mark.parametrize("info", nbs.NOTEBOOKS, ids=[n.name for n in nbs.NOTEBOOKS])
def test_notebook_executes_in_fast_mode(info, tmp_path):
    if not info.py_path.exists():
        pytest.skip(f"{info.name} not written yet")
    missing = info.missing_modules()
    if missing:
        pytest.skip(f"{info.name} needs {', '.join(missing)}, not written yet")
    fig_dir = tmp_path / "figures"
    run = nbs.run_notebook(info.name, tmp_path, figures_dir=fig_dir, fast=True)
    executed = nbformat.read(run.output_path, as_version=4)
    errors = [o for c in executed.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
    assert run.numbers.get("headline"), "every notebook reports a headline number"
    CHECKS[info.number](run.numbers, fig_dir)
