"""Session set-up: numba's kernels are compiled once, before the pytest-xdist workers start.

numba compiles ``trainlib``'s kernels on first use (~40 s of CPU here) and caches them beside the
sources (``trainlib/__pycache__/*.nbi``, ignored by git).  On a fresh checkout (CI) every process
that starts before the cache exists compiles them again: both workers, and the notebook kernels and
command-line runs the tests start meanwhile.  So when the cache is missing, the controller
compiles them first, in two processes (the serial and the threaded paths), and every test process
then loads them.  With the cache present this is one glob, and a plain one-process ``pytest``
compiles lazily as before.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

CACHE_DIR = Path(__file__).resolve().parents[1] / "trainlib" / "__pycache__"
KERNELS = ("physics._serial_kernel", "physics._lane_block", "physics._lanes_kernel", "physics._lanes_kernel_serial",
           "optimal._pareto_kernel")
"""The cached (``cache=True``) numba functions of trainlib."""

_COMMON = """
import numpy as np
from trainlib import generator, physics
p = physics.TrainParams()
r = generator.generate_route(3, generator.GeneratorConfig(length_km=(20.0, 20.0)))
st = r.steps(np.array([0.0, r.length_m]))
vmax = np.minimum(st.vmax_mps, p.max_speed_mps)
def run(batch, steps, final=True):
    k = min(steps, st.n_steps)
    physics.simulate(np.full(batch, 5.0), np.full((batch, k), 8e5), st.ds_m[:k], st.dh_m[:k], vmax[:k], p,
                     final=final)
"""
WARM = (_COMMON + "run(1, 50); run(64, 50); run(2048, 400)\n",
        _COMMON + "from trainlib.general_training import solve_instance\n"
                  "solve_instance(generator.make_instance(r, 0.3, 1.0, p), p)\n")
"""The two warm-up scripts: the simulation kernels (serial, lanes, threaded lanes); the exact solver's path."""


def _cached() -> bool:
    names = {p.name.split("-")[0] for p in CACHE_DIR.glob("*.nbi")}
    return all(k in names for k in KERNELS)


def pytest_configure(config):
    workers = getattr(config.option, "numprocesses", None)
    if hasattr(config, "workerinput") or not workers or _cached():
        return
    procs = [subprocess.Popen([sys.executable, "-c", code], cwd=CACHE_DIR.parents[1]) for code in WARM]
    for proc in procs:
        proc.wait()
