"""The README's Python blocks run as written: the API example, the real-arm reader and the --serve client."""

import os
import re
import subprocess
import sys

import pytest

import planner
from conftest import ROOT


def readme_block(heading: str, k: int = 0) -> str:
    """The k-th ```python block of the README section that starts with ``heading``."""
    with open(os.path.join(ROOT, "README.md")) as f:
        text = f.read()
    start = text.index(f"\n{heading}\n")
    end = text.find("\n## ", start + 1)
    blocks = re.findall(r"```python\n(.*?)```", text[start:end if end > 0 else None], re.S)
    assert len(blocks) > k, f"no python block {k} under {heading!r}"
    return blocks[k]


def run_as_user(code: str, cwd, path: str | None = None) -> subprocess.CompletedProcess:
    """Run ``code`` with this interpreter's ``-c`` in ``cwd``, which sees the checkout's checkpoints
    and plan.py where the README's relative paths expect them. ``path``: the PATH it runs with (default
    this process's), e.g. one without any ``python``, as for a user who never activated the venv."""
    for name in ("checkpoints", "plan.py"):
        if not os.path.exists(os.path.join(cwd, name)):
            os.symlink(os.path.join(ROOT, name), os.path.join(cwd, name))
    env = {**os.environ, "PYTHONPATH": ROOT, **({} if path is None else {"PATH": path})}
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


def test_the_readme_api_example_plans_retargets_and_logs_and_the_arm_reader_reads_it(tmp_path):
    import planlog

    api = run_as_user(readme_block("## The Python API"), tmp_path)
    assert api.returncode == 0, api.stderr
    first, second = api.stdout.splitlines()[:2]
    ok, reason = first.split(" ", 1)[0], first.split(" ", 1)[1].strip() if " " in first else ""
    # The re-target switches; the one other outcome allowed is a machine too busy for its 85 ms
    # budget (then it keeps the plan and says so). No feasible transition, or an error, fails.
    assert ok == "True" or (ok == "False" and reason.startswith("out of time")), first
    switched = ok == "True"
    log = planlog.read_log(str(tmp_path / "plans" / "mine.mcap"))
    # the log is the printed outcome: the first plan, then (when it switched) the transition and the
    # new plan from the switch at 0.8 s, aimed at the new target
    want = planner.target(1.8, 0.2, theta=-0.2) if switched else planner.target(1.6, 0.1, theta=0.3)
    assert len(log.plans) == (3 if switched else 1)
    assert log.plans[-1].target == pytest.approx(want.tolist(), abs=1e-6)
    assert [pm.stamp for pm in log.plans][1:2] == ([pytest.approx(0.8)] if switched else [])
    error, *_, joints = second.replace("(", " ").replace(")", " ").replace(",", " ").split()
    assert float(error) < 0.04 and joints == "7"  # [m] predicted error; q: (L, 7)
    arm = run_as_user(readme_block("## Run a log on a real arm"), tmp_path)
    assert arm.returncode == 0, arm.stderr


@pytest.mark.slow
def test_the_readme_serve_client_gets_two_good_answers(tmp_path):
    client = readme_block("## The Python API", 1)
    # the server runs on the client's own interpreter, not whatever "python" is first on PATH: here
    # there is none on PATH at all
    assert "sys.executable" in client and '"python"' not in client
    empty = tmp_path / "no-python-here"
    empty.mkdir()
    res = run_as_user(client, tmp_path, path=str(empty))
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 2 and all(line.startswith("{'ok': True") for line in lines), res.stdout
    assert (tmp_path / "plans" / "a.mcap").exists()
