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
