"""sim_bridge.px4_sitl.Px4Sitl itself: the launcher reached through a symbolic link, and nothing
left behind (the unpacked PX4 and its logs are removed at stop, or PX4's logs kept where asked)."""

from __future__ import annotations

import os
import time

import pytest

from sim_bridge.px4_sitl import Px4Sitl, find_launcher

pytestmark = pytest.mark.px4


def test_a_launcher_behind_a_symbolic_link_in_tmp_runs_and_leaves_nothing(tmp_path_factory, monkeypatch):
    # ../shared as a link that lives in /tmp (a CI clone beside a linked shared/), and the caller's
    # working directory in /tmp: PX4's private /tmp must hide neither the path that runs nor the
    # directory the launcher returns to
    real = find_launcher().resolve()
    base = tmp_path_factory.mktemp("linked")
    monkeypatch.chdir(base)
    (base / "shared").symlink_to(real.parents[1], target_is_directory=True)
    linked = base / "shared" / real.parent.name / real.name
    px4 = Px4Sitl("sih", f450=False, launcher=linked)
    assert px4.launcher == real
    px4.start()
    try:
        folder = px4.dir
        assert px4.alive() and px4.param_get("SYS_AUTOSTART") == "10040"
        # PX4 took the EKF2 noise of SIH's IMU (sih_ekf2_noise_params)
        assert float(px4.param_get("EKF2_GYR_NOISE")) == pytest.approx(0.06)
    finally:
        px4.stop()
    assert not px4.alive() and not folder.exists()


def test_stop_keeps_px4s_logs_only_where_asked(tmp_path):
    keep = tmp_path / "px4"
    px4 = Px4Sitl("sih", f450=True, keep_logs=keep).start()
    folder, pid = px4.dir, px4.pid
    try:
        # PX4 SITL logs from boot (SDLOG_MODE's SITL default): its ULog opens when the logger starts,
        # the last thing its start script does
        deadline = time.monotonic() + 30.0
        while not list((folder / "rootfs" / "log").rglob("*.ulg")) and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        px4.stop()
    assert not folder.exists()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    assert (keep / "px4.log").is_file() and px4.log_path == keep / "px4.log"
    assert "INFO" in px4.log_text()
    ulogs = list(keep.glob("log/*/*.ulg"))       # PX4's own naming: log/<date>/<time>.ulg
    assert len(ulogs) == 1 and ulogs[0].stat().st_size > 0, ulogs



def test_a_px4_in_its_own_network_is_reached_only_from_inside_it():
    """Px4Sitl(own_network=True) (what lets the PX4 SIH pool boot the next PX4 while one flies):
    PX4's offboard stream reaches a socket opened inside Px4Sitl.network(), and a process started
    there; a socket on the same port outside hears nothing of it, and the caller's thread is back
    in its own namespace after the block."""
    import subprocess
    import sys

    from pymavlink import mavutil

    from sim_bridge.px4_sitl import OFFBOARD_UDP_PORT, can_own_network

    if not can_own_network():
        pytest.skip("no network namespaces here (root, unshare, nsenter and ip are needed)")
    with open("/proc/thread-self/ns/net", "rb") as f:
        ours = os.fstat(f.fileno()).st_ino
    with Px4Sitl("sih", f450=False, own_network=True) as px4:
        theirs = os.stat(f"/proc/{px4.pid}/ns/net").st_ino
        assert theirs != ours
        with px4.network():
            assert os.stat("/proc/thread-self/ns/net").st_ino == theirs
            inside = mavutil.mavlink_connection(f"udpin:127.0.0.1:{OFFBOARD_UDP_PORT}")
            try:
                hb = inside.recv_match(type="HEARTBEAT", blocking=True, timeout=15)
            finally:
                inside.close()
            assert hb is not None and hb.get_srcSystem() == 1
            # a child process is inside too: it sees PX4's namespace, not ours
            child = subprocess.run([sys.executable, "-c", "import os; print(os.stat('/proc/self/ns/net').st_ino)"],
                                   capture_output=True, text=True, timeout=30)
            assert int(child.stdout) == theirs
        assert os.stat("/proc/thread-self/ns/net").st_ino == ours
        outside = mavutil.mavlink_connection(f"udpin:127.0.0.1:{OFFBOARD_UDP_PORT}")
        try:
            assert outside.recv_match(type="HEARTBEAT", blocking=True, timeout=3) is None
        finally:
            outside.close()
