"""plan.py --serve and its log writer: a bounded queue whose policy holds under a slow writer, an
unwritable out refused before planning, and a lost log reported, never silent."""

import io
import json
import os
import subprocess
import sys
import time

import pytest

import checkpoint_io
import logwriter
import plan
import planner as pl
from conftest import CHECKPOINT

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def slow_body(jobs, done):
    """A writer that takes 0.4 s per log and writes nothing (it runs in the writer's process)."""
    while True:
        job = jobs.get()
        if job is None:
            return
        time.sleep(0.4)
        done.put((job[0], None))


def failing_body(jobs, done):
    """A writer that fails every log whose path holds "fail", and then leaves a marker file."""
    import pathlib

    while True:
        job = jobs.get()
        if job is None:
            return
        failed = "fail" in job[0]
        done.put((job[0], "OSError: simulated disk failure" if failed else None))
        if failed:
            time.sleep(1.0)  # the report is on its way to the server (a loaded machine may take a while)
            pathlib.Path(job[0] + ".reported").touch()


@pytest.fixture(scope="module")
def loaded():
    model, blob = checkpoint_io.load_checkpoint(CHECKPOINT)
    return pl.Planner(model), blob


@pytest.mark.slow
def test_a_full_queue_makes_the_submit_wait_and_drops_nothing(loaded, tmp_path):
    planner, blob = loaded
    throw = planner.plan(pl.target(1.5, 0.1), seed=0)
    source = logwriter.LogSource.of_checkpoint(CHECKPOINT, blob)
    writer = logwriter.LogWriter(max_pending=2, body=slow_body)
    waits = [writer.submit(str(tmp_path / f"{k}.mcap"), throw, source) for k in range(6)]
    # the writer holds one log and the queue two: from the fourth on, each submit waits for room
    assert max(waits[:2]) < 0.2
    assert all(w > 0.2 for w in waits[4:]), waits
    assert writer.close() == [] and writer.submitted == 6  # every log reached the writer


@pytest.mark.slow
def test_serve_refuses_an_unwritable_out_before_planning_and_reports_a_lost_log(loaded, tmp_path, monkeypatch,
                                                                               capsys):
    planner, blob = loaded
    calls = []
    real = pl.Planner.plan

    def counting(self, *a, **k):
        calls.append(1)
        return real(self, *a, **k)

    monkeypatch.setattr(pl.Planner, "plan", counting)
    lines = [json.dumps({"target": [1.5, 0.1], "out": "/proc/not/here.mcap"}),
             json.dumps({"target": [1.5, 0.1], "out": str(tmp_path / "fail.mcap")}),
             json.dumps({"target": [1.6, 0.1], "out": str(tmp_path / "good.mcap")}),
             json.dumps({"target": [1.7, 0.1], "out": str(tmp_path / "late.mcap")})]
    stdout = io.StringIO()
    stdin = io.StringIO()
    stdin.write(lines[0] + "\n" + lines[1] + "\n")
    stdin.seek(0)

    marker = tmp_path / "fail.mcap.reported"

    def feed():  # the later lines come after the failed write has been reported
        yield from stdin
        deadline = time.monotonic() + 60.0
        while not marker.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        yield lines[2] + "\n"
        yield lines[3] + "\n"

    code = plan.serve(planner, CHECKPOINT, blob, feed(), stdout, writer_body=failing_body)
    answers = [json.loads(x) for x in stdout.getvalue().splitlines()]
    assert [a["ok"] for a in answers] == [False, True, True, True]
    assert "/proc/not/here.mcap" in answers[0]["error"] and "cannot write" in answers[0]["error"]
    assert len(calls) == 3  # the refused request was not planned
    assert answers[2]["log_failures"] == [{"log": str(tmp_path / "fail.mcap"),
                                           "error": "OSError: simulated disk failure"}]
    assert "log_failures" not in answers[3]
    assert code == 5  # a log was lost: the process says so at exit
    assert "could not write " + str(tmp_path / "fail.mcap") in capsys.readouterr().err


def test_the_command_line_refuses_an_unwritable_out_before_planning(capsys):
    assert plan.main(["--target", "1.5", "0.1", "--out", "/proc/not/here.mcap"]) == 2
    assert "/proc/not/here.mcap" in capsys.readouterr().err


def test_the_log_writer_module_imports_neither_torch_nor_the_planner():
    # plan.py --serve starts its writer before its own imports; that only helps if this stays light
    code = ("import sys, logwriter; "
            "print(sorted(m for m in ('torch', 'planner', 'planlog') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_a_writer_given_nothing_is_discarded_and_one_given_a_log_is_not(loaded, tmp_path):
    writer = logwriter.LogWriter()  # discarded while it still warms up
    assert writer.running()
    writer.discard()
    assert not writer.running()
    planner, blob = loaded
    writer = logwriter.LogWriter(max_pending=2, body=slow_body)
    writer.submit(str(tmp_path / "a.mcap"), planner.plan(pl.target(1.4, 0.1)),
                  logwriter.LogSource.of_checkpoint(CHECKPOINT, blob))
    with pytest.raises(RuntimeError, match="close"):
        writer.discard()
    assert writer.close() == []


@pytest.mark.slow
def test_serve_as_a_script_answers_through_the_writer_it_started_first(tmp_path):
    lines = [json.dumps({"target": [1.4, 0.1], "out": str(tmp_path / "one.mcap")}), "{bad", ""]
    run = subprocess.run([sys.executable, "plan.py", "--serve"], cwd=ROOT, input="\n".join(lines),
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    answers = [json.loads(a) for a in run.stdout.splitlines()]
    assert [a["ok"] for a in answers] == [True, False]
    assert (tmp_path / "one.mcap").stat().st_size > 100_000  # written by the early writer, then closed
    # bad input before serving: the writer started with the process is stopped, the exit is 2
    bad = subprocess.run([sys.executable, "plan.py", "--serve", "--temperature", "5"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--temperature" in bad.stderr, bad.stderr
