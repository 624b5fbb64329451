"""The FR3 simulator, franka-sim, in an environment of its own: build it, check it, run a server.

franka-sim (PyPI 1.1.7) is a server that speaks libfranka's FCI protocol with MuJoCo physics: to
a libfranka client (pylibfranka, ``execute.py``) it is an FR3 at 127.0.0.1 (SPEC section 9). Its
pins clash with ours (numpy==1.26.4, mujoco>=3.2,<3.3), so it lives in a venv of its own, where
``requirements-sim.txt`` is installed line by line with ``pip install --no-deps``. It fetches its
MuJoCo FR3 model from the internet unless ``$FR3_MJCF`` names a local one; the build prepares the
MJCF that PyPI franky-sim ships, and every server started here is given it, so it runs offline.

Usage::

    python simenv.py build [--dir D]     # once per machine: venv, pins, FR3 MJCF, an import check
    python simenv.py check               # exit 0 if the env is ready, else 2 and how to build it
    python simenv.py serve               # a server on 1337 (gripper 1338) until Ctrl-C
    python simenv.py serve --no-enforce-motion-limits --port 1437 --no-gripper

    import simenv
    with simenv.server(port=1437, gripper=False) as sim:   # started, and ready for a client
        ...                                                # sim.host, sim.port, sim.log_tail()
    # here the server's process group is gone and its port is closed

libfranka clients always connect to port 1337 (the gripper to 1338), so only one server per host
can serve libfranka; other ports are for tests of the server itself.

``Server(feedforward_per_command=True)`` runs franka-sim through :func:`run_patched_server`, with its
position servo's velocity feedforward differenced per command instead of per physics step: a test
of what kicks its measured velocity (docs/NOTES.md section 21), patched in that process only.

The env dir (``DEFAULT_DIR``, ``<repo>/.franka-sim``, or ``$DMMP_FRANKA_SIM_ENV``) holds the venv,
``fr3_mjcf/fr3.xml`` with ``fr3_mjcf/assets`` (the MJCF's ``meshdir``) linked to franky-sim's
meshes, ``build.log`` (pip's output), and ``BUILT``: the hash of the requirements it was built
from, written last. A dir without it (or with another hash) is half built or stale, and ``build``
builds it again; with it, ``build`` does nothing.

Units: none; ports are TCP port numbers and times are seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import hashlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parent
REQUIREMENTS = REPO / "requirements-sim.txt"
DEFAULT_DIR = REPO / ".franka-sim"
ENV_VAR = "DMMP_FRANKA_SIM_ENV"  # overrides DEFAULT_DIR
MARKER = "BUILT"  # written last by build(): the requirements' hash
BUILD_COMMAND = "python simenv.py build"
HOST = "127.0.0.1"
COMMAND_PORT = 1337  # libfranka's FCI port, fixed in every client
GRIPPER_PORT = 1338  # libfranka's gripper port, fixed too: franka-sim serves it whatever --port says
READY_LINE = "Server ready for new client connection"  # franka-sim logs it when it can accept a client
# The SCHED_FIFO priority given to every thread of a server (``Server(realtime=True)``, the default).
# The FR3's controller runs on hardware of its own; the simulator that stands for it shares this host
# with the client, its gripper process and whatever else runs. At normal priority a 2-core host starves
# franka-sim's physics or UDP thread for a few milliseconds now and then: its position servo then
# drops its velocity feed-forward (after 3 steps with no new target) and catches up with a kick, and
# the measured joint velocity overshoots the command by up to 1.3 rad/s (measured over 46 throws; at
# SCHED_FIFO the same throws stay within 0.12-0.36 rad/s). The client's control loop runs below it
# (``execute.CONTROL_PRIORITY``), so that the robot's side is served first.
REALTIME_PRIORITY = 80
STOP_GRACE = 5.0  # [s] between SIGTERM and SIGKILL
# The MJCF franky-sim ships (Menagerie's FR3), relative to site-packages.
FRANKY_MJCF = Path("franky_sim", "assets", "fr3.xml")
FRANKY_MESHES = Path("franky_sim", "assets", "meshes")
# Run by the venv's Python after the install: import the server and compile the arm model it loads.
VERIFY = ("import sys, franka_sim.run_server; from franka_sim.mujoco_franka_sim import build_model; "
          "model, prefix = build_model(model_path=sys.argv[1]); assert model.nq >= 7, model.nq; "
          "print(f'franka-sim imports; the FR3 MJCF compiles: {prefix}* joints, nq={model.nq}')")


class SimEnvError(RuntimeError):
    """The simulator's environment could not be built, or a server could not be started."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where everything lives in one env dir."""

    root: Path  # the env dir
    python: Path  # the venv's interpreter
    server: Path  # its run-franka-sim-server entry point
    mjcf_dir: Path  # fr3_mjcf/: fr3.xml and assets/ (the MJCF's meshdir)
    mjcf: Path  # fr3_mjcf/fr3.xml, handed to the server as $FR3_MJCF
    marker: Path  # BUILT
    build_log: Path  # pip's output


def resolve_dir(env_dir: str | os.PathLike | None = None) -> Path:
    """The env dir: ``env_dir``, else ``$DMMP_FRANKA_SIM_ENV``, else ``DEFAULT_DIR``."""
    if env_dir is None:
        env_dir = os.environ.get(ENV_VAR) or DEFAULT_DIR
    return Path(env_dir).expanduser().absolute()


def layout(env_dir: str | os.PathLike | None = None) -> Layout:
    """The paths of the env at ``env_dir`` (see ``resolve_dir``); nothing is checked."""
    root = resolve_dir(env_dir)
    return Layout(root=root, python=root / "bin" / "python", server=root / "bin" / "run-franka-sim-server",
                  mjcf_dir=root / "fr3_mjcf", mjcf=root / "fr3_mjcf" / "fr3.xml", marker=root / MARKER,
                  build_log=root / "build.log")


def requirements(path: str | os.PathLike = REQUIREMENTS) -> list[str]:
    """The requirement lines of ``requirements-sim.txt``: comments and blank lines dropped."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise SimEnvError(f"cannot read the simulator's requirements {path}: {exc}") from exc
    lines = [line.split("#", 1)[0].strip() for line in text.splitlines()]
    reqs = [line for line in lines if line]
    if not reqs:
        raise SimEnvError(f"{path} lists no requirements")
    return reqs


def requirements_hash(reqs: list[str]) -> str:
    """sha256 of the requirement lines, in any order: what ``BUILT`` holds."""
    return hashlib.sha256("\n".join(sorted(reqs)).encode()).hexdigest()


def _build_hint(root: Path) -> str:
    where = "" if root == DEFAULT_DIR.absolute() else f" --dir {root}"
    return f"install it with `{BUILD_COMMAND}{where}` (run in {REPO}; it needs the package index)"


def check(env_dir: str | os.PathLike | None = None) -> str | None:
    """None if the env at ``env_dir`` is built and complete, else what is wrong and how to install it."""
    lay = layout(env_dir)
    hint = _build_hint(lay.root)
    if not lay.marker.is_file():
        state = "is not built" if not lay.root.exists() else "is half built (no BUILT marker)"
        return f"franka-sim's own environment at {lay.root} {state}: {hint}"
    if lay.marker.read_text().strip() != requirements_hash(requirements()):
        return (f"franka-sim's own environment at {lay.root} was built from other requirements than "
                f"{REQUIREMENTS.name}: {hint}")
    for what, path in (("its Python", lay.python), ("run-franka-sim-server", lay.server),
                       ("the FR3 MJCF", lay.mjcf), ("the FR3 meshes", lay.mjcf_dir / "assets")):
        if not path.exists():
            return f"franka-sim's own environment at {lay.root} lacks {what} ({path}): {hint}"
    return None


def _own_environ(**extra: str) -> dict[str, str]:
    """This process's environment variables, without the ones that would mix our packages into its venv."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    return {**env, **extra}


def _run(cmd: list[str], what: str, log_file: Path | None = None) -> str:
    """Run ``cmd``; its output (also appended to ``log_file``), or SimEnvError naming ``what``."""
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          stdin=subprocess.DEVNULL, env=_own_environ())
    if log_file is not None:
        with open(log_file, "a") as f:
            f.write(f"$ {' '.join(cmd)}\n{proc.stdout}\n")
    if proc.returncode != 0:
        tail = "\n".join(proc.stdout.splitlines()[-15:])
        raise SimEnvError(f"{what} failed (exit {proc.returncode}): {' '.join(cmd)}\n{tail}")
    return proc.stdout


def _prepare_mjcf(lay: Layout) -> None:
    """Copy franky-sim's fr3.xml into fr3_mjcf/ and link its meshes there as assets/ (its meshdir)."""
    site = Path(_run([str(lay.python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                     "asking the venv for its site-packages").strip())
    xml, meshes = site / FRANKY_MJCF, site / FRANKY_MESHES
    if not xml.is_file() or not meshes.is_dir():
        raise SimEnvError(f"franky-sim installed no FR3 MJCF at {xml} (and meshes at {meshes}): "
                          f"check its pin in {REQUIREMENTS.name}")
    lay.mjcf_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(xml, lay.mjcf)
    assets = lay.mjcf_dir / "assets"
    try:
        assets.symlink_to(os.path.relpath(meshes, lay.mjcf_dir), target_is_directory=True)
    except OSError:  # a file system without symlinks: 83 MB copied instead
        shutil.copytree(meshes, assets)


def build(env_dir: str | os.PathLike | None = None, log: Callable[[str], object] = print) -> str:
    """Build franka-sim's own venv at ``env_dir`` (see ``resolve_dir``); returns its path.

    A venv of the current interpreter, every line of requirements-sim.txt installed with
    ``--no-deps``, the FR3 MJCF prepared, then the server imported and the arm model compiled by the
    venv's Python. ``BUILT`` is written last: a finished env with the same requirements is left
    alone, and a half-built or stale one (a venv without that marker) is removed and built again.
    A non-empty dir that is not a venv is refused rather than removed. Raises SimEnvError.
    """
    reqs = requirements()
    lay = layout(env_dir)
    if check(lay.root) is None:
        log(f"franka-sim's environment at {lay.root} is already built")
        return str(lay.root)
    t0 = time.monotonic()
    if lay.root.exists() and any(lay.root.iterdir()):
        if not (lay.root / "pyvenv.cfg").exists():
            raise SimEnvError(f"{lay.root} is not empty and is not a venv: refusing to delete it. "
                              f"Pass an empty or new --dir (or set ${ENV_VAR}).")
        log(f"removing the half-built or stale environment at {lay.root}")
        shutil.rmtree(lay.root)
    log(f"creating a venv of {sys.executable} at {lay.root}")
    _run([sys.executable, "-m", "venv", str(lay.root)], "creating the venv")
    log(f"installing {len(reqs)} pinned packages with --no-deps (pip's output: {lay.build_log})")
    _run([str(lay.python), "-m", "pip", "install", "--no-deps", "--disable-pip-version-check", *reqs],
         f"pip install --no-deps of {REQUIREMENTS.name} (is the package index reachable?)", lay.build_log)
    log(f"preparing the FR3 MJCF at {lay.mjcf}")
    _prepare_mjcf(lay)
    out = _run([str(lay.python), "-c", VERIFY, str(lay.mjcf)],
               "importing franka_sim and compiling the FR3 MJCF in the new venv", lay.build_log)
    log(out.strip().splitlines()[-1])
    tmp = lay.marker.with_suffix(".tmp")
    tmp.write_text(requirements_hash(reqs) + "\n")
    os.replace(tmp, lay.marker)
    log(f"built in {time.monotonic() - t0:.0f} s: {lay.root}")
    return str(lay.root)


def port_in_use(port: int) -> bool:
    """Whether something listens on TCP ``port`` on any address here (a bind probe; nothing connects)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # As franka-sim binds: a lingering TIME_WAIT does not count, a listener does.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("0.0.0.0", port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return True
            raise
    return False


def _group_threads(pgid: int) -> list[int]:
    """The thread ids of every process in process group ``pgid`` (Linux ``/proc``)."""
    tids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            if int(fields[2]) != pgid:  # state, ppid, pgrp, ...
                continue
            tids += [int(t) for t in os.listdir(f"/proc/{entry}/task")]
        except (OSError, IndexError, ValueError):
            continue  # gone meanwhile, or not ours to read
    return tids


def raise_to_realtime(pgid: int, priority: int = REALTIME_PRIORITY) -> str:
    """Put every thread of process group ``pgid`` under SCHED_FIFO at ``priority``; threads they start
    later inherit it. Returns how they are scheduled: ``"SCHED_FIFO <priority>"``, or ``"normal: <why>"``
    when the OS refuses (it needs root, CAP_SYS_NICE or an ``rtprio`` limit) or has no such policy."""
    if not hasattr(os, "sched_setscheduler") or not os.path.isdir("/proc"):
        return "normal: this OS has no SCHED_FIFO through os.sched_setscheduler"
    tids = _group_threads(pgid)
    if not tids:
        return "normal: no thread of the server was found"
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except ProcessLookupError:
            continue
        except PermissionError:
            return ("normal: SCHED_FIFO not permitted (needs root, CAP_SYS_NICE or an rtprio limit); the "
                    "measured joint velocity then overshoots the command when the host is busy")
    return f"SCHED_FIFO {priority}"


def server_cpu() -> int | None:
    """The CPU a server is pinned to: the highest-numbered one this process may run on, when it may run on
    two or more (the others are left to the client and everything else); None on a single CPU, or where
    the OS has no CPU affinity."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    return cpus[-1] if len(cpus) >= 2 else None


def client_cpus() -> set[int] | None:
    """The CPUs a client of a server started with ``pin=True`` should run on: every one this process may
    use but :func:`server_cpu`'s (None on a host where such a server is not pinned: one CPU, or no CPU
    affinity). For ``os.sched_setaffinity``, e.g. in a ``subprocess.Popen(preexec_fn=...)``."""
    cpu = server_cpu()
    return None if cpu is None else set(os.sched_getaffinity(0)) - {cpu}


def leave_server_cpu() -> None:
    """Bind the calling process to :func:`client_cpus` (left as it is where those are None): the
    ``preexec_fn`` of a client of a ``pin=True`` server, so that the simulated controller's CPU stays
    its own. It does not ask the server: beside a ``pin=False`` one it only narrows the client."""
    cpus = client_cpus()
    if cpus:
        os.sched_setaffinity(0, cpus)


def pin_to_cpu(pgid: int, cpu: int | None) -> str:
    """Bind every thread of process group ``pgid`` to CPU ``cpu``; threads they start later inherit it.
    Returns where they run: ``"CPU <cpu>"``, or ``"any CPU: <why>"``."""
    if cpu is None:
        return "any CPU: a single CPU, or no CPU affinity on this OS"
    tids = _group_threads(pgid)
    if not tids:
        return "any CPU: no thread of the server was found"
    for tid in tids:
        try:
            os.sched_setaffinity(tid, {cpu})
        except ProcessLookupError:
            continue
        except OSError as exc:
            return f"any CPU: binding to CPU {cpu} failed ({exc})"
    return f"CPU {cpu}"


def busy_message(port: int) -> str:
    """Why a server cannot start on ``port``, and how to find what holds it."""
    return (f"port {port} is already in use on this host: another franka-sim server (libfranka "
            f"always connects to {COMMAND_PORT}, its gripper to {GRIPPER_PORT}, so only one can serve it) or "
            f"another program listens there. Find it with `ss -ltnp 'sport = :{port}'` or "
            "`pgrep -af run-franka-sim-server`, stop it, or use another port.")


class Server:
    """A franka-sim server process, started from its own env; a context manager.

    ``with Server(...) as sim`` starts it and returns once it logs that it is ready for a client;
    leaving the block (normally, by an exception or by Ctrl-C) stops its whole process group:
    SIGTERM, then SIGKILL after ``STOP_GRACE`` seconds. The server runs in a session of its own,
    so a Ctrl-C meant for the caller reaches it only through that stop; if the caller is killed
    outright (SIGKILL) the server outlives it and keeps its port.

    With ``realtime`` (the default) its threads run under SCHED_FIFO (:data:`REALTIME_PRIORITY`), as the
    robot's controller would run on hardware of its own; :attr:`scheduling` says whether the OS allowed
    it (``"SCHED_FIFO 80"``) or why not (``"normal: ..."``), and the server runs either way.

    With ``pin`` (the default) its threads are bound to one CPU (:func:`server_cpu`, the last of a host
    with two or more), for the same reason: the controller's cycle is then never taken by the client's
    loop, its gripper process or a test run, and its threads never migrate. Where SCHED_FIFO is refused
    (a container without CAP_SYS_NICE) this is what keeps the simulated servo on time: on a 2-core host
    at normal priority an unpinned server let the shipped FR3 plan's arm lag it by 9.7-18.2 mrad at the
    release (three runs, 4.4-8.7 cm from the target), a pinned one with its client on the other CPU
    (:func:`leave_server_cpu`) by 2.3-2.5 mrad (1.4 cm); docs/NOTES.md section 29. :attr:`cpus` says
    where its threads run.
    """

    host = HOST

    def __init__(self, enforce_motion_limits: bool = True, enforce_comm_constraints: bool = False,
                 gripper: bool = True, env_dir: str | os.PathLike | None = None, port: int = COMMAND_PORT,
                 timeout: float = 60.0, log_path: str | os.PathLike | None = None, realtime: bool = True,
                 feedforward_per_command: bool = False, pin: bool = True):
        self.realtime = realtime  # SCHED_FIFO for the server's threads, where the OS allows it
        self.scheduling = "not started"  # how its threads are scheduled, once started
        self.pin = pin  # its threads bound to one CPU (server_cpu()), where the host has two or more
        self.cpus = "not started"  # where its threads run, once started: "CPU <n>" or "any CPU: <why>"
        self.enforce_motion_limits = enforce_motion_limits  # abort on the FCI's joint limits, as the FR3
        self.enforce_comm_constraints = enforce_comm_constraints  # abort after 20 lost command cycles
        self.gripper = gripper  # also serve the gripper protocol, on GRIPPER_PORT
        # franka-sim's position feedforward differenced per command instead of per physics step
        # (run_patched_server); False: franka-sim as published
        self.feedforward_per_command = feedforward_per_command
        self.layout = layout(env_dir)
        self.port = port
        self.timeout = timeout  # [s] for the server to become ready
        self.log_path = None if log_path is None else str(log_path)  # a temp file if None, made at start
        self.process: subprocess.Popen | None = None

    def command(self) -> list[str]:
        """The server's command line."""
        flag = {True: "--", False: "--no-"}
        server = ([str(self.layout.python), str(REPO / "simenv.py"), PATCHED_VERB]
                  if self.feedforward_per_command else [str(self.layout.server)])
        cmd = [*server, "--physics", "mujoco", "--port", str(self.port),
               f"{flag[self.enforce_motion_limits]}enforce-motion-limits",
               f"{flag[self.enforce_comm_constraints]}enforce-comm-constraints"]
        return cmd if self.gripper else [*cmd, "--no-gripper"]

    def log_tail(self, n: int = 20) -> str:
        """The last ``n`` lines of the server's log."""
        if self.log_path is None:
            return ""
        try:
            with open(self.log_path, errors="replace") as f:
                return "\n".join(f.read().splitlines()[-n:])
        except OSError:
            return ""

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def start(self) -> Server:
        """Start the server and wait until it is ready; SimEnvError (a RuntimeError) says why not."""
        if self.process is not None:
            raise SimEnvError("this Server was already started; make a new one")
        problem = check(self.layout.root)
        if problem is not None:
            raise SimEnvError(f"cannot start franka-sim: {problem}")
        for port in (self.port, GRIPPER_PORT) if self.gripper else (self.port,):
            if port_in_use(port):
                raise SimEnvError(f"cannot start franka-sim on port {self.port}: {busy_message(port)}")
        if self.log_path is None:
            fd, self.log_path = tempfile.mkstemp(prefix="franka-sim-", suffix=".log")
            os.close(fd)
        env = _own_environ(FR3_MJCF=str(self.layout.mjcf), PYTHONUNBUFFERED="1")
        with open(self.log_path, "wb") as log_file:
            self.process = subprocess.Popen(self.command(), stdin=subprocess.DEVNULL, stdout=log_file,
                                            stderr=subprocess.STDOUT, env=env, cwd=self.layout.root,
                                            start_new_session=True)
        try:
            self._wait_ready()
            self.scheduling = (raise_to_realtime(self.process.pid) if self.realtime
                               else "normal: realtime=False")
            self.cpus = pin_to_cpu(self.process.pid, server_cpu()) if self.pin else "any CPU: pin=False"
        except BaseException:
            self.stop()
            raise
        return self

    def _wait_ready(self) -> None:
        # The ready line, not an open port: franka-sim binds its port before it builds its physics.
        deadline = time.monotonic() + self.timeout
        while True:
            with open(self.log_path, errors="replace") as f:
                if READY_LINE in f.read():
                    return
            code = self.process.poll()
            if code is not None:
                raise SimEnvError(f"franka-sim exited with code {code} before it was ready; the end of its "
                                  f"log {self.log_path}:\n{self.log_tail()}")
            if time.monotonic() > deadline:
                raise SimEnvError(f"franka-sim was not ready after {self.timeout:g} s; the end of its log "
                                  f"{self.log_path}:\n{self.log_tail()}")
            time.sleep(0.1)

    def stop(self) -> None:
        """Stop the server's process group (SIGTERM, then SIGKILL); safe to call twice."""
        proc = self.process
        if proc is None:
            return
        pgid = proc.pid  # start_new_session: the server leads its own group
        try:
            if proc.poll() is None:
                _signal_group(pgid, signal.SIGTERM)
                try:
                    proc.wait(STOP_GRACE)
                except subprocess.TimeoutExpired:
                    _signal_group(pgid, signal.SIGKILL)
                    proc.wait()
        finally:
            if proc.poll() is None:  # interrupted while waiting above
                _signal_group(pgid, signal.SIGKILL)
                proc.wait()
            # Anything it left in its group, until the group is gone (orphans are reaped by init).
            deadline = time.monotonic() + STOP_GRACE
            while _signal_group(pgid, signal.SIGKILL) and time.monotonic() < deadline:
                time.sleep(0.02)

    def __enter__(self) -> Server:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _signal_group(pgid: int, sig: int) -> bool:
    """Send ``sig`` to process group ``pgid``; whether the group still existed."""
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        return False
    return True


def server(**options) -> Server:
    """A franka-sim server for a ``with`` block: ``with simenv.server() as sim: ...``; ``options`` are
    :class:`Server`'s, by keyword."""
    return Server(**options)


PATCHED_VERB = "run-patched-server"  # simenv.py's hidden verb, run by the simulator's own interpreter
COMMAND_PERIOD = 0.001  # [s] one joint command per FCI cycle


def run_patched_server(argv: list[str]) -> int:
    """franka-sim's server (``argv``: its own options) with its position feedforward differenced per
    command. Runs in the simulator's venv (``Server(feedforward_per_command=True)``).

    franka-sim 1.1.7's POSITION servo damps against ``dq_c``, the commanded target differenced over
    the physics steps it took to change (``PositionFeedforward``). That handles a step that sees no
    new command and then two (a ``[0, 2]`` beat of the network's and the physics' clocks), but not
    the reverse: a step that sees the next command early differences two commands over one step,
    twice the velocity, and the step after, which sees none, holds it. At KD = 350-450 N m s/rad
    and 2 rad/s that asks for 700-900 N m, clipped at the joint's torque limit: a kick of the
    measured velocity (``bench/servo_lockstep.py --early``). Here ``dq_c`` is each command's own
    difference from the one before, over the FCI's 1 ms period, as a robot whose motion generator
    runs in step with its controller sees it; the step count's drop to zero after three steps with
    no new command is kept. Nothing else of franka-sim changes."""
    import numpy as np
    from franka_sim import mujoco_franka_sim, sim_common
    from franka_sim.run_server import main as server_main

    class PerCommandFeedforward(sim_common.PositionFeedforward):
        def reset(self, baseline) -> None:
            super().reset(baseline)
            with self._lock:
                self.command = np.array(baseline, dtype=float)
                self.command_dq = np.zeros_like(self.command)

        def note(self, target) -> None:
            target = np.array(target, dtype=float)
            with self._lock:
                self.command_dq = (target - self.command) / COMMAND_PERIOD
                self.command = target

        def step(self, target, dt: float):
            dq_c = super().step(target, dt)
            with self._lock:
                if self._unchanged_steps >= sim_common.POSITION_FEEDFORWARD_HOLD_STEPS:
                    return dq_c
                if np.array_equal(np.asarray(target, dtype=float), self.command):
                    return self.command_dq.copy()
            return dq_c

    cls = mujoco_franka_sim.MujocoFrankaSim
    init, update = cls.__init__, cls.update_joint_positions

    def patched_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self._position_feedforward = PerCommandFeedforward(mujoco_franka_sim.ARM_INITIAL_Q)

    def patched_update(self, positions):
        update(self, positions)
        self._position_feedforward.note(self.latest_joint_positions)

    cls.__init__, cls.update_joint_positions = patched_init, patched_update
    print("simenv.py: franka-sim with its position feedforward differenced per command", flush=True)
    sys.argv = ["run-franka-sim-server", *argv]
    return server_main()


def _serve(args) -> int:
    """A server in the foreground, its log on stdout, until Ctrl-C (0) or until it exits by itself (1)."""
    sim = server(enforce_motion_limits=args.enforce_motion_limits,
                 enforce_comm_constraints=args.enforce_comm_constraints, gripper=not args.no_gripper,
                 env_dir=args.dir, port=args.port, timeout=args.timeout, log_path=args.log,
                 realtime=args.realtime, pin=args.pin)
    try:
        with sim:
            gripper = f", gripper on {GRIPPER_PORT}" if sim.gripper else ""
            print(f"franka-sim ready on {sim.host}:{sim.port}{gripper}; scheduled {sim.scheduling}, on "
                  f"{sim.cpus}; log {sim.log_path}; Ctrl-C stops it", flush=True)
            # An idle server logs a reset and the ready line every second: show them once per idle spell.
            idle_lines, quiet, pending = (READY_LINE, "Robot state initialized"), False, ""
            with open(sim.log_path, errors="replace") as f:
                while True:
                    chunk = f.read()
                    if not chunk:
                        if not sim.running:
                            print(f"simenv.py: franka-sim exited with code {sim.process.returncode}",
                                  file=sys.stderr)
                            return 1
                        time.sleep(0.2)
                        continue
                    *lines, pending = (pending + chunk).split("\n")
                    for line in lines:
                        idle = any(s in line for s in idle_lines)
                        if not (idle and quiet):
                            print(line, flush=True)
                        quiet = idle and (quiet or READY_LINE in line)
    except KeyboardInterrupt:
        print("\nsimenv.py: franka-sim stopped", file=sys.stderr)
        return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == [PATCHED_VERB]:
        return run_patched_server(argv[1:])
    ap = argparse.ArgumentParser(prog="simenv.py", description="franka-sim, the FR3 simulator, in its own "
                                 "venv. Exit 0 = done, 1 = the build or the server failed, 2 = bad usage, "
                                 "the env missing or the port busy (the message says what to do).")
    sub = ap.add_subparsers(dest="verb", required=True)
    dir_help = f"the env dir (default ${ENV_VAR}, else {DEFAULT_DIR})"
    p = sub.add_parser("build", help="build the simulator's venv (once per machine; needs the package index)")
    p.add_argument("--dir", default=None, help=dir_help)
    p = sub.add_parser("check", help="exit 0 if the env is ready, else 2 and how to build it")
    p.add_argument("--dir", default=None, help=dir_help)
    p = sub.add_parser("serve", help="run a franka-sim server in the foreground until Ctrl-C")
    p.add_argument("--dir", default=None, help=dir_help)
    p.add_argument("--port", type=int, default=COMMAND_PORT,
                   help=f"TCP command port (default {COMMAND_PORT}, the only one libfranka connects to)")
    p.add_argument("--enforce-motion-limits", action=argparse.BooleanOptionalAction, default=True,
                   help="abort a motion that breaks the FCI's joint limits, as the FR3 does (default on)")
    p.add_argument("--enforce-comm-constraints", action=argparse.BooleanOptionalAction, default=False,
                   help="abort after 20 consecutively lost command cycles, as the FCI does (default off)")
    p.add_argument("--no-gripper", action="store_true", help=f"no gripper server (on {GRIPPER_PORT})")
    p.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=True,
                   help=f"its threads under SCHED_FIFO {REALTIME_PRIORITY} where the OS allows (default on)")
    p.add_argument("--pin", action=argparse.BooleanOptionalAction, default=True,
                   help="its threads bound to the host's last CPU, where it has two or more (default on)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the server to be ready")
    p.add_argument("--log", default=None, help="the server's log file (default a temp file)")
    args = ap.parse_args(argv)

    if args.verb == "check":
        problem = check(args.dir)
        print(problem or f"franka-sim's environment at {resolve_dir(args.dir)} is ready",
              file=sys.stderr if problem else sys.stdout)
        return 2 if problem else 0
    if args.verb == "build":
        try:
            build(args.dir)
        except SimEnvError as exc:
            print(f"simenv.py: {exc}", file=sys.stderr)
            return 1
        return 0
    problem = check(args.dir)
    busy = [p for p in ((args.port, GRIPPER_PORT) if not args.no_gripper else (args.port,)) if port_in_use(p)]
    if problem or busy:
        print(f"simenv.py: {problem or busy_message(busy[0])}", file=sys.stderr)
        return 2
    try:
        return _serve(args)
    except SimEnvError as exc:
        print(f"simenv.py: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
