"""enjoy.py: it evaluates the policy the file holds (its returns are those of an independent rollout of that network),
one seed gives one result, bad input is one line and exit 2, and --capture-video writes every frame of every episode.

Models come from real runs of sac.py and dqn.py (a few hundred steps, trained once per module)."""

import inspect
import os
import re
import runpy
import shutil
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import ROOT, _run, read_video

import dqn
import enjoy as enjoy_module
import sac
import sac_bc

ENJOY = str(ROOT / "enjoy.py")
RESULT = re.compile(r"(\d+) episodes, seed (\d+): mean return (\S+), std (\S+); returns ([^;]+); lengths (.+)$")


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """{"sac": path of a sac.py model.pt on Pendulum-v1, "dqn": a dqn.py model.pt on CartPole-v1}."""
    cwd = tmp_path_factory.mktemp("models")
    common = ("--total-timesteps", 300, "--learning-starts", 100, "--save-model", "--threads", 1, "--eval-every", 0)
    paths = {}
    for name, script, extra in (("sac", "sac.py", ("--env-id", "Pendulum-v1")),
                                ("dqn", "dqn.py", ("--env-id", "CartPole-v1", "--batch-size", 32))):
        out = _run(script, *extra, *common, "--exp-name", name, cwd=cwd)
        assert out.returncode == 0, out.stderr
        (run_dir,) = (cwd / "runs").glob(f"*__{name}__*")
        paths[name] = run_dir / "model.pt"
    return paths


def parse(stdout):
    """{"episodes", "seed", "mean", "std", "returns", "lengths"} from enjoy.py's line of results."""
    match = RESULT.search(stdout.splitlines()[0])
    assert match, stdout
    return {"episodes": int(match[1]), "seed": int(match[2]), "mean": float(match[3]), "std": float(match[4]),
            "returns": [float(r) for r in match[5].split()], "lengths": [int(n) for n in match[6].split()]}


def enjoy(*args, cwd):
    """Run enjoy.py as a user would, in its own process; returns (stdout, the parsed results)."""
    out = _run("enjoy.py", *args, "--threads", 1, cwd=cwd)
    assert out.returncode == 0, out.stderr
    return out.stdout, parse(out.stdout)


def run_in_process(monkeypatch, capsys, *args):
    """enjoy.py as __main__ in this process, without a new interpreter's start-up; returns (exit code, out, err)."""
    monkeypatch.setattr("sys.argv", [ENJOY, *map(str, args)])
    code = 0
    try:
        runpy.run_path(ENJOY, run_name="__main__")
    except SystemExit as stop:
        code = stop.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def enjoy_here(monkeypatch, capsys, *args):
    """enjoy.py in this process, which must succeed; returns (stdout, the parsed results)."""
    code, out, err = run_in_process(monkeypatch, capsys, *args)
    assert code == 0, err
    return out, parse(out)


def rollout(path, episodes, seed, render=False):
    """An independent evaluation: the training script's own network class, loaded from the file, run by hand.

    Returns (returns, lengths, frames of the first episode if render)."""
    model = torch.load(path, weights_only=True)
    env = gym.make(model["args"]["env_id"], render_mode="rgb_array" if render else None)
    if model["script"] == "sac.py":
        net = sac.Actor(env.observation_space.shape[0], env.action_space.shape[0], env.action_space.low,
                        env.action_space.high)
        net.load_state_dict(model["actor"])
        act = lambda obs: net.deterministic(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
    else:
        net = dqn.QNetwork(int(np.prod(env.observation_space.shape)), env.action_space.n)
        net.load_state_dict(model["q_network"])
        act = lambda obs: net(torch.as_tensor(obs)[None].float()).argmax(1).item()
    returns, lengths, frames = [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        if render and episode == 0:
            frames.append(env.render())
        done, total, length = False, 0.0, 0
        while not done:
            with torch.no_grad():
                obs, reward, terminated, truncated, _ = env.step(act(obs))
            if render and episode == 0:
                frames.append(env.render())
            total, length, done = total + float(reward), length + 1, terminated or truncated
        returns.append(total)
        lengths.append(length)
    env.close()
    return returns, lengths, frames


@pytest.mark.parametrize("family", ["sac", "dqn"])
@pytest.mark.slow
def test_returns_are_those_of_the_loaded_network(models, tmp_path, family):
    out, result = enjoy(models[family], "--episodes", 3, "--seed", 7, cwd=tmp_path)
    assert out.startswith(("Pendulum-v1 (sac.py", "CartPole-v1 (dqn.py"))
    assert result["episodes"] == 3 and result["seed"] == 7 and len(result["returns"]) == 3
    assert result["mean"] == pytest.approx(np.mean(result["returns"]), abs=1e-3)
    assert result["std"] == pytest.approx(np.std(result["returns"]), abs=1e-3)
    returns, lengths, _ = rollout(models[family], 3, seed=7)
    assert result["returns"] == pytest.approx(returns, abs=1e-3)
    assert result["lengths"] == lengths
    if family == "sac":  # Pendulum's start is random: the comparison above could tell a wrong network or seed apart
        assert len(set(result["returns"])) == 3
        fresh = torch.load(models[family], weights_only=True)
        fresh["actor"] = {k: torch.zeros_like(v) if k.startswith("mean.") else v for k, v in fresh["actor"].items()}
        torch.save(fresh, tmp_path / "zero_action.pt")  # the same file with the mean's head zeroed: action 0
        assert rollout(tmp_path / "zero_action.pt", 3, seed=7)[0] != pytest.approx(returns, abs=1e-3)


def test_one_seed_one_result_and_checkpoint_files(models, tmp_path, monkeypatch, capsys):
    run = lambda path, seed: enjoy_here(monkeypatch, capsys, path, "--episodes", 2, "--seed", seed)[1]
    first, again, other = run(models["sac"], 3), run(models["sac"], 3), run(models["sac"], 4)
    assert again["returns"] == first["returns"]
    assert other["returns"] != pytest.approx(first["returns"], abs=1e-3)
    # the run's checkpoint.pt (written at its end) holds the same actor with the rest of the run: the same returns
    checkpoint = models["sac"].parent / "checkpoint.pt"
    assert set(torch.load(checkpoint, weights_only=True)) > set(torch.load(models["sac"], weights_only=True))
    assert run(checkpoint, 3)["returns"] == first["returns"]


def bad_files(models, tmp_path):
    """{case: (path, extra flags, a word the error line must contain)}; every file here is bad input."""
    model = torch.load(models["sac"], weights_only=True)
    data = models["sac"].read_bytes()
    files = {
        "missing": (tmp_path / "nope.pt", (), "no such file"),
        "directory": (models["sac"].parent, (), "model.pt"),  # the hint names the file in that folder
        "truncated": (data[: len(data) // 2], (), "cannot load"),
        "text": (b"not a model\n", (), "cannot load"),
        "pickled object": (lambda p: torch.save({"script": "sac.py", "args": {}, "x": gym.spaces.Discrete(2)}, p),
                           (), "cannot load"),
        "tensor": (lambda p: torch.save(torch.zeros(3), p), (), "no 'script' and 'args'"),
        "no script or args": ({k: v for k, v in model.items() if k not in ("script", "args")}, (), "'script'"),
        "unknown script": (dict(model, script="ppo.py"), (), "ppo.py"),
        "no actor": ({k: v for k, v in model.items() if k != "actor"}, (), "'actor'"),
        "actor missing a tensor": (dict(model, actor={k: v for k, v in model["actor"].items() if k != "mean.bias"}),
                                   (), "missing mean.bias"),  # not "give the environment it was trained on"
        "nan weights": (dict(model, actor={k: v * float("nan") for k, v in model["actor"].items()}), (), "NaN"),
        "unknown env": (dict(model, args=dict(model["args"], env_id="NoSuchEnv-v0")), (), "NoSuchEnv-v0"),
        "env cannot be made": (dict(model, args=dict(model["args"], env_id="EnjoyBroken-v0")), (), "cannot make"),
        "env of other spaces": (models["sac"], ("--env-id", "MountainCarContinuous-v0"), "does not fit"),
        "discrete env for the actor": (models["sac"], ("--env-id", "CartPole-v1"), "Box"),
        "zero episodes": (models["sac"], ("--episodes", 0), "--episodes"),
        "negative episodes": (models["sac"], ("--episodes", -3), "--episodes"),
        "negative seed": (models["sac"], ("--seed", -1), "--seed"),
        "seed beyond NumPy's": (models["sac"], ("--seed", 2**32), "--seed must be in [0, 2**32)"),
        "threads beyond a C int": (models["sac"], ("--threads", 10**11), "--threads in [0, 1024]"),
        "video dir under a file": (models["sac"], ("--capture-video", "--video-dir", tmp_path / "x.pt" / "v"),
                                   "video folder"),
    }
    (tmp_path / "x.pt").write_bytes(b"")
    cases = {}
    for case, (content, flags, word) in files.items():
        path = content if isinstance(content, os.PathLike) else tmp_path / f"{case.replace(' ', '_')}.pt"
        if isinstance(content, bytes):
            path.write_bytes(content)
        elif callable(content):
            content(path)
        elif isinstance(content, dict):
            torch.save(content, path)
        cases[case] = (path, flags, word)
    return cases


BAD = ["missing", "directory", "truncated", "text", "pickled object", "tensor", "no script or args", "unknown script",
       "no actor", "actor missing a tensor", "nan weights", "unknown env", "env cannot be made", "env of other spaces",
       "discrete env for the actor", "zero episodes", "negative episodes", "negative seed", "seed beyond NumPy's",
       "threads beyond a C int", "video dir under a file"]


@pytest.mark.parametrize("case", BAD)
def test_bad_input_is_one_line_and_exit_2(models, tmp_path, monkeypatch, capsys, case):
    if "EnjoyBroken-v0" not in gym.registry:  # in the registry, but its module does not exist
        gym.register("EnjoyBroken-v0", entry_point="no_such_module_for_enjoy:Env")
    path, flags, word = bad_files(models, tmp_path)[case]
    code, out, err = run_in_process(monkeypatch, capsys, path, *flags)
    assert code == 2 and out == ""  # nothing evaluated, nothing printed on stdout
    assert len(err.splitlines()) == 1 and err.startswith("enjoy.py: error: "), err
    assert word in err, err
    if case == "video dir under a file":
        assert not list(models["sac"].parent.glob("videos"))


def test_bad_input_from_a_shell(models, tmp_path):
    """The same, as a user runs it: a real process, no traceback."""
    truncated = tmp_path / "model.pt"
    truncated.write_bytes(models["sac"].read_bytes()[:1000])
    out = _run("enjoy.py", truncated, cwd=tmp_path)
    assert out.returncode == 2 and out.stdout == ""
    assert len(out.stderr.splitlines()) == 1 and out.stderr.startswith("enjoy.py: error: cannot load"), out.stderr


@pytest.mark.slow
def test_capture_video_writes_every_frame(models, tmp_path, monkeypatch, capsys):
    model = tmp_path / "run" / "model.pt"  # a copy: the videos go next to it, into run/videos/enjoy/
    model.parent.mkdir()
    shutil.copy(models["sac"], model)
    out, result = enjoy_here(monkeypatch, capsys, model, "--episodes", 2, "--seed", 5, "--capture-video")
    folder = model.parent / "videos" / "enjoy"
    assert f"videos: 2 MP4s in {folder}" in out
    returns, lengths, frames = rollout(model, 2, seed=5, render=True)
    assert result["returns"] == pytest.approx(returns, abs=1e-3)  # recording changes nothing
    videos = sorted(folder.glob("*.mp4"))
    assert [v.name for v in videos] == ["model-seed5-episode-0.mp4", "model-seed5-episode-1.mp4"]
    for video, length in zip(videos, lengths):
        decoded = read_video(video)
        assert video.stat().st_size > 1000
        assert len(decoded) == length + 1  # the reset's frame and one per step: none dropped, none repeated
        assert decoded[0].shape == (500, 500, 3)
    # frame i of the MP4 is frame i of the episode (lossy: the mean absolute error over the pixels is small)
    decoded = read_video(videos[0])
    errors = [np.abs(d.astype(int) - f.astype(int)).mean() for d, f in zip(decoded, frames)]
    shifted = [np.abs(d.astype(int) - f.astype(int)).mean() for d, f in zip(decoded[1:], frames[:-1])]
    assert max(errors) < 2.0 and np.mean(shifted) > 2 * np.mean(errors), (max(errors), np.mean(shifted))


@pytest.mark.slow
def test_capture_video_mujoco_headless(tmp_path):
    """Hopper-v4 renders without a display (enjoy.py sets MUJOCO_GL=egl when unset); a fresh actor falls quickly."""
    env = gym.make("Hopper-v4")
    torch.manual_seed(0)
    actor = sac.Actor(11, 3, env.action_space.low, env.action_space.high)
    torch.save({"script": "sac_doubel.py", "args": {"env_id": "Hopper-v4"}, "actor": actor.state_dict()},
               tmp_path / "model.pt")
    out, result = enjoy(tmp_path / "model.pt", "--episodes", 1, "--capture-video", "--video-dir", tmp_path / "v",
                        cwd=tmp_path)
    decoded = read_video(tmp_path / "v" / "model-seed1-episode-0.mp4")
    assert result["lengths"][0] < 1000 and len(decoded) == result["lengths"][0] + 1
    assert decoded[0].shape == (480, 480, 3) and decoded[0].std() > 10  # a picture, not a blank frame


@pytest.mark.slow
def test_the_video_camera_follows_a_walker_that_has_walked_away(tmp_path):
    """Gymnasium's default camera of the MuJoCo tasks stays where the episode began, so a policy that walks leaves
    the picture within seconds; enjoy.py renders from the model's "track" camera, which follows the body. The walker
    is moved 20 m along the track: its orange limbs must still fill part of the frame (none are seen without it)."""
    code = """
import sys, enjoy
env = enjoy.make_env("Walker2d-v4", render=True)
if sys.argv[1] == "default":
    env.unwrapped.mujoco_renderer.camera_id = -1  # Gymnasium's free camera
env.reset(seed=0)
sim = env.unwrapped
qpos = sim.data.qpos.copy()
qpos[0] = 20.0
sim.set_state(qpos, 0 * sim.data.qvel)
frame = env.render().astype(int)
print(((frame[..., 0] > frame[..., 1] + 40) & (frame[..., 0] > frame[..., 2] + 40)).sum())
"""
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONPATH=str(ROOT))
    orange = {}
    for camera in ("track", "default"):
        out = subprocess.run([sys.executable, "-W", "ignore", "-c", code, camera], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        orange[camera] = int(out.stdout.split()[-1])
    assert orange["track"] > 50 and orange["default"] == 0, orange


def test_networks_are_the_training_scripts_own():
    """enjoy.py copies its networks (no script imports another): a change in a training script's must reach it."""
    for copy, original in ((enjoy_module.Actor, sac.Actor), (enjoy_module.Actor, sac_bc.Actor),
                           (enjoy_module.QNetwork, dqn.QNetwork), (enjoy_module.mlp, sac.mlp),
                           (enjoy_module.mlp, dqn.mlp), (enjoy_module.register_minatar, dqn.register_minatar)):
        assert inspect.getsource(copy) == inspect.getsource(original), f"enjoy.py's {copy.__name__} differs"
    assert (enjoy_module.LOG_STD_MIN, enjoy_module.LOG_STD_MAX) == (sac.LOG_STD_MIN, sac.LOG_STD_MAX)
