"""train.py collect --cluster: Dask's scheduler gives the sequential dataset, bit for bit,
through resumes and a worker killed mid-unit; a bad address fails fast and says which."""

import dataclasses
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

import cluster
import collect
import trajopt
from conftest import ROOT

# 4 tasks x 4 short runs, eager: a unit takes a few seconds on 2 cores, so a kill lands mid-run.
TINY = collect.CollectConfig(robot="panda", runs_per_task=4, max_iters=300, first_tasks=4, compiled=False)
CLI = ["--first-tasks", "4", "--runs-per-task", "4", "--max-iters", "300", "--no-compile"]



def _quiet(*_args, **_kwargs):
    pass


def _wait_for(predicate, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _units(workdir) -> list[str]:
    folder = os.path.join(workdir, "units")
    return sorted(f for f in os.listdir(folder) if f.endswith(".pt")) if os.path.isdir(folder) else []


def _flaky_unit(task_index: int, settings: dict) -> trajopt.ThrowDataset:
    """``cluster.run_unit``, except that task 1 fails."""
    if task_index == 1:
        raise RuntimeError("injected failure")
    cfg = collect.CollectConfig(**settings)
    return collect.collect_task(task_index, collect.task_grid(cfg)[task_index], cfg, log=_quiet)


@pytest.fixture(scope="module")
def sequential(tmp_path_factory):
    """The reference: the same setting collected in this process."""
    work = tmp_path_factory.mktemp("sequential")
    collect.collect(TINY, str(work), log=_quiet)
    data = collect.merge(TINY, str(work), str(work / "throws.pt"), log=_quiet)
    assert len(data) > 0
    return data


@pytest.mark.slow  # trajectory optimisation on worker processes
def test_local_cluster_of_two_workers_gives_the_sequential_dataset_bit_for_bit(sequential, tmp_path):
    lines = []
    cluster.collect(TINY, str(tmp_path), cluster.parse_address("local:2"),
                    log=lambda *a, **k: lines.append(a[0]))
    data = collect.merge(TINY, str(tmp_path), str(tmp_path / "throws.pt"), log=_quiet)
    assert data.digest() == sequential.digest()
    assert "2 workers now" in lines[0]
    assert sum("valid in" in line for line in lines) == 4  # one progress line per unit, as it finished
    assert "4/4 tasks" in lines[-1] and "min left" in lines[-1]


@pytest.mark.slow  # trajectory optimisation on worker processes
def test_collection_killed_and_resumed_on_a_cluster_skips_finished_units(sequential, tmp_path):
    work = str(tmp_path)
    cmd = [sys.executable, "train.py", "collect", "--cluster", "local:2", *CLI, "--workdir", work,
           "--out", os.path.join(work, "throws.pt")]
    client = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)  # its own group: the kill takes its workers too
    try:
        _wait_for(lambda: _units(work), 120, "the first unit")
    finally:
        os.killpg(client.pid, signal.SIGKILL)
        client.wait()
    finished = _units(work)
    assert 1 <= len(finished) < 4, finished  # killed mid-run
    stamps = {f: os.path.getmtime(os.path.join(work, "units", f)) for f in finished}
    assert not os.path.exists(os.path.join(work, "throws.pt"))
    lines = []
    cluster.collect(TINY, work, cluster.parse_address("local:2"), log=lambda *a, **k: lines.append(a[0]))
    assert f"{len(finished)} already done" in lines[0]
    assert sum("valid in" in line for line in lines) == 4 - len(finished)
    assert {f: os.path.getmtime(os.path.join(work, "units", f)) for f in finished} == stamps
    data = collect.merge(TINY, work, os.path.join(work, "throws.pt"), log=_quiet)
    assert data.digest() == sequential.digest()


@pytest.mark.slow  # trajectory optimisation on in-process workers
def test_a_failed_unit_keeps_every_other_unit_and_a_rerun_runs_only_it(sequential, tmp_path, monkeypatch):
    from distributed import LocalCluster

    real = cluster.run_unit
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None,
                      protocol="tcp", scheduler_port=0) as lc:
        address = cluster.parse_address(lc.scheduler_address)
        monkeypatch.setattr(cluster, "run_unit", _flaky_unit)
        lines = []
        with pytest.raises(cluster.ClusterError, match=r"1 task\(s\) failed .*\[1\].*injected failure"):
            cluster.collect(TINY, str(tmp_path), address, log=lambda *a, **k: lines.append(a[0]))
        assert _units(tmp_path) == ["task_00.pt", "task_02.pt", "task_03.pt"]
        assert any("task 1 failed" in line for line in lines)
        monkeypatch.setattr(cluster, "run_unit", real)
        kept = {f: os.stat(os.path.join(tmp_path, "units", f)).st_mtime_ns for f in _units(tmp_path)}
        cluster.collect(TINY, str(tmp_path), address, log=lambda *a, **k: lines.append(a[0]))
    assert {f: os.stat(os.path.join(tmp_path, "units", f)).st_mtime_ns for f in kept} == kept
    assert "3 already done" in " ".join(lines)
    data = collect.merge(TINY, str(tmp_path), str(tmp_path / "throws.pt"), log=_quiet)
    assert data.digest() == sequential.digest()


@pytest.mark.slow  # trajectory optimisation on worker processes
def test_a_worker_killed_mid_unit_costs_only_that_unit(sequential, tmp_path):
    """Scheduler and workers as separate processes (the `dask` command line) on 127.0.0.1."""
    from distributed import Client

    plain = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # the scheduler needs no project
    env = {**plain, "PYTHONPATH": ROOT, "OMP_NUM_THREADS": "1"}
    scheduler_file = str(tmp_path / "scheduler.json")
    dask = [sys.executable, "-m", "dask"]
    watcher = None
    procs = [subprocess.Popen([*dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", scheduler_file], env=plain, cwd=str(tmp_path),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        _wait_for(lambda: os.path.exists(scheduler_file), 60, "the scheduler")
        workers = {}
        for name in ("w0", "w1"):  # no nanny: a killed worker stays dead
            cmd = [*dask, "worker", "--scheduler-file", scheduler_file, "--nthreads", "1", "--no-nanny",
                   "--no-dashboard", "--name", name]
            workers[name] = subprocess.Popen(cmd, env=env, cwd=str(tmp_path), stdout=subprocess.DEVNULL,
                                             stderr=subprocess.DEVNULL)
            procs.append(workers[name])
        watcher = Client(scheduler_file=scheduler_file, timeout=30)
        _wait_for(lambda: len(watcher.scheduler_info(n_workers=-1)["workers"]) == 2, 60, "two workers")
        address = cluster.parse_address(watcher.scheduler.address)
        work, errors = str(tmp_path / "work"), []

        def run():
            try:
                cluster.collect(TINY, work, address, log=_quiet)
            except Exception as exc:  # reported below
                errors.append(exc)

        client = threading.Thread(target=run, daemon=True)
        client.start()
        _wait_for(lambda: _units(work), 120, "the first unit")  # the workers are warm and busy

        def busy_worker():
            processing = watcher.processing()
            info = watcher.scheduler_info(n_workers=-1)["workers"]
            return next(((info[addr]["name"], keys) for addr, keys in processing.items()
                         if keys and addr in info), None)

        name, held = _wait_for(busy_worker, 30, "a worker with a unit in hand")
        workers[name].send_signal(signal.SIGKILL)
        client.join(timeout=300)
        assert not client.is_alive() and not errors, errors
        assert workers[name].wait(timeout=10) == -signal.SIGKILL
        assert held  # it was killed holding a unit, which another worker then ran
        assert len(_units(work)) == 4
        data = collect.merge(TINY, work, os.path.join(work, "throws.pt"), log=_quiet)
        assert data.digest() == sequential.digest()
    finally:
        if watcher is not None:
            watcher.close()
        for p in procs[::-1]:
            p.kill()
            p.wait()


def _readme_recipe() -> list[str]:
    """The lines of the fenced block that follows ``<!-- cluster-recipe -->`` in README.md."""
    with open(os.path.join(ROOT, "README.md")) as f:
        lines = f.read().splitlines()
    assert "<!-- cluster-recipe -->" in lines, "README.md lost its <!-- cluster-recipe --> marker"
    start = lines.index("<!-- cluster-recipe -->") + 1
    assert lines[start] == "```bash", "the cluster recipe must be a ```bash block right after its marker"
    end = lines.index("```", start + 1)
    return [line for line in lines[start + 1:end] if line.strip()]


def _substitute(line: str, pattern: str, replacement: str) -> str:
    """``line`` with its one match of ``pattern`` replaced; fails if the README no longer has it."""
    out, n = re.subn(pattern, lambda _: replacement, line)  # the replacement is literal text
    assert n == 1, f"expected one {pattern!r} in the README recipe line {line!r}"
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _accepts(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


@pytest.mark.slow  # a scheduler, two workers and a client, each its own interpreter (~20 s)
def test_the_readme_cluster_recipe_run_as_written_gives_the_sequential_dataset(sequential, tmp_path):
    """README.md's three lines in a shell, with only the placeholders filled in: a plain
    ``dask scheduler`` (no PYTHONPATH, not started from the checkout), workers, the client."""
    scheduler_line, worker_line, client_line = _readme_recipe()
    port, work = _free_port(), str(tmp_path / "work")
    assert scheduler_line.startswith("dask scheduler") and "PYTHONPATH" not in scheduler_line
    scheduler_line = _substitute(scheduler_line, r"\b8786\b", str(port))
    for placeholder, value in ((r"\bHOST\b", "127.0.0.1"), (r"\b8786\b", str(port)),
                               ("/path/to/checkout", shlex.quote(ROOT)), (r"--nworkers \d+", "--nworkers 2")):
        worker_line = _substitute(worker_line, placeholder, value)
    out = os.path.join(work, "throws.pt")
    tiny = " ".join([*CLI, "--workdir", shlex.quote(work), "--out", shlex.quote(out)])  # 4 tasks x 4 runs
    for placeholder, value in ((r"\bHOST\b", "127.0.0.1"), (r"\b8786\b", str(port)),
                               (r"--runs-per-task \d+", tiny)):
        client_line = _substitute(client_line, placeholder, value)
    # A user's shell: this interpreter's `python` and `dask` first on PATH, no PYTHONPATH. TMPDIR
    # keeps Dask's scratch space out of the shared /tmp; it changes nothing that is imported.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PATH=os.path.dirname(sys.executable) + os.pathsep + env.get("PATH", ""), TMPDIR=str(tmp_path))
    elsewhere = str(tmp_path)  # the scheduler and the workers start outside the checkout
    probe = subprocess.run([sys.executable, "-c", "import cluster"], cwd=elsewhere, env=env,
                           capture_output=True)
    assert probe.returncode != 0, "the project is importable outside the checkout: this test proves nothing"
    logs = {name: open(tmp_path / f"{name}.log", "wb") for name in ("scheduler", "worker")}
    procs = []
    try:
        for name, line in (("scheduler", scheduler_line), ("worker", worker_line)):
            procs.append(subprocess.Popen(["bash", "-c", line], cwd=elsewhere, env=env, stdout=logs[name],
                                          stderr=subprocess.STDOUT, start_new_session=True))
            if name == "scheduler":
                _wait_for(lambda: _accepts(port), 60, f"the scheduler on port {port}")
        client = subprocess.run(["bash", "-c", client_line], cwd=ROOT, env=env, capture_output=True,
                                text=True, timeout=180)
        scheduler_log = (tmp_path / "scheduler.log").read_text(errors="replace")
        assert client.returncode == 0, f"{client_line}\n{client.stdout}\n{client.stderr}\n{scheduler_log}"
        assert "deserializ" not in scheduler_log, scheduler_log
        assert "on the Dask cluster tcp://127.0.0.1:" in client.stdout
        data = trajopt.ThrowDataset.load(out)
        assert data.digest() == sequential.digest()
        assert f"digest {sequential.digest()[:16]}" in client.stdout.splitlines()[-1]
    finally:
        for p in procs[::-1]:  # the workers (a nanny and its children: one process group), then the scheduler
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                pass
            try:
                os.killpg(p.pid, signal.SIGKILL)  # whatever of the group is left
            except ProcessLookupError:
                pass
            p.wait()
        for f in logs.values():
            f.close()


def test_a_listener_that_is_not_a_scheduler_fails_within_the_timeout(tmp_path):
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen()  # accepts connections, never answers: Dask's handshake alone would wait for ever
    try:
        url = f"tcp://127.0.0.1:{silent.getsockname()[1]}"
        t0 = time.monotonic()
        with pytest.raises(cluster.ClusterError, match=f"{url} within 1 s"):
            cluster.collect(TINY, str(tmp_path), cluster.parse_address(url), log=_quiet, timeout=1.0)
        assert time.monotonic() - t0 < 10
    finally:
        silent.close()


def test_unreachable_scheduler_fails_within_the_timeout_and_names_the_address(tmp_path):
    t0 = time.monotonic()
    with pytest.raises(cluster.ClusterError, match=r"tcp://127\.0\.0\.1:9 within 2 s"):
        cluster.collect(TINY, str(tmp_path), cluster.parse_address("tcp://127.0.0.1:9"), log=_quiet,
                        timeout=2.0)
    assert time.monotonic() - t0 < 15


@pytest.mark.parametrize("text", ["local:0", "local:", "local:two", "tcp://nohost", "tcp://h:99999",
                                  "127.0.0.1:8786", ""])
def test_bad_cluster_address_is_refused_naming_the_accepted_forms(text):
    with pytest.raises(ValueError, match="accepted: local:N"):
        cluster.parse_address(text)


def test_cluster_addresses_parse():
    assert cluster.parse_address("local:3") == cluster.ClusterAddress("local", workers=3)
    assert cluster.parse_address("tcp://10.0.0.5:8786").url == "tcp://10.0.0.5:8786"
    assert str(cluster.parse_address("local:2")) == "local:2"


@pytest.mark.slow  # trajectory optimisation on worker processes
def test_the_unit_is_a_pure_function_of_settings_and_task():
    assert cluster.unit_token({"a": 1, "b": 2}) == cluster.unit_token({"b": 2, "a": 1})
    assert cluster.unit_token({"a": 1}) != cluster.unit_token({"a": 2})
    settings = {**dataclasses.asdict(collect.CollectConfig(robot="fr3")), "runs_per_task": 2, "max_iters": 5,
                "compiled": False}
    unit = cluster.run_unit(1, settings)
    assert isinstance(unit, trajopt.ThrowDataset) and int(unit.attempts[0]) == 2
    assert unit.robot == "fr3"  # the robot travels by name in the settings
