"""Optuna studies: study files, parallel workers (journal file, PostgreSQL), kill and resume, export, pruning.

Every study here is configs/studies/smoke.toml (the final model on a 12 km toy route, 16 episodes per trial)
or a variant of it written into the test's folder, so a trial takes about a second.
"""
from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
import optuna
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hst
from optuna.trial import TrialState

from trainlib import optimal, study as st
from trainlib.cli import main as cli_main
from trainlib.training import evaluate_run, load_config, load_run, read_history, train

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "configs" / "studies" / "smoke.toml"


def merged(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def smoke_dict(**changes) -> dict:
    """configs/studies/smoke.toml with ``changes`` merged in (tables merged key by key)."""
    d = tomllib.loads(SMOKE.read_text())
    d["base"] = str(REPO / "configs" / "final_shielded.toml")
    for key in ("pruner", "sampler"):                 # replaced as a whole
        if key in changes:
            d[key] = changes.pop(key)
    return merged(d, changes)


def write_study(folder: Path, name: str, **changes) -> Path:
    path = folder / f"{name}.toml"
    path.write_text(st.to_toml(smoke_dict(**changes)))
    return path


def journal_study(root: Path, name: str):
    storage = optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(root / name / "journal.log")))
    return optuna.load_study(study_name=name, storage=storage)


def check_bookkeeping(study, n_finished: int, max_extra: int) -> dict:
    """No trial lost or duplicated: numbers 0..n-1 once each, nothing left running, counts add up."""
    trials = study.get_trials()
    numbers = [t.number for t in trials]
    assert numbers == list(range(len(trials)))
    assert len({t._trial_id for t in trials}) == len(trials)
    counts = st.counted_trials(trials)
    assert counts["running"] == 0 and counts["waiting"] == 0
    assert n_finished <= counts["finished"] <= n_finished + max_extra
    assert counts["finished"] + counts["retried"] == len(trials)
    for t in trials:
        if t.state not in (TrialState.COMPLETE, TrialState.PRUNED):
            continue
        run = Path(t.user_attrs["seeds"][0]["run_dir"])
        if t.state == TrialState.COMPLETE:               # a completed trial trained to the end ...
            assert (run / "model.pt").exists()
            gaps = [r["gap_pct"] for s in t.user_attrs["seeds"] for r in s["masses"]]
            assert t.value == pytest.approx(np.mean(gaps))
        elif t.state == TrialState.PRUNED:               # ... a pruned one stopped at a report
            assert not (run / "model.pt").exists() and t.intermediate_values
    return counts


# ---------------------------------------------------------------------------
# study files
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("changes, key", [
    ({"space": {"learning_rate": {"type": "float", "low": 1e-4, "high": 1e-3}}}, "space.learning_rate"),
    ({"space": {"env": {"energy_scle": {"type": "float", "low": 0.5, "high": 2.0}}}}, "space.env.energy_scle"),
    ({"space": {"lr_max": {"type": "gaussian", "low": 1e-4, "high": 1e-3}}}, "space.lr_max.type"),
    ({"space": {"lr_max": {"type": "float", "low": 1e-3, "high": 1e-4}}}, "space.lr_max"),
    ({"space": {"lr_max": {"type": "float", "low": 0.0, "high": 1e-3, "log": True}}}, "space.lr_max"),
    ({"space": {"n_step": {"type": "int", "low": 1, "high": 6, "step": 4}}}, "space.n_step"),
    ({"space": {"n_step": {"type": "float", "low": 1.0, "high": 6.0}}}, "space.n_step"),
    ({"space": {"buffer_size": {"type": "int", "low": 8, "high": 512}}}, "space.buffer_size"),   # < batch_size
    ({"space": {"hidden": {"type": "categorical", "choices": []}}}, "space.hidden.choices"),
    ({"space": {"lr_max": {"type": "float", "low": 1e-4, "high": 1e-3, "spread": 2}}}, "space.lr_max"),
    ({"episode": 10}, "'episode'"),
    ({"overrides": {"env": {"t_max": 900.0}}}, "overrides.env.t_max"),
    ({"pruner": {"kind": "hyperband"}}, "pruner.kind"),
    ({"seeds": [0, 0]}, "'seeds'"),
])
def test_bad_study_file_refused_naming_file_and_key(tmp_path, changes, key, capsys):
    path = write_study(tmp_path, "bad", **changes)
    with pytest.raises(st.StudyFileError) as exc:
        st.load_study_file(path)
    assert str(path) in str(exc.value) and key in str(exc.value)
    # the command: one line naming file and key, exit 2, no traceback
    assert cli_main(["study", str(path), "--dir", str(tmp_path / "studies")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and key in err and "Traceback" not in err
    assert not (tmp_path / "studies").exists()


def test_study_file_parsed(tmp_path):
    spec = st.load_study_file(SMOKE)
    assert spec.name == "smoke" and spec.trials == 4 and spec.seeds == (0,) and spec.episodes == 16
    assert [k.name for k in spec.knobs] == ["lr_max", "n_step", "hidden", "env.energy_scale"]
    assert spec.base.env.t_max_s == 1000.0 and spec.base.env.shield and spec.base.batch_size == 16
    cfg = spec.trial_config({"lr_max": 1e-3, "env.energy_scale": 1.5, "hidden": 32}, 7, "x")
    assert (cfg.lr_max, cfg.env.energy_scale, cfg.hidden, cfg.seed) == (1e-3, 1.5, 32, 7)
    assert cfg.gamma == load_config(REPO / "configs" / "final_shielded.toml").gamma        # from the base


# ---------------------------------------------------------------------------
# one study shared by the export and bookkeeping tests (one worker, in this process)
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def smoke_study(tmp_path_factory):
    root = tmp_path_factory.mktemp("studies")
    spec = st.load_study_file(SMOKE)
    t0 = time.perf_counter()
    summary = st.run_study(spec, trials=4, workers=1, root=root, progress=False)
    seconds = time.perf_counter() - t0
    print(f"\nfast study (4 trials x 16 episodes, 1 worker): {seconds:.1f} s wall")
    return spec, root, summary


def test_objective_is_mean_gap_to_exact_optimum(smoke_study):
    spec, root, summary = smoke_study
    study = journal_study(root, "smoke")
    check_bookkeeping(study, 4, 0)
    best = study.best_trial
    run = load_run(best.user_attrs["seeds"][0]["run_dir"])
    gaps = []
    for f in spec.masses:                  # independent recomputation: the run's trip vs a fresh exact solve
        m = run.config.params.mass_kg * f
        ev = evaluate_run(run, m)
        opt = optimal.solve(run.route, run.boundaries_m, run.config.params, t_max_s=run.config.env.t_max_s,
                            mass_kg=m, progress=False)
        assert ev["arrival_s"] <= run.config.env.t_max_s
        gaps.append(100.0 * (ev["energy_kwh"] / opt.energy_kwh - 1.0))
    assert best.value == pytest.approx(np.mean(gaps), rel=1e-9)
    # intermediate reports: every 2nd evaluation (eval_every 2) -> steps 4, 8, 12, 16
    for t in study.get_trials():
        assert set(t.intermediate_values) <= {4, 8, 12, 16}


def test_exported_best_trains_to_the_trials_first_evaluation(smoke_study, tmp_path, capsys):
    spec, root, _ = smoke_study
    out = tmp_path / "best.toml"
    assert cli_main(["study-report", "smoke", "--dir", str(root), "--out", str(out),
                     "--figures", str(tmp_path / "fig")]) == 0
    text = capsys.readouterr().out
    assert "COMPLETE" in text and "best trial" in text
    assert sorted(p.name for p in (tmp_path / "fig").iterdir()) == [
        "study_smoke_history.png", "study_smoke_importances.png", "study_smoke_slices.png"]
    study = journal_study(root, "smoke")
    best = study.best_trial
    cfg = load_config(out)
    trial_cfg = load_run(best.user_attrs["seeds"][0]["run_dir"]).config
    assert cfg.replace(name="x") == trial_cfg.replace(name="x")
    train(cfg.replace(episodes=cfg.eval_every), tmp_path / "again", progress=False, figures=False)
    h = read_history(tmp_path / "again" / "history.csv")
    first = best.user_attrs["seeds"][0]["first_eval"]
    i = int(np.flatnonzero(np.isfinite(h["eval_reward"]))[0])
    assert (h["eval_energy_kwh"][i], h["eval_arrival_s"][i], h["eval_reward"][i]) == (
        first["energy_kwh"], first["arrival_s"], first["reward"])
    # never overwritten without being asked
    out.write_text("# mine\n")
    assert cli_main(["study-report", "smoke", "--dir", str(root), "--out", str(out),
                     "--figures", str(tmp_path / "fig")]) == 2
    assert out.read_text() == "# mine\n"


def test_same_name_other_study_file_refused(smoke_study, tmp_path):
    spec, root, _ = smoke_study
    other = st.load_study_file(write_study(tmp_path, "smoke", seeds=[0, 1]))
    with pytest.raises(ValueError, match="another study file"):
        st.run_study(other, trials=1, root=root)


def test_late_arrival_is_a_failed_trial(tmp_path):
    # without the shield and with t_max 2 % above the full-power trip, an untrained policy arrives late
    spec0 = st.load_study_file(SMOKE)
    from trainlib.training import build_config_route
    from trainlib.physics import simulate_trip

    route = build_config_route(spec0.base)
    fast = simulate_trip(route, 1.6e6, spec0.base.params).arrival_s
    path = write_study(tmp_path, "late", trials=1, episodes=4, masses=[1.0], pruner={"kind": "none"},
                       overrides={"env": {"shield": False, "t_max_s": 1.02 * fast}})
    summary = st.run_study(st.load_study_file(path), root=tmp_path / "s", progress=False)
    t = journal_study(tmp_path / "s", "late").get_trials()[0]
    run = load_run(t.user_attrs["seeds"][0]["run_dir"])
    late = [f for f in (1.0,) if evaluate_run(run, run.config.params.mass_kg * f)["arrival_s"]
            > run.config.env.t_max_s]
    assert late, "the toy set-up was meant to arrive late"
    assert t.state == TrialState.FAIL and t.value is None and len(t.user_attrs["late"]) == len(late)
    assert summary["failed"] == 1 and summary["complete"] == 0 and summary["best_value"] is None


def test_seed_study_one_trial_per_seed(tmp_path):
    from trainlib.baselines import constant_power

    base = st.load_study_file(SMOKE).base.replace(episodes=4)
    spec = st.seed_study_spec(base, [3, 5], name="seeds")
    summary = st.run_study(spec, root=tmp_path, progress=False)
    study = journal_study(tmp_path, "seeds")
    assert sorted(t.params["seed"] for t in study.get_trials()) == [3, 5] and summary["finished"] == 2
    table = st.seed_table(study).set_index("seed")
    for seed in (3, 5):
        run = load_run(tmp_path / "seeds" / "trials" / f"{int(table.loc[seed, 'trial']):05d}" / f"seed{seed}")
        assert run.config.seed == seed
        e = evaluate_run(run)["energy_kwh"]
        e800 = constant_power(run.route, 800.0, run.config.params, run.config.env.t_max_s)["energy_kwh"]
        assert table.loc[seed, "saving_vs_800kw_pct"] == pytest.approx(100.0 * (1.0 - e / e800))
        assert table.loc[seed, "reaches_target"] == (100.0 * (1.0 - e / e800) >= 4.7
                                                     and not table.loc[seed, "late"])


# ---------------------------------------------------------------------------
# parallel workers, kill and resume
# ---------------------------------------------------------------------------

@pytest.mark.slow
def test_two_workers_journal_storage(tmp_path):
    spec = st.load_study_file(write_study(tmp_path, "pair", trials=5))
    t0 = time.perf_counter()
    summary = st.run_study(spec, workers=2, root=tmp_path, progress=False)
    print(f"\ntwo workers, journal file, 5 trials: {time.perf_counter() - t0:.1f} s wall")
    study = journal_study(tmp_path, "pair")
    check_bookkeeping(study, 5, 0)
    pids = {t.user_attrs["worker"].rsplit(":", 2)[1] for t in study.get_trials()}
    assert len(pids) == 2 and str(os.getpid()) not in pids                # two worker processes ran trials
    assert summary["finished"] == st.counted_trials(study.get_trials())["finished"]


@pytest.mark.slow
def test_killed_study_continues(tmp_path):
    path = write_study(tmp_path, "killed", trials=3, episodes=24, pruner={"kind": "none"})
    spec = st.load_study_file(path)
    ctx = st._worker_context()                 # a real worker process (the one `study --workers` starts)
    proc = ctx.Process(target=st._spawned_worker, args=((spec.to_dict(), None, str(tmp_path), 3, 0, False),))
    proc.start()
    journal = tmp_path / "killed" / "journal.log"
    deadline = time.time() + 120
    before = None
    try:
        while time.time() < deadline and proc.is_alive():
            time.sleep(0.1)
            if not journal.exists():
                continue
            try:
                trials = journal_study(tmp_path, "killed").get_trials()
            except KeyError:                  # the journal file exists before the worker has written the study
                continue
            done = [t for t in trials if t.state == TrialState.COMPLETE]
            running = [t for t in trials if t.state == TrialState.RUNNING and "worker" in t.user_attrs
                       and len(t.params) == len(spec.knobs)]              # training, its parameters all drawn
            if done and running:
                os.kill(proc.pid, signal.SIGKILL)                     # mid-trial
                proc.join()
                before = trials
                break
    finally:
        if proc.is_alive():
            os.kill(proc.pid, signal.SIGKILL)
            proc.join()
    assert before is not None, "the worker never had a completed and a running trial"
    killed = next(t for t in before if t.state == TrialState.RUNNING)
    completed = {t.number: t.value for t in before if t.state == TrialState.COMPLETE}
    st.run_study(st.load_study_file(path), root=tmp_path, progress=False)          # same name: continue
    study = journal_study(tmp_path, "killed")
    counts = check_bookkeeping(study, 3, 0)
    after = {t.number: t for t in study.get_trials()}
    assert {n: after[n].value for n in completed} == completed                     # nothing lost
    assert after[killed.number].state == TrialState.FAIL and "dead_worker" in after[killed.number].user_attrs
    retry = [t for t in after.values() if t.system_attrs.get("failed_trial") == killed.number]
    assert len(retry) == 1 and retry[0].params == killed.params and retry[0].state == TrialState.COMPLETE
    assert counts["retried"] == 1 and counts["complete"] == 3


def test_retried_trial_resumes_from_the_dead_attempts_checkpoint(tmp_path):
    """A worker that died mid-training loses only the episodes after its last checkpoint: the retried
    trial copies the dead attempt's folder and resumes, and ends exactly where an uninterrupted trial ends."""
    def seed_study(name):
        d = smoke_dict(pruner={"kind": "none"}, sampler={"kind": "grid", "seed": 0})
        d.update(space={"seed": {"type": "categorical", "choices": [0]}}, trials=1)
        del d["seeds"]
        d["overrides"]["checkpoint_every"] = 4
        path = tmp_path / f"{name}.toml"
        path.write_text(st.to_toml(d))
        return st.load_study_file(path)

    whole = seed_study("whole")
    st.run_study(whole, root=tmp_path, progress=False)
    reference = journal_study(tmp_path, "whole").get_trials()[0]

    broken = seed_study("broken")                     # its first attempt trained 8 of 16 episodes, then died
    study = st.open_study(broken, None, tmp_path)
    trial = study.ask()
    dead = subprocess.Popen(["true"])                 # a process that has exited: a dead worker
    dead.wait()
    trial.set_user_attr("worker", f"{socket.gethostname()}:{dead.pid}:1")
    cfg = broken.trial_config({}, 0, "broken_t0_s0")
    train(cfg, tmp_path / "broken" / "trials" / "00000" / "seed0", stop_after=8, progress=False, figures=False)
    st.run_study(broken, root=tmp_path, progress=False)

    trials = journal_study(tmp_path, "broken").get_trials()
    assert [t.state for t in trials] == [TrialState.FAIL, TrialState.COMPLETE]
    retry = trials[1].user_attrs["seeds"][0]
    assert retry["resumed"] == {"from_trial": 0, "episode": 8}
    assert trials[1].value == reference.value                         # bit-identical continuation
    assert retry["first_eval"] == reference.user_attrs["seeds"][0]["first_eval"]
    histories = [read_history(Path(s["run_dir"]) / "history.csv") for s in (retry, reference.user_attrs["seeds"][0])]
    assert histories[0].keys() == histories[1].keys()
    for key in histories[0]:                                          # the same episodes, the same numbers
        np.testing.assert_array_equal(histories[0][key], histories[1][key], err_msg=key)


def _pg_bin() -> Path | None:
    for name in ("pg_ctl", "initdb"):
        if shutil.which(name) is None and not glob.glob(f"/usr/lib/postgresql/*/bin/{name}"):
            return None
    if shutil.which("pg_ctl"):
        return Path(shutil.which("pg_ctl")).parent
    return Path(sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"))[-1]).parent


@pytest.fixture(scope="module")
def pg_url():
    """A throwaway PostgreSQL cluster on a free port (trust authentication); its URL as a user types it."""
    if _pg_bin() is None:
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl) not found: install them to run this test "
                    "(Debian: apt-get install postgresql; .ci/run does this in CI)")
    pytest.importorskip("psycopg2", reason="pip install psycopg2-binary (the test extra) to run this test")
    bin_dir = _pg_bin()
    tmp = Path(tempfile.mkdtemp(prefix="trainlib-pg-"))
    run_as = []
    if os.geteuid() == 0:                      # initdb refuses to run as root
        shutil.chown(tmp, "postgres")
        run_as = ["runuser", "-u", "postgres", "--"]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    data = tmp / "pg"
    try:
        subprocess.run(run_as + [str(bin_dir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=trust"],
                       check=True, capture_output=True)
        subprocess.run(run_as + [str(bin_dir / "pg_ctl"), "-D", str(data), "-o",
                                 f"-p {port} -k {tmp} -c listen_addresses=127.0.0.1", "-l", str(tmp / "pg.log"),
                                 "-w", "start"], check=True, capture_output=True)
        yield f"postgresql://postgres@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run(run_as + [str(bin_dir / "pg_ctl"), "-D", str(data), "stop", "-m", "immediate"],
                       capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)


@pytest.mark.slow
def test_two_workers_postgresql(tmp_path, pg_url):
    url = pg_url
    spec = st.load_study_file(write_study(tmp_path, "pg", trials=4))
    summary = st.run_study(spec, workers=2, storage=url, root=tmp_path, progress=False)
    study = optuna.load_study(study_name="pg", storage=st.make_storage(url, tmp_path / "pg"))
    check_bookkeeping(study, 4, 0)
    pids = {t.user_attrs["worker"].rsplit(":", 2)[1] for t in study.get_trials()}
    assert len(pids) == 2
    assert not (tmp_path / "pg" / "journal.log").exists()             # the database held the study
    assert summary["finished"] == 4
    spec_back, _ = st.load_spec_from_study("pg", url, tmp_path)      # what study-report reads
    assert spec_back.identity_sha() == spec.identity_sha()
    assert len(st.trials_table(study)) == len(study.get_trials())


# ---------------------------------------------------------------------------
# the trial budget holds exactly under many workers (issue 29, fault 6)
# ---------------------------------------------------------------------------

def _draw_only(trial):
    """A trivial objective: the trial draws a parameter and trains nothing (the bookkeeping is what is tested)."""
    return trial.suggest_float("x", 0.0, 1.0)


def _die_once(trial):
    """Trial 0's first attempt kills its worker mid-trial (a dead worker); every other attempt is trivial."""
    if trial.number == 0:
        os._exit(3)
    return _draw_only(trial)


def _budget_worker(spec_dict, url, root, budget, objective, barrier=None):
    spec = st.StudySpec.from_dict(spec_dict)
    study, storage = st.connect(spec, url, root)
    lock = st.budget_lock(url, st.study_dir(spec.name, root), spec.name)
    if barrier is not None:
        barrier.wait()                                # every worker claims its first trial at the same moment
    st.claim_and_run(study, storage, spec, budget, lock, objective)


def run_budget(spec, budget: int, workers: int, root, url=None, objective=_draw_only):
    """``workers`` forked processes claim and run trivial trials of ``spec`` against one budget, then one more
    run here continues the study (as ``study`` with the same name does); returns its trials."""
    import multiprocessing as mp

    st.open_study(spec, url, root)
    ctx = mp.get_context("fork")                      # no torch in the children: a fork is safe and fast
    barrier = ctx.Barrier(workers)
    procs = [ctx.Process(target=_budget_worker, args=(spec.to_dict(), url, str(root), budget, objective, barrier))
             for _ in range(workers)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
    assert all(p.exitcode in (0, 3) for p in procs), [p.exitcode for p in procs]
    _budget_worker(spec.to_dict(), url, str(root), budget, _draw_only)
    return optuna.load_study(study_name=spec.name, storage=st.make_storage(url, st.study_dir(spec.name, root)))


def check_budget(study, budget: int, died: bool) -> None:
    trials = study.get_trials()
    counts = st.counted_trials(trials)
    assert [t.number for t in trials] == list(range(len(trials)))                     # none lost or duplicated
    assert counts["finished"] == counts["complete"] == budget                          # exactly the budget
    assert counts["running"] == counts["waiting"] == 0
    assert counts["retried"] == int(died) and len(trials) == budget + int(died)
    assert sum("failed_trial" not in t.system_attrs for t in trials) == budget         # one chain per unit


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(budget=hst.integers(1, 4), workers=hst.integers(1, 10), died=hst.booleans())
def test_trial_budget_is_exact_for_any_number_of_workers_journal(tmp_path_factory, budget, workers, died):
    root = tmp_path_factory.mktemp("budget")
    spec = st.load_study_file(SMOKE)
    study = run_budget(spec, budget, workers, root, objective=_die_once if died else _draw_only)
    check_budget(study, budget, died)


@pytest.mark.slow
def test_trial_budget_is_exact_with_many_workers_postgresql(tmp_path, pg_url):
    spec = dataclasses.replace(st.load_study_file(SMOKE), name="budget_pg")
    study = run_budget(spec, 3, 12, tmp_path, url=pg_url, objective=_die_once)
    check_budget(study, 3, True)


@pytest.mark.slow
def test_study_command_two_trials_many_workers(tmp_path, capsys):
    """The reported case: `study --trials 2 --workers W` with W far above 2 ran 3 trials."""
    workers = min(16, st.max_workers())
    path = write_study(tmp_path, "many", trials=2, episodes=4, pruner={"kind": "none"})
    assert cli_main(["study", str(path), "--workers", str(workers), "--dir", str(tmp_path / "s"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["trials"] == 2
    check_bookkeeping(journal_study(tmp_path / "s", "many"), 2, 0)
    assert len(journal_study(tmp_path / "s", "many").get_trials()) == 2
    too_many = str(st.max_workers() + 1)                                  # the documented bound, one line
    assert cli_main(["study", str(path), "--workers", too_many, "--dir", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--workers {too_many}" in err and not (tmp_path / "t").exists()


# ---------------------------------------------------------------------------
# study names stay inside the study folder (issue 29, fault 5)
# ---------------------------------------------------------------------------

def tree(folder: Path) -> list:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.mark.parametrize("name", ["..", ".", "/ABS", "a/b", "../x", "a\\b", ""])
def test_study_names_cannot_leave_the_study_folder(tmp_path, capsys, name):
    name = str(tmp_path / "abs") if name == "/ABS" else name
    studies, figs = tmp_path / "out" / "studies", tmp_path / "out" / "figures"
    studies.mkdir(parents=True)
    before = tree(tmp_path)
    for argv in (["study", str(SMOKE), "--name", name, "--dir", str(studies)],
                 ["study", str(REPO / "configs" / "final_shielded.toml"), "--seeds", "0", "--name", name,
                  "--dir", str(studies)],
                 ["study-report", name, "--dir", str(studies), "--figures", str(figs)]):
        assert cli_main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "study name" in err and "Traceback" not in err, err
    assert tree(tmp_path) == before                                        # nothing written anywhere


def test_study_folder_linked_outside_is_refused(tmp_path, capsys):
    studies, outside = tmp_path / "studies", tmp_path / "outside"
    studies.mkdir()
    outside.mkdir()
    (studies / "evil").symlink_to(outside)
    for argv in (["study", str(SMOKE), "--name", "evil", "--dir", str(studies)],
                 ["study-report", "evil", "--dir", str(studies), "--figures", str(tmp_path / "fig")]):
        assert cli_main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "outside" in err
    assert list(outside.iterdir()) == [] and not (tmp_path / "fig").exists()
