"""Every example in ``examples/`` runs as it stands (the README promises it)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).parents[1] / "examples"


def _run(script: str, *args: str, cwd: Path) -> str:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=600,
                          check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_controller_basic(tmp_path):
    out = _run("controller_basic.py", cwd=tmp_path)
    assert "status=emergency" in out and "infeasible1" in out


def test_simulate_paper(tmp_path):
    out = _run("simulate_paper.py", cwd=tmp_path)
    summary = json.loads((tmp_path / "runs/example-paper/summary.json").read_text())
    assert summary["safety"]["collisions"] == 0
    assert (tmp_path / "runs/example-paper/figures/position_time_steady.png").stat().st_size
    assert "worst-case predecessor" in out


def test_robustness_price(tmp_path):
    """The price-of-robustness sweeps (docs/robustness.md §9), smallest form."""
    import csv

    _run("robustness_price.py", "--out", "price", "--seeds", "1", "--quick",
         "--workers", "1", cwd=tmp_path)
    rows = list(csv.DictReader((tmp_path / "price/price.csv").open()))
    assert len(rows) == 2 * 7  # 5 bounds (2 of them two ways) x 2 values
    assert all(int(r["collisions"]) == 0 and int(r["runs"]) == 1 for r in rows)
    base = [r for r in rows if float(r["value"]) == 0.0]
    assert len({r["platoons.share_of_vehicle_time.median"] for r in base}) == 1
    assert (tmp_path / "price/robustness_price.png").stat().st_size > 10_000


def test_control_platoon(tmp_path):
    pytest.importorskip("control")
    out = _run("control_platoon.py", cwd=tmp_path)
    assert out.count("smallest gap on the way") == 2


def test_sumo_paper(tmp_path):
    pytest.importorskip("libsumo")
    out = _run("sumo_paper.py", "10", cwd=tmp_path)
    assert "0 collisions reported by SUMO" in out
    assert (tmp_path / "runs/example-sumo/comparison.md").is_file()


@pytest.mark.parametrize("nominal", ["acc", "idm"])
def test_acc_filter(tmp_path, nominal):
    """The nominal ACC/IDM alone runs into the braking leader; filtered, the exact
    in-period minimum of the gap never goes below delta and nothing is an emergency."""
    args = ("--nominal", nominal) if nominal == "idm" else ()  # acc: the defaults
    out = _run("acc_filter.py", *args, cwd=tmp_path)
    folder = tmp_path / "runs/acc_filter"
    res = json.loads((folder / "results.json").read_text())
    assert res["nominal"] == nominal
    delta = res["params"]["delta"]
    raw, safe = res["unfiltered"], res["filtered"]
    assert raw["collisions"] > 0 and raw["min_gap"] < 0.0 < raw["delta_violations"]
    assert raw["steps_modified"] == 0 and raw["max_abs_correction"] == 0.0
    assert safe["collisions"] == 0 and safe["delta_violations"] == 0
    assert safe["min_gap"] >= delta and safe["min_gap"] <= safe["min_gap_sampled"]
    assert 0 < safe["steps_modified"] < safe["steps"]
    assert safe["max_abs_correction"] > 0.0
    assert safe["status_counts"] == {"optimal": safe["steps"]}
    assert sum(safe["modified_by"].values()) == safe["steps_modified"]
    assert any("safety" in rows for rows in safe["modified_by"])
    assert (folder / "acc_filter.png").stat().st_size > 10_000
    assert "unfiltered" in out and f"{raw['min_gap']:.3f}" in out


def test_lanes_compare(tmp_path):
    """One lane vs two (docs/lanes.md §7), two seeds: the table and the figure."""
    out = _run("lanes_compare.py", "--seeds", "2", "--figure", "lanes.png", "--csv",
               "lanes.csv", cwd=tmp_path)
    rows = [r for r in out.splitlines() if r.startswith("| ") and "lane" in r
            and not r.startswith("| case")]
    assert len(rows) == 4
    assert all(r.rstrip(" |").endswith("| 0") for r in rows)  # no collisions
    assert (tmp_path / "lanes.png").stat().st_size > 10_000
    assert len((tmp_path / "lanes.csv").read_text().splitlines()) == 1 + 4 * 2
