"""DouBel: SAC whose critics also minimise a Bellman residual that only reaches their hidden layers.

"Why not both? Combining Bellman losses in deep reinforcement learning" (Sec. 4, Alg. 2, Sec. 6.2).
Each critic Q(s,a) = phi_theta(s,a) . w + b adds lam * (r + gamma (1-d) V(s') - Q(s,a))^2 to its
FQE loss, with the head (w, b) detached: the residual shapes the features theta, FQE alone learns
(w, b). This keeps FQE stable with a hard target copy every 10 gradient steps. DouBel (NB): the
double-sampling bias of the residual is corrected with a value network g(s') (Sec. 4.1).

    python sac_doubel_nb.py --env-id Walker2d-v4 --target-every 10 --lam 0.1
    diff -u sac_doubel.py sac_doubel_nb.py               # the bias correction
    python sac_doubel_nb.py --resume runs/<run>          # continue a stopped run exactly, from its checkpoint
"""

import contextlib
import hashlib
import io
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
    env_id: str = "Walker2d-v4"
    """the Gymnasium id of a continuous-action environment"""
    seed: int = 1
    """seed of Python, NumPy, torch and the environment"""
    total_timesteps: int = 1_000_000
    """environment steps in the whole run"""
    buffer_size: int = 1_000_000
    """replay buffer capacity"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """Polyak coefficient of the targets, used when --target-every is 0"""
    target_every: int = 10
    """copy the critics into the targets every N gradient steps; 0: Polyak averaging with --tau"""
    lam: float = 0.1
    """weight lambda of the DouBel residual (Alg. 2; 0.1 in all the paper's SAC runs)"""
    batch_size: int = 256
    """minibatch size of each gradient step"""
    learning_starts: int = 10_000
    """steps of uniformly random actions before the first gradient step"""
    learning_rate: float = 3e-4
    """Adam learning rate of the actor, the critics and the temperature"""
    critic_layers: int = 2
    """hidden layers of 256 units in each critic (the paper's H3 is 3)"""
    target_entropy: float | None = None
    """target entropy of the temperature; default: MBPO's value for the environment, else -dim(A)"""
    eval_every: int = 10_000
    """evaluate the deterministic policy every N environment steps (0: never)"""
    eval_episodes: int = 5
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
    compile: bool = False
    """torch.compile the update (about 1.1x on a 2-core CPU after 10-20 s: benchmarks/results/sac_levers.md)"""
    bf16: bool = False
    """matmuls in bf16 on CPUs with bf16 units (AMX, AVX512-BF16); weights, activations, Adam stay fp32"""
    save_model: bool = False
    """save the networks to runs/<run_name>/model.pt at the end, at each checkpoint and on SIGINT/SIGTERM/SIGUSR2"""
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
    if args.target_every < 0:
        fail(f"--target-every must be >= 0 (0 means Polyak averaging), got {args.target_every}")
    if not 0.0 < args.tau <= 1.0:
        fail(f"--tau must be in (0, 1], got {args.tau}")
    if not 1 <= args.critic_layers <= 100:
        fail(f"--critic-layers must be in [1, 100], got {args.critic_layers}")
    if args.lam < 0:
        fail(f"--lam must be >= 0, got {args.lam}")
    if args.bf16 and not (torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()):
        fail("--bf16 needs a CPU with bf16 matmul units (AVX512-BF16 or AMX); this one has none")
    env = open_env(make_env, args.env_id)
    if not isinstance(env.action_space, gym.spaces.Box):
        fail(f"SAC needs a continuous (Box) action space; {args.env_id} has {env.action_space}")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        fail(f"SAC here needs a flat Box observation space; {args.env_id} has {env.observation_space}")
    return env


def make_env(env_id, render=False):
    """One environment: the training one, or the evaluation one (which renders frames for --capture-video)."""
    return gym.make(env_id, render_mode="rgb_array") if render else gym.make(env_id)


# Target entropies of MBPO (Janner et al., 2019), as used by the paper (Table 3); -dim(A) elsewhere.
MBPO_TARGET_ENTROPY = {"Hopper": -1.0, "Walker2d": -3.0, "Ant": -4.0, "HalfCheetah": -3.0, "Humanoid": -2.0}


def mlp(sizes):
    """Linear layers with ReLU between them, and after the last one."""
    return nn.Sequential(*[m for i, o in zip(sizes[:-1], sizes[1:]) for m in (nn.Linear(i, o), nn.ReLU())])


class SoftQNetwork(nn.Module):
    """Q(s, a) = phi_theta(s, a) . w + b (Sec. 2): `phi` holds the hidden layers theta, `head` is (w, b)."""

    def __init__(self, obs_dim, act_dim, layers=2, hidden=256):
        super().__init__()
        self.phi = mlp([obs_dim + act_dim] + [hidden] * layers)
        self.head = nn.Linear(hidden, 1)

    def features(self, obs, act):
        return self.phi(torch.cat([obs, act], 1))

    def forward(self, obs, act):
        return self.head(self.features(obs, act))


class ValueNetwork(nn.Module):
    """g_beta(s'), one output per critic: the soft value E[Q_i(s',a') - alpha log pi(a'|s')], a' ~ pi (Sec. 4.1).

    A function of s' alone because MuJoCo is deterministic: then g(s, a) = g(s').
    """

    def __init__(self, obs_dim, outputs=2, hidden=256):
        super().__init__()
        self.net = nn.Sequential(mlp([obs_dim, hidden, hidden]), nn.Linear(hidden, outputs))

    def forward(self, obs):
        return self.net(obs)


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


class Batch(NamedTuple):
    observations: torch.Tensor
    actions: torch.Tensor
    next_observations: torch.Tensor
    rewards: torch.Tensor
    dones: torch.Tensor  # 1 only where s' is terminal: truncation by a time limit still bootstraps


class ReplayBuffer:
    """A ring buffer of transitions (s, a, r, s', d), stored on `device`."""

    def __init__(self, size, obs_dim, act_dim, device):
        self.size, self.pos, self.full, self.device = size, 0, False, device
        self.observations = torch.zeros((size, obs_dim), device=device)
        self.next_observations = torch.zeros((size, obs_dim), device=device)
        self.actions = torch.zeros((size, act_dim), device=device)
        self.rewards = torch.zeros(size, device=device)
        self.dones = torch.zeros(size, device=device)

    def add(self, obs, next_obs, action, reward, terminated):
        i = self.pos
        self.observations[i] = torch.as_tensor(obs, device=self.device)
        self.next_observations[i] = torch.as_tensor(next_obs, device=self.device)
        self.actions[i] = torch.as_tensor(action, device=self.device)
        self.rewards[i] = float(reward)
        self.dones[i] = float(terminated)
        self.pos = (i + 1) % self.size
        self.full = self.full or self.pos == 0

    def __len__(self):
        return self.size if self.full else self.pos

    def sample(self, batch_size):
        idx = torch.randint(0, len(self), (batch_size,), device=self.device)
        return Batch(self.observations[idx], self.actions[idx], self.next_observations[idx], self.rewards[idx],
                     self.dones[idx])


def critic_loss(qf, data, target, next_actions, next_log_pi, alpha, gamma, lam, g_next):
    """The FQE loss of one critic, (Q(s,a) - T)^2 (Alg. 2, line 3), and its DouBel term (Alg. 2, line 2).

    Returns (qf_loss, doubel_loss, Q(s,a), Qm(s',a') - alpha log pi(a'|s') detached: the regression target of g).
    """
    feat_sa = qf.features(data.observations, data.actions)  # phi_theta(s, a)
    feat_next = qf.features(data.next_observations, next_actions)  # phi_theta(s', a'), same a' as the target
    q = qf.head(feat_sa).view(-1)  # phi_theta(s, a) . w + b
    qf_loss = F.mse_loss(q, target)
    # DouBel: R = r + gamma (1-d) (Qm(s',a') - alpha log pi(a'|s')) - Qm(s,a), where Qm reads phi_theta with the
    # head detached, so lam * R^2 sends gradient into theta through both (s, a) and (s', a'), never into (w, b)
    w, b = qf.head.weight.detach(), qf.head.bias.detach()
    q_masked = F.linear(feat_sa, w, b).view(-1)
    v_next_masked = F.linear(feat_next, w, b).view(-1) - alpha * next_log_pi
    residual = data.rewards + gamma * (1 - data.dones) * v_next_masked - q_masked
    # bias correction (Sec. 4.1): E[R^2] = BE^2 + gamma^2 Var[V(s')]; subtract gamma^2 (g(s') - V(s'))^2,
    # an estimate of that variance, with g detached so that this term too reaches theta only
    variance = (1 - data.dones) * (g_next.detach() - v_next_masked).pow(2)
    doubel_loss = lam * (residual.pow(2) - gamma**2 * variance).mean()
    return qf_loss, doubel_loss, q, v_next_masked.detach()


@torch.no_grad()
def bellman_error(qfs, data, next_actions, next_log_pi, alpha, gamma):
    """Mean squared soft Bellman residual of the current critics on a batch (Fig. 4).

    It reads the update's own sample a' ~ pi(.|s'): logging never draws from the training generator.
    """
    errors = []
    for qf in qfs:
        v_next = qf(data.next_observations, next_actions).view(-1) - alpha * next_log_pi
        residual = data.rewards + gamma * (1 - data.dones) * v_next - qf(data.observations, data.actions).view(-1)
        errors.append(residual.pow(2).mean())
    return torch.stack(errors).mean()


def evaluate(actor, env, episodes, device):
    """Mean undiscounted return of the deterministic policy over `episodes` episodes."""
    returns = []
    for _ in range(episodes):
        obs, _ = env.reset()
        done, episodic_return = False, 0.0
        while not done:
            with torch.no_grad():
                action = actor.deterministic(torch.as_tensor(obs, dtype=torch.float32, device=device)[None])
            action = action[0].cpu().numpy()
            if not np.isfinite(action).all():  # never send a non-finite action into the environment
                raise Diverged("the evaluated policy's action is not finite")
            obs, reward, terminated, truncated, _ = env.step(action)
            episodic_return += float(reward)
            done = terminated or truncated
        returns.append(episodic_return)
    return float(np.mean(returns))


def main():
    with Run(Args, check_args, make_env) as run:  # the flags, checked; seeds; the training and evaluation envs
        args, env, device = run.args, run.env, run.device
        if args.bf16:  # oneDNN rounds each fp32 matmul's inputs to bf16 and accumulates in fp32: no casts, fp32 outputs
            torch.backends.mkldnn.matmul.fp32_precision = "bf16"
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
        target_entropy = args.target_entropy
        if target_entropy is None:
            target_entropy = MBPO_TARGET_ENTROPY.get(args.env_id.split("-")[0], -float(act_dim))
        check_memory(args.buffer_size * (2 * obs_dim + act_dim + 2) * 4, device)  # the replay buffer, float32

        actor = Actor(obs_dim, act_dim, env.action_space.low, env.action_space.high).to(device)
        qf1 = SoftQNetwork(obs_dim, act_dim, args.critic_layers).to(device)
        qf2 = SoftQNetwork(obs_dim, act_dim, args.critic_layers).to(device)
        qf1_target = SoftQNetwork(obs_dim, act_dim, args.critic_layers).to(device)
        qf2_target = SoftQNetwork(obs_dim, act_dim, args.critic_layers).to(device)
        qf1_target.load_state_dict(qf1.state_dict())
        qf2_target.load_state_dict(qf2.state_dict())
        qf_params = list(qf1.parameters()) + list(qf2.parameters())
        qf_target_params = list(qf1_target.parameters()) + list(qf2_target.parameters())
        log_alpha = torch.zeros(1, requires_grad=True, device=device)  # temperature alpha = exp(log_alpha), starts at 1
        fused = device.type in ("cpu", "cuda")  # one fused kernel per optimizer step instead of one per tensor
        q_optimizer = torch.optim.Adam(qf_params, lr=args.learning_rate, fused=fused)
        actor_optimizer = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, fused=fused)
        a_optimizer = torch.optim.Adam([log_alpha], lr=args.learning_rate, fused=fused)
        with torch.random.fork_rng():  # g's initial weights come from a stream of its own: --lam 0 is sac_doubel.py
            g = ValueNetwork(obs_dim).to(device)
        g_optimizer = torch.optim.Adam(g.parameters(), lr=args.learning_rate, fused=fused)
        rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)

        def update(data):
            """One gradient step of the critics, then of the actor and the temperature; returns the losses and a'."""
            alpha = log_alpha.exp().detach()  # the temperature before this step's update, as in stable-baselines3

            # soft target, shared by both critics: T = r + gamma (1-d) (min_j Qtarg_j(s',a') - alpha log pi(a'|s'))
            with torch.no_grad():
                next_actions, next_log_pi = actor(data.next_observations)
                qf_next_target = torch.min(qf1_target(data.next_observations, next_actions),
                                           qf2_target(data.next_observations, next_actions)).view(-1)
                target = data.rewards + args.gamma * (1 - data.dones) * (qf_next_target - alpha * next_log_pi)

            # each critic's residual uses its own next value: the residual is a property of its own features
            g_next = g(data.next_observations)
            qf1_loss, doubel1_loss, qf1_a_values, v1_next = critic_loss(qf1, data, target, next_actions, next_log_pi,
                                                                        alpha, args.gamma, args.lam, g_next[:, 0])
            qf2_loss, doubel2_loss, qf2_a_values, v2_next = critic_loss(qf2, data, target, next_actions, next_log_pi,
                                                                        alpha, args.gamma, args.lam, g_next[:, 1])
            qf_loss = qf1_loss + qf2_loss
            doubel_loss = doubel1_loss + doubel2_loss
            # g_beta regresses each critic's soft value of s' (Alg. 2, line 4). The critics' losses read g detached
            # and g's target is detached, so one backward gives each its own gradient: only g receives this one
            g_loss = F.mse_loss(g_next, torch.stack([v1_next, v2_next], 1))
            q_optimizer.zero_grad()
            g_optimizer.zero_grad()
            (qf_loss + doubel_loss + g_loss).backward()
            q_optimizer.step()
            g_optimizer.step()

            # actor: minimise alpha log pi(a|s) - min_j Q_j(s, a), a ~ pi(.|s), through the updated critics;
            # temperature: minimise -log_alpha (log pi(a|s) + target entropy). The two losses share no parameter, so
            # one backward serves both, and only the actor and log_alpha receive gradients (not the critics)
            actions_pi, log_pi = actor(data.observations)
            qf_pi = torch.min(qf1(data.observations, actions_pi), qf2(data.observations, actions_pi)).view(-1)
            actor_loss = (alpha * log_pi - qf_pi).mean()
            alpha_loss = -(log_alpha * (log_pi + target_entropy).detach()).mean()
            actor_optimizer.zero_grad()
            a_optimizer.zero_grad()
            (actor_loss + alpha_loss).backward(inputs=[*actor.parameters(), log_alpha])
            actor_optimizer.step()
            a_optimizer.step()
            return {
                "losses/qf_loss": qf_loss / 2,
                "losses/doubel_loss": doubel_loss / 2,
                "losses/g_loss": g_loss,
                "losses/qf_values": qf1_a_values.mean(),
                "losses/actor_loss": actor_loss,
                "losses/alpha": alpha[0],
                "losses/alpha_loss": alpha_loss,
            }, next_actions, next_log_pi

        if args.compile:
            update = torch.compile(update)

        # a new run's first reset, or a resumed one's checkpoint: these networks and optimizers and the buffer
        # (model.pt, with --save-model: the networks a policy needs, model_keys)
        nets = {"actor": actor, "qf1": qf1, "qf2": qf2, "qf1_target": qf1_target, "qf2_target": qf2_target,
                "log_alpha": log_alpha, "g": g}
        optimizers = {"q_optimizer": q_optimizer, "actor_optimizer": actor_optimizer, "a_optimizer": a_optimizer,
                      "g_optimizer": g_optimizer}
        obs = run.start(rb, nets, optimizers, model_keys=("actor", "qf1", "qf2", "g"))
        writer = run.writer
        for global_step in run.steps():
            if global_step <= args.learning_starts:
                action = env.action_space.sample()
            else:
                with torch.no_grad():
                    action, _ = actor(torch.as_tensor(obs, dtype=torch.float32, device=device)[None])
                action = action[0].cpu().numpy()
                if not np.isfinite(action).all():  # never send a non-finite action into the environment
                    raise Diverged("the actor's action is not finite")

            next_obs, reward, terminated, truncated, infos = env.step(action)
            # s' is the real next observation even when the episode is truncated; d = 1 only on termination
            rb.add(obs, next_obs, action, reward, terminated)
            obs = next_obs
            if terminated or truncated:
                # a manual reset: no transition that crosses two episodes ever reaches the buffer
                writer.add_scalar("charts/episodic_return", infos["episode"]["r"], global_step)
                writer.add_scalar("charts/episodic_length", infos["episode"]["l"], global_step)
                obs, _ = env.reset()

            if global_step >= args.learning_starts:
                data = rb.sample(args.batch_size)
                info, next_actions, next_log_pi = update(data)
                gradient_steps = global_step - args.learning_starts + 1
                with torch.no_grad():
                    if args.target_every == 0:  # Polyak: targ <- (1 - tau) targ + tau current
                        for param, target_param in zip(qf_params, qf_target_params):
                            target_param.lerp_(param, args.tau)
                    elif gradient_steps % args.target_every == 0:  # hard copy every target_every gradient steps
                        for param, target_param in zip(qf_params, qf_target_params):
                            target_param.copy_(param)
                if global_step % args.log_every == 0:
                    info["losses/bellman_error"] = bellman_error((qf1, qf2), data, next_actions, next_log_pi,
                                                                 info["losses/alpha"], args.gamma)
                    run.log(info, global_step)  # reads the values back; a diverged run stops before it logs a NaN

            if args.eval_every > 0 and global_step % args.eval_every == 0:
                eval_return = evaluate(actor, run.eval_env, args.eval_episodes, device)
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
