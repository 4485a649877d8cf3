"""DQN + DouBel: the FQE loss of DQN plus lam times the Bellman residual of the current network, head detached.

"Why not both? Combining Bellman losses in deep reinforcement learning", App. A.4 (the method: Sec. 4, Alg. 2).
The residual trains the features phi_theta through both Q(s,a) and max_a' Q(s',a'), never the head (w, b).
`diff -u dqn.py dqn_doubel.py` shows what DouBel adds and nothing else.

    python dqn_doubel.py --env-id MinAtar/Breakout-v1   # also Asterix, Freeway, Seaquest, SpaceInvaders; LunarLander-v3
    python dqn_doubel.py --resume runs/<run>            # continue a stopped run exactly, from its checkpoint
"""

import contextlib
import hashlib
import importlib.util
import io
import logging
import math
import os
import random
import signal
import sys
import time
import warnings
from dataclasses import dataclass, fields
from typing import NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams


@dataclass
class Args:
    """Flags of this script. Run folders, TensorBoard tags, checkpoints and exit codes: docs/conventions.md"""
    env_id: str = "MinAtar/Breakout-v1"
    """the Gymnasium id of a discrete-action environment (MinAtar/<Game>-v1, LunarLander-v3, CartPole-v1)"""
    seed: int = 1
    """seed of Python, NumPy, torch and the environment"""
    total_timesteps: int = 1_000_000
    """environment steps in the whole run"""
    buffer_size: int = 1_000_000
    """replay buffer capacity"""
    gamma: float = 0.99
    """discount factor"""
    target_every: int = 1
    """copy the Q-network into the target network every N gradient steps (the paper: 1)"""
    lam: float = 0.2
    """weight of the DouBel residual (App. A.4: 0.2 was best of 0.05, 0.1, 0.2)"""
    batch_size: int = 256
    """minibatch size of each gradient step (Table 4 gives none; 256 as in the SAC experiments, Table 3)"""
    learning_starts: int = 10_000
    """environment steps before the first gradient step"""
    train_frequency: int = 1
    """one gradient step every N environment steps"""
    learning_rate: float = 3e-4
    """Adam learning rate"""
    start_e: float = 1.0
    """exploration epsilon at the first step"""
    end_e: float = 0.05
    """exploration epsilon at the end of the decay, kept until the end"""
    exploration_fraction: float = 0.1
    """fraction of --total-timesteps over which epsilon decays linearly from --start-e to --end-e"""
    eval_every: int = 10_000
    """evaluate the greedy policy (epsilon 0) every N environment steps (0: never)"""
    eval_episodes: int = 10
    """episodes per evaluation"""
    log_every: int = 1_000
    """write the losses to TensorBoard every N environment steps"""
    # --- the run's machinery: nothing below changes what a run computes ---
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment, part of the run folder's name"""
    cuda: bool = True
    """use CUDA when it is available"""
    threads: int = 1
    """torch CPU threads (0: torch's default, all cores); 1 keeps a run fast when other jobs share the cores"""
    save_model: bool = False
    """save the Q-network to runs/<run_name>/model.pt at the end, at each checkpoint and on SIGINT/SIGTERM/SIGUSR2"""
    capture_video: bool = False
    """record the first episode of each evaluation as an MP4 in runs/<run_name>/videos/"""
    checkpoint_every: int = 50_000
    """write runs/<run_name>/checkpoint.pt every N env steps, at the end and on SIGINT/SIGTERM/SIGUSR2 (0: never)"""
    resume: str | None = None
    """continue the run in this folder (runs/<run_name>) from its checkpoint.pt, exactly, with its stored flags"""
    track: bool = False
    """log the run to Weights & Biases too (pip install wandb): its TensorBoard scalars, flags and videos"""
    wandb_project_name: str = "doubel"
    """the W&B project of --track"""
    wandb_entity: str | None = None
    """the W&B entity (user or team) of --track; default: your W&B default entity"""


def check_args(args):
    """This script's own flags and the environment it needs (check_common: the checks every script shares)."""
    check_common(args)
    if args.target_every < 1:
        fail(f"--target-every must be >= 1 (gradient steps between target copies), got {args.target_every}")
    if args.lam < 0:
        fail(f"--lam must be >= 0, got {args.lam}")
    if args.train_frequency <= 0:
        fail(f"--train-frequency must be > 0, got {args.train_frequency}")
    if not (0.0 <= args.end_e <= 1.0 and 0.0 <= args.start_e <= 1.0 and 0.0 < args.exploration_fraction <= 1.0):
        fail("--start-e and --end-e must be in [0, 1], --exploration-fraction in (0, 1]")
    if args.capture_video and args.env_id.startswith("MinAtar/") and importlib.util.find_spec("seaborn") is None:
        fail("--capture-video of a MinAtar game needs seaborn, which MinAtar renders with: pip install seaborn")
    env = open_env(make_env, args.env_id)
    if not isinstance(env.action_space, gym.spaces.Discrete):
        fail(f"DQN needs a discrete (Discrete) action space; {args.env_id} has {env.action_space}")
    if not isinstance(env.observation_space, gym.spaces.Box):
        fail(f"DQN here needs a Box observation space; {args.env_id} has {env.observation_space}")
    return env


def make_env(env_id, render=False):
    """One environment: the training one, or the evaluation one (which renders frames for --capture-video)."""
    if env_id.startswith("MinAtar/"):  # their package registers them; importing it takes seconds, so only for them
        register_minatar()
    return gym.make(env_id, render_mode="rgb_array") if render else gym.make(env_id)


def register_minatar():
    """Register MinAtar/<Game>-v0 and -v1 (minimal action sets) with Gymnasium."""
    logging.disable(logging.WARNING)  # minatar warns on import when seaborn, needed only to render, is missing
    import minatar.gym

    logging.disable(logging.NOTSET)
    if "MinAtar/Breakout-v1" not in gym.registry:  # once per process
        minatar.gym.register_envs()


def mlp(sizes):
    """Linear layers with ReLU between them, and after the last one."""
    return nn.Sequential(*[m for i, o in zip(sizes[:-1], sizes[1:]) for m in (nn.Linear(i, o), nn.ReLU())])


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


class Batch(NamedTuple):
    observations: torch.Tensor
    actions: torch.Tensor
    next_observations: torch.Tensor
    rewards: torch.Tensor
    dones: torch.Tensor  # 1 only where s' is terminal: truncation by a time limit still bootstraps


class ReplayBuffer:
    """A ring buffer of transitions (s, a, r, s', d) on `device`; observations keep their dtype (MinAtar: bool)."""

    def __init__(self, size, obs_shape, obs_dtype, device):
        self.size, self.pos, self.full, self.device = size, 0, False, device
        dtype = torch.bool if obs_dtype == np.bool_ else torch.float32
        self.observations = torch.zeros((size, *obs_shape), dtype=dtype, device=device)
        self.next_observations = torch.zeros((size, *obs_shape), dtype=dtype, device=device)
        self.actions = torch.zeros(size, dtype=torch.long, device=device)
        self.rewards = torch.zeros(size, device=device)
        self.dones = torch.zeros(size, device=device)

    def add(self, obs, next_obs, action, reward, terminated):
        i = self.pos
        self.observations[i] = torch.as_tensor(obs, device=self.device)
        self.next_observations[i] = torch.as_tensor(next_obs, device=self.device)
        self.actions[i] = int(action)
        self.rewards[i] = float(reward)
        self.dones[i] = float(terminated)
        self.pos = (i + 1) % self.size
        self.full = self.full or self.pos == 0

    def __len__(self):
        return self.size if self.full else self.pos

    def sample(self, batch_size):
        """A uniform minibatch, observations cast to float32."""
        idx = torch.randint(0, len(self), (batch_size,), device=self.device)
        return Batch(self.observations[idx].float(), self.actions[idx], self.next_observations[idx].float(),
                     self.rewards[idx], self.dones[idx])


def dqn_loss(q_network, target_network, data, gamma, lam):
    """The FQE loss of DQN, (Q(s,a) - T)^2, plus lam R^2 (Alg. 2). Returns (the loss, the scalars to log)."""
    with torch.no_grad():
        # T = r + gamma (1-d) max_a' Qtarg(s', a')
        target = data.rewards + gamma * (1 - data.dones) * target_network(data.next_observations).max(1).values
    feat_sa = q_network.features(data.observations)  # phi_theta(s)
    feat_next = q_network.features(data.next_observations)  # phi_theta(s'), with a graph: R^2 differentiates it
    q_sa = q_network.head(feat_sa).gather(1, data.actions[:, None]).view(-1)  # phi_theta(s) . w_a + b_a
    qf_loss = F.mse_loss(q_sa, target)
    # DouBel (Alg. 2, line 2): R = r + gamma (1-d) max_a' Qm(s',a') - Qm(s,a), where Qm reads the features with the
    # head detached, so R^2 trains theta through both Q(s,a) and max_a' Q(s',a'); (w, b) is learned by FQE alone
    w, b = q_network.head.weight.detach(), q_network.head.bias.detach()
    qm_sa = F.linear(feat_sa, w, b).gather(1, data.actions[:, None]).view(-1)  # Qm(s, a)
    qm_next = F.linear(feat_next, w, b).max(1).values  # max_a' Qm(s', a')
    residual = data.rewards + gamma * (1 - data.dones) * qm_next - qm_sa
    doubel_loss = lam * residual.pow(2).mean()
    return qf_loss + doubel_loss, {
        "losses/qf_loss": qf_loss,
        "losses/doubel_loss": doubel_loss,
        "losses/qf_values": q_sa.mean(),
    }


@torch.no_grad()
def bellman_error(q_network, data, gamma):
    """Mean squared Bellman residual of the current network on a batch, (r + gamma (1-d) max_a' Q(s',a') - Q(s,a))^2."""
    q_next = q_network(data.next_observations).max(1).values
    q_sa = q_network(data.observations).gather(1, data.actions[:, None]).view(-1)
    return (data.rewards + gamma * (1 - data.dones) * q_next - q_sa).pow(2).mean()


def linear_schedule(start_e, end_e, duration, t):
    """Epsilon at step t: from start_e down to end_e over `duration` steps, then end_e."""
    return max(end_e, start_e + (end_e - start_e) * t / duration)


def evaluate(q_network, env, episodes, device):
    """Mean undiscounted return of the greedy policy (epsilon 0) over `episodes` episodes."""
    returns = []
    for _ in range(episodes):
        obs, _ = env.reset()
        done, episodic_return = False, 0.0
        while not done:
            with torch.no_grad():
                action = q_network(torch.as_tensor(obs, device=device)[None].float()).argmax(1)
            obs, reward, terminated, truncated, _ = env.step(action.item())
            episodic_return += float(reward)
            done = terminated or truncated
        returns.append(episodic_return)
    return float(np.mean(returns))


def main():
    with Run(Args, check_args, make_env) as run:  # the flags, checked; seeds; the training and evaluation envs
        args, env, device = run.args, run.env, run.device
        obs_dim, n_actions = int(np.prod(env.observation_space.shape)), int(env.action_space.n)
        obs_bytes = obs_dim * (1 if env.observation_space.dtype == np.bool_ else 4)
        check_memory(args.buffer_size * (2 * obs_bytes + 8 + 4 + 4), device)  # the replay buffer (MinAtar: bool)

        q_network = QNetwork(obs_dim, n_actions).to(device)
        target_network = QNetwork(obs_dim, n_actions).to(device)
        target_network.load_state_dict(q_network.state_dict())
        fused = device.type in ("cpu", "cuda")  # one fused kernel per optimizer step instead of one per tensor
        optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=fused)
        rb = ReplayBuffer(args.buffer_size, env.observation_space.shape, env.observation_space.dtype, device)

        def update(data):
            """One gradient step of the Q-network."""
            loss, info = dqn_loss(q_network, target_network, data, args.gamma, args.lam)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            return info

        # a new run's first reset, or a resumed one's checkpoint: these networks and optimizers and the buffer
        # (model.pt, with --save-model: the network a policy needs, model_keys)
        nets = {"q_network": q_network, "target_network": target_network}
        obs = run.start(rb, nets, {"optimizer": optimizer}, model_keys=("q_network",))
        writer = run.writer
        for global_step in run.steps():
            epsilon = linear_schedule(args.start_e, args.end_e, args.exploration_fraction * args.total_timesteps,
                                      global_step)
            if random.random() < epsilon:
                action = env.action_space.sample()
            else:
                with torch.no_grad():
                    q_values = q_network(torch.as_tensor(obs, device=device)[None].float())
                action = q_values.argmax(1).item()  # the environment needs the action on the host

            next_obs, reward, terminated, truncated, infos = env.step(action)
            # s' is the real next observation even when the episode is truncated; d = 1 only on termination
            rb.add(obs, next_obs, action, reward, terminated)
            obs = next_obs
            if terminated or truncated:
                # a manual reset: no transition that crosses two episodes ever reaches the buffer
                writer.add_scalar("charts/episodic_return", infos["episode"]["r"], global_step)
                writer.add_scalar("charts/episodic_length", infos["episode"]["l"], global_step)
                obs, _ = env.reset()

            if global_step >= args.learning_starts and global_step % args.train_frequency == 0:
                data = rb.sample(args.batch_size)
                info = update(data)
                gradient_steps = (global_step - args.learning_starts) // args.train_frequency + 1
                if gradient_steps % args.target_every == 0:  # hard copy every target_every gradient steps
                    with torch.no_grad():
                        for param, target_param in zip(q_network.parameters(), target_network.parameters()):
                            target_param.copy_(param)
                if global_step % args.log_every == 0:
                    info["losses/bellman_error"] = bellman_error(q_network, data, args.gamma)
                    run.log(info, global_step)  # reads the values back; a diverged run stops before it logs a NaN

            if args.eval_every > 0 and global_step % args.eval_every == 0:
                eval_return = evaluate(q_network, run.eval_env, args.eval_episodes, device)
                writer.add_scalar("eval/episodic_return", eval_return, global_step)
                print(f"step={global_step} eval_return={eval_return:.1f}", flush=True)


# ---------------------------------------------------------------------------------------------------------------------
# --- machinery: flags, guards, run folder, TensorBoard, signals, divergence, checkpoint and exact resume --------------
# Identical in sac.py, sac_doubel.py, sac_doubel_nb.py, sac_bc.py, dqn.py and dqn_doubel.py. A student can skip it: the
# algorithm above reaches it through `Run` (start, steps, log) and the `Recorder` that wraps the training environment.

DIVERGED = 3  # exit code of a run whose values stopped being finite (2: bad input; 130/140/143: SIGINT/SIGUSR2/SIGTERM)
UNWRITABLE = 4  # exit code of a run that could not write its outputs (a folder made read-only, a full disk)
BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones")
NOTED = set()


class Diverged(Exception):
    """A non-finite value: the run stops, keeps its logs and its last good checkpoint, and exits with DIVERGED."""


class Run:
    """One training run. `Run(Args, check_args, make_env)` parses and checks the flags (those stored in the checkpoint
    with --resume), seeds Python, NumPy and torch, and makes both environments; `start` creates the run folder, or
    restores the checkpoint, and the TensorBoard writer; `steps` yields the environment steps and, after each, logs
    the throughput, saves on schedule and stops on a signal; `log` writes losses, refusing non-finite ones. Used as
    `with Run(...) as run:` it closes the log and the environments whatever happens, and exits DIVERGED on Diverged."""

    def __init__(self, args_cls, check_args, make_env):
        args = parse_flags(args_cls)
        self.ckpt = load_checkpoint(args.resume, args_cls) if args.resume is not None else None
        self.args = args = resume_args(args_cls, self.ckpt, args.resume) if self.ckpt is not None else args
        self.lock = lock_run_dir(args.resume) if args.resume is not None else None  # one writer per run folder
        if args.capture_video:
            os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo renders headless; before the first MuJoCo env is made
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame's rgb_array frames (CartPole, LunarLander)
        env = check_args(args)
        random.seed(args.seed)
        np.random.seed(args.seed)
        torch.manual_seed(args.seed)
        if args.threads > 0:
            torch.set_num_threads(args.threads)
        self.device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
        env.action_space.seed(args.seed)
        self.env = Recorder(env)
        self.eval_env = open_env(make_env, args.env_id, render=args.capture_video)
        self.eval_env.reset(seed=args.seed + 10_000)
        self.eval_env.action_space.seed(args.seed + 10_000)  # never sampled; seeded so that a checkpoint is repeatable
        self.writer, self.handlers, self.stop, self.step, self.uploaded = None, {}, [], 0, set()

    def start(self, rb, nets, optimizers, model_keys):
        """Create the run folder and reset the environment, or restore the checkpoint (networks and targets,
        optimizers, replay buffer, generators, the episode in progress); returns the first observation."""
        args, ckpt = self.args, self.ckpt
        self.rb, self.nets, self.optimizers, self.model_keys = rb, nets, optimizers, model_keys
        self.run_dir = args.resume or make_run_dir(
            f"{args.env_id.replace('/', '-')}__{args.exp_name}__{args.seed}__{int(time.time())}")
        self.lock = self.lock or lock_run_dir(self.run_dir)
        if ckpt is not None:  # before anything is loaded or written (W&B, videos)
            check_fits(ckpt, nets, optimizers, rb, self.env, self.eval_env, args.resume)
        if args.track:  # before the TensorBoard writer, which W&B then mirrors
            start_wandb(args, self.run_dir)
        if args.capture_video:  # recording renders only: it draws from no generator and does not change the training
            self.eval_env = gym.wrappers.RecordVideo(self.eval_env, f"{self.run_dir}/videos", disable_logger=True,
                                                     episode_trigger=lambda episode: episode % args.eval_episodes == 0)
        if ckpt is None:
            obs = self.env.reset(seed=args.seed)[0]
        else:
            obs = restore(ckpt, nets, optimizers, rb, self.env, self.eval_env)
            self.step = ckpt["loop"]["global_step"]
        self.start_step = self.step
        # SIGTERM (a cluster's preemption), SIGUSR2 (SLURM's warning before the time limit, as submitit asks for it)
        # or SIGINT: finish the step, save, exit 128 + the signal (143 / 140 / 130)
        self.handlers = {s: signal.signal(s, self.on_signal) for s in (signal.SIGTERM, signal.SIGUSR2, signal.SIGINT)}
        self.writer = SummaryWriter(self.run_dir, flush_secs=10, purge_step=self.step + 1 if ckpt is not None else None)
        if ckpt is None:
            log_flags(self.writer, {**vars(args), "device": str(self.device)})
        print(f"run: {self.run_dir} (device {self.device}, {torch.get_num_threads()} threads)"
              + (f", resumed at step {self.step}" if ckpt is not None else ""))
        return obs

    def steps(self):
        """global_step = start + 1, ..., --total-timesteps; after each step's body: throughput, checkpoint, signal."""
        args = self.args
        window_step, window_time = self.step, time.time()
        for global_step in range(self.start_step + 1, args.total_timesteps + 1):
            self.step = global_step
            if args.capture_video:
                self.eval_env.name_prefix = f"step{global_step}"
            yield global_step
            if global_step % args.log_every == 0:  # throughput of the last window, not since the start
                upload_videos(self)
                sps = int((global_step - window_step) / (time.time() - window_time))
                window_step, window_time = global_step, time.time()
                self.writer.add_scalar("charts/SPS", sps, global_step)
                if global_step % (5 * args.log_every) == 0:
                    left = int((args.total_timesteps - global_step) / max(sps, 1))  # at the last window's rate
                    print(f"step={global_step} ({global_step / args.total_timesteps:.0%}) return="
                          f"{self.env.last_return:.1f} SPS={sps} left={left // 3600}h{left % 3600 // 60:02d}m",
                          flush=True)
            if self.stop or (args.checkpoint_every > 0 and global_step % args.checkpoint_every == 0):
                self.save(checkpoint=args.checkpoint_every > 0)
            if self.stop:
                print(f"stopped by signal {self.stop[0]} at step {global_step}" + (
                    f"; resume with --resume {self.run_dir}" if args.checkpoint_every > 0 else ""), flush=True)
                sys.exit(128 + self.stop[0])
        self.save(checkpoint=args.checkpoint_every > 0 and self.step % args.checkpoint_every != 0)
        if args.save_model:
            print(f"model saved to {self.run_dir}/model.pt")

    def log(self, info, step):
        """Write {tag: tensor} to TensorBoard: the only steps that read values back from the device. A diverged run
        stops here, before it logs a NaN."""
        values = {tag: value.item() for tag, value in info.items()}
        check_finite(values)
        for tag, value in values.items():
            self.writer.add_scalar(tag, value, step)

    def save(self, checkpoint):
        """checkpoint.pt (if asked) and, with --save-model, model.pt, both atomically; never from NaN parameters."""
        self.writer.flush()  # everything logged up to this step is on disk before the checkpoint that resumes after it
        rec = self.env
        loop = {"global_step": self.step, "episodic_return": rec.episodic_return,
                "episodic_length": rec.episodic_length, "last_return": rec.last_return}
        if checkpoint:
            save_checkpoint(f"{self.run_dir}/checkpoint.pt", self.args, self.nets, self.optimizers, self.rb, loop,
                            rec.episode, rec.obs, rec.env, self.eval_env)
        if self.args.save_model:
            check_finite({f"{k}'s parameters": torch.cat([p.reshape(-1) for p in self.nets[k].parameters()])
                          for k in self.model_keys})
            save_atomic({"script": os.path.basename(__file__), "args": vars(self.args),
                         **{k: self.nets[k].state_dict() for k in self.model_keys}}, f"{self.run_dir}/model.pt")

    def on_signal(self, signum, _):
        """Only a second Ctrl-C exits at once: a repeated SIGTERM or SIGUSR2 (a scheduler or a process group signals
        every process) must not cut the save short."""
        if not self.stop:
            self.stop.append(signum)
            os.write(2, b"stopping after this step, saving first (a second Ctrl-C quits at once, unsaved)\n")
        elif signum == signal.SIGINT:
            os.write(2, b"quit unsaved: the run keeps its last periodic checkpoint\n")
            sys.exit(130)

    def __enter__(self):
        return self

    def __exit__(self, kind, error, traceback):
        """An interrupted run keeps everything it has logged; a diverged one also its last good checkpoint."""
        if self.writer is not None:
            self.writer.close()
        self.env.close()
        self.eval_env.close()  # writes the video of an evaluation that ended the run
        if self.args.track and self.writer is not None:
            import wandb

            upload_videos(self)
            wandb.finish(exit_code=0 if kind is None else 1)
        for s, handler in self.handlers.items():  # a stopping run ignores a repeated SIGTERM / SIGUSR2 until it exits
            signal.signal(s, signal.SIG_IGN if self.stop and s != signal.SIGINT else handler)
        if kind is not None and issubclass(kind, Diverged):
            print(f"{os.path.basename(__file__)}: error: diverged at step {self.step}: {error}", file=sys.stderr)
            sys.exit(DIVERGED)
        if kind is not None and issubclass(kind, OSError):  # e.g. from save_atomic: the last good files stay
            what = f"{error.filename}: {error.strerror}" if error.filename else str(error)
            print(f"{os.path.basename(__file__)}: error: cannot write at step {self.step}: {what}; the last good "
                  "checkpoint is kept", file=sys.stderr)
            sys.exit(UNWRITABLE)


class Recorder(gym.Wrapper):
    """The training environment, recording what replays the episode in progress on resume (the generators' states
    before its reset, the reset's seed, MinAtar's sticky action, which carries over from the last episode, and the
    actions since) and its return and length, given in info["episode"] when it ends (as RecordEpisodeStatistics)."""

    def __init__(self, env):
        super().__init__(env)
        self.episode, self.episodic_return, self.episodic_length, self.last_return = {}, 0.0, 0, float("nan")

    def reset(self, *, seed=None, options=None):
        sticky = getattr(getattr(self.env.unwrapped, "game", None), "last_action", None)
        self.episode = {"rngs": {k: get_rng(r) for k, r in env_rngs(self.env).items()}, "seed": seed, "sticky": sticky,
                        "actions": []}
        self.episodic_return, self.episodic_length = 0.0, 0
        self.obs, info = self.env.reset(seed=seed)
        return self.obs, info

    def step(self, action):
        self.obs, reward, terminated, truncated, info = self.env.step(action)
        self.episode["actions"].append(action)
        self.episodic_return, self.episodic_length = self.episodic_return + float(reward), self.episodic_length + 1
        if terminated or truncated:
            self.last_return = self.episodic_return
            info = {**info, "episode": {"r": self.episodic_return, "l": self.episodic_length}}
        return self.obs, reward, terminated, truncated, info


def fail(message):
    """Bad input: one line on stderr and exit code 2, before any work is done."""
    print(f"{os.path.basename(__file__)}: error: {message}", file=sys.stderr)
    sys.exit(2)


def parse_flags(cls, **kwargs):
    """tyro.cli, with a flag it cannot parse as one line and exit 2 like all bad input (tyro would draw a box)."""
    if any(a in ("-h", "--help") for a in sys.argv[1:]):
        return tyro.cli(cls, **kwargs)
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            flags = tyro.cli(cls, **kwargs)
    except SystemExit as e:
        if not e.code:
            raise
        rows = [line.strip(" │╭╮╰╯─|+") for line in captured.getvalue().splitlines()]  # a box, or its ASCII form
        rule = [not row.strip("-") for row in rows]  # empty, or the box's ASCII rule
        text = [i for i, r in enumerate(rule) if not r]  # title, message lines (wrapped), helptext lines
        start = text[1] if len(text) > 1 else len(rows)
        end = next((i for i in range(start, len(rows)) if rule[i]), len(rows))  # the message ends at a rule
        fail(f"{' '.join(rows[start:end]) or 'cannot parse the command line'} (see --help)")
    sys.stderr.write(captured.getvalue())
    return flags


def check_common(args):
    """The checks every script shares: finite floats, gamma, learning rate, seed, run name, checkpoint cadence."""
    for name, value in vars(args).items():
        if isinstance(value, float) and not math.isfinite(value):
            fail(f"--{name.replace('_', '-')} must be finite, got {value}")
    if not 0.0 <= args.gamma <= 1.0 or not args.learning_rate > 0:
        fail(f"--gamma must be in [0, 1] and --learning-rate > 0, got {args.gamma} and {args.learning_rate}")
    if not 0 <= args.seed < 2**32:
        fail(f"--seed must be in [0, 2**32), got {args.seed}")
    if not args.exp_name or args.exp_name in (".", "..") or any(c in args.exp_name for c in "/\\" + os.sep):
        fail(f"--exp-name must be a plain folder name (no path separators), got '{args.exp_name}'")
    if args.checkpoint_every < 0:
        fail(f"--checkpoint-every must be >= 0 (0: no checkpoints), got {args.checkpoint_every}")
    if args.track:
        try:
            import wandb  # noqa: F401
        except ImportError:
            fail("--track logs to Weights & Biases, which is not installed: pip install wandb")
    for name in ("total_timesteps", "buffer_size", "batch_size", "eval_episodes", "log_every"):
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if args.learning_starts < 1 or args.eval_every < 0 or not 0 <= args.threads <= 1024:
        fail("--learning-starts must be >= 1, --eval-every >= 0 and --threads in [0, 1024]")
    for name, value in vars(args).items():  # sizes and counts: torch and NumPy take 64-bit integers at most
        if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 2**62:
            fail(f"--{name.replace('_', '-')} is too large, got {value}")


def open_env(make_env, env_id, **kwargs):
    """make_env(env_id); an id that cannot be made is one line and exit 2; Gymnasium's "out of date" warning a note."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            env = make_env(env_id, **kwargs)
        except Exception as e:  # e.g. Hopper-v3 (mujoco-py), Pusher-v4 (mujoco<3), phys2d/* (jax), GymV26 (shimmy)
            if env_id not in gym.registry:
                fail(f"unknown environment '{env_id}' (not in Gymnasium's registry)")
            fail(f"cannot make environment '{env_id}': {type(e).__name__}: {(str(e).splitlines() or [''])[0]}")
    for w in caught:
        if "is out of date" not in str(w.message):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        elif env_id not in NOTED:
            NOTED.add(env_id)
            print(f"note: {env_id} is out of date in Gymnasium {gym.__version__} (a newer version exists); "
                  "kept because the paper used it")
    return env


def check_memory(nbytes, device):
    """Refuse a replay buffer that cannot fit in the memory available now (stable-baselines3 warns likewise)."""
    if device.type == "cuda":
        available = torch.cuda.mem_get_info(device)[0]
    else:
        try:
            with open("/proc/meminfo") as f:
                available = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
        except (OSError, StopIteration, ValueError):
            return  # no /proc/meminfo (not Linux): no check
    if nbytes > available:
        fail(f"the replay buffer needs {nbytes / 2**30:.2f} GiB but {available / 2**30:.2f} GiB of {device.type} "
             "memory is available; lower --buffer-size")


def make_run_dir(run_name):
    """Create runs/<run_name>, else runs/<run_name>_1, _2, ...: two runs started in the same second never share one."""
    for i in range(10_000):
        path = os.path.join("runs", run_name if i == 0 else f"{run_name}_{i}")
        try:
            os.makedirs(path)
            return path
        except FileExistsError:
            continue
        except OSError as e:
            fail(f"cannot create the run folder {path}: {e.strerror}")
    fail(f"cannot create the run folder runs/{run_name}: 10000 folders of that name exist")


def lock_run_dir(run_dir):
    """One writer per run folder: an exclusive lock on <run_dir>/.lock, held until the process exits (the OS drops it
    when the process dies, so a killed run leaves no stale lock); a second writer is bad input, named by its pid."""
    try:
        import fcntl
    except ImportError:  # not POSIX (Windows): no lock
        return None
    try:
        f = open(os.path.join(run_dir, ".lock"), "a+")
    except OSError as e:
        fail(f"cannot write in the run folder {run_dir}: {e.strerror}")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        fail(f"{run_dir} is in use by process {f.read().strip() or '?'}: one run at a time writes to a run folder")
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


def start_wandb(args, run_dir):
    """--track, as CleanRL has it: a W&B run named after the run folder, the flags as its config, the TensorBoard
    scalars synced, the videos uploaded; --resume continues the same W&B run (its id comes from the folder's name)."""
    import wandb

    name = os.path.basename(os.path.normpath(run_dir))
    wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, name=name, config=vars(args),
               id=hashlib.sha1(name.encode()).hexdigest()[:16], resume="allow", sync_tensorboard=True,
               save_code=True)  # W&B's own files in ./wandb, as CleanRL's: inside the run folder it would sync itself


def upload_videos(run):
    """--track --capture-video: hand each MP4 the evaluations have written since the last call to W&B (its own
    monitor_gym expects Gymnasium 0.x's recorder, and a glob given to wandb.save only covers the files it finds)."""
    folder = os.path.join(run.run_dir, "videos")
    if not (run.args.track and run.args.capture_video and os.path.isdir(folder)):
        return
    import wandb

    for name in sorted(set(os.listdir(folder)) - run.uploaded):
        if name.endswith(".mp4"):
            run.uploaded.add(name)
            wandb.save(os.path.join(folder, name), base_path=run.run_dir, policy="now")


def log_flags(writer, flags):
    """The flags (and the device) as a text table and in the HPARAMS tab, in this run's own events."""
    table = "\n".join(f"|{key}|{value}|" for key, value in flags.items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
    flags = {k: v if isinstance(v, (bool, int, float, str)) else str(v) for k, v in flags.items()}
    for summary in hparams(flags, {"eval/episodic_return": 0.0, "charts/episodic_return": 0.0}):
        writer.file_writer.add_summary(summary)


def check_finite(values):
    """Raise Diverged naming the first non-finite value of {name: float or tensor}; tensors sync with the host."""
    for name, value in values.items():
        if not (math.isfinite(value) if isinstance(value, float) else bool(torch.isfinite(value).all())):
            raise Diverged(f"{name} is {value if isinstance(value, float) else 'not finite'}")


def plain(x):
    """NumPy arrays and scalars, tuples -> lists and numbers: what torch.load(weights_only=True) reads back."""
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    return x.tolist() if isinstance(x, (np.ndarray, np.generic)) else x


def get_rng(rng):
    return rng.get_state(legacy=False) if isinstance(rng, np.random.RandomState) else rng.bit_generator.state


def set_rng(rng, state):
    if isinstance(rng, np.random.RandomState):
        rng.set_state(state)
    else:
        rng.bit_generator.state = state


def env_rngs(env):
    """The environment's own generators: Gymnasium's np_random and its action space's (MinAtar: game.random too)."""
    rngs = {"np_random": env.unwrapped.np_random, "action_space": env.action_space.np_random}
    if isinstance(getattr(getattr(env.unwrapped, "game", None), "random", None), np.random.RandomState):
        rngs["game.random"] = env.unwrapped.game.random
    return rngs


def save_atomic(obj, path):
    """Write path.tmp, then rename it: a kill or a full disk never leaves a truncated file behind."""
    try:
        with open(path + ".tmp", "wb") as f:
            torch.save(obj, f)
    except RuntimeError as e:  # torch reports a write that failed (a full disk) as a RuntimeError
        raise OSError(f"{path}.tmp: {str(e).strip().splitlines()[-1]}") from e
    os.replace(path + ".tmp", path)


def save_checkpoint(path, args, nets, optimizers, rb, loop, episode, obs, env, eval_env):
    """Everything the run needs to continue exactly; tensors, numbers, strings, lists and dicts only."""
    for k, net in nets.items():  # never a checkpoint of non-finite parameters: the last good one stays
        check_finite({f"{k}'s parameters": torch.cat([p.reshape(-1) for p in net.parameters()])
                      if isinstance(net, nn.Module) else net})
    n = len(rb)
    save_atomic({
        "script": os.path.basename(__file__), "args": vars(args),
        **{k: net.state_dict() if isinstance(net, nn.Module) else net.detach() for k, net in nets.items()},
        "optimizers": {k: opt.state_dict() for k, opt in optimizers.items()},
        "replay_buffer": {"pos": rb.pos, "full": rb.full,  # the filled part only (a slice would save it all)
                          **{k: getattr(rb, k)[:n].clone() if n < rb.size else getattr(rb, k) for k in BUFFER_FIELDS}},
        "loop": loop,
        "episode": plain({**episode, "actions": np.array(episode["actions"]), "obs": np.asarray(obs)}),
        "env_rngs": plain({k: get_rng(r) for k, r in env_rngs(env).items()}),
        "eval_env_rngs": plain({k: get_rng(r) for k, r in env_rngs(eval_env).items()}),
        "rng": {"python": plain(random.getstate()), "numpy": plain(np.random.get_state(legacy=False)),
                "torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []},
    }, path)


def load_checkpoint(run_dir, args_cls):
    """The checkpoint of run_dir, checked; a missing, truncated, corrupt or foreign file is one line and exit 2."""
    path = os.path.join(run_dir, "checkpoint.pt")
    if not os.path.isfile(path):
        fail(f"--resume {run_dir}: no checkpoint.pt in it")
    try:
        with warnings.catch_warnings():  # torch warns of a foreign pickle protocol before it refuses the file
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        fail(f"--resume {run_dir}: checkpoint.pt cannot be read (truncated or corrupt?): {type(e).__name__}")
    keys = {"script", "args", "optimizers", "replay_buffer", "loop", "episode", "env_rngs", "eval_env_rngs", "rng"}
    if not isinstance(ckpt, dict) or not keys <= set(ckpt) or ckpt["script"] != os.path.basename(__file__):
        fail(f"--resume {run_dir}: checkpoint.pt was not written by {os.path.basename(__file__)}")
    check_checkpoint(ckpt, args_cls, run_dir)
    return ckpt


def unfit(run_dir, what):
    fail(f"--resume {run_dir}: checkpoint.pt is not a checkpoint {os.path.basename(__file__)} can resume: {what}")


def check_checkpoint(ckpt, args_cls, run_dir):
    """Every key and type that the restore reads and that needs no environment, checked before one is made: the
    flags' types, the loop's counters, the episode to replay, the replay buffer's fields and every generator state
    (set into a scratch generator of its kind, so that a state of the wrong shape fails here)."""
    kinds = {f.name: getattr(f.type, "__args__", (f.type,)) for f in fields(args_cls)}  # `float | None`: both
    if not isinstance(ckpt["args"], dict):
        unfit(run_dir, "its flags are not a dict")
    for key, value in ckpt["args"].items():
        if key in kinds and not any(type(value) is t or (t is float and type(value) is int) for t in kinds[key]):
            unfit(run_dir, f"its flag {key} is {value!r}, not of the flag's type")
    loop, episode, buffer, rng = ckpt["loop"], ckpt["episode"], ckpt["replay_buffer"], ckpt["rng"]
    number = (int, float)
    parts = {
        "loop": lambda: type(loop["global_step"]) is int and loop["global_step"] >= 0 and type(
            loop["episodic_length"]) is int and type(loop["episodic_return"]) in number and type(
            loop["last_return"]) in number,
        "episode": lambda: type(episode["actions"]) is list and all(
            type(a) in (int, float, list) for a in episode["actions"]) and type(episode["seed"]) in (int, type(None))
        and type(episode["sticky"]) in (int, type(None)) and type(episode["obs"]) in (int, float, list) and all(
            scratch_rng(state) for state in episode["rngs"].values()),
        "env_rngs": lambda: all(scratch_rng(state) for state in ckpt["env_rngs"].values()),
        "eval_env_rngs": lambda: all(scratch_rng(state) for state in ckpt["eval_env_rngs"].values()),
        "rng": lambda: scratch_rngs(rng),
        "replay_buffer": lambda: type(buffer["pos"]) is int and type(buffer["full"]) is bool and all(
            isinstance(buffer[k], torch.Tensor) and len(buffer[k]) == len(buffer["rewards"]) for k in BUFFER_FIELDS)
        and 0 <= buffer["pos"] <= len(buffer["rewards"]),
        "optimizers": lambda: all(type(o["state"]) is dict and type(o["param_groups"]) is list
                                  for o in ckpt["optimizers"].values()),
    }
    for part, fits in parts.items():
        try:
            ok = fits()
        except Exception:  # a missing key, a list where a dict belongs, a generator state of the wrong shape
            ok = False
        if not ok:
            unfit(run_dir, f"its {part} is not what this script writes")


def scratch_rngs(rng):
    """Whether the stored Python, NumPy and torch generator states fit scratch generators of their kinds."""
    random.Random().setstate((rng["python"][0], tuple(rng["python"][1]), rng["python"][2]))
    np.random.RandomState().set_state(rng["numpy"])
    torch.Generator().set_state(rng["torch"])
    return type(rng["cuda"]) is list


def scratch_rng(state):
    """Whether a stored NumPy generator state (Gymnasium's PCG64, MinAtar's MT19937) fits a generator of its kind."""
    if state["bit_generator"] == "MT19937":
        np.random.RandomState().set_state(state)
    else:
        np.random.PCG64().state = state
    return True


def check_fits(ckpt, nets, optimizers, rb, env, eval_env, run_dir):
    """The stored networks, optimizer states, replay buffer and generators against those these flags built, before
    anything is loaded or written: a network of another shape, a moment of Adam of another shape, a buffer of
    another width or capacity, a generator the environment does not have."""
    for k, net in nets.items():
        want = net.state_dict() if isinstance(net, nn.Module) else {"": net}
        got = ckpt.get(k) if isinstance(net, nn.Module) else {"": ckpt.get(k)}
        if not isinstance(got, dict) or set(got) != set(want) or any(
                not isinstance(got[n], torch.Tensor) or got[n].shape != t.shape or got[n].dtype != t.dtype
                for n, t in want.items()):
            unfit(run_dir, f"its {k} is not the network these flags build")
    for k, opt in optimizers.items():
        params = [p for group in opt.param_groups for p in group["params"]]
        stored = ckpt["optimizers"].get(k)
        try:
            ok = [len(g["params"]) for g in stored["param_groups"]] == [len(g["params"]) for g in opt.param_groups]
            ok = ok and all(0 <= i < len(params) and all(isinstance(t, torch.Tensor) and t.shape in (
                params[i].shape, ()) for t in s.values()) for i, s in stored["state"].items())
        except Exception:
            ok = False
        if not ok:
            unfit(run_dir, f"its {k} is not the state of these flags' optimizer")
    buffer = ckpt["replay_buffer"]
    for k in BUFFER_FIELDS:
        mine = getattr(rb, k)
        if buffer[k].shape[1:] != mine.shape[1:] or buffer[k].dtype != mine.dtype or len(buffer[k]) > rb.size or (
                buffer["full"] and len(buffer[k]) != rb.size) or buffer["pos"] >= rb.size:
            unfit(run_dir, f"its replay buffer's {k} do not fit the buffer these flags build")
    for name, stored, rngs in (("env_rngs", ckpt["env_rngs"], env_rngs(env)), ("episode's generators",
                               ckpt["episode"]["rngs"], env_rngs(env)), ("eval_env_rngs", ckpt["eval_env_rngs"],
                               env_rngs(eval_env))):
        if set(stored) != set(rngs) or any(get_rng(r)["bit_generator"] != stored[k]["bit_generator"]
                                           for k, r in rngs.items()):
            unfit(run_dir, f"its {name} are not those of {env.spec.id}")


def resume_args(args_cls, ckpt, run_dir):
    """The stored flags; the command line may repeat them, but a flag that contradicts them is bad input."""
    try:
        stored = args_cls(**dict(ckpt["args"], resume=run_dir))
    except TypeError:
        fail(f"--resume {run_dir}: checkpoint.pt has flags this {os.path.basename(__file__)} does not know")
    args = parse_flags(args_cls, default=stored)  # the command line parsed again, over the stored flags
    for key, value in vars(args).items():
        if value != getattr(stored, key):
            fail(f"--{key.replace('_', '-')} {value} contradicts the run being resumed ({getattr(stored, key)})")
    if ckpt["loop"]["global_step"] >= args.total_timesteps:
        fail(f"--resume {run_dir}: the run is finished (step {ckpt['loop']['global_step']} of {args.total_timesteps})")
    if not os.access(run_dir, os.W_OK):
        fail(f"--resume {run_dir}: the folder is not writable")
    return args


def restore(ckpt, nets, optimizers, rb, recorder, eval_env):
    """Load a checkpoint into a freshly built run; replay the episode in progress; returns its observation."""
    try:
        with torch.no_grad():
            for k, net in nets.items():
                if isinstance(net, nn.Module):
                    net.load_state_dict(ckpt[k])
                else:
                    net.copy_(ckpt[k])
        for k, opt in optimizers.items():
            opt.load_state_dict(ckpt["optimizers"][k])
        buffer = ckpt["replay_buffer"]
        for k in BUFFER_FIELDS:
            getattr(rb, k)[: len(buffer[k])] = buffer[k]
        rb.pos, rb.full = buffer["pos"], buffer["full"]
    except (KeyError, RuntimeError, ValueError, TypeError) as e:
        fail(f"--resume: checkpoint.pt does not match the networks these flags build: {type(e).__name__}: "
             + " ".join(str(e).split()))
    # The observation alone does not determine a MuJoCo state: replay the episode from its reset instead (same
    # generator states, same seed, same actions) and check that it reaches the stored observation bit for bit
    stored, env = ckpt["episode"], recorder.env
    env.reset(seed=ckpt["args"]["seed"])  # first as the run did: generators an env shares (MinAtar) are shared again
    for k, rng in env_rngs(env).items():
        set_rng(rng, stored["rngs"][k])
    if stored["sticky"] is not None:
        env.unwrapped.game.last_action = stored["sticky"]
    try:
        obs = env.reset(seed=stored["seed"])[0]
        for action in stored["actions"]:
            obs = env.step(np.asarray(action, dtype=env.action_space.dtype) if isinstance(action, list) else action)[0]
        target = np.asarray(stored["obs"], dtype=np.asarray(obs).dtype)
    except Exception as e:  # an action of another shape or outside the action space
        fail(f"--resume: checkpoint.pt's episode cannot be replayed in {env.spec.id}: {type(e).__name__}")
    if np.asarray(obs).shape != target.shape or np.asarray(obs).tobytes() != target.tobytes():
        fail(f"--resume: {env.spec.id} replays its episode to another state: it cannot be resumed mid-episode")
    recorder.episode, recorder.obs = stored, obs
    recorder.episodic_return, recorder.episodic_length, recorder.last_return = (
        ckpt["loop"][k] for k in ("episodic_return", "episodic_length", "last_return"))
    for rngs, states in ((env_rngs(env), ckpt["env_rngs"]), (env_rngs(eval_env), ckpt["eval_env_rngs"])):
        for k, rng in rngs.items():
            set_rng(rng, states[k])
    rng = ckpt["rng"]
    random.setstate((rng["python"][0], tuple(rng["python"][1]), rng["python"][2]))
    np.random.set_state(rng["numpy"])
    torch.set_rng_state(rng["torch"])
    if rng["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    return obs


# --- end of machinery ------------------------------------------------------------------------------------------------


if __name__ == "__main__":
    main()
