"""runkit.py, the run machinery every training script imports, tested through the scripts that use it (mostly
dqn.py on CartPole, the cheapest): one writer per run folder, integers bounded, the progress line, the device in
HPARAMS, signals (the run keeps what it logged; a second Ctrl-C quits unsaved), divergence (exit 3, the last good
checkpoint kept), throughput, videos, an edited checkpoint refused, an output that cannot be written mid-run (one
line, its exit code), and every script's flags parsing as one line."""

import importlib.util
import os
import re
import runpy
import signal
import subprocess
import sys
import time

import runkit

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import (
    ROOT,
    assert_same_parameters,
    default_signals,
    exits_2_with_one_line,
    only_run_dir,
    read_scalars,
    read_video,
    saved_model,
)
from gymnasium.envs.classic_control.pendulum import PendulumEnv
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
    lock = runkit.lock_run_dir(str(stopped_run))  # this process now writes the run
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
    (lambda c: c["args"].pop("gamma"), "its flags lack gamma"),  # the default would replace it silently
    (lambda c: c["args"].pop("checkpoint_every"), "its flags lack checkpoint_every"),
]


@pytest.mark.slow
def test_an_edited_checkpoint_is_one_line_and_exit_2_before_any_environment(stopped_run, tmp_path, capsys,
                                                                            monkeypatch):
    """Every key, type and generator state the restore reads that needs no environment is checked in
    load_checkpoint (in this process: no environment is ever made); what needs the networks (their shapes, Adam's
    moments, the buffer's width) is checked before anything is loaded or written; a resume then still works."""
    path = stopped_run / "checkpoint.pt"
    good = torch.load(path, weights_only=True)
    monkeypatch.setattr(runkit, "PROG", "dqn.py")  # as parse_flags sets it for dqn.py's flags
    for change, message in BEFORE_ENVS:
        torch.save(edited(good, change), path)
        with pytest.raises(SystemExit) as stopped:
            runkit.load_checkpoint(str(stopped_run), dqn.Args)
        err = capsys.readouterr().err
        assert stopped.value.code == 2 and len(err.splitlines()) == 1, err
        assert "is not a checkpoint dqn.py can resume" in err and message in err, (message, err)
    after_envs = [  # checked once the networks are built, before anything is loaded or written
        (lambda c: c.update(q_network={k: v[..., :1] for k, v in c["q_network"].items()}), "its q_network is not"),
        (lambda c: next(iter(c["optimizers"]["optimizer"]["state"].values())).update(exp_avg=torch.zeros(3)),
         "its optimizer is not"),
        (lambda c: c["replay_buffer"].update(observations=c["replay_buffer"]["observations"][:, :2]),
         "replay buffer's observations do not fit"),
        (lambda c: c["optimizers"]["optimizer"]["param_groups"][0].update(lr="0.001"), "its optimizer is not"),
        (lambda c: c["optimizers"]["optimizer"]["param_groups"][0].update(betas=[0.9]), "its optimizer is not"),
        (lambda c: c["optimizers"]["optimizer"]["param_groups"][0].pop("eps"), "its optimizer is not"),
    ]
    monkeypatch.setattr(sys, "argv", ["dqn.py", "--resume", str(stopped_run)])
    for change, message in after_envs:  # dqn.py's own main, in this process
        torch.save(edited(good, change), path)
        with pytest.raises(SystemExit) as stopped:
            runpy.run_path(str(ROOT / "dqn.py"), run_name="__main__")
        err = capsys.readouterr().err
        assert stopped.value.code == 2 and len(err.splitlines()) == 1, err
        assert "is not a checkpoint dqn.py can resume" in err and message in err, (message, err)
        assert not (stopped_run / "videos").exists()
    torch.save(good, path)
    proc = subprocess.Popen([sys.executable, str(ROOT / "dqn.py"), "--resume", str(stopped_run)], cwd=tmp_path,
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_signals)
    first = next(line for line in proc.stdout if line.startswith("run: "))
    proc.send_signal(signal.SIGTERM)
    assert "resumed at step" in first and proc.wait(timeout=60) == 128 + signal.SIGTERM  # the untouched one resumes


# ---------------------------------------------------------------------------------------------------------------------
# Signals, guards of the run folder and memory


@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGTERM, signal.SIGUSR2])
@pytest.mark.parametrize("script,flags,tag", [
    ("sac.py", ["--env-id", "Pendulum-v1", "--save-model"], "losses/qf_loss"),
    ("dqn_doubel.py", ["--env-id", "CartPole-v1", "--buffer-size", "10000"], "losses/doubel_loss"),
])  # fmt: skip
@pytest.mark.slow
def test_an_interrupted_run_keeps_what_it_logged(tmp_path, how, script, flags, tag):
    """Ctrl-C, a kill or SLURM's time-limit warning in the middle of a long run: the events written so far are all
    on disk, and the checkpoint is written even when SIGTERM / SIGUSR2 keeps coming (a scheduler or a process group
    signals every process, and a runner passes the stop on)."""
    proc = subprocess.Popen([sys.executable, str(ROOT / script), "--threads", "1", "--total-timesteps", "1000000",
                             "--learning-starts", "100", "--log-every", "50", "--eval-every", "0", "--batch-size", "64",
                             *flags],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env=dict(os.environ, OMP_NUM_THREADS="1"), preexec_fn=default_signals)
    for line in proc.stdout:  # the console prints every 5 * log_every steps
        if line.startswith("step=500 "):
            break
    proc.send_signal(how)
    while how != signal.SIGINT and proc.poll() is None:  # repeats while it saves (before: the first repeat exited)
        time.sleep(0.005)
        proc.send_signal(how)
    proc.wait(timeout=60)
    assert proc.returncode == 128 + how  # 130 for SIGINT, 143 for SIGTERM, 140 for SIGUSR2, after saving
    scalars = read_scalars(only_run_dir(tmp_path))
    steps = [s for s, _ in scalars[tag]]
    assert steps[:9] == list(range(100, 501, 50))
    ckpt = torch.load(only_run_dir(tmp_path) / "checkpoint.pt", weights_only=True)  # written on the signal
    assert ckpt["loop"]["global_step"] >= 500 and steps[-1] <= ckpt["loop"]["global_step"]
    if script == "sac.py":  # --save-model: written on the signal too
        assert set(torch.load(only_run_dir(tmp_path) / "model.pt", weights_only=True)) == {"script", "args", "actor",
                                                                                            "qf1", "qf2"}
    else:  # the replay buffer's filled part
        assert len(ckpt["replay_buffer"]["rewards"]) == min(ckpt["loop"]["global_step"], 10000)


@pytest.mark.slow
def test_a_second_ctrl_c_quits_at_once_unsaved(tmp_path):
    """The first Ctrl-C is acknowledged at once and the run goes on to save; a second one (here during a long
    evaluation, before the save) quits at once: exit 130, no checkpoint, and it says so."""
    proc = subprocess.Popen([sys.executable, str(ROOT / "sac.py"), "--env-id", "Pendulum-v1", "--threads", "1",
                             "--total-timesteps", "1000000", "--learning-starts", "100", "--log-every", "50",
                             "--eval-every", "501", "--eval-episodes", "200"], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"),
                            preexec_fn=default_signals)
    for line in proc.stdout:
        if line.startswith("step=500 "):
            break
    time.sleep(0.5)  # step 501's evaluation: 200 episodes of 200 steps, seconds long
    proc.send_signal(signal.SIGINT)  # the step, and so the save, waits for the evaluation to end
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "stopping after this step, saving first" in err and "quit unsaved" in err, err
    assert not (only_run_dir(tmp_path) / "checkpoint.pt").exists()


def test_memory_and_run_folder_guards(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(runkit, "PROG", "sac.py")  # as parse_flags sets it for sac.py's flags
    exits_2_with_one_line(capsys, lambda: runkit.check_memory(2**62, torch.device("cpu")), "sac.py", "--buffer-size")
    runkit.check_memory(2**20, torch.device("cpu"))  # a MiB fits
    # runs started in the same second get their own folders, created race-free
    assert [runkit.make_run_dir("same") for _ in range(3)] == ["runs/same", "runs/same_1", "runs/same_2"]
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    (tmp_path / "elsewhere" / "runs").write_text("a file, not a folder")
    exits_2_with_one_line(capsys, lambda: runkit.make_run_dir("x"), "sac.py", "cannot create the run folder runs/x")


def test_a_file_named_runs_is_refused_before_any_work(run_script, tmp_path):
    (tmp_path / "runs").write_text("not a folder")
    result = run_script("sac.py", "--env-id", "Pendulum-v1", "--total-timesteps", 100, timeout=120)
    assert result.returncode == 2 and result.stderr.startswith("sac.py: error: cannot create the run folder runs/")
    assert len(result.stderr.splitlines()) == 1, result.stderr


class WatchedPendulum(PendulumEnv):
    """Pendulum that counts non-finite actions it receives; each step advances a fake clock (1/1024 s for the first
    FAST_STEPS steps, then 1/128 s: exact in binary), which the tests install as time.time."""

    nonfinite_actions, steps, clock, FAST_STEPS = 0, 0, 2.0**20, 300

    def step(self, action):
        WatchedPendulum.nonfinite_actions += not np.all(np.isfinite(action))
        WatchedPendulum.steps += 1
        WatchedPendulum.clock += 2.0**-10 if WatchedPendulum.steps <= self.FAST_STEPS else 2.0**-7
        return super().step(action)


gym.register("WatchedPendulum-v0", entry_point=WatchedPendulum, max_episode_steps=200)


def run_in_process(script, monkeypatch, *args):
    monkeypatch.setattr(sys, "argv", [script, "--env-id", "WatchedPendulum-v0", "--threads", "1", *map(str, args)])
    WatchedPendulum.nonfinite_actions, WatchedPendulum.steps = 0, 0
    return runpy.run_path(str(ROOT / script), run_name="__main__")


def test_divergence_stops_the_run_with_code_3_and_keeps_logs_and_checkpoint(tmp_path, monkeypatch, capsys):
    """A learning rate of 10 diverges within a few dozen updates: the run stops before a NaN action reaches the
    environment, with one line naming the step, exit code 3, its finite logs and its last good checkpoint."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as stopped:
        run_in_process("sac_doubel.py", monkeypatch, "--learning-rate", 10, "--total-timesteps", 2000,
                       "--learning-starts", 100, "--batch-size", 32, "--log-every", 10, "--eval-every", 0,
                       "--checkpoint-every", 50, "--save-model")
    err = capsys.readouterr().err
    assert stopped.value.code == 3, err
    assert len(err.splitlines()) == 1 and err.startswith("sac_doubel.py: error: diverged at step "), err
    step = int(err.split("diverged at step ")[1].split(":")[0])
    assert 100 < step < 2000 and WatchedPendulum.steps < 2000
    assert WatchedPendulum.nonfinite_actions == 0
    run_dir = only_run_dir(tmp_path)
    scalars = read_scalars(run_dir)
    assert scalars["losses/qf_loss"] and all(np.isfinite(v) for points in scalars.values() for _, v in points)
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)  # the last good one
    assert 100 <= ckpt["loop"]["global_step"] < step
    assert all(torch.isfinite(t).all() for net in ("actor", "qf1", "qf2") for t in ckpt[net].values())
    model = torch.load(run_dir / "model.pt", weights_only=True)
    assert all(torch.isfinite(t).all() for t in model["actor"].values())


def test_sps_is_the_throughput_of_the_last_window(tmp_path, monkeypatch):
    """300 fast random steps (1024 per second by the fake clock), then slow ones (128 per second): the SPS of a window
    of slow steps is 128, where the average since the start would still count the fast ones (227 at step 600)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(time, "time", lambda: WatchedPendulum.clock)
    run_in_process("sac.py", monkeypatch, "--total-timesteps", 600, "--learning-starts", 300, "--batch-size", 16,
                   "--log-every", 100, "--eval-every", 0, "--checkpoint-every", 0)
    sps = [v for _, v in read_scalars(only_run_dir(tmp_path))["charts/SPS"]]
    assert sps == [1024, 1024, 1024, 128, 128, 128], sps


@pytest.mark.slow
def test_capture_video_records_evaluations_and_does_not_change_training(run_script, tmp_path):
    """--capture-video: one MP4 per evaluation (its first episode: 200 steps of Pendulum), and the same networks as
    without it, bit for bit (rendering draws from no generator)."""
    flags = ["--env-id", "Pendulum-v1", "--threads", 1, "--total-timesteps", 300, "--learning-starts", 200,
             "--batch-size", 32, "--eval-every", 150, "--eval-episodes", 2, "--save-model", "--checkpoint-every", 0]
    models = []
    for video in (False, True):
        cwd = tmp_path / str(video)
        cwd.mkdir()
        result = run_script("sac_doubel.py", *flags, *(["--capture-video"] if video else []), cwd=cwd)
        assert result.returncode == 0, result.stderr
        models.append(saved_model(cwd))
    assert_same_parameters(*models)
    videos = sorted((only_run_dir(tmp_path / "True") / "videos").glob("*.mp4"))
    assert [v.name for v in videos] == ["step150-episode-0.mp4", "step300-episode-2.mp4"]
    for path in videos:
        frames = read_video(path)  # the reset's frame and one per step, each once (Gymnasium's own writer drops one)
        assert len(frames) == 201 and frames[0].std() > 0, (path, len(frames))
    assert not (only_run_dir(tmp_path / "False") / "videos").exists()


@pytest.mark.slow
def test_training_videos_follow_the_walker_and_show_minatar_large(run_script, tmp_path):
    """--capture-video renders a MuJoCo task from the model's tracking camera, as enjoy.py does (Gymnasium's default
    free camera stays where the episode began), and MinAtar's 10x10 float frames as uint8 frames of 160 pixels."""
    flags = ["--threads", 1, "--total-timesteps", 300, "--learning-starts", 100, "--eval-every", 300,
             "--eval-episodes", 1, "--capture-video", "--checkpoint-every", 0]
    for script, env_id in (("sac.py", "Walker2d-v4"), ("dqn.py", "MinAtar/Breakout-v1")):
        cwd = tmp_path / script
        cwd.mkdir()
        result = run_script(script, "--env-id", env_id, *flags, *(["--batch-size", 32] * (script == "sac.py")),
                            cwd=cwd)
        assert result.returncode == 0, result.stderr
        (video,) = (only_run_dir(cwd) / "videos").glob("*.mp4")
        first = read_video(video)[0].astype(int)
        if script == "dqn.py":
            assert first.shape == (160, 160, 3) and first.std() > 10, first.shape
            continue
        code = ("import sys, gymnasium as gym, mujoco\n"
                "env = gym.make('Walker2d-v4', render_mode='rgb_array')\n"
                "if sys.argv[1] == 'track':  # the model's camera, which follows the body\n"
                "    model = env.unwrapped.model\n"
                "    env.unwrapped.mujoco_renderer.camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "
                "'track')\n"
                "env.reset(seed=0)\nsys.stdout.buffer.write(env.render().tobytes())")
        errors = {}
        for camera in ("track", "default"):
            out = subprocess.run([sys.executable, "-W", "ignore", "-c", code, camera], cwd=tmp_path, timeout=300,
                                 env=dict(os.environ, MUJOCO_GL="egl", PYTHONPATH=str(ROOT)), capture_output=True)
            assert out.returncode == 0, out.stderr
            frame = np.frombuffer(out.stdout, np.uint8).reshape(first.shape).astype(int)
            errors[camera] = np.abs(first - frame).mean()  # the start pose (reset noise 0.005) seen from each camera
        assert errors["track"] < 10 and errors["default"] > 5 * errors["track"], errors  # measured: 3.2, 84.6


def test_video_frames_of_minatar_are_uint8_and_large():
    """MinAtar renders 10x10 float RGB in [0, 1]; the encoder gets uint8 frames of at least 160 pixels."""

    class Grid(gym.Env):
        render_mode = "rgb_array"

        def render(self):
            return np.linspace(0, 1, 300).reshape(10, 10, 3)

    frame = runkit.VideoFrames(Grid()).render()
    assert frame.dtype == np.uint8 and frame.shape == (160, 160, 3)
    assert frame[0, 0, 0] == 0 and frame[-1, -1, -1] == 255 and (frame[:16, :16] == frame[0, 0]).all()



PARSED_SCRIPTS = ["sac.py", "sac_doubel.py", "sac_doubel_nb.py", "sac_bc.py", "dqn.py", "dqn_doubel.py",
                  "fqe_offline.py", "enjoy.py", "datasets/collect.py"]


@pytest.mark.parametrize("script", PARSED_SCRIPTS)
@pytest.mark.parametrize("argv,message", [
    (["--no-such-flag", "1"], "Unrecognized options: --no-such-flag, 1"),
    (["--seed", "abc"], "Error parsing --seed"),
    # a message that tyro wraps inside its box comes back whole (the value is on the box's second line)
    (["--seed", "1e6"], "invalid literal for int() with base 10: '1e6' (see --help)"),
    (["--no-such-flag-" + "a" * 30, "1", "--other-" + "b" * 40, "2"], f"--other-{'b' * 40}, 2 (see --help)"),
])  # fmt: skip
def test_a_flag_that_cannot_be_parsed_is_one_line(capsys, monkeypatch, script, argv, message):
    """tyro draws a box for a flag it cannot parse; every script turns it into its one line and exit 2."""
    name = os.path.basename(script)
    spec = importlib.util.spec_from_file_location(f"parsed_{name[:-3]}", ROOT / script)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # tyro reads the flags' docstrings from the module's source
    spec.loader.exec_module(module)
    module = vars(module)
    positional = ["model.pt"] if script == "enjoy.py" else []
    monkeypatch.setattr(sys, "argv", [script, *positional, *argv])
    parse = module.get("parse_flags", runkit.parse_flags)  # the training scripts': runkit's, as in Run
    exits_2_with_one_line(capsys, lambda: parse(module["Args"]), name, message)
    monkeypatch.setattr(sys, "argv", [script, *positional, "--seed", "3"])
    assert parse(module["Args"]).seed == 3  # what parses is parsed as tyro parses it


def test_enjoy_without_its_path_says_so_in_one_line(capsys, monkeypatch):
    import enjoy

    monkeypatch.setattr(sys, "argv", ["enjoy.py"])
    exits_2_with_one_line(capsys, lambda: enjoy.parse_flags(enjoy.Args), "enjoy.py", "PATH a model.pt")
    monkeypatch.setattr(sys, "argv", ["enjoy.py", "--help"])  # --help is tyro's own, exit 0
    with pytest.raises(SystemExit) as stopped:
        enjoy.parse_flags(enjoy.Args)
    assert stopped.value.code == 0 and "usage: enjoy.py" in capsys.readouterr().out


def test_a_buffer_that_cannot_fit_is_refused_before_it_is_allocated(run_script, tmp_path):
    result = run_script("dqn_doubel.py", "--env-id", "CartPole-v1", "--buffer-size", 10**13, timeout=120)
    assert result.returncode == 2 and len(result.stderr.splitlines()) == 1, result.stderr
    assert result.stderr.startswith("dqn_doubel.py: error: the replay buffer needs")
    assert not (tmp_path / "runs").exists()


# ---------------------------------------------------------------------------------------------------------------------
# Files that are not what they seem, disks that fill, signals that come twice, sizes that cannot be allocated


def test_a_run_never_writes_through_a_link_it_did_not_make(tmp_path, capsys, monkeypatch):
    """A lock or a temporary file planted as a symbolic link (to a user's file, to the run's own checkpoint) is never
    opened through: the lock refuses it in one line, an atomic save replaces the link, and a linked checkpoint (another
    run's) is not resumed."""
    monkeypatch.setattr(runkit, "PROG", "dqn.py")
    run_dir, victim = tmp_path / "run", tmp_path / "notes"
    run_dir.mkdir()
    victim.write_text("keep\n")
    (run_dir / ".lock").symlink_to(victim)
    exits_2_with_one_line(capsys, lambda: runkit.lock_run_dir(str(run_dir)), "dqn.py", ".lock is a symbolic link")
    assert victim.read_text() == "keep\n"
    (run_dir / ".lock").unlink()
    (run_dir / ".lock").mkdir()
    exits_2_with_one_line(capsys, lambda: runkit.lock_run_dir(str(run_dir)), "dqn.py", "not a regular file")
    (run_dir / ".lock").rmdir()
    runkit.save_atomic({"step": 1}, str(run_dir / "checkpoint.pt"))
    (run_dir / "checkpoint.pt.tmp").symlink_to(victim)  # a killed save's leftover name, now a link
    runkit.save_atomic({"step": 2}, str(run_dir / "checkpoint.pt"))
    assert victim.read_text() == "keep\n" and not (run_dir / "checkpoint.pt.tmp").exists()
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True) == {"step": 2}
    other = tmp_path / "other"
    other.mkdir()
    (other / "checkpoint.pt").symlink_to(run_dir / "checkpoint.pt")
    exits_2_with_one_line(capsys, lambda: runkit.load_checkpoint(str(other), dqn.Args), "dqn.py",
                          "checkpoint.pt is a symbolic link")


@pytest.mark.parametrize("torch_save_fails", [False, True])
def test_a_second_ctrl_c_inside_a_save_quits_unsaved_and_keeps_the_old_file(tmp_path, monkeypatch, torch_save_fails):
    """A second Ctrl-C while torch.save writes: the handler only records it (an exception raised inside torch.save
    aborts the process), torch.save finishes, or fails for its own reason, and the save quits with exit 130, not a
    write failure, the file it was replacing intact."""
    path = str(tmp_path / "checkpoint.pt")
    runkit.save_atomic({"step": 1}, path)
    monkeypatch.setattr(runkit, "QUIT", [])
    real_save = torch.save

    def interrupted(obj, f):
        real_save(obj, f)
        assert runkit.SAVING  # what on_signal reads: it does not raise, it records the quit
        runkit.QUIT.append(signal.SIGINT)
        if torch_save_fails:
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")

    monkeypatch.setattr(runkit.torch, "save", interrupted)
    with pytest.raises(SystemExit) as stopped:
        runkit.save_atomic({"step": 2}, path)
    assert stopped.value.code == 130 and not runkit.SAVING
    monkeypatch.undo()
    assert torch.load(path, weights_only=True) == {"step": 1} and not os.path.exists(path + ".tmp")


@pytest.mark.slow
def test_two_ctrl_c_in_quick_succession_quit_with_130_and_one_message(tmp_path):
    """Two Ctrl-C 3 ms apart, or SIGTERM then Ctrl-C, while a run saves its checkpoint every 100 steps: it quits with
    130 and says so, never reports a write failure, and any checkpoint left is a whole one."""
    for first in (signal.SIGINT, signal.SIGTERM):
        cwd = tmp_path / str(first)
        cwd.mkdir()
        flags = [*FLAGS, "--total-timesteps", 10**6, "--checkpoint-every", 100, "--buffer-size", 100000]
        proc = subprocess.Popen([sys.executable, str(ROOT / "dqn.py"), *map(str, flags)], cwd=cwd, env=ENV,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=default_signals)
        for line in proc.stdout:
            if line.startswith("step=500 "):
                break
        proc.send_signal(first)
        time.sleep(0.003)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 130, err
        assert "quit unsaved" in err and "cannot write" not in err and "Traceback" not in err, err
        assert "Exception ignored" not in err, err
        run_dir = only_run_dir(cwd)
        assert not (run_dir / "checkpoint.pt.tmp").exists()
        if (run_dir / "checkpoint.pt").exists():
            assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["loop"]["global_step"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("script,env_id", [("dqn.py", "CartPole-v1"), ("sac.py", "Pendulum-v1")])
def test_ctrl_c_while_the_script_starts_is_one_line_and_130(tmp_path, script, env_id):
    """Ctrl-C while the script imports torch (0.4 s in) or makes its environments: exit 130, one line, no traceback,
    and no run folder; from the first step on, the stop saves first (still one line)."""
    for delay in (0.4, 1.2, 2.5):
        cwd = tmp_path / str(delay)
        cwd.mkdir()
        proc = subprocess.Popen([sys.executable, str(ROOT / script), "--env-id", env_id, "--total-timesteps", "100000",
                                 "--no-cuda"], cwd=cwd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True, preexec_fn=default_signals)
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 130 and len(err.splitlines()) == 1 and "Traceback" not in err, (delay, err)
        if delay == 0.4:  # still importing torch (about 1 s on the CI machines)
            assert err == f"{script}: interrupted before the run started: nothing was written\n", err
            assert not (cwd / "runs").exists()
        elif "stopping after this step" not in err:
            assert err == f"{script}: interrupted before the run started: nothing was written\n", (delay, err)


@pytest.mark.slow
def test_a_full_disk_under_tensorboard_is_exit_4_and_one_line_naming_the_file(tmp_path):
    """A file-size limit that the events file outgrows mid-run (a full disk, as the writer sees it): the writer's
    thread fails, and the run ends with exit 4 and one line naming the events file, not two tracebacks."""
    cmd = (f"ulimit -f 16; exec {sys.executable} {ROOT / 'dqn.py'} --env-id CartPole-v1 --total-timesteps 3000 "
           "--learning-starts 50 --log-every 1 --checkpoint-every 0 --no-cuda --eval-every 0")
    result = subprocess.run(["bash", "-c", cmd], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=120)
    assert result.returncode == 4, result.stderr
    assert len(result.stderr.splitlines()) == 1 and "Traceback" not in result.stderr, result.stderr
    assert result.stderr.startswith("dqn.py: error: cannot write at step ") and "events.out.tfevents" in result.stderr


@pytest.mark.parametrize("flags,limit,message", [
    (["--batch-size", 10**12], None, "a minibatch through the networks needs"),
    (["--buffer-size", 3 * 10**8], 8 * 2**20, "the replay buffer needs"),  # under a process limit of 8 GiB (KiB)
])
def test_sizes_that_cannot_be_allocated_are_refused_before_any_work(tmp_path, flags, limit, message):
    cmd = " ".join(map(str, [sys.executable, ROOT / "dqn.py", "--env-id", "CartPole-v1", "--total-timesteps", 300,
                             "--learning-starts", 100, "--no-cuda", *flags]))
    result = subprocess.run(["bash", "-c", (f"ulimit -v {limit}; " if limit else "") + "exec " + cmd], cwd=tmp_path,
                            env=ENV, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and len(result.stderr.splitlines()) == 1, result.stderr
    assert result.stderr.startswith("dqn.py: error: ") and message in result.stderr, result.stderr
    assert not (tmp_path / "runs").exists()


def test_wandb_that_cannot_start_is_one_line(tmp_path, capsys, monkeypatch):
    """W&B installed but not logged in (online, no key, no terminal): one line naming what to do, exit 2."""
    wandb = pytest.importorskip("wandb")

    def not_logged_in(**_):
        raise wandb.errors.UsageError("api_key not configured (no-tty). call wandb.login(key=[your_api_key])")

    monkeypatch.setattr(wandb, "init", not_logged_in)
    monkeypatch.setattr(runkit, "PROG", "dqn.py")
    exits_2_with_one_line(capsys, lambda: runkit.start_wandb(dqn.Args(track=True), str(tmp_path)), "dqn.py",
                          "--track: W&B cannot start (UsageError: api_key not configured")


@pytest.mark.slow
def test_wandb_dying_mid_run_is_a_warning_and_the_run_keeps_its_exit_code(tmp_path):
    """W&B's own process killed while the run trains (offline mode, no account needed): the run finishes with exit 0,
    its files complete, and says so in one warning line, with no traceback from W&B's teardown at exit."""
    pytest.importorskip("wandb")
    proc = subprocess.Popen([sys.executable, str(ROOT / "dqn.py"), *map(str, [*FLAGS, "--total-timesteps", 3000,
                                                                             "--checkpoint-every", 0, "--track"])],
                            cwd=tmp_path, env=dict(ENV, WANDB_MODE="offline"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    next(line for line in proc.stdout if line.startswith("run: "))
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    core = [int(c) for c in children if b"wandb-core" in open(f"/proc/{c}/cmdline", "rb").read()]
    assert core, children
    for pid in core:
        os.kill(pid, signal.SIGKILL)
    out, err = proc.communicate(timeout=120)
    lines = [line for line in err.splitlines() if not line.startswith("wandb: ")]
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert len(lines) == 1 and lines[0].startswith("dqn.py: warning: W&B could not finish"), err
    assert read_scalars(only_run_dir(tmp_path))["losses/qf_loss"][-1][0] == 3000
