"""The interpreted engine is the compiled simulator, bit for bit, in every mode
(docs/simulator.md, "Engines"), and ``engine="auto"`` picks and switches as documented."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numba
import numpy as np
import pytest

import cdqp.sim as S
from cdqp._infra.interpreted import twin, u01_python
from cdqp.errors import ConfigError
from cdqp.sim import _kernel as SK
from cdqp.sim import engine as E
from cdqp.sim.config import load_scenario
from cdqp.verify.zoh import _u01


def _same(x, y, path: str) -> None:
    """``x`` and ``y`` equal to the bit (arrays: dtype, shape and bytes)."""
    if isinstance(x, dict):
        assert x.keys() == y.keys(), path
        for k in x:
            _same(x[k], y[k], f"{path}.{k}")
    elif isinstance(x, np.ndarray):
        assert x.dtype == y.dtype and x.shape == y.shape, path
        assert x.tobytes() == y.tobytes(), path
    elif isinstance(x, float) and x != x:
        assert y != y, path
    else:
        assert type(x) is type(y) and x == y, (path, x, y)


def _assert_identical(a: S.SimResult, b: S.SimResult) -> None:
    for f in ("records", "events", "vehicles", "counters", "activity", "totals"):
        _same(getattr(a, f), getattr(b, f), f)
    assert a.platoon_size_hist.tobytes() == b.platoon_size_hist.tobytes()
    assert a.vehicle_steps == b.vehicle_steps and a.final_t == b.final_t
    assert (a.reference is None) == (b.reference is None)
    if a.reference is not None:
        _assert_identical(a.reference, b.reference)


# every mode of the simulator: controller, nominal driver, entry rule, imperfections and
# both controllers facing them, lanes, drag models, predecessor models, forms
MODES = {
    "paper": ("paper", ["duration=40"]),
    "draw_rule": ("paper", ["duration=30", "entry_rule=draw"]),
    "worst_case_cruise": ("paper", ["duration=30", "predecessor=worst_case",
                                    "leader_policy=cruise"]),
    "continuous_form": ("paper", ["duration=20", "form=continuous"]),
    "hussein_rakha": ("paper", ["duration=30", 'drag.name="hussein_rakha"']),
    "harder_braking_ahead": ("paper", ["duration=30", "params.a_min_ahead=-4.5"]),
    "idm_filter": ("paper", ["duration=30", "nominal=idm"]),
    "idm_standstill": ("paper", ["duration=30", "nominal=idm", "params.v_min=0"]),
    "robust_all": ("paper", ["duration=30", "uncertainty.gap_error=0.3",
                             "uncertainty.speed_error=0.1", "uncertainty.comm_delay=0.1",
                             "uncertainty.loss=0.2", "uncertainty.actuator_lag=0.2",
                             "uncertainty.record_measured=true"]),
    "nominal_worst_errors": ("paper", ["duration=30", "uncertainty.gap_error=0.3",
                                       "uncertainty.loss=0.2",
                                       "uncertainty.controller='nominal'",
                                       "uncertainty.errors='worst'",
                                       "uncertainty.delays='longest'",
                                       "uncertainty.comm_delay=0.2"]),
    "two_lanes": ("paper2", ["duration=40"]),
    "three_lanes_draw": ("paper", ["duration=30", "lanes=3", "entry_rule=draw"]),
}


@pytest.mark.filterwarnings("ignore::cdqp.errors.ContinuousFormWarning")
@pytest.mark.parametrize("mode", list(MODES))
def test_interpreted_is_the_compiled_simulator_bit_for_bit(mode):
    name, overrides = MODES[mode]
    sc = load_scenario(name, overrides)
    a = S.simulate(sc, 3, engine="interpreted")
    b = S.simulate(sc, 3, engine="compiled")
    assert a.info["engine"] == "interpreted" and b.info["engine"] == "compiled"
    assert a.vehicle_steps > 1000  # (a run with traffic, not an empty road)
    _assert_identical(a, b)


def test_a_python_backend_with_the_interpreted_bookkeeping_is_the_compiled_one():
    sc = load_scenario("paper", ["duration=8", "backend=osqp"])
    a = S.simulate(sc, 1, engine="interpreted")
    b = S.simulate(sc, 1, engine="compiled")
    assert a.vehicle_steps > 100
    _assert_identical(a, b)


def test_the_written_files_are_the_same_bytes(tmp_path):
    sc = load_scenario("paper", ["duration=30"])
    for engine in ("interpreted", "compiled"):
        S.write_run(S.simulate(sc, 0, engine=engine), tmp_path / engine, figures=False)
    for f in ("trajectories.parquet", "events.parquet", "vehicles.parquet", "config.toml"):
        assert (tmp_path / "interpreted" / f).read_bytes() == \
            (tmp_path / "compiled" / f).read_bytes(), f
    s = [json.loads((tmp_path / e / "summary.json").read_text())
         for e in ("interpreted", "compiled")]
    for x in s:
        del x["timing"]  # (the only block that may differ: times and the engine)
    assert s[0] == s[1]


def test_u01_in_python_integers_is_the_compiled_splitmix():
    compiled = numba.njit(_u01)  # (a register_jitable function: compiled code's)
    rng = np.random.default_rng(5)
    cases = [(0, 0, 0, 0), (2**62, 2**40, 2**31, 5), (-1, 3, 7, 1), (123, -5, 0, 2)]
    cases += [tuple(int(x) for x in rng.integers(0, 2**62, 4)) for _ in range(500)]
    for args in cases:
        assert u01_python(*args) == compiled(*args), args


def test_the_twin_calls_no_dispatcher():
    """Every function the interpreted simulator reaches is plain Python: nothing in the
    twin's modules is a numba dispatcher, and each copy points at the other copies."""
    mods = twin(SK.__name__, "cdqp.sim._lanes")
    assert {"cdqp.sim._kernel", "cdqp.sim._lanes", "cdqp.sim._decide", "cdqp.kernel",
            "cdqp.robust", "cdqp.drag", "cdqp.verify.zoh"} <= set(mods)
    spaces = {id(vars(m)) for m in mods.values()}
    for name, mod in mods.items():
        for attr, val in vars(mod).items():
            assert not type(val).__module__.startswith("numba.core.registry"), \
                (name, attr)
            g = getattr(val, "__globals__", None)
            if g is not None and g.get("__name__") in mods:
                assert id(g) in spaces, (name, attr)  # re-bound, not the original's


def test_an_interpreted_run_compiles_nothing(tmp_path):
    """In a fresh process with an empty numba cache, an interpreted paper run (and an IDM
    one) leaves the kernel uncompiled and numba's cache without a compiled kernel."""
    code = ("import cdqp.sim as S; from cdqp.sim import _kernel as SK, _lanes as LK;"
            "from cdqp.sim import _decide as D;"
            "from cdqp.sim.config import load_scenario;"
            "r = S.simulate(load_scenario('paper', ['duration=20']), 0,"
            " engine='interpreted');"
            "S.simulate(load_scenario('paper', ['duration=5', 'nominal=idm']), 0,"
            " engine='interpreted');"
            "print(r.info['engine'], len(SK.run_chunk.signatures),"
            " len(SK.step_pass.signatures) + len(D.idm_accel.signatures),"
            " len(LK.run_chunk_lanes.signatures))")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "nb")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, check=True).stdout.split()
    assert out == ["interpreted", "0", "0", "0"]
    compiled = [p for p in (tmp_path / "nb").rglob("*") if p.suffix in (".nbi", ".nbc")]
    assert compiled == []


def test_auto_interprets_a_first_short_run_and_compiles_past_the_budget(monkeypatch):
    sc = load_scenario("paper", ["duration=30"])
    monkeypatch.setattr(E, "_compiled_ready", lambda d: False)  # (as on a fresh install)
    monkeypatch.setattr(E, "_INTERPRETED_S", {"one_lane": 0.0, "lanes": 0.0})
    short = S.simulate(sc, 2)
    assert short.info["engine"] == "interpreted"
    assert E._INTERPRETED_S["one_lane"] == pytest.approx(short.sim_time)
    monkeypatch.setattr(E, "AUTO_INTERPRET_S", E._INTERPRETED_S["one_lane"] + 1e-6)
    switched = S.simulate(sc, 2)  # the budget runs out after its first chunk
    assert switched.info["engine"] == "interpreted, then compiled"
    assert switched.info["engine_switch_step"] == 100  # (one chunk of 100 periods)
    _assert_identical(switched, short)
    spent = E._INTERPRETED_S["one_lane"]
    after = S.simulate(sc, 2)  # spent: compiled from the start
    assert after.info["engine"] == "compiled" and E._INTERPRETED_S["one_lane"] == spent
    _assert_identical(after, short)


def test_auto_runs_compiled_once_the_kernel_is_cached(monkeypatch):
    monkeypatch.setattr(E, "_compiled_ready", lambda d: True)
    r = S.simulate(load_scenario("paper", ["duration=5"]), 0)
    assert r.info["engine"] == "compiled"


def test_projected_rest_is_rate_times_vehicles_times_steps():
    assert E._projected_rest(2.0, 1000, 50, 300) == pytest.approx(2.0 / 1000 * 50 * 300)
    assert E._projected_rest(0.0, 0, 0, 10) == 0.0


@pytest.mark.parametrize("engine", ["", "jit", None, 1, "Compiled"])
def test_an_unknown_engine_is_a_named_error(engine):
    with pytest.raises(ConfigError, match="engine"):
        S.simulate(load_scenario("paper", ["duration=1"]), 0, engine=engine)


def test_cli_engine_is_reported_in_the_summary(tmp_path, capsys):
    from cdqp.cli import main

    assert main(["simulate", "paper", "--set", "duration=10", "--engine", "interpreted",
                 "--no-figures", "--out", str(tmp_path / "r")]) == 0
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["timing"]["engine"] == "interpreted"
    assert summary["timing"]["engine_switch_step"] is None
    assert "(interpreted)" in capsys.readouterr().out


# Python's float arithmetic raises where compiled code goes on with inf/NaN: an extreme
# drag model overflows math.exp / float ** in the interpreter (review finding)
OVERFLOWING = {
    "zabat_exp": ["duration=20", "drag.c2=100000", "uncertainty.gap_error=3.0",
                  "uncertainty.errors='extreme'", "uncertainty.controller='nominal'"],
    "hussein_rakha_pow": ["duration=20", 'drag.name="hussein_rakha"', "drag.b=400",
                          "drag.gap_floor=10"],
}


@pytest.mark.parametrize("case", list(OVERFLOWING))
def test_auto_runs_compiled_where_python_arithmetic_raises(case, monkeypatch):
    import warnings

    with warnings.catch_warnings():  # (b = 400 overflows d**b in Assumption 1's check)
        warnings.simplefilter("ignore", RuntimeWarning)
        sc = load_scenario("paper", OVERFLOWING[case])
    with pytest.raises(ConfigError, match=r"engine='interpreted'.*OverflowError"):
        S.simulate(sc, 1, engine="interpreted")
    monkeypatch.setattr(E, "_compiled_ready", lambda d: False)  # (a fresh install)
    monkeypatch.setattr(E, "_INTERPRETED_S", {"one_lane": 0.0, "lanes": 0.0})
    a = S.simulate(sc, 1)
    assert a.info["engine"] == "interpreted, then compiled"
    assert a.info["engine_switch_step"] % 100 == 0  # (the chunk that raised, again)
    _assert_identical(a, S.simulate(sc, 1, engine="compiled"))


def test_auto_with_a_python_backend_does_not_compile_to_switch(monkeypatch):
    """The backend's solves dominate such a run: auto does not pay a compile for the
    bookkeeping around them (review finding: it switched and saved ~3 s of 19)."""
    monkeypatch.setattr(E, "_compiled_ready", lambda d: False)
    monkeypatch.setattr(E, "_INTERPRETED_S", {"one_lane": 99.0, "lanes": 0.0})
    monkeypatch.setattr(E, "AUTO_INTERPRET_S", 0.0)
    r = S.simulate(load_scenario("paper", ["duration=5", "backend=osqp"]), 1)
    assert r.info["engine"] == "interpreted"
    # (nor does its time, the backend's solves, count against the kernel's budget)
    assert E._INTERPRETED_S == {"one_lane": 99.0, "lanes": 0.0}
