"""The entry rule (issue 13 item 8): the feasible rule's speed, and the draw rule kept.

``Scenario.entry_rule = "feasible"`` (default) moves a newcomer's drawn speed to the
nearest speed at which the discard test admits it (:func:`feasible_entry_speed`);
``"draw"`` is the rule before, kept bit for bit (docs/simulator.md, "The entry rule").
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from cdqp import Params
from cdqp import kernel as K
from cdqp.drag import ZabatDrag
from cdqp.sim import Scenario, entry_feasible, load_scenario, simulate, summarize
from cdqp.sim._decide import ENTRY_SPEED_MARGIN, entry_code, feasible_entry_speed
from cdqp.sim.scenario import entry_speed

#: sha256 of ``run_digest(simulate(Scenario(), 0))`` computed *before* the feasible rule
#: existed (the kernel then always applied the draw rule), with the code of the commit
#: that added ``Scenario.entry_rule``: ``cdqp simulate paper --seed 0`` as a SimResult,
#: its records, events and vehicles (timing excluded). The draw rule must reproduce it.
DRAW_RULE_DIGEST = "5e84f24261e3a0bd19aa27e207bd755c9ca2eac2f4371995695d9d6ed15fec50"
#: the vehicles table's columns of a paper run before the feasible rule
DRAW_RULE_VEHICLE_COLUMNS = [
    "vehicle_id", "arrival_time", "entry_position", "exit_position", "initial_speed",
    "deadline_u", "state", "discard_reason", "entry_time", "exit_time", "deadline",
    "energy", "energy_baseline", "platoon_time", "min_gap", "time_on_road", "distance",
    "deadline_missed"]


def run_digest(res) -> str:
    """sha256 over the arrays of ``res.records``, ``res.events`` and ``res.vehicles``
    (sorted by name; name, dtype, shape and bytes of each)."""
    h = hashlib.sha256()
    for part in ("records", "events", "vehicles"):
        d = getattr(res, part)
        for k in sorted(d):
            a = np.ascontiguousarray(d[k])
            h.update(f"{part}.{k}:{a.dtype.str}:{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()


# ---- feasible_entry_speed against a brute-force grid ----------------------------------


def _random_case(rng, form, pred):
    v_min = 0.0 if rng.random() < 0.25 else 20.0
    a_min_ahead = None if rng.random() < 0.5 else float(rng.uniform(-6.0, -3.0))
    p = Params(v_min=v_min, a_min_ahead=a_min_ahead,
               vehicle_length=float(rng.choice([0.0, 4.5])))
    s = K.make_settings(p, ZabatDrag(), form, pred)
    lag = 0.0 if rng.random() < 0.5 else float(rng.uniform(0.0, 0.5))
    L = p.vehicle_length
    p0 = 100.0

    def gap():  # mostly spread out, sometimes near delta (the ends fall inside the range)
        if rng.random() < 0.7:
            return float(rng.uniform(p.delta - 0.5, 60.0))
        return float(p.delta + rng.exponential(2.0))

    has_a, has_b = bool(rng.random() < 0.85), bool(rng.random() < 0.85)
    va, vb = (float(x) for x in rng.uniform(p.v_min, p.v_max, 2))
    pa = p0 + L + gap()
    pb = p0 - L - gap()
    ab = float(rng.uniform(p.a_min, p.a_max)) if lag > 0 else 0.0
    vd = float(rng.uniform(p.v_min, p.v_max))
    return p, s, (L, p0), (has_a, pa, va, has_b, pb, vb, lag, ab), vd


@pytest.mark.parametrize("form", [K.FORM_SAMPLED, K.FORM_CONTINUOUS])
@pytest.mark.parametrize("pred", [K.PRED_COMMUNICATED, K.PRED_WORST_CASE])
def test_feasible_entry_speed_is_the_nearest_admissible_speed(form, pred):
    rng = np.random.default_rng(100 * form + pred)
    n_grid = 601
    counts = {"kept": 0, "moved": 0, "none": 0}
    for _ in range(250):
        p, s, (L, p0), args, vd = _random_case(rng, form, pred)
        grid = np.linspace(p.v_min, p.v_max, n_grid)
        h = grid[1] - grid[0]
        ok = np.array([entry_code(s, L, p0, float(v), *args) == 0 for v in grid])
        idx = np.flatnonzero(ok)
        # the admissible speeds form an interval (the derivation in docs/simulator.md)
        assert idx.size == 0 or idx[-1] - idx[0] + 1 == idx.size
        w = feasible_entry_speed(s, L, p0, vd, *args)
        if math.isnan(w):
            counts["none"] += 1
            assert idx.size == 0, "NaN although the grid finds admissible speeds"
            continue
        assert p.v_min <= w <= p.v_max
        assert entry_code(s, L, p0, w, *args) == 0
        if entry_code(s, L, p0, vd, *args) == 0:
            assert w == vd  # a speed that passes is kept, to the bit
            counts["kept"] += 1
            continue
        counts["moved"] += 1
        if idx.size == 0:  # an admissible interval narrower than the grid spacing
            for x in (w - h, w + h):
                if p.v_min <= x <= p.v_max:
                    assert entry_code(s, L, p0, x, *args) != 0
            continue
        best = abs(grid[idx] - vd).min()
        # no admissible grid speed is nearer (up to the 1 mm/s margin inside) ...
        assert abs(w - vd) <= best + ENTRY_SPEED_MARGIN + 1e-9
        assert abs(w - vd) >= best - h - 1e-9  # ... and it is the nearest up to the grid
        # it is an end of the interval moved the margin inside: a little more than the
        # margin nearer to the drawn speed fails (or the interval is narrower than two
        # margins and it is the midpoint)
        out = w + (-1.0 if w > vd else 1.0) * (ENTRY_SPEED_MARGIN + 1e-6)
        if p.v_min <= out <= p.v_max:
            assert entry_code(s, L, p0, out, *args) != 0 or \
                entry_code(s, L, p0, w - (out - w), *args) != 0
    assert min(counts.values()) >= 10, counts  # every kind of answer was exercised


def test_feasible_entry_speed_simple_cases():
    p = Params()
    s = K.make_settings(p, ZabatDrag())
    none = (False, 0.0, 0.0, False, 0.0, 0.0, 0.0, 0.0)
    assert feasible_entry_speed(s, 0.0, 100.0, 25.0, *none) == 25.0
    assert feasible_entry_speed(s, 0.0, 100.0, 40.0, *none) == p.v_max  # clamped
    assert feasible_entry_speed(s, 0.0, 100.0, 10.0, *none) == p.v_min
    assert math.isnan(feasible_entry_speed(s, 0.0, 100.0, math.nan, *none))
    # too close behind a vehicle ahead: slower; too close ahead of one behind: faster
    w = feasible_entry_speed(s, 0.0, 100.0, 33.0, True, 110.0, 20.0, False, 0.0, 0.0,
                             0.0, 0.0)
    assert p.v_min <= w < 33.0 and entry_code(s, 0.0, 100.0, w, True, 110.0, 20.0,
                                              False, 0.0, 0.0, 0.0, 0.0) == 0
    w = feasible_entry_speed(s, 0.0, 100.0, 20.0, False, 0.0, 0.0, True, 90.0, 33.0,
                             0.0, 0.0)
    assert 20.0 < w <= p.v_max
    # closer than delta, or squeezed from both sides: none
    assert math.isnan(feasible_entry_speed(s, 0.0, 100.0, 25.0, True, 101.0, 33.0,
                                           False, 0.0, 0.0, 0.0, 0.0))
    assert math.isnan(feasible_entry_speed(s, 0.0, 100.0, 25.0, True, 105.0, 20.0,
                                           True, 95.0, 33.0, 0.0, 0.0))


def test_entry_speed_python_api():
    p = Params()
    assert entry_speed(p, 100.0, 25.0) == 25.0
    v = entry_speed(p, 100.0, 33.0, ahead=(110.0, 20.0))
    assert v is not None and v < 33.0
    assert entry_feasible(p, 100.0, v, ahead=(110.0, 20.0))
    assert not entry_feasible(p, 100.0, 33.0, ahead=(110.0, 20.0))
    assert entry_speed(p, 100.0, 25.0, ahead=(101.0, 25.0)) is None
    sc = Scenario(form="continuous")
    v = entry_speed(sc, 100.0, 20.0, behind=(90.0, 33.0))
    assert v is not None and entry_feasible(sc, 100.0, v, behind=(90.0, 33.0))


# ---- the rules in a run ---------------------------------------------------------------


def test_draw_rule_is_the_rule_before():
    res = simulate(Scenario(entry_rule="draw"), 0)
    assert run_digest(res) == DRAW_RULE_DIGEST
    assert res.to_arrow("vehicles").column_names == DRAW_RULE_VEHICLE_COLUMNS
    s = summarize(res)
    assert "entry_speed_adjusted" not in s
    assert (s["entered"], s["discarded"]) == (125, 17)
    # the feasible rule (default) adds one column and one summary key
    res = simulate(Scenario(), 0)
    cols = res.to_arrow("vehicles").column_names
    assert cols == [*DRAW_RULE_VEHICLE_COLUMNS[:5], "entry_speed",
                    *DRAW_RULE_VEHICLE_COLUMNS[5:]]
    assert summarize(res)["entry_speed_adjusted"] == res.counters["entry_speed_adjusted"]


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_feasible_rule_admits_at_least_as_many_and_stays_safe(seed):
    sc = Scenario()
    res = simulate(sc, seed, record_every=0)
    ref = simulate(sc.replace(entry_rule="draw"), seed, record_every=0)
    s, r = summarize(res), summarize(ref)
    assert s["entered"] >= r["entered"]
    assert s["safety"]["collisions"] == 0
    assert s["safety"]["min_gap_m"] >= sc.params.delta
    veh = res.vehicles
    c = res.candidates
    entered = (veh["state"] == 1) | (veh["state"] == 2)
    v0 = veh["entry_speed"][entered]
    assert np.all(np.isnan(veh["entry_speed"][~entered]))
    p = sc.params
    assert np.all((p.v_min <= v0) & (v0 <= p.v_max))
    moved = v0 != c.initial_speed[entered]
    assert int(moved.sum()) == s["entry_speed_adjusted"] > 0
    # the deadline is the one of the speed it entered with
    t0 = veh["entry_time"][entered]
    d = c.exit_position[entered] - c.entry_position[entered]
    fast = d / v0
    np.testing.assert_array_equal(
        veh["deadline"][entered],
        t0 + fast + c.deadline_u[entered] * (d / p.v_min - fast))


def test_feasible_rule_with_an_actuator_lag_and_a_harder_braking_ahead():
    over = ["uncertainty.actuator_lag=0.3", "params.a_min_ahead=-4.0"]
    sc = load_scenario("paper", over)
    res = summarize(simulate(sc, 1, record_every=0))
    ref = summarize(simulate(sc.replace(entry_rule="draw"), 1, record_every=0))
    assert res["entered"] >= ref["entered"]
    assert res["entry_speed_adjusted"] > 0
    assert res["safety"]["collisions"] == 0
    assert res["safety"]["min_gap_m"] >= sc.params.delta


def test_feasible_rule_at_standstill_v_min_0():
    sc = load_scenario("paper", ["params.v_min=0", "nominal=idm", "duration=60"])
    res = simulate(sc, 2, record_every=0, compare=False)
    s = summarize(res)
    ref = summarize(simulate(sc.replace(entry_rule="draw"), 2, record_every=0,
                             compare=False))
    assert s["entered"] >= ref["entered"]
    assert s["safety"]["collisions"] == 0
    v0 = res.vehicles["entry_speed"]
    assert np.nanmin(v0) >= 0.0


def test_the_20_seed_table_example_runs(tmp_path):
    """``examples/entry_rule.py`` (docs/simulator.md's table), on 2 seeds."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).parents[1] / "examples" / "entry_rule.py"
    out = subprocess.run([sys.executable, str(script), "2"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=600, check=True).stdout
    assert "| `feasible` |" in out and "| `draw` |" in out and "| paper" in out
