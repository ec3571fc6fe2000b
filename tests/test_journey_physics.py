"""Journeys (issue 30), physics side: trains, courses, the step model with braking, journeys.

Truths: the thesis's own energy terms (trainlib.physics.energy_residual_j), the TTOBench files read
as plain JSON, analytic kinematics, scipy (brentq, solve_ivp), a plain loop, the energy balance."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from trainlib import physics
from trainlib.journeys import (Course, TrainModel, course_from_route, freight_train, load_train,
                               read_ttobench_train, train_to_ttobench)
from trainlib.readers import default_route, read_ttobench_track

DATA = Path(__file__).resolve().parents[1] / "data" / "ttobench"
TRAINS = sorted((DATA / "trains").glob("*.json"))
NUMERIC = [f for f in TrainModel.__dataclass_fields__ if f not in ("name", "source")]


# ---------------------------------------------------------------------------------------------
# trains


def test_the_four_ttobench_trains_read_in_si_units():
    assert len(TRAINS) == 4
    doc = json.loads((DATA / "trains" / "NL_Intercity_VIRM6.json").read_text())
    t = read_ttobench_train(DATA / "trains" / "NL_Intercity_VIRM6.json")
    assert t.mass_kg == doc["mass"]["value"] and t.rho == pytest.approx(0.06)
    assert t.effective_mass_kg == pytest.approx(391000.0 * 1.06)
    assert t.max_traction_force_n == pytest.approx(213.9e3) and t.max_regen_power_w == pytest.approx(3616e3)
    assert t.max_speed_mps == pytest.approx(140 / 3.6) and t.max_accel_mps2 == math.inf
    # Davis in km/h and kN at 100 km/h equals the SI form at 100/3.6 m/s
    r_kn = 5.854 + 0.0206 * 100 + 0.001 * 100 ** 2
    assert t.resistance_n(100 / 3.6) == pytest.approx(r_kn * 1000, rel=1e-12)
    # traction limit: the force limit at low speed, P/v above the corner speed
    assert t.traction_limit_n(1.0) == pytest.approx(213.9e3)
    assert t.traction_limit_n(30.0) == pytest.approx(2157e3 / 30.0)
    assert t.regen_limit_n(0.0) == pytest.approx(142.5e3) and t.without_regen().regen_limit_n(5.0) == 0.0
    for f in TRAINS:
        assert read_ttobench_train(f).eta_traction < 1


def test_thesis_resistance_is_davis_with_mu_m_g_and_half_rho_cd_a():
    p = physics.TrainParams()
    t = freight_train(p)
    assert (t.r0_n, t.r1_n_per_mps) == (pytest.approx(p.mu * p.mass_kg * 9.81), 0.0)
    assert t.max_traction_power_w == 1.6e6 and t.max_traction_force_n == math.inf
    assert t.max_regen_power_w == 0 and t.max_speed_mps == pytest.approx(100 / 3.6)
    ds = 50.0
    for v0, v1 in [(0.5, 1.0), (5.0, 6.0), (12.0, 11.0), (20.0, 20.0), (27.0, 25.0)]:
        # the thesis's own terms on a flat step without engine power: residual = dE_kin + W_fric + W_air
        res = physics.energy_residual_j(v0, v1, 0.0, ds, 0.0, p.mass_kg, p.mu, p.cd, p.area_m2)
        w_res = res - 0.5 * p.mass_kg * (v1 * v1 - v0 * v0)
        assert t.resistance_n(0.5 * (v0 + v1)) * ds == pytest.approx(float(w_res), rel=1e-12)


def _same(a: TrainModel, b: TrainModel):
    for f in NUMERIC:
        x, y = getattr(a, f), getattr(b, f)
        assert x == pytest.approx(y, rel=1e-12, abs=0.0) or x == y, f
    assert a.name == b.name


@pytest.mark.parametrize("train", ["freight", "aux"] + [f.stem for f in TRAINS])
def test_train_round_trips_through_a_ttobench_file(train, tmp_path):
    t = freight_train() if train == "freight" else \
        read_ttobench_train(TRAINS[0]).replace(aux_power_w=45e3) if train == "aux" else load_train(train)
    path = tmp_path / "t.json"
    path.write_text(json.dumps(train_to_ttobench(t)))
    back = read_ttobench_train(path)
    _same(back, t)
    if train == "freight":
        doc = json.loads(path.read_text())
        assert doc["max traction force"]["value"] == 1e6 and doc["max reg braking power"]["value"] == 0
        assert doc["rolling resistance r2"]["value"] == pytest.approx(6.125 / 12.96 / 1000)


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.pop("mass"), "mass"),
    (lambda d: d["mass"].update(unit="t"), "mass"),
    (lambda d: d["mass"].update(value=-3.0), "mass"),
    (lambda d: d["max traction force"].update(value="lots"), "max traction force"),
    (lambda d: d["rolling resistance r1"].update(unit="kN/(m/s)"), "rolling resistance r1"),
    (lambda d: d["efficiency traction"].update(value=120), "efficiency traction"),
    (lambda d: d["max speed"].update(value=float("nan")), "max speed"),
])
def test_bad_train_file_is_one_line_naming_file_and_field(edit, field, tmp_path):
    doc = json.loads(TRAINS[-1].read_text())
    edit(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError) as err:
        read_ttobench_train(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: field '{field}'"), msg


# ---------------------------------------------------------------------------------------------
# courses


def _pieces(doc, key):
    vals = np.array(doc[key]["values"], float)
    return vals[:, 0], vals[:, 1]


@pytest.mark.parametrize("track", ["CH_StGallen_Wil", "00_reference", "CH_Stadelhofen_Altstetten"])
def test_ttobench_course_has_the_files_limits_and_grades_at_their_positions(track):
    path = DATA / "tracks" / f"{track}.json"
    doc = json.loads(path.read_text())
    raw = read_ttobench_track(path)
    c = course_from_route(raw, ds_m=40.0)
    assert c.ds_m.max() <= 40.0 + 1e-9 and c.position_m[0] == 0 and c.position_m[-1] == doc["stops"]["values"][-1]
    for key, got, scale in (("speed limits", c.limit_mps, 3.6), ("gradients", c.grade, 1000.0)):
        if key not in doc:
            continue
        pos, val = _pieces(doc, key)
        assert np.isin(pos, c.position_m).all()                    # a node at every change point
        for i, p in enumerate(pos):
            end = pos[i + 1] if i + 1 < len(pos) else c.position_m[-1]
            inside = (c.position_m[:-1] >= p) & (c.position_m[1:] <= end)
            assert inside.any() and np.allclose(got[inside] * scale, val[i], rtol=1e-12)
    assert np.isin(doc["stops"]["values"], c.position_m).all()
    # potential energy m g sum(grade ds) = m g (h_end - h_start) of the track
    assert np.sum(c.grade * c.ds_m) == pytest.approx(raw.elevation_m[-1] - raw.elevation_m[0], abs=1e-9)


def test_default_route_course_is_the_thesis_models_grid():
    route = default_route()
    c = course_from_route(route, extra_nodes_m=[1234.5])
    assert np.isin(route.stops_m[1:-1], c.position_m).all() and 1234.5 in c.position_m
    assert np.sum(c.grade * c.ds_m) == pytest.approx(route.elevation_m[-1] - route.elevation_m[0], abs=1e-9)
    # every course step that is a grid step has the grid's slope and limit, bit for bit in the limit
    k = np.flatnonzero(np.isin(c.position_m[:-1], route.x_m) & np.isin(c.position_m[1:], route.x_m))
    g = np.searchsorted(route.x_m, c.position_m[k])
    assert k.size > 3500
    assert np.array_equal(c.limit_mps[k], route.step_speed_limit_mps[g])
    assert np.allclose(c.grade[k], route.slope[g], rtol=1e-9, atol=1e-15)
    assert c.ds_m.min() >= 1.0


def test_course_sub_keeps_the_track_between_two_positions():
    c = course_from_route(read_ttobench_track(DATA / "tracks" / "CH_StGallen_Wil.json"))
    s = c.sub(1000.0, 15000.0)
    assert (s.position_m[0], s.position_m[-1]) == (1000.0, 15000.0)
    mid = 0.5 * (s.position_m[:-1] + s.position_m[1:])
    assert np.array_equal(s.grade, c.grade[c.step_at(mid)]) and np.array_equal(s.limit_mps, c.limit_mps[c.step_at(mid)])
    r = c.sub(1000.0, 15000.0, rebase=True)
    assert r.position_m[0] == 0 and r.length_m == pytest.approx(14000.0)
    assert r.height_m[-1] - r.height_m[0] == pytest.approx(np.sum(s.grade * s.ds_m))
