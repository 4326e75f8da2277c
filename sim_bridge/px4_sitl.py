"""Real PX4 SITL (v1.15) as a bench peer: find its launcher, start it, wait for its EKF, stop it.

The launcher is the script shipped beside the project (``../shared/px4-sitl/px4-sitl``, see
its usage text) or any script with the same verbs that ``$PX4_SITL`` points to, for users with
their own PX4 build. Two kinds of PX4:

* ``sih``: PX4 with its own simulator-in-hardware quad (``--f450`` gives it this project's F450
  mass, inertia, arm and thrust); PX4 runs its own physics in real time.
* ``extsim``: PX4 waiting for an external simulator on TCP 4560 (``sim-bridge hil``), as PX4
  SITL waits for Gazebo; lockstep: PX4's clock is the simulator's.

Either way PX4 sends MAVLink to UDP 127.0.0.1:14540 (offboard/API, from port 14580) and 14550
(GCS, from 18570). Only one PX4 runs at a time in a network namespace (fixed ports, instance 0).

PX4 SITL also keeps its instance lock and its shell socket in /tmp (``/tmp/px4_lock-0``,
``/tmp/px4-sock-0``), whatever the network namespace: a second PX4 on the machine refuses to
start ("PX4 server already running for instance 0") and ``px4-<command>`` talks to whichever
PX4 owns the socket. Where we can (root, ``unshare``/``nsenter``), each PX4 therefore gets a
private /tmp (its own mount namespace; its directory lives outside /tmp, under /var/tmp) and
every command enters that namespace, so PX4s in separate network namespaces do not meet.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

OFFBOARD_UDP_PORT = 14540      # PX4 sends its onboard (API) stream here
OFFBOARD_PX4_PORT = 14580      # ... from this port, where it listens
GCS_UDP_PORT = 14550
#: what Px4Sitl.wait_settled averages PX4's height over at each end of its window [s]
SETTLE_MEAN_S = 0.5
SIMULATOR_TCP_PORT = 4560


class Px4SitlError(RuntimeError):
    pass


def find_launcher() -> Path | None:
    """The PX4 SITL launcher: ``$PX4_SITL`` if set (it must exist), else the one shipped beside
    the checkout (``<repo>/../shared/px4-sitl/px4-sitl``); None if there is none."""
    from .processes import find_shared_tool

    try:
        return find_shared_tool("PX4_SITL", "px4-sitl", "px4-sitl")
    except FileNotFoundError as exc:
        raise Px4SitlError(str(exc)) from None


def skip_reason() -> str | None:
    """Why real-PX4 work cannot run here (None if it can)."""
    try:
        launcher = find_launcher()
    except Px4SitlError as exc:
        return str(exc)
    if launcher is None:
        return "no PX4 SITL launcher (set $PX4_SITL or put PX4 at ../shared/px4-sitl/px4-sitl)"
    if shutil.which("tar") is None or shutil.which("xz") is None:
        return "PX4 SITL launcher needs tar and xz"
    return None


class Px4Sitl:
    """One running PX4 SITL. Use as a context manager, or call ``start``/``stop``."""

    def __init__(self, kind: str = "sih", f450: bool = True, params: dict[str, float] | None = None,
                 launcher: Path | None = None, keep_logs: str | Path | None = None, keep_ulogs: bool = True,
                 own_network: bool = False):
        """``keep_logs``: a folder that receives PX4's own logs when it stops (``px4.log`` and its
        ULog flight logs, ``log/<date>/<time>.ulg`` as PX4 names them; the console log alone
        with ``keep_ulogs=False``); without it they go with the unpacked PX4 (20-30 MB a
        flight), which ``stop`` always removes.

        ``own_network``: PX4 runs in a network namespace of its own (only its loopback), so that
        it can start while another PX4 holds the fixed ports; a caller reaches it from inside
        :meth:`network` (where the processes it starts are inside too). Needs
        :func:`can_own_network`."""
        if kind not in ("sih", "extsim"):
            raise ValueError(f"PX4 SITL kind must be 'sih' or 'extsim', got {kind!r}")
        self.kind = kind
        self.f450 = f450
        self.params = dict(params or {})
        launcher = launcher or find_launcher()
        if launcher is None:
            raise Px4SitlError(skip_reason() or "no PX4 SITL launcher")
        # The real path: the private /tmp decision below is taken on it, and it is what runs, so a
        # launcher reached through a symbolic link (../shared itself a link into /tmp, say) is not
        # hidden by the private /tmp it was judged safe for.
        self.launcher = Path(launcher).expanduser().resolve()
        self.keep_logs = Path(keep_logs) if keep_logs is not None else None
        self.keep_ulogs = keep_ulogs
        self.dir: Path | None = None
        self.private_tmp = _can_isolate(self.launcher)
        self.own_network = own_network
        if own_network and not can_own_network(self.launcher):
            raise Px4SitlError("a PX4 in a network namespace of its own needs root, unshare, nsenter and ip "
                               "(iproute2), and a launcher outside /tmp")

    # ------------------------------------------------------------------ process
    def _run(self, *args: str, timeout: float = 60.0, in_px4_namespace: bool = True) -> subprocess.CompletedProcess:
        cmd = ["bash", str(self.launcher), *args]
        pid = self.pid if in_px4_namespace and self.private_tmp and args and args[0] != "start" else None
        if pid is not None:
            # into PX4's own mount namespace: its /tmp holds the shell socket
            cmd = ["nsenter", "-t", str(pid), "-m", "--"] + cmd
        # cwd "/": under PX4's private /tmp a caller's working directory in /tmp does not exist,
        # and the launcher returns to it (`cd -`) after starting PX4
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL, cwd="/")

    def start(self) -> "Px4Sitl":
        args = ["start", self.kind] + (["--f450"] if self.f450 and self.kind == "sih" else [])
        # our own folder, so that stop (or a failed start) can remove it: a private /tmp hides /tmp
        self.dir = Path(tempfile.mkdtemp(prefix="px4-sitl.", dir="/var/tmp" if self.private_tmp else None))
        args += ["--dir", str(self.dir)]
        if self.private_tmp:
            script = 'mount -t tmpfs -o mode=1777 px4tmp /tmp && exec bash "$0" "$@"'
            flags = ["-m"]
            if self.own_network:
                script = "ip link set lo up && " + script
                flags.append("-n")
            r = subprocess.run(["unshare", *flags, "--propagation", "private", "sh", "-c", script,
                                str(self.launcher), *args],
                               capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL, cwd="/")
        else:
            r = self._run(*args)
        if r.returncode != 0:
            self.stop()
            why = r.stderr.strip() or r.stdout.strip()
            if "already running for instance 0" in why:
                # PX4's POSIX build locks /tmp/px4_lock-0 and listens on /tmp/px4-sock-0 whatever
                # the network namespace: a second PX4 needs its own /tmp (a mount namespace)
                why += (" (another PX4 holds /tmp/px4_lock-0; PX4 SITL hard-codes it and /tmp/px4-sock-0, "
                        "so one PX4 per /tmp, not per network namespace: stop it or give this one a "
                        "private /tmp, e.g. unshare -m with a bind mount)")
            raise Px4SitlError(f"PX4 SITL did not start: {why}")
        self.dir = Path(r.stdout.strip().splitlines()[-1])
        params = dict(self.params)
        if self.kind == "sih":
            params = {**sih_ekf2_noise_params(), **(f450_sih_extra_params() if self.f450 else {}), **params}
        for name, value in params.items():
            self.param_set(name, value)
        return self

    @property
    def pid(self) -> int | None:
        try:
            return int((self.dir / "px4.pid").read_text().strip())
        except (OSError, ValueError, TypeError):
            return None

    @contextlib.contextmanager
    def network(self):
        """The calling thread inside PX4's network namespace for the block (with ``own_network``;
        otherwise nothing changes): the sockets it opens and the processes it starts there reach
        PX4 on its usual ports (127.0.0.1:14540, 14550, 8888). A thread's network namespace is
        its own on Linux, so the rest of the process is not moved."""
        if not self.own_network:
            yield self
            return
        pid = self.pid
        if pid is None or not self.alive():
            raise Px4SitlError("PX4 is not running: no network namespace to enter")
        with open(f"/proc/{pid}/ns/net", "rb") as theirs, open("/proc/thread-self/ns/net", "rb") as ours:
            _setns(theirs.fileno())
            try:
                yield self
            finally:
                _setns(ours.fileno())

    def to_background(self, nice: int = 10) -> None:
        """Every PX4 thread to the normal scheduler at ``nice`` (PX4 SITL runs its work queues,
        its simulator and its MAVLink threads SCHED_FIFO, up to priority 99, where it may): a PX4
        booting for later (an SIH aligns for ~34 s) then takes its CPU after, not before, the
        processes of a flight on the same cores. :meth:`to_foreground` gives back PX4's own
        priorities. PX4 SIH keeps its clock in lockstep with its simulation, so a slower boot
        is only a later one."""
        pid = self.pid
        if pid is None:
            raise Px4SitlError("PX4 is not running")
        self._own_priorities = getattr(self, "_own_priorities", {})
        for tid in _threads(pid):
            try:
                if tid not in self._own_priorities:
                    self._own_priorities[tid] = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority,
                                                 os.getpriority(os.PRIO_PROCESS, tid))
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                os.setpriority(os.PRIO_PROCESS, tid, nice)
            except (ProcessLookupError, PermissionError):
                pass                # a thread that ended, or a PX4 not ours to change: as it is

    def to_foreground(self) -> None:
        """PX4's threads back to the scheduling :meth:`to_background` found them with."""
        for tid, (policy, prio, nice) in getattr(self, "_own_priorities", {}).items():
            try:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
                os.sched_setscheduler(tid, policy, os.sched_param(prio))
            except (ProcessLookupError, PermissionError):
                pass
        self._own_priorities = {}

    def alive(self) -> bool:
        pid = self.pid
        if pid is None:
            return False
        try:
            os.kill(pid, 0)
        except OSError:
            return False
        return True

    def wait_ekf(self, seconds: int = 90) -> None:
        r = self._run("wait-ekf", str(self.dir), str(int(seconds)), timeout=seconds + 30)
        if r.returncode != 0:
            raise Px4SitlError(f"PX4's EKF did not align in {seconds} s: {r.stderr.strip()}\n"
                               f"--- tail of {self.log_path} ---\n{self.log_tail()}")

    def local_position(self) -> dict[str, float]:
        """PX4's vehicle_local_position (x, y, z, vx, vy, vz, eph, epv) from its shell."""
        out = self.cmd("listener", "vehicle_local_position")
        return {k: float(v) for k, v in re.findall(r"^\s+(x|y|z|vx|vy|vz|eph|epv): (-?[0-9.]+(?:e-?[0-9]+)?)",
                                                    out, re.MULTILINE)}

    def wait_settled(self, seconds: float = 30.0, window_s: float = 2.0, max_drift_m: float = 0.3,
                     max_eph_m: float = 0.4, max_dz_m: float | None = None) -> float:
        """After wait_ekf: until PX4's horizontal position estimate has moved less than
        ``max_drift_m`` over ``window_s`` (and eph is below ``max_eph_m``) and, with
        ``max_dz_m``, its height less than that (the mean of the last SETTLE_MEAN_S against the
        mean of as long ``window_s`` before, so that the estimate's sample noise does not count);
        the seconds waited. PX4 SIH's EKF2 reports a local position while the estimate still
        converges: measured, 1.5 m in the first 2 s and 0.3 m/s for ~5 s, after which it wanders
        ±0.3 m (GPS noise); a companion's pre-take-off check (the vehicle must stand still) then
        refuses. On the HIL bridge's sensors EKF2's height can still be converging when its
        position is valid (px4_session.Px4HilSession.start)."""
        t0 = time.monotonic()
        hist: list[tuple[float, float, float, float]] = []

        def z_mean(t_end: float) -> float | None:
            zs = [h[3] for h in hist if t_end - SETTLE_MEAN_S <= h[0] <= t_end]
            return sum(zs) / len(zs) if zs else None

        while True:
            p = self.local_position()
            now = time.monotonic()
            if {"x", "y", "z", "eph"} <= p.keys():
                hist.append((now, p["x"], p["y"], p["z"]))
                old = [h for h in hist if now - h[0] >= window_s]
                if old and p["eph"] < max_eph_m:
                    _, xa, ya, _ = old[-1]
                    level = True
                    if max_dz_m is not None:
                        za, zb = z_mean(old[-1][0]), z_mean(now)
                        level = za is not None and abs(zb - za) < max_dz_m
                    if level and math.hypot(p["x"] - xa, p["y"] - ya) < max_drift_m:
                        return now - t0
            if now - t0 > seconds:
                raise Px4SitlError(f"PX4's position estimate did not settle in {seconds:g} s "
                                   f"(last {p}); --- tail of {self.log_path} ---\n{self.log_tail()}")
            time.sleep(0.1)

    def cmd(self, *args: str, timeout: float = 30.0) -> str:
        """Run a PX4 shell command (``param set X 1``, ``ekf2 status`` ...); its output."""
        r = self._run("cmd", str(self.dir), *args, timeout=timeout)
        if r.returncode != 0:
            raise Px4SitlError(f"PX4 command {' '.join(args)!r} failed: {r.stderr.strip() or r.stdout.strip()}")
        return r.stdout

    def param_set(self, name: str, value: float) -> None:
        out = self.cmd("param", "set", name, _param_text(value))
        if "not found" in out or "ERROR" in out:
            raise Px4SitlError(f"PX4 refused param set {name} {_param_text(value)}: {out.strip()}")

    def load_params_file(self, path: str | Path) -> dict[str, float | int]:
        """Set every parameter of a QGC ``.params`` file (``param set``, as QGC's load does);
        the values set."""
        params = read_params_file(path)
        for name, value in params.items():
            self.param_set(name, value)
        return params

    def param_get(self, name: str) -> str:
        out = self.cmd("param", "show", name)
        m = re.search(rf"{re.escape(name)}\s*\[[^\]]*\]\s*:\s*(\S+)", out)
        if not m:
            raise Px4SitlError(f"PX4 has no parameter {name!r} (param show said: {out.strip()!r})")
        return m.group(1)

    @property
    def log_path(self) -> Path:
        """PX4's console log: in its folder while it runs, in ``keep_logs`` once stopped."""
        if self.keep_logs is not None and not (self.dir / "px4.log").is_file():
            return self.keep_logs / "px4.log"
        return self.dir / "px4.log"

    def ulogs(self) -> list[Path]:
        """PX4's ULog flight logs so far, oldest first (while it runs; ``keep_logs`` keeps them)."""
        root = self.keep_logs if self.dir is None or not self.dir.is_dir() else self.dir / "rootfs"
        return sorted(root.glob("log/*/*.ulg")) if root is not None else []

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def log_tail(self, lines: int = 30) -> str:
        return "\n".join(self.log_text().splitlines()[-lines:])

    def stop(self) -> None:
        """Stop PX4, copy its logs to ``keep_logs`` if given, and remove the unpacked PX4."""
        if self.dir is None or not self.dir.is_dir():
            return
        if self.alive():
            try:
                self._run("stop", str(self.dir), timeout=30)
            except subprocess.TimeoutExpired:
                pass
            pid = self.pid
            if pid is not None and self.alive():
                try:
                    os.kill(pid, 9)
                except OSError:
                    pass
        if self.alive():
            return                    # never remove the folder of a PX4 that still runs
        self._kill_leftovers()
        if self.keep_logs is not None:
            self._save_logs(self.keep_logs)
        # the launcher's own removal (it checks that the folder is one of its own); outside PX4's
        # mount namespace, which is gone with PX4
        try:
            self._run("stop", str(self.dir), "--rm", timeout=30, in_px4_namespace=False)
        except subprocess.TimeoutExpired:
            pass
        if self.dir.is_dir() and self.dir.name.startswith("px4-sitl."):
            shutil.rmtree(self.dir, ignore_errors=True)    # a launcher without --rm; the folder is ours

    def _kill_leftovers(self) -> None:
        """What PX4's start script left running: the launcher starts PX4 as the leader of its own
        session (setsid), and a PX4 stopped while its rcS still ran leaves that script and its
        ``px4-<command>`` clients in the group, blocked on PX4's gone socket (seen: hours old)."""
        pid = self.pid
        if pid is None:
            return
        try:
            os.killpg(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass

    def _save_logs(self, dest: Path) -> None:
        dest.mkdir(parents=True, exist_ok=True)
        if self.log_path.is_file():
            shutil.copy2(self.log_path, dest / "px4.log")
        ulogs = self.dir / "rootfs" / "log"
        if self.keep_ulogs and ulogs.is_dir():
            shutil.copytree(ulogs, dest / "log", dirs_exist_ok=True)

    def __enter__(self) -> "Px4Sitl":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def read_params_file(path: str | Path) -> dict[str, float | int]:
    """A QGroundControl ``.params`` file as {name: value} (INT32 → int, REAL32 → float);
    companion.px4params reads it (ConfigError naming the file and line if malformed)."""
    from companion.px4params import read_qgc_params

    return {row.name: row.value for row in read_qgc_params(path)}


#: SIH's sensor noise (PX4 v1.15 src/modules/sih/sih.cpp, reconstruct_sensors_signals: white
#: Gaussian per 4-ms sample, body x, y, z): accelerometer 0.5, 1.7, 1.4 m/s², gyro 0.14, 0.07,
#: 0.03 rad/s; far above a Pixhawk 6X's IMU, which EKF2's defaults (EKF2_ACC_NOISE 0.35,
#: EKF2_GYR_NOISE 0.015) are set for.
SIH_SAMPLE_S = 0.004
SIH_ACC_NOISE = (0.5, 1.7, 1.4)
SIH_GYR_NOISE = (0.14, 0.07, 0.03)
#: EKF2's prediction step (EKF2_PREDICT_US's default): the noise it assumes is per this step
EKF2_PREDICT_S = 0.010


def sih_ekf2_noise_params() -> dict[str, float]:
    """EKF2's IMU noise set to what SIH's sensors have, as one tunes EKF2 to a new IMU.

    EKF2 takes EKF2_ACC_NOISE / EKF2_GYR_NOISE as the noise of one prediction step's
    delta-velocity / delta-angle (σ·dt); SIH's white per-sample noise σ_s summed over a step is
    σ_s·sqrt(t_s·dt), i.e. an EKF2 figure of σ_s·sqrt(t_s/dt) = 0.63 σ_s: accelerometer 0.32,
    1.08, 0.89 (EKF2_ACC_NOISE 1.0, its maximum), gyro 0.089, 0.044, 0.019 (EKF2_GYR_NOISE
    0.06, their RMS). With the defaults EKF2 trusts SIH's IMU 3-6× too much. Measured
    (2026-12-25, benchmarks/px4_sih_ekf2_noise.py: a PX4 SIH standing on the ground for 180 s
    after its EKF aligned, against SIH's truth): at the defaults (4 boots) the height estimate's
    range 1.60-2.10 m, the heading 2.8-19.3° RMS off (three of four 16-19°); with these (3 boots)
    0.65-0.92 m and 3.9-4.4°, the horizontal velocity's noise halved. EKF2's tilt alignment
    takes ~4 s longer (37.6-38.6 s against 32.4-33.6 s). docs/companion.md, "PX4 SIH".
    Only for SIH: a real IMU (and the HIL bridge's sensor model) keeps EKF2's defaults."""
    ratio = math.sqrt(SIH_SAMPLE_S / EKF2_PREDICT_S)
    acc = max(SIH_ACC_NOISE[1], SIH_ACC_NOISE[2]) * ratio
    gyr = math.sqrt(sum(g * g for g in SIH_GYR_NOISE) / 3) * ratio
    # EKF2_ACC_NOISE's range ends at 1.0
    return {"EKF2_ACC_NOISE": round(min(acc, 1.0), 2), "EKF2_GYR_NOISE": round(gyr, 2)}


def f450_sih_extra_params() -> dict[str, float]:
    """What the launcher's ``--f450`` leaves at SIH's defaults and this project's F450 differs in:
    SIH_Q_MAX, the yaw torque of one propeller at full thrust (SIH default 0.1 N·m; the F450 of
    configs/vehicle/f450.yaml: torque_to_thrust_m × the rotor's maximum thrust = 0.807 N·m). With
    the default the SIH quad has 1/8 of the F450's yaw authority, PX4's yaw-rate loop is that
    much slower, and a companion's yaw loop tuned for the F450 rings on it (measured:
    docs/companion.md, "PX4 SIH")."""
    from companion.vehicle import load_vehicle

    v = load_vehicle("f450")
    return {"SIH_Q_MAX": round(v.torque_to_thrust_m * v.rotor_thrust_max_n, 4)}


def _can_isolate(launcher: Path | None = None) -> bool:
    """Whether each PX4 can get a private /tmp (root with unshare and nsenter). Not when the
    launcher itself lives under /tmp: the private /tmp would hide it (and its PX4 tarball)
    from the namespace it must run in; PX4s then share /tmp, one at a time."""
    if launcher is not None and Path(launcher).resolve().is_relative_to("/tmp"):
        return False
    return (hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("unshare") is not None
            and shutil.which("nsenter") is not None and Path("/var/tmp").is_dir())


def _threads(pid: int) -> list[int]:
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return []


def can_own_network(launcher: Path | None = None) -> bool:
    """Whether a PX4 can run in a network namespace of its own here (``Px4Sitl(own_network=True)``)."""
    return _can_isolate(launcher) and shutil.which("ip") is not None and Path("/proc/thread-self/ns/net").exists()


def _setns(fd: int) -> None:
    """setns(2) into the network namespace ``fd`` (os.setns from Python 3.12)."""
    if hasattr(os, "setns"):
        os.setns(fd, os.CLONE_NEWNET)
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.setns(fd, 0x40000000) != 0:          # CLONE_NEWNET
        err = ctypes.get_errno()
        raise OSError(err, f"setns(CLONE_NEWNET): {os.strerror(err)}")


def _param_text(value: float) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, int) or float(value).is_integer() and abs(value) < 2**31:
        return str(int(value))
    return repr(float(value))
