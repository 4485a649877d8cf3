"""SAC + BC: SAC whose critics also fit linear models of the reward and of their own next features.

The "SAC + BC" baseline of "Why not both? Combining Bellman losses in deep reinforcement learning",
App. A.2 (Fig. 7): "we add to the FQE loss of SAC an auxiliary loss for predicting the reward and next
state features following Chang et al. (2022)", with "a parameter lambda, that for this baseline,
trades-off between the FQE loss and the modeling losses", at DouBel's target update rate ("set to
10"); Sec. 6.1 adds "The next state feature prediction is that of a target network as done in Chang
et al. (2022)". The losses are those of `fqe_offline.py --algo bc` (the `elif algo == "bc"` branch of
`compute_losses`, the models of `AuxModels`): each critic Q_i(s,a) = phi_i(s,a) . w_i + b_i adds

    lam * (|m_i . phi_i(s,a) - r|^2 + |M_i phi_i(s,a) - phi_targ_i(s',a')|^2)

to its FQE loss, with its own linear models m_i and M_i (no biases, as in Eq. 9 of Sec. 3) and the
next features of its own target network at the soft target's a' ~ pi(.|s'), without a graph.
Gradients: into theta_i through phi_i(s,a) only, and into m_i and M_i; none into the head (w_i, b_i),
which is in neither term (so, unlike DouBel, nothing needs a detach: FQE alone learns the head), and
none into the target network. m and M learn jointly with the critics, at every critic step, with an
Adam of their own at the critics' rate (3e-4, Table 3): Adam is per parameter, so this equals
`fqe_offline.py`'s single Adam over critic and models (`make_optimizers`) and leaves sac.py's critic
optimizer line as it is. The paper does not give its two values of lam; the default 0.1 is DouBel's
in every SAC run of the paper (Sec. 6.2), so that SAC + BC and DouBel weigh their auxiliary losses
alike (offline, benchmarks/policy_eval.py likewise gives both 1).

    python sac_bc.py --env-id Walker2d-v4 --target-every 10 --lam 0.1
    diff -u sac.py sac_bc.py                             # the whole idea
    python sac_bc.py --resume runs/<run>                 # continue a stopped run exactly, from its checkpoint
"""

from dataclasses import dataclass
from typing import NamedTuple

# before torch: a Ctrl-C while it loads is one line, not a traceback
from runkit import Diverged, Run, RunArgs, check_common, check_memory, fail, open_env

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class Args(RunArgs):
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
    """weight lambda of the reward and next-feature model losses (App. A.2; 0: sac.py exactly)"""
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
    compile: bool = False
    """torch.compile the update: fused kernels, not bit for bit the default (1.1x: benchmarks/results/sac_levers.md)"""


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


class LinearModels(nn.Module):
    """One critic's linear models (Chang et al., 2022; App. A.2): r ~ m . phi(s,a) and phi_targ(s',a') ~ M phi(s,a)."""

    def __init__(self, hidden=256):
        super().__init__()
        self.m = nn.Linear(hidden, 1, bias=False)  # reward model m
        self.M = nn.Linear(hidden, hidden, bias=False)  # next-feature model M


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


def critic_loss(qf, data, target, next_actions, lam, models, qf_target):
    """The FQE loss of one critic, (Q(s,a) - T)^2 (Alg. 2, line 3), and its BC model losses (App. A.2).

    next_actions is the update's a' ~ pi(.|s'), the sample its target used.
    Returns (qf_loss, bc_loss, Q(s,a)); the sum of the two losses is the critic's loss.
    """
    feat_sa = qf.features(data.observations, data.actions)  # phi_theta(s, a)
    q = qf.head(feat_sa).view(-1)  # phi_theta(s, a) . w + b
    qf_loss = F.mse_loss(q, target)
    # BC (Chang et al., 2022): |m . phi(s,a) - r|^2 + |M phi(s,a) - phi_targ(s',a')|^2 (squared norm over the
    # features), the two model terms of Eq. 9 (Sec. 3). The next features come from the target network without a
    # graph, so the gradient reaches theta through phi(s, a) only, and m and M; the head (w, b) is in neither term
    with torch.no_grad():
        feat_next_target = qf_target.features(data.next_observations, next_actions)  # phi_targ(s', a'), same a'
    reward_loss = (models.m(feat_sa).view(-1) - data.rewards).pow(2).mean()
    feature_loss = (models.M(feat_sa) - feat_next_target).pow(2).sum(1).mean()
    bc_loss = lam * (reward_loss + feature_loss)
    return qf_loss, bc_loss, q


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
        with torch.random.fork_rng():  # m, M draw their initial weights from a stream of their own: --lam 0 is sac.py
            bc1, bc2 = LinearModels().to(device), LinearModels().to(device)
        bc_params = list(bc1.parameters()) + list(bc2.parameters())
        bc_optimizer = torch.optim.Adam(bc_params, lr=args.learning_rate, fused=fused)
        rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)

        def update(data):
            """One gradient step of the critics, then of the actor and the temperature; returns the losses and a'."""
            alpha = log_alpha.exp().detach()  # the temperature before this step's update, as in stable-baselines3

            # soft target, shared by both critics: T = r + gamma (1-d) (min_j Qtarg_j(s',a') - alpha log pi(a'|s'))
            with torch.no_grad():
                next_actions, next_log_pi = actor(data.next_observations)  # a' ~ pi(.|s'), log pi(a'|s')
                qf_next_target = torch.min(qf1_target(data.next_observations, next_actions),
                                           qf2_target(data.next_observations, next_actions)).view(-1)
                target = data.rewards + args.gamma * (1 - data.dones) * (qf_next_target - alpha * next_log_pi)

            # each critic has its own models m_i, M_i, which predict its own target's next features phi_targ_i(s', a')
            qf1_loss, bc1_loss, qf1_a_values = critic_loss(qf1, data, target, next_actions, args.lam, bc1, qf1_target)
            qf2_loss, bc2_loss, qf2_a_values = critic_loss(qf2, data, target, next_actions, args.lam, bc2, qf2_target)
            qf_loss = qf1_loss + qf2_loss
            bc_loss = bc1_loss + bc2_loss
            q_optimizer.zero_grad()
            bc_optimizer.zero_grad()
            (qf_loss + bc_loss).backward()
            q_optimizer.step()
            bc_optimizer.step()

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
                "losses/qf_loss": qf_loss / 2,  # per critic: qf_loss sums the two critics' losses
                "losses/bc_loss": bc_loss / 2,
                "losses/qf_values": qf1_a_values.mean(),
                "losses/actor_loss": actor_loss,
                "losses/alpha": alpha[0],
                "losses/entropy": -log_pi.detach().mean(),  # mean -log pi(a|s): what alpha steers
                "losses/alpha_loss": alpha_loss,
            }, next_actions, next_log_pi

        if args.compile:
            update = torch.compile(update)

        # a new run's first reset, or a resumed one's checkpoint: these networks and optimizers and the buffer
        # (model.pt, with --save-model: the networks a policy needs, model_keys)
        nets = {"actor": actor, "qf1": qf1, "qf2": qf2, "qf1_target": qf1_target, "qf2_target": qf2_target,
                "log_alpha": log_alpha, "bc1": bc1, "bc2": bc2}
        optimizers = {"q_optimizer": q_optimizer, "actor_optimizer": actor_optimizer, "a_optimizer": a_optimizer,
                      "bc_optimizer": bc_optimizer}
        obs = run.start(rb, nets, optimizers, model_keys=("actor", "qf1", "qf2", "bc1", "bc2"))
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


if __name__ == "__main__":
    main()
