"""Training loop: config files, determinism, resume = uninterrupted, run directory, CLI."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from trainlib.env import EnvConfig
from trainlib.physics import simulate_trip
from trainlib.route import RawRoute, build_route
from trainlib.training import (TrainConfig, evaluate_run, load_config, load_run, read_history, recommend,
                               train)

REPO = Path(__file__).resolve().parents[1]

X = np.linspace(0.0, 12000.0, 25)
H = 10.0 * np.sin(X / 2000.0)
ROUTE = build_route(RawRoute("hills", "test", X, H), sigma_m=None)
B = np.arange(0.0, 12001.0, 2000.0)


def tiny_config(**kw) -> TrainConfig:
    env = EnvConfig(t_max_s=1000.0, lookahead="metadata", reward="energy", boundary_noise_m=5.0, mass_sigma=0.05)
    base = dict(name="tiny", episodes=24, batch_size=16, buffer_size=64, eval_every=4, checkpoint_every=5,
                dropout=0.2, env=env)
    base.update(kw)
    return TrainConfig(**base)


def weights(path):
    return torch.load(path, weights_only=True)


def test_same_seed_same_history_other_seed_differs(tmp_path):
    cfg = tiny_config()
    a = train(cfg, tmp_path / "a", route=ROUTE, boundaries_m=B, progress=False, figures=False)
    b = train(cfg, tmp_path / "b", route=ROUTE, boundaries_m=B, progress=False, figures=False)
    c = train(cfg.replace(seed=1), tmp_path / "c", route=ROUTE, boundaries_m=B, progress=False, figures=False)
    assert (tmp_path / "a/history.csv").read_text() == (tmp_path / "b/history.csv").read_text()
    assert (tmp_path / "a/history.csv").read_text() != (tmp_path / "c/history.csv").read_text()
    assert a["selected_episode"] == b["selected_episode"]
    wa, wb = weights(tmp_path / "a/model.pt"), weights(tmp_path / "b/model.pt")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_resume_equals_uninterrupted(tmp_path):
    cfg = tiny_config(target_update="soft", tau=0.05)
    full = train(cfg, tmp_path / "full", route=ROUTE, boundaries_m=B, progress=False, figures=False)
    part = train(cfg, tmp_path / "part", route=ROUTE, boundaries_m=B, progress=False, figures=False, stop_after=11)
    assert part["status"] == "interrupted" and part["episodes_done"] == 11
    assert not (tmp_path / "part/model.pt").exists()
    resumed = train(cfg, tmp_path / "part", route=ROUTE, boundaries_m=B, progress=False, figures=False, resume=True)
    assert (tmp_path / "full/history.csv").read_text() == (tmp_path / "part/history.csv").read_text()
    for name in ("model.pt", "last_model.pt"):
        wf, wp = weights(tmp_path / "full" / name), weights(tmp_path / "part" / name)
        assert all(torch.equal(wf[k], wp[k]) for k in wf)
    assert full["eval"]["energy_kwh"] == resumed["eval"]["energy_kwh"]
    with pytest.raises(ValueError, match="different configuration"):
        train(cfg.replace(gamma=0.9), tmp_path / "part", route=ROUTE, boundaries_m=B, progress=False, resume=True)


def test_history_schedules_and_model_selection(tmp_path):
    cfg = tiny_config(episodes=40, eps_halflives=4.0, lr_halflives=2.0)
    s = train(cfg, tmp_path / "r", route=ROUTE, boundaries_m=B, progress=False, figures=False)
    h = read_history(tmp_path / "r/history.csv")
    k = h["episode"]
    assert np.allclose(h["eps"], 2.0 ** (-k / 10.0))                      # t_half = 40 / 4
    assert np.allclose(h["alpha"], 1e-4 * 2.0 ** (-k / 20.0))
    ev = np.isfinite(h["eval_reward"])
    assert k[ev].tolist() == [3, 7, 11, 15, 19, 23, 27, 31, 35, 39]
    r = h["eval_reward"][ev]
    i = int(np.argmax(h["selection_score"][ev]))
    assert s["selected_episode"] == int(k[ev][i])
    # the saved model reproduces the selected evaluation (nominal mass, no boundary noise)
    run = load_run(tmp_path / "r", route=ROUTE)
    assert evaluate_run(run)["reward"] == pytest.approx(r[i], rel=1e-12)
    # the first learning step happens once the buffer holds a batch (16 transitions = episode 2)
    assert np.isnan(h["loss"][:2]).all() and np.isfinite(h["loss"][3:]).all()


def test_recommendation_matches_an_independent_trip(tmp_path):
    train(tiny_config(episodes=8), tmp_path / "r", route=ROUTE, boundaries_m=B, progress=False, figures=False)
    run = load_run(tmp_path / "r", route=ROUTE)
    rec = recommend(run, mass_kg=1.6e6, with_optimum=True)
    levels = np.array([r["power_kw"] for r in rec["rows"]])
    trip = simulate_trip(ROUTE, levels * 1000.0, run.config.params, boundaries_m=B, mass_kg=1.6e6)
    assert rec["arrival_s"] == pytest.approx(trip.arrival_s, rel=1e-12)
    assert rec["energy_kwh"] == pytest.approx(trip.energy_kwh, rel=1e-12)
    assert [r["end_km"] for r in rec["rows"]] == pytest.approx(B[1:] / 1000.0)
    opt = rec["optimum"]                                 # the exact optimum never uses more energy on time
    assert opt["arrival_s"] <= 1000.0 + 1e-6
    opt_trip = simulate_trip(ROUTE, np.array([r["optimal_power_kw"] for r in rec["rows"]]) * 1000.0,
                             run.config.params, boundaries_m=B, mass_kg=1.6e6)   # the optimum's column, re-driven
    assert (opt_trip.energy_kwh, opt_trip.arrival_s) == pytest.approx((opt["energy_kwh"], opt["arrival_s"]), rel=1e-9)
    if rec["arrival_s"] <= 1000.0:
        assert opt["energy_kwh"] <= rec["energy_kwh"] + 1e-9


def test_config_errors_name_file_and_key(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('episodes = 10\nbogus = 1\n')
    with pytest.raises(ValueError, match=r"bad\.toml.*'bogus'"):
        load_config(p)
    p.write_text('episodes = 10\n[env]\nreward = "energy"\nlookahed = "discrete"\n')
    with pytest.raises(ValueError, match=r"bad\.toml.*'env\.lookahed'"):
        load_config(p)
    p.write_text('episodes = -3\n')
    with pytest.raises(ValueError, match=r"bad\.toml.*episodes"):
        load_config(p)


def test_every_config_resolves_to_its_frozen_copy():
    """Each experiment file states only what it changes against its ``base``; resolved, every config of
    configs/ (and each study's base) equals the full config the files held before inheritance
    (tests/data/resolved_configs.json, written by the loader of that time from the full files)."""
    from trainlib.study import load_study_file

    frozen = json.loads((REPO / "tests/data/resolved_configs.json").read_text())
    files = sorted(p.name for p in (REPO / "configs").glob("*.toml") if not p.name.startswith("general"))
    assert files == sorted(k for k in frozen if not k.startswith("studies/"))
    from trainlib.training import RETIRED_KEYS

    for k, d in frozen.items():                   # options of that time at their thesis value, since retired
        assert all(d.pop(key) == off for key, off in RETIRED_KEYS.items()), k
    for name in files:
        got = json.loads(json.dumps(load_config(REPO / "configs" / name).to_dict(), default=float))
        assert got == frozen[name], name
    for name in sorted(k for k in frozen if k.startswith("studies/")):
        d = load_study_file(REPO / "configs" / name).base.to_dict()
        got = json.loads(json.dumps(d, default=float))
        got["route"] = got["route"] if got["route"] == "default" or isinstance(got["route"], dict) else "<path>"
        assert got == frozen[name], name
    final = load_config(REPO / "configs/final.toml")
    assert (final.episodes, final.gamma, final.env.segmentation.strategy) == (5000, 0.995, "combined")


def test_each_experiment_states_its_changes_against_its_base():
    """The diff of an experiment is the file itself: every key it states (besides its description)
    changes the resolved base, and nothing it does not state does; the chain is the thesis's loop."""
    import tomllib

    from trainlib.training import read_config_file

    def flat(d):
        out = {k: v for k, v in d.items() if k not in ("env", "params", "name", "description")}
        out.update({f"env.{k}": v for k, v in d["env"].items()})
        out.update({f"params.{k}": v for k, v in d["params"].items()})
        return out

    chain = {}
    for p in sorted((REPO / "configs").glob("*.toml")):
        raw = tomllib.loads(p.read_text())
        if p.name.startswith("general") or "base" not in raw:      # the route-general family: test_general
            continue
        chain[p.stem] = raw["base"]
        stated = {k for k in raw if k not in ("base", "env", "params", "description")}
        stated |= {f"{t}.{k}" for t in ("env", "params") for k in raw.get(t, {})}
        me = flat(load_config(p).to_dict())
        base = flat(load_config(p.parent / raw["base"]).to_dict())
        assert {k for k in me if me[k] != base[k]} == stated, p.name
    assert chain["final_shielded"] == "final_tuned.toml" and chain["final_tuned"] == "final.toml"
    assert chain["final"] == "iter4_three_stage.toml"
    assert all(chain[f"iter1_{n}"] == "baseline.toml" for n in ("boundary_noise", "equal_lengths",
                                                                 "no_regularisation", "simple_lookahead"))
    # the project's final model changes the learner and wraps the env; the reward stays the thesis's
    shielded = load_config(REPO / "configs/final_shielded.toml")
    assert (shielded.env.reward, shielded.env.energy_scale) == ("energy", 1.0)
    assert read_config_file(REPO / "configs/final_shielded.toml")["env"]["reward"] == "energy"


def test_base_chains_resolve_relative_to_the_file_and_refuse_cycles(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "root.toml").write_text('episodes = 7\nroute = "r.csv"\n[env]\nreward = "energy"\nt_max_s = 900.0\n')
    (tmp_path / "sub/mid.toml").write_text('base = "../root.toml"\ngamma = 0.5\n[env]\nt_max_s = 800.0\n')
    (tmp_path / "sub/leaf.toml").write_text('base = "mid.toml"\nseed = 3\n')
    cfg = load_config(tmp_path / "sub/leaf.toml")
    assert (cfg.name, cfg.episodes, cfg.gamma, cfg.seed) == ("leaf", 7, 0.5, 3)
    assert (cfg.env.reward, cfg.env.t_max_s) == ("energy", 800.0)        # tables merge key by key
    assert cfg.route == str((tmp_path / "r.csv").resolve())              # relative to the file stating it
    (tmp_path / "a.toml").write_text('base = "b.toml"\n')
    (tmp_path / "b.toml").write_text('base = "a.toml"\n')
    with pytest.raises(ValueError, match=r"a\.toml: .*cycle \(a\.toml -> b\.toml -> a\.toml\)"):
        load_config(tmp_path / "a.toml")
    (tmp_path / "bad.toml").write_text('base = "root.toml"\n[env]\nrewards = "energy"\n')
    with pytest.raises(ValueError, match=r"bad\.toml: unknown key 'env\.rewards'"):
        load_config(tmp_path / "bad.toml")
    (tmp_path / "badbase.toml").write_text('base = "bad.toml"\n')
    with pytest.raises(ValueError, match=r"badbase\.toml: base 'bad\.toml': .*bad\.toml: unknown key 'env\.rewards'"):
        load_config(tmp_path / "badbase.toml")
    (tmp_path / "gone.toml").write_text('base = "nowhere.toml"\n')
    with pytest.raises(ValueError, match=r"nowhere\.toml: config file not found"):
        load_config(tmp_path / "gone.toml")


def test_cli_train_evaluate_recommend(tmp_path, capsys):
    cfg = tmp_path / "small.toml"
    cfg.write_text(f"""
name = "small"
route_sigma_m = 0.0
episodes = 500
batch_size = 16
buffer_size = 64
eval_every = 5
[route]
distance_m = {X.tolist()}
elevation_m = {H.tolist()}
zones = [[4000.0, 5000.0, 50.0]]
[env]
t_max_s = 1000.0
segmentation = "fixed"
segment_length_m = 2000.0
lookahead = "fractional"
reward = "energy"
""")
    out = tmp_path / "run"
    py = [sys.executable, "-m", "trainlib"]
    r = subprocess.run(py + ["train", str(cfg), "--episodes", "15", "--seed", "2", "--out", str(out), "--json"],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["episodes"] == 15 and summary["seed"] == 2
    for name in ("config.json", "model.pt", "history.csv", "summary.json", "figures/loss_reward.png", "figures/trip.png"):
        assert (out / name).is_file(), name
    assert len((out / "history.csv").read_text().splitlines()) == 16
    # evaluate and recommend through the same command-line entry point, in-process (faster)
    from trainlib.cli import main as cli_main

    assert cli_main(["evaluate", str(out), "--mass-t", "1600", "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["mass_kg"] == 1.6e6 and len(ev["levels_kw"]) == 6
    csv_path = tmp_path / "advice.csv"
    assert cli_main(["recommend", str(out), "--csv", str(csv_path), "--no-optimum"]) == 0
    assert "arrival" in capsys.readouterr().out
    assert csv_path.read_text().splitlines()[0].startswith("segment,start_km,end_km,power_kw")
    assert cli_main(["evaluate", str(tmp_path)]) == 2
    assert "missing config.json" in capsys.readouterr().err


BEYOND = dict(double_dqn=True, n_step=3)


def test_thesis_defaults_keep_every_beyond_thesis_option_off():
    cfg = TrainConfig()
    assert (cfg.double_dqn, cfg.n_step, cfg.env.time_slack) == (False, 1, False)
    for name in ("final.toml", "baseline.toml"):
        c = load_config(REPO / "configs" / name)
        assert (c.double_dqn, c.n_step, c.env.time_slack) == (False, 1, False)
    for bad in (dict(n_step=0), dict(double_dqn=1)):
        with pytest.raises(ValueError, match=list(bad)[0]):
            tiny_config(**bad)
    # options of earlier runs: their config.json still loads at the thesis value, any other value is refused
    from trainlib.training import RETIRED_KEYS

    assert TrainConfig.from_dict(dict(RETIRED_KEYS), "old.json") == TrainConfig()
    for key, value in (("dueling", True), ("grad_clip", 5.0), ("reward_scale", 2.0), ("eps_min", 0.05), ("lr_min", 1e-5)):
        with pytest.raises(ValueError, match=f"old.json: {key} is no longer an option"):
            TrainConfig.from_dict({key: value}, "old.json")


def test_beyond_thesis_options_schedules_and_resume(tmp_path):
    cfg = tiny_config(episodes=20, eps_halflives=4.0, lr_halflives=2.0, dropout=0.0,
                      env=tiny_config().env.replace(time_slack=True), **BEYOND)
    full = train(cfg, tmp_path / "full", route=ROUTE, boundaries_m=B, progress=False, figures=False)
    h = read_history(tmp_path / "full/history.csv")
    k = h["episode"]
    assert np.allclose(h["eps"], 2.0 ** (-k / 5.0))                             # Eq. (24)
    assert np.allclose(h["alpha"], 1e-4 * 2.0 ** (-k / 10.0))                   # Eq. (30)
    assert np.isfinite(h["loss"][3:]).all()
    assert full["obs_dim"] == 11
    train(cfg, tmp_path / "part", route=ROUTE, boundaries_m=B, progress=False, figures=False, stop_after=7)
    train(cfg, tmp_path / "part", route=ROUTE, boundaries_m=B, progress=False, figures=False, resume=True)
    assert (tmp_path / "full/history.csv").read_text() == (tmp_path / "part/history.csv").read_text()
    wf, wp = weights(tmp_path / "full/model.pt"), weights(tmp_path / "part/model.pt")
    assert all(torch.equal(wf[kk], wp[kk]) for kk in wf)


@pytest.mark.parametrize("n_step", [1, 3])
def test_replay_buffer_holds_n_step_returns_of_the_episodes(tmp_path, n_step):
    """The buffer's rewards, re-derived from the logged episode rewards: with n-step returns each
    reward r_t enters the transitions t-n+1..t with weights gamma^(t - t0)."""
    gamma, eps = 0.9, 6
    cfg = tiny_config(episodes=eps, buffer_size=64, gamma=gamma, n_step=n_step, checkpoint_every=eps, dropout=0.0)
    train(cfg, tmp_path / "r", route=ROUTE, boundaries_m=B, progress=False, figures=False)
    ck = torch.load(tmp_path / "r/checkpoint.pt", weights_only=True)
    buf = ck["buffer"]
    h = read_history(tmp_path / "r/history.csv")
    n_seg = B.size - 1
    assert int(buf["size"]) == eps * n_seg
    rew = buf["rewards"].numpy()[: eps * n_seg].reshape(eps, n_seg).astype(float)
    # recover the per-segment rewards r_t of each episode from the n-step sums (back-substitution)
    w = np.array([[gamma ** (j - i) if 0 <= j - i < n_step else 0.0 for j in range(n_seg)] for i in range(n_seg)])
    per_step = np.linalg.solve(w, rew.T).T
    assert per_step.sum(axis=1) == pytest.approx(h["reward"], rel=1e-5, abs=1e-6)
    if n_step > 1:
        disc = buf["discounts"].numpy()[: eps * n_seg].reshape(eps, n_seg)
        k = np.minimum(n_step, n_seg - np.arange(n_seg))
        assert np.allclose(disc, gamma ** k[None, :])
        dones = buf["dones"].numpy()[: eps * n_seg].reshape(eps, n_seg)
        assert np.array_equal(dones[0], (np.arange(n_seg) + k == n_seg).astype(np.float32))


def test_selection_over_several_masses(tmp_path):
    """Beyond the thesis: Eq. (32) over the mean reward at m and m (1 +- 10 %); the logged mean is
    re-derived by evaluating the saved model at each mass, and the selected episode maximises R*."""
    from trainlib.training import selection_scores

    cfg = tiny_config(episodes=24, selection_masses=(0.9, 1.1), dropout=0.0)
    s = train(cfg, tmp_path / "r", route=ROUTE, boundaries_m=B, progress=False, figures=False)
    h = read_history(tmp_path / "r/history.csv")
    ev = np.isfinite(h["eval_reward"])
    assert np.isfinite(h["eval_reward_masses"][ev]).all() and np.isnan(h["eval_reward_masses"][~ev]).all()
    scores = selection_scores(h["eval_reward_masses"][ev], cfg.selection_window)
    i = int(np.argmax(scores))
    assert s["selected_episode"] == int(h["episode"][ev][i])
    run = load_run(tmp_path / "r", route=ROUTE)
    m0 = cfg.params.mass_kg
    mean = np.mean([evaluate_run(run, m0 * f)["reward"] for f in (1.0, 0.9, 1.1)])
    assert mean == pytest.approx(h["eval_reward_masses"][ev][i], rel=1e-12)
    assert load_run(tmp_path / "r", route=ROUTE).config.selection_masses == (0.9, 1.1)   # JSON round trip
    with pytest.raises(ValueError, match="selection_masses"):
        tiny_config(selection_masses=(0.1,))


@pytest.mark.slow
def test_main_job_smoke_runs_the_real_command(tmp_path):
    """CleanRL-style smoke test: ``python -m trainlib main`` with a tiny budget, end to end."""
    import csv

    out, figs = tmp_path / "main", tmp_path / "figs"
    res = subprocess.run([sys.executable, "-m", "trainlib", "main", "--episodes", "10", "--out", str(out),
                          "--figures", str(figs), "--json"], cwd=REPO, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:]
    cmp = json.loads((out / "comparison.json").read_text())
    assert json.loads((out / "config.json").read_text())["env"]["shield"] is True     # final_shielded.toml
    assert cmp["training"]["episodes"] == 10
    # the model's figures equal an independent trip of the recommended levels
    with open(out / "recommendation.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh)]
    run = load_run(out)
    levels = np.array([float(r["power_kw"]) for r in rows]) * 1000.0
    trip = simulate_trip(run.route, levels, run.config.params, boundaries_m=run.boundaries_m)
    assert cmp["model"]["energy_kwh"] == pytest.approx(trip.energy_kwh, rel=1e-9)
    assert cmp["model"]["arrival_s"] <= 15000.0 + 1e-6                    # the shield: never late
    assert cmp["optimum"]["energy_kwh"] <= cmp["model"]["energy_kwh"] + 1e-9
    import matplotlib.image as mpimg

    for name, size in (("main_comparison.png", (480, 960)), ("main_trip.png", (1080, 1320)),
                       ("main_loss_reward.png", (504, 1440))):
        assert mpimg.imread(figs / name).shape[:2] == size, name        # 8 x 4, 11 x 9, 12 x 4.2 in at 120 dpi


def test_comparison_figure_has_one_bar_per_strategy_with_its_energy():
    import matplotlib.pyplot as plt

    from trainlib.plots.training import plot_comparison

    cmp = {"constant_800kw": {"energy_kwh": 3453.4, "arrival_s": 15540.0},
           "best_constant_on_time": {"error": "no constant power arrives in time"},
           "model": {"energy_kwh": 3290.2, "arrival_s": 14509.0, "punishments": 0},
           "optimum": {"energy_kwh": 3156.0, "arrival_s": 14996.0}}
    fig = plot_comparison(cmp)
    ax = fig.axes[0]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["constant 800 kW", "DQN (selected)", "exact optimum"]
    assert [b.get_height() for b in ax.patches] == [3453.4, 3290.2, 3156.0]
    assert [t.get_text() for t in ax.texts] == ["3453 kWh\n15540 s", "3290 kWh\n14509 s", "3156 kWh\n14996 s"]
    assert ax.get_ylim()[1] == pytest.approx(1.2 * 3453.4)
    plt.close(fig)
