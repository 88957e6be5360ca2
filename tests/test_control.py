"""The vehicle + controller as python-control systems, checked against cdqp itself.

Tolerances (one table, justified):

* ``SAMPLED_POS_TOL`` — the discrete-time interconnection and cdqp's simulator apply the
  same controller to the same states with the same exact zero-order-hold update, so
  they differ only by floating-point summation order: 1e-9 m over 20 s.
* ``CONT_POS_TOL`` / ``CONT_SPEED_TOL`` — the continuous-time interconnection (RK45,
  rtol = atol = 1e-8, max_step = dt/4) against a zero-order-hold integration of the same
  continuous-form law with a fine step h = 1 ms. The law switches (a leader goes from
  ``a_min`` to 0 at ``v_min``; a follower's active row changes), and a ZOH reference
  switches up to one step h late, so each switch can shift the speed by
  ``|Δa| h <= (a_max - a_min) h = 5e-3 m/s`` and the position by that times the remaining
  horizon; the ODE solver adds its own tolerance and the ``speed_tol`` projection (1e-3
  m/s). Over 10 s with a handful of switches: 1e-2 m/s and 0.05 m (observed: 2.3e-3 m/s
  and 1.7e-2 m).
"""

from __future__ import annotations

import numpy as np
import pytest

ct = pytest.importorskip("control")

from cdqp import Controller, ParameterError, Params  # noqa: E402
from cdqp.integrations.control_ import (  # noqa: E402
    controller_system,
    gap_sensor_system,
    platoon_system,
    simulate_platoon,
    vehicle_system,
)

SAMPLED_POS_TOL = 1e-9
SAMPLED_SPEED_TOL = 1e-9
CONT_POS_TOL = 0.05
CONT_SPEED_TOL = 1e-2

P0 = [60.0, 30.0, 0.0]
V0 = [24.0, 26.0, 28.0]


def _sim_platoon(duration: float):
    """cdqp's own simulator on the same three vehicles (hand-made traffic)."""
    from cdqp.sim import Scenario, simulate
    from cdqp.sim.scenario import Candidates

    n = len(P0)
    cand = Candidates(
        arrival_time=np.zeros(n), entry_position=np.array(P0),
        exit_position=np.full(n, 1750.0), initial_speed=np.array(V0),
        # u -> 1: the latest deadline of the paper's draw, which a vehicle never driving
        # below v_min cannot miss, so the deadline row stays inactive as in the systems
        deadline_u=np.full(n, 0.999999), initial=np.zeros(n, bool))
    sc = Scenario(duration=duration)
    return sc, simulate(sc, 0, candidates=cand)


def test_sampled_platoon_matches_cdqp_simulator():
    duration = 20.0
    sc, res = _sim_platoon(duration)
    resp = simulate_platoon(Controller(sc.params, sc.drag), P0, V0, duration)
    r = res.records
    n = len(P0)
    steps = round(duration / sc.params.dt)
    assert resp.outputs.shape == (3 * n, steps + 1)
    for i in range(n):
        sel = r["vehicle_id"] == i
        k = np.rint(r["t"][sel] / sc.params.dt).astype(int)
        assert k.size == steps  # the simulator records t_0 .. t_{K-1}
        np.testing.assert_allclose(resp.outputs[i, k], r["position"][sel], rtol=0,
                                   atol=SAMPLED_POS_TOL)
        np.testing.assert_allclose(resp.outputs[n + i, k], r["speed"][sel], rtol=0,
                                   atol=SAMPLED_SPEED_TOL)
        np.testing.assert_allclose(resp.outputs[2 * n + i, k], r["accel"][sel], rtol=0,
                                   atol=1e-9)
    # the run is not trivial: the followers brake and close up to a platoon
    gaps = resp.outputs[0, -1] - resp.outputs[1, -1]
    assert gaps < 10.0
    assert resp.outputs[2 * n + 1].min() < -0.5


def _zoh_reference(ctl: Controller, duration: float, h: float):
    """Fine zero-order-hold integration of the continuous-form law (speeds saturated)."""
    p = ctl.params
    pos = np.array(P0, float)
    vel = np.array(V0, float)
    n = pos.size
    steps = round(duration / h)
    every = round(p.dt / h)
    out_p, out_v = [pos.copy()], [vel.copy()]
    for k in range(steps):
        a = np.zeros(n)
        for i in range(n):
            s = {"v": float(np.clip(vel[i], p.v_min, p.v_max))}
            if i:
                va = float(np.clip(vel[i - 1], p.v_min, p.v_max))
                s.update(gap=float(pos[i - 1] - pos[i]), v_ahead=va,
                         a_ahead=float(min(max(a[i - 1], (p.v_min - va) / p.dt),
                                           (p.v_max - va) / p.dt)))
            a[i] = ctl.solve(s).accel
        pos = pos + vel * h + 0.5 * a * h * h
        vel = vel + a * h
        if (k + 1) % every == 0:
            out_p.append(pos.copy())
            out_v.append(vel.copy())
    return np.array(out_p).T, np.array(out_v).T


def test_continuous_platoon_matches_fine_zoh():
    duration = 10.0
    ctl = Controller(form="continuous")
    resp = simulate_platoon(ctl, P0, V0, duration)
    ref_p, ref_v = _zoh_reference(ctl, duration, h=1e-3)
    n = len(P0)
    assert ref_p.shape == (n, resp.time.size)
    np.testing.assert_allclose(resp.outputs[:n], ref_p, rtol=0, atol=CONT_POS_TOL)
    np.testing.assert_allclose(resp.outputs[n:2 * n], ref_v, rtol=0, atol=CONT_SPEED_TOL)
    # Lemma 1 (a <= 0 for every follower) and the speed floor hold along the response
    assert resp.outputs[2 * n:].max() <= 1e-12
    assert resp.outputs[n:2 * n].min() >= ctl.params.v_min - 1e-3


def test_systems_have_the_documented_signals():
    p = Params()
    veh = vehicle_system(p, name="v0")
    assert veh.state_labels == ["p", "v"] and veh.input_labels == ["a"]
    assert veh.output_labels == ["p", "v"] and veh.dt == p.dt
    assert vehicle_system(p, form="continuous").dt == 0
    ctl = controller_system(Controller(), name="c1")
    assert ctl.input_labels == ["v", "gap", "v_ahead", "a_ahead"]
    assert ctl.nstates == 0
    assert controller_system(Controller(predecessor="worst_case")).input_labels == [
        "v", "gap", "v_ahead"]
    assert controller_system(Controller(), leader=True).input_labels == ["v"]
    sensor = gap_sensor_system(p.replace(vehicle_length=4.0))
    assert sensor.output(0.0, [], [50.0, 20.0])[0] == pytest.approx(26.0)
    sys = platoon_system(Controller(), 3)
    assert sys.noutputs == 9 and sys.nstates == 6 and sys.ninputs == 0


def test_exact_zoh_step_of_the_vehicle():
    p = Params()
    veh = vehicle_system(p)
    x1 = veh.dynamics(0.0, [10.0, 25.0], [-3.0])
    assert x1 == pytest.approx([10.0 + 2.5 - 0.015, 24.7])


def test_bad_input_is_rejected():
    with pytest.raises(ParameterError, match="strictly decreasing"):
        simulate_platoon(Controller(), [0.0, 30.0], [25.0, 25.0], 1.0)
    with pytest.raises(ParameterError, match="duration"):
        simulate_platoon(Controller(), [30.0, 0.0], [25.0, 25.0], 0.0)
    with pytest.raises(ParameterError, match="n"):
        platoon_system(Controller(), 0)
    with pytest.raises(ParameterError, match="controller"):
        controller_system("closed_form")  # type: ignore[arg-type]


def test_controller_rejection_surfaces_as_state_error():
    from cdqp import StateError

    # a speed outside [v_min, v_max] is rejected by a strict controller, not silently held
    with pytest.raises(StateError, match="v"):
        simulate_platoon(Controller(strict=True), [60.0, 30.0], [24.0, 40.0], 1.0)
