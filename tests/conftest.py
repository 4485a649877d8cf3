"""Shared test helpers: run a script as a user would, and read back what it logged."""

import contextlib
import io
import os
import runpy
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent

# One thread per test process: the suite must not fight itself on a 2-core machine.
torch.set_num_threads(1)


def default_signals():
    """Popen's preexec_fn: undo an inherited SIG_IGN for SIGINT (a shell's background jobs ignore it), so that a
    test's Ctrl-C reaches the script as it would from a terminal."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2)  # what a run's stop handler takes over


def main_here(script, *args, cwd):
    """`python <script> <args>` from `cwd`, but in this process (runpy, as __main__): the exit code and stderr
    without a new interpreter importing torch (about 5 s of CPU a run). For refusals, and for runs that a test
    compares with each other (equivalences): what happens on start-up, on a signal or at exit is tested in real
    processes."""
    argv, out, err = [script, *map(str, args)], io.StringIO(), io.StringIO()
    runkit = sys.modules.get("runkit")
    saved = sys.argv, os.getcwd(), [signal.getsignal(s) for s in SIGNALS], runkit and runkit.PROG
    sys.argv = argv
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                runpy.run_path(str(ROOT / script), run_name="__main__")
                code = 0
            except SystemExit as e:
                code = e.code
    finally:
        sys.argv = saved[0]
        os.chdir(saved[1])
        for s, handler in zip(SIGNALS, saved[2]):  # a refusal in Run() leaves its start-up handler, a run its own
            signal.signal(s, handler)
        if runkit is not None:
            runkit.PROG = saved[3]
    return subprocess.CompletedProcess(argv, 0 if code is None else code, out.getvalue(), err.getvalue())


def _run(script, *args, cwd, timeout=600):
    """Run `python <script> <args>` from `cwd`, as a user would from a shell."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONHASHSEED="0")
    return subprocess.run(
        [sys.executable, str(ROOT / script), *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture
def run_script(tmp_path):
    """`run_script("sac.py", "--total-timesteps", 100)` runs in tmp_path (or `cwd=`); returns CompletedProcess."""
    return lambda script, *args, cwd=None, timeout=600: _run(script, *args, cwd=cwd or tmp_path, timeout=timeout)


def read_scalars(run_dir):
    """{tag: [(step, value), ...]} of every scalar in the TensorBoard events under run_dir."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def read_video(path):
    """Every frame of an MP4, decoded by ffmpeg (imageio-ffmpeg, which moviepy installs), as uint8 HxWx3 arrays."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    width, height = meta["size"]
    return [np.frombuffer(raw, np.uint8).reshape(height, width, 3) for raw in reader]


def only_run_dir(cwd):
    """The single run folder a script wrote under cwd/runs/."""
    runs = sorted((Path(cwd) / "runs").iterdir())
    assert len(runs) == 1, runs
    return runs[0]


def saved_model(cwd):
    """The model.pt (--save-model) of the single run under cwd/runs/."""
    return torch.load(only_run_dir(cwd) / "model.pt", weights_only=True)


def assert_same_parameters(a, b):
    """Two SAC-family model.pt files hold the same actor and critics, bit for bit."""
    for net in ("actor", "qf1", "qf2"):
        for key in a[net]:
            assert torch.equal(a[net][key], b[net][key]), f"{net}.{key} differs"


def exits_2_with_one_line(capsys, call, script, message):
    """call() is bad input: exit code 2 and one line `<script>: error: ...` on stderr that contains message."""
    with pytest.raises(SystemExit) as stopped:
        call()
    err = capsys.readouterr().err
    assert stopped.value.code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{script}: error: ") and message in lines[0], err
