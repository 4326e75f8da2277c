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


def _settled_sih(keep_console_log: Path | None = None, own_network: bool = False) -> Px4Sitl:
    """A PX4 SIH, aligned and settled; booted ``own_network`` beside a flight, it boots in the
    background (Px4Sitl.to_background: its SCHED_FIFO threads below the flight's processes; a
    DDS flight's round trip went to 3 ticks beside one booting at its own priorities, 2026-12-24)
    and stays there until taken (Px4SihPool)."""
    px4 = Px4Sitl("sih", f450=True, keep_logs=keep_console_log, keep_ulogs=False, own_network=own_network).start()
    try:
        if own_network:
            px4.to_background()
        px4.wait_ekf(90)
        if own_network:
            px4.to_background()          # and the threads its start script started since
        px4.wait_settled(30.0)
    except BaseException:
        px4.stop()
        raise
    return px4


#: the fixtures that fly the pool's PX4 SIH; px4_sih_fresh ones need one on which nothing has flown
POOL_FIXTURES = ("px4_sih", "px4_sih_fresh")


class Px4SihPool:
    """The session's PX4 SIH (F450), started on first use; :meth:`fresh` gives a PX4 on which
    nothing has flown yet, starting a new one if a flight was flown on the current one. PX4
    SIH's EKF2 degrades over a module's flights (its height 0.6-1.2 m off on a second or later
    flight, a take-off hold that never settled, the vehicle flown into the ground; docs/
    companion.md, "PX4 SIH"), so each tracked flight gets a fresh estimator: ~45 s a start, 38 s
    of it EKF2's tilt alignment on SIH's noisy accelerometer.

    Where a PX4 can have a network namespace of its own (``px4_sitl.can_own_network``: root,
    unshare, nsenter, ip), each does, and the next one a later test will need boots while the
    current one flies (``users``: the session's tests that fly the pool, in run order; the first
    from the session's start, beside the modules before). A test reaches its PX4 from inside
    ``Px4Sitl.network()`` (the px4_sih fixtures enter it). Elsewhere one PX4 at a time, started
    when asked for, and stopped at the end of the last module using it (it holds PX4's ports)."""

    def __init__(self, log_dir: Path | None = None, users: list[tuple[str, str, bool]] | None = None,
                 own_network: bool | None = None):
        """``log_dir``: where each PX4's console log is kept when it stops (``px4_<n>/px4.log``):
        PX4 says there why it refused an arming or a mode, which a flight over DDS cannot hear.
        ``users``: (node id, module, wants a fresh PX4) of each test that will fly the pool."""
        from concurrent.futures import ThreadPoolExecutor

        from sim_bridge.px4_sitl import can_own_network

        self.px4: Px4Sitl | None = None
        self.flights = 0
        self.log_dir = log_dir
        self.started = 0
        self.users = list(users or [])
        self.own_network = can_own_network() if own_network is None else own_network
        self._next = None               # a Future of the PX4 booting for a later test
        self._boot = ThreadPoolExecutor(1, thread_name_prefix="px4-sih-boot") if self.own_network else None

    def _start(self):
        self.started += 1
        keep = self.log_dir / f"px4_{self.started}" if self.log_dir is not None else None
        if self._boot is None:
            return _settled_sih(keep)
        return self._boot.submit(_settled_sih, keep, True)

    @property
    def booting(self) -> bool:
        """Whether a PX4 for a later test is booting (or booted, not taken yet)."""
        return self._next is not None

    def prestart(self) -> None:
        """Boot the next PX4 now (where PX4s can run side by side), if none is booting yet."""
        if self._boot is not None and self._next is None:
            self._next = self._start()

    def _take(self) -> Px4Sitl:
        if self._next is None:
            started = self._start()
            if self._boot is None:
                return started
            px4 = started.result()
            px4.to_foreground()
            return px4
        nxt, self._next = self._next, None
        px4 = nxt.result()
        px4.to_foreground()
        return px4

    def _prestart_if_needed(self, nodeid: str) -> None:
        """A later test wants a fresh PX4: boot it while this one flies."""
        later = self.users[[u[0] for u in self.users].index(nodeid) + 1:] if nodeid in [u[0] for u in self.users] else []
        if any(fresh for _, _, fresh in later):
            self.prestart()

    def get(self, nodeid: str = "") -> Px4Sitl:
        if self.px4 is None:
            self.px4, self.flights = self._take(), 0
            self._prestart_if_needed(nodeid)
        return self.px4

    def fresh(self, nodeid: str = "") -> Px4Sitl:
        if self.px4 is not None and self.flights:
            self.close_current()
        px4 = self.get(nodeid)
        self.flights += 1       # the caller flies on it
        return px4

    def done(self, nodeid: str) -> None:
        """After a test that used the pool: stop what no later test needs (the current PX4 at the
        end of its last user, or of the module's where PX4s cannot run side by side)."""
        ids = [u[0] for u in self.users]
        if nodeid not in ids:
            return
        i = ids.index(nodeid)
        module, later = self.users[i][1], self.users[i + 1:]
        self.users = later
        if not later:
            self.close()
        elif not self.own_network and later[0][1] != module:
            self.close_current()

    def land_if_armed(self) -> None:
        """A failed flight test leaves PX4 armed in its HOLD; the next would be refused ("already
        armed") and fail for that, not for itself. So PX4 is landed and disarmed (NAV_LAND from its
        GCS port, sent again every 5 s, then its disarm awaited on the heartbeat); if it is still
        armed 90 s later the PX4 is stopped, and the next test gets a new one. The 90 s are a
        deadline of the loop itself, not an asyncio.wait_for around it: on Python 3.11 wait_for's
        cancellation is lost when the inner await completes at the same instant, which PX4's
        heartbeat stream made happen, and the teardown waited for ever (2026-12-23: twice, after a
        flight ended by a stale stream at load 12-17)."""
        px4 = self.px4
        if px4 is None or not px4.alive() or "disarmed" in px4.cmd("commander", "status").lower():
            return
        import asyncio

        from companion.link import MavlinkLink
        from sim_bridge.px4_sitl import GCS_UDP_PORT

        async def land() -> bool:
            gcs = await MavlinkLink.open(f"udpin://127.0.0.1:{GCS_UDP_PORT}", source_system=255, source_component=190)
            try:
                loop = asyncio.get_running_loop()
                deadline = loop.time() + 90.0
                next_cmd = 0.0
                nan = float("nan")
                while (now := loop.time()) < deadline:
                    if now >= next_cmd:
                        gcs.send(gcs.mav.command_long_encode(1, 1, 21, 0, 0, 0, 0, nan, nan, nan, nan))
                        next_cmd = now + 5.0
                    m = await gcs.recv_match("HEARTBEAT", min(5.0, deadline - now),
                                             condition=lambda h: h.get_srcComponent() == 1)
                    if m is not None and not m.base_mode & 128:
                        return True
                return False
            finally:
                await gcs.close()

        with px4.network():
            landed = asyncio.run(land())
        if not landed:
            self.close_current()            # still armed: the next test starts a new PX4

    def close_current(self) -> None:
        if self.px4 is not None:
            self.px4.stop()
            self.px4 = None

    def close(self) -> None:
        self.close_current()
        if self._next is not None:
            nxt, self._next = self._next, None
            try:
                nxt.result().stop()
            except Exception:       # its start failed: nothing runs
                pass
        if self._boot is not None:
            self._boot.shutdown(wait=True)


def _pool_users(items) -> list[tuple[str, str, bool]]:
    users = []
    for item in items:
        names = getattr(item, "fixturenames", ())
        if any(f in names for f in POOL_FIXTURES) and item.get_closest_marker("skip") is None:
            users.append((item.nodeid, item.module.__name__ if getattr(item, "module", None) else "",
                          "px4_sih_fresh" in names))
    return users


@pytest.fixture(scope="session")
def px4_sih_pool(tmp_path_factory, request):
    pool = Px4SihPool(tmp_path_factory.mktemp("px4_sih"), _pool_users(request.session.items))
    try:
        yield pool
    finally:
        pool.close()


@pytest.fixture(scope="session", autouse=True)
def _px4_sih_boots_early(request):
    """Where PX4s can run side by side, the session's first PX4 SIH boots from the start (its
    ~40 s beside the modules before its first user), if any test of the session flies one."""
    if skip_reason() is None and _pool_users(request.session.items):
        pool = request.getfixturevalue("px4_sih_pool")
        pool.prestart()
    yield


def _flown_from_pool(pool: "Px4SihPool", px4: Px4Sitl, nodeid: str):
    """The test's use of the pool's ``px4``: inside its network; after it, PX4 landed if a
    failure left it armed, and the pool told the test is done."""
    try:
        with px4.network():
            yield px4
    finally:
        pool.land_if_armed()
        pool.done(nodeid)


@pytest.fixture
def px4_sih(px4_sih_pool, request):
    """PX4 v1.15 SITL with its own SIH quad set to the F450, EKF aligned and its position
    estimate settled (Px4Sitl.wait_settled); the session's current one (Px4SihPool). The test
    runs inside its network (Px4Sitl.network); after it PX4 is landed if a failure left it armed."""
    yield from _flown_from_pool(px4_sih_pool, px4_sih_pool.get(request.node.nodeid), request.node.nodeid)


@pytest.fixture
def px4_sih_fresh(px4_sih_pool, request):
    """As px4_sih, but one on which no flight has been flown yet (a new PX4 if need be)."""
    yield from _flown_from_pool(px4_sih_pool, px4_sih_pool.fresh(request.node.nodeid), request.node.nodeid)
