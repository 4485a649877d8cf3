"""DQN with the paper's Table 4 settings, the baseline of DouBel's discrete-action experiments.

"Why not both? Combining Bellman losses in deep reinforcement learning", App. A.4. The Q-network is
written as features phi_theta(s) and a linear head (w, b), one output per action, so that
`diff -u dqn.py dqn_doubel.py` shows what DouBel adds and nothing else.

    python dqn.py --env-id MinAtar/Breakout-v1   # also Asterix, Freeway, Seaquest, SpaceInvaders; LunarLander-v3
    python dqn.py --resume runs/<run>            # continue a stopped run exactly, from its checkpoint
"""

import importlib.util
import logging
import random
from dataclasses import dataclass
from typing import NamedTuple

# before torch: a Ctrl-C while it loads is one line, not a traceback
from runkit import Run, RunArgs, check_common, check_memory, fail, open_env

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class Args(RunArgs):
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


def check_args(args):
    """This script's own flags and the environment it needs (check_common: the checks every script shares)."""
    check_common(args)
    if args.target_every < 1:
        fail(f"--target-every must be >= 1 (gradient steps between target copies), got {args.target_every}")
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


def dqn_loss(q_network, target_network, data, gamma):
    """The FQE loss of DQN, (Q(s,a) - T)^2 (Alg. 2 without the DouBel term). Returns (the loss, the scalars to log)."""
    with torch.no_grad():
        # T = r + gamma (1-d) max_a' Qtarg(s', a')
        target = data.rewards + gamma * (1 - data.dones) * target_network(data.next_observations).max(1).values
    feat_sa = q_network.features(data.observations)  # phi_theta(s)
    q_sa = q_network.head(feat_sa).gather(1, data.actions[:, None]).view(-1)  # phi_theta(s) . w_a + b_a
    qf_loss = F.mse_loss(q_sa, target)
    return qf_loss, {
        "losses/qf_loss": qf_loss,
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
            loss, info = dqn_loss(q_network, target_network, data, args.gamma)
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


if __name__ == "__main__":
    main()
