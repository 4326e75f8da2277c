"""``companion params pull|push|diff FILE --link URL``: PX4 parameters over MAVLink's PARAM
protocol, in QGroundControl's ``.params`` format (companion.px4params).

* ``pull FILE``: every parameter of the vehicle (PARAM_REQUEST_LIST, then the missing indices
  one by one) into FILE.
* ``push FILE``: write FILE's values. First every name is read back from the vehicle: a name
  it does not have, a type that differs from the file's, or an armed vehicle refuses the
  whole push (exit 4) and nothing is written. Then each differing value is set
  (PARAM_SET, retried) and verified by read-back (the PARAM_VALUE echo and a fresh
  PARAM_REQUEST_READ); the report lists changed / unchanged / failed rows. ``--dry-run``
  stops after the check and prints what would change.
* ``diff FILE``: the rows of FILE whose value differs from the vehicle's, and those the
  vehicle lacks. Exit 0 if none, 1 if any (as diff(1)).

Exit codes: 0 done, 1 a difference (diff) or a write that did not verify (push), 2 a bad
file or argument, 3 no autopilot answered, 4 refused (armed, unknown names, wrong types).
"""

from __future__ import annotations

import asyncio
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from pymavlink.dialects.v20 import common as mavlink2

from ..config import ConfigError
from ..px4params import (
    TYPE_NAMES,
    ParamRow,
    as_stored,
    decode_wire,
    encode_wire,
    format_qgc_params,
    read_qgc_params,
    same_value,
    value_text,
)

EXIT_OK, EXIT_DIFFERENT, EXIT_NO_AUTOPILOT, EXIT_REFUSED = 0, 1, 3, 4
GCS_SYSID, GCS_COMPID = 255, mavlink2.MAV_COMP_ID_MISSIONPLANNER   # as a ground station


def register(subparsers) -> None:
    p = subparsers.add_parser("params", help="pull, push or diff PX4 parameters (.params files) over MAVLink",
                              description=__doc__)
    p.add_argument("action", choices=("pull", "push", "diff"))
    p.add_argument("file", help="a QGroundControl .params file (written by pull, read by push and diff)")
    p.add_argument("--link", required=True, help="MAVLink connection string, e.g. udpin://0.0.0.0:14540, "
                                                 "serial:///dev/ttyACM0:921600")
    p.add_argument("--dry-run", action="store_true", help="push: check and report what would change, write nothing")
    p.add_argument("--skip-missing", action="store_true",
                   help="push: skip (and report) names the vehicle does not have, as QGroundControl does, instead "
                        "of refusing the push (e.g. serial-port parameters of a Pixhawk pushed to PX4 SITL)")
    p.add_argument("--timeout", type=float, default=1.0, metavar="S", help="wait per request (default 1 s)")
    p.add_argument("--retries", type=int, default=5, help="tries per request (default 5)")
    p.add_argument("--heartbeat-timeout", type=float, default=10.0, metavar="S",
                   help="how long to wait for the autopilot's heartbeat (default 10 s)")
    p.set_defaults(func=handler)


@dataclass
class VehicleParam:
    name: str
    value: float | int
    type: int
    index: int
    count: int


class ParamClient:
    """The PARAM protocol against one autopilot on a :class:`companion.link.MavlinkLink`."""

    def __init__(self, link, timeout_s: float = 1.0, retries: int = 5):
        self.link = link
        self.timeout_s = timeout_s
        self.retries = max(1, int(retries))
        self.target: tuple[int, int] | None = None
        self.armed: bool | None = None
        self.firmware: str | None = None
        self.values: dict[str, VehicleParam] = {}
        self.by_index: dict[int, VehicleParam] = {}
        self.count: int | None = None
        self._changed = asyncio.Event()
        self._heartbeat = asyncio.Event()
        link.on_message = self._on_message

    def _on_message(self, msg) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT":
            if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID or msg.type == mavlink2.MAV_TYPE_GCS:
                return
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if self.target is None:
                self.target = src
            if src == self.target:
                self.armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
                self._heartbeat.set()
        elif t == "PARAM_VALUE" and self.target is not None and msg.get_srcSystem() == self.target[0]:
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id
            if msg.param_type not in TYPE_NAMES:
                return          # not a type PX4 uses: ignore rather than misread it
            p = VehicleParam(name, decode_wire(msg.param_value, msg.param_type), msg.param_type,
                             msg.param_index, msg.param_count)
            self.values[name] = p
            if 0 <= p.index < 65535:
                self.by_index[p.index] = p
            self.count = p.count
            self._changed.set()

    async def wait_autopilot(self, timeout_s: float) -> bool:
        try:
            await asyncio.wait_for(self._heartbeat.wait(), timeout_s)
        except asyncio.TimeoutError:
            return False
        return True

    async def _wait(self, done, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), left)
            except asyncio.TimeoutError:
                return done()
        return True

    async def read(self, name: str) -> VehicleParam | None:
        """The vehicle's value of ``name`` (PARAM_REQUEST_READ by name, retried); None if it
        never answers (PX4 does not answer a name it does not have)."""
        sysid, compid = self.target
        for _ in range(self.retries):
            self.values.pop(name, None)
            self.link.send(self.link.mav.param_request_read_encode(sysid, compid, name.encode(), -1))
            if await self._wait(lambda: name in self.values, self.timeout_s):
                return self.values[name]
        return None

    #: reads in flight at once (read_many): PX4 answers each PARAM_REQUEST_READ at once; 16
    #: replies (~0.6 kB) fit a 57600-baud telemetry radio's 0.1 s
    READ_WINDOW = 16

    async def read_many(self, names: list[str]) -> dict[str, VehicleParam | None]:
        """Each name's value, as :meth:`read` (None where the vehicle never answers), with up to
        READ_WINDOW requests in flight: a name the vehicle does not have costs the retries'
        timeouts once per window, not once per name."""
        want = list(dict.fromkeys(names))
        got: dict[str, VehicleParam] = {}
        sysid, compid = self.target
        for start in range(0, len(want), self.READ_WINDOW):
            window = want[start:start + self.READ_WINDOW]
            for _ in range(self.retries):
                todo = [n for n in window if n not in got]
                if not todo:
                    break
                for n in todo:
                    self.values.pop(n, None)
                    self.link.send(self.link.mav.param_request_read_encode(sysid, compid, n.encode(), -1))
                await self._wait(lambda: all(n in self.values for n in todo), self.timeout_s)
                got.update((n, self.values[n]) for n in todo if n in self.values)
        return {n: got.get(n) for n in want}

    async def read_all(self) -> list[VehicleParam]:
        """Every parameter: PARAM_REQUEST_LIST, then the indices that did not arrive by index."""
        sysid, compid = self.target
        self.by_index.clear()
        for _ in range(self.retries):
            self.link.send(self.link.mav.param_request_list_encode(sysid, compid))
            if await self._wait(lambda: self.count is not None, self.timeout_s):
                break
        if self.count is None:
            raise TimeoutError("the vehicle sent no PARAM_VALUE for PARAM_REQUEST_LIST")
        # the list streams in; wait while it still makes progress
        last = -1
        while len(self.by_index) < self.count and len(self.by_index) != last:
            last = len(self.by_index)
            await self._wait(lambda: len(self.by_index) > last, self.timeout_s)
        for i in range(self.count):
            tries = 0
            while i not in self.by_index and tries < self.retries:
                tries += 1
                self.link.send(self.link.mav.param_request_read_encode(sysid, compid, b"", i))
                await self._wait(lambda: i in self.by_index, self.timeout_s)
        missing = [i for i in range(self.count) if i not in self.by_index]
        if missing:
            raise TimeoutError(f"{len(missing)} of {self.count} parameters never arrived (indices {missing[:10]}...)")
        return [self.by_index[i] for i in range(self.count)]

    async def write(self, name: str, value: float | int, ptype: int) -> VehicleParam | None:
        """PARAM_SET (retried until the vehicle echoes the value), then a fresh read-back; the
        read-back, or None if the vehicle never confirmed."""
        sysid, compid = self.target
        want = as_stored(value, ptype)
        for _ in range(self.retries):
            self.values.pop(name, None)
            self.link.send(self.link.mav.param_set_encode(sysid, compid, name.encode(), encode_wire(value, ptype), ptype))
            if await self._wait(lambda: name in self.values and same_value(self.values[name].value, want, ptype),
                                self.timeout_s):
                break
        else:
            return None
        return await self.read(name)


@dataclass
class Change:
    row: ParamRow
    before: float | int | None
    after: float | int | None = None
    status: str = "pending"      # unchanged | changed | failed | would change


async def _connect(args, out: IO):
    from ..link import MavlinkLink

    link = await MavlinkLink.open(args.link, source_system=GCS_SYSID, source_component=GCS_COMPID)
    client = ParamClient(link, args.timeout, args.retries)
    if not await client.wait_autopilot(args.heartbeat_timeout):
        await link.close()
        print(f"companion params: no autopilot heartbeat on {args.link} in {args.heartbeat_timeout:g} s",
              file=sys.stderr)
        return None, None
    print(f"companion params: autopilot {client.target[0]}/{client.target[1]} on {args.link}"
          f"{' (ARMED)' if client.armed else ''}", file=out)
    return link, client


async def _check_rows(client: ParamClient, rows: list[ParamRow],
                      missing: list[str] | None = None) -> tuple[list[Change], list[str]]:
    """Read every row's name from the vehicle: the changes to make and the refusals. With
    ``missing`` given, names the vehicle does not have go there instead of the refusals."""
    changes, refusals = [], []
    values = await client.read_many([r.name for r in rows])
    for r in rows:
        v = values[r.name]
        if v is None:
            why = f"{r.name} (line {r.line}): the vehicle has no such parameter (no answer to {client.retries} reads)"
            (missing if missing is not None else refusals).append(why)
            continue
        if v.type != r.type:
            refusals.append(f"{r.name} (line {r.line}): the file says {TYPE_NAMES[r.type]}, "
                            f"the vehicle has {TYPE_NAMES.get(v.type, v.type)}")
            continue
        changes.append(Change(r, v.value, status="unchanged" if same_value(v.value, r.value, r.type) else "pending"))
    return changes, refusals


def _text(v, ptype) -> str:
    return "—" if v is None else value_text(v, ptype)


def _report(changes: list[Change], out: IO) -> None:
    w = max([len(c.row.name) for c in changes] + [4])
    print(f"{'name':<{w}}  {'vehicle':>14}  {'file':>14}  status", file=out)
    for c in changes:
        after = c.after if c.after is not None else c.row.value
        print(f"{c.row.name:<{w}}  {_text(c.before, c.row.type):>14}  {_text(after, c.row.type):>14}  {c.status}",
              file=out)


async def _pull(args, client: ParamClient, out: IO) -> int:
    params = await client.read_all()
    rows = [ParamRow(p.name, p.value, p.type, client.target[0], client.target[1]) for p in
            sorted(params, key=lambda p: p.name)]
    Path(args.file).write_text(format_qgc_params(rows, [
        f"Onboard parameters for Vehicle {client.target[0]}", "",
        f"Pulled by `companion params pull` from {args.link} at "
        f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}", ""]))
    print(f"companion params: {len(rows)} parameters written to {args.file}", file=out)
    return EXIT_OK


async def _push(args, client: ParamClient, rows: list[ParamRow], out: IO) -> int:
    if client.armed:
        print("companion params: refused: the vehicle is armed; nothing written", file=sys.stderr)
        return EXIT_REFUSED
    skipped: list[str] = []
    changes, refusals = await _check_rows(client, rows, skipped if args.skip_missing else None)
    for why in skipped:
        print(f"companion params: skipped {why}", file=out)
    if refusals:
        print(f"companion params: refused ({len(refusals)} of {len(rows)} rows); nothing written:", file=sys.stderr)
        for r in refusals:
            print(f"  {r}", file=sys.stderr)
        return EXIT_REFUSED
    todo = [c for c in changes if c.status == "pending"]
    if args.dry_run:
        for c in todo:
            c.status = "would change"
        _report(changes, out)
        print(f"companion params: dry run: {len(todo)} of {len(rows)} would change; nothing written", file=out)
        return EXIT_OK
    failed = 0
    for c in todo:
        if client.armed:
            c.status = "failed (armed)"
            failed += 1
            continue
        back = await client.write(c.row.name, c.row.value, c.row.type)
        if back is not None and same_value(back.value, c.row.value, c.row.type):
            c.after, c.status = back.value, "changed"
        else:
            c.after = None if back is None else back.value
            c.status = "failed (no confirmation)" if back is None else "failed (read back differs)"
            failed += 1
    _report(changes, out)
    n_changed = sum(c.status == "changed" for c in changes)
    print(f"companion params: {n_changed} changed, {len(changes) - len(todo)} unchanged, {failed} failed"
          + (f", {len(skipped)} skipped (not on the vehicle)" if skipped else "")
          + " (every write verified by read-back)", file=out)
    return EXIT_OK if failed == 0 else EXIT_DIFFERENT


async def _diff(args, client: ParamClient, rows: list[ParamRow], out: IO) -> int:
    changes, refusals = await _check_rows(client, rows)
    diff = [c for c in changes if c.status != "unchanged"]
    for c in diff:
        c.status = "differs"
    if diff:
        _report(diff, out)
    for r in refusals:
        print(f"not on the vehicle or another type: {r}", file=out)
    print(f"companion params: {len(diff)} differ, {len(refusals)} not comparable, "
          f"{len(changes) - len(diff)} equal, of {len(rows)} rows", file=out)
    return EXIT_OK if not diff and not refusals else EXIT_DIFFERENT


async def run(args, out: IO = sys.stdout) -> int:
    rows = [] if args.action == "pull" else read_qgc_params(args.file)   # ConfigError → exit 2
    link, client = await _connect(args, out)
    if client is None:
        return EXIT_NO_AUTOPILOT
    try:
        if args.action == "pull":
            return await _pull(args, client, out)
        if args.action == "push":
            return await _push(args, client, rows, out)
        return await _diff(args, client, rows, out)
    except TimeoutError as exc:
        print(f"companion params: {exc}", file=sys.stderr)
        return EXIT_NO_AUTOPILOT
    finally:
        await link.close()


def handler(args) -> int:
    from ..link import parse_connection

    try:
        parse_connection(args.link)
    except ValueError as exc:
        raise ConfigError("command line", "--link", str(exc)) from None
    if args.timeout <= 0 or args.retries < 1:
        raise ConfigError("command line", "--timeout/--retries", "must be > 0 s and >= 1")
    if args.action == "pull" and not Path(args.file).parent.exists():
        raise ConfigError(args.file, None, "its directory does not exist")
    return asyncio.run(run(args))
