"""Write an executed throw to its MCAP log, here or in a background writer process.

Usage::

    import logwriter
    source = logwriter.LogSource.of_checkpoint("checkpoints/dmmp.pt", blob)
    logwriter.write_plan_log("plans/mine.mcap", throw, source)     # throw: a planner.ExecutedThrow

Only a :class:`planner.ExecutedThrow` can be logged: it is what the planner's 1 kHz float64
check returns, so every log holds a trajectory that passed that check (anything else is a
``TypeError``). This module assembles what ``planlog.write_log`` writes (the arrays and the
effort, one ``/plan`` message per plan with its float64 predicted landing and the nominal
constraint margins, all from the throw's own check; the robot it was planned for, by name,
description fingerprint and joint names; metadata and the model config) and owns
:class:`LogWriter`, the background process ``plan.py --serve`` hands its logs to. The file
format itself is ``planlog.py``.

Importing this module imports no torch and nothing of the planner (each function imports what it
needs): ``python plan.py --serve`` starts its writer process before its own imports, so that
the two interpreters' start-ups (each mostly importing torch) overlap on two cores.

Units rad, s, m, N m; log time in seconds from the executed trajectory's t = 0.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import multiprocessing
import os
import queue
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only: importing the planner would import torch
    from planner import ExecutedThrow


@dataclasses.dataclass(frozen=True)
class LogSource:
    """Who made a throw, for its log's metadata and attachments."""

    identity: dict  # str -> str: model name, checkpoint path and sha256, stage, preset, format
    model_config: dict  # the checkpoint's "config" and "extra": attached as model_config.json
    argv: tuple = ()  # the plan.py arguments (or a request's description), recorded as the command

    @classmethod
    def of_checkpoint(cls, path: str, blob: dict, argv: tuple | list = ()) -> "LogSource":
        """The source of a model loaded from ``path`` (``checkpoint_io.load_checkpoint``'s blob)."""
        import checkpoint_io

        return cls(checkpoint_io.identity(path, blob),
                   {"config": blob.get("config", {}), "extra": blob.get("extra", {})}, tuple(argv))


def default_log_path() -> str:
    """plans/plan-<local time to the microsecond>.mcap"""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    return os.path.join("plans", f"plan-{stamp}.mcap")


def log_contents(throw: ExecutedThrow, source: LogSource) -> dict:
    """The keyword arguments of :func:`planlog.write_log` for ``throw``: plain numpy and Python
    values, cheap to send to a writer process. The effort and the nominal constraint margins are
    the throw's own, from the planner's float64 1 kHz pass; nothing is recomputed here."""
    import planlog
    from planner import ExecutedThrow

    if not isinstance(throw, ExecutedThrow):
        raise TypeError(f"only a planner.ExecutedThrow (a throw that passed the planner's 1 kHz check) "
                        f"can be logged; got {type(throw).__name__}")
    worst = dict(throw.margins)
    margin = throw.window_margin
    messages = []
    for pl, pred in zip(throw.schedule.plans, throw.predictions):  # a superseded plan: its release had it run
        messages.append(planlog.PlanMessage(
            stamp=float(pl.stamp), target=tuple(float(x) for x in pl.tau),
            release_time=float(pl.release_time),
            release_position=pred.release_position, release_velocity=pred.release_velocity,
            predicted_landing=pred.landing, predicted_error_m=pred.error, constraint_margins=worst,
            model=source.identity, release_window_ms=tuple(1e3 * w for w in pred.window),
            release_window_margin_m=margin,
            open_command_time=max(0.0, float(pl.release_time) - throw.schedule.release_lead)))
    s = throw.schedule
    meta = {"command": {"argv": json.dumps(["plan.py", *source.argv])},
            "run": {"seed": json.dumps(list(throw.seeds)), "switch_times": json.dumps(list(s.switch_times)),
                    "plan_ms": f"{s.plan_ms:.3f}", "replans": json.dumps([r.to_json() for r in s.replans])}}
    attachments = {"model_config.json": source.model_config}
    return {"t": throw.t, "q": throw.q, "dq": throw.dq, "ddq": throw.ddq, "dddq": throw.dddq,
            "effort": throw.effort, "plans": messages, "metadata": meta, "attachments": attachments,
            "robot_name": throw.robot.name, "robot_fingerprint": throw.robot.fingerprint(),
            "joint_names": tuple(throw.robot.joint_names)}


def write_plan_log(path: str, throw: ExecutedThrow, source: LogSource) -> str:
    """Write ``throw`` (a :class:`planner.ExecutedThrow`) to ``path`` atomically; returns the path."""
    import planlog

    return planlog.write_log(path, **log_contents(throw, source))


def check_writable(path: str) -> str:
    """``path`` if a log can be written there (its folder exists or can be made, and is writable),
    else ``ValueError`` naming the path and why. Nothing is written but the folder."""
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise ValueError(f"cannot write a log to {path}: it is a folder")
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot write a log to {path}: its folder cannot be made "
                         f"({exc.strerror})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write a log to {path}: its folder {folder} is not writable")
    return path


def _writer_process(jobs: object, done: object, ready: object | None = None) -> None:
    """The body of :class:`LogWriter`'s process: warm up (imports, channels, one tiny log), set
    ``ready``, then write each (path, contents) until None, and put (path, None) or (path, why
    it failed) on ``done`` for each.

    It runs at a lower priority (nice 10): it takes the CPU that the planner leaves, and the
    answers, not the logs, are what a robot program waits for."""
    try:
        os.nice(10)
    except (AttributeError, OSError):  # not on this platform, or not permitted: run as it is
        pass
    import planlog
    import torch

    torch.set_num_threads(1)
    planlog.warm_up()  # if this fails, the process dies and wait_ready says so
    if ready is not None:
        ready.set()

    while True:
        job = jobs.get()
        if job is None:
            return
        path, contents = job
        try:
            planlog.write_log(path, **contents)
            done.put((path, None))
        except Exception as exc:  # keep serving; the server reports which log was lost and why
            done.put((path, f"{type(exc).__name__}: {exc}"))


class LogWriter:
    """Writes logs in a separate process, one at a time, in submission order, with a bounded queue.

    A log takes about 25 ms of CPU to write (5,001 protobuf messages and 251 frames; ``bench/log.py``),
    much of it Python: on a thread it would hold the interpreter lock against the planner, so it
    runs in its own process (which warms itself up; :meth:`wait_ready` waits for that) and
    the planner only hands it numpy arrays. At most ``max_pending`` logs (32 by
    default, each about 1.2 MB of arrays) wait to be written: when the queue is full,
    ``submit`` waits for room, so memory stays bounded and no log is dropped; it returns the
    time it waited. ``failures()`` returns the logs that could not be written since the last
    call (path, why); ``close`` waits for every pending log and returns the failures not yet
    reported. Each log is written atomically (a temporary file, then a rename), so none is ever
    left half-written.
    """

    def __init__(self, max_pending: int = 32, body: object | None = None):
        """``body(jobs, done)``: the process's loop (default :func:`_writer_process`; a test's
        slow or failing writer)."""
        if max_pending < 1:
            raise ValueError(f"LogWriter: max_pending = {max_pending}; accepted: >= 1")
        ctx = multiprocessing.get_context("spawn")  # a clean interpreter: no forked torch threads
        self._jobs = ctx.Queue(maxsize=max_pending)
        self._done = ctx.Queue()
        self._ready = ctx.Event() if body is None else None
        args = (self._jobs, self._done) + ((self._ready,) if body is None else ())
        self._proc = ctx.Process(target=body or _writer_process, args=args, name="plan-log-writer",
                                 daemon=True)
        self._proc.start()
        self.submitted = 0
        self._finished = 0

    def wait_ready(self, timeout: float = 120.0) -> float:
        """Wait until the process has warmed up (imports, channels, a first tiny log: about 2 s,
        beside the planner's own start-up); returns the wait [s]. ``RuntimeError`` if it died."""
        t0 = time.perf_counter()
        while self._ready is not None and not self._ready.wait(0.1):
            if not self._proc.is_alive():
                raise RuntimeError(f"the log writer process died while starting (exit {self._proc.exitcode})")
            if time.perf_counter() - t0 > timeout:
                raise RuntimeError(f"the log writer process did not start within {timeout:g} s")
        return time.perf_counter() - t0

    def submit(self, path: str, throw: ExecutedThrow, source: LogSource) -> float:
        """Queue ``throw``'s log for ``path``; waits while ``max_pending`` logs are queued.
        Returns the wait [s]."""
        contents = log_contents(throw, source)
        t0 = time.perf_counter()
        while True:  # wait while the queue is full, but not for a writer that has died
            try:
                self._jobs.put((path, contents), timeout=1.0)
                break
            except queue.Full:
                if not self._proc.is_alive():
                    raise RuntimeError(f"the log writer process has died (exit {self._proc.exitcode}); "
                                       f"{path} was not written") from None
        self.submitted += 1
        return time.perf_counter() - t0

    def failures(self) -> list[tuple[str, str]]:
        """The logs that failed since the last call: [(path, why)] (non-blocking)."""
        out = []
        while True:
            try:
                path, why = self._done.get_nowait()
            except queue.Empty:
                return out
            self._finished += 1
            if why is not None:
                out.append((path, why))

    def running(self) -> bool:
        """Whether the writer's process is alive."""
        return self._proc.is_alive()

    def discard(self) -> None:
        """Stop a writer that was given no log (its process is terminated, warmed up or not);
        ``RuntimeError`` if any was submitted (:meth:`close` writes them)."""
        if self.submitted:
            raise RuntimeError(f"LogWriter.discard: {self.submitted} log(s) were submitted; "
                               "close() writes them")
        self._proc.terminate()
        self._proc.join()

    def close(self) -> list[tuple[str, str]]:
        """Wait for every pending log; the failures not yet reported by :meth:`failures`."""
        out = []
        if self._proc.is_alive():
            self._jobs.put(None)
        while self._finished < self.submitted:
            try:
                path, why = self._done.get(timeout=1.0)
            except queue.Empty:
                if self._proc.is_alive():
                    continue
                lost = self.submitted - self._finished
                why = f"the log writer process died (exit {self._proc.exitcode}) with {lost} log(s) unwritten"
                out.append(("(pending)", why))
                break
            self._finished += 1
            if why is not None:
                out.append((path, why))
        self._proc.join()
        return out
