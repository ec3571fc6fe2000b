"""Reliability (issue 29): atomic writes, path containment, messages, stalls, bounded reads, Ctrl-C."""
from __future__ import annotations

import errno
import os
import resource
import signal
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from trainlib import fileio
from trainlib.cli import main as cli_main

REPO = Path(__file__).resolve().parents[1]


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


# ---------------------------------------------------------------------------
# A. the atomic writer
# ---------------------------------------------------------------------------

_SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@_SETTINGS
@given(old=st.binary(max_size=3000), new=st.binary(min_size=1, max_size=3000), data=st.data())
def test_a_failure_at_any_byte_of_a_stream_keeps_the_old_file(tmp_path, old, new, data):
    """The code streaming the content raises after k bytes (k anywhere in the new content): the old file is
    byte-identical and no temporary file is left."""
    target = tmp_path / "out.bin"
    target.write_bytes(old)
    k = data.draw(st.integers(0, len(new)), label="k")
    with pytest.raises(OSError, match="No space"):
        with fileio.atomic_writer(target, "wb") as fh:
            fh.write(new[:k])
            raise OSError(errno.ENOSPC, "No space left on device")
    assert target.read_bytes() == old
    assert _leftovers(tmp_path) == []


@_SETTINGS
@given(old=st.binary(max_size=3000), new=st.binary(min_size=1, max_size=3000), data=st.data())
def test_a_real_write_error_at_any_byte_keeps_the_old_file(tmp_path, old, new, data):
    """The kernel refuses the write past byte k (RLIMIT_FSIZE: EFBIG, as a full disk gives ENOSPC): the old file
    is intact and no temporary file is left; with room for all of it, the new content is there exactly."""
    target = tmp_path / "out.bin"
    target.write_bytes(old)
    k = data.draw(st.integers(0, len(new)), label="k")
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (k, hard))
    try:
        err = None
        try:
            fileio.atomic_write_bytes(target, new)
        except OSError as exc:
            err = exc
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, handler)
    if k < len(new):
        assert err is not None and err.errno == errno.EFBIG
        assert target.read_bytes() == old
    else:
        assert err is None and target.read_bytes() == new
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("step", ["fsync", "replace", "fchmod"])
def test_a_failing_fsync_or_rename_keeps_the_old_file(tmp_path, monkeypatch, step):
    target = tmp_path / "a.txt"
    target.write_text("old content\n")

    def boom(*a, **k):
        raise OSError(errno.EIO, f"{step} failed")

    monkeypatch.setattr(fileio.os, step, boom)
    with pytest.raises(OSError, match=f"{step} failed"):
        fileio.atomic_write_text(target, "new content that is longer\n")
    monkeypatch.undo()
    assert target.read_text() == "old content\n"
    assert _leftovers(tmp_path) == []


def test_a_keyboard_interrupt_mid_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "a.csv"
    target.write_text("x\n1\n")
    with pytest.raises(KeyboardInterrupt):
        with fileio.atomic_writer(target, newline="") as fh:
            fh.write("x\n2\n")
            raise KeyboardInterrupt
    assert target.read_text() == "x\n1\n" and _leftovers(tmp_path) == []


def test_a_new_file_gets_open_permissions_and_a_replaced_file_keeps_its_own(tmp_path):
    mask = os.umask(0o022)
    try:
        new = fileio.atomic_write_text(tmp_path / "new.txt", "a")
        assert (new.stat().st_mode & 0o777) == 0o644
        old = tmp_path / "old.txt"
        old.write_text("a")
        old.chmod(0o600)
        fileio.atomic_write_text(old, "b")
        assert (old.stat().st_mode & 0o777) == 0o600 and old.read_text() == "b"
    finally:
        os.umask(mask)


def test_a_missing_folder_is_named(tmp_path):
    with pytest.raises(FileNotFoundError) as info:
        fileio.atomic_write_text(tmp_path / "nodir" / "sub" / "out.csv", "x")
    assert f"the folder {tmp_path / 'nodir' / 'sub'} does not exist" in str(info.value)
    assert not (tmp_path / "nodir").exists()


def test_a_streamed_figure_and_table_equal_the_direct_writes(tmp_path):
    """Writing through the atomic writer gives the same bytes as writing to the path directly."""
    import pandas as pd

    from trainlib.plots import pyplot, save

    df = pd.DataFrame({"a": [1.5, 2.25], "b": ["x", "y,z"]})
    df.to_csv(tmp_path / "direct.csv", index=False)
    with fileio.atomic_writer(tmp_path / "atomic.csv", newline="") as fh:
        df.to_csv(fh, index=False)
    assert (tmp_path / "direct.csv").read_bytes() == (tmp_path / "atomic.csv").read_bytes()
    plt = pyplot()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    fig.savefig(tmp_path / "direct.png", dpi=50, metadata={"Software": None})
    save(fig, tmp_path / "atomic.png", dpi=50, metadata={"Software": None})
    assert (tmp_path / "direct.png").read_bytes() == (tmp_path / "atomic.png").read_bytes()
    assert _leftovers(tmp_path) == []


def test_a_forced_overwrite_that_fails_keeps_the_old_file(tmp_path, monkeypatch, capsys):
    """calibrate --save F --force on a disk that fails mid-write: exit 2, one line, the old F intact."""
    target = tmp_path / "cal.json"
    target.write_text('{"old": true}\n')
    real = fileio.os.fsync

    def full(fd):
        if os.fstat(fd).st_size > 0 and not os.path.isdir(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd)

    monkeypatch.setattr(fileio.os, "fsync", full)
    rc = cli_main(["calibrate", "--save", str(target), "--force"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "No space left on device" in err
    assert target.read_text() == '{"old": true}\n' and _leftovers(tmp_path) == []


# ---------------------------------------------------------------------------
# B. a route folder's files stay inside it
# ---------------------------------------------------------------------------

_SECRET = "root:x:0:0:SECRET-FIRST-LINE"


def _route_folder(tmp_path: Path, points: str) -> Path:
    import json

    d = tmp_path / "route"
    d.mkdir()
    (d / "points.csv").write_text("lat,lon,elevation_m\n54.0,23.0,100\n54.0,23.1,101\n54.0,23.2,102\n")
    (d / "route.json").write_text(json.dumps({"points": points}))
    outside = tmp_path / "outside.csv"
    outside.write_text(_SECRET + "\n1,2\n")
    return d


@pytest.mark.parametrize("how", ["dotdot", "absolute", "symlink", "symlink_dir", "loop"])
def test_b_route_folder_refuses_files_outside_it(tmp_path, capsys, how):
    from trainlib.readers import read_route

    d = _route_folder(tmp_path, "points.csv")
    outside = tmp_path / "outside.csv"
    name = {"dotdot": "../outside.csv", "absolute": str(outside), "symlink": "link.csv",
            "symlink_dir": "sub/outside.csv", "loop": "loop.csv"}[how]
    if how == "symlink":
        (d / "link.csv").symlink_to(outside)
    elif how == "symlink_dir":
        (d / "sub").symlink_to(tmp_path)
    elif how == "loop":
        (d / "loop.csv").symlink_to(d / "loop.csv")
    import json

    (d / "route.json").write_text(json.dumps({"points": name}))
    with pytest.raises(ValueError) as info:
        read_route(d)
    msg = str(info.value)
    assert "route.json: field 'points'" in msg and "SECRET" not in msg and "\n" not in msg
    assert ("symbolic link loop" in msg) if how == "loop" else ("outside the folder" in msg)
    rc = cli_main(["route", "--route", str(d)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "SECRET" not in err and "route.json" in err


def test_b_a_link_inside_the_folder_is_followed(tmp_path):
    """A symbolic link to another file of the same folder is inside it: read as the file itself."""
    from trainlib.readers import read_route

    d = _route_folder(tmp_path, "alias.csv")
    (d / "alias.csv").symlink_to(d / "points.csv")
    linked = read_route(d)
    (d / "route.json").write_text('{"points": "points.csv"}')
    direct = read_route(d)
    assert linked.distance_m.tolist() == direct.distance_m.tolist()


# ---------------------------------------------------------------------------
# C. messages that say what and where
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["fifo", "loop", "broken", "device"])
def test_c_a_path_that_is_not_a_file_says_what_it_is(tmp_path, capsys, kind):
    p = tmp_path / "route.csv"
    if kind == "fifo":
        os.mkfifo(p)
    elif kind == "loop":
        p.symlink_to(p)
    elif kind == "broken":
        p.symlink_to(tmp_path / "gone.csv")
    else:
        p = Path("/dev/zero")
    words = {"fifo": "a named pipe (FIFO), not a file", "loop": "a symbolic link loop, not a file",
             "broken": "a broken symbolic link, not a file", "device": "a device, not a file"}[kind]
    for argv in (["route", "--route", str(p)], ["calibrate", "--recording", str(p)]):
        rc = cli_main(argv)                 # a FIFO is never opened: this would block
        err = capsys.readouterr().err
        assert rc == 2 and err == f"error: {p}: {words}\n", err


def test_c_calibrate_names_rows_as_the_route_reader_does(tmp_path, capsys):
    """A bad value on file line 5 (a blank line above it): both readers say 'line 5 (data row 3)'."""
    rec = tmp_path / "rec.csv"
    rec.write_text("distance_m,speed_mps,power_kw,braking\n0,10,800,0\n\n400,11,800,0\n800,x,600,0\n")
    pts = tmp_path / "pts.csv"
    pts.write_text("lat,lon,elevation_m\n54.0,23.0,100\n\n54.0,23.1,101\n54.0,23.2,x\n")
    assert cli_main(["calibrate", "--recording", str(rec)]) == 2
    err_rec = capsys.readouterr().err
    assert cli_main(["route", "--route", str(pts)]) == 2
    err_pts = capsys.readouterr().err
    assert "line 5 (data row 3): speed_mps 'x' is not a finite number" in err_rec
    assert "line 5 (data row 3)" in err_pts


def _policy_copy(tmp_path: Path) -> Path:
    import shutil

    d = tmp_path / "policy"
    shutil.copytree(REPO / "models" / "general", d)
    return d


def _rehash(d: Path) -> None:
    import hashlib
    import json

    info = json.loads((d / "training.json").read_text())
    info["sha256_policy_pt"] = hashlib.sha256((d / "policy.pt").read_bytes()).hexdigest()
    (d / "training.json").write_text(json.dumps(info))


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo PWNED > /dev/null",))


def test_c_a_foreign_pickle_in_a_policy_folder_is_refused_in_one_line(tmp_path, capsys):
    import pickle

    d = _policy_copy(tmp_path)
    (d / "policy.pt").write_bytes(pickle.dumps(_Evil()))
    _rehash(d)                                  # the sha256 matches: only the content can tell
    assert cli_main(["drive", "--policy", str(d)]) == 2
    err = capsys.readouterr().err
    assert err == f"error: {d / 'policy.pt'}: not a policy written by trainlib (it holds Python objects other " \
                  f"than tensors and plain containers); refused\n"
    assert "weights_only" not in err


def test_c_a_bad_value_in_a_policy_config_names_the_file(tmp_path, capsys):
    import json

    d = _policy_copy(tmp_path)
    cfg = json.loads((d / "config.json").read_text())
    cfg["params"]["mass_kg"] = -5
    (d / "config.json").write_text(json.dumps(cfg))
    assert cli_main(["drive", "--policy", str(d)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {d / 'config.json'}: TrainParams.mass_kg must be") and err.count("\n") == 1


def test_c_a_bad_value_in_a_run_config_names_the_file():
    from trainlib import training

    d = training.load_config(REPO / "configs" / "final_shielded.toml").to_dict()
    for table, key, bad in (("env", "t_max_s", -1.0), ("params", "mass_kg", -5.0), (None, "gamma", 2.0)):
        dd = {**d, table: {**d[table], key: bad}} if table else {**d, key: bad}
        with pytest.raises(ValueError, match=rf"^RUN/config\.json: \w+\.{key} must"):
            training.TrainConfig.from_dict(dd, source="RUN/config.json")


def test_c_main_episodes_zero_names_the_option(capsys):
    assert cli_main(["main", "--episodes", "0"]) == 2
    assert capsys.readouterr().err == "error: --episodes must be a positive integer, got 0\n"


def test_c_a_stdout_that_cannot_encode_the_result_is_named(tmp_path):
    """A route named with a non-ASCII character, printed to an ASCII stdout: one line saying it is stdout."""
    import json
    import subprocess
    import sys

    d = _route_folder(tmp_path, "points.csv")
    (d / "route.json").write_text(json.dumps({"points": "points.csv", "name": "Kaunas\u2013Vilnius"}))
    r = subprocess.run([sys.executable, "-m", "trainlib", "route", "--route", str(d), "--sigma", "none"],
                       capture_output=True, text=True, env={**os.environ, "PYTHONIOENCODING": "ascii"}, cwd=REPO)
    assert r.returncode == 2
    assert r.stderr == "error: the standard output (encoding ascii) cannot print '\\u2013' (U+2013) of the result; " \
                       "set PYTHONIOENCODING=utf-8 or redirect it to a file with that encoding\n"


def test_c_an_output_in_a_missing_folder_is_named(tmp_path, capsys):
    out = tmp_path / "nodir" / "sub" / "out.png"
    assert cli_main(["simulate", "--plot", str(out)]) == 2
    assert capsys.readouterr().err == f"error: --plot {out}: the folder {out.parent} does not exist\n"


# ---------------------------------------------------------------------------
# D. a stall at the 0.1 m/s floor is no trip
# ---------------------------------------------------------------------------

def _hill_route():
    import numpy as np

    from trainlib.route import RawRoute, SpeedZone, build_route

    x = np.arange(0, 12001, 100.0)
    h = 100 + 25 * np.sin(2 * np.pi * x / 8000) + 5 * np.sin(2 * np.pi * x / 3000)
    return build_route(RawRoute("hill", "test", x, h, zones=(SpeedZone(5000, 7000, 50.0),)), sigma_m=300)


def test_d_the_optimum_is_the_least_energy_schedule_that_does_not_stall():
    """Brute force over all 9^4 schedules, each fully simulated: with a loose target the least-energy schedule
    stalls; solve returns the least-energy one that does not (and the stall only with allow_stall=True)."""
    import numpy as np

    from trainlib.optimal import SolverConfig, _schedule_levels, schedule_outcomes, solve
    from trainlib.physics import TrainParams, simulate

    route, params = _hill_route(), TrainParams()
    b = np.linspace(0, route.length_m, 5)
    energy_j, t_s = schedule_outcomes(route, b, params)
    steps = route.steps(b)
    lv = _schedule_levels(np.arange(energy_j.size), 4, params.n_levels)
    v = simulate(params.v_floor_mps, params.power_levels_w[lv][:, steps.segment_index], steps.ds_m, steps.dh_m,
                 np.minimum(steps.vmax_mps, params.max_speed_mps), params).v_mps[:, 1:]
    floor_m = ((v <= params.v_floor_mps * (1 + 1e-12)) * steps.ds_m).sum(axis=1)
    exact = SolverConfig(bucket_speed_mps=0.0, bucket_time_s=0.0, prune_slack_rel=1e-3)
    checked = 0
    for t_max in (3000.0, 1e5, 1e7):
        ok = t_s <= t_max
        e_moving = energy_j[ok & (floor_m == 0)].min() / 3.6e6
        e_any = energy_j[ok].min() / 3.6e6
        res = solve(route, b, params, t_max, config=exact, progress=False)
        assert res.energy_kwh == pytest.approx(e_moving, rel=1e-9) and res.meta["floor_m"] == 0.0
        assert res.trip.floor_m == 0.0 and res.arrival_s <= t_max
        stall = solve(route, b, params, t_max, config=exact, progress=False, allow_stall=True)
        assert stall.energy_kwh == pytest.approx(e_any, rel=1e-9)
        checked += e_any < e_moving
        if e_any < e_moving:
            assert stall.meta["floor_m"] > 0 and stall.trip.floor_m == stall.meta["floor_m"]
    assert checked >= 2                          # the loose targets do make the plain least energy stall


def test_d_baselines_do_not_count_a_stall_as_on_time(capsys):
    from trainlib import baselines
    from trainlib.physics import TrainParams

    route, params = _hill_route(), TrainParams()
    best = baselines.best_constant_on_time(route, params, 1e7, fine_kw=5.0)
    zero = best["levels"][0]
    assert zero["on_time"] and zero["floor_m"] > 0 and baselines.stalls(zero)
    assert best["lowest_level"]["power_kw"] > 0 and best["lowest_level"]["floor_m"] == 0
    # the lowest 5-kW step that does not stall, checked against each lower step's full trip
    lo = best["lowest_fine"]["power_kw"]
    assert baselines.constant_power(route, lo, params, 1e7)["floor_m"] == 0
    assert baselines.constant_power(route, lo - 5.0, params, 1e7)["floor_m"] > 0
    assert best["stalling_below_kw"] == lo


def test_d_the_cli_flags_a_stall_in_one_line(capsys):
    assert cli_main(["simulate", "--power-kw", "0", "--t-max", "2e6"]) == 0
    out = capsys.readouterr().out
    assert sum("stalls" in line for line in out.splitlines()) == 1
    assert cli_main(["baselines", "--t-max", "2e6", "--json"]) == 0
    import json

    res = json.loads(capsys.readouterr().out)
    assert res["lowest_level_on_time"]["power_kw"] > 0 and res["constant_levels"][0]["floor_m"] > 0


# ---------------------------------------------------------------------------
# F. a gap where the optimum needs 0 kWh; Ctrl-C
# ---------------------------------------------------------------------------

def test_f_gap_where_the_optimum_needs_no_energy():
    from trainlib.general_training import format_drive
    from trainlib.optimal import gap_fields, gap_pct

    assert gap_pct(103.0, 100.0) == 100.0 * (103.0 / 100.0 - 1.0)
    assert gap_pct(0.0, 0.0) == 0.0 and gap_pct(5.0, 0.0) is None
    g = gap_fields(5.0, 0.0)
    assert g["gap_kwh"] == 5.0 and g["gap_pct"] is None and "0 kWh" in g["gap_reason"]
    out = {"segments": [{"start_km": 0.0, "end_km": 1.0, "power_kw": 200.0}], "optimum_levels_kw": [0.0],
           "route": "r", "t_max_s": 100.0, "mass_t": 1750.0, "from_km": 0.0, "start_speed_kmh": 40.0,
           "elapsed_s": 0.0, "feasible": True, "energy_kwh": 5.0, "arrival_s": 90.0, "on_time": True, "floor_m": 0.0,
           "slack_scale": 1.0, "mass_scale": 1.0, "grade_scale": 1.0, "search_ms": 0.0, "policy_energy_kwh": 5.0,
           "optimum_energy_kwh": 0.0, "optimum_arrival_s": 95.0, "decision_ms": 1.0, "network_ms": 1.0, **g}
    assert "gap +5.0 kWh (the optimum needs 0 kWh: no percentage)" in format_drive(out)


def test_f_a_late_replan_whose_optimum_coasts_to_the_end(capsys):
    """The issue's case: the optimum from km 30.5 needs 0 kWh; drive ends normally with a defined gap."""
    import json

    argv = ["drive", "--route", str(REPO / "data" / "ttobench" / "tracks" / "CH_Fribourg_Bern.json"), "--t-max",
            "1700", "--from-km", "30.5", "--speed-kmh", "40", "--elapsed-s", "1550", "--json"]
    assert cli_main(argv) == 0
    res = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert res["optimum_energy_kwh"] == 0.0 and res["gap_kwh"] == res["energy_kwh"] - 0.0
    assert (res["gap_pct"] is None) == (res["energy_kwh"] > 0)


def _sigint_when(proc, ready, timeout=300.0):
    import subprocess
    import time

    t0 = time.time()
    while not ready() and proc.poll() is None and time.time() - t0 < timeout:
        time.sleep(0.05)
    assert proc.poll() is None, "the process ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    return proc.returncode, err


def test_f_ctrl_c_in_train_keeps_the_checkpoint_and_says_how_to_resume(tmp_path):
    import shlex
    import subprocess
    import sys

    from test_run_folders import tiny_toml

    cfg = tiny_toml(tmp_path, episodes=100000)
    out = tmp_path / "run"
    argv = ["train", str(cfg), "--out", str(out), "--no-figures"]
    proc = subprocess.Popen([sys.executable, "-m", "trainlib", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)
    rc, err = _sigint_when(proc, lambda: (out / "checkpoint.pt").exists())
    assert rc == 130, err
    lines = [x for x in err.splitlines() if x.strip() and not x.startswith("train")]
    assert lines == [f"interrupted: kept the last checkpoint {out / 'checkpoint.pt'}; continue with: python -m "
                     f"trainlib {shlex.join(argv + ['--resume'])}"], err
    assert "Traceback" not in err and _leftovers(out) == []
    import torch

    ck = torch.load(out / "checkpoint.pt", weights_only=True)          # whole, not partial
    assert ck["next_episode"] > 0 if "next_episode" in ck else ck


def test_f_ctrl_c_in_drive_writes_nothing(tmp_path):
    import subprocess
    import sys
    import time

    csv = tmp_path / "advice.csv"
    proc = subprocess.Popen([sys.executable, "-m", "trainlib", "drive", "--t-max", "15000", "--csv", str(csv)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)
    t0 = time.time()
    rc, err = _sigint_when(proc, lambda: time.time() - t0 > 6.0)   # inside the planning (it takes longer)
    assert rc == 130 and err == f"interrupted: nothing written (--csv {csv} is written only once the advice is " \
                                f"complete)\n", err
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------
# E. bounded reads; the optimum's repair in O(n) with the same moves
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["huge", "fifo", "endless"])
def test_e_a_policy_file_larger_than_any_model_is_not_read(tmp_path, capsys, kind):
    d = _policy_copy(tmp_path)
    (d / "policy.pt").unlink()
    if kind == "huge":                                   # sparse: no disk used, 300 MiB to a reader
        with open(d / "policy.pt", "wb") as fh:
            fh.truncate(fileio.MAX_MODEL_BYTES + 1)
    elif kind == "fifo":
        os.mkfifo(d / "policy.pt")
    else:
        (d / "policy.pt").symlink_to("/dev/zero")
    assert cli_main(["drive", "--policy", str(d), "--t-max", "15000"]) == 2
    err = capsys.readouterr().err
    want = {"huge": "MiB is larger than any policy trainlib writes (256 MiB at most); not read",
            "fifo": "a named pipe (FIFO), not a file", "endless": "a device, not a file"}[kind]
    assert err.startswith(f"error: {d / 'policy.pt'}: ") and want in err and err.count("\n") == 1


def test_e_sha256_in_chunks_equals_hashlib(tmp_path):
    import hashlib

    data = os.urandom(3 * 2 ** 20 + 17)
    p = tmp_path / "f.bin"
    p.write_bytes(data)
    assert fileio.sha256_file(p) == hashlib.sha256(data).hexdigest()
    with pytest.raises(ValueError, match="larger than any file"):
        fileio.sha256_file(p, max_bytes=2 ** 20)


class _Plain:
    """A Problem seen through ``n``, ``n_levels`` and ``simulate_many`` only: local_improve's plain path, every
    move simulated over the whole route (the reference)."""

    def __init__(self, problem):
        self.n, self.n_levels, self.simulate_many = problem.n, problem.n_levels, problem.simulate_many


def test_e_local_repair_takes_the_moves_full_re_simulation_takes():
    import numpy as np

    from trainlib import generator, optimal, segmentation
    from trainlib.physics import TrainParams

    params = TrainParams()
    rng = np.random.default_rng(3)
    for seed, length_km, slack in ((11, 60.0, 0.2), (12, 150.0, 0.5), (13, 250.0, 0.1)):
        route = generator.generate_route(seed, length_km=length_km)
        inst = generator.make_instance(route, slack, 1.0, params)
        b = segmentation.segment(route, "combined").boundaries_m
        problem = optimal.Problem(route, b, params)
        start = np.full(problem.n, 6)
        start[rng.choice(problem.n, problem.n // 3, replace=False)] = 8
        fast = optimal.local_improve(problem, start, inst.t_max_s)
        full = optimal.local_improve(_Plain(problem), start, inst.t_max_s)
        assert np.array_equal(fast[0], full[0]) and fast[1:] == full[1:]
        assert fast[3] >= 2                                      # several rounds of moves were taken
        # the windowed outcomes agree with full re-simulation to rounding
        cand = np.repeat(fast[0][None], 6, axis=0)
        cand[np.arange(6), rng.choice(problem.n, 6, replace=False)] = rng.integers(0, 9, 6)
        E, T = optimal._move_outcomes(problem, fast[0], cand)
        f = problem.simulate_many(cand)
        np.testing.assert_allclose(E, f.energy_j, rtol=1e-11)
        np.testing.assert_allclose(T, f.t_s, rtol=1e-11)


def test_c_drive_csv_in_a_missing_folder_is_refused_before_the_work(tmp_path, capsys):
    out = tmp_path / "nodir" / "sub" / "out.csv"
    assert cli_main(["drive", "--t-max", "15000", "--csv", str(out)]) == 2
    assert capsys.readouterr().err == f"error: --csv {out}: the folder {out.parent} does not exist\n"
