"""PX4 parameters: QGroundControl's ``.params`` file format and PX4's MAVLink value encoding.

One place for both sides: ``companion params`` (pull / push / diff against a vehicle) and the
bridge's parameter store read and write the same files the same way.

File format (what QGroundControl saves and loads): ``#`` comment lines, then one parameter a
line, five tab-separated columns ``Vehicle-Id Component-Id Name Value Type`` with Type a
MAV_PARAM_TYPE (PX4 uses 6 = INT32 and 9 = REAL32), e.g. ``1\t1\tCOM_OF_LOSS_T\t1.0\t9``.

Wire encoding (PARAM_VALUE, PARAM_SET): PX4 puts an INT32 value's four bytes into the float
field unchanged ("bytewise", what MAVSDK and QGC expect from PX4); REAL32 values are float32.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from .config import ConfigError

MAV_PARAM_TYPE_INT32 = mavlink2.MAV_PARAM_TYPE_INT32
MAV_PARAM_TYPE_REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
TYPE_NAMES = {MAV_PARAM_TYPE_INT32: "INT32", MAV_PARAM_TYPE_REAL32: "REAL32"}
NAME_MAX_LEN = 16            # PARAM_VALUE.param_id is char[16]
HEADER = "# Vehicle-Id Component-Id Name Value Type"


def encode_wire(value: float | int, ptype: int) -> float:
    """Value → the float32 PARAM_VALUE/PARAM_SET field, PX4's way (INT32 bytes in the float)."""
    if ptype == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_wire(field: float, ptype: int) -> float | int:
    """The float32 field of a PARAM_VALUE → the value (int for INT32, float32-rounded float)."""
    if ptype == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<i", struct.pack("<f", field))[0]
    return struct.unpack("<f", struct.pack("<f", field))[0]


def as_stored(value: float | int, ptype: int) -> float | int:
    """What PX4 stores for ``value``: an int for INT32, the float32 value for REAL32."""
    if ptype == MAV_PARAM_TYPE_INT32:
        return int(value)
    return struct.unpack("<f", struct.pack("<f", float(value)))[0]


def same_value(a: float | int, b: float | int, ptype: int) -> bool:
    """Equal as PX4 stores them (float32 for REAL32)."""
    return as_stored(a, ptype) == as_stored(b, ptype)


def value_text(value: float | int, ptype: int) -> str:
    """The value as a .params file holds it: an integer, or the shortest positional decimal
    that reads back to the same float32 (``0.31``, ``5000.0``; no exponent, as QGC writes)."""
    if ptype == MAV_PARAM_TYPE_INT32:
        return str(int(value))
    return np.format_float_positional(np.float32(value), unique=True, trim="0")


@dataclass(frozen=True)
class ParamRow:
    """One line of a .params file."""
    name: str
    value: float | int
    type: int
    sysid: int = 1
    compid: int = 1
    line: int = 0            # where it came from (0 = not from a file)


def parse_qgc_params(text: str, source: str | Path = "<params>") -> list[ParamRow]:
    """Every parameter line of a .params file; ConfigError naming the file and line on a
    malformed line, an unknown type, a bad value or a name given twice."""
    rows: list[ParamRow] = []
    seen: dict[str, int] = {}
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cols = line.split("\t") if "\t" in line else line.split()
        key = f"line {n}"
        if len(cols) != 5:
            raise ConfigError(source, key, f"expected 5 tab-separated columns "
                              f"(Vehicle-Id Component-Id Name Value Type), got {len(cols)}: {raw!r}")
        sys_s, comp_s, name, value_s, type_s = (c.strip() for c in cols)
        try:
            sysid, compid, ptype = int(sys_s), int(comp_s), int(type_s)
        except ValueError:
            raise ConfigError(source, key, f"vehicle id, component id and type must be integers: {raw!r}") from None
        if not name or len(name) > NAME_MAX_LEN:
            raise ConfigError(source, key, f"parameter name {name!r} must be 1..{NAME_MAX_LEN} characters")
        if ptype not in TYPE_NAMES:
            raise ConfigError(source, key, f"{name}: type {ptype} not used by PX4 (6 INT32 or 9 REAL32)")
        try:
            value: float | int = int(value_s) if ptype == MAV_PARAM_TYPE_INT32 else float(value_s)
        except ValueError:
            raise ConfigError(source, key, f"{name}: value {value_s!r} is not a valid {TYPE_NAMES[ptype]}") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(source, key, f"{name}: value {value_s!r} is not finite")
        if isinstance(value, int) and not -2**31 <= value < 2**31:
            raise ConfigError(source, key, f"{name}: {value} does not fit an INT32")
        if name in seen:
            raise ConfigError(source, key, f"{name} is given twice (first on line {seen[name]})")
        seen[name] = n
        rows.append(ParamRow(name, value, ptype, sysid, compid, n))
    return rows


def read_qgc_params(path: str | Path) -> list[ParamRow]:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(path, None, "file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(path, None, f"cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    return parse_qgc_params(text, path)


def format_qgc_params(rows: Iterable[ParamRow], comments: Iterable[str] = ()) -> str:
    """A .params file's text: ``comments`` (without ``#``), the header, the rows."""
    lines = [f"# {c}".rstrip() for c in comments] + [HEADER]
    for r in rows:
        lines.append(f"{r.sysid}\t{r.compid}\t{r.name}\t{value_text(r.value, r.type)}\t{r.type}")
    return "\n".join(lines) + "\n"
