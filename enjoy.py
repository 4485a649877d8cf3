"""Load a model.pt or checkpoint.pt of any training script here and evaluate its deterministic policy.

The SAC family (sac.py, sac_doubel.py, sac_doubel_nb.py, sac_bc.py) acts with the tanh of the actor's mean, the
DQN family (dqn.py, dqn_doubel.py) greedily, as their `evaluate` does during training. The networks are rebuilt
from the flags the file stores ("args"), so only the file is needed. One line of results on stdout; exit 0.

    python enjoy.py runs/<run>/model.pt --episodes 10
    python enjoy.py runs/<run>/checkpoint.pt --capture-video    # MP4s in runs/<run>/videos/enjoy/
"""

import logging
import os
import random
import signal
import sys
import warnings
from dataclasses import dataclass
from typing import Annotated

# before torch: a Ctrl-C while it loads is one line, not a traceback
from runkit import fail, parse_flags, record_video, track_camera

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import tyro

SAC_SCRIPTS = ("sac.py", "sac_doubel.py", "sac_doubel_nb.py", "sac_bc.py")  # the actor is "actor"
DQN_SCRIPTS = ("dqn.py", "dqn_doubel.py")  # the Q-network is "q_network"


@dataclass
class Args:
    """Evaluate a saved policy. Run folders, model.pt and checkpoint.pt, exit codes: docs/conventions.md"""
    path: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="PATH")]
    """a model.pt or checkpoint.pt written by one of the training scripts"""
    episodes: int = 10
    """evaluation episodes"""
    seed: int = 1
    """seed of the first episode's reset (the next episodes continue the environment's generator) and of torch"""
    env_id: str | None = None
    """evaluate on this environment instead of the one in the file (its spaces must fit the networks)"""
    capture_video: bool = False
    """record every episode as an MP4 with Gymnasium's RecordVideo"""
    video_dir: str | None = None
    """folder of the MP4s; None: videos/enjoy/ next to the model file"""
    threads: int = 1
    """torch CPU threads (0: torch's default, all cores); 1 keeps a run fast when other jobs share the cores"""


def first_line(error):
    """An exception as one short line (torch's loading errors span many)."""
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0][:160] if text else ''}"


# ---- the networks, copied from sac.py (Actor) and dqn.py (QNetwork): same classes, same state-dict keys ----------


def mlp(sizes):
    """Linear layers with ReLU between them, and after the last one."""
    return nn.Sequential(*[m for i, o in zip(sizes[:-1], sizes[1:]) for m in (nn.Linear(i, o), nn.ReLU())])


LOG_STD_MIN, LOG_STD_MAX = -20, 2  # stable-baselines3's clipping of the log standard deviation


class Actor(nn.Module):
    """A tanh-squashed Gaussian policy, rescaled to the action bounds."""

    def __init__(self, obs_dim, act_dim, low, high, hidden=256):
        super().__init__()
        self.net = mlp([obs_dim, hidden, hidden])
        self.mean = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        self.register_buffer("action_scale", torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, obs):
        """A sampled action and its log-probability, one per row of obs."""
        h = self.net(obs)
        mean, log_std = self.mean(h), self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
        noise = torch.randn_like(mean)
        y = torch.tanh(mean + log_std.exp() * noise)
        # log N(x; mean, std) minus the log-Jacobian of y = tanh(x): log pi is a density over the squashed space
        # [-1, 1]^d, as in stable-baselines3 and MBPO, whatever the bounds (over environment units, Humanoid's +-0.4
        # bounds put MBPO's target entropy out of reach and alpha would grow without limit)
        log_prob = -0.5 * noise.pow(2) - log_std - 0.5 * np.log(2 * np.pi)
        log_prob = log_prob - torch.log(1 - y.pow(2) + 1e-6)
        return y * self.action_scale + self.action_bias, log_prob.sum(1)

    def deterministic(self, obs):
        """The mean action, squashed: the policy that evaluation runs."""
        return torch.tanh(self.mean(self.net(obs))) * self.action_scale + self.action_bias


class QNetwork(nn.Module):
    """Q(s, .) = phi_theta(s) . w + b (Sec. 2), one output per action: `phi` holds theta, `head` is (w, b)."""

    def __init__(self, obs_dim, n_actions, layers=3, hidden=256):
        super().__init__()
        self.phi = mlp([obs_dim] + [hidden] * layers)
        self.head = nn.Linear(hidden, n_actions)

    def features(self, obs):
        return self.phi(obs.flatten(1))  # MinAtar's 10x10xC grids are read as flat vectors

    def forward(self, obs):
        return self.head(self.features(obs))


def register_minatar():
    """Register MinAtar/<Game>-v0 and -v1 (minimal action sets) with Gymnasium."""
    logging.disable(logging.WARNING)  # minatar warns on import when seaborn, needed only to render, is missing
    import minatar.gym

    logging.disable(logging.NOTSET)
    if "MinAtar/Breakout-v1" not in gym.registry:  # once per process
        minatar.gym.register_envs()


# ---- loading: everything is checked before the first episode ----------------------------------------------------


def load_model(path):
    """The file's contents: {"script", "args", network state dicts...}; a model.pt and a checkpoint.pt both do."""
    if os.path.isdir(path):
        found = [name for name in ("model.pt", "checkpoint.pt") if os.path.isfile(os.path.join(path, name))]
        fail(f"{path} is a folder, not a model file" + (f"; try {os.path.join(path, found[0])}" if found else ""))
    if not os.path.isfile(path):
        fail(f"no such file: {path}")
    try:  # tensors, numbers, strings, lists and dicts only; mmap: a checkpoint's replay buffer is never read
        data = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as error:  # truncated, corrupt, or pickled objects that weights_only refuses
        fail(f"cannot load {path}: not a complete file written by torch.save ({first_line(error)})")
    if not isinstance(data, dict) or not isinstance(data.get("script"), str) or not isinstance(data.get("args"), dict):
        fail(f"{path} is not a model of these scripts: it has no 'script' and 'args' entries")
    if data["script"] not in SAC_SCRIPTS + DQN_SCRIPTS:
        fail(f"{path} comes from '{data['script']}'; enjoy.py loads models of {', '.join(SAC_SCRIPTS + DQN_SCRIPTS)}")
    key = "actor" if data["script"] in SAC_SCRIPTS else "q_network"
    state = data.get(key)
    if not isinstance(state, dict) or not state or not all(isinstance(t, torch.Tensor) for t in state.values()):
        fail(f"{path} has no '{key}' state dict")
    for name, tensor in state.items():
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            fail(f"{path}: {key}.{name} holds NaN or inf; the run that wrote it diverged")
    if not isinstance(data["args"].get("env_id"), str):
        fail(f"{path} has no env_id in its 'args'")
    return data


def make_env(env_id, render):
    """The evaluation environment, unwrapped by nothing but Gymnasium's defaults (its time limit)."""
    if env_id.startswith("MinAtar/"):
        register_minatar()
    if env_id not in gym.registry:
        fail(f"unknown environment '{env_id}' (not in Gymnasium's registry)")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            env = gym.make(env_id, render_mode="rgb_array" if render else None)
        except Exception as error:  # a missing dependency (Box2D, MuJoCo), a broken install
            fail(f"cannot make {env_id}: {first_line(error)}")
    for w in caught:  # "Hopper-v4 is out of date": the training run noted it; the model needs the version it learned
        if "is out of date" not in str(w.message):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    if render:
        track_camera(env)
    return env


def make_policy(data, key, env, env_id):
    """The network of the file, rebuilt for env's spaces, and the function from an observation to an action."""
    state, script = data[key], data["script"]
    obs_space, act_space = env.observation_space, env.action_space
    if key == "actor":
        if not isinstance(act_space, gym.spaces.Box) or not isinstance(obs_space, gym.spaces.Box) or \
                len(obs_space.shape) != 1:
            fail(f"{script}'s actor needs Box observations and actions; {env_id} has {obs_space}, {act_space}")
        net = Actor(obs_space.shape[0], act_space.shape[0], act_space.low, act_space.high)
    else:
        if not isinstance(act_space, gym.spaces.Discrete) or not isinstance(obs_space, gym.spaces.Box):
            fail(f"{script}'s Q-network needs Box observations, Discrete actions; {env_id} has {obs_space}, "
                 f"{act_space}")
        net = QNetwork(int(np.prod(obs_space.shape)), int(act_space.n))
    shapes = {name: tuple(t.shape) for name, t in state.items()}
    expected = {name: tuple(t.shape) for name, t in net.state_dict().items()}
    if set(shapes) != set(expected):  # a tensor missing or foreign: the file is not what the script wrote
        missing, extra = sorted(set(expected) - set(shapes)), sorted(set(shapes) - set(expected))
        fail(f"the {key} in the file is not {script}'s network: "
             + "; ".join(part for part in (f"missing {', '.join(missing)}" if missing else "",
                                           f"unknown {', '.join(extra)}" if extra else "") if part))
    if shapes != expected:
        fail(f"the {key} in the file does not fit {env_id}'s spaces ({obs_space}, {act_space}); "
             f"give the environment it was trained on")
    net.load_state_dict(state)
    net.eval()
    if key == "actor":  # the deterministic policy: the tanh of the mean, rescaled to the bounds
        return lambda obs: net.deterministic(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()
    return lambda obs: net(torch.as_tensor(obs)[None].float()).argmax(1).item()  # greedy: epsilon 0


# ---- videos -----------------------------------------------------------------------------------------------------


def video_env(env, args, env_id):
    """env with every episode recorded into the video folder; checks that it renders and the folder is writable."""
    try:
        with warnings.catch_warnings():  # the env checker's first-render notes (MinAtar: no fps, float frames)
            warnings.simplefilter("ignore")
            env.reset(seed=args.seed)  # the first episode's reset seeds it again: this probe changes nothing
            frame = env.render()
    except Exception as error:
        fail(f"cannot render {env_id} ({first_line(error)}); headless MuJoCo needs MUJOCO_GL=egl or osmesa, "
             "MinAtar needs seaborn")
    if not isinstance(frame, np.ndarray) or frame.ndim != 3:
        fail(f"{env_id} does not render RGB frames (got {type(frame).__name__})")
    folder = args.video_dir or os.path.join(os.path.dirname(os.path.abspath(args.path)), "videos", "enjoy")
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as error:
        fail(f"cannot create the video folder {folder}: {first_line(error)}")
    if not os.access(folder, os.W_OK):
        fail(f"the video folder {folder} is not writable; pass --video-dir")
    prefix = f"{os.path.splitext(os.path.basename(args.path))[0]}-seed{args.seed}"  # model-seed1-episode-0.mp4
    try:
        with warnings.catch_warnings():  # "Overwriting existing videos": the same command writes the same files
            warnings.simplefilter("ignore")
            env = record_video(env, folder, lambda _: True, prefix)
    except gym.error.DependencyNotInstalled as error:
        fail(f"--capture-video needs moviepy (pip install -r requirements.txt): {first_line(error)}")
    return env, folder, [os.path.join(folder, f"{prefix}-episode-{i}.mp4") for i in range(args.episodes)]


if __name__ == "__main__":
    signal.signal(signal.SIGINT, lambda *_: fail("interrupted (Ctrl-C): no result", code=130))  # one line, no traceback
    args = parse_flags(Args)
    if not 0 < args.episodes <= 10**6:
        fail(f"--episodes must be in [1, 10**6], got {args.episodes}")
    if not 0 <= args.seed < 2**32 or not 0 <= args.threads <= 1024:  # NumPy's seeds; torch takes a C int
        fail(f"--seed must be in [0, 2**32) and --threads in [0, 1024], got {args.seed} and {args.threads}")
    if args.capture_video and sys.platform.startswith("linux"):
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless MuJoCo rendering; read when mujoco is first imported
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame's rgb_array rendering (Pendulum, CartPole)
    data = load_model(args.path)
    key = "actor" if data["script"] in SAC_SCRIPTS else "q_network"
    env_id = args.env_id or data["args"]["env_id"]
    env = make_env(env_id, args.capture_video)
    policy = make_policy(data, key, env, env_id)
    videos = []
    if args.capture_video:
        env, folder, videos = video_env(env, args, env_id)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    returns, lengths = [], []
    try:
        for episode in range(args.episodes):
            obs, _ = env.reset(seed=args.seed if episode == 0 else None)
            done, episodic_return, episodic_length = False, 0.0, 0
            while not done:
                with torch.no_grad():
                    action = policy(obs)
                obs, reward, terminated, truncated, _ = env.step(action)
                episodic_return, episodic_length = episodic_return + float(reward), episodic_length + 1
                done = terminated or truncated
            returns.append(episodic_return)
            lengths.append(episodic_length)
    finally:
        env.close()  # RecordVideo writes the last episode's MP4 on close
    if not np.all(np.isfinite(returns)):
        fail(f"non-finite returns {returns}", code=1)

    print(f"{env_id} ({data['script']}, {args.path}): {args.episodes} episodes, seed {args.seed}: "
          f"mean return {np.mean(returns):.4f}, std {np.std(returns):.4f}; "
          f"returns {' '.join(f'{r:.4f}' for r in returns)}; lengths {' '.join(map(str, lengths))}")
    if args.capture_video:
        written = [path for path in videos if os.path.isfile(path)]
        print(f"videos: {len(written)} MP4s in {folder} ({', '.join(os.path.basename(p) for p in written)})")
