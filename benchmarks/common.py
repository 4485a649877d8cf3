"""What every benchmark shares: reading a run's TensorBoard scalars, provenance (commit, machine), one-line errors.

Benchmarks are not tutorials, so they share this module: `from common import read_scalars, provenance, fail` (run
them as `python benchmarks/<name>.py`); its `fail` and `parse_flags` are the training scripts' (runkit.py).
"""

import contextlib
import functools
import io
import logging
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))  # runkit.py: the training scripts' run machinery, whose one-line errors these share


def shown_dir(path):
    """A folder as a report names it: "the repository root" for ours, not this machine's absolute path."""
    return "the repository root" if Path(path).resolve() == ROOT else f"`{path}`"


def shown_path(path, outside="name"):
    """A file or folder as a record names it: from the repository root when it is inside it; else its name (a
    scratch copy's folder is this machine's, not the result's), or with outside="path" the path as given (a folder
    the user chose)."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return Path(path).name if outside == "name" else str(path)


def fail(message, code=2):
    """runkit's one-line error path: one line on stderr, then exit (2 = bad input, before any work)."""
    import runkit  # imported when needed: it imports torch, which a benchmark's start-up (sweep.py) need not wait for

    runkit.fail(message, code)


def gym_registry(env_ids):
    """Gymnasium's registry, with MinAtar's games in it when env_ids name one (their package registers them; importing
    it costs seconds, so other environments skip it)."""
    import gymnasium as gym

    if any(e.startswith("MinAtar/") for e in env_ids):
        register_minatar()
    return gym.registry


@functools.cache
def register_minatar():
    """Register MinAtar/<Game>-v0 and -v1 once per process; without the package their ids stay unknown."""
    import gymnasium as gym

    logging.disable(logging.WARNING)  # minatar warns on import when seaborn, needed only to render, is missing
    try:
        import minatar.gym
    except ImportError:
        return
    finally:
        logging.disable(logging.NOTSET)
    if "MinAtar/Breakout-v1" not in gym.registry:
        minatar.gym.register_envs()


def parse_flags(cls):
    """runkit.parse_flags: tyro.cli, with a flag it cannot parse as one line and exit 2. tyro parses here first, so
    that runkit (which imports torch, seconds of a report's start-up) is imported only to report a bad flag."""
    import tyro

    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            flags = tyro.cli(cls)
    except SystemExit as e:
        if not e.code or any(a in ("-h", "--help") for a in sys.argv[1:]):
            raise
        import runkit

        return runkit.parse_flags(cls)  # parses again, and stops with its one line
    sys.stderr.write(captured.getvalue())  # tyro's warnings, if any
    return flags


def read_scalars(run_dir):
    """{tag: [(step, value), ...]} of every scalar under run_dir, sorted by step.

    TensorBoard's own reader: it honours `purge_step` (a resumed run discards the points logged after its
    checkpoint), so a resumed run reads as one clean curve.
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: sorted((e.step, e.value) for e in acc.Scalars(tag)) for tag in acc.Tags()["scalars"]}


def machine():
    """'2 CPU cores (`nproc`), <cpu model>, Linux <release>'."""
    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{os.cpu_count()} CPU cores (`nproc`), {cpu}, {platform.system()} {platform.release()}"


def git_commit():
    """The short HEAD commit, with '+dirty' when tracked files have uncommitted changes; '?' outside git."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True)
        return (head.stdout.strip() or "?") + ("+dirty" if dirty.stdout.strip() else "")
    except OSError:
        return "?"


def provenance():
    """A dict naming where and when a figure was made: commit, machine, Python/torch versions, UTC date."""
    import torch

    return {"commit": git_commit(), "machine": machine(), "python": platform.python_version(),
            "torch": torch.__version__, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def run_checked(cmd, cwd, threads, label=None):
    """Run a child (threads 0: OpenMP's own default); if it fails, show its last stderr lines and exit 1."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    if threads > 0:
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-5:]
        print("\n".join(tail), file=sys.stderr)
        fail(f"{label or Path(cmd[1]).name} failed with exit code "
             f"{proc.returncode} (its last stderr lines above)", code=1)
    return proc


# Runs one of our scripts unchanged as __main__, printing the wall clock and this process's CPU time whenever the
# script logs losses/qf_loss: the CPU time is what a step costs, whatever share of the cores other jobs take.
CLOCKED = """
import runpy, sys, time
from torch.utils.tensorboard import SummaryWriter
add_scalar = SummaryWriter.add_scalar
def clocked(self, tag, value, step=None, *args, **kwargs):
    if tag == "losses/qf_loss":
        print(f"CLOCK {step} {time.perf_counter()} {time.process_time()}", flush=True)
    return add_scalar(self, tag, value, step, *args, **kwargs)
SummaryWriter.add_scalar = clocked
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""
