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

