"""tests/conftest.Px4SihPool's bookkeeping, with a stand-in for PX4 (no PX4 runs here): which PX4
each test gets, when the next one boots, and that every one started is stopped. The real PX4s it
boots side by side are checked in test_px4_sitl.py (a PX4 in its own network)."""

from __future__ import annotations

import contextlib
import threading

import pytest

import conftest


class FakePx4:
    def __init__(self, n: int, own_network: bool):
        self.n, self.own_network, self.stopped = n, own_network, False
        self.booted_on = threading.current_thread().name

        self.background = own_network           # booted beside a flight: below its priorities

    def to_background(self) -> None:
        self.background = True

    def to_foreground(self) -> None:
        self.background = False

    def alive(self) -> bool:
        return not self.stopped

    def stop(self) -> None:
        self.stopped = True

    def cmd(self, *args: str) -> str:
        return "disarmed"

    @contextlib.contextmanager
    def network(self):
        yield self


@pytest.fixture
def started(monkeypatch):
    px4s: list[FakePx4] = []

    def settled(keep=None, own_network=False):
        px4s.append(FakePx4(len(px4s) + 1, own_network))
        return px4s[-1]

    monkeypatch.setattr(conftest, "_settled_sih", settled)
    return px4s


USERS = [("m1::refused", "m1", False), ("m1::dds", "m1", True), ("m1::rates", "m1", True),
         ("m1::params", "m1", False), ("m2::serial", "m2", True), ("m2::kill", "m2", False)]


def test_side_by_side_the_next_px4_boots_while_the_current_one_flies(started):
    pool = conftest.Px4SihPool(None, USERS, own_network=True)
    pool.prestart()                             # the session's start
    assert pool.booting
    first = pool.get("m1::refused")
    assert first.n == 1 and first.own_network and first.booted_on.startswith("px4-sih-boot")
    assert not first.background                 # taken: back at PX4's own priorities
    assert pool.booting                         # later tests want a fresh one: #2 boots now
    pool.done("m1::refused")
    assert pool.fresh("m1::dds") is first       # nothing has flown on #1 yet
    pool.done("m1::dds")
    assert pool.booting and not first.stopped   # #2 still waits for the next fresh one
    second = pool.fresh("m1::rates")            # #1 has flown: it stops, #2 is taken, #3 boots
    assert second.n == 2 and first.stopped and pool.booting and not second.background
    pool.done("m1::rates")
    assert pool.get("m1::params") is second
    pool.done("m1::params")
    third = pool.fresh("m2::serial")            # across the module boundary: kept, #3 taken
    assert third.n == 3 and second.stopped and not pool.booting
    pool.done("m2::serial")
    assert pool.get("m2::kill") is third
    pool.done("m2::kill")                       # the last user: everything stops
    assert len(started) == 3 and all(p.stopped for p in started) and pool.px4 is None


def test_one_at_a_time_nothing_boots_ahead_and_a_module_boundary_frees_the_ports(started):
    pool = conftest.Px4SihPool(None, USERS, own_network=False)
    pool.prestart()
    assert started == [] and not pool.booting
    first = pool.get("m1::refused")
    assert len(started) == 1 and not first.own_network
    pool.done("m1::refused")
    pool.fresh("m1::dds"); pool.done("m1::dds")
    second = pool.fresh("m1::rates")
    assert first.stopped and len(started) == 2
    pool.done("m1::rates")
    pool.get("m1::params"); pool.done("m1::params")
    assert second.stopped and pool.px4 is None  # m2 next: this module's PX4 must not hold the ports
    third = pool.fresh("m2::serial")
    assert third.n == 3
    pool.done("m2::serial"); pool.get("m2::kill"); pool.done("m2::kill")
    assert all(p.stopped for p in started)


def test_a_session_cut_short_stops_the_one_booting_too(started):
    pool = conftest.Px4SihPool(None, USERS, own_network=True)
    pool.get("m1::refused")
    assert pool.booting
    pool.close()
    assert len(started) == 2 and all(p.stopped for p in started)
