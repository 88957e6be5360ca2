"""Results as tables: Result.to_dict, BatchResult.to_arrow/to_pandas, SimResult."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cdqp import Controller
from cdqp.errors import ParameterError

CTL = Controller()


def test_result_to_dict_is_json_ready_and_complete():
    r = CTL.filter({"v": 25.0, "gap": 3.0, "v_ahead": 25.0}, 0.5)
    d = r.to_dict()
    assert set(d) == set(r.__dataclass_fields__)
    assert d["active"] == ["safety"] and d["a_nominal"] == 0.5 and d["modified"] is True
    back = json.loads(json.dumps(d))
    assert back["accel"] == r.accel and back["status"] == r.status


def test_batch_to_arrow_has_one_row_per_vehicle_with_names():
    v = np.array([25.0, 25.0, 30.0, 21.0])
    gap = np.array([3.0, np.nan, 40.0, -1.0])
    va = np.array([25.0, np.nan, 30.0, 25.0])
    nom = np.array([1.0, -1.0, 3.0, 0.0])
    b = CTL.filter_batch(nom, v, gap, va)
    t = b.to_arrow()
    assert t.num_rows == 4 and t.schema.metadata[b"backend"] == b"closed_form"
    for i in range(4):
        r = b[i]
        assert t["accel"][i].as_py() == r.accel
        assert t["status"][i].as_py() == r.status and t["role"][i].as_py() == r.role
        assert tuple(t["active"][i].as_py()) == r.active
        assert tuple(t["conditions"][i].as_py()) == r.conditions
        assert tuple(t["violated"][i].as_py()) == r.violated
        assert t["modified"][i].as_py() == r.modified
    assert t["status"][3].as_py() == "emergency"  # the overlap
    df = b.to_pandas()
    assert list(df["status"]) == [b[i].status for i in range(4)]
    assert "a_nominal" not in CTL.solve_batch(v, gap, va).to_arrow().column_names


def test_sim_result_tables(tmp_path):
    from cdqp.sim import load_scenario, simulate

    r = simulate(load_scenario("paper", ["duration=5"]), 0)
    tr = r.to_arrow()
    assert tr.num_rows == len(r.records["t"])
    assert r.to_arrow("vehicles").num_rows == len(r.vehicles["state"])
    assert r.to_arrow("events").num_rows == len(r.events["time"])
    df = r.to_pandas("vehicles")
    assert len(df) == len(r.vehicles["state"]) and not math.isnan(df["entry_time"].min())
    with pytest.raises(ParameterError, match="table"):
        r.to_arrow("nope")
