"""The companion's own signal log: one CSV row per control cycle, plus an events file.

Why CSV: every tool reads it (pandas.read_csv, numpy, a spreadsheet, PlotJuggler) and it needs
no dependency; the MAVLink side is already in the standard ``.tlog`` (QGroundControl,
mavlogdump, pymavlink), and the PX4 ULog format is only written by PX4 itself on the vehicle's
SD card, so a companion ULog would add pyulog for no reader that CSV lacks.

Columns are fixed when the first row is written (base columns + the controller's signal
names, prefixed ``sig_``); a later row missing a signal gets an empty field (NaN in pandas).
Rows are formatted a few per cycle, after the setpoint went out, and written by a background
thread, so logging never sits between a measurement and its command nor blocks the loop.
"""

from __future__ import annotations

import collections
import csv
import io
import math
import time
from pathlib import Path
from typing import Any

from .. import jsonio

EVENT_FORMAT = "companion event v1"

BASE_COLUMNS = [
    "t_s", "t_traj_s", "t_local_s", "phase",
    "ref_x", "ref_y", "ref_z", "ref_vx", "ref_vy", "ref_vz", "ref_yaw",
    "meas_x", "meas_y", "meas_z", "meas_vx", "meas_vy", "meas_vz",
    "meas_phi", "meas_theta", "meas_psi", "meas_p", "meas_q", "meas_r",
    "est_x", "est_y", "est_z", "est_vx", "est_vy", "est_vz",
    "est_phi", "est_theta", "est_psi", "est_p", "est_q", "est_r", "est_healthy",
    "sp_qw", "sp_qx", "sp_qy", "sp_qz", "sp_p", "sp_q", "sp_r",
    "sp_tau_x", "sp_tau_y", "sp_tau_z", "sp_thrust",
    "input_age_ms", "cycle_us", "latency_us", "sent", "landed_state",
]


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return v


class SignalLog:
    """The per-cycle rows, formatted a few at a time and written by a background thread.

    Measured in ``companion fly`` (250 Hz): formatting a batch of 25 rows at once took
    1.4-8 ms of CPU in the loop, enough to make the next ATTITUDE wait past its deadline. So
    each ``append`` formats at most ``rows_per_append`` pending rows (about 60 µs each, after
    the setpoint went out), and the text goes to the file through
    :class:`companion.link.BackgroundFile` every ``flush_rows`` rows, so no write system call
    happens in the loop either. Rows wait (unformatted) until the header is known.
    """

    def __init__(self, path: str | Path, flush_rows: int = 25, rows_per_append: int = 3):
        from ..link import BackgroundFile

        self.path = Path(path)
        self._file = BackgroundFile(self.path)
        self._text = io.StringIO()
        self._w = csv.writer(self._text)
        self._columns: list[str] | None = None
        self._sig_names: list[str] = []
        self._rows: collections.deque = collections.deque()
        self._flush_rows = flush_rows
        self._per_append = rows_per_append
        self._formatted = 0          # rows in self._text not yet handed to the file
        self.rows_written = 0
        self.dropped_signal_names: set[str] = set()

    def append(self, base: dict[str, Any], signals: dict[str, float]) -> None:
        # The header waits for the first row that carries the controller's signals (rows
        # on the ground before take-off have none), so every signal gets its column.
        if self._columns is None and signals:
            self._start(signals)
        self._rows.append((base, signals))
        if self._columns is not None:
            self._format(self._per_append)
            if self._formatted >= self._flush_rows:
                self._hand_over()

    def _start(self, signals: dict[str, float]) -> None:
        self._sig_names = sorted(signals)
        self._columns = BASE_COLUMNS + ["sig_" + k for k in self._sig_names]
        self._w.writerow(self._columns)

    def _format(self, limit: int | None) -> None:
        names = self._sig_names
        rows = self._rows
        w = self._w
        n = 0
        while rows and (limit is None or n < limit):
            base, signals = rows.popleft()
            row = [_fmt(base.get(c, "")) for c in BASE_COLUMNS]
            row += [_fmt(signals.get(k, math.nan)) for k in names]
            if len(signals) > len(names):
                self.dropped_signal_names.update(k for k in signals if k not in names)
            w.writerow(row)
            n += 1
        self._formatted += n

    def _hand_over(self) -> None:
        text = self._text.getvalue()
        if text:
            self._file.write(text.encode("utf-8"))
            self._text.seek(0)
            self._text.truncate()
        self.rows_written += self._formatted
        self._formatted = 0
        self._file.flush()

    def flush(self, force: bool = False) -> None:
        """Hand the formatted rows to the writer (a bounded amount of formatting; ``force``:
        everything, with a header of the base columns if no row ever carried signals)."""
        if self._columns is None:
            if not force:
                return
            self._start({})
        self._format(None if force else 2 * self._per_append)
        self._hand_over()

    def close(self) -> None:
        self.flush(force=True)
        self._file.close()


class EventLog:
    """Flight events (phase changes, takeovers, safety trips, refusals) as JSON lines."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._f = open(self.path, "w")
        self.events: list[dict] = []

    def add(self, kind: str, message: str, t_vehicle_s: float | None = None, **extra: Any) -> dict:
        ev = {"format": EVENT_FORMAT, "t_utc": time.time(), "t_vehicle_s": t_vehicle_s, "kind": kind, "message": message, **extra}
        self.events.append(ev)
        self._f.write(jsonio.dumps(ev) + "\n")
        self._f.flush()
        return ev

    def close(self) -> None:
        self._f.close()


def read_signal_csv(path: str | Path, phases: "tuple[str, ...] | None" = None,
                    sent_only: bool = False) -> dict[str, "np.ndarray"]:
    """The signal CSV as numpy columns (floats; the phase column as strings).

    Streamed row by row into typed arrays (8 bytes a cell): the list of every row's strings it
    replaces took ~5.5 kB a row, 412 MB for a 300 s flight and ~5 GB for an hour (the soak's
    end-of-flight evaluation, docs/reliability.md). ``phases`` / ``sent_only``: keep only the
    rows of those phases / with a setpoint sent, chosen while reading (a selection afterwards
    would hold the whole file and its copy at once). A cut last row (a SIGKILL mid-write) or a
    cell that is not a number reads as NaN."""
    import array

    import numpy as np

    nan = math.nan
    conv = {"": nan, "True": 1.0, "False": 0.0}
    keep_phases = None if phases is None else frozenset(phases)
    with open(path, newline="") as f:
        r = csv.reader(f)
        header = next(r)
        n = len(header)
        i_phase = header.index("phase") if "phase" in header else -1
        i_sent = header.index("sent") if "sent" in header else -1
        data = [array.array("d") for _ in range(n)]
        phase: list[str] = []
        for row in r:
            if not row:
                continue
            if len(row) < n:
                row = row + [""] * (n - len(row))
            if keep_phases is not None and (i_phase < 0 or row[i_phase] not in keep_phases):
                continue
            if sent_only:
                v = conv.get(row[i_sent]) if i_sent >= 0 else nan
                if v is None:
                    try:
                        v = float(row[i_sent])
                    except ValueError:
                        v = nan
                if not v > 0.5:
                    continue
            for i in range(n):
                v = row[i]
                if i == i_phase:
                    phase.append(v)
                    continue
                x = conv.get(v)
                if x is None:
                    try:
                        x = float(v)
                    except ValueError:
                        x = nan
                data[i].append(x)
    cols: dict[str, Any] = {}
    for i, name in enumerate(header):
        if i == i_phase:
            cols[name] = np.array(phase, dtype=object)
        else:
            cols[name] = np.frombuffer(data[i], dtype=float) if len(data[i]) else np.zeros(0)
    return cols
