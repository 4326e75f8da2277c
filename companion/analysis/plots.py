"""PNG figures of a flight, like the paper's Figures 5–8 (matplotlib, Agg backend).

* ``tracking``: x, y, z (paper's z-up frame: x east, y north, z up) and φ, θ, ψ (ZYX, deg)
  against their references (position reference; commanded attitude, see companion.analysis.metrics),
  true state solid, the controller's belief (estimate or measurement) thin;
* ``inputs``: the four inputs the rotors really produce — collective thrust T [N] and torques
  τx, τy, τz [N m] (body FRD);
* ``path3d``: the path in 3-D against the reference;
* ``comparison``: several controllers' x, y, z and φ, θ, ψ on one flight, overlaid.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .metrics import believed_state, commanded_attitude, ned_to_paper_array  # noqa: E402
from ..flightlog import FlightLog  # noqa: E402

_DPI = 90
_POS_LABELS = ("x (east) [m]", "y (north) [m]", "z (up) [m]")
_ANG_LABELS = ("φ [deg]", "θ [deg]", "ψ [deg]")


def _title(log: FlightLog, what: str) -> str:
    m = log.meta
    return f"{m.get('scenario', '?')} — {m.get('controller', '?')} ({m.get('output_mode', '')}): {what}"


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    return path


def plot_tracking(log: FlightLog, path: str | Path) -> Path:
    t = log["t"]
    ref = ned_to_paper_array(log["ref_pos"])
    pos = ned_to_paper_array(log["pos"])
    bpos, beul, source = believed_state(log)
    bpos = ned_to_paper_array(bpos)
    cmd = np.degrees(commanded_attitude(log))
    eul = np.degrees(log["euler"])
    beul = np.degrees(beul)
    fig, axes = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
    for i in range(3):
        ax = axes[i, 0]
        ax.plot(t, bpos[:, i], "C1", lw=0.5, alpha=0.6, label=source.split(" ")[0])
        ax.plot(t, pos[:, i], "C0", lw=1.2, label="true")
        ax.plot(t, ref[:, i], "k--", lw=1.2, label="reference")
        ax.set_ylabel(_POS_LABELS[i])
        ax = axes[i, 1]
        ax.plot(t, beul[:, i], "C1", lw=0.5, alpha=0.6, label=source.split(" ")[0])
        ax.plot(t, eul[:, i], "C0", lw=1.0, label="true")
        ax.plot(t, cmd[:, i], "k--", lw=1.0, label="commanded")
        ax.set_ylabel(_ANG_LABELS[i])
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[0, 1].legend(loc="best", fontsize=8)
    axes[2, 0].set_xlabel("t [s]")
    axes[2, 1].set_xlabel("t [s]")
    fig.suptitle(_title(log, "tracking"))
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_inputs(log: FlightLog, path: str | Path) -> Path:
    t = log["t"]
    w = log["wrench"]
    labels = ("T [N]", "τx [N m]", "τy [N m]", "τz [N m]")
    fig, axes = plt.subplots(4, 1, figsize=(10, 8), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(t, w[:, i], "C0", lw=0.8)
        ax.set_ylabel(labels[i])
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(_title(log, "control inputs (produced by the rotors)"))
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_path3d(log: FlightLog, path: str | Path) -> Path:
    ref = ned_to_paper_array(log["ref_pos"])
    pos = ned_to_paper_array(log["pos"])
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], "k--", lw=1.0, label="reference")
    ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], "C0", lw=1.0, label="true")
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.set_zlabel("z (up) [m]")
    ax.legend(loc="best", fontsize=8)
    fig.suptitle(_title(log, "path"))
    return _save(fig, Path(path))


def plot_comparison(logs: list[FlightLog], path: str | Path) -> Path:
    """Several controllers on one scenario: true x, y, z, φ, θ, ψ against the reference."""
    fig, axes = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
    base = logs[0]
    ref = ned_to_paper_array(base["ref_pos"])
    for i in range(3):
        axes[i, 0].plot(base["t"], ref[:, i], "k--", lw=1.2, label="reference")
        axes[i, 0].set_ylabel(_POS_LABELS[i])
        axes[i, 1].set_ylabel(_ANG_LABELS[i])
    for n, log in enumerate(logs):
        t = log["t"]
        pos = ned_to_paper_array(log["pos"])
        eul = np.degrees(log["euler"])
        name = log.meta.get("controller", f"#{n}")
        for i in range(3):
            axes[i, 0].plot(t, pos[:, i], f"C{n}", lw=1.0, label=name)
            axes[i, 1].plot(t, eul[:, i], f"C{n}", lw=0.8, label=name)
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[2, 0].set_xlabel("t [s]")
    axes[2, 1].set_xlabel("t [s]")
    fig.suptitle(f"{base.meta.get('scenario', '?')}: controllers compared (true state)")
    fig.tight_layout()
    return _save(fig, Path(path))


def plot_flight(log: FlightLog, out_dir: str | Path, stem: str | None = None) -> list[Path]:
    """All per-flight figures into ``out_dir``: ``<stem>_tracking.png``, ``_inputs.png``, ``_path3d.png``."""
    out_dir = Path(out_dir)
    stem = stem or f"{log.meta.get('scenario', 'flight')}_{log.meta.get('controller', 'controller')}"
    return [
        plot_tracking(log, out_dir / f"{stem}_tracking.png"),
        plot_inputs(log, out_dir / f"{stem}_inputs.png"),
        plot_path3d(log, out_dir / f"{stem}_path3d.png"),
    ]
