"""Shared test fixtures: the real PX4 SITL (marker ``px4``), started once per test module."""

from __future__ import annotations

import pytest

from sim_bridge.px4_sitl import Px4Sitl, skip_reason


def pytest_configure(config):
    config.addinivalue_line("markers", "px4: needs the real PX4 SITL launcher ($PX4_SITL or "
                                       "../shared/px4-sitl/px4-sitl); skipped with the reason where absent")


def pytest_collection_modifyitems(config, items):
    reason = skip_reason()
    if reason is None:
        return
    skip = pytest.mark.skip(reason=f"real PX4 SITL not available: {reason}")
    for item in items:
        if "px4" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="module")
def px4_sih():
    """PX4 v1.15 SITL with its own SIH quad set to the F450, EKF aligned and its position
    estimate settled (Px4Sitl.wait_settled: ~5 s after alignment); one per test module."""
    px4 = Px4Sitl("sih", f450=True).start()
    try:
        px4.wait_ekf(90)
        px4.wait_settled(30.0)
        yield px4
    finally:
        px4.stop()
