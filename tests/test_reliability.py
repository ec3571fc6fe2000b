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
