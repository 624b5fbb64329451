"""simenv.py: the simulator's own env is checked, built and refused as documented, and a real franka-sim
server started from it serves its port inside the ``with`` block and leaves nothing behind after it.

The real-server tests run from the env that ``python simenv.py build`` makes; without it they fail
with the install message. They use port 1437 and no gripper: 1337 and 1338 belong to the one server
per host that libfranka clients talk to (the ``franka_sim`` fixture in conftest.py).
"""

from __future__ import annotations

import os
import re
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

import simenv

TEST_PORT = 1437  # not libfranka's 1337, so a server there is left alone


def built_env() -> None:
    """Fail (not skip) with the install message when the simulator's env is missing."""
    problem = simenv.check()
    if problem is not None:
        pytest.fail(problem)


def connects(port: int) -> bool:
    try:
        with socket.create_connection((simenv.HOST, port), timeout=2.0):
            return True
    except OSError:
        return False


def accepted_by_server(sim: simenv.Server, wait: float = 5.0) -> bool:
    """Connect and hold the connection until franka-sim itself logs it (not only the kernel's backlog)."""
    with socket.create_connection((sim.host, sim.port), timeout=2.0):
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            if "New connection from 127.0.0.1" in sim.log_tail(200):
                return True
            time.sleep(0.05)
    return False


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@pytest.fixture
def listener():
    """A socket listening on a free port; yields the port."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        yield s.getsockname()[1]
    finally:
        s.close()


def fake_env(root: Path, server_script: str) -> Path:
    """An env dir that passes check() and whose run-franka-sim-server is ``server_script`` (sh)."""
    lay = simenv.layout(root)
    lay.python.parent.mkdir(parents=True)
    lay.python.symlink_to(os.path.realpath(sys.executable))
    lay.server.write_text("#!/bin/sh\n" + server_script)
    lay.server.chmod(lay.server.stat().st_mode | stat.S_IXUSR)
    (lay.mjcf_dir / "assets").mkdir(parents=True)
    lay.mjcf.write_text("<mujoco/>\n")
    lay.marker.write_text(simenv.requirements_hash(simenv.requirements()) + "\n")
    assert simenv.check(root) is None
    return root


# --------------------------------------------------------------------------------------
# The requirements and check()
# --------------------------------------------------------------------------------------
def test_every_simulator_requirement_is_pinned_and_numpy_matches_ours():
    reqs = simenv.requirements()
    assert reqs, "requirements-sim.txt lists nothing"
    for line in reqs:
        assert re.fullmatch(r"[A-Za-z0-9_.-]+==[0-9][0-9A-Za-z.]*", line), f"not an exact pin: {line!r}"
    pins = dict(line.split("==") for line in reqs)
    assert pins["franka-sim"] == "1.1.7" and pins["franky-sim"] == "1.0.4"
    assert pins["mujoco"].startswith("3.2."), "franka-sim fails on mujoco 4.x and declares <3.3"
    main_pins = dict(line.split("#")[0].strip().split("==") for line in
                     (simenv.REPO / "requirements.txt").read_text().splitlines()
                     if "==" in line.split("#")[0])
    assert pins["numpy"] == main_pins["numpy"], "the simulator is meant to run on the project's numpy"
    assert "robot_descriptions" not in pins, "it downloads the FR3 model; $FR3_MJCF replaces it"


def test_requirements_hash_ignores_order_but_not_versions():
    reqs = ["a==1", "b==2"]
    assert simenv.requirements_hash(reqs) == simenv.requirements_hash(reqs[::-1])
    assert simenv.requirements_hash(reqs) != simenv.requirements_hash(["a==1", "b==3"])


def test_check_names_the_build_command_when_the_dir_is_empty(tmp_path):
    problem = simenv.check(tmp_path / "env")
    assert problem is not None and "python simenv.py build" in problem
    assert f"--dir {tmp_path / 'env'}" in problem, "a non-default dir must be named in the command"


def test_check_calls_a_venv_without_its_marker_half_built(tmp_path):
    (tmp_path / "pyvenv.cfg").write_text("home = /usr/bin\n")
    problem = simenv.check(tmp_path)
    assert problem is not None and "half built" in problem and "python simenv.py build" in problem


def test_check_calls_an_env_built_from_other_requirements_stale(tmp_path):
    fake_env(tmp_path, "exit 0\n")
    (tmp_path / simenv.MARKER).write_text("0" * 64 + "\n")
    problem = simenv.check(tmp_path)
    assert problem is not None and "other requirements" in problem and "python simenv.py build" in problem


def test_env_var_moves_the_default_dir(tmp_path, monkeypatch):
    monkeypatch.setenv(simenv.ENV_VAR, str(tmp_path / "elsewhere"))
    assert simenv.resolve_dir() == tmp_path / "elsewhere"
    assert str(tmp_path / "elsewhere") in simenv.check()


def test_build_refuses_to_delete_a_dir_that_is_not_a_venv(tmp_path):
    (tmp_path / "thesis.tex").write_text("keep me")
    with pytest.raises(simenv.SimEnvError, match="not a venv"):
        simenv.build(tmp_path, log=lambda line: None)
    assert (tmp_path / "thesis.tex").read_text() == "keep me"


def test_build_leaves_a_finished_env_alone(tmp_path):
    fake_env(tmp_path, "exit 0\n")
    before = sorted(p.name for p in tmp_path.iterdir())
    lines = []
    assert simenv.build(tmp_path, log=lines.append) == str(tmp_path)
    assert "already built" in lines[-1]
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_the_command_line_check_exits_2_with_the_install_message(tmp_path, capsys):
    assert simenv.main(["check", "--dir", str(tmp_path)]) == 2
    assert "python simenv.py build" in capsys.readouterr().err
    assert simenv.main(["serve", "--dir", str(tmp_path), "--port", str(TEST_PORT), "--no-gripper"]) == 2


# --------------------------------------------------------------------------------------
# Refusals and failures of Server, without franka-sim
# --------------------------------------------------------------------------------------
def test_server_refuses_a_missing_env_with_the_install_message(tmp_path):
    with pytest.raises(RuntimeError, match="python simenv.py build"):
        with simenv.server(env_dir=tmp_path, port=TEST_PORT, gripper=False):
            pass


def test_server_refuses_a_busy_port_and_names_it(tmp_path, listener):
    sim = simenv.server(env_dir=fake_env(tmp_path, "sleep 100\n"), port=listener, gripper=False,
                        log_path=tmp_path / "server.log")
    with pytest.raises(RuntimeError, match=f"port {listener} is already in use") as info:
        sim.start()
    assert "ss -ltnp" in str(info.value)
    assert sim.process is None, "nothing may be started on a busy port"


def test_server_refuses_a_busy_gripper_port_and_names_it(tmp_path, listener, monkeypatch):
    monkeypatch.setattr(simenv, "GRIPPER_PORT", listener)
    sim = simenv.server(env_dir=fake_env(tmp_path, "sleep 100\n"), port=TEST_PORT, gripper=True,
                        log_path=tmp_path / "server.log")
    with pytest.raises(RuntimeError, match=f"port {listener} is already in use"):
        sim.start()
    assert sim.process is None


def test_an_early_exit_is_reported_with_the_end_of_the_log(tmp_path):
    sim = simenv.server(env_dir=fake_env(tmp_path, "echo 'no FR3 model here' >&2\nexit 3\n"),
                        port=TEST_PORT, gripper=False, timeout=20.0, log_path=tmp_path / "server.log")
    with pytest.raises(RuntimeError, match="exited with code 3") as info:
        sim.start()
    assert "no FR3 model here" in str(info.value) and sim.log_path in str(info.value)


def test_a_timeout_kills_the_whole_process_group(tmp_path):
    # The fake server starts a child of its own: the stop must reach it too.
    sim = simenv.server(env_dir=fake_env(tmp_path, "echo starting\nsleep 300 &\nsleep 300\n"),
                        port=TEST_PORT, gripper=False, timeout=1.0, log_path=tmp_path / "server.log")
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="not ready after 1 s") as info:
        sim.start()
    assert "starting" in str(info.value)
    assert time.monotonic() - t0 < 1.0 + simenv.STOP_GRACE, "SIGTERM should have ended it at once"
    assert sim.process.poll() is not None and not group_alive(sim.process.pid)


def test_the_command_line_passes_each_switch_both_ways():
    on = simenv.Server(enforce_motion_limits=True, enforce_comm_constraints=True, gripper=True).command()
    off = simenv.Server(enforce_motion_limits=False, enforce_comm_constraints=False, gripper=False,
                        port=TEST_PORT).command()
    assert on[1:] == ["--physics", "mujoco", "--port", "1337", "--enforce-motion-limits",
                      "--enforce-comm-constraints"]
    assert off[1:] == ["--physics", "mujoco", "--port", str(TEST_PORT), "--no-enforce-motion-limits",
                       "--no-enforce-comm-constraints", "--no-gripper"]
    assert Path(on[0]).name == "run-franka-sim-server"


def test_the_per_command_feedforward_runs_the_simulators_python_on_the_hidden_verb():
    cmd = simenv.Server(gripper=False, port=TEST_PORT, feedforward_per_command=True).command()
    layout = simenv.layout()
    assert cmd[:3] == [str(layout.python), str(simenv.REPO / "simenv.py"), simenv.PATCHED_VERB]
    assert cmd[3:] == simenv.Server(gripper=False, port=TEST_PORT).command()[1:]


# --------------------------------------------------------------------------------------
# A real franka-sim server from the built env
# --------------------------------------------------------------------------------------
def test_a_server_with_the_per_command_feedforward_says_so_and_serves():
    built_env()
    assert not simenv.port_in_use(TEST_PORT), f"something else listens on {TEST_PORT}; stop it first"
    with simenv.server(port=TEST_PORT, gripper=False, timeout=90.0, feedforward_per_command=True) as sim:
        log = sim.log_tail(200)
        assert "position feedforward differenced per command" in log and simenv.READY_LINE in log
        assert accepted_by_server(sim), f"franka-sim did not accept a TCP connection; log:\n{sim.log_tail()}"
        assert sim.running, f"the patched franka-sim died after a bare connection; log:\n{sim.log_tail()}"


def test_built_env_serves_a_port_inside_the_block_and_leaves_nothing_after():
    built_env()
    assert not simenv.port_in_use(TEST_PORT), f"something else listens on {TEST_PORT}; stop it first"
    with simenv.server(enforce_motion_limits=True, port=TEST_PORT, gripper=False, timeout=90.0) as sim:
        pid = sim.process.pid
        assert (sim.host, sim.port) == ("127.0.0.1", TEST_PORT)
        assert simenv.READY_LINE in sim.log_tail(50)
        assert simenv.port_in_use(TEST_PORT)
        assert accepted_by_server(sim), f"franka-sim did not accept a TCP connection; log:\n{sim.log_tail()}"
        assert sim.running, f"franka-sim died after a bare connection; log:\n{sim.log_tail()}"
    assert sim.process.poll() is not None and not group_alive(pid)
    assert not connects(TEST_PORT) and not simenv.port_in_use(TEST_PORT)
    assert Path(sim.log_path).is_file(), "the log stays for a post-mortem"


def _fifo_permitted() -> bool:
    """Whether this process may put a thread under SCHED_FIFO (tried on a short-lived child)."""
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(5)"])
    try:
        os.sched_setscheduler(child.pid, os.SCHED_FIFO, os.sched_param(1))
        return True
    except PermissionError:
        return False
    finally:
        child.kill()
        child.wait()


def test_every_server_thread_runs_under_sched_fifo_where_the_os_allows_it():
    built_env()
    assert not simenv.port_in_use(TEST_PORT), f"something else listens on {TEST_PORT}; stop it first"
    permitted = _fifo_permitted()
    with simenv.server(port=TEST_PORT, gripper=False, timeout=90.0) as sim:
        tids = [int(t) for t in os.listdir(f"/proc/{sim.process.pid}/task")]
        # what the OS reports for each thread, not what the server object says
        policies = {os.sched_getscheduler(t) for t in tids}
        priorities = {os.sched_getparam(t).sched_priority for t in tids}
        if permitted:
            assert sim.scheduling == f"SCHED_FIFO {simenv.REALTIME_PRIORITY}"
            assert policies == {os.SCHED_FIFO}, policies
            assert priorities == {simenv.REALTIME_PRIORITY}, priorities
        else:
            assert sim.scheduling.startswith("normal: SCHED_FIFO not permitted")
            assert os.SCHED_FIFO not in policies
    with simenv.server(port=TEST_PORT, gripper=False, timeout=90.0, realtime=False) as sim:
        tids = [int(t) for t in os.listdir(f"/proc/{sim.process.pid}/task")]
        assert {os.sched_getscheduler(t) for t in tids} == {os.SCHED_OTHER}
        assert sim.scheduling == "normal: realtime=False"


def test_every_server_thread_is_bound_to_the_last_cpu_and_its_clients_to_the_others():
    built_env()
    assert not simenv.port_in_use(TEST_PORT), f"something else listens on {TEST_PORT}; stop it first"
    mine = sorted(os.sched_getaffinity(0))
    if len(mine) < 2:
        assert simenv.server_cpu() is None and simenv.client_cpus() is None
        return
    cpu = mine[-1]
    assert simenv.server_cpu() == cpu and simenv.client_cpus() == set(mine[:-1])
    with simenv.server(port=TEST_PORT, gripper=False, timeout=90.0) as sim:
        tids = [int(t) for t in os.listdir(f"/proc/{sim.process.pid}/task")]
        assert len(tids) > 1  # its physics, UDP and TCP threads, not only the main one
        # what the OS reports for each thread, not what the server object says
        assert all(os.sched_getaffinity(t) == {cpu} for t in tids)
        assert sim.cpus == f"CPU {cpu}"
        # a client started with leave_server_cpu runs everywhere but there
        out = subprocess.run([sys.executable, "-c", "import os; print(sorted(os.sched_getaffinity(0)))"],
                             capture_output=True, text=True, preexec_fn=simenv.leave_server_cpu, check=True)
        assert out.stdout.strip() == str(mine[:-1])
    with simenv.server(port=TEST_PORT, gripper=False, timeout=90.0, pin=False) as sim:
        tids = [int(t) for t in os.listdir(f"/proc/{sim.process.pid}/task")]
        assert all(os.sched_getaffinity(t) == set(mine) for t in tids)
        assert sim.cpus == "any CPU: pin=False"


def test_an_exception_inside_the_block_stops_the_server(tmp_path):
    built_env()
    log = tmp_path / "server.log"
    with pytest.raises(KeyboardInterrupt):
        with simenv.server(port=TEST_PORT, gripper=False, timeout=90.0, log_path=log) as sim:
            pid = sim.process.pid
            raise KeyboardInterrupt
    assert sim.process.poll() is not None and not group_alive(pid)
    assert not simenv.port_in_use(TEST_PORT)
