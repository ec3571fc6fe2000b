"""The notebooks as a person uses them: JupyterLab in a real (headless) Chromium, network blocked.

Starts JupyterLab on 127.0.0.1 with a token and throwaway JUPYTER_* folders on a copy of
notebooks 01, 02, 03 and 05 in a throwaway git repository (with the nbstripout filter of
``make lab`` and its post-save hook), opens each notebook (the first by its URL, the others by a
double click in the file browser), runs all cells, saves, closes it, and checks:
no error output; each slider moved with the keyboard changes its figure's image; the maps
of 01 show their route layer, stations and legend while every request that does not go to
127.0.0.1 is aborted (so no script may come from the internet); the saved notebooks leave
``git status`` clean; and for 01, 02 and 05 the fast-mode checks of tests/test_notebooks.py on the
numbers and figures this run wrote (papermill then does not run those three again).  Screenshots go
to the ignored ``notebooks/_executed/browser/``.

Needs Debian's ``chromium`` (``apt-get install chromium``; ``.ci/run`` installs it when
missing) and the ``playwright`` Python package (in the ``test`` extra); no browser download.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from urllib.parse import urlparse

import nbformat
import pytest

from trainlib import notebooks as nbs
from tools import notebooks as runner
from test_notebooks import BROWSER_RUNS, check_executed

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
try:
    from playwright.sync_api import sync_playwright
except ImportError:  # pragma: no cover - the test extra installs it
    sync_playwright = None

AVAILABLE = CHROMIUM is not None and sync_playwright is not None
"""Whether this test can run here (tests/test_notebooks.py leaves the notebooks it checks to it then)."""

pytestmark = [
    pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium at /usr/bin/chromium: run "
                       "`apt-get install chromium` (.ci/run does it when missing) to enable this test"),
    pytest.mark.skipif(sync_playwright is None, reason="needs the playwright Python package: "
                       "`.venv/bin/pip install -e '.[test]'` (no `playwright install`: it uses Debian's chromium)"),
    pytest.mark.notebooks,
]

SHOTS_DIR = nbs.EXECUTED_DIR / "browser"
"""Screenshots of the run (ignored by git with the rest of notebooks/_executed/)."""
NOTEBOOKS = ("01", "02", "03", "05")
SLIDERS = {"02": "sigma", "03": "power", "05": "slope threshold"}
LOCAL_HOSTS = {"127.0.0.1", "localhost"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _git(cwd, *args):
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """JupyterLab serving a git repository with copies of the four notebooks; yields (url, token, repo)."""
    from test_notebooks import git_repo_with_the_notebook_filter

    tmp = tmp_path_factory.mktemp("lab")
    repo = git_repo_with_the_notebook_filter(tmp / "repo", NOTEBOOKS)
    settings = tmp / "settings"
    for ext, values in {"notebook-extension/tracker": {"windowingMode": "none", "autoStartDefaultKernel": True},
                        "apputils-extension/notification": {"fetchNews": "false", "checkForUpdates": False}
                        }.items():
        path = settings / "@jupyterlab" / f"{ext}.jupyterlab-settings"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(values))
    env = dict(os.environ, JUPYTER_CONFIG_DIR=str(tmp / "config"), JUPYTER_RUNTIME_DIR=str(tmp / "runtime"),
               JUPYTERLAB_SETTINGS_DIR=str(settings), JUPYTERLAB_WORKSPACES_DIR=str(tmp / "workspaces"),
               MPLBACKEND="module://matplotlib_inline.backend_inline",
               PYTHONPATH=os.pathsep.join(filter(None, (str(nbs.REPO_DIR), os.environ.get("PYTHONPATH")))))  # tools/
    port, token = _free_port(), "trainlib-browser-test"
    cmd = [sys.executable, "-m", "jupyter", "lab", "--no-browser", "--ip=127.0.0.1", f"--port={port}",
           f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={repo / 'notebooks'}",
           f"--FileContentsManager.post_save_hook={runner.LAB_POST_SAVE_HOOK}",
           "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate"]
    if os.geteuid() == 0:
        cmd.append("--allow-root")                      # as `make lab` does for root
    log = open(tmp / "lab.log", "w")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                with urllib.request.urlopen(f"{url}/api/status?token={token}", timeout=5) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"JupyterLab did not start: {(tmp / 'lab.log').read_text()[-3000:]}")
            time.sleep(0.5)
        yield url, token, repo
    finally:
        os.killpg(proc.pid, signal.SIGTERM)             # the server and the kernels it started
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        log.close()


@pytest.fixture(scope="module")
def browser_page(lab):
    """A Chromium page that may reach 127.0.0.1 only; every other request is aborted and recorded."""
    url = lab[0]
    blocked: list[tuple[str, str]] = []

    def route(r):
        u = urlparse(r.request.url)
        if u.scheme in ("data", "blob", "about") or u.hostname in LOCAL_HOSTS:
            r.continue_()
        else:
            blocked.append((r.request.resource_type, r.request.url))
            r.abort()

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        context = browser.new_context(viewport={"width": 1400, "height": 1000})
        context.route("**/*", route)
        page = context.new_page()
        page.set_default_timeout(60_000)
        yield page, blocked, url
        context.close()
        browser.close()


def _menu(page, menu, item):
    """Click ``menu`` in JupyterLab's menu bar, then its entry labelled exactly ``item``."""
    page.locator(".lm-MenuBar-itemLabel", has_text=re.compile(f"^{re.escape(menu)}$")).first.click()
    page.locator(".lm-Menu-itemLabel", has_text=re.compile(f"^{re.escape(item)}\\W*$")).first.click()


def _accept_dialogs(page):
    """Accept a dialog JupyterLab may still show (e.g. kernel selection) before going on."""
    dialog = page.locator(".jp-Dialog button.jp-mod-accept")
    if dialog.count():
        dialog.first.click()
        page.wait_for_timeout(500)


def _open_and_run_all(page, url, token, name, first: bool):
    """Open notebook ``name`` and run all its cells; returns its panel.

    The first is opened by its URL (``?reset``: a fresh workspace); the others as a person opens
    them, by a double click in JupyterLab's file browser, without reloading the page."""
    if first:
        page.goto(f"{url}/lab/tree/{name}.ipynb?reset&token={token}")
    else:
        listing = page.locator(".jp-FileBrowser .jp-DirListing-content")
        if not listing.is_visible():
            page.locator(".jp-SideBar.jp-mod-left .lm-TabBar-tab[data-id='filebrowser']").first.click()
        item = listing.locator(".jp-DirListing-item", has=page.locator(".jp-DirListing-itemText",
                                                                         has_text=re.compile(f"^{re.escape(name)}\\.ipynb$")))
        item.first.dblclick()
    panel = page.locator(".jp-NotebookPanel:visible").last
    panel.locator(".jp-CodeCell").first.wait_for()
    titles = page.locator(".lm-DockPanel .lm-TabBar-tab").all_inner_texts()
    assert [t for t in titles if t.strip().endswith(".ipynb")] == [f"{name}.ipynb"], titles
    # the kernel is up when the status bar says "Python 3 (ipykernel) | Idle"
    page.wait_for_function("() => /ipykernel\\)\\s*\\|\\s*Idle/.test(document.querySelector('#jp-main-statusbar')"
                           ".textContent)", timeout=90_000)
    _accept_dialogs(page)
    _menu(page, "Run", "Run All Cells")
    # done when every code cell has a number in its prompt and none is running ("[*]")
    page.wait_for_function("""() => {
        const p = document.querySelector('.jp-NotebookPanel:not(.lm-mod-hidden)');
        const prompts = [...p.querySelectorAll('.jp-CodeCell .jp-InputArea-prompt')].map(e => e.textContent);
        return prompts.length > 0 && prompts.every(t => /\\[\\d+\\]/.test(t));
    }""", timeout=120_000)
    return panel


def _save(page, panel):
    panel.locator(".jp-Notebook").first.click(position={"x": 5, "y": 5})
    page.keyboard.press("Control+s")
    page.wait_for_function("() => !document.querySelector('.jp-NotebookPanel:not(.lm-mod-hidden) "
                           ".jp-mod-dirty, .lm-TabBar-tab.jp-mod-current.jp-mod-dirty')", timeout=30_000)


def _slider_cell(panel):
    return panel.locator(".jp-CodeCell").filter(has=panel.page.locator(".widget-slider"))


def _image_src(cell) -> str:
    return cell.locator(".jp-OutputArea-output img").first.get_attribute("src") or ""


def test_notebooks_in_jupyterlab_offline(lab, browser_page):
    url, token, repo = lab
    page, blocked, _ = browser_page
    SHOTS_DIR.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timings = {}
    for number in NOTEBOOKS:
        info = runner.get_notebook(number)
        if number in BROWSER_RUNS:           # its files below must be this run's: none left from an earlier one
            for old in nbs.DEFAULT_OUT_DIR.glob(f"{number}_*"):
                old.unlink()
        t0 = time.perf_counter()
        panel = _open_and_run_all(page, url, token, info.name, first=number == NOTEBOOKS[0])
        run_s = time.perf_counter() - t0
        text = panel.inner_text()
        assert "Error displaying widget" not in text and "Traceback" not in text, f"{info.name}: {text[-2000:]}"

        if number == "01":
            maps = panel.locator("iframe.trainlib-map")
            assert maps.count() == 2
            n = json.loads((nbs.DEFAULT_OUT_DIR / f"{info.name}.json").read_text())
            for i in range(2):
                maps.nth(i).scroll_into_view_if_needed()
                frame = panel.frame_locator("iframe.trainlib-map").nth(i)
                # the route layer: one circle per point and per station, drawn by Leaflet (SVG paths)
                frame.locator("path.leaflet-interactive").nth(n["n_points"] + n["n_stations"]).wait_for()
                assert frame.locator("path.leaflet-interactive").count() == n["n_points"] + n["n_stations"] + 1
                assert frame.locator(".trainlib-legend").is_visible()
                assert frame.locator(".leaflet-control-zoom-in").is_visible()
                maps.nth(i).screenshot(path=str(SHOTS_DIR / f"01_map_{i + 1}_offline.png"))
            page_requests = [(t, u) for t, u in blocked]
            assert not [u for t, u in page_requests if t in ("script", "stylesheet", "font")], \
                f"scripts or styles requested from the internet: {page_requests}"
            assert any("tile.openstreetmap.org" in u for _, u in page_requests), \
                "the tiles were not even requested: was the network really blocked?"
            static = panel.locator(".jp-CodeCell").filter(has_text="plot_route_map(route")
            static.screenshot(path=str(SHOTS_DIR / "01_static_map.png"))

        if number in SLIDERS:
            cell = _slider_cell(panel)
            try:
                cell.first.wait_for(timeout=30_000)            # the widget renders after its cell ran
            except Exception:
                page.screenshot(path=str(SHOTS_DIR / f"{info.name}_no_slider.png"))
                raise
            assert cell.count() == 1
            cell.scroll_into_view_if_needed()
            label = cell.locator(".widget-slider .widget-label").first.inner_text()
            assert SLIDERS[number] in label, label
            before = _image_src(cell)
            assert before.startswith("data:image/png"), "the default figure is an ordinary image output"
            cell.screenshot(path=str(SHOTS_DIR / f"{info.name}_slider_before.png"))
            handle = cell.locator(".noUi-handle").first
            handle.focus()
            t1 = time.perf_counter()
            page.keyboard.press("ArrowRight")
            deadline = time.monotonic() + 30
            while _image_src(cell) == before and time.monotonic() < deadline:
                page.wait_for_timeout(100)
            timings[f"{number}_slider_update_s"] = round(time.perf_counter() - t1, 2)
            assert _image_src(cell) != before
            readout = cell.locator(".widget-readout").first.inner_text()
            if number == "03":
                assert readout == "1000 kW", readout             # not "1000.0"
            cell.screenshot(path=str(SHOTS_DIR / f"{info.name}_slider_after.png"))
            box = cell.locator(".widget-slider .slider-container, .widget-slider .noUi-target").first.bounding_box()
            assert box and box["width"] >= 300, f"slider only {box} wide"

        timings[f"{number}_checks_s"] = round(time.perf_counter() - t0 - run_s, 1)
        t2 = time.perf_counter()
        _save(page, panel)
        timings[f"{number}_save_s"] = round(time.perf_counter() - t2, 1)
        saved = json.loads((repo / "notebooks" / f"{info.name}.ipynb").read_text())
        errors = [o for c in saved["cells"] for o in c.get("outputs", []) if o.get("output_type") == "error"]
        assert not errors, f"{info.name}: {errors}"
        assert any(c.get("outputs") for c in saved["cells"]), "JupyterLab saved the outputs in the working file"
        if number in BROWSER_RUNS:           # the fast-mode checks, which papermill then leaves to this run
            numbers = json.loads((nbs.DEFAULT_OUT_DIR / f"{info.name}.json").read_text())
            check_executed(info, nbformat.reads(json.dumps(saved), as_version=4), numbers, nbs.DEFAULT_OUT_DIR)
        page.screenshot(path=str(SHOTS_DIR / f"{info.name}_lab.png"))
        timings[f"{number}_run_all_s"] = round(run_s, 1)
        timings[f"{number}_total_s"] = round(time.perf_counter() - t0, 1)
        (SHOTS_DIR / "timings.json").write_text(json.dumps(timings, indent=1) + "\n")
        t3 = time.perf_counter()
        _menu(page, "File", "Close and Shut Down Notebook")          # frees the kernel's CPU for the next
        page.locator(".jp-Dialog button.jp-mod-accept").first.click(timeout=10_000)
        page.locator(".lm-TabBar-tab", has_text=f"{info.name}.ipynb").wait_for(state="detached", timeout=30_000)
        timings[f"{number}_close_s"] = round(time.perf_counter() - t3, 1)
    # a whole session with outputs saved leaves nothing to commit and nothing in `git status`
    time.sleep(1.0)
    assert _git(repo, "status", "--porcelain") == ""
    timings["total_s"] = round(time.perf_counter() - t_start, 1)
    (SHOTS_DIR / "timings.json").write_text(json.dumps(timings, indent=1) + "\n")
