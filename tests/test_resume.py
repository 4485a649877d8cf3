"""Checkpoint and exact resume (MuJoCo, CartPole, MinAtar): a run killed with SIGKILL after learning started,
mid-episode and between two target copies, then resumed, ends bit for bit where the uninterrupted run ends and logs
the same scalars; a truncated checkpoint and a finished run are refused with one line and exit code 2."""

import os
import pickle
import signal
import subprocess
import sys
import time

import pytest
import torch
from conftest import ROOT, default_signals, main_here, only_run_dir, read_scalars

# script, flags, checkpoint cadence, target_every, learning_starts: every checkpoint lands between two target copies
CASES = {
    "sac_doubel.py": (["--env-id", "Hopper-v4", "--batch-size", 32, "--eval-every", 150, "--eval-episodes", 1],
                      130, 10, 100),
    "dqn.py": (["--env-id", "CartPole-v1", "--batch-size", 32, "--buffer-size", 1000, "--eval-every", 150,
                "--eval-episodes", 1, "--exploration-fraction", 0.5], 130, 4, 100),
    # MinAtar keeps a generator shared by two objects and a sticky action that outlives its episode
    "dqn_doubel.py": (["--env-id", "MinAtar/Breakout-v1", "--batch-size", 16, "--buffer-size", 1000, "--eval-every",
                       150, "--eval-episodes", 1, "--exploration-fraction", 0.5], 130, 4, 100),
}
TOTAL = 400


def flags(script):
    extra, every, target_every, starts = CASES[script]
    return [*extra, "--threads", 1, "--total-timesteps", TOTAL, "--learning-starts", starts, "--log-every", 25,
            "--target-every", target_every, "--checkpoint-every", every, "--save-model"]


def command(script, *args):
    return [sys.executable, str(ROOT / script), *map(str, args)]


ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONHASHSEED="0")


def load(path):
    return torch.load(path, weights_only=True)


def scalars_without_sps(run_dir):
    scalars = read_scalars(run_dir)
    del scalars["charts/SPS"]  # wall-clock time
    return scalars


@pytest.mark.parametrize("script", ["sac_doubel.py", "dqn.py", "dqn_doubel.py"])
@pytest.mark.slow
def test_sigkill_then_resume_is_exact(tmp_path, script):
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    straight.mkdir(), killed.mkdir()
    result = subprocess.run(command(script, *flags(script)), cwd=straight, env=ENV, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr

    # the same run, killed with SIGKILL as soon as it has written its first checkpoint (after learning started)
    proc = subprocess.Popen(command(script, *flags(script)), cwd=killed, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, preexec_fn=default_signals)
    deadline = time.time() + 300
    while not list(killed.glob("runs/*/checkpoint.pt")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
    run_dir = only_run_dir(killed)
    ckpt = load(run_dir / "checkpoint.pt")
    _, every, target_every, starts = CASES[script]
    step = ckpt["loop"]["global_step"]
    assert step % every == 0 and starts < step < TOTAL
    assert ckpt["loop"]["episodic_length"] > 0 and len(ckpt["episode"]["actions"]) > 0  # mid-episode
    assert (step - starts + 1) % target_every != 0  # between two target copies
    assert len(ckpt["replay_buffer"]["rewards"]) == min(step, 1000)  # the filled part only

    # resumed with the same flags (as a sweep runner repeats them), in the same folder
    result = subprocess.run(command(script, "--resume", run_dir, *flags(script)), cwd=killed, env=ENV,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert f"resumed at step {step}" in result.stdout
    assert only_run_dir(killed) == run_dir  # no second run folder
    a, b = load(only_run_dir(straight) / "checkpoint.pt"), load(run_dir / "checkpoint.pt")
    assert a["loop"] == b["loop"] and a["loop"]["global_step"] == TOTAL
    nets = [k for k, v in a.items() if isinstance(v, dict) and all(isinstance(t, torch.Tensor) for t in v.values())]
    assert len(nets) >= 2
    for net in nets:
        for key in a[net]:
            assert torch.equal(a[net][key], b[net][key]), f"{net}.{key} differs"
    for key in a["optimizers"]:
        for i, state in a["optimizers"][key]["state"].items():
            for name, value in state.items():
                assert torch.equal(value, b["optimizers"][key]["state"][i][name]), f"{key} {i} {name}"
    # the same curves: the points the killed run logged after its checkpoint are purged, none is duplicated
    assert scalars_without_sps(run_dir) == scalars_without_sps(only_run_dir(straight))

    # resuming the finished run is refused, before any work
    result = subprocess.run(command(script, "--resume", run_dir), cwd=killed, env=ENV, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2 and "finished" in result.stderr and len(result.stderr.splitlines()) == 1, result


def one_line_error(result, script, message):
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    return (result.returncode == 2 and len(lines) == 1 and lines[0].startswith(f"{script}: error:")
            and message in lines[0])


@pytest.mark.slow
def test_bad_resumes_are_refused(tmp_path):
    """A truncated checkpoint, a foreign one, a missing one, a contradicting flag: one line, exit 2, nothing changed."""
    script = "dqn_doubel.py"
    args = ["--env-id", "CartPole-v1", "--threads", 1, "--total-timesteps", 200, "--learning-starts", 100,
            "--batch-size", 16, "--buffer-size", 500, "--eval-every", 0, "--checkpoint-every", 150]
    result = subprocess.run(command(script, *args), cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0
    run_dir = only_run_dir(tmp_path)
    path = run_dir / "checkpoint.pt"
    good = path.read_bytes()
    run = lambda *extra: main_here(script, "--resume", run_dir, *extra, cwd=tmp_path)  # each stops before the run

    result = run("--lam", 0.5)  # the stored run has lam 0.2
    assert one_line_error(result, script, "--lam 0.5 contradicts"), result.stderr
    result = run("--total-timesteps", 300)
    assert one_line_error(result, script, "--total-timesteps 300 contradicts"), result.stderr
    assert one_line_error(run("--lam", 0.2, "--total-timesteps", 200), script, "finished")  # stored flags: accepted

    path.write_bytes(good[: len(good) // 2])  # a kill or a full disk in the middle of a copy
    assert one_line_error(run(), script, "cannot be read")
    path.write_bytes(pickle.dumps({"a": 1}, protocol=4))  # a raw pickle: torch warns of its protocol, then refuses
    assert one_line_error(run(), script, "cannot be read")
    torch.save({"script": "dqn.py", "hello": 1}, path)
    assert one_line_error(run(), script, "not written by dqn_doubel.py")
    path.unlink()
    assert one_line_error(run(), script, "no checkpoint.pt")
    assert "Traceback" not in result.stderr
