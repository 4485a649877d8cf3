"""The fenced machinery block, through its cheapest script (dqn.py on CartPole; the block is the same in all six
training scripts): one writer per run folder, integers bounded, the progress line, the device in HPARAMS, and an
output that cannot be written mid-run ending with one line and its exit code, the last good checkpoint kept."""

import os
import re
import signal
import subprocess
import sys

import pytest
import torch
from conftest import ROOT, default_signals, only_run_dir
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData

import dqn

sys.path.insert(0, str(ROOT / "benchmarks"))
import sweep_runner  # noqa: E402

ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONHASHSEED="0")
FLAGS = ["--env-id", "CartPole-v1", "--threads", 1, "--learning-starts", 100, "--batch-size", 16, "--buffer-size",
         1000, "--eval-every", 0, "--log-every", 100]


def run(cwd, *args, timeout=120):
    return subprocess.run([sys.executable, str(ROOT / "dqn.py"), *map(str, args)], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def stopped_run(tmp_path):
    """A run stopped by SIGTERM after its first steps: it wrote its checkpoint and can be resumed."""
    proc = subprocess.Popen([sys.executable, str(ROOT / "dqn.py"), *map(str, FLAGS), "--total-timesteps", str(10**6)],
                            cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_signals)
    for line in proc.stdout:  # "run: ..." comes once the stop handler is in place; step=500 once it has learned
        if line.startswith("step=500 "):
            break
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    return only_run_dir(tmp_path)


@pytest.mark.slow
def test_a_second_writer_of_a_run_folder_is_refused_and_the_runner_skips_it(stopped_run, tmp_path, capsys):
    lock = dqn.lock_run_dir(str(stopped_run))  # this process now writes the run
    try:
        result = run(tmp_path, "--resume", stopped_run.relative_to(tmp_path))
        assert result.returncode == 2 and len(result.stderr.splitlines()) == 1, result.stderr
        assert f"is in use by process {os.getpid()}" in result.stderr, result.stderr
        # the sweep runner sees the same lock and leaves the job alone
        assert sweep_runner.run_in_use(tmp_path) == str(os.getpid())
    finally:
        lock.close()  # closing the file drops the lock, as the OS does when a process dies
    assert sweep_runner.run_in_use(tmp_path) is None
    proc = subprocess.Popen([sys.executable, str(ROOT / "dqn.py"), "--resume", str(stopped_run)], cwd=tmp_path,
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_signals)
    first = next(line for line in proc.stdout if line.startswith("run: "))
    proc.send_signal(signal.SIGTERM)
    assert "resumed at step" in first and proc.wait(timeout=60) == 128 + signal.SIGTERM  # no stale lock: it ran


@pytest.mark.slow
def test_an_output_that_fails_mid_run_is_one_line_and_keeps_the_last_checkpoint(stopped_run, tmp_path):
    before = (stopped_run / "checkpoint.pt").read_bytes()
    step = torch.load(stopped_run / "checkpoint.pt", weights_only=True)["loop"]["global_step"]
    (stopped_run / "checkpoint.pt.tmp").mkdir()  # the next checkpoint cannot be written
    proc = subprocess.Popen([sys.executable, str(ROOT / "dqn.py"), "--resume", str(stopped_run)], cwd=tmp_path,
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_signals)
    next(line for line in proc.stdout if line.startswith("run: "))
    proc.send_signal(signal.SIGTERM)  # saves at once
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 4, err
    assert len(err.strip().splitlines()) == 2 and err.startswith("stopping after this step"), err  # the ack, then
    assert err.strip().splitlines()[1].startswith("dqn.py: error: cannot write ") and "kept" in err, err
    assert (stopped_run / "checkpoint.pt").read_bytes() == before  # the last good checkpoint, untouched
    assert torch.load(stopped_run / "checkpoint.pt", weights_only=True)["loop"]["global_step"] == step


@pytest.mark.parametrize("flags,message", [
    ({"threads": 100_000_000_000}, "--threads in [0, 1024]"),
    ({"buffer_size": 2**62}, "--buffer-size is too large"),
    ({"total_timesteps": 2**63}, "--total-timesteps is too large"),
])  # fmt: skip
def test_integers_beyond_what_the_code_can_take_are_bad_input(capsys, flags, message):
    with pytest.raises(SystemExit) as stopped:
        dqn.check_args(dqn.Args(**flags))
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and len(err.splitlines()) == 1 and message in err, err


def test_the_progress_line_says_how_far_and_hparams_name_the_device(tmp_path):
    flags = FLAGS[:-2] + ["--log-every", 20]  # a progress line every 100 steps
    result = run(tmp_path, *flags, "--total-timesteps", 200, "--no-cuda")
    assert result.returncode == 0, result.stderr
    assert re.search(r"^step=100 \(50%\) return=\S+ SPS=\d+ left=\d+h\d\dm$", result.stdout, re.M), result.stdout
    assert re.search(r"^step=200 \(100%\) .* left=0h00m$", result.stdout, re.M), result.stdout
    acc = EventAccumulator(str(only_run_dir(tmp_path)))
    acc.Reload()
    session = HParamsPluginData.FromString(acc.PluginTagToContent("hparams")["_hparams_/session_start_info"])
    assert session.session_start_info.hparams["device"].string_value == "cpu"


@pytest.mark.slow
def test_track_syncs_the_scalars_to_an_offline_wandb_run_and_resume_continues_it(tmp_path):
    """--track as CleanRL has it, in W&B's offline mode: the run's TensorBoard scalars and flags reach the W&B run's
    files, under the run folder's name, and with --capture-video every evaluation's MP4 (the last one too); a resumed
    run continues the same W&B run (same id); W&B's folder is ./wandb, not inside the run folder it syncs."""
    pytest.importorskip("wandb")
    env = dict(ENV, WANDB_MODE="offline", WANDB_SILENT="true", WANDB_DISABLE_GIT="true")
    i = FLAGS.index("--eval-every")
    flags = FLAGS[:i] + FLAGS[i + 2 :]
    args = [*flags, "--eval-every", 300, "--eval-episodes", 1, "--capture-video", "--total-timesteps", 600,
            "--checkpoint-every", 300, "--track", "--wandb-project-name", "t"]
    proc = subprocess.Popen([sys.executable, str(ROOT / "dqn.py"), *map(str, args)], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=default_signals)
    next(line for line in proc.stdout if line.startswith("step=500 "))
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=120) == 128 + signal.SIGTERM, proc.stderr.read()
    run_dir = only_run_dir(tmp_path)
    result = subprocess.run([sys.executable, str(ROOT / "dqn.py"), "--resume", str(run_dir)], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert not (run_dir / "wandb").exists()
    files = sorted((tmp_path / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len({f.name for f in files}) == 1 and len(files) == 2, files  # one W&B run id, written twice
    videos = {p.name for p in (tmp_path / "wandb").glob("offline-run-*/files/videos/*.mp4")}
    assert videos == {p.name for p in (run_dir / "videos").glob("*.mp4")} and len(videos) == 2, videos
    data = b"".join(f.read_bytes() for f in files)
    for needed in (b"losses/qf_loss", b"charts/episodic_return", b"wandb_project_name", run_dir.name.encode()):
        assert needed in data, needed


def edited(ckpt, change):
    """A deep copy of a checkpoint with one edit: change(copy) edits it in place."""
    import copy

    ckpt = copy.deepcopy(ckpt)
    change(ckpt)
    return ckpt


BEFORE_ENVS = [  # (edit, what the one line names): all found by load_checkpoint, which no environment exists for
    (lambda c: c["args"].update(seed="1"), "its flag seed is '1'"),
    (lambda c: c["args"].update(learning_rate=None), "its flag learning_rate is None"),
    (lambda c: c.update(loop=[]), "its loop is not"),
    (lambda c: c["loop"].clear(), "its loop is not"),
    (lambda c: c["loop"].update(global_step=-5), "its loop is not"),
    (lambda c: c["episode"].pop("actions"), "its episode is not"),
    (lambda c: c["episode"].update(actions=[[0.5], "x"]), "its episode is not"),
    (lambda c: c["rng"].update(torch=torch.zeros(7, dtype=torch.uint8)), "its rng is not"),
    (lambda c: c["rng"]["python"][1].pop(), "its rng is not"),
    (lambda c: c["env_rngs"]["np_random"]["state"].pop("inc"), "its env_rngs is not"),
    (lambda c: c["replay_buffer"].update(pos="3"), "its replay_buffer is not"),
    (lambda c: c["replay_buffer"].update(actions=c["replay_buffer"]["actions"][:-1]), "its replay_buffer is not"),
    (lambda c: c["optimizers"].update(optimizer=[]), "its optimizers is not"),
]


@pytest.mark.slow
def test_an_edited_checkpoint_is_one_line_and_exit_2_before_any_environment(stopped_run, tmp_path, capsys):
    """Every key, type and generator state the restore reads that needs no environment is checked in
    load_checkpoint (in this process: no environment is ever made); what needs the networks (their shapes, Adam's
    moments, the buffer's width) is checked before anything is loaded or written; a resume then still works."""
    path = stopped_run / "checkpoint.pt"
    good = torch.load(path, weights_only=True)
    for change, message in BEFORE_ENVS:
        torch.save(edited(good, change), path)
        with pytest.raises(SystemExit) as stopped:
            dqn.load_checkpoint(str(stopped_run), dqn.Args)
        err = capsys.readouterr().err
        assert stopped.value.code == 2 and len(err.splitlines()) == 1, err
        assert "is not a checkpoint dqn.py can resume" in err and message in err, (message, err)
    after_envs = [  # checked once the networks are built, before anything is loaded or written
        (lambda c: c.update(q_network={k: v[..., :1] for k, v in c["q_network"].items()}), "its q_network is not"),
        (lambda c: next(iter(c["optimizers"]["optimizer"]["state"].values())).update(exp_avg=torch.zeros(3)),
         "its optimizer is not"),
        (lambda c: c["replay_buffer"].update(observations=c["replay_buffer"]["observations"][:, :2]),
         "replay buffer's observations do not fit"),
    ]
    for change, message in after_envs:
        torch.save(edited(good, change), path)
        result = run(tmp_path, "--resume", stopped_run)
        assert result.returncode == 2 and len(result.stderr.splitlines()) == 1, result.stderr
        assert "is not a checkpoint dqn.py can resume" in result.stderr and message in result.stderr, result.stderr
        assert "Traceback" not in result.stderr and not (stopped_run / "videos").exists()
    torch.save(good, path)
    proc = subprocess.Popen([sys.executable, str(ROOT / "dqn.py"), "--resume", str(stopped_run)], cwd=tmp_path,
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_signals)
    first = next(line for line in proc.stdout if line.startswith("run: "))
    proc.send_signal(signal.SIGTERM)
    assert "resumed at step" in first and proc.wait(timeout=60) == 128 + signal.SIGTERM  # the untouched one resumes
