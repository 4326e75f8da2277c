"""MAVLink 2 signing keys on disk: one reader and one writer for the companion and the bridge.

A key file holds the 32-byte secret as 64 hex digits (or the 32 raw bytes). It is a secret:
a file that others can read (or write) is refused, as ssh refuses a private key with loose
permissions, so a key never silently leaks through a shared mount or a backup. Writing goes
through a temporary file created 0600 and an atomic rename (the bridge keeps the key a
SETUP_SIGNING provisions, as PX4 keeps it on its SD card).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from .config import ConfigError

KEY_LEN = 32


def read_key_file(path: str | Path, key_name: str = "signing_key_file", allow_empty: bool = False) -> bytes | None:
    """The key in ``path``; ConfigError naming the file if it is missing, has loose
    permissions (group or others may read or write it) or does not hold a 32-byte key.
    An empty file (or all zeros, MAVLink's "no key") gives None when ``allow_empty``."""
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ConfigError(path, key_name, "file not found") from None
    except OSError as exc:
        raise ConfigError(path, key_name, f"cannot read: {exc.strerror}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(path, key_name, f"is readable or writable by others (mode {stat.S_IMODE(st.st_mode):04o}); "
                          f"a signing key must be private: chmod 600 {path}")
    data = path.read_bytes()
    if len(data) == KEY_LEN:
        key = data
    else:
        text = data.decode("ascii", "replace").strip()
        try:
            key = bytes.fromhex(text) if text else b""
        except ValueError:
            key = None
        if key is None or (len(key) != KEY_LEN and not (allow_empty and not text)):
            raise ConfigError(path, key_name, f"must hold {KEY_LEN} raw bytes or {2 * KEY_LEN} hex digits")
    if not any(key):
        if allow_empty:
            return None
        raise ConfigError(path, key_name, "holds no key (empty or all zeros)")
    return key


def write_key_file(path: str | Path, key: bytes | None) -> None:
    """Store ``key`` (None: no key) as hex, mode 0600, atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, ((key.hex() if key else "") + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
