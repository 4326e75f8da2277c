"""The study at run time: the Optuna storage, sampler and pruner, the trial function, the
workers (processes, and machines, sharing one study), the batch worker's ask and tell with its
heartbeat, and stopping at a safe point on SIGINT / SIGTERM. Optuna is imported where it is
used: ``sim-bridge`` starts without the [tune] extra."""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import socket
import tempfile
import threading
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion.config import ConfigError
from companion.progress import Progress

from .objective import FlightJob, flight_key, fly, fly_batch, score_flight, trial_flights, trial_value
from .space import TuningSpace, apply_values, base_values, load_space, trial_values, write_gains


#: heartbeat of a running trial in an SQL storage [s]; after 3 missed ones it counts as dead
HEARTBEAT_S = 20


def make_storage(url: str):
    """An Optuna storage from a URL: ``sqlite:///PATH`` (embedded; a 60 s lock timeout so that
    several local workers can share it), ``postgresql://...`` (shared by many processes and
    machines), or ``journal:PATH`` (Optuna's journal file). SQL storages keep a heartbeat: a
    trial whose process died is marked failed and re-flown when the study continues."""
    import optuna
    from optuna.storages import RDBStorage

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if url.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend, JournalStorage

        return JournalStorage(JournalFileBackend(url[len("journal:"):]))
    if url.startswith("sqlite:"):
        engine_kwargs: dict[str, Any] = {"connect_args": {"timeout": 60.0}}
    elif url.startswith("postgresql"):
        engine_kwargs = {"pool_pre_ping": True}
    else:
        raise ConfigError("--storage", None, f"{url!r}: give sqlite:///PATH, postgresql://... or journal:PATH")
    with warnings.catch_warnings():   # the heartbeat is "experimental" in Optuna since 2.8
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        warnings.simplefilter("ignore", FutureWarning)
        retry = getattr(optuna.storages, "RetryHeartbeatStaleTrialCallback", None)
        if retry is not None:   # Optuna >= 4.9
            cb = {"heartbeat_stale_trial_callback": retry(max_retry=1)}
        else:
            cb = {"failed_trial_callback": optuna.storages.RetryFailedTrialCallback(max_retry=1)}
        return RDBStorage(url, engine_kwargs=engine_kwargs, heartbeat_interval=HEARTBEAT_S,
                          grace_period=3 * HEARTBEAT_S, **cb)


def _sampler(space: TuningSpace, worker: int):
    import optuna

    st = space.study
    return optuna.samplers.TPESampler(seed=st["sampler_seed"] + 1000 * worker, n_startup_trials=st["startup_trials"],
                                      multivariate=True, constant_liar=True)


def _pruner(space: TuningSpace):
    import optuna

    st = space.study
    return optuna.pruners.MedianPruner(n_startup_trials=st["prune_startup_trials"],
                                       n_warmup_steps=st["prune_warmup_flights"])


def open_study(space: TuningSpace, storage_url: str, study_name: str, worker: int = 0):
    """Create the study or load it (same name, same storage: it continues)."""
    import optuna

    storage = make_storage(storage_url)
    study = optuna.create_study(study_name=study_name, storage=storage, direction="minimize",
                                sampler=_sampler(space, worker), pruner=_pruner(space), load_if_exists=True)
    return study


def _finished(study) -> int:
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))


def base_flight_values(space: TuningSpace, study) -> dict[str, float] | None:
    """``objective.relative_to_base``: the base gains file's objective on each of a trial's
    flights, flown once per study and kept in it (the study's user attribute
    ``base_flight_values``), so that workers and a continued study divide by the same
    numbers. None without relative_to_base."""
    if not space.objective.relative_to_base:
        return None
    jobs = trial_flights(space, str(space.base_path))
    kept = study.user_attrs.get("base_flight_values")
    if isinstance(kept, dict) and set(kept) == {flight_key(j) for j in jobs}:
        return {k: float(v) for k, v in kept.items()}
    if space.simulator == "batch":
        scores = fly_batch(jobs, space.objective)
    else:
        scores = [score_flight(fly(j), space.objective) for j in jobs]
    vals = {flight_key(j): sc["value"] for j, sc in zip(jobs, scores)}
    study.set_user_attr("base_flight_values", vals)
    return vals


def make_objective(space: TuningSpace, work_dir: Path, base: dict[str, float] | None = None) -> Callable:
    """The trial function: sample the space, write the trial's gains file, fly its flights in
    order, report the running mean to the pruner after each."""
    import optuna

    def objective(trial: optuna.Trial) -> float:
        values = trial_values(space.params, {q.name: trial.suggest_float(q.name, q.low, q.high, log=q.log)
                                             for q in space.params})
        gains = apply_values(space.base, space.params, values)
        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
        path = work_dir / f"trial_{trial.number}.yaml"
        write_gains(path, gains, f"trial {trial.number} of study {trial.study.study_name}")
        scores: list[tuple[FlightJob, float]] = []
        try:
            for k, job in enumerate(trial_flights(space, str(path))):
                STOP.check()
                s = score_flight(fly(job), space.objective)
                scores.append((job, s["value"]))
                trial.set_user_attr(f"flight_{k}", {"scenario": job.scenario, "seed": job.seed, "value": s["value"],
                                                    "mse_xyz": [s["mse"][a] for a in ("x", "y", "z")],
                                                    "crashed": s["crashed"], "tripped": s["tripped"]})
                running = trial_value(space.objective, scores, base)
                trial.report(running, k)
                if trial.should_prune():
                    raise optuna.TrialPruned(f"after flight {k + 1}: {running:.4g}")
        finally:
            path.unlink(missing_ok=True)
        return trial_value(space.objective, scores, base)

    return objective


def run_worker(space_path: str, storage_url: str, study_name: str, trials: int, timeout_s: float | None,
               worker: int, on_trial: Callable | None = None) -> None:
    """One worker: ``study.optimize`` until the study has ``trials`` finished trials (or the
    time-out). Top level, so that a spawned process can run it."""
    import optuna
    from optuna.study import MaxTrialsCallback
    from optuna.trial import TrialState

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    _quiet_interrupt_tracebacks()
    space = load_space(space_path)
    study = open_study(space, storage_url, study_name, worker)
    if _finished(study) >= trials:
        return
    callbacks = [MaxTrialsCallback(trials, states=(TrialState.COMPLETE, TrialState.PRUNED)), STOP.optuna_callback]
    if on_trial is not None:
        callbacks.append(on_trial)
    STOP.check()
    base = base_flight_values(space, study)
    STOP.check()
    if space.simulator == "batch":
        with tempfile.TemporaryDirectory(prefix="sim-bridge-tune-") as tmp:
            run_batch_worker(space, study, trials, timeout_s, Path(tmp), on_trial, base)
        STOP.check()
        return
    with tempfile.TemporaryDirectory(prefix="sim-bridge-tune-") as tmp:
        study.optimize(make_objective(space, Path(tmp), base), timeout=timeout_s, callbacks=callbacks,
                       catch=(ConfigError,), gc_after_trial=False)
    STOP.check()    # asked to stop during the last trial: the study stopped after it


def run_batch_worker(space: TuningSpace, study, trials: int, timeout_s: float | None, work_dir: Path,
                     on_trial: Callable | None = None, base: dict[str, float] | None = None) -> None:
    """flights.simulator batch: ask ``study.batch_trials`` trials at once (TPE's constant liar
    spreads them), fly all their flights in one batch, tell each its mean; until the study has
    ``trials`` finished trials, the time-out, or a stop request (checked every simulated
    second: the batch's trials are then marked failed). No pruning: a trial's flights fly
    together, there is no "after flight k" to stop at."""
    import optuna
    from optuna.trial import TrialState

    k_max = space.study["batch_trials"]
    t_end = None if timeout_s is None else time.monotonic() + timeout_s
    while not STOP.requested and (t_end is None or time.monotonic() < t_end):
        # as study.optimize does before each trial: a killed worker's trials are failed (and
        # enqueued again by the storage's retry callback) once their heartbeat is stale
        with warnings.catch_warnings():   # "experimental" since Optuna 2.9
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            optuna.storages.fail_stale_trials(study)
        running = len(study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)))
        k = min(k_max, trials - _finished(study) - running)
        if k <= 0:
            break
        asked: list = []
        flights: list[tuple[Any, FlightJob]] = []
        paths: list[Path] = []
        heartbeat = _Heartbeat(study)
        try:
            for _ in range(k):
                with warnings.catch_warnings():   # the heartbeat is ours (_Heartbeat), not optimize's
                    warnings.filterwarnings("ignore", "Heartbeat of storage")
                    trial = study.ask()
                heartbeat.add(trial)
                asked.append(trial)
                values = trial_values(space.params, {q.name: trial.suggest_float(q.name, q.low, q.high, log=q.log)
                                                     for q in space.params})
                trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
                trial.set_user_attr("simulator", "batch")
                path = work_dir / f"trial_{trial.number}.yaml"
                try:
                    write_gains(path, apply_values(space.base, space.params, values),
                                f"trial {trial.number} of study {study.study_name}")
                except ConfigError as exc:      # as study.optimize(catch=ConfigError): this trial fails
                    trial.set_user_attr("error", str(exc))
                    study.tell(trial, state=TrialState.FAIL)
                    asked.pop()
                    continue
                paths.append(path)
                flights += [(trial, job) for job in trial_flights(space, str(path))]
            scores = fly_batch([job for _, job in flights], space.objective, progress=lambda _t: STOP.check())
        except BaseException:
            for trial in asked:         # stopped (or failed) in the batch: flown again later
                study.tell(trial, state=TrialState.FAIL)
            raise
        finally:
            heartbeat.stop()
            for path in paths:
                path.unlink(missing_ok=True)
        for trial in asked:
            mine = [(job, sc) for (tr, job), sc in zip(flights, scores) if tr is trial]
            for fk, (job, sc) in enumerate(mine):
                trial.set_user_attr(f"flight_{fk}", {"scenario": job.scenario, "seed": job.seed, "value": sc["value"],
                                                     "mse_xyz": [sc["mse"][a] for a in ("x", "y", "z")],
                                                     "crashed": sc["crashed"], "tripped": sc["tripped"]})
            study.tell(trial, trial_value(space.objective, [(job, sc["value"]) for job, sc in mine], base))
            if on_trial is not None:
                on_trial(study, trial)


class _Heartbeat:
    """The storage's heartbeat for trials flown outside ``study.optimize`` (ask and tell: the
    batch), as Optuna's own heartbeat thread records it for a trial in optimize, so that
    another worker fails and re-flies them if this process dies (kill -9, a lost machine).
    Optuna has no public handle on a trial's id or the study's storage: ``_trial_id`` and
    ``_storage`` are what its own heartbeat thread uses."""

    def __init__(self, study) -> None:
        from optuna.storages._heartbeat import BaseHeartbeat

        storage = getattr(study, "_storage", None)
        self._storage = storage if isinstance(storage, BaseHeartbeat) and storage.get_heartbeat_interval() else None
        self._ids: list[int] = []
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def add(self, trial) -> None:
        if self._storage is None:
            return
        self._ids.append(trial._trial_id)
        self._storage.record_heartbeat(trial._trial_id)
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="tune-heartbeat", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        interval = float(self._storage.get_heartbeat_interval())
        while not self._done.wait(interval):
            for i in list(self._ids):
                try:
                    self._storage.record_heartbeat(i)
                except Exception:   # a storage hiccup: the next beat tries again
                    pass

    def stop(self) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


class TuningInterrupted(KeyboardInterrupt):
    """The study was asked to stop (SIGINT, SIGTERM)."""


class StopRequest:
    """SIGINT and SIGTERM ask the study to stop at the next safe point: before a trial's next
    flight (that trial is marked failed and flown again when the study continues) or after
    the trial that is running (study.stop()). A KeyboardInterrupt raised by the signal handler
    itself can land inside an SQL storage write and leave its transaction open; Optuna's
    heartbeat thread then waits on that lock while the main thread joins it, and the process
    hangs for the SQLite lock time-out (seen in CI: no exit 60 s after SIGTERM). A second
    signal stops at once, as a second Ctrl-C does elsewhere."""

    def __init__(self) -> None:
        self.signum: int | None = None

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def handler(self, signum, frame) -> None:
        if self.signum is not None:
            raise TuningInterrupted(f"signal {signum} (second)")
        self.signum = signum

    def install(self) -> dict:
        """Handle SIGINT and SIGTERM here; returns the previous handlers for restore()."""
        self.signum = None
        return {s: signal.signal(s, self.handler) for s in (signal.SIGINT, signal.SIGTERM)}

    @staticmethod
    def restore(previous: dict) -> None:
        for s, h in previous.items():
            signal.signal(s, h)

    def check(self) -> None:
        if self.signum is not None:
            raise TuningInterrupted(f"signal {self.signum}")

    def optuna_callback(self, study, trial) -> None:
        if self.signum is not None:
            study.stop()


#: the process's stop request (signal handlers are per process)
STOP = StopRequest()


class _NoInterruptTraceback(logging.Filter):
    """Optuna logs a failed trial with its traceback; for a trial stopped on request the one
    line ("... because of the following error: TuningInterrupted('signal 15')") says it all."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and isinstance(record.exc_info[1], TuningInterrupted):
            record.exc_info = None
            record.exc_text = None
        return True


def _quiet_interrupt_tracebacks() -> None:
    # on Optuna's handlers: a logger's own filters do not see its children's records
    for handler in logging.getLogger("optuna").handlers:
        if not any(isinstance(f, _NoInterruptTraceback) for f in handler.filters):
            handler.addFilter(_NoInterruptTraceback())


def _worker_entry(*args) -> None:
    # a worker stops on SIGTERM (what the parent sends) and SIGINT (Ctrl-C reaches the whole
    # process group), even where SIGINT was ignored when it started (a background job)
    STOP.install()
    try:
        run_worker(*args)
    except KeyboardInterrupt:   # Optuna has marked the running trial failed; the study goes on later
        pass


def optimise(space: TuningSpace, space_path: str, storage_url: str, study_name: str, trials: int, workers: int,
             timeout_s: float | None, progress: bool = True) -> None:
    """Run the study to ``trials`` finished trials with ``workers`` processes, showing a
    progress line of the study's finished trials (all workers', all machines'; on a terminal
    only, companion/progress.py: optuna's own bar, show_progress_bar, counts one worker's)."""
    study = open_study(space, storage_url, study_name)
    if space.study["enqueue_base"] and not study.trials:
        study.enqueue_trial(base_values(space.base, space.params), user_attrs={"enqueued": "base gains"})
    # once here, not in each worker: they find the base's flights in the study
    base_flight_values(space, study)
    start = _finished(study)
    bar = Progress(trials, f"tune {study_name}", unit="trials", initial=min(start, trials), enabled=progress)

    def show_best(st=None):
        try:
            best = study.best_value
            bar.note = f"best {best:.4g}"
        except ValueError:
            pass

    try:
        if workers == 1:
            def on_trial(st, tr):
                show_best()
                bar.set(min(_finished(st), trials))

            run_worker(space_path, storage_url, study_name, trials, timeout_s, 0, on_trial)
        else:
            ctx = multiprocessing.get_context("spawn")
            procs = [ctx.Process(target=_worker_entry, name=f"tune-worker-{w}",
                                 args=(space_path, storage_url, study_name, trials, timeout_s, w))
                     for w in range(workers)]
            for p in procs:
                p.start()
            try:
                while any(p.is_alive() for p in procs) and not STOP.requested:
                    for p in procs:
                        p.join(timeout=2.0 / workers)
                    show_best()
                    bar.set(min(_finished(study), trials))
                STOP.check()
            except KeyboardInterrupt:
                for p in procs:
                    if p.is_alive() and p.pid:
                        os.kill(p.pid, signal.SIGTERM)
                for p in procs:     # each ends after the flight it is flying
                    p.join(timeout=120.0)
                for p in procs:
                    if p.is_alive() and p.pid:
                        os.kill(p.pid, signal.SIGKILL)
                raise
            bad = [p for p in procs if p.exitcode not in (0, None)]
            if bad:
                raise RuntimeError(f"tuning worker {bad[0].name} exited with code {bad[0].exitcode}")
        show_best()
        bar.set(min(_finished(study), trials))
    finally:
        bar.close()


def _redact(url: str) -> str:
    """A storage URL without its password."""
    if "://" in url and "@" in url:
        scheme, rest = url.split("://", 1)
        cred, host = rest.rsplit("@", 1)
        user = cred.split(":", 1)[0]
        return f"{scheme}://{user}@{host}"
    return url
