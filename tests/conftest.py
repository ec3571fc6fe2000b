"""Session set-up of a parallel run (``pytest -n``, as ``make test``): numba compiles once.

numba compiles ``trainlib``'s kernels on first use and caches them beside the sources
(``trainlib/__pycache__/*.nbi``, ignored by git). On a fresh checkout (CI) every process that
starts before the cache exists compiles them again: both workers, and the notebook kernels and
command-line runs the first tests start. So the controller starts two processes that compile
them (the lane kernel; the scalar kernel and the Pareto filter, ~10 s each), while the workers
start and collect; each worker waits for them before its first test, and every test process then
loads the cache (~1 s). With the cache present the two processes only load it. A plain
one-process ``pytest`` compiles lazily, as before.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DONE_ENV = "TRAINLIB_TEST_NUMBA_WARM"
"""Environment variable (set by the controller, inherited by the workers): the file that exists
once the compiling processes have finished."""

WARM = ("from trainlib.calibration import warm_up_kernels\nwarm_up_kernels(batches=(8,))\n",
        "from trainlib.calibration import warm_up_kernels\nwarm_up_kernels(batches=(1,))\n"
        "import numpy as np\nfrom trainlib import optimal\nx = np.linspace(0.0, 1.0, 50)\n"
        "optimal._pareto_keep(x, x[::-1].copy(), x.copy(), 0.0, 0.25)\n")
"""The two compiling scripts: the lane kernel (every batch of two or more trips, threaded or not);
the scalar kernel (single trips) and the exact solver's Pareto filter."""
_DONE_DIR: list[Path] = []
"""The controller's temporary folder of the done file, removed at the end of the session."""


def pytest_configure(config):
    if hasattr(config, "workerinput") or not getattr(config.option, "numprocesses", None):
        return
    _DONE_DIR.append(Path(tempfile.mkdtemp(prefix="trainlib-numba-")))
    done = _DONE_DIR[0] / "done"
    os.environ[DONE_ENV] = str(done)
    procs = [subprocess.Popen([sys.executable, "-c", code], cwd=REPO) for code in WARM]

    def wait():
        for proc in procs:
            proc.wait()
        done.touch()

    threading.Thread(target=wait, daemon=True).start()


def pytest_unconfigure(config):
    for folder in _DONE_DIR:
        shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="session", autouse=True)
def _numba_kernels_compiled():
    """In a worker: wait (at most 10 minutes) until the controller's compiling processes are done."""
    done = os.environ.get(DONE_ENV)
    if done:
        deadline = time.monotonic() + 600.0
        while not Path(done).exists() and time.monotonic() < deadline:
            time.sleep(0.05)
    yield
