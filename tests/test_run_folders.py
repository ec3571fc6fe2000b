"""Run folders (issue 11): written once, under a lock, atomically; a run records what it was trained on.

Independent truths: the bytes of the files before and after a refused command, torch.equal on the
weights of an uninterrupted run, and the route file's own text (heights tripled by the test).
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from trainlib import training
from trainlib.cli import main as cli
from trainlib.env import EnvConfig
from trainlib.segmentation import SegmentationConfig
from trainlib.training import TrainConfig, load_run, train

REPO = Path(__file__).resolve().parents[1]
LAT = [54.0 + 0.006 * k for k in range(21)]                       # a 13.3 km meridian
HEIGHTS = [100 + 10 * math.sin(k / 3) for k in range(21)]


def write_route(path: Path, factor: float = 1.0) -> Path:
    path.write_text("lat,lon,elevation_m\n" + "".join(f"{a},24.0,{factor * h}\n" for a, h in zip(LAT, HEIGHTS)))
    return path


def tiny_toml(tmp_path: Path, episodes: int = 8) -> Path:
    write_route(tmp_path / "route.csv")
    p = tmp_path / "tiny.toml"
    p.write_text(f"""name = "tiny"
route = "route.csv"
route_sigma_m = 0.0
episodes = {episodes}
batch_size = 16
buffer_size = 64
eval_every = 4
checkpoint_every = 4
[env]
t_max_s = 1000.0
segmentation = "fixed"
segment_length_m = 2000.0
lookahead = "fractional"
reward = "energy"
""")
    return p


def one_line_error(capsys, argv, *parts) -> str:
    rc = cli(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("error:"), err
    for p in parts:
        assert str(p) in err, (p, err)
    return err


def snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def finished_template(tmp_path_factory):
    """One finished tiny run (config, route and run folder), trained once by the real CLI for the module."""
    folder = tmp_path_factory.mktemp("finished")
    cfg = tiny_toml(folder)
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert cli(["train", str(cfg), "--out", str(folder / "run")]) == 0
    return folder


@pytest.fixture()
def finished(finished_template, tmp_path):
    """A fresh copy of the finished run for each test (tests damage it; the copy still reads the template's
    route file, which no test changes)."""
    shutil.copytree(finished_template, tmp_path, dirs_exist_ok=True)
    return tmp_path / "tiny.toml", tmp_path / "run"


def test_train_refuses_a_finished_run_and_overwrite_replaces_it_whole(finished, capsys):
    cfg, run = finished
    assert (run / "figures" / "loss_reward.png").exists() and (run / "figures" / "trip.png").exists()
    before = snapshot(run)
    one_line_error(capsys, ["train", str(cfg), "--out", str(run), "--seed", "5"], run, "already holds a run",
                   "--resume", "--overwrite")
    assert snapshot(run) == before                                   # nothing touched
    assert cli(["train", str(cfg), "--out", str(run), "--seed", "5", "--overwrite", "--no-figures"]) == 0
    capsys.readouterr()
    assert json.loads((run / "config.json").read_text())["seed"] == 5
    assert load_run(run).config.seed == 5                            # a whole run: its files belong together
    assert not (run / "figures").exists()                           # the old run's figures went with it
    assert not [p for p in run.iterdir() if p.name.endswith(".tmp")]  # no temporary file left behind


def test_train_out_file_and_resume_exclusive(finished, capsys):
    cfg, run = finished
    one_line_error(capsys, ["train", str(cfg), "--out", str(cfg)], cfg, "not a folder")
    one_line_error(capsys, ["train", str(cfg), "--out", str(run), "--resume", "--overwrite"], "exclude each other")


def test_episodes_below_eval_every_fail_before_training(tmp_path, capsys):
    cfg = tiny_toml(tmp_path)
    one_line_error(capsys, ["train", str(cfg), "--episodes", "3", "--out", str(tmp_path / "r")],
                   "--episodes 3 gives no evaluation", "every 4 episodes")
    assert not (tmp_path / "r").exists()
    one_line_error(capsys, ["train", str(cfg), "--seed", "-1", "--out", str(tmp_path / "r")], "--seed must be")


def test_train_route_t_max_mass_overrides(tmp_path, capsys):
    cfg = tiny_toml(tmp_path)
    other = write_route(tmp_path / "other.csv", factor=2.0)
    run = tmp_path / "r"
    assert cli(["train", str(cfg), "--route", str(other), "--t-max", "900", "--mass-t", "1600",
                "--out", str(run), "--no-figures"]) == 0
    capsys.readouterr()
    assert not (run / "figures").exists() and (run / "model.pt").exists()   # --no-figures: the run, no figures
    d = json.loads((run / "config.json").read_text())
    assert (d["route"], d["env"]["t_max_s"], d["params"]["mass_kg"]) == (str(other.resolve()), 900.0, 1.6e6)
    one_line_error(capsys, ["train", str(cfg), "--t-max", "100", "--out", str(tmp_path / "r2")],
                   "below the fastest trip", "no schedule can be on time")
    one_line_error(capsys, ["train", str(cfg), "--mass-t", "0", "--out", str(tmp_path / "r3")], "--mass-t")


def test_evaluate_refuses_a_changed_route(tmp_path, capsys):
    cfg = tiny_toml(tmp_path)                           # its own run: the run records its route's absolute path
    run = tmp_path / "run"
    assert cli(["train", str(cfg), "--out", str(run)]) == 0
    assert cli(["evaluate", str(run), "--json"]) == 0
    capsys.readouterr()
    write_route(cfg.parent / "route.csv", factor=3.0)                 # the "tripled heights"
    one_line_error(capsys, ["evaluate", str(run)], run, "differs from the one this run was trained on",
                   "heights changed")
    one_line_error(capsys, ["recommend", str(run), "--no-optimum"], "heights changed")
    write_route(cfg.parent / "route.csv")
    assert cli(["evaluate", str(run)]) == 0


def test_evaluate_refuses_boundaries_that_do_not_match_the_model(finished, capsys):
    _, run = finished
    b = np.loadtxt(run / "boundaries.csv", skiprows=1)
    (run / "boundaries.csv").write_text(f"boundary_m\n0\n{b[-1] / 2}\n{b[-1]}\n")
    one_line_error(capsys, ["evaluate", str(run)], "boundaries.csv", "sha256 differs")
    summary = json.loads((run / "summary.json").read_text())
    del summary["files_sha256"]                                       # a run from before the fingerprints
    (run / "summary.json").write_text(json.dumps(summary))
    one_line_error(capsys, ["evaluate", str(run)], "boundaries.csv: holds 2 segments", "trained on 7")


def test_mixed_folder_and_damaged_files_are_refused(finished, capsys):
    cfg, run = finished
    other = run.parent / "other"
    assert cli(["train", str(cfg), "--out", str(other), "--seed", "3"]) == 0
    capsys.readouterr()
    (run / "model.pt").write_bytes((other / "model.pt").read_bytes())       # a mixed folder
    one_line_error(capsys, ["evaluate", str(run)], run / "model.pt", "is not the file this run wrote")
    (run / "summary.json").unlink()                                   # no record left: torch errors still one line
    (run / "model.pt").write_bytes(b"")
    one_line_error(capsys, ["evaluate", str(run)], "model.pt: unreadable model file")
    (run / "model.pt").write_bytes((other / "model.pt").read_bytes()[:300])
    one_line_error(capsys, ["evaluate", str(run)], "model.pt: unreadable model file")
    (run / "config.json").write_text("{not json")
    one_line_error(capsys, ["evaluate", str(run)], run / "config.json", "line 1, column 2: invalid JSON")


def test_recommend_csv_never_overwrites_without_force(finished, capsys, tmp_path):
    _, run = finished
    before = (run / "config.json").read_bytes()
    one_line_error(capsys, ["recommend", str(run), "--no-optimum", "--csv", str(run / "config.json")], "exists",
                   "--force")
    one_line_error(capsys, ["recommend", str(run), "--no-optimum", "--csv", str(run / "config.json"), "--force"],
                   "one of the run's own files")
    assert (run / "config.json").read_bytes() == before
    one_line_error(capsys, ["recommend", str(run), "--no-optimum", "--csv", str(tmp_path)], "is a folder")
    out = tmp_path / "advice.csv"
    assert cli(["recommend", str(run), "--no-optimum", "--csv", str(out)]) == 0
    one_line_error(capsys, ["recommend", str(run), "--no-optimum", "--csv", str(out)], "exists")
    assert cli(["recommend", str(run), "--no-optimum", "--csv", str(out), "--force"]) == 0


def test_a_second_trainer_on_a_locked_folder_is_refused(tmp_path):
    cfg = TrainConfig(name="lock", episodes=400, batch_size=16, buffer_size=64, eval_every=4,
                      route=str(write_route(tmp_path / "route.csv")), route_sigma_m=0.0,
                      env=EnvConfig(t_max_s=1000.0, segmentation=SegmentationConfig("fixed", length_m=2000.0),
                                    lookahead="fractional", reward="energy"))
    out = tmp_path / "r"
    started, result = threading.Event(), {}

    def on_eval(episode, row, policy, env):
        if episode == 3:
            started.set()
            result["second"] = _second_trainer(cfg, out)

    train(cfg.replace(episodes=8), out, progress=False, figures=False, on_eval=on_eval)
    assert started.is_set()
    assert f"{out}: another training is writing into this folder" in result["second"]
    assert load_run(out).config.episodes == 8                        # the first run finished whole


def _second_trainer(cfg, out) -> str:
    try:
        train(cfg, out, progress=False, figures=False, overwrite=True)
    except ValueError as exc:
        return str(exc)
    return "ran"


def test_atomic_writes_use_unique_temporary_names(tmp_path, monkeypatch):
    """Two writers of one file never share a temporary name (the old fixed checkpoint.tmp)."""
    from trainlib import fileio

    names = []
    real = fileio.tempfile.mkstemp

    def spy(*a, **k):
        fd, name = real(*a, **k)
        names.append(name)
        return fd, name

    monkeypatch.setattr(fileio.tempfile, "mkstemp", spy)
    training.atomic_write_text(tmp_path / "a.json", "1")
    training.atomic_write_text(tmp_path / "a.json", "2")
    assert len(set(names)) == 2 and all(Path(n).parent == tmp_path for n in names)
    assert (tmp_path / "a.json").read_text() == "2" and sorted(os.listdir(tmp_path)) == ["a.json"]


@pytest.mark.slow
def test_cli_resume_after_a_kill_equals_an_uninterrupted_run(tmp_path, capsys):
    """``train --resume`` after SIGKILL of a training process ends with the uninterrupted run's weights."""
    import time

    cfg = tiny_toml(tmp_path, episodes=24)
    full, part = tmp_path / "full", tmp_path / "part"
    assert cli(["train", str(cfg), "--out", str(full), "--no-figures"]) == 0
    proc = subprocess.Popen([sys.executable, "-m", "trainlib", "train", str(cfg), "--out", str(part), "--no-figures"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    t0 = time.time()
    while not (part / "checkpoint.pt").exists() and proc.poll() is None and time.time() - t0 < 300:
        time.sleep(0.02)
    proc.kill()
    proc.wait()
    assert not (part / "summary.json").exists(), "the training finished before it was killed"
    capsys.readouterr()
    one_line_error(capsys, ["train", str(cfg), "--out", str(part)], "already holds a run", "--resume")
    assert cli(["train", str(cfg), "--out", str(part), "--resume", "--no-figures"]) == 0
    assert (full / "history.csv").read_text() == (part / "history.csv").read_text()
    wf, wp = torch.load(full / "model.pt", weights_only=True), torch.load(part / "model.pt", weights_only=True)
    assert all(torch.equal(wf[k], wp[k]) for k in wf)


def test_resume_names_the_differing_keys(finished):
    _, run = finished
    cfg = load_run(run).config                        # the configuration the run was trained with
    with pytest.raises(ValueError, match=r"different configuration \(differs in gamma, seed\)"):
        train(cfg.replace(gamma=0.9, seed=4), run, resume=True, progress=False, figures=False)


def test_main_from_run_leaves_the_run_and_figures_alone(finished, tmp_path, capsys):
    _, run = finished
    before = snapshot(run)
    figures = REPO / "figures"
    tracked = {p.name: p.read_bytes() for p in figures.glob("main_*.png")}
    out = tmp_path / "cmp"
    assert cli(["main", "--from-run", str(run), "--out", str(out), "--json"]) == 0
    assert snapshot(run) == before
    assert {p.name: p.read_bytes() for p in figures.glob("main_*.png")} == tracked
    assert (out / "comparison.json").exists() and (out / "figures" / "main_comparison.png").exists()
    capsys.readouterr()
    one_line_error(capsys, ["main", "--from-run", str(run), "--out", str(out)], "already holds comparison.json",
                   "--overwrite")
    one_line_error(capsys, ["main", "--from-run", str(run), "--out", str(run)], "never writes into the run")


@pytest.mark.parametrize("line, part", [
    ('gamma = "x"', "TrainConfig.gamma must be a finite number, got 'x'"),
    ("eps_max = [1]", "TrainConfig.eps_max must be a finite number, got [1]"),
    ('batch_size = "sixteen"', "TrainConfig.batch_size must be a positive integer"),
    ("seed = -1", "TrainConfig.seed must be an integer in [0, 2^32)"),
])
def test_config_values_of_the_wrong_type_name_the_key(tmp_path, capsys, line, part):
    cfg = tiny_toml(tmp_path)
    text = cfg.read_text().replace("episodes = 8\n", f"episodes = 8\n{line}\n")
    if line.startswith("batch_size"):
        text = text.replace("batch_size = 16\n", "")
    cfg.write_text(text)
    one_line_error(capsys, ["train", str(cfg), "--out", str(tmp_path / "r")], cfg, part)
