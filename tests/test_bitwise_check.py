"""benchmarks/bitwise_check.py: two runs of one version are identical (a new, unused flag included), a changed
constant is caught with the place it shows first, and bad input is one line and exit 2."""

import os
import subprocess
import sys

import pytest
from conftest import ROOT

CHECK = ROOT / "benchmarks" / "bitwise_check.py"


def check(*args, cwd):
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.run([sys.executable, str(CHECK), *map(str, args)], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


def head_dqn(tmp_path, old, new):
    """HEAD's dqn.py with `old` replaced by `new` (exactly once), as a file for --current."""
    text = subprocess.run(["git", "show", "HEAD:dqn.py"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert text.count(old) == 1
    path = tmp_path / "dqn_new.py"
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.slow
def test_the_same_computation_with_a_new_flag_is_identical(tmp_path):
    """Against HEAD, HEAD's own dqn.py with one more (unused) flag: exit 0, the flag listed, not a difference."""
    current = head_dqn(tmp_path, "    gamma: float = 0.99\n",
                       '    gamma: float = 0.99\n    new_flag: int = 7\n    """unused"""\n')
    p = check("--base", "HEAD", "--scripts", "dqn.py", "--current", current, cwd=tmp_path)
    assert p.returncode == 0, (p.stdout, p.stderr)
    line = p.stdout.splitlines()[0]
    assert line.startswith("dqn.py: identical (") and "args only in new: new_flag" in line, p.stdout
    assert " 0 tensors" not in line and " 0 scalars" not in line
    assert "all identical" in p.stdout
    assert list(tmp_path.iterdir()) == [current]  # no runs/ or report left behind


@pytest.mark.slow
def test_a_changed_constant_is_caught_where_it_first_shows(tmp_path):
    """Adam's eps 1e-8 -> 1e-7 in dqn.py: exit 1, DIFFERENT at the first logged step of learning (500)."""
    current = head_dqn(tmp_path, "lr=args.learning_rate, fused=fused)", "lr=args.learning_rate, eps=1e-7, fused=fused)")
    out_md = tmp_path / "report.md"
    p = check("--base", "HEAD", "--scripts", "dqn.py", "--current", current, "--out-md", out_md, cwd=tmp_path)
    assert p.returncode == 1, (p.stdout, p.stderr)
    line = p.stdout.splitlines()[0]
    assert line.startswith("dqn.py: DIFFERENT: scalar losses/") and "at step 500:" in line, p.stdout
    assert "NOT identical" in p.stdout and "DIFFERENT" in out_md.read_text()


@pytest.mark.parametrize("args, expected", [
    (["--base", "no-such-rev-xyz"], "--base no-such-rev-xyz: not a git revision"),
    (["--base", "HEAD", "--scripts", "ppo.py"], "unknown script ppo.py"),
    (["--base", "HEAD", "--scripts", "sac.py", "dqn.py", "--current", "x.py"], "--current needs --scripts"),
    (["--base", "HEAD", "--scripts", "dqn.py", "--current", "missing.py"], "cannot read missing.py"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, expected):
    p = check(*args, cwd=tmp_path)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, (p.returncode, p.stderr)
    assert lines[0].startswith("bitwise_check.py: error:") and expected in lines[0], p.stderr
    assert p.stdout == ""
