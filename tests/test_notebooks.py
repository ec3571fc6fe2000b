"""The thesis notebooks: pairs in sync and clean, helpers correct, and each executes in fast mode.

The execution tests (marked ``notebooks``) run every notebook with papermill in
fast mode into a temporary folder and check the key numbers it writes against
independent truths (monotonicity of smoothing, energy = P * t at constant power,
recovery of known parameters, counts that add up, valid schedules).
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import sys
import time
from pathlib import Path

import nbformat
import numpy as np
import pytest

from trainlib import notebooks as nbs
from tools import notebooks as runner
import trainlib.plots.route
import trainlib.route
from trainlib.route import RawRoute, SpeedZone, build_route

# ---------------------------------------------------------------------------
# The list and the pairs
# ---------------------------------------------------------------------------


def test_list_is_ordered_and_matches_the_folder():
    numbers = [int(n.number) for n in runner.NOTEBOOKS]
    assert numbers == list(range(1, len(numbers) + 1))
    assert len(runner.NOTEBOOKS) == 16
    listed = {n.name for n in runner.NOTEBOOKS}
    on_disk = {p.stem for p in nbs.NOTEBOOKS_DIR.glob("[0-9][0-9]_*.py")}
    assert on_disk <= listed, f"notebooks not in trainlib.notebooks.NOTEBOOKS: {on_disk - listed}"
    assert runner.get_notebook("3").name == "03_train_simulation"
    assert runner.get_notebook("03_train_simulation.ipynb").number == "03"
    with pytest.raises(ValueError, match="no such notebook"):
        runner.get_notebook("99")


def test_every_notebook_is_written():
    missing = [n.name for n in runner.NOTEBOOKS if not (n.py_path.exists() and n.ipynb_path.exists())]
    assert not missing, f"notebooks not written yet: {missing}"


def test_pairs_in_sync_and_without_outputs():
    present = [n.name for n in runner.NOTEBOOKS if n.py_path.exists() or n.ipynb_path.exists()]
    assert present
    assert runner.sync_check(present) == []


@pytest.fixture
def pair(tmp_path):
    info = runner.get_notebook("02")
    py, ipynb = tmp_path / info.py_path.name, tmp_path / info.ipynb_path.name
    shutil.copy(info.py_path, py)
    shutil.copy(info.ipynb_path, ipynb)
    assert runner.check_files(py, ipynb) == []
    return py, ipynb


def test_sync_check_fails_when_the_script_drifts(pair):
    py, ipynb = pair
    py.write_text(py.read_text().replace("import numpy as np", "import numpy as np  # edited", 1))
    problems = runner.check_files(py, ipynb)
    assert problems and "differs" in problems[0]


def test_sync_check_fails_on_an_added_cell(pair):
    py, ipynb = pair
    py.write_text(py.read_text() + "\n# %%\nprint('new cell')\n")
    assert any("cells" in p for p in runner.check_files(py, ipynb))


def test_sync_check_fails_on_outputs(pair):
    py, ipynb = pair
    nb = nbformat.read(ipynb, as_version=4)
    code = next(c for c in nb.cells if c.cell_type == "code")
    code.outputs = [nbformat.v4.new_output("stream", text="hello")]
    code.execution_count = 1
    nbformat.write(nb, ipynb)
    assert any("outputs" in p for p in runner.check_files(py, ipynb))


def test_sync_check_needs_a_parameters_cell(pair):
    py, ipynb = pair
    for path in (py, ipynb):
        path.write_text(path.read_text().replace('tags=["parameters"]', "").replace('"parameters"', '"x"'))
    assert any("parameters" in p for p in runner.check_files(py, ipynb))


def test_missing_file_is_reported(tmp_path):
    assert runner.check_files(tmp_path / "x.py", tmp_path / "x.ipynb") == ["x.py: missing", "x.ipynb: missing"]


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
    assert trainlib.route.profile_roughness_m(3.0 + 0.01 * x) == pytest.approx(0.0, abs=1e-12)
    a = 1e-4
    # h = a x^2 -> second difference 2 a dx^2 everywhere
    assert trainlib.route.profile_roughness_m(a * x ** 2) == pytest.approx(2 * a * 50.0 ** 2, rel=1e-9)
    with pytest.raises(ValueError, match="elevation_m"):
        trainlib.route.profile_roughness_m([1.0, 2.0])


def test_smoothing_study_roughness_falls_and_deviation_rises_with_sigma():
    raw = _synthetic_raw()
    study = trainlib.route.smoothing_study(raw, [100, 300, 1000, 2000])
    r, d = np.array(study["roughness_m"]), np.array(study["deviation_m"])
    assert np.all(np.diff(r) < 0)
    assert np.all(np.diff(d) > 0)
    # the narrowest kernel stays under the points' noise (3 m); narrower ones reproduce the noise as
    # slopes the route's gradient check (issue 11) rejects
    assert d[0] < 3.0
    with pytest.raises(ValueError, match="sigmas_m"):
        trainlib.route.smoothing_study(raw, [0.0])


def _external_resources(html: str) -> list[str]:
    """URLs of scripts and style sheets an HTML page would fetch (src=/href= of script and link tags)."""
    return re.findall(r"<(?:script|link)\b[^>]*\b(?:src|href)\s*=\s*[\"']?([^\"' >]+)", html, flags=re.I)


def test_route_map_has_one_marker_per_point_a_marker_per_station_and_a_legend(tmp_path):
    raw = _synthetic_raw(n=50)
    fmap = trainlib.plots.route.route_map(raw, raw.elevation_m, "raw elevation, m")
    out = tmp_path / "m.html"
    fmap.save(str(out))
    html = out.read_text()
    assert html.count("L.circleMarker(") == 50 + len(raw.stops_m)
    assert "raw elevation, m" in html and "trainlib-legend" in html
    fmap = trainlib.plots.route.route_map(raw, raw.elevation_m, "x", max_points=10)
    fmap.save(str(out))
    assert out.read_text().count("L.circleMarker(") == 10 + len(raw.stops_m)
    with pytest.raises(ValueError, match="lat/lon"):
        trainlib.plots.route.route_map(_synthetic_raw(with_latlon=False), np.zeros(600), "x")
    with pytest.raises(ValueError, match="one entry per point"):
        trainlib.plots.route.route_map(raw, np.zeros(3), "x")


def test_route_map_html_loads_nothing_from_the_internet_and_is_reproducible(tmp_path):
    import folium

    raw = _synthetic_raw(n=40)
    a, b = tmp_path / "a.html", tmp_path / "b.html"
    trainlib.plots.route.route_map(raw, raw.elevation_m, "h").save(str(a))
    trainlib.plots.route.route_map(raw, raw.elevation_m, "h").save(str(b))
    html = a.read_text()
    # the independent truth: a plain folium map fetches Leaflet and friends from CDNs
    plain = folium.Map(location=[54.6, 22.7]).get_root().render()
    assert any(u.startswith("http") for u in _external_resources(plain))
    assert _external_resources(html) == []
    assert "Leaflet 1.9.4" in html and "L.map(" in html            # the library is inline
    assert a.read_text() == b.read_text(), "element ids must not change from run to run"
    shown = trainlib.plots.route.route_map(raw, raw.elevation_m, "h")._repr_html_()
    assert "srcdoc=" in shown and "Trust Notebook" not in shown
    assert (trainlib.plots.route.LEAFLET_DIR / "LICENSE").read_text().startswith("BSD 2-Clause License")


def test_static_route_map_draws_every_point_and_names_the_stations():
    import matplotlib

    matplotlib.use("Agg")
    raw = _synthetic_raw(n=60)
    route = build_route(raw, sigma_m=1000.0)
    fig = trainlib.plots.route.plot_route_map(route)
    ax = fig.axes[0]
    offsets = ax.collections[0].get_offsets()
    assert len(offsets) == 60
    assert np.allclose(np.asarray(offsets)[:, 1], raw.lat_deg)
    assert [t.get_text() for t in ax.texts] == ["stop 1", "stop 2"]
    assert ax.get_aspect() == pytest.approx(1 / np.cos(np.deg2rad(raw.lat_deg.mean())))
    matplotlib.pyplot.close(fig)
    with pytest.raises(ValueError, match="lat/lon"):
        trainlib.plots.route.plot_route_map(_synthetic_raw(with_latlon=False))


def test_smoothing_figures_draw_the_study():
    import matplotlib

    matplotlib.use("Agg")
    raw = _synthetic_raw()
    study = trainlib.route.smoothing_study(raw, [100, 300, 1000])
    fig = trainlib.plots.route.plot_smoothing(raw, study["routes"], highlight_sigma_m=300)
    ax = fig.axes[0]
    assert len(ax.collections[0].get_offsets()) == raw.distance_m.size          # every raw point
    assert [ln.get_label() for ln in ax.lines] == ["sigma = 100 m", "sigma = 300 m", "sigma = 1000 m"]
    for ln, r in zip(ax.lines, study["routes"]):
        np.testing.assert_allclose(ln.get_xydata(), np.column_stack([r.x_m / 1000, r.elevation_m]))
    assert [ln.get_linewidth() for ln in ax.lines] == [1.0, 2.2, 1.0]             # the chosen sigma stands out
    matplotlib.pyplot.close(fig)
    fig = trainlib.plots.route.plot_smoothing_tradeoff(study, chosen_sigma_m=300)
    ax, ax2 = fig.axes
    np.testing.assert_allclose(ax.lines[0].get_xydata(), np.column_stack([study["sigma_m"], study["roughness_m"]]))
    np.testing.assert_allclose(ax2.lines[0].get_xydata(), np.column_stack([study["sigma_m"], study["deviation_m"]]))
    assert ax.lines[1].get_xdata()[0] == 300
    matplotlib.pyplot.close(fig)


# ---------------------------------------------------------------------------
# Sliders, output folders, timeouts, output stripping
# ---------------------------------------------------------------------------

def test_slider_figure_redraws_for_each_value_and_reports_errors():
    import ipywidgets as widgets
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.close("all")
    seen = []

    def draw(v):
        seen.append(v)
        if v < 0:
            raise ValueError("negative")
        f, ax = plt.subplots(figsize=(2, 2))
        ax.plot([0, 1], [0, v])
        return f

    slider = widgets.IntSlider(value=1, min=-1, max=3)
    sf = nbs.slider_figure(draw, slider)
    assert seen == [1] and sf.png.startswith(b"\x89PNG")      # the default figure, drawn at once
    first = sf.png
    slider.value = 3
    assert seen == [1, 3] and sf.value == 3 and sf.png != first
    slider.value = -1
    assert sf.value == 3 and "negative" in sf.error            # the last good figure stays
    assert plt.get_fignums() == []                             # every figure closed after drawing


def test_figures_default_to_an_ignored_folder_never_the_tracked_one():
    assert nbs.figures_path(None) == nbs.DEFAULT_OUT_DIR != nbs.FIGURES_DIR
    assert nbs.DEFAULT_OUT_DIR.is_relative_to(nbs.EXECUTED_DIR)
    import subprocess

    probe = nbs.DEFAULT_OUT_DIR / "probe.json"
    rel = probe.relative_to(nbs.REPO_DIR)
    ignored = subprocess.run(["git", "check-ignore", "-q", str(rel)], cwd=nbs.REPO_DIR)
    assert ignored.returncode == 0, f"{rel} must be ignored by git"


def _notebook(tmp_path, *sources):
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell(s) for s in sources]
    nb.metadata["kernelspec"] = {"name": "python3", "language": "python", "display_name": "Python 3"}
    path = tmp_path / "t.ipynb"
    nbformat.write(nb, path)
    return path


@pytest.mark.notebooks
def test_a_cell_over_the_timeout_fails_naming_notebook_and_cell(tmp_path):
    path = _notebook(tmp_path, "x = 1", "import time\ntime.sleep(60)", "y = 2")
    t0 = time.perf_counter()
    with pytest.raises(runner.NotebookTimeout, match=r"notebook demo: cell 1 \('import time'\) ran longer than "
                                                  r"the per-cell timeout of 2 s"):
        runner.execute(path, tmp_path / "out.ipynb", {}, name="demo", cell_timeout_s=2)
    assert time.perf_counter() - t0 < 45


@pytest.mark.notebooks
def test_a_kernel_that_never_answers_fails_with_the_start_timeout(tmp_path, monkeypatch):
    import sys

    kdir = tmp_path / "jp" / "kernels" / "sleepy"
    kdir.mkdir(parents=True)
    (kdir / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-c", "import time; time.sleep(120)", "{connection_file}"],
        "display_name": "sleepy", "language": "python"}))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jp"))
    path = _notebook(tmp_path, "x = 1")
    t0 = time.perf_counter()
    with pytest.raises(runner.NotebookTimeout, match=r"notebook demo: the kernel 'sleepy' did not start within 3 s"):
        runner.execute(path, tmp_path / "out.ipynb", {}, name="demo", kernel_name="sleepy", start_timeout_s=3)
    assert time.perf_counter() - t0 < 60


def _git(cwd, *args, check=True):
    import subprocess

    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=check)


def git_repo_with_the_notebook_filter(root, names):
    """A throwaway git repository holding notebooks/NAMES (.py, .ipynb), jupytext.toml, .gitattributes, .gitignore,
    committed, with git's nbstripout filter set up by the very commands `make git-filter` runs."""
    import subprocess

    (root / "notebooks").mkdir(parents=True)
    shutil.copy(nbs.REPO_DIR / ".gitattributes", root / ".gitattributes")
    shutil.copy(nbs.REPO_DIR / ".gitignore", root / ".gitignore")
    shutil.copy(nbs.NOTEBOOKS_DIR / "jupytext.toml", root / "notebooks" / "jupytext.toml")
    for name in names:
        info = runner.get_notebook(name)
        shutil.copy(info.py_path, root / "notebooks" / info.py_path.name)
        shutil.copy(info.ipynb_path, root / "notebooks" / info.ipynb_path.name)
    _git(root, "init", "-q")
    _git(root, "config", "user.email", "t@example.invalid")
    _git(root, "config", "user.name", "t")
    # committed as they are: they are already what the filter makes of them (checked by
    # test_committed_notebooks_are_what_the_filter_makes_of_them), and each filter run costs seconds
    _git(root, "add", ".")
    _git(root, "commit", "-q", "-m", "notebooks")
    dry = subprocess.run(["make", "-n", "-s", "git-filter"], cwd=nbs.REPO_DIR, capture_output=True, text=True,
                         check=True).stdout
    block = dry[dry.index("if git rev-parse"):]
    block = block[:block.index("; fi") + 4]
    subprocess.run(["bash", "-c", block], cwd=root, check=True)
    assert _git(root, "config", "--get", "filter.nbstripout.clean").stdout.strip()
    assert _git(root, "status", "--porcelain").stdout == ""
    return root


@pytest.mark.slow
def test_outputs_saved_into_a_notebook_leave_git_status_clean_with_the_filter(tmp_path):
    """What JupyterLab's autosave writes (outputs, counts, language_info, widget state, other cell ids)
    is stripped by the filter: git status stays clean and the pair check passes; without the filter
    the check fails, as before."""
    repo = git_repo_with_the_notebook_filter(tmp_path / "repo", ["02"])
    ipynb = repo / "notebooks" / "02_height_smoothing.ipynb"
    py = ipynb.with_suffix(".py")
    nb = nbformat.read(ipynb, as_version=4)
    for i, c in enumerate(nb.cells):
        c["id"] = f"lab{i:05d}"
        if c.cell_type == "code":
            c.execution_count = i
            c.outputs = [nbformat.v4.new_output("stream", text=f"out {i}\n"),
                         nbformat.v4.new_output("display_data", data={"text/plain": "x", "image/png": "iVBORw0K"})]
    nb.metadata["language_info"] = {"name": "python", "version": "3.11.2"}
    nb.metadata["widgets"] = {"application/vnd.jupyter.widget-state+json": {"state": {}}}
    nbformat.write(nb, ipynb)
    assert runner.stripped_on_commit(ipynb)
    assert runner.lab_post_save(os_path=str(ipynb))               # what `make lab` runs after each save
    assert _git(repo, "status", "--porcelain").stdout == ""
    assert _git(repo, "diff", "--cached").stdout == ""         # and nothing was staged
    assert "outputs" in ipynb.read_text() and '"out 2\\n"' in ipynb.read_text()   # the user keeps them
    assert runner.check_files(py, ipynb, outputs_stripped=runner.stripped_on_commit(ipynb)) == []
    # an edit the user makes on purpose still shows
    py.write_text(py.read_text().replace("# # 02 Height smoothing", "# # 02 Height smoothing (edited)"))
    nb.cells[0].source = nb.cells[0].source.replace("# 02 Height smoothing", "# 02 Height smoothing (edited)")
    nbformat.write(nb, ipynb)
    assert not runner.lab_post_save(os_path=str(ipynb))           # a real edit is not refreshed away
    assert sorted(_git(repo, "status", "--porcelain").stdout.splitlines()) == \
        [" M notebooks/02_height_smoothing.ipynb", " M notebooks/02_height_smoothing.py"]
    # without the filter the same working file is a problem again
    _git(repo, "config", "--unset", "filter.nbstripout.clean")
    assert not runner.stripped_on_commit(ipynb)
    assert any("has outputs" in p for p in runner.check_files(py, ipynb, outputs_stripped=False))


def test_committed_notebooks_are_what_the_filter_makes_of_them(tmp_path):
    """Each committed .ipynb is already in the filter's normal form, so the filter never shows a change."""
    import subprocess

    dry = subprocess.run(["make", "-n", "-s", "git-filter"], cwd=nbs.REPO_DIR, capture_output=True, text=True,
                         check=True).stdout
    keys = re.search(r'--extra-keys "([^"]+)"', dry).group(1)
    copies = []
    for info in runner.NOTEBOOKS:
        if not info.ipynb_path.exists():
            continue
        text = info.ipynb_path.read_text()
        rel = info.ipynb_path.relative_to(nbs.REPO_DIR).as_posix()
        staged = _git(nbs.REPO_DIR, "show", f":{rel}", check=False)
        if runner.stripped_on_commit(info.ipynb_path) and staged.returncode == 0:
            text = staged.stdout                    # the working file may hold a session's outputs
        copies.append(tmp_path / info.ipynb_path.name)
        copies[-1].write_text(text)
    out = subprocess.run([sys.executable, "-m", "nbstripout", "--dry-run", "--extra-keys", keys, *map(str, copies)],
                         capture_output=True, text=True, check=True).stdout
    assert copies and out.strip() == "", f"run `nbstripout --extra-keys '{keys}'` on these before committing:\n{out}"


# ---------------------------------------------------------------------------
# Execution in fast mode (papermill, the current interpreter's kernel)
# ---------------------------------------------------------------------------

def _finite(*values):
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def _png(path, width_in: float, height_in: float, dpi: int = 120, tight: bool = True):
    """The figure file at ``path``: an image of a figure of width_in x height_in inches at ``dpi`` (a tight
    bounding box trims the margins or takes in labels outside the axes, so then within -50 % .. +25 %), not blank."""
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    h, w = img.shape[:2]
    if tight:
        assert 0.5 * width_in * dpi <= w <= 1.25 * width_in * dpi and 0.5 * height_in * dpi <= h <= 1.25 * height_in * dpi, \
            f"{path.name}: {w} x {h} px for a {width_in} x {height_in} in figure"
    else:
        assert (w, h) == (round(width_in * dpi), round(height_in * dpi)), f"{path.name}: {w} x {h} px"
    assert float(img[..., :3].std()) > 0.05, f"{path.name} is blank"
    return img


def check_01(n, fig_dir):
    assert n["n_points"] > 100
    assert n["length_km"] > 100
    assert n["speed_limit_max_kmh"] == pytest.approx(90.0)           # thesis 3.1: default limit
    assert n["speed_limit_min_kmh"] < 90.0 and n["n_speed_zones"] > 0
    assert n["elevation_min_m"] < n["elevation_max_m"]
    for name in n["maps"]:
        html = (fig_dir / name).read_text()
        assert "leaflet" in html.lower() and html.count("L.circleMarker(") == n["n_points"] + n["n_stations"]
        assert _external_resources(html) == [], f"{name} loads scripts from the internet"
    _png(fig_dir / n["static_map"], 11, 4.2)


def check_02(n, fig_dir):
    r, d = np.array(n["roughness_m"]), np.array(n["deviation_m"])
    assert len(r) == len(n["sigma_m"]) >= 3
    assert np.all(np.diff(r) < 0), "roughness must fall as sigma grows"
    assert np.all(np.diff(d) > 0), "deviation from the points must rise as sigma grows"
    assert n["roughness_raw_points_m"] > r[0]
    _png(fig_dir / "02_height_smoothing.png", 11, 4)
    _png(fig_dir / "02_smoothing_tradeoff.png", 7, 3.5)


def check_03(n, fig_dir):
    # constant power: energy is exactly P * T (independent of the speed profile)
    assert n["energy_kwh"] == pytest.approx(n["power_kw"] * n["arrival_s"] / 3600.0, rel=1e-9)
    assert n["late_s"] == pytest.approx(n["arrival_s"] - 15000.0)
    assert n["arrival_s"] == pytest.approx(15540.0, rel=0.02)          # the thesis's reference trip
    assert n["max_speed_mps"] <= n["max_speed_limit_mps"] + 1e-9 and n["min_speed_mps"] >= 0.1 - 1e-12
    lv = n["levels"]
    assert [s["power_kw"] for s in lv] == [200.0 * i for i in range(9)]
    arrivals = [s["arrival_s"] for s in lv]
    assert all(a > b for a, b in zip(arrivals, arrivals[1:])), "more power must arrive sooner"
    for s in lv:
        assert s["energy_kwh"] == pytest.approx(s["power_kw"] * s["arrival_s"] / 3600.0, rel=1e-9)
        assert s["on_time"] == (s["arrival_s"] <= 15000.0)
    _png(fig_dir / "03_train_simulation.png", 11, 9)


def check_04(n, fig_dir):
    # the recording is synthetic with known parameters: the grid must find them within one step.
    # Reset mode (the thesis's criterion) pins mu only: drag is ~2 kN against ~47 kN of friction,
    # so its C_d is undetermined (its standard error says so); accumulated mode pins both.
    assert abs(n["mu"] - n["true_mu"]) <= n["mu_step"] * (1 + 1e-6)
    assert n["standard_errors"]["reset"]["se_cd"] > 5 * n["standard_errors"]["accumulated"]["se_cd_given_mu"]
    assert abs(n["mu_accumulated"] - n["true_mu"]) <= n["mu_step"] * (1 + 1e-6)
    assert abs(n["cd_accumulated"] - n["true_cd"]) <= n["cd_step"] * (1 + 1e-6)
    assert 0 < n["n_scored"] < n["n_segments"]                         # braking segments excluded
    assert 0.1 < n["rmse_reset_mps"] < 0.6                             # noise is 0.2 m/s per point
    assert n["rmse_accumulated_min_mps"] <= n["rmse_accumulated_mps"] + 1e-12
    for name, size in (("04_error_surface.png", (17, 4.8)), ("04_speed_reset.png", (13, 6.5)),
                       ("04_speed_accumulated.png", (13, 6.5))):
        _png(fig_dir / name, *size)


def check_05(n, fig_dir):
    c = n["combined_counts"]
    assert n["speed_boundaries"] > 0 and n["slope_boundaries"] > 0
    assert c["speed"] + c["slope"] + c.get("split", 0) == c["boundaries"] == c["segments"] - 1
    assert c["speed"] == n["speed_boundaries"]
    assert c["slope"] <= n["slope_boundaries"]
    assert n["combined_lengths_max_m"] <= n["max_length_m"] + 1e-6
    assert n["fixed_segments"] == n["equal_segments"] == math.ceil(180_450.0 / 6000.0)  # thesis 3.6-3.7: 31
    curve = n["threshold_curve"]
    assert all(a >= b for a, b in zip(curve["slope_boundaries"], curve["slope_boundaries"][1:]))
    assert 0 < n["noise_shift_rms_m"] < 15.0                            # N(0, 5 m) shifts
    for name, size in (("05_fig17_speed_boundaries.png", (11, 4.2)), ("05_fig18_slope_boundaries.png", (11, 5.5)),
                       ("05_fig19_combined.png", (11, 4.2))):
        _png(fig_dir / name, *size)


def check_06(n, fig_dir):
    t_max, e_max = n["t_max_s"], n["e_max_kwh"]
    assert e_max == pytest.approx(1600.0 * t_max / 3600.0)
    for name, by_reward in n["trips"].items():
        for reward, r in by_reward.items():
            assert r["total"] == pytest.approx(r["base"] + r["punish"] + r["goal"], abs=1e-9)
            in_window = 0.9 * t_max <= r["arrival_s"] <= t_max
            assert r["goal"] == (1.0 if in_window else 0.0), name
            assert (r["already_late"] > 0) == (r["arrival_s"] > t_max), name
            assert len(r["levels_kw"]) == n["n_segments"]
        # Eq. (37) summed over the route: 1 - E_total / E_max
        e = by_reward["energy"]
        assert e["base"] == pytest.approx(1.0 - e["energy_kwh"] / e_max, abs=1e-9)
        assert by_reward["punctual"]["punish"] == pytest.approx(by_reward["energy"]["punish"], abs=1e-12)
    assert n["trips"]["1600 kW then coast (stalls)"]["punctual"]["speed_violated"] > 0
    assert n["trips"]["constant 800 kW (late)"]["punctual"]["already_late"] > 0
    _png(fig_dir / "06_reward_terms.png", 13, 4.5)


def _check_experiment(e, fig_dir):
    """A run_experiment result against its run folder and an independent simulation of its schedule."""
    from trainlib.physics import simulate_trip
    from trainlib.training import load_run, read_history

    run = load_run(e["run_dir"])
    cfg, params = run.config, run.config.params
    assert (cfg.name, cfg.episodes, cfg.seed) == (e["config"], e["episodes"], e["seed"])
    assert e["n_segments"] == run.boundaries_m.size - 1 == len(e["levels_kw"])
    assert all(v in params.power_levels_kw for v in e["levels_kw"])
    # the selected model's trip, simulated again from its levels, has the energy and arrival reported
    trip = simulate_trip(run.route, np.asarray(e["levels_kw"]) * 1000.0, params, boundaries_m=run.boundaries_m)
    assert e["energy_kwh"] == pytest.approx(trip.energy_kwh, rel=1e-9)
    assert e["arrival_s"] == pytest.approx(trip.arrival_s, rel=1e-9)
    t_max = cfg.env.t_max_s
    assert e["in_window"] == (cfg.env.early_fraction * t_max <= trip.arrival_s <= t_max)
    if getattr(cfg.env, "shield", False):                                 # the shield: never late
        assert trip.arrival_s <= t_max + 1e-6
    assert 0 <= e["punishments"] <= 3 * e["n_segments"]
    # the history: the selected episode's greedy evaluation is the one reported, the best is its maximum
    h = read_history(Path(e["run_dir"]) / "history.csv")
    assert h["episode"].size == e["episodes"] and e["training_rewards_finite"] and np.all(np.isfinite(h["reward"]))
    row = int(np.flatnonzero(h["episode"] == e["selected_episode"])[0])
    assert h["eval_reward"][row] == pytest.approx(e["selected_eval_reward"], abs=1e-12)
    assert h["eval_energy_kwh"][row] == pytest.approx(e["energy_kwh"], rel=1e-9)
    assert h["eval_arrival_s"][row] == pytest.approx(e["arrival_s"], rel=1e-9)
    assert e["eval_reward"] == pytest.approx(e["selected_eval_reward"], abs=1e-12)
    assert e["best_eval_reward"] == pytest.approx(float(np.nanmax(h["eval_reward"])), abs=1e-12)
    assert e["final_eval_reward"] == pytest.approx(float(h["eval_reward"][np.isfinite(h["eval_reward"])][-1]), abs=1e-12)
    if e["first_on_time_episode"] is not None:
        hit = h["eval_reward"][h["episode"] == e["first_on_time_episode"]]
        assert hit.size == 1 and hit[0] >= 1.0
        assert np.all(~(h["eval_reward"][h["episode"] < e["first_on_time_episode"]] >= 1.0))
    else:
        assert not np.any(h["eval_reward"] >= 1.0)
    # its two figures, written at the size the training figures are drawn
    curves, trip_png = sorted(e["figures"])
    assert curves.endswith("_loss_reward.png") and trip_png == curves.replace("_loss_reward.png", "_trip.png")
    for f in e["figures"]:
        _png(fig_dir / f, *((12, 4.2) if f.endswith("_loss_reward.png") else (11, 9)), tight=False)


def check_07(n, fig_dir):
    b = n["baseline"]
    _check_experiment(b, fig_dir)
    assert b["n_segments"] == 31                                        # 6000 m segments, last 450 m
    assert sorted(b["figures"]) == ["07_baseline_loss_reward.png", "07_baseline_trip.png"]


def check_08(n, fig_dir):
    _check_experiment(n["baseline"], fig_dir)
    for e in n["experiments"].values():
        _check_experiment(e, fig_dir)
    ex = n["experiments"]
    assert ex["iter1_no_regularisation"]["state"] == "raw" and ex["iter1_no_regularisation"]["obs_dim"] == 3
    assert ex["iter1_simple_lookahead"]["obs_dim"] == 4 + 4             # M = 4 lookahead slopes
    assert ex["iter1_equal_lengths"]["n_segments"] == 31


def check_09(n, fig_dir):
    _check_experiment(n["reference"], fig_dir)
    _check_experiment(n["energy_reward"], fig_dir)
    assert n["energy_reward"]["reward"] == "energy" and n["reference"]["reward"] == "punctual"


def check_10(n, fig_dir):
    from trainlib import segmentation
    from trainlib.readers import default_route

    _check_experiment(n["reference"], fig_dir)
    for e in n["experiments"].values():
        _check_experiment(e, fig_dir)
    assert n["experiments"]["iter3_slope_segmentation"]["n_segments"] == \
        segmentation.segment(default_route(), "slope").n_segments


def check_11(n, fig_dir):
    for k in ("iter4_combined", "iter4_three_stage", "final"):
        _check_experiment(n[k], fig_dir)
    assert n["final"]["episodes"] > n["iter4_three_stage"]["episodes"]
    assert n["iter4_three_stage"]["lookahead"] == "metadata" and n["iter4_three_stage"]["obs_dim"] == 4 + 6


def check_12(n, fig_dir):
    _check_experiment(n["final"], fig_dir)
    c = n["comparison"]
    opt = c["optimum"]
    t_max = 15000.0
    assert opt["arrival_s"] <= t_max + 1e-6
    # the exact optimum can be beaten by nothing that is on time with the same segments
    assert opt["energy_kwh"] <= c["best_constant_on_time"]["energy_kwh"] + 1e-6
    assert opt["energy_kwh"] <= c["lowest_level_on_time"]["energy_kwh"] + 1e-6
    if c["model"]["arrival_s"] <= t_max:
        assert opt["energy_kwh"] <= c["model"]["energy_kwh"] + 1e-6
    if c["heuristic"]["arrival_s"] <= t_max:
        assert opt["energy_kwh"] <= c["heuristic"]["energy_kwh"] + 1e-6
    c800 = c["constant_800kw"]
    assert c800["energy_kwh"] == pytest.approx(800.0 * c800["arrival_s"] / 3600.0, rel=1e-9)
    curve = n["curve"]
    pts = sorted(zip(curve["arrival_s"], curve["energy_kwh"]))
    assert all(e1 >= e2 - 1e-6 for (_, e1), (_, e2) in zip(pts, pts[1:])), "more time never costs more energy"
    assert len(n["model_levels_kw"]) == n["final"]["n_segments"] == len(n["optimum_levels_kw"])
    masses = [m["mass_t"] for m in n["masses"]]
    assert 1750.0 in masses
    heavier = sorted(n["masses"], key=lambda m: m["mass_t"])
    e800 = [m["constant_800kw_kwh"] for m in heavier]
    assert all(a < b for a, b in zip(e800, e800[1:])), "a heavier train at 800 kW takes longer, so more energy"
    assert len(n["table"]) >= 10
    _png(fig_dir / "12_model_vs_optimum.png", 12, 6)
    _png(fig_dir / "12_energy_time_curve.png", 8.5, 5)


def check_13(n, fig_dir):
    assert n["tracks"]
    for name, r in n["tracks"].items():
        assert r["n_segments"] >= 2
        assert r["optimum"]["arrival_s"] <= r["t_max_s"] + 1e-6
        assert r["optimum"]["energy_kwh"] <= r["best_constant_on_time"]["energy_kwh"] + 1e-6
        assert r["constant_800kw"]["arrival_s"] > r["t_max_s"]              # t_max = T(800 kW) / 1.036
        assert len(r["optimum"]["levels_kw"]) == r["n_segments"]
        _check_experiment(r["agent"], fig_dir)
        assert r["agent"]["n_segments"] == r["n_segments"]



def check_16(n, fig_dir):
    from trainlib.journeys import load_train

    # journey 01 as published: the fastest run of every TTOBench train over the last 9.6 km takes longer
    # than the 250 s its windows leave (the file's numbers, read here), and the solver refuses it
    doc = json.loads((trainlib.route.DATA_DIR / "ttobench" / "journeys" / "CH_StGallen_Wil_Journey_01.json").read_text())
    vals = doc["timing points"]["values"]
    assert vals[4][0] == 20000 and n["journey_01"]["time_left_s"] == vals[-1][2] - vals[4][1] == 250
    need = n["journey_01"]["fastest_20km_to_end_s"]
    assert len(need) == 4 and all(250 < s < 1000 for s in need.values())
    assert "cannot be met" in n["journey_01"]["error"] and f"{need[n['train']]:.1f} s" in n["journey_01"]["error"]
    # the relaxed journey: every timing point but the dropped one holds, at the optimum's own times and speeds
    r = n["relaxed"]
    assert r["on_time"] and r["min_running_time_s"] < r["arrival_s"] <= vals[-1][2] + 1e-6
    assert len(r["points"]) == len(vals)
    for p, (x, lo, hi, vmin, vmax) in zip(r["points"], vals):
        assert p["position_m"] == x and p["met"]
        assert (lo is None or x == 20000 or p["time_s"] >= lo - 1e-6) and (hi is None or p["time_s"] <= hi + 1e-6)
        assert vmin is None or p["speed_kmh"] >= vmin - 1e-9
        assert vmax != 0 or p["speed_kmh"] == 0
    assert sum(leg["energy_kwh"] for leg in r["legs"]) == pytest.approx(r["energy_kwh"], rel=1e-9)
    # the energy: the supply is traction / eta_t - eta_r regeneration + auxiliaries with the train file's
    # efficiencies; the step balance closes; the breakdown's parts add up both ways
    train = load_train(n["train"])
    assert r["energy_kwh"] == pytest.approx(r["energy_wheel_kwh"] / train.eta_traction
                                            - train.eta_regen * r["regen_kwh"] + r["aux_kwh"], rel=1e-9)
    assert r["balance_residual_rel"] < 1e-6
    for b, e in ((r["breakdown"], r["energy_kwh"]), (r["no_regen"]["breakdown"], r["no_regen"]["energy_kwh"])):
        assert b["supply_kwh"] == pytest.approx(e, rel=1e-9)
        assert b["traction_supply_kwh"] == pytest.approx(b["traction_wheel_kwh"] / train.eta_traction, rel=1e-9)
        assert b["regen_returned_kwh"] == pytest.approx(train.eta_regen * b["regen_wheel_kwh"], rel=1e-9, abs=1e-9)
        assert b["traction_wheel_kwh"] == pytest.approx(b["potential_kwh"] + b["resistance_kwh"] + b["regen_wheel_kwh"]
                                                        + b["pneumatic_kwh"], rel=1e-6)   # standstill to standstill
    # without regeneration the same journey regenerates nothing and draws no less
    nr = r["no_regen"]
    assert r["regen_kwh"] > 0 and nr["regen_kwh"] == 0 and nr["on_time"]
    assert nr["energy_kwh"] >= r["energy_kwh"] - 1e-9
    assert nr["energy_kwh"] == pytest.approx(nr["energy_wheel_kwh"] / train.eta_traction + nr["aux_kwh"], rel=1e-9)
    a = n["advice"]                                                     # the driver's table adds up to the trip
    assert a["energy_kwh"] == pytest.approx(r["energy_kwh"], rel=1e-9)
    assert a["time_end_s"] == pytest.approx(r["arrival_s"], rel=1e-12) and a["end_km"] == pytest.approx(29.5561)
    # the default route: both on time at the thesis's pace; stopping at the stations in the same time is
    # a constrained version of passing them: never cheaper (up to the grid)
    d = n["default_route"]
    assert d["thesis"]["arrival_s"] <= d["t_max_s"] + 1e-6
    assert d["passing"]["on_time"] and d["stopping"]["on_time"] and d["stopping"]["arrival_s"] <= d["t_max_s"] + 1e-6
    assert d["stations"] >= 3 and len(d["stopping"]["legs"]) == d["stations"] - 1
    for a_, b_ in zip(d["stopping"]["legs"], d["stopping"]["legs"][1:]):
        assert b_["departure_s"] >= a_["arrival_s"] + d["dwell_s"] - 1e-6
    assert d["stopping"]["energy_kwh"] > d["passing"]["energy_kwh"] and d["stopping"]["braking_kwh"] > 0
    _png(fig_dir / "16_journey_speed.png", 11, 7)
    _png(fig_dir / "16_energy_breakdown.png", 7.9, 5)
    _png(fig_dir / "16_thesis_vs_journey.png", 12, 4.5)


CHECKS = {n.number: globals()[f"check_{n.number}"] for n in runner.NOTEBOOKS if f"check_{n.number}" in globals()}


@pytest.fixture(scope="session")
def shared_runs(tmp_path_factory):
    """One runs folder for all notebooks, so a run shared by two notebooks is trained once: under
    pytest-xdist the session's folder common to all workers (run_experiment locks each run)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return tmp_path_factory.mktemp("notebook_runs")
    path = tmp_path_factory.getbasetemp().parent / "notebook_runs"
    path.mkdir(exist_ok=True)
    return path


def check_executed(info, executed, numbers: dict, fig_dir) -> None:
    """What every executed notebook must show: no error output, an image in each cell that draws a
    figure, a headline number, and the notebook's own checks of its numbers and figure files."""
    errors = [o for c in executed.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors, f"{info.name}: {errors}"
    # the notebook shows each figure it draws (the Figure itself): a cell that writes or shows one has an image
    for c in executed.cells:
        if c.cell_type == "code" and any(k in c.source for k in ("save_figure(", '["plots"]')):
            assert any("image/png" in o.get("data", {}) for o in c.get("outputs", [])), \
                f"{info.name}: no figure shown by the cell {c.source.strip().splitlines()[0]!r}"
    assert numbers.get("headline"), "every notebook reports a headline number"
    check = CHECKS.get(info.number)          # notebooks added later bring their checks here, or in their own tests
    if check is not None:
        check(numbers, fig_dir)


BROWSER_RUNS = ("01", "02", "05")
"""Notebooks that tests/test_browser.py executes in JupyterLab with these same fast-mode defaults and
checks with :func:`check_executed`; papermill runs them only when that test cannot run in this session
(03 keeps its plain papermill run, which checks where a papermill run writes)."""


@pytest.fixture(scope="session")
def browser_runs_here(request) -> bool:
    """True when this session also runs the real-browser notebook test (collected, and not skipped)."""
    import test_browser

    if not test_browser.AVAILABLE:
        return False
    return any(item.nodeid.endswith("test_browser.py::test_notebooks_in_jupyterlab_offline")
               for item in request.session.items)


@pytest.mark.notebooks
@pytest.mark.parametrize("info", runner.NOTEBOOKS, ids=[n.name for n in runner.NOTEBOOKS])
def test_notebook_executes_in_fast_mode(info, tmp_path, shared_runs, browser_runs_here):
    if info.number in BROWSER_RUNS and browser_runs_here:
        pytest.skip(f"{info.name} runs in JupyterLab in tests/test_browser.py, with the same checks")
    fig_dir = tmp_path / "figures"
    params = {"runs_dir": str(shared_runs)} if int(info.number) >= 7 else {}
    if info.number == "03":                  # run once, as a plain papermill run (its own checks too)
        run, fig_dir = _plain_papermill_run_of_03(tmp_path)
    else:
        run = runner.run_notebook(info.name, tmp_path, params, figures_dir=fig_dir, fast=True)
    check_executed(info, nbformat.read(run.output_path, as_version=4), run.numbers, fig_dir)


def _plain_papermill_run_of_03(tmp_path):
    """Notebook 03 as a plain papermill run (only ``fast``): issue 13's points 2 and 4. It writes into
    the ignored folder, not the tracked figures/, and its slider cell shows an ordinary figure."""
    info = runner.get_notebook("03")
    tracked = nbs.FIGURES_DIR / f"{info.name}.json"
    before = tracked.read_bytes() if tracked.exists() else None
    t0 = time.time()
    output = tmp_path / "out.ipynb"
    runner.execute(info.ipynb_path, output, {"fast": True}, name=info.name, cell_timeout_s=runner.FAST_CELL_TIMEOUT_S)
    assert (tracked.read_bytes() if tracked.exists() else None) == before
    json_path = nbs.DEFAULT_OUT_DIR / f"{info.name}.json"
    assert json_path.stat().st_mtime >= t0 - 1
    executed = nbformat.read(output, as_version=4)
    texts = [o.get("text", "") + str(o.get("data", {}).get("text/plain", ""))
             for c in executed.cells if c.cell_type == "code" for o in c.outputs]
    assert not any("PosixPath" in t for t in texts)
    slider_cell = next(c for c in executed.cells if "slider_figure(" in c.source)
    kinds = [sorted(o.get("data", {})) for o in slider_cell.outputs]
    assert any("image/png" in k for k in kinds), "the default figure is an ordinary output"
    assert any("application/vnd.jupyter.widget-view+json" in k for k in kinds)
    return runner.NotebookRun(info.name, output, json_path, json.loads(json_path.read_text()), 0.0), nbs.DEFAULT_OUT_DIR


def test_kernel_is_the_current_interpreter():
    import sys

    from jupyter_client.kernelspec import KernelSpecManager

    with runner._kernel(None) as name:
        spec = KernelSpecManager().get_kernel_spec(name)
        exe = spec.argv[0]
        assert exe in ("python", "python3") or exe == sys.executable


def test_kernel_falls_back_to_a_private_spec_when_python3_is_missing(monkeypatch):
    import os
    import sys

    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    real = KernelSpecManager.get_kernel_spec

    def fake(self, name):
        if name == runner.KERNEL_NAME:
            raise NoSuchKernel(name)
        return real(self, name)

    monkeypatch.setattr(KernelSpecManager, "get_kernel_spec", fake)
    before = os.environ.get("JUPYTER_PATH")
    with runner._kernel(None) as name:
        assert name != runner.KERNEL_NAME
        assert KernelSpecManager().get_kernel_spec(name).argv[0] == sys.executable
    assert os.environ.get("JUPYTER_PATH") == before


def test_levels_to_actions():
    from trainlib.physics import TrainParams

    assert nbs.levels_to_actions(TrainParams(), [0.0, 800.0, 1600.0]) == [0, 4, 8]
    with pytest.raises(ValueError, match="levels_kw\\[1\\]"):
        nbs.levels_to_actions(TrainParams(), [0.0, 750.0])


def test_rollout_splits_the_reward_into_the_terms_of_eq33():
    from trainlib.env import EnvConfig, TrainPowerEnv
    from trainlib.physics import TrainParams

    route = build_route(_synthetic_raw(), sigma_m=1000.0)
    t_max = 2500.0
    env = TrainPowerEnv(route, EnvConfig(t_max_s=t_max, reward="energy", segmentation="fixed"), TrainParams())
    assert env.n_segments == 5
    r = nbs.rollout(env, [8] * 5)
    assert r["total"] == pytest.approx(r["base"] + r["punish"] + r["goal"], abs=1e-12)
    # Eq. (37) summed over segments weighted by c_frac: 1 - E / (P_max t_max)
    assert r["base"] == pytest.approx(1.0 - r["energy_kwh"] * 3.6e6 / (1.6e6 * t_max), abs=1e-9)
    assert r["levels_kw"] == [1600.0] * 5
    assert r["goal"] == (1.0 if 0.9 * t_max <= r["arrival_s"] <= t_max else 0.0)
    with pytest.raises(ValueError, match="5 segments"):
        nbs.rollout(env, [8] * 4)


def test_reward_terms_figure_stacks_the_terms_of_each_trip():
    import matplotlib

    matplotlib.use("Agg")
    from trainlib.plots.rewards import plot_reward_terms

    rows = {"late": {"punctual": {"base": 0.4, "punish": -0.3, "goal": 0.0, "total": 0.1},
                     "energy": {"base": 0.2, "punish": -0.3, "goal": 0.0, "total": -0.1}},
            "on time": {"punctual": {"base": 0.5, "punish": 0.0, "goal": 1.0, "total": 1.5},
                        "energy": {"base": 0.3, "punish": 0.0, "goal": 1.0, "total": 1.3}}}
    fig = plot_reward_terms(rows)
    for ax, reward in zip(fig.axes, ("punctual", "energy")):
        assert ax.get_title() == f"{reward} reward (Eq. 33)"
        bars = ax.patches                                 # base, punish, goal for each trip, in that order
        assert len(bars) == 3 * len(rows)
        for k, term in enumerate(("base", "punish", "goal")):
            widths = [b.get_width() for b in bars[k * len(rows):(k + 1) * len(rows)]]
            assert widths == pytest.approx([rows[t][reward][term] for t in rows])
        goal_left = [b.get_x() for b in bars[2 * len(rows):]]
        assert goal_left == pytest.approx([rows[t][reward]["base"] for t in rows])   # after the positive base
        assert list(ax.lines[0].get_xdata()) == pytest.approx([rows[t][reward]["total"] for t in rows])
    matplotlib.pyplot.close(fig)


def test_first_episode_at_least_and_budget():
    h = {"episode": np.arange(6), "eval_reward": np.array([np.nan, 0.5, np.nan, 1.2, np.nan, 0.9])}
    assert nbs.first_episode_at_least(h, 1.0) == 3
    assert nbs.first_episode_at_least(h, 2.0) is None
    assert nbs.rl_budget(False) == {}
    assert nbs.rl_budget(True)["episodes"] < 3000
    assert nbs.rl_budget(False, episodes=7) == {"episodes": 7}


def test_the_runner_gives_every_training_notebook_a_runs_folder_but_15_keeps_its_studies_in_full_mode(
        tmp_path, monkeypatch):
    """``tools/notebooks.py --full --only 15`` continues the studies in runs/studies (the CLI's folder),
    instead of starting them again under the output folder; fast mode stays isolated."""
    seen = {}

    def fake_execute(ipynb, output, params, **kw):
        seen[Path(ipynb).stem] = dict(params)
        (Path(params["figures_dir"]) / f"{Path(ipynb).stem}.json").write_text("{}")
        return 0.0

    monkeypatch.setattr(runner, "execute", fake_execute)
    for number, fast in (("07", True), ("07", False), ("15", True), ("15", False)):
        run = runner.run_notebook(number, tmp_path / f"{number}{fast}", fast=fast)
        p = seen[run.name]
        assert p["fast"] is fast
        if number == "15" and not fast:
            assert "runs_dir" not in p
        else:
            assert p["runs_dir"] == str(tmp_path / f"{number}{fast}" / "runs")
