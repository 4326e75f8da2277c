"""Reference files of ``companion fly --rig --reference FILE``: stick files (companion.rc) or a
plain attitude reference CSV. Pure functions, no I/O beyond reading the file.

Attitude reference CSV: a header naming a time column and the three angles, one row a line::

    t_s,roll_deg,pitch_deg,yaw_deg
    0,0,0,0
    2,0,0,0
    2,10,0,0        <- the same time twice: a step
    4,10,0,0
    6,0,-10,45      <- between rows the reference is linear (a ramp)

* time: ``t_s`` or ``t`` [s], from the start of the flight (FLY), not decreasing;
* angles: ``roll``, ``pitch``, ``yaw`` with ``_deg`` or ``_rad`` (plain names are degrees);
  roll and pitch absolute (within ±90°), yaw relative to the heading the vehicle had when
  the flight started (on a stand the heading is wherever it was put down);
* before the first row the first row holds, after the last the last.

Anything bad (header, a cell that is not a finite number, an angle out of range, time going
backwards) is a ConfigError naming the file, the line and the column.
"""

from __future__ import annotations

import bisect
import csv
import math
from pathlib import Path

from .config import ConfigError
from .rc import StickTrack, load_stick_track

_TIME = ("t_s", "t")
_ANGLES = ("roll", "pitch", "yaw")
_UNITS = {"": math.pi / 180.0, "_deg": math.pi / 180.0, "_rad": 1.0}
_LIMIT_RAD = {"roll": math.pi / 2, "pitch": math.pi / 2, "yaw": 1000.0 * math.pi}


class AttitudeReference:
    """Roll, pitch (absolute) and yaw (relative to the start heading) over flight time, rad."""

    def __init__(self, times_s, angles_rad, source: str):
        self.times_s = list(times_s)
        self.angles = [tuple(a) for a in angles_rad]
        self.source = source

    @property
    def duration_s(self) -> float:
        return self.times_s[-1]

    def at(self, t_s: float) -> tuple[float, float, float, float]:
        """(roll, pitch, yaw relative to the start, yaw rate) at flight time ``t_s``."""
        ts = self.times_s
        if t_s <= ts[0]:
            return (*self.angles[0], 0.0)
        if t_s >= ts[-1]:
            return (*self.angles[-1], 0.0)
        k = bisect.bisect_right(ts, t_s)          # ts[k-1] <= t < ts[k], ts[k-1] < ts[k]
        t0, t1 = ts[k - 1], ts[k]
        a0, a1 = self.angles[k - 1], self.angles[k]
        w = (t_s - t0) / (t1 - t0)
        out = tuple(x0 + w * (x1 - x0) for x0, x1 in zip(a0, a1))
        return (*out, (a1[2] - a0[2]) / (t1 - t0))


def _header(path: Path, row: list[str]) -> tuple[int, list[tuple[int, str, float]]]:
    names = [c.strip().lower() for c in row]
    t_col = next((i for i, n in enumerate(names) if n in _TIME), None)
    if t_col is None:
        raise ConfigError(path, "line 1", f"no time column: expected 't_s' (or 't') in the header, got {row!r}")
    cols = []
    for a in _ANGLES:
        found = [(i, n) for i, n in enumerate(names) if n in (a, a + "_deg", a + "_rad")]
        if len(found) != 1:
            raise ConfigError(path, "line 1", f"expected one '{a}_deg' or '{a}_rad' column (or '{a}', degrees), "
                                              f"got {row!r}")
        i, n = found[0]
        cols.append((i, a, _UNITS[n[len(a):]]))
    used = {t_col} | {c[0] for c in cols}
    extra = [i for i in range(len(names)) if i not in used]
    if extra:
        raise ConfigError(path, f"line 1, column {extra[0] + 1}",
                          f"unknown column {row[extra[0]]!r} (an attitude reference has time, roll, pitch, yaw)")
    return t_col, cols


def load_attitude_reference(path: str | Path) -> AttitudeReference:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(path, None, "file not found") from None
    except OSError as exc:
        raise ConfigError(path, None, f"cannot read: {exc.strerror or exc}") from None
    lines = list(csv.reader(text.splitlines()))
    if not lines or not any(c.strip() for c in lines[0]):
        raise ConfigError(path, "line 1", "empty file: expected a header 't_s,roll_deg,pitch_deg,yaw_deg'")
    t_col, cols = _header(path, lines[0])
    ncols = len(lines[0])
    times, angles = [], []
    for n, r in enumerate(lines[1:], 2):
        if not r or all(not c.strip() for c in r) or r[0].lstrip().startswith("#"):
            continue
        if len(r) != ncols:
            raise ConfigError(path, f"line {n}", f"expected {ncols} columns as the header, got {len(r)}: {r!r}")

        def num(i: int, name: str) -> float:
            try:
                v = float(r[i])
            except ValueError:
                raise ConfigError(path, f"line {n}, column {i + 1} ({name})", f"not a number: {r[i]!r}") from None
            if not math.isfinite(v):
                raise ConfigError(path, f"line {n}, column {i + 1} ({name})", f"not finite: {r[i]!r}")
            return v

        t = num(t_col, lines[0][t_col].strip())
        if t < 0.0:
            raise ConfigError(path, f"line {n}, column {t_col + 1} ({lines[0][t_col].strip()})",
                              f"time must be >= 0 s, got {t:g}")
        if times and t < times[-1]:
            raise ConfigError(path, f"line {n}, column {t_col + 1} ({lines[0][t_col].strip()})",
                              f"time goes backwards ({t:g} s after {times[-1]:g} s)")
        row = []
        for i, a, scale in cols:
            v = num(i, lines[0][i].strip()) * scale
            if abs(v) >= _LIMIT_RAD[a]:
                raise ConfigError(path, f"line {n}, column {i + 1} ({lines[0][i].strip()})",
                                  f"{a} out of range: |{a}| must be below {math.degrees(_LIMIT_RAD[a]):g} deg")
            row.append(v)
        times.append(t)
        angles.append(row)
    if not times:
        raise ConfigError(path, "line 2", "no rows after the header")
    return AttitudeReference(times, angles, str(path))


def is_attitude_csv(path: str | Path) -> bool:
    """A CSV whose header names roll/pitch/yaw columns (a stick file's names ch1, ch2 ...)."""
    path = Path(path)
    if path.suffix.lower() != ".csv":
        return False
    try:
        with open(path, newline="") as f:
            first = next(csv.reader(f), [])
    except (OSError, UnicodeDecodeError):
        return False
    names = {c.strip().lower() for c in first}
    return any(n.startswith(_ANGLES) for n in names)


def load_rig_reference(path: str | Path) -> StickTrack | AttitudeReference:
    """A stick script (YAML), a recorded stick file (CSV ``t_s,ch1,...``) or an attitude
    reference (CSV ``t_s,roll_deg,pitch_deg,yaw_deg``)."""
    if is_attitude_csv(path):
        return load_attitude_reference(path)
    return load_stick_track(path)
