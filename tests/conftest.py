"""Shared fixtures and state generators for the tests."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

from cdqp import Controller, Params


@pytest.fixture(scope="session")
def params() -> Params:
    return Params()


@pytest.fixture(scope="session")
def controller(params) -> Controller:
    return Controller(params)


def pytest_sessionfinish(session, exitstatus):
    """In CI (``CI`` set) every optional dependency is installed: a skip is a failure."""
    if not os.environ.get("CI"):
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter is not None else []
    if skipped:
        reporter.write_line(f"CI: {len(skipped)} test(s) skipped; every extra is installed "
                            "in CI, so a skip means a missing dependency", red=True)
        session.exitstatus = 1
