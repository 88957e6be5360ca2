"""``cdqp bench <name> --quick`` runs and leaves well-formed JSON and a figure.

Benchmarks print; these tests check structure and physical sense, not speed.
"""

from __future__ import annotations

import json
import math

import pytest

from cdqp.bench.cli import BENCHMARKS
from cdqp.cli import main


def _run(name, tmp_path, capsys):
    out = tmp_path / name
    assert main(["bench", name, "--quick", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    json_name, png_name = BENCHMARKS[name]
    data = json.loads((out / json_name).read_text("utf-8"))
    assert (out / png_name).stat().st_size > 1000
    assert f"wrote {out / json_name}" in text
    return data, text


def _positive(x):
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_bench_controller_quick(tmp_path, capsys):
    data, text = _run("controller", tmp_path, capsys)
    assert data["quick"] is True
    assert _positive(data["solve_state_s"]["median"])
    assert [r["n"] for r in data["batch"]] == [10**3, 10**4]
    assert all(_positive(r["ns_per_vehicle_reuse"]) for r in data["batch"])
    parts = data["breakdown_ns_per_vehicle_one_thread"]
    assert sorted(parts) == ["filter kernel, bench states", "filter kernel, followers only",
                             "filter kernel, leaders only", "filter validation",
                             "kernel, bench states", "kernel, followers only",
                             "kernel, leaders only", "robust kernel, bench states",
                             "robust kernel, followers only", "robust kernel, leaders only",
                             "validation"]
    assert all(_positive(x) for x in parts.values())
    lows = data["breakdown_min_ns_per_vehicle_one_thread"]
    assert sorted(lows) == sorted(parts) and all(0 < lows[k] <= parts[k] for k in parts)
    assert "batch ns/veh" in text
    _check_filter_figures(data, text)
    _check_robust_figures(data, text)


def _check_filter_figures(data, text):
    """filter and filter_batch are measured in the same run as solve and solve_batch,
    with their ratios and the targets reported (never asserted: tests do not time)."""
    for key in ("solve_state_s", "solve_mapping_s", "filter_state_s", "filter_mapping_s"):
        s = data[key]
        assert _positive(s["median"]) and s["min"] <= s["median"] <= s["max"]
    assert data["filter_nominal"] == 1.0

    def check_ratio(r, num, den, num_min=None, den_min=None):
        assert r["of_medians"] == pytest.approx(num / den)
        if num_min is not None:
            assert r["of_mins"] == pytest.approx(num_min / den_min)
        assert r["paired_min"] <= r["paired_median"] <= r["paired_max"]
        assert all(_positive(x) for x in r.values())

    for form in ("state", "mapping"):
        f, s = data[f"filter_{form}_s"], data[f"solve_{form}_s"]
        check_ratio(data["filter_over_solve"][form], f["median"], s["median"], f["min"],
                    s["min"])
    for r in data["batch"]:
        for key in ("filter_ns_per_vehicle_reuse", "filter_ns_per_vehicle_alloc",
                    "filter_ns_per_vehicle_copy", "ns_per_vehicle_alloc"):
            assert _positive(r[key])
        assert (r["filter_ns_per_vehicle_reuse_min"] <= r["filter_ns_per_vehicle_reuse"]
                <= r["filter_ns_per_vehicle_reuse_max"])
        check_ratio(r["filter_over_solve_reuse"], r["filter_ns_per_vehicle_reuse"],
                    r["ns_per_vehicle_reuse"], r["filter_ns_per_vehicle_reuse_min"],
                    r["ns_per_vehicle_reuse_min"])
        check_ratio(r["filter_over_solve_alloc"], r["filter_ns_per_vehicle_alloc"],
                    r["ns_per_vehicle_alloc"])
    t = data["targets"]
    assert t["ratio"] == 1.1 and t["filter_batch_n"] == 10**4
    assert t["filter_per_call"] == data["filter_over_solve"]["state"]["of_medians"]
    assert t["filter_batch_per_vehicle"] == (
        data["batch"][-1]["filter_over_solve_reuse"]["of_medians"])
    assert t["filter_per_call_met"] == (t["filter_per_call"] <= 1.1)
    assert t["filter_batch_per_vehicle_met"] == (t["filter_batch_per_vehicle"] <= 1.1)
    assert "filter(VehicleState, a_nom)" in text and "filter_batch" in text
    assert "target filter/solve per call <= 1.10" in text


def _check_robust_figures(data, text):
    """The robust rows (issue 12): solve and solve_batch with the bench's one fixed
    Uncertainty, every bound non-zero, measured in the same run as the nominal ones,
    with their robust/nominal ratios and the 1.5x target reported (never asserted)."""
    from cdqp import Uncertainty
    from cdqp.bench.controller import ROBUST_STATE, ROBUST_UNCERTAINTY

    u = data["robust_uncertainty"]
    assert u == Uncertainty(**ROBUST_UNCERTAINTY).as_dict()
    assert all(u[k] > 0 for k in ("gap_error", "speed_error", "comm_delay", "actuator_lag"))
    assert data["robust_state"] == ROBUST_STATE
    for form in ("state", "mapping"):
        r, s = data[f"robust_solve_{form}_s"], data[f"solve_{form}_s"]
        assert _positive(r["median"]) and r["min"] <= r["median"] <= r["max"]
        ratio = data["robust_over_nominal"][form]
        assert ratio["of_medians"] == pytest.approx(r["median"] / s["median"])
        assert ratio["of_mins"] == pytest.approx(r["min"] / s["min"])
        assert ratio["paired_min"] <= ratio["paired_median"] <= ratio["paired_max"]
    for r in data["batch"]:
        for key in ("robust_ns_per_vehicle_reuse", "robust_ns_per_vehicle_alloc",
                    "robust_ns_per_vehicle_copy"):
            assert _positive(r[key])
        assert (r["robust_ns_per_vehicle_reuse_min"] <= r["robust_ns_per_vehicle_reuse"]
                <= r["robust_ns_per_vehicle_reuse_max"])
        reuse = r["robust_over_nominal_reuse"]
        assert reuse["of_medians"] == pytest.approx(r["robust_ns_per_vehicle_reuse"]
                                                    / r["ns_per_vehicle_reuse"])
        assert reuse["of_mins"] == pytest.approx(r["robust_ns_per_vehicle_reuse_min"]
                                                 / r["ns_per_vehicle_reuse_min"])
        assert r["robust_over_nominal_alloc"]["of_medians"] == pytest.approx(
            r["robust_ns_per_vehicle_alloc"] / r["ns_per_vehicle_alloc"])
    t = data["targets"]
    assert t["robust_ratio"] == 1.5 and t["robust_batch_n"] == 10**4
    assert t["robust_per_call"] == data["robust_over_nominal"]["state"]["of_medians"]
    assert t["robust_per_call_mapping"] == (
        data["robust_over_nominal"]["mapping"]["of_medians"])
    assert t["robust_batch_per_vehicle"] == (
        data["batch"][-1]["robust_over_nominal_reuse"]["of_medians"])
    for key in ("robust_per_call", "robust_per_call_mapping", "robust_batch_per_vehicle"):
        assert t[key + "_met"] == (t[key] <= 1.5)
    assert "robust solve(VehicleState)" in text and "robust_batch" in text
    assert "robust/nom. per vehicle (reuse)" in text
    assert "target robust/nominal per call (VehicleState) <= 1.50" in text
    assert "target robust/nominal solve_batch per vehicle at N = 10000 <= 1.50" in text


def test_robust_bench_inputs_are_in_the_model():
    """The robust batch fields: own accelerations in [a_min, a_max], ages from
    {0, dt, 2 dt} (2 dt = the bench's comm_delay bound), an actual acceleration ahead
    in [a_min, a_max]; none where nothing is communicated; accepted by solve_batch."""
    import numpy as np

    from cdqp import Controller, Params, Uncertainty
    from cdqp.bench.controller import ROBUST_STATE, ROBUST_UNCERTAINTY, _robust_inputs, _states

    p = Params()
    assert ROBUST_UNCERTAINTY["comm_delay"] == pytest.approx(2 * p.dt)
    v, gap, va, aa = _states(p, 2000, np.random.default_rng(0))
    a, age, act = _robust_inputs(p, aa, np.random.default_rng(1))
    sent = ~np.isnan(aa)
    assert ((p.a_min <= a) & (a <= p.a_max)).all()
    assert set(np.round(age[sent] / p.dt).tolist()) == {0.0, 1.0, 2.0}
    assert (age[~sent] == 0).all() and np.isnan(act[~sent]).all()
    assert ((p.a_min <= act[sent]) & (act[sent] <= p.a_max)).all()
    ctl = Controller(p, uncertainty=Uncertainty(**ROBUST_UNCERTAINTY))
    assert ctl.robust
    res = ctl.solve_batch(v, gap, va, aa, a=a, a_ahead_age=age, a_ahead_actual=act)
    assert np.isfinite(res.accel).all()
    # the per-call state: the same kind of work as the nominal one (interior, no row)
    r = ctl.solve({"v": 28.0, "gap": 35.0, "v_ahead": 24.0, "a_ahead": -1.0,
                   **ROBUST_STATE})
    assert r.status == "optimal" and r.active == () and r.accel == 0.0


def test_bench_simulator_quick(tmp_path, capsys):
    data, text = _run("simulator", tmp_path, capsys)
    assert len(data["cases"]) >= 2
    for c in data["cases"]:
        assert c["vehicle_steps"] > 0
        assert c["sim_time_min_s"] <= c["sim_time_median_s"] <= c["sim_time_max_s"]
        assert _positive(c["vehicle_steps_per_s_median"])
    assert "veh-steps/s" in text and "paper" in text


def test_bench_solvers_quick(tmp_path, capsys):
    data, text = _run("solvers", tmp_path, capsys)
    assert data["quick"] is True
    cf = data["single"]["closed_form"]
    assert cf["failures"] == 0 and cf["max_disagreement"] == 0.0
    for r in data["single"].values():
        assert r["min"] <= r["median"] <= r["max"]
        assert r["max_disagreement"] < 1e-3
    assert "closed_form" in text
    if "osqp" in data["single"]:
        # OSQP 1.1.3 prints this from C on solves without an active row (osqp#785); the
        # backend no longer polishes there, and the raw-solver timing (which does) is
        # captured: never in the table
        assert not any(line.startswith("Polishing") for line in text.splitlines())


def test_bench_sumo_quick(tmp_path, capsys):
    pytest.importorskip("libsumo")
    data, text = _run("sumo", tmp_path, capsys)
    assert [c["n"] for c in data["cases"]] == [100, 1000]
    for c in data["cases"]:
        for key in ("cdqp", "sumo"):
            r = c[key]["veh_steps_per_s"]
            assert _positive(r["median"]) and r["min"] <= r["median"] <= r["max"]
            ns = c[key]["ns_per_veh_step"]["median"]
            assert ns == pytest.approx(1e9 / r["median"])
        assert c["ratio"]["median"] == pytest.approx(
            c["cdqp"]["veh_steps_per_s"]["median"] / c["sumo"]["veh_steps_per_s"]["median"])
        assert c["ratio"]["min"] <= c["ratio"]["max"]
        assert c["road_m"] > 9.0 * c["n"]
    assert "cdqp/SUMO" in text and data["setup"]["sumo_step_method"] == "ballistic"


def test_sumo_bench_population_is_the_same_road_for_both(tmp_path):
    """SUMO loads the cdqp population exactly (positions, count, speed), nobody exits."""
    pytest.importorskip("libsumo")
    from cdqp.bench.sumo import V0, _population, _SumoRoad

    sc, cand = _population(300, 20)
    assert len(cand) == 300
    assert sc.on_ramps == () and sc.off_ramps == ()
    assert set(cand.exit_position) == {sc.road_length}
    road = _SumoRoad(sc, cand, tmp_path)
    T = road.libsumo
    T.start(road._args("--load-state", str(road.state)))
    try:
        assert T.vehicle.getIDCount() == 300
        x = [T.vehicle.getPosition(f"v{i}")[0] for i in range(300)]
        assert x == pytest.approx(list(cand.entry_position), abs=1e-5)
        assert T.vehicle.getSpeed("v7") == pytest.approx(V0)
        T.simulationStep()
        assert T.vehicle.getPosition("v7")[0] > x[7]
    finally:
        T.close()
    elapsed, vsteps, _ = road.time_steps(20)
    assert vsteps == 20 * 300 and elapsed > 0


def test_bench_unknown_name_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as info:
        main(["bench", "nope"])
    assert info.value.code == 2


def test_bench_startup_quick(tmp_path, capsys):
    """The start-up benchmark times every case in fresh interpreters, the first
    simulate with an empty numba cache; ratios are to the numpy+numba baseline."""
    data, text = _run("startup", tmp_path, capsys)
    cases = data["cases"]
    for name in ("import numpy, numba (baseline)", "import cdqp", "cdqp --help",
                 "cdqp --version", "cdqp simulate paper, first run (empty numba cache)",
                 "cdqp simulate paper, second run"):
        assert _positive(cases[name]["median"]), name
        assert name in text
    assert data["ratios_to_baseline"]["import numpy, numba (baseline)"] == 1.0
    # (quick: the compiled rows are the full run's only)
    assert not any(name.startswith("--engine compiled") for name in cases)
