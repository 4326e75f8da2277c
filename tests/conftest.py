"""Shared test fixtures: the real PX4 SITL (marker ``px4``), started once per test module; and
the rule that CI runs everything.

On a user's machine a test whose peer is missing (the PX4 SITL launcher, the PostgreSQL server
bin/test starts, systemd-analyze, a dev package) skips with the reason. Under ``CI=true`` any
skip fails the run, with its reason: CI must not go green with a layer of the suite unrun. The
opt-in soak (marker ``soak``, ``$SOAK_S``) is deselected unless asked for, not skipped: it is
not part of the suite.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from sim_bridge.px4_sitl import Px4Sitl, skip_reason

IN_CI = os.environ.get("CI", "").lower() in ("true", "1", "yes")


def pytest_configure(config):
    config.addinivalue_line("markers", "px4: needs the real PX4 SITL launcher ($PX4_SITL or "
                                       "../shared/px4-sitl/px4-sitl); skipped with the reason where absent")
    config.addinivalue_line("markers", "realtime: flies processes on the wall clock with tight timing; "
                                       "bin/test runs it with the px4 modules, at normal CPU priority")
    config.addinivalue_line("markers", "soak: the opt-in long soak; deselected unless $SOAK_S is set")
    config.addinivalue_line("markers", "px4_extra: an opt-in real-PX4 flight beyond the suite's 15 minutes; "
                                       "deselected unless $PX4_EXTRA=1")


def pytest_collection_modifyitems(config, items):
    if not float(os.environ.get("SOAK_S", "0") or 0) > 0:
        soak = [item for item in items if item.get_closest_marker("soak") is not None]
        if soak:
            config.hook.pytest_deselected(items=soak)
            items[:] = [item for item in items if item.get_closest_marker("soak") is None]
    if os.environ.get("PX4_EXTRA", "") != "1":
        extra = [item for item in items if item.get_closest_marker("px4_extra") is not None]
        if extra:
            config.hook.pytest_deselected(items=extra)
            items[:] = [item for item in items if item.get_closest_marker("px4_extra") is None]
    reason = skip_reason()
    if reason is None:
        return
    skip = pytest.mark.skip(reason=f"real PX4 SITL not available: {reason}")
    for item in items:
        # the marker, not item.keywords: keywords include the path's parts, so a checkout in a
        # directory named px4 would skip every test
        if item.get_closest_marker("px4") is not None:
            item.add_marker(skip)


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session, exitstatus):
    if not IN_CI:
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter is not None else []
    if not skipped:
        return
    reporter.ensure_newline()
    reporter.write_sep("=", f"CI=true: {len(skipped)} skipped, and CI runs everything", red=True, bold=True)
    for rep in skipped:
        where, why = rep.nodeid, rep.longrepr[-1] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)
        reporter.write_line(f"SKIPPED IN CI {where}: {why}")
    if session.exitstatus in (pytest.ExitCode.OK, pytest.ExitCode.NO_TESTS_COLLECTED):
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def _settled_sih(keep_console_log: Path | None = None) -> Px4Sitl:
    px4 = Px4Sitl("sih", f450=True, keep_logs=keep_console_log, keep_ulogs=False).start()
    try:
        px4.wait_ekf(90)
        px4.wait_settled(30.0)
    except BaseException:
        px4.stop()
        raise
    return px4


class Px4SihPool:
    """The module's PX4 SIH (F450), started on first use; :meth:`fresh` gives a PX4 on which
    nothing has flown yet, starting a new one if a flight was flown on the current one. PX4
    SIH's EKF2 degrades over a module's flights (its height 0.6-1.2 m off on a second or later
    flight, a take-off hold that never settled, the vehicle flown into the ground; docs/
    companion.md, "PX4 SIH"), so each tracked flight gets a fresh estimator (~40 s a start)."""

    def __init__(self, log_dir: Path | None = None):
        """``log_dir``: where each PX4's console log is kept when it stops (``px4_<n>/px4.log``):
        PX4 says there why it refused an arming or a mode, which a flight over DDS cannot hear."""
        self.px4: Px4Sitl | None = None
        self.flights = 0
        self.log_dir = log_dir
        self.started = 0

    def get(self) -> Px4Sitl:
        if self.px4 is None:
            self.started += 1
            keep = self.log_dir / f"px4_{self.started}" if self.log_dir is not None else None
            self.px4, self.flights = _settled_sih(keep), 0
        return self.px4

    def fresh(self) -> Px4Sitl:
        if self.px4 is not None and self.flights:
            self.close()
        px4 = self.get()
        self.flights += 1       # the caller flies on it
        return px4

    def close(self) -> None:
        if self.px4 is not None:
            self.px4.stop()
            self.px4 = None


@pytest.fixture(scope="module")
def px4_sih_pool(tmp_path_factory):
    pool = Px4SihPool(tmp_path_factory.mktemp("px4_sih"))
    try:
        yield pool
    finally:
        pool.close()


@pytest.fixture
def px4_sih(px4_sih_pool):
    """PX4 v1.15 SITL with its own SIH quad set to the F450, EKF aligned and its position
    estimate settled (Px4Sitl.wait_settled); the module's current one (Px4SihPool)."""
    return px4_sih_pool.get()


@pytest.fixture
def px4_sih_fresh(px4_sih_pool):
    """As px4_sih, but one on which no flight has been flown yet (a new PX4 if need be)."""
    return px4_sih_pool.fresh()
