"""The README's Python blocks run as written: the API example, the real-arm reader and the --serve client."""

import os
import re
import subprocess
import sys

import pytest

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


def run_as_user(code: str, cwd) -> subprocess.CompletedProcess:
    """Run ``code`` with ``python -c`` in ``cwd``, which sees the checkout's checkpoints and plan.py
    where the README's relative paths expect them."""
    for name in ("checkpoints", "plan.py"):
        if not os.path.exists(os.path.join(cwd, name)):
            os.symlink(os.path.join(ROOT, name), os.path.join(cwd, name))
    env = {**os.environ, "PYTHONPATH": ROOT}
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


def test_the_readme_api_example_plans_retargets_and_logs_and_the_arm_reader_reads_it(tmp_path):
    api = run_as_user(readme_block("## The Python API"), tmp_path)
    assert api.returncode == 0, api.stderr
    ok, *_ = api.stdout.split()
    assert ok in ("True", "False")
    assert (tmp_path / "plans" / "mine.mcap").exists()
    arm = run_as_user(readme_block("## Run a log on a real arm"), tmp_path)
    assert arm.returncode == 0, arm.stderr


@pytest.mark.slow
def test_the_readme_serve_client_gets_two_good_answers(tmp_path):
    res = run_as_user(readme_block("## The Python API", 1), tmp_path)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 2 and all(line.startswith("{'ok': True") for line in lines), res.stdout
    assert (tmp_path / "plans" / "a.mcap").exists()
