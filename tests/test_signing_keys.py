"""Signing key files (companion.signing): private files only, clear errors, atomic 0600 writes."""

from __future__ import annotations

import os
import stat

import pytest

from companion.config import ConfigError
from companion.signing import read_key_file, write_key_file

KEY = bytes(range(1, 33))


def test_a_private_key_file_reads_back_what_was_written(tmp_path):
    f = tmp_path / "key"
    write_key_file(f, KEY)
    assert stat.S_IMODE(f.stat().st_mode) == 0o600
    assert read_key_file(f) == KEY
    f.write_bytes(KEY)                      # 32 raw bytes work too
    os.chmod(f, 0o400)
    assert read_key_file(f) == KEY


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o620])
def test_a_key_others_can_read_or_write_is_refused(tmp_path, mode):
    f = tmp_path / "key"
    write_key_file(f, KEY)
    os.chmod(f, mode)
    with pytest.raises(ConfigError, match="must be private: chmod 600"):
        read_key_file(f)


@pytest.mark.parametrize("content, why", [("abcd\n", "64 hex digits"), ("zz" * 32, "64 hex digits"),
                                          ("00" * 32, "no key"), ("", "64 hex digits")])
def test_bad_key_files_say_why(tmp_path, content, why):
    f = tmp_path / "key"
    write_key_file(f, None)
    f.write_text(content)
    with pytest.raises(ConfigError, match=why):
        read_key_file(f)


def test_an_empty_file_is_no_key_where_that_is_allowed(tmp_path):
    f = tmp_path / "key"
    write_key_file(f, None)
    assert read_key_file(f, allow_empty=True) is None
    with pytest.raises(ConfigError, match="file not found"):
        read_key_file(tmp_path / "missing")


def test_companion_fly_refuses_a_world_readable_key_before_anything_runs(tmp_path):
    import subprocess
    import sys

    from test_companion_support import ROOT

    f = tmp_path / "key"
    write_key_file(f, KEY)
    os.chmod(f, 0o644)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"link:\n  signing_key_file: {f}\n")
    r = subprocess.run([sys.executable, "-m", "companion.cli", "fly", "--config", str(cfg), "--link",
                        "udpin://127.0.0.1:9", "--log", str(tmp_path / "log")], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "chmod 600" in r.stderr, r.stderr
    assert not (tmp_path / "log").exists()


def test_the_bridge_refuses_a_world_readable_key_file(tmp_path):
    import subprocess
    import sys

    from test_companion_support import ROOT

    f = tmp_path / "key"
    write_key_file(f, KEY)
    os.chmod(f, 0o644)
    r = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "run", "--signing-key-file", str(f), "--duration", "1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "chmod 600" in r.stderr, r.stderr
