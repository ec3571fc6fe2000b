"""The route-general policy: environment, observation, shield, expert, drive, replanning, training.

Truths: exact re-simulation (``simulate_trip``, ``simulate_steps_final``), the exact optimum solved
independently, Gymnasium's ``check_env``, and observations of two routes that share what lies ahead.
"""
from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from trainlib import general, general_training as gt, generator, optimal
from trainlib.physics import TrainParams, simulate_steps_final, simulate_trip
from trainlib.readers import load_route
from trainlib.route import RawRoute, SpeedZone, build_route

REPO = Path(__file__).resolve().parents[1]
TRACK = REPO / "data" / "ttobench" / "tracks" / "CH_StGallen_Wil.json"
P = TrainParams()


@pytest.fixture(scope="module")
def course():
    r = generator.generate_route(4)                           # 84 km, 17 segments
    return general.Course.from_instance(generator.make_instance(r, 0.3, 1.0, P), P)


def test_env_passes_check_env_and_is_registered():
    env = gym.make(general.ENV_ID).unwrapped
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == env.observation_space.shape
    obs2, info2 = env.reset(seed=3)
    np.testing.assert_array_equal(obs, obs2)                  # reset(seed) draws from self.np_random
    assert info["route"] == info2["route"] and info["route"].startswith("generated-")
    seed = int(info["route"].split("-")[1])
    assert seed in generator.TRAIN_SEEDS


def test_env_with_the_shipped_training_config_passes_check_env_and_fits_the_shipped_policy():
    """The environment of configs/general_hilly_more.toml (three route families, distance windows), the
    config the shipped policy was trained with (its training.json says so), drives the shipped policy."""
    train = gt.load_config(gt.REPO_DIR / "configs" / "general_hilly_more.toml")
    shipped = gt.load_policy()
    info = json.loads((gt.SHIPPED_POLICY_DIR / "training.json").read_text())
    assert "configs/general_hilly_more.toml" in info["command"]
    assert gt.GeneralTrainConfig.from_dict(info["train_config"]) == train
    assert shipped.config == train.policy and shipped.config.members == 4
    assert sum(f.stat().st_size for f in gt.SHIPPED_POLICY_DIR.iterdir()) < 1_000_000       # the folder under 1 MB
    env = general.GeneralPowerEnv(general.GeneralEnvConfig(obs=shipped.config.obs, distribution=train.distribution))
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=5)
    assert obs.shape == (general.obs_dim(9, shipped.config.obs),)
    done = False
    while not done:
        obs, _, done, _, info = env.step(shipped.act(obs))
    assert info["time_s"] <= env.course.t_max_s                  # shielded: on time


def test_env_trip_is_on_time_and_rewards_add_up_to_the_energy():
    env = general.GeneralPowerEnv()
    rng = np.random.default_rng(0)
    for ep in range(3):
        obs, info = env.reset(seed=ep)
        total, done = 0.0, False
        while not done:
            obs, r, done, _, step = env.step(int(rng.integers(9)))
            total += r
        c = env.course
        assert step["time_s"] <= c.t_max_s                     # shielded: never late when full power is on time
        assert total == pytest.approx(-step["energy_j"] / (c.p_max_w * c.t_max_s), rel=1e-12)


def test_observation_never_reveals_the_route():
    """Two routes that agree from the train's position on give the same observation."""
    x = np.arange(0, 60_001, 50.0)
    rng = np.random.default_rng(1)
    tail = np.cumsum(rng.normal(0, 0.2, x.size))
    h_a = 100 + tail
    h_b = h_a.copy()
    cut = 20_000.0
    before = x < cut
    h_b[before] = h_a[before] + 15.0 * np.sin(3 * np.pi * x[before] / cut)   # other hills behind the train
    h_b += 250.0                                                     # and another absolute height
    zones_a = (SpeedZone(5000.0, 9000.0, 50.0), SpeedZone(30_000.0, 34_000.0, 60.0))
    zones_b = (SpeedZone(12_000.0, 15_000.0, 70.0), SpeedZone(30_000.0, 34_000.0, 60.0))
    ra = build_route(RawRoute("route-a", "test", x, h_a, zones=zones_a, needs_smoothing=False), sigma_m=None)
    rb = build_route(RawRoute("route-b", "test", x, h_b, zones=zones_b, needs_smoothing=False), sigma_m=None)
    b = np.array([0, 4000, 12_000, 20_000, 26_000, 30_000, 34_000, 40_000, 46_000, 52_000, 60_000.0])
    ca = general.Course(ra, 5000.0, P.mass_kg, P, boundaries_m=b)
    cb = general.Course(rb, 5000.0, P.mass_kg, P, boundaries_m=b)
    for cfg in (general.ObsConfig(), general.ObsConfig(windows_km=WINDOWS_KM)):
        oa, _ = general.observe(ca, 3, 15.0, 1200.0, cfg)
        ob, _ = general.observe(cb, 3, 15.0, 1200.0, cfg)
        assert oa.shape == (general.obs_dim(9, cfg),)
        np.testing.assert_allclose(oa, ob, rtol=1e-6, atol=1e-6)
        # ...while behind the cut they differ (the observation does describe the route ahead)
        assert not np.allclose(general.observe(ca, 1, 15.0, 300.0, cfg)[0],
                               general.observe(cb, 1, 15.0, 300.0, cfg)[0])


WINDOWS_KM = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0)


def test_distance_windows_hold_share_mean_slope_and_lowest_limit_of_the_route_ahead():
    """Checked against a plain evaluation on a 1 m grid of the route's own limits and heights."""
    r = generator.generate_route(7, generator.GeneratorConfig(length_km=(30.0, 30.0), zone_gap_km=0.0, zones=(6, 6),
                                                               zone_km=(0.05, 3.0)))
    c = general.Course(r, 5000.0, P.mass_kg, P)
    w = general.route_windows(c, WINDOWS_KM).reshape(c.n + 1, len(WINDOWS_KM), 3)
    edges = 1000.0 * np.concatenate([[0.0], WINDOWS_KM])
    x1 = np.arange(0.0, r.length_m, 1.0) + 0.5                     # 1 m cells, each in the step the physics drives
    cap1 = c.vmax[np.searchsorted(c.steps.x_m, x1, side="right") - 1]
    for i in (0, 1, c.n // 2, c.n - 1, c.n):
        x0 = c.boundaries_m[i]
        for k in range(len(WINDOWS_KM)):
            a, b = min(x0 + edges[k], r.length_m), min(x0 + edges[k + 1], r.length_m)
            share, slope, cap = w[i, k]
            assert share == pytest.approx((b - a) / (edges[k + 1] - edges[k]), abs=1e-12)
            if b - a > 1.0:
                assert slope * general.SLOPE_REF == pytest.approx((r.height_at(b) - r.height_at(a)) / (b - a), rel=1e-9)
                assert cap * general.V_REF_MPS == pytest.approx(cap1[(x1 > a) & (x1 < b)].min(), abs=1e-9)
            else:
                assert slope == cap == 0.0
    with pytest.raises(ValueError, match="windows_km"):
        general.ObsConfig(windows_km=(2.0, 1.0))
    cfg = general.PolicyConfig(obs=general.ObsConfig(windows_km=WINDOWS_KM))
    assert general.PolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert "windows_km" not in general.PolicyConfig().to_dict()["obs"]  # older policy configs are unchanged


def test_preview_fast_path_matches_the_plain_kernel_call(course):
    for i, v in [(0, 0.1), (5, 12.0), (course.n - 1, 20.0)]:
        pv = course.preview(i, v)
        sl = course.steps.segment(i)
        ref = simulate_steps_final(np.full(9, v), np.repeat(P.power_levels_w[:, None], sl.stop - sl.start, 1),
                                   course.steps.ds_m[sl], course.steps.dh_m[sl], course.vmax[sl], course.mass_kg,
                                   P.mu, P.cd, P.area_m2, P.v_floor_mps, P.g_mps2, P.rho_kgm3)
        np.testing.assert_array_equal(pv["v_mps"], ref.v_mps)
        np.testing.assert_array_equal(pv["energy_j"], ref.energy_j)
        exact = course.exact_full_power_after_s(i, pv["v_mps"])
        assert np.abs(exact - pv["t_full_after_s"]).max() < 5.0      # the table, well inside the shield margin


def test_shield_picks_the_lowest_level_that_is_still_on_time(course):
    c = course
    checked = 0
    for i in range(c.n):
        for t in np.linspace(0, c.t_max_s, 12):
            v = 12.0
            pv = c.preview(i, v)
            exact = t + pv["t_s"] + c.exact_full_power_after_s(i, pv["v_mps"])
            safe = np.flatnonzero(exact <= c.t_max_s)
            for a in (0, 4):
                d = c.shield(a, t, pv)
                want = [k for k in safe if k >= a]
                assert d == (want[0] if want else 8)
                checked += 1
    assert checked > 0


def test_random_policies_are_never_late_when_full_power_is_on_time():
    rng = np.random.default_rng(5)
    for k in range(6):
        inst = generator.draw_instance(rng, generator.VALIDATION_SEEDS, params=P)
        c = general.Course.from_instance(inst, P)
        res = general.drive(lambda obs: int(rng.integers(9)), c)
        assert res["on_time"], (inst.label, res["arrival_s"], inst.t_max_s)
        unshielded = general.drive(lambda obs: 0, c, shield=False)
        assert not unshielded["on_time"]                       # coasting alone would be late


def test_expert_plan_from_a_mid_route_state_equals_solving_that_rest_alone(course):
    c = course
    ex = gt.Expert(c)
    st = general.DriveState(6, 14.0, 0.35 * c.t_max_s, 0.0)
    plan = ex.plan(st)
    sub = c.subroute(6)
    ref = optimal.solve(sub, c.boundaries_m[6:] - c.boundaries_m[6], P, c.t_max_s - st.t_s, st.v_mps,
                        mass_kg=c.mass_kg, config=gt.EXPERT_SOLVER, search=False, progress=False)
    np.testing.assert_array_equal(np.asarray(P.power_levels_kw)[plan], ref.levels_kw)
    # the rest of the route is the same steps: re-simulating the plan on the whole route agrees
    res = general.drive(lambda obs, it=iter(plan): int(next(it)), c, st, shield=False)
    assert res["arrival_s"] - st.t_s == pytest.approx(ref.arrival_s, abs=1e-6)
    assert res["energy_kwh"] == pytest.approx(ref.energy_kwh, rel=1e-9)
    assert ex.plan(general.DriveState(c.n - 1, 0.1, c.t_max_s, 0.0)) is None   # no time left: infeasible


def _policy_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("models") / "tiny"
    cfg = gt.GeneralTrainConfig(name="tiny", rounds=1, first_instances=3, instances_per_round=2,
                                validation_instances=2, epochs=3, workers=1,
                                policy=general.PolicyConfig(hidden=32),
                                distribution=generator.InstanceDistribution(
                                    generator=generator.GeneratorConfig(length_km=(20.0, 40.0))))
    res = gt.train_general(cfg, out, progress=False)
    return out, res


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    return _policy_dir(tmp_path_factory)


def test_tiny_training_writes_a_loadable_policy(tiny_policy):
    out, res = tiny_policy
    assert (out / "policy.pt").stat().st_size < 1_000_000
    info = json.loads((out / "training.json").read_text())
    assert info["seed"] == 0 and info["rounds"] == 1 and info["labels"] > 0 and info["wall_s"] > 0
    assert len(info["sha256_policy_pt"]) == 64
    pol = gt.load_policy(out)
    assert pol.config.hidden == 32
    with pytest.raises(ValueError, match="already there"):
        gt.save_policy(pol, out, gt.GeneralTrainConfig(), {})
    (out / "policy.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="sha256"):
        gt.load_policy(out)


def test_same_seed_same_policy(tmp_path_factory, tiny_policy):
    out2, _ = _policy_dir(tmp_path_factory)
    first = json.loads((tiny_policy[0] / "training.json").read_text())
    second = json.loads((out2 / "training.json").read_text())
    assert first["sha256_policy_pt"] == second["sha256_policy_pt"]


def test_saved_weights_do_not_depend_on_the_process(tiny_policy, tmp_path, monkeypatch):
    """The same weights saved by another process (another pid, another temporary file name) are the
    same bytes, so a retraining with the same seed reproduces the sha256 in training.json."""
    import os

    _, res = tiny_policy
    info = {k: v for k, v in res.items() if k != "policy"}
    gt.save_policy(res["policy"], tmp_path / "a", gt.GeneralTrainConfig(), info)
    monkeypatch.setattr(os, "getpid", lambda: 4242424)
    gt.save_policy(res["policy"], tmp_path / "b", gt.GeneralTrainConfig(), info)
    assert (tmp_path / "a" / "policy.pt").read_bytes() == (tmp_path / "b" / "policy.pt").read_bytes()


class _Done:
    def __init__(self, returncode, stdout, stderr):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def _drive(args, policy_dir):
    """``python -m trainlib drive ... --json`` run in-process (the CLI's own main); the one subprocess run
    is :func:`test_drive_command_runs_as_a_program`."""
    from trainlib.cli import main

    code = main(["drive", "--policy", str(policy_dir), "--json", *args])
    out, err = _CAP.readouterr()
    return _Done(code, out, err)


_CAP = None


@pytest.fixture(autouse=True)
def _capture(capsys):
    global _CAP
    _CAP = capsys
    yield


@pytest.fixture(scope="module")
def good_policy(tiny_policy, tmp_path_factory):
    """The tiny policy, re-saved intact (the other test damages its weights)."""
    out = tmp_path_factory.mktemp("models") / "intact"
    _, res = tiny_policy
    gt.save_policy(res["policy"], out, gt.GeneralTrainConfig(), {k: v for k, v in res.items() if k != "policy"})
    return out


def test_drive_reproduces_simulate_for_the_advised_levels(good_policy):
    p = _drive(["--route", str(TRACK), "--t-max", "1400"], good_policy)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert set(out) >= {"energy_kwh", "arrival_s", "on_time", "optimum_energy_kwh", "gap_pct", "levels_kw",
                        "boundaries_m", "decision_ms"}
    route = load_route(TRACK)
    trip = simulate_trip(route, np.asarray(out["levels_kw"]) * 1000.0, P, boundaries_m=out["boundaries_m"])
    assert trip.energy_kwh == pytest.approx(out["energy_kwh"], rel=1e-9)
    assert trip.arrival_s == pytest.approx(out["arrival_s"], abs=1e-6)
    assert out["on_time"] and out["arrival_s"] <= 1400
    assert out["gap_pct"] == pytest.approx(100 * (out["energy_kwh"] / out["optimum_energy_kwh"] - 1), abs=1e-9)
    assert out["gap_pct"] > -1e-6                              # nothing beats the exact optimum
    assert "exact optimum" in p.stderr and "start_km" in p.stderr


def test_replanning_on_time_when_feasible_and_says_infeasible_otherwise(good_policy):
    route = load_route(TRACK)
    # feasible: 12 km in at 60 km/h after 600 s with t_max 1400 s
    p = _drive(["--route", str(TRACK), "--t-max", "1400", "--from-km", "12", "--speed-kmh", "60",
                "--elapsed-s", "600"], good_policy)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["feasible"] and out["on_time"] and out["arrival_s"] <= 1400
    assert out["boundaries_m"][0] == pytest.approx(12_000.0)
    # the advice re-simulated from that state
    sub_b = np.asarray(out["boundaries_m"])
    c = general.Course(route, 1400.0, P.mass_kg, P, boundaries_m=np.concatenate([[0.0], sub_b]) if sub_b[0] > 0 else sub_b)
    res = general.drive(lambda o, it=iter([P.power_levels_kw.index(k) for k in out["levels_kw"]]): next(it), c,
                        general.DriveState(1, 60 / 3.6, 600.0, 0.0), shield=False)
    assert res["arrival_s"] == pytest.approx(out["arrival_s"], abs=1e-6)
    # infeasible: far too late already
    p = _drive(["--route", str(TRACK), "--t-max", "1400", "--from-km", "12", "--speed-kmh", "30",
                "--elapsed-s", "1350"], good_policy)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert not out["feasible"] and out["optimum_energy_kwh"] is None and not out["on_time"]
    assert "infeasible" in p.stderr
    assert set(out["levels_kw"]) == {1600.0}                    # the fastest trip is the advice


@pytest.mark.parametrize("args, field", [
    (["--t-max", "-5"], "--t-max"), (["--t-max", "nan"], "--t-max"), (["--t-max", "1400", "--mass-t", "1e9"], "--mass-t"),
    (["--t-max", "1400", "--from-km", "99"], "--from-km"),
    (["--t-max", "1400", "--from-km", "5", "--speed-kmh", "500"], "--speed-kmh"),
    (["--t-max", "1400", "--rollout", "-1"], "--rollout"), (["--t-max", "1400", "--rollout", "x"], "--rollout"),
    (["--t-max", "1400", "--polish", "1.5"], "--polish"), (["--t-max", "1400", "--polish", "-2"], "--polish"),
])
def test_drive_refuses_bad_numbers_in_one_line(good_policy, args, field):
    p = _drive(["--route", str(TRACK), *args], good_policy)
    assert p.returncode == 2
    assert field in p.stderr and "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_drive_csv_is_not_overwritten_without_force(good_policy, tmp_path):
    f = tmp_path / "advice.csv"
    f.write_text("keep me\n")
    p = _drive(["--route", str(TRACK), "--t-max", "1400", "--csv", str(f)], good_policy)
    assert p.returncode == 2 and "--force" in p.stderr and f.read_text() == "keep me\n"
    p = _drive(["--route", str(TRACK), "--t-max", "1400", "--csv", str(f), "--force"], good_policy)
    assert p.returncode == 0 and f.read_text().startswith("start_km")


def test_drive_command_runs_as_a_program(good_policy):
    cmd = [sys.executable, "-m", "trainlib", "drive", "--policy", str(good_policy), "--route", str(TRACK),
           "--t-max", "1500", "--json"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["on_time"] and out["arrival_s"] <= 1500 and out["decision_ms"] > 0


def test_vector_env_steps_like_the_single_envs():
    venv = general.GeneralPowerVectorEnv(3)
    envs = [general.GeneralPowerEnv() for _ in range(3)]
    obs, _ = venv.reset(seed=20)
    np.testing.assert_array_equal(obs, np.stack([e.reset(seed=20 + k)[0] for k, e in enumerate(envs)]))
    rng = np.random.default_rng(2)
    ends = 0
    for _ in range(50):
        a = rng.integers(9, size=3)
        obs, rew, term, _, info = venv.step(a)
        for k, (e, ak) in enumerate(zip(envs, a)):
            o, r, t, _, _ = e.step(int(ak))
            assert r == rew[k] and t == term[k]
            if t:
                ends += 1
                o, _ = e.reset()
            np.testing.assert_array_equal(o, obs[k])
    assert ends > 0                                           # the same-step autoreset was exercised


@pytest.mark.parametrize("schedule", ["constant", "cosine"])
def test_fit_steps_at_the_scheduled_learning_rates(monkeypatch, schedule):
    """lr_schedule: every Adam step of a fit runs at lr (constant) or on SGDR's half cosine
    lr/2 (1 + cos(pi k / N)) over the fit's N = epochs x ceil(labels / batch) steps, restarting at lr."""
    import torch

    seen = []

    class Recording(torch.optim.Adam):
        def step(self, closure=None):
            seen.append(self.param_groups[0]["lr"])
            return super().step(closure)

    monkeypatch.setattr(torch.optim, "Adam", Recording)
    rng = np.random.default_rng(0)
    X, y = rng.normal(size=(70, 5)).astype(np.float32), rng.integers(3, size=70)
    net = torch.nn.Linear(5, 3)
    for _ in range(2):                                        # two rounds: the second restarts at lr
        seen.clear()
        gt.fit(net, X, y, epochs=3, batch_size=16, lr=0.01, gen=torch.Generator().manual_seed(0),
               lr_schedule=schedule)
        n = 3 * 5                                             # ceil(70 / 16) = 5 minibatches per epoch
        assert len(seen) == n
        want = [0.01] * n if schedule == "constant" else [0.005 * (1 + math.cos(math.pi * k / n)) for k in range(n)]
        np.testing.assert_allclose(seen, want, rtol=1e-12)
    if schedule == "cosine":
        assert seen[0] == 0.01 and seen[-1] < 0.01 * 0.02 and np.all(np.diff(seen) < 0)


def test_frozen_numpy_policy_decides_like_the_torch_network(tiny_policy):
    import torch

    pol = tiny_policy[1]["policy"]
    fast = pol.frozen()
    X = np.random.default_rng(0).normal(0, 1, (500, fast.layers[0][0].shape[0])).astype(np.float32)
    with torch.no_grad():
        ref = pol.net(torch.as_tensor(X)).numpy()
    np.testing.assert_allclose(np.stack([fast.scores(x) for x in X]), ref, rtol=1e-4, atol=1e-5)
    assert [fast.act(x) for x in X] == list(ref.argmax(axis=1))


def test_the_shipped_training_config_loads_and_bad_distribution_keys_name_file_and_key(tmp_path, capsys):
    from trainlib import cli

    cfg = gt.load_config(gt.REPO_DIR / "configs" / "general.toml")
    assert cfg.distribution.p_wide == 0.5 and cfg.distribution.wide.line_limits_kmh == (90.0, 100.0, 120.0, 140.0)
    assert cfg.distribution.generator == generator.GeneratorConfig()       # the other half: the defaults
    assert gt.GeneralTrainConfig.from_dict(cfg.to_dict()) == cfg            # training.json round-trips
    hilly = gt.load_config(gt.REPO_DIR / "configs" / "general_hilly.toml")        # + short hilly lines, 4 networks
    assert hilly.distribution.p_hilly == 0.3 and hilly.distribution.hilly.max_slope == 0.04
    assert hilly.distribution.wide == cfg.distribution.wide and hilly.distribution.generator == cfg.distribution.generator
    assert hilly.policy.members == 4 and hilly.policy.hidden == 160 and hilly.policy.obs == cfg.policy.obs
    assert dataclasses.replace(hilly, name=cfg.name, lr_schedule="constant", policy=cfg.policy,
                               distribution=cfg.distribution) == cfg       # what it states, nothing else
    assert gt.GeneralTrainConfig.from_dict(hilly.to_dict()) == hilly
    lines = gt.load_config(gt.REPO_DIR / "configs" / "general_hilly_lines.toml")  # the hilly family alone
    assert dataclasses.replace(lines, name=hilly.name, validation_instances=60, distribution=dataclasses
                               .replace(lines.distribution, p_wide=0.35, p_hilly=0.3)) == hilly
    assert {gt.validation_instance(lines, k).route.raw.meta["generator"]["max_slope"] for k in range(10)} == {0.04}
    more = gt.load_config(gt.REPO_DIR / "configs" / "general_hilly_more.toml")    # hilly lines on top (shipped)
    assert (more.first_instances, more.instances_per_round) == (600, 300)
    assert (1 - more.distribution.p_hilly) * (more.first_instances + more.rounds * more.instances_per_round) == \
        hilly.first_instances + hilly.rounds * hilly.instances_per_round        # as many default + wide
    assert dataclasses.replace(more, name=hilly.name, first_instances=480, instances_per_round=240, distribution=dataclasses
                               .replace(more.distribution, p_wide=0.35, p_hilly=0.3)) == hilly
    descents = gt.load_config(gt.REPO_DIR / "configs" / "general_descent_lines.toml")  # a measuring set
    assert descents.validation_instances == 40 and descents.seed == cfg.seed
    drawn = [gt.validation_instance(descents, k).route for k in range(6)]
    assert all(r.raw.meta["generator"]["trend_slope"] == 0.01 and 15.0 <= r.length_m / 1000 <= 60.0 for r in drawn)
    cases = {"[distribution.wide]\nzone_gaps_km = 0.0\n": "distribution.wide: unknown key",
             "[distribution]\np_wide = 2.0\n": "p_wide",
             "[distribution.hilly]\nmax_slopes = 0.04\n": "distribution.hilly: unknown key",
             "[distribution]\np_hilly = 0.3\n": "p_hilly",
             "[distribution]\nq = 1\n": "distribution: unknown key",
             "[distribution.wide]\nzone_gap_km = -1.0\n": "zone_gap_km",
             "[distribution.wide]\ntrend_slope = 0.5\n": "trend_slope",
             "regret_weight = -0.1\n": "regret_weight", "average_rounds = 1.5\n": "average_rounds",
             "lr_schedule = \"step\"\n": "lr_schedule", "[policy]\nmembers = 0\n": "members",
             "base = \"bad.toml\"\n": "cycle", "base = \"base.toml\"\n": "base.toml"}
    (tmp_path / "base.toml").write_text("[policy.obs]\nhorizons = 3\n")        # a bad key in the base
    for text, message in cases.items():
        path = tmp_path / "bad.toml"
        path.write_text(text)
        assert cli.main(["train-general", str(path), "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and str(path) in err and message in err and "\n" not in err, err
    # a file states what it changes: tables merge key by key over its base's; retired options load at their no-op value
    (tmp_path / "base.toml").write_text("name = \"b\"\nepochs = 7\n[policy.obs]\nhorizon = 3\n[distribution.wide]\n"
                                        "max_slope = 0.02\nzones = [0, 4]\n")
    (tmp_path / "child.toml").write_text("base = \"base.toml\"\nregret_weight = 0.0\naverage_rounds = 0\n[policy.obs]\n"
                                         "slack_clip = 2.0\n[distribution.wide]\nzones = [1, 2]\n")
    base, child = gt.load_config(tmp_path / "base.toml"), gt.load_config(tmp_path / "child.toml")
    assert (base.name, child.name, child.epochs, child.policy.obs.horizon) == ("b", "general", 7, 3)
    assert child == dataclasses.replace(base, name="general", policy=dataclasses.replace(
        base.policy, obs=dataclasses.replace(base.policy.obs, slack_clip=2.0)), distribution=dataclasses.replace(
        base.distribution, wide=dataclasses.replace(base.distribution.wide, zones=(1, 2))))
    assert base.distribution.wide.max_slope == child.distribution.wide.max_slope == 0.02


def test_validation_bench_scores_policies_on_the_configs_validation_instances(good_policy, tmp_path, capsys):
    """bench/validation.py (how the shipped policy was chosen): its gaps are the policy's trips on
    validation_instance(cfg, k) against their exact optima, computed here independently."""
    sys.path.insert(0, str(gt.REPO_DIR / "bench"))
    import validation

    cfg_path = tmp_path / "val.toml"
    cfg_path.write_text("validation_instances = 2\n[distribution.generator]\nlength_km = [20.0, 25.0]\n")
    assert validation.main([str(good_policy), "--config", str(cfg_path), "--workers", "1"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])[str(good_policy)]
    cfg = gt.load_config(cfg_path)
    pol = gt.load_policy(good_policy)
    gaps = []
    for k in range(2):
        inst = gt.validation_instance(cfg, k)
        assert inst.route.raw.meta["generator_seed"] in generator.VALIDATION_SEEDS
        course, opt = gt.solve_instance(inst, pol.config.params)
        trip = general.drive(pol, course)
        gaps.append(100.0 * (trip["energy_kwh"] - opt.energy_kwh) / max(opt.energy_kwh, 1.0))
    assert out["median_gap_pct"] == pytest.approx(float(np.median(gaps)), rel=1e-9)
    assert out["max_gap_pct"] == pytest.approx(max(gaps), rel=1e-9) and out["on_time_share"] == 1.0


def test_ensemble_net_decides_by_the_mean_of_its_members_softmax():
    """PolicyConfig.members > 1: the network's scores are the log of the members' mean softmax, each
    member computed alone here; the numpy fast path gives the same; one network keeps the old config."""
    import torch

    cfg = general.PolicyConfig(hidden=16, members=3)
    torch.manual_seed(0)
    pol = general.Policy(cfg)
    assert isinstance(pol.net, general.EnsembleNet) and len(pol.networks) == 3
    X = torch.as_tensor(np.random.default_rng(1).normal(0, 3, (400, general.obs_dim(9, cfg.obs))).astype(np.float32))
    with torch.no_grad():
        mean_p = sum(torch.softmax(m(X), dim=1) for m in pol.networks).numpy() / 3
        out = pol.net(X).numpy()
    np.testing.assert_allclose(np.exp(out), mean_p, rtol=1e-5, atol=1e-7)
    assert list(pol.act_batch(X.numpy())) == list(mean_p.argmax(axis=1))
    fast = pol.frozen()
    np.testing.assert_allclose(np.stack([fast.scores(x) for x in X.numpy()]), out, rtol=1e-4, atol=1e-5)
    assert sorted(general.Policy(general.PolicyConfig(hidden=16)).net.state_dict()) == sorted(
        k.split(".", 2)[2] for k in pol.net.state_dict() if k.startswith("members.0."))
    assert "members" not in general.PolicyConfig().to_dict() and cfg.to_dict()["members"] == 3
    assert general.PolicyConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="members"):
        general.PolicyConfig(members=0)


def test_tiny_ensemble_training_fits_every_member_and_drives_after_loading(tmp_path):
    import torch

    cfg = gt.GeneralTrainConfig(name="tiny", rounds=1, first_instances=3, instances_per_round=2,
                                validation_instances=2, epochs=3, workers=1,
                                policy=general.PolicyConfig(hidden=16, members=2),
                                distribution=generator.InstanceDistribution(
                                    generator=generator.GeneratorConfig(length_km=(20.0, 40.0))))
    gt.train_general(cfg, tmp_path / "ens", progress=False)
    pol = gt.load_policy(tmp_path / "ens")
    assert isinstance(pol.net, general.EnsembleNet) and pol.config.members == 2
    torch.manual_seed(cfg.seed)                                  # the training's initial weights
    init = general.Policy(cfg.policy).net.state_dict()
    sd = pol.net.state_dict()
    for k in (0, 1):                                             # every member was fitted
        assert not torch.equal(sd[f"members.{k}.net.0.weight"], init[f"members.{k}.net.0.weight"])
    assert not torch.equal(sd["members.0.net.0.weight"], sd["members.1.net.0.weight"])
    course = general.Course.from_instance(gt.validation_instance(cfg, 0), P)
    a, b = general.drive(pol, course), general.drive(pol.frozen(), course)
    assert a["on_time"] and list(a["levels"]) == list(b["levels"])


def test_slack_scale_tells_the_policy_m_times_the_slack_and_the_shield_keeps_the_real_target(course):
    """drive(slack_scale=m): the observation's slack at the start is m times the real one (s = t_max /
    T_full - 1 over the exact full-power trip, the observation's own estimate within table error), scale
    1 is the plain trip, and a policy told it has four times the slack is still on time (the shield
    keeps the real t_max); drive(mass_scale=k) reports k times the mass and keeps the real physics."""
    t_full = course.full_power_time_s(0, P.v_floor_mps)
    s = course.t_max_s / t_full - 1.0
    def greedy(obs, seen):
        seen.append(float(obs[2]))
        return 0 if obs[2] > 0.5 else 8                           # coasts when it believes it is early

    for m in (0.5, 1.0, 2.0, 4.0):
        seen = []
        trip = general.drive(lambda obs: greedy(obs, seen), course, slack_scale=m)
        assert seen[0] == pytest.approx(min(m * s, 4.0), abs=2e-3)
        assert trip["on_time"] and trip["arrival_s"] <= course.t_max_s and trip["slack_scale"] == m
    assert general.scaled_t_max_s(course, general.DriveState(0, P.v_floor_mps, 0.0, 0.0), 2.0) == \
        pytest.approx(t_full * (1 + 2 * s), rel=1e-12)
    plain = general.drive(lambda obs: greedy(obs, []), course)
    assert list(general.drive(lambda obs: greedy(obs, []), course, slack_scale=1.0)["levels"]) == list(plain["levels"])
    told = []
    general.drive(lambda obs: told.append(float(obs[4])) or 8, course, mass_scale=1.25)
    assert told[0] == pytest.approx(1.25 * course.mass_kg / P.mass_kg, rel=1e-6)
    assert general.drive(lambda obs: 8, course, mass_scale=1.25)["energy_kwh"] == \
        general.drive(lambda obs: 8, course)["energy_kwh"]          # the physics keeps the real mass
    late = general.DriveState(3, 5.0, course.t_max_s, 0.0)        # no slack left: the target is not moved
    assert general.scaled_t_max_s(course, late, 3.0) == course.t_max_s


def test_grade_scale_reports_the_grades_of_a_route_g_times_as_steep():
    """drive's grade view against a route whose heights are g times the first's (same boundaries): the
    observation's route-ahead block told g x the grades equals that route's own, and nothing else of
    it changes (speed, slack, preview)."""
    x = np.arange(0, 40_001, 50.0)
    h = 100 + np.cumsum(np.random.default_rng(3).normal(0, 0.3, x.size))
    zones = (SpeedZone(5000.0, 9000.0, 50.0),)
    r1 = build_route(RawRoute("r1", "test", x, h, zones=zones, needs_smoothing=False), sigma_m=None)
    r2 = build_route(RawRoute("r2", "test", x, 1.6 * h, zones=zones, needs_smoothing=False), sigma_m=None)
    b = np.array([0, 3000, 5000, 9000, 15_000, 21_000, 27_000, 33_000, 40_000.0])
    c1, c2 = (general.Course(r, 4000.0, P.mass_kg, P, boundaries_m=b) for r in (r1, r2))
    cfg = general.ObsConfig(windows_km=WINDOWS_KM)
    n_ahead = 7 * cfg.horizon + 3 + 3 * len(cfg.windows_km)
    for i in (0, 3, 6):
        o1, _ = general.observe(c1, i, 15.0, 900.0, cfg)
        told, _ = general.observe(c1, i, 15.0, 900.0, cfg, grade_scale=1.6)
        o2, _ = general.observe(c2, i, 15.0, 900.0, cfg)
        np.testing.assert_allclose(told[5:5 + n_ahead], o2[5:5 + n_ahead], rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(np.delete(told, np.s_[5:5 + n_ahead]), np.delete(o1, np.s_[5:5 + n_ahead]))
        assert not np.allclose(told[5:5 + n_ahead], o1[5:5 + n_ahead])


def test_lock_step_preview_and_observation_equal_the_per_trip_ones(good_policy, course):
    """Course.preview_lanes and observation_lanes (drive_views' fast path) against preview and
    observation called trip by trip, at several speeds, times, reported targets and masses."""
    cfg = gt.load_policy(good_policy).config.obs
    for i in (0, 5, course.n - 1):
        v = np.array([0.1, 8.0, 14.5, 22.0])
        t = np.array([0.0, 300.0, 900.0, 1500.0])
        t_obs = course.t_max_s * np.array([1.0, 1.3, 0.8, 2.0])
        m_obs = course.mass_kg * np.array([1.0, 0.7, 1.25, 1.4])
        g = np.array([1.0, 0.5, 2.0, 1.4])
        pv = course.preview_lanes(i, v)
        rows = general.observation_lanes(course, i, v, t, pv, cfg, t_obs, m_obs,
                                         np.stack([general.grade_factors(cfg, x) for x in g]))
        for k in range(v.size):
            one = course.preview(i, float(v[k]))
            for key in ("v_mps", "t_s", "energy_j", "v_min_mps", "t_full_after_s"):
                np.testing.assert_allclose(pv[key][k], one[key], rtol=1e-12, atol=1e-12)
            ref = general.observation(course, i, float(v[k]), float(t[k]), one, cfg, float(t_obs[k]), float(m_obs[k]),
                                      float(g[k]))
            np.testing.assert_allclose(rows[k], ref, rtol=1e-6, atol=1e-6)


def test_lock_step_views_drive_as_drive_does(good_policy):
    """drive_views against drive, view by view: the same levels and energies (the frozen network
    scores a batch; a near-tie could round the other way, which is why drive_searched re-drives its
    pick, so at most one view in twenty may differ here)."""
    pol = gt.load_policy(good_policy).frozen()
    params = pol.config.params
    inst = generator.make_instance(generator.generate_route(2_000_007, generator.GeneratorConfig(length_km=(30.0, 40.0))),
                                   0.4, 1.1, params)
    c = general.Course.from_instance(inst, params)
    views = [(m, k, g) for g in (1.0, 1.6) for k in (0.8, 1.0, 1.25) for m in (0.5, 1.0, 2.0, 4.0)]
    lanes = general.drive_views(pol, c, views)
    same = 0
    for j, (m, k, g) in enumerate(views):
        r = general.drive(pol, c, slack_scale=m, mass_scale=k, grade_scale=g)
        assert lanes["on_time"][j] and r["on_time"]
        if list(r["levels"]) == list(lanes["levels"][j]):
            same += 1
            assert lanes["energy_kwh"][j] == pytest.approx(r["energy_kwh"], rel=1e-12)
            assert lanes["arrival_s"][j] == pytest.approx(r["arrival_s"], rel=1e-12)
    assert same >= 0.95 * len(views)
    assert len({tuple(x) for x in lanes["levels"]}) > 1              # the views do drive differently
    bound = float(np.median(lanes["energy_kwh"]))                   # a bound: trips dearer than it are dropped
    cut = general.drive_views(pol, c, views, bound_kwh=bound)
    kept = lanes["energy_kwh"] <= bound
    assert np.array_equal(cut["pruned"], ~kept) and 0 < kept.sum() < len(views)
    np.testing.assert_array_equal(cut["energy_kwh"][kept], lanes["energy_kwh"][kept])
    assert np.all(cut["energy_kwh"][~kept] > bound) and not cut["on_time"][~kept].any()
    mid = general.DriveState(4, 12.0, 600.0, 1.0e8)                  # from a replanning state
    part = general.drive_views(pol, c, [(1.0, 1.0, 1.0)], mid)
    ref = general.drive(pol, c, mid)
    assert list(part["levels"][0]) == list(ref["levels"])
    assert part["energy_kwh"][0] == pytest.approx(ref["energy_kwh"], rel=1e-12)


def test_search_is_the_cheapest_on_time_view_never_dearer_than_the_policy(good_policy, course):
    """drive_searched against brute force over its views with drive: the cheapest on-time trip, no
    dearer than the policy as trained (the view (1, 1) is a candidate), no cheaper than the exact
    optimum, and its levels re-simulated by the plain trip simulation give its energy and arrival."""
    pol = gt.load_policy(good_policy).frozen()
    params = pol.config.params
    views = [(m, k, g) for m in (0.5, 1.0, 2.0, 4.0) for k in (0.8, 1.0, 1.25) for g in (1.0, 1.6)]
    for seed, slack in ((2_000_003, 0.3), (2_000_011, 0.6)):
        inst = generator.make_instance(generator.generate_route(seed, generator.GeneratorConfig(length_km=(20.0, 30.0))),
                                       slack, 1.0, params)
        c, opt = gt.solve_instance(inst, params)
        best = general.drive_searched(pol, c, views=views, rollout=False, polished=False)
        each = {(m, k, g): general.drive(pol, c, slack_scale=m, mass_scale=k, grade_scale=g) for m, k, g in views}
        cheapest = min(r["energy_kwh"] for r in each.values() if r["on_time"])
        assert best["energy_kwh"] == pytest.approx(cheapest, rel=1e-12) and best["on_time"]
        picked = each[best["slack_scale"], best["mass_scale"], best["grade_scale"]]
        assert best["energy_kwh"] == pytest.approx(picked["energy_kwh"], rel=1e-12)
        assert best["policy_energy_kwh"] == pytest.approx(each[1.0, 1.0, 1.0]["energy_kwh"], rel=1e-12)
        assert best["energy_kwh"] <= best["policy_energy_kwh"] + 1e-12
        assert best["energy_kwh"] >= opt.energy_kwh * (1 - 1e-3)
        trip = simulate_trip(inst.route, c.levels_w[best["levels"]], params, t_max_s=inst.t_max_s,
                             boundaries_m=c.boundaries_m, mass_kg=inst.mass_kg)
        assert trip.energy_kwh == pytest.approx(best["energy_kwh"], rel=1e-9)
        assert trip.arrival_s == pytest.approx(best["arrival_s"], abs=1e-6)
    with pytest.raises(ValueError, match="include"):
        general.drive_searched(pol, course, views=[(0.5, 1.0, 1.0), (2.0, 1.0, 1.0)])
    assert len(general.SEARCH_VIEWS) == len(set(general.SEARCH_VIEWS)) == 199


def test_drive_searches_what_the_policy_is_told_unless_told_not_to(good_policy):
    p = _drive(["--route", str(TRACK), "--t-max", "1700"], good_policy)
    searched = json.loads(p.stdout.strip().splitlines()[-1])
    p = _drive(["--route", str(TRACK), "--t-max", "1700", "--no-search"], good_policy)
    plain = json.loads(p.stdout.strip().splitlines()[-1])
    assert plain["slack_scale"] == plain["mass_scale"] == plain["grade_scale"] == 1.0 and plain["search_ms"] == 0.0
    assert plain["energy_kwh"] == pytest.approx(plain["policy_energy_kwh"], rel=1e-12)
    assert searched["policy_energy_kwh"] == pytest.approx(plain["energy_kwh"], rel=1e-12)
    assert (searched["slack_scale"], searched["mass_scale"], searched["grade_scale"]) in general.SEARCH_VIEWS
    assert searched["search_ms"] > 0
    assert searched["energy_kwh"] <= searched["views_energy_kwh"] + 1e-12
    p = _drive(["--route", str(TRACK), "--t-max", "1700", "--rollout", "0", "--polish", "0"], good_policy)
    views = json.loads(p.stdout.strip().splitlines()[-1])
    assert views["rollout_steps"] == 0 and views["energy_kwh"] == pytest.approx(searched["views_energy_kwh"], rel=1e-12)
    p = _drive(["--route", str(TRACK), "--t-max", "1700", "--polish", "0"], good_policy)
    rolled = json.loads(p.stdout.strip().splitlines()[-1])
    assert rolled["polish_moves"] == 0 and rolled["energy_kwh"] == pytest.approx(searched["rollout_energy_kwh"], rel=1e-12)
    assert searched["energy_kwh"] <= rolled["energy_kwh"] + 1e-12
    assert searched["on_time"] and searched["energy_kwh"] <= plain["energy_kwh"] + 1e-12
    assert searched["gap_pct"] == pytest.approx(
        100 * (searched["energy_kwh"] / searched["optimum_energy_kwh"] - 1), abs=1e-9)


def test_deviation_lanes_drive_as_drive_does_with_the_levels_forced(good_policy):
    """drive_deviations against drive told the same levels (the trip's before j, level l at j, the
    policy after): the same levels and energies lane by lane (a near-tie may round the other way in
    the batch, at most one lane in twenty); a lane the shield would raise at j is dropped, and drive
    shows the shield raising it there; a bound drops exactly the lanes dearer than it."""
    pol = gt.load_policy(good_policy).frozen()
    params = pol.config.params
    inst = generator.make_instance(generator.generate_route(2_000_003, generator.GeneratorConfig(length_km=(20.0, 30.0))),
                                   0.15, 1.0, params)
    c = general.Course.from_instance(inst, params)
    view = (2.0, 0.9, 1.0)
    base = general.drive(pol, c, slack_scale=view[0], mass_scale=view[1], grade_scale=view[2])
    dev = general.drive_deviations(pol, c, base, view)
    assert len(dev["segment"]) == c.n * (c.n_levels - 1)
    same = dropped = 0
    for lane, (j, level) in enumerate(zip(dev["segment"], dev["level"])):
        told = np.r_[base["levels"][:j], level, np.full(c.n - j - 1, -1)]
        ref = general.drive(pol, c, slack_scale=view[0], mass_scale=view[1], grade_scale=view[2], levels=told)
        assert list(ref["levels"][:j]) == list(base["levels"][:j]) and ref["on_time"]
        if dev["pruned"][lane]:
            assert ref["levels"][j] > level                          # the shield raised it
            dropped += 1
            continue
        if list(ref["levels"]) == list(dev["levels"][lane]):
            same += 1
            assert dev["energy_kwh"][lane] == pytest.approx(ref["energy_kwh"], rel=1e-12)
            assert dev["arrival_s"][lane] == pytest.approx(ref["arrival_s"], rel=1e-12)
    driven = len(dev["segment"]) - dropped
    assert dropped > 0 and same >= 0.95 * driven                  # s = 0.15: low levels are late somewhere
    bound = float(np.median(dev["energy_kwh"][~dev["pruned"]]))
    cut = general.drive_deviations(pol, c, base, view, bound_kwh=bound)
    kept = ~dev["pruned"] & (dev["energy_kwh"] <= bound)
    assert np.array_equal(~cut["pruned"], kept)
    np.testing.assert_array_equal(cut["energy_kwh"][kept], dev["energy_kwh"][kept])
    later = general.drive_deviations(pol, c, base, view, first=c.n - 2)
    assert set(later["segment"]) == {c.n - 2, c.n - 1}


SMALL_VIEWS = [(m, k, 1.0) for m in (0.5, 1.0, 2.0) for k in (0.8, 1.0)]


def _planning_instances(params):
    """The two 20-30 km generated instances (slacks 0.3 and 0.6) the planning tests drive, each
    (instance, course, exact optimum)."""
    for seed, slack in ((2_000_003, 0.3), (2_000_011, 0.6)):
        inst = generator.make_instance(generator.generate_route(seed, generator.GeneratorConfig(length_km=(20.0, 30.0))),
                                       slack, 1.0, params)
        c, opt = gt.solve_instance(inst, params)
        yield inst, c, opt


def _assert_resimulated(inst, c, params, res):
    """``res``'s levels re-simulated by the plain trip simulation give its energy and arrival."""
    trip = simulate_trip(inst.route, c.levels_w[res["levels"]], params, t_max_s=inst.t_max_s,
                         boundaries_m=c.boundaries_m, mass_kg=inst.mass_kg)
    assert trip.energy_kwh == pytest.approx(res["energy_kwh"], rel=1e-9)
    assert trip.arrival_s == pytest.approx(res["arrival_s"], abs=1e-6)


def test_rollout_is_no_dearer_than_the_views_and_no_dearer_than_any_one_deviation(good_policy):
    """drive_searched's rollout: on time, never dearer than the views' pick, never cheaper than the
    exact optimum, its levels re-simulated by the plain trip simulation; brute force over every
    one-segment deviation of the views' pick completed by drive: none is cheaper (where the batch drove
    the same levels); on a one-segment course it is brute force over the levels."""
    pol = gt.load_policy(good_policy).frozen()
    params = pol.config.params
    views = SMALL_VIEWS
    steps = 0
    for inst, c, opt in _planning_instances(params):
        plain = general.drive_searched(pol, c, views=views, rollout=False, polished=False)
        best = general.drive_searched(pol, c, views=views, polished=False)
        assert best["on_time"] and best["views_energy_kwh"] == pytest.approx(plain["energy_kwh"], rel=1e-12)
        assert opt.energy_kwh * (1 - 1e-3) <= best["energy_kwh"] <= plain["energy_kwh"] + 1e-12
        assert (best["rollout_steps"] > 0) == (best["energy_kwh"] < plain["energy_kwh"])
        steps += best["rollout_steps"]
        _assert_resimulated(inst, c, params, best)
        view = (plain["slack_scale"], plain["mass_scale"], plain["grade_scale"])
        dev = general.drive_deviations(pol, c, plain, view)
        for lane, (j, level) in enumerate(zip(dev["segment"], dev["level"])):
            told = np.r_[plain["levels"][:j], level, np.full(c.n - j - 1, -1)]
            ref = general.drive(pol, c, slack_scale=view[0], mass_scale=view[1], grade_scale=view[2], levels=told)
            if ref["on_time"] and list(ref["levels"]) == list(dev["levels"][lane]):
                assert best["energy_kwh"] <= ref["energy_kwh"] + 1e-9
    assert steps > 0                                                # the rollout did improve somewhere
    route = generator.generate_route(2_000_005, generator.GeneratorConfig(length_km=(3.0, 3.0)))
    one = general.Course(route, 1.3 * generator.full_power_time_s(route, params), params.mass_kg, params,
                         boundaries_m=[0.0, route.length_m])
    trips = [simulate_trip(route, w, params, t_max_s=one.t_max_s) for w in one.levels_w]
    cheapest = min((t.energy_kwh, k) for k, t in enumerate(trips) if t.arrival_s <= one.t_max_s)
    ro = general.drive_searched(pol, one, views=views, polished=False)
    assert list(ro["levels"]) == [cheapest[1]] and ro["energy_kwh"] == pytest.approx(cheapest[0], rel=1e-9)


def _neighbours(levels: np.ndarray, n_levels: int) -> list[np.ndarray]:
    """Every schedule one move of the polish away: one segment one level up or down, or one down and
    any other one up (within the levels)."""
    out = []
    for i in range(levels.size):
        for d in (-1, 1):
            c = levels.copy()
            c[i] += d
            out.append(c)
        for j in range(levels.size):
            if j != i:
                c = levels.copy()
                c[i] -= 1
                c[j] += 1
                out.append(c)
    return [c for c in out if c.min() >= 0 and c.max() < n_levels]


def test_polish_leaves_no_cheaper_on_time_move_and_replans_as_the_solver_does(good_policy):
    """drive_searched's polish: on time, never dearer than the rollout's trip, never cheaper than the
    exact optimum, its levels re-simulated by the plain trip simulation; brute force over every move
    of the polished levels (one level up or down, or one down and another up), each simulated by
    simulate_trip: none is on time and cheaper.  From a mid-route state it takes the same moves as the
    exact solver's local_improve on the rest of the route as a route of its own."""
    pol = gt.load_policy(good_policy).frozen()
    params = pol.config.params
    views = SMALL_VIEWS
    moves = 0
    for inst, c, opt in _planning_instances(params):
        rolled = general.drive_searched(pol, c, views=views, polished=False)
        best = general.drive_searched(pol, c, views=views)
        assert best["on_time"] and best["rollout_energy_kwh"] == pytest.approx(rolled["energy_kwh"], rel=1e-12)
        assert opt.energy_kwh * (1 - 1e-3) <= best["energy_kwh"] <= rolled["energy_kwh"] + 1e-12
        assert (best["polish_moves"] > 0) == (best["energy_kwh"] < rolled["energy_kwh"])
        moves += best["polish_moves"]
        _assert_resimulated(inst, c, params, best)
        for cand in _neighbours(np.asarray(best["levels"]), c.n_levels):
            t = simulate_trip(inst.route, c.levels_w[cand], params, t_max_s=inst.t_max_s,
                              boundaries_m=c.boundaries_m, mass_kg=inst.mass_kg)
            assert t.arrival_s > inst.t_max_s or t.energy_kwh >= best["energy_kwh"] * (1 - 1e-9)
        k = c.n // 3                                                     # replanning from a mid-route state
        r = best["segments"][k - 1]
        mid = general.DriveState(k, r["speed_mps"], r["time_s"], r["energy_j"])
        start = general.drive(pol, c, mid, slack_scale=0.5)
        mine, m = general.polish(pol, c, start, mid)
        route, b = c.rest(k)
        prob = optimal.Problem(route, b, params, mid.v_mps, inst.mass_kg)
        lv, e_j, t_s, _ = optimal.local_improve(prob, start["levels"], inst.t_max_s - mid.t_s, max_rounds=1000, window=c.n)
        assert list(mine["levels"]) == list(lv) and m > 0 and mine["on_time"]
        assert mine["energy_kwh"] == pytest.approx((e_j + mid.energy_j) / 3.6e6, rel=1e-9)
        assert mine["arrival_s"] == pytest.approx(t_s + mid.t_s, abs=1e-6)
    assert moves > 0                                                     # the polish did improve somewhere


def test_plan_floor_m_counts_the_distance_at_the_speed_floor():
    """On a level track a plan at 0 kW from a standing start never leaves the 0.1 m/s floor (resistance
    only slows it): its floor distance is the whole route; at full power it never stalls."""
    from trainlib.general import Course, DriveState
    from trainlib.general_training import plan_floor_m
    from trainlib.physics import TrainParams
    from trainlib.readers import load_route

    route, params = load_route(REPO / "data" / "ttobench" / "tracks" / "00_reference.json"), TrainParams()
    course = Course(route, 15000.0, params.mass_kg, params)
    start = DriveState(0, params.v_floor_mps, 0.0, 0.0)
    assert plan_floor_m(course, start, np.zeros(course.n, dtype=np.int64)) == pytest.approx(route.length_m)
    assert plan_floor_m(course, start, np.full(course.n, params.n_levels - 1)) == 0.0
