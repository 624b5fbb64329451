"""Ahead-of-time compiled constraint kernels (AOTInductor packages) for the online planner.

The planner's two hot loops are the constraint rows of its candidates (float32, 10,000 states
per call) and the one float64 pass over the executed throw (5,001 states: verdict rows,
nominal margins and torques, ``throw_task.state_report``). ``torch.compile`` makes both about
4x faster, but every new process pays seconds of compilation before its first fast call. An
AOTInductor package is that compilation done once and saved: a later process loads it in
milliseconds (torch's C++ package loader) and runs compiled kernels from its first answer.

Build them once per machine (and again after a change to the robot model, the limits, the
constraint code or torch; a stale package is refused, and the planner runs eager)::

    python plan.py --warm-up        # about a minute on 2 cores; writes kernels/

then every ``python plan.py`` and ``--serve`` loads them (``--kernels eager`` to run without).
Each package runs the same Python functions as the eager path (``throw_task``), exported with
``torch.export`` for any number of states, and the tests compare the two.

Layout: ``kernels/manifest.json`` (the fingerprint it was built for, the torch version, the
files), ``kernels/rows32.pt2``, ``kernels/report64.pt2``. Units as ``throw_task``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing
import os
import platform
import time

import torch

import robot
import throw_task as tt

DEFAULT_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "kernels")
MANIFEST = "manifest.json"
FILES = {"rows32": "rows32.pt2", "report64": "report64.pt2"}
_SOURCES = ("robot.py", "throw_task.py", "kernels.py")  # what the kernels are compiled from


@dataclasses.dataclass(frozen=True)
class Kernels:
    """Loaded kernels, in the internal layout (every state array ``(7, N)``).

    - ``rows32(qs, dqs, ddqs, dddqs)``: float32 -> ``(46, N)`` rows against the solver limits;
    - ``report64(qs, dqs, ddqs, dddqs)``: float64 -> ``(rows (46, N), nominal_worst (8,),
      torque (7, N))`` (``throw_task.state_report`` against the solver and nominal limits).
    """

    rows32: object
    report64: object
    folder: str


class _Rows(torch.nn.Module):
    def __init__(self, limits: robot.PandaLimits):
        super().__init__()
        self.limits = limits

    def forward(self, qs, dqs, ddqs, dddqs):
        return tt.constraint_rows(qs, dqs, ddqs, dddqs, self.limits, robot.PANDA)


class _Report(torch.nn.Module):
    def __init__(self, limits: robot.PandaLimits, nominal: robot.PandaLimits):
        super().__init__()
        self.limits, self.nominal = limits, nominal

    def forward(self, qs, dqs, ddqs, dddqs):
        return tt.state_report_rows(qs, dqs, ddqs, dddqs, self.limits, self.nominal, robot.PANDA)


def fingerprint(limits: robot.PandaLimits | None = None, nominal: robot.PandaLimits | None = None) -> str:
    """What a package is valid for: the sources it was compiled from, the model, both limits,
    torch's version, the machine's architecture and vector instruction set (the compiled code
    uses it), and Python. Any change makes a package stale."""
    limits = tt.solver_limits() if limits is None else limits
    nominal = robot.PandaLimits() if nominal is None else nominal
    h = hashlib.sha256()
    here = os.path.dirname(os.path.abspath(__file__))
    for name in _SOURCES:
        with open(os.path.join(here, name), "rb") as f:
            h.update(f.read())
    for part in (repr(robot.PANDA), repr(limits), repr(nominal), torch.__version__, platform.machine(),
                 torch.backends.cpu.get_cpu_capability(), platform.python_version()):
        h.update(part.encode())
    return h.hexdigest()


def _example(dtype: torch.dtype, n: int = 64) -> tuple:
    g = torch.Generator().manual_seed(0)
    return tuple(0.3 * torch.randn(robot.N_JOINTS, n, generator=g, dtype=dtype) for _ in range(4))


def _build_here(folder: str) -> dict:
    """Export and compile both kernels in this process; returns the manifest."""
    os.makedirs(folder, exist_ok=True)
    limits, nominal = tt.solver_limits(), robot.PandaLimits()
    stamp = fingerprint(limits, nominal)  # of the sources as the build starts
    n = torch.export.Dim("N", min=2, max=10_000_000)
    shapes = tuple({1: n} for _ in range(4))
    timings = {}
    for key, module, dtype in (("rows32", _Rows(limits), torch.float32),
                               ("report64", _Report(limits, nominal), torch.float64)):
        t0 = time.perf_counter()
        robot.build_constants(robot.PANDA, dtype, torch.device("cpu"))  # outside the trace
        exported = torch.export.export(module, _example(dtype), dynamic_shapes=shapes)
        tmp = os.path.join(folder, "tmp-" + FILES[key])  # aoti wants a .pt2 name
        try:
            torch._inductor.aoti_compile_and_package(exported, package_path=tmp)
            os.replace(tmp, os.path.join(folder, FILES[key]))
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
        timings[key] = round(time.perf_counter() - t0, 1)
        print(f"kernels: {key} compiled in {timings[key]:.0f} s", flush=True)
    manifest = {"fingerprint": stamp, "torch": torch.__version__, "machine": platform.machine(),
                "cpu_capability": torch.backends.cpu.get_cpu_capability(), "files": FILES, "build_s": timings}
    with open(os.path.join(folder, MANIFEST + ".tmp"), "w") as f:
        json.dump(manifest, f, indent=1)
    os.replace(os.path.join(folder, MANIFEST + ".tmp"), os.path.join(folder, MANIFEST))
    return manifest


def _build_child(folder: str) -> None:
    import warnings

    warnings.filterwarnings("ignore")  # torch.export's deprecation notes; errors still raise
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    _build_here(folder)


def build(folder: str = DEFAULT_DIR) -> dict:
    """Build both packages into ``folder`` in a child process (tracing leaves nothing behind in
    the caller's caches); returns the manifest. Raises ``RuntimeError`` when the build fails."""
    ctx = multiprocessing.get_context("spawn")
    proc = ctx.Process(target=_build_child, args=(folder,), name="kernel-build")
    proc.start()
    proc.join()
    if proc.exitcode != 0:
        raise RuntimeError(f"building the compiled kernels into {folder} failed (exit {proc.exitcode}); "
                           "the planner still runs eager (--kernels eager)")
    return read_manifest(folder)


def read_manifest(folder: str = DEFAULT_DIR) -> dict | None:
    """The manifest of ``folder``, or None when there is none (or it does not parse)."""
    try:
        with open(os.path.join(folder, MANIFEST)) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def load(folder: str = DEFAULT_DIR) -> tuple[Kernels | None, str | None]:
    """``(kernels, None)`` when ``folder`` holds fresh packages, else ``(None, why)``: one line
    saying what is missing or stale and how to rebuild, for stderr."""
    rebuild = "build them with `python plan.py --warm-up`; running eager"
    manifest = read_manifest(folder)
    if manifest is None:
        return None, f"no compiled kernels in {folder} ({rebuild})"
    if manifest.get("fingerprint") != fingerprint():
        return None, (f"the compiled kernels in {folder} are stale: built for torch {manifest.get('torch')} "
                      "and another version of the robot model, limits or constraint code (re" + rebuild + ")")
    paths = {k: os.path.join(folder, v) for k, v in FILES.items()}
    missing = [p for p in paths.values() if not os.path.exists(p)]
    if missing:
        return None, (f"the compiled kernels in {folder} are incomplete: {', '.join(missing)} missing "
                      f"({rebuild})")
    try:
        loaded = {k: _load_package(p) for k, p in paths.items()}
    except Exception as exc:  # a package that does not load on this machine: say so, run eager
        return None, f"the compiled kernels in {folder} do not load ({type(exc).__name__}: {exc}; {rebuild})"
    return Kernels(loaded["rows32"], loaded["report64"], folder), None


class _Package:
    """An AOTInductor package run through torch's own C++ loader: ``package(*tensors)`` -> one
    tensor, or a tuple for several outputs. ``torch._inductor.aoti_load_package`` wraps the same
    loader, but importing ``torch._inductor`` costs about 2.5 s of a process's start-up."""

    def __init__(self, path: str):
        self._loader = torch._C._aoti.AOTIModelPackageLoader(path, "model", False, 1, -1)

    def __call__(self, *tensors: torch.Tensor):
        out = self._loader.run(list(tensors))
        return out[0] if len(out) == 1 else tuple(out)


def _load_package(path: str):
    if hasattr(torch._C, "_aoti") and hasattr(torch._C._aoti, "AOTIModelPackageLoader"):
        return _Package(path)
    from torch._inductor import aoti_load_package  # the public loader, slower to import

    return aoti_load_package(path)
