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


# Tests that compile the same numba kernels run in one pytest-xdist worker (``--dist
# loadgroup``, pyproject.toml), so that a cold run compiles each kernel family once
# rather than once per worker; the others are spread over the workers.
_COMPILE_GROUPS = {
    # the verifier's kernels (zoh, robust, lanes, theorems, rss, filter)
    "verify": ("test_verify.py", "test_robust.py", "test_lane_condition.py",
               "test_rss.py", "test_sampled_safety.py", "test_stop_and_go.py",
               "test_plant.py", "test_response.py", "test_control.py"),
    # the simulator's kernels, compiled (the engines' identity, the benchmark)
    "simulator": ("test_interpreted.py", "test_bench_cli.py"),
}
_GROUP_OF = {f: g for g, files in _COMPILE_GROUPS.items() for f in files}
# Both groups compile the controller's decision kernels (build_rows, decide,
# decide_filter: cached dispatchers, ~12 s) first thing. The verify group begins with
# these tests, which compile none, so that by the time it needs them the other worker
# has compiled them into numba's on-disk cache and this one loads them (a cold run).
# (not test_startup's import test: its subprocess solves, which compiles them)
_VERIFY_FIRST = ("tests/test_docs.py::", "tests/test_typing.py::",
                 "tests/test_one_signature.py::",
                 "tests/test_startup.py::test_help_and_version",
                 "tests/test_startup.py::test_unknown_attributes")


def _group(item) -> str | None:
    if item.nodeid.startswith(_VERIFY_FIRST):
        return "verify"
    if item.nodeid.startswith("tests/test_cli_bad_input.py::test_verify_report"):
        return "verify"
    if item.nodeid == "tests/test_startup.py::test_the_first_run_says_it_compiles":
        return "simulator"  # (it runs the compiled simulator)
    return _GROUP_OF.get(item.path.name)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    for item in items:
        group = _group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
    # (a worker runs its group in collection order: the kernel-free tests first)
    items.sort(key=lambda item: not item.nodeid.startswith(_VERIFY_FIRST))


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
