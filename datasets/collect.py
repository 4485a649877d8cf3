"""PPO (continuous actions) that makes the offline policy-evaluation datasets of Sec. 6.1 of the DouBel paper.

PPO trains on one MuJoCo task; every `--snapshot-every` steps the DETERMINISTIC version of the current policy
(the Gaussian's mean, with the observation normalisation frozen at that moment) is rolled out once and its
undiscounted return recorded. At the end three snapshots are kept (return closest to 1000 -> id 0, closest to
2000 -> id 1, best seen -> id 2); each one is rolled out again to store `--num-transitions` transitions in
trajectories of at most `--max-len` steps, with `--extra-steps` unstored steps after a non-terminal cut so that
`q_true` is exact to gamma^extra_steps. The file format is docs/datasets.md: `<Env>.<id>.npz` (compressed).

Output goes to a fresh folder, runs/collect/<Env>__<seed>__<unix time>/, unless `--out-dir` says otherwise; existing
files are never replaced without `--overwrite` (the committed ones: `--out-dir datasets --overwrite`). Every policy
snapshot is saved as it is taken (`<out dir>/<Env>.snapshots/`, or `--snapshot-dir`), so an interrupted run keeps
its PPO: `--from-snapshots <that folder>` makes the datasets from it without training again.

Usage: python datasets/collect.py --env-id Hopper-v4 --total-timesteps 1000000
"""

import glob
import json
import math
import os
import random
import shutil
import signal
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass


def interrupted_early(signum, _):
    """Ctrl-C before the PPO has started (importing torch, checking the flags): nothing has been written yet."""
    os.write(2, b"collect.py: interrupted before the PPO started: nothing was written\n")
    os._exit(130)  # not an exception: raised inside an import it would read as another error


if __name__ == "__main__":  # before torch: a Ctrl-C while it loads is one line, not a traceback
    signal.signal(signal.SIGINT, interrupted_early)

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.optim as optim  # noqa: E402
from torch.distributions.normal import Normal  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # runkit.py: the repository's top
from runkit import fail, parse_flags  # noqa: E402  (the one-line errors every script shares)


@dataclass
class Args:
    """Make datasets with a known true Q. Their format: docs/datasets.md; exit codes: docs/conventions.md"""
    env_id: str = "Hopper-v4"
    """the MuJoCo environment id (continuous actions)"""
    total_timesteps: int = 1_000_000
    """PPO environment steps (the paper's budget is 1M)"""
    seed: int = 1
    """seed of Python, NumPy, torch and the environment"""
    threads: int = 1
    """torch CPU threads"""
    cuda: bool = False
    """use CUDA for PPO if available (tiny networks: the CPU is faster)"""
    out_dir: str | None = None
    """folder of the `<Env>.<id>.npz` files (default: a fresh runs/collect/<Env>__<seed>__<unix time>/)"""
    overwrite: bool = False
    """replace `<Env>.<id>.npz`, `<Env>.collect.json` and snapshots already in --out-dir (otherwise: refused)"""
    snapshot_dir: str | None = None
    """where each policy snapshot is saved as it is taken (default: <out dir>/<Env>.snapshots)"""
    from_snapshots: str | None = None
    """make the datasets from a folder of saved snapshots (`<out dir>/<Env>.snapshots` of an earlier run), no PPO"""
    snapshot_every: int = 10_000
    """environment steps between two snapshots of the policy"""
    targets: tuple[float, ...] = (1000.0, 2000.0)
    """undiscounted returns the datasets id 0, 1, ... aim at; the last id is the best snapshot"""
    num_transitions: int = 5000
    """stored transitions per dataset"""
    max_len: int = 1000
    """stored steps per trajectory at most"""
    extra_steps: int = 2000
    """unstored steps rolled out after a non-terminal cut, so that q_true is exact to gamma^extra_steps"""
    gamma_q: float = 0.99
    """discount of q_true (the policy-evaluation discount)"""
    # PPO (CleanRL ppo_continuous_action defaults)
    learning_rate: float = 3e-4
    """Adam learning rate"""
    num_steps: int = 2048
    """environment steps per PPO rollout"""
    anneal_lr: bool = True
    """linearly anneal the learning rate to 0"""
    gamma: float = 0.99
    """PPO discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 32
    """minibatches per epoch"""
    update_epochs: int = 10
    """epochs per PPO update"""
    clip_coef: float = 0.2
    """PPO clip coefficient"""
    ent_coef: float = 0.0
    """entropy bonus"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """gradient clipping norm"""


ENV_NAMES = {"Hopper-v4": "Hopper", "Walker2d-v4": "Walker2d", "HalfCheetah-v4": "HalfCheetah", "Ant-v4": "Ant"}


def env_short_name(env_id):
    """`Hopper-v4` -> `Hopper` (the dataset's file name)."""
    return ENV_NAMES.get(env_id, env_id.split("-")[0])


def discounted_returns(rewards, gamma):
    """q[t] = sum_k gamma^k r[t+k] over the rest of the (finite) reward sequence, in float64."""
    q = np.zeros(len(rewards), dtype=np.float64)
    acc = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        acc = float(rewards[t]) + gamma * acc
        q[t] = acc
    return q


def rollout_trajectory(env, policy, seed, max_len, extra_steps, gamma):
    """One deterministic trajectory: its first `max_len` transitions and their exact discounted returns.

    After `max_len` stored steps without termination, `extra_steps` more steps are rolled out, not stored, and
    their rewards enter q_true; a termination ends the reward sequence (its q_true has no bootstrap).
    Returns (dict of stored arrays, undiscounted return of the stored part, whether it terminated).
    """
    obs, _ = env.reset(seed=seed)
    o, a, r, o2, d = [], [], [], [], []
    rewards = []
    terminated = False
    for t in range(max_len + extra_steps):
        act = policy(obs)
        next_obs, rew, terminated, _, _ = env.step(act)
        rewards.append(float(rew))
        if t < max_len:
            o.append(obs)
            a.append(act)
            r.append(rew)
            o2.append(next_obs)
            d.append(float(terminated))
        obs = next_obs
        if terminated or (t + 1 == max_len and extra_steps == 0):
            break
    q = discounted_returns(rewards, gamma)[: len(o)]
    data = {
        "observations": np.asarray(o, dtype=np.float32),
        "actions": np.asarray(a, dtype=np.float32),
        "rewards": np.asarray(r, dtype=np.float32),
        "next_observations": np.asarray(o2, dtype=np.float32),
        # a' = pi(s'), the evaluated policy's action in the next state (ignored where s' is terminal)
        "next_actions": np.asarray([policy(x) for x in o2], dtype=np.float32),
        "terminals": np.asarray(d, dtype=np.float32),
        "q_true": q.astype(np.float32),
    }
    return data, float(np.sum(r)), bool(terminated and len(rewards) <= max_len)


def make_dataset(env, policy, num_transitions, max_len, extra_steps, gamma, seed):
    """Whole trajectories (each with its own reset seed) until `num_transitions` are stored; the last is cut.

    q_true of a cut trajectory's transitions stays exact: it was computed on the whole trajectory first.
    """
    parts, returns, n, k = [], [], 0, 0
    while n < num_transitions:
        data, ret, _ = rollout_trajectory(env, policy, seed + k, max_len, extra_steps, gamma)
        take = min(len(data["rewards"]), num_transitions - n)
        parts.append({key: v[:take] for key, v in data.items()})
        returns.append(ret)
        n += take
        k += 1
    out = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    return out, returns


class RunningMeanStd:
    """Running mean and variance (Chan et al. parallel update), as in gymnasium's NormalizeObservation."""

    def __init__(self, shape):
        self.mean, self.var, self.count = np.zeros(shape), np.ones(shape), 1e-4

    def update(self, x):
        x = np.asarray(x, dtype=np.float64).reshape(-1, *self.mean.shape)
        bm, bv, bc = x.mean(0), x.var(0), x.shape[0]
        delta, tot = bm - self.mean, self.count + bc
        self.mean = self.mean + delta * bc / tot
        m2 = self.var * self.count + bv * bc + delta**2 * self.count * bc / tot
        self.var, self.count = m2 / tot, tot


def layer_init(layer, std=2**0.5, bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0),
        )  # fmt: skip
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, act_dim), std=0.01),
        )  # fmt: skip
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x):
        return self.critic(x)

    def get_action_and_value(self, x, action=None):
        mean = self.actor_mean(x)
        probs = Normal(mean, self.actor_logstd.expand_as(mean).exp())
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


def deterministic_policy(actor_mean, obs_mean, obs_var, low, high):
    """The snapshot's deterministic policy on RAW observations: clip(mean(normalise(s)), low, high)."""
    w = [p.detach().cpu().numpy().astype(np.float64) for p in actor_mean.parameters()]
    mean, inv_std = obs_mean.copy(), 1.0 / np.sqrt(obs_var + 1e-8)

    def policy(obs):
        # numpy forward of the 64x64 tanh actor: no torch overhead per environment step
        x = np.clip((np.asarray(obs, dtype=np.float64) - mean) * inv_std, -10.0, 10.0)
        x = np.tanh(x @ w[0].T + w[1])
        x = np.tanh(x @ w[2].T + w[3])
        return np.clip(x @ w[4].T + w[5], low, high).astype(np.float32)

    return policy


def pick_snapshots(returns, targets):
    """Indices of the snapshots whose return is closest to each target, then the index of the best one."""
    returns = np.asarray(returns)
    return [int(np.argmin(np.abs(returns - t))) for t in targets] + [int(np.argmax(returns))]


NOTED = set()


def make_env(env_id, **kwargs):
    """gym.make, with Gymnasium's raw (ANSI-coloured) "out of date" warning for the paper's v4 ids replaced by one
    clean line, printed once per id; any other warning passes through unchanged."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make(env_id, **kwargs)
    for w in caught:
        if "is out of date" in str(w.message):
            if env_id not in NOTED:
                NOTED.add(env_id)
                print(f"note: {env_id} is out of date in Gymnasium {gym.__version__} (a newer version exists); "
                      "kept because the paper used it", flush=True)
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return env


def dataset_paths(args):
    """The files a run writes in --out-dir: one `<Env>.<id>.npz` per target and the best, and `<Env>.collect.json`."""
    name = env_short_name(args.env_id)
    npz = [os.path.join(args.out_dir, f"{name}.{i}.npz") for i in range(len(args.targets) + 1)]
    snaps = args.snapshot_dir or os.path.join(args.out_dir, f"{name}.snapshots")
    return npz, os.path.join(args.out_dir, f"{name}.collect.json"), snaps


def check_args(args):
    """Every flag finite and in range, the environment usable, the output writable: all before the PPO starts."""
    floats = ["gamma_q", "learning_rate", "gamma", "gae_lambda", "clip_coef", "ent_coef", "vf_coef", "max_grad_norm"]
    for name in floats:
        if not math.isfinite(getattr(args, name)):
            fail(f"--{name.replace('_', '-')} must be a finite number, got {getattr(args, name)}")
    if not all(math.isfinite(t) for t in args.targets):
        fail(f"--targets must be finite numbers, got {args.targets}")
    if not 0 <= args.gamma_q < 1:
        fail(f"--gamma-q must be in [0, 1), got {args.gamma_q}")
    if not 0 <= args.gamma <= 1 or not 0 <= args.gae_lambda <= 1:
        fail(f"--gamma and --gae-lambda must be in [0, 1], got {args.gamma} and {args.gae_lambda}")
    for name in ("learning_rate", "clip_coef", "max_grad_norm"):
        if not getattr(args, name) > 0:
            fail(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("ent_coef", "vf_coef"):
        if getattr(args, name) < 0:
            fail(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    for name in ("total_timesteps", "snapshot_every", "num_transitions", "max_len", "num_steps", "num_minibatches",
                 "update_epochs", "threads"):  # fmt: skip
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.extra_steps < 0:
        fail(f"--extra-steps must be >= 0, got {args.extra_steps}")
    if args.num_minibatches > args.num_steps:
        fail(f"--num-minibatches ({args.num_minibatches}) cannot exceed the batch, --num-steps ({args.num_steps})")
    if not 0 <= args.seed < 2**32:
        fail(f"--seed must be in [0, 2^32), got {args.seed}")
    ppo_steps = -(-args.total_timesteps // args.num_steps) * args.num_steps
    if args.from_snapshots is None and args.snapshot_every > ppo_steps:
        fail(f"--snapshot-every ({args.snapshot_every}) exceeds the PPO's {ppo_steps} steps: no snapshot to keep")
    if args.from_snapshots is not None and not glob.glob(os.path.join(args.from_snapshots, "step_*.npz")):
        fail(f"--from-snapshots {args.from_snapshots!r} holds no snapshot (step_*.npz)")
    try:
        env = make_env(args.env_id)
    except Exception as e:  # unknown id, missing dependency
        fail(f"cannot make environment {args.env_id!r}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
    if not isinstance(env.action_space, gym.spaces.Box):
        fail(f"{args.env_id} has a {type(env.action_space).__name__} action space; PPO here needs continuous actions")
    obs_space = env.observation_space
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        fail(f"{args.env_id} has {type(obs_space).__name__} observations of shape {getattr(obs_space, 'shape', None)};"
             " the datasets need flat vectors (image or dict observations are not supported)")
    env.close()
    # the output: a folder, writable, and nothing in it replaced unless --overwrite
    if args.out_dir is None:
        stamp = f"{env_short_name(args.env_id)}__{args.seed}__{int(time.time())}"
        args.out_dir = os.path.join("runs", "collect", stamp)
    if os.path.exists(args.out_dir) and not os.path.isdir(args.out_dir):
        fail(f"--out-dir {args.out_dir!r} is a file, not a folder")
    npz, summary, snaps = dataset_paths(args)
    taken = [p for p in [*npz, summary] if os.path.exists(p)]
    if args.from_snapshots is None and glob.glob(os.path.join(snaps, "step_*.npz")):
        taken.append(snaps)
    if taken and not args.overwrite:
        fail(f"{taken[0]} exists; pass --overwrite to replace it (or choose another --out-dir)")
    try:
        os.makedirs(args.out_dir, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=args.out_dir, prefix=".collect_probe_"):
            pass
    except OSError as e:
        fail(f"--out-dir {args.out_dir!r} is not writable: {e.strerror or e}")


def save_npz(path, **arrays):
    """np.savez_compressed to a hidden temporary file, then renamed: an interrupt never leaves a truncated file, and a
    leftover temporary never matches `step_*.npz`."""
    tmp = os.path.join(os.path.dirname(path), "." + os.path.basename(path) + ".part.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def save_snapshot(folder, total_timesteps, step, det_ret, actor_state, mean, var):
    """One policy snapshot (actor weights, frozen observation normalisation, its deterministic return) on disk."""
    arrays = {f"actor.{k}": v.numpy() for k, v in actor_state.items()}
    save_npz(os.path.join(folder, f"step_{step:09d}.npz"), step=np.int64(step), det_return=np.float64(det_ret),
             obs_mean=mean, obs_var=var, ppo_total_timesteps=np.int64(total_timesteps), **arrays)


def load_snapshots(folder):
    """([(global_step, deterministic return, actor state, obs mean, obs var)] by step, the run's PPO budget)."""
    out, total = [], None
    for path in sorted(glob.glob(os.path.join(folder, "step_*.npz"))):
        try:
            with np.load(path, allow_pickle=False) as f:
                state = {k[len("actor."):]: torch.as_tensor(f[k]) for k in f.files if k.startswith("actor.")}
                out.append((int(f["step"]), float(f["det_return"]), state, f["obs_mean"], f["obs_var"]))
                total = int(f["ppo_total_timesteps"])
        except Exception as e:  # truncated, not an npz, a key missing
            fail(f"--from-snapshots: cannot read {path} ({type(e).__name__}: {e}); move it away and run again")
    return out, total


def interrupted(snap_dir):
    """SIGINT / SIGTERM: one line and exit 128 + the signal. Every snapshot on disk is whole (each is renamed into
    place once written), so the line says how to make the datasets from them."""
    def handler(signum, _):
        kept = len(glob.glob(os.path.join(snap_dir, "step_*.npz")))
        os.write(2, f"collect.py: interrupted: {kept} snapshot(s) kept in {snap_dir}; `--from-snapshots {snap_dir}`"
                    " makes the datasets from them\n".encode())
        os._exit(128 + signum)  # not an exception: raised inside a torch or MuJoCo call it would read as another error
    return handler


if __name__ == "__main__":
    args = parse_flags(Args)
    check_args(args)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, interrupted(args.from_snapshots or dataset_paths(args)[2]))
    torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    t0 = time.time()

    env = make_env(args.env_id)
    low, high = env.action_space.low, env.action_space.high
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    # the evaluation env lets a trajectory run past the 1000-step time limit (for the unstored extra steps)
    eval_env = make_env(args.env_id, max_episode_steps=args.max_len + args.extra_steps + 1)
    agent = Agent(obs_dim, act_dim).to(device)
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    obs_rms, ret_rms, ret_acc = RunningMeanStd((obs_dim,)), RunningMeanStd(()), 0.0
    snap_dir = dataset_paths(args)[2]

    def norm_obs(o):
        return np.clip((o - obs_rms.mean) / np.sqrt(obs_rms.var + 1e-8), -10, 10).astype(np.float32)

    if args.from_snapshots is not None:
        snapshots, args.total_timesteps = load_snapshots(args.from_snapshots)
        print(f"{len(snapshots)} snapshots read from {args.from_snapshots}; no PPO", flush=True)
    else:
        if args.overwrite:  # the snapshots of an earlier run in this folder must not mix with this run's
            shutil.rmtree(snap_dir, ignore_errors=True)
        os.makedirs(snap_dir, exist_ok=True)

        obs_buf = torch.zeros((args.num_steps, obs_dim), device=device)
        act_buf = torch.zeros((args.num_steps, act_dim), device=device)
        logp_buf = torch.zeros(args.num_steps, device=device)
        rew_buf = torch.zeros(args.num_steps, device=device)
        done_buf = torch.zeros(args.num_steps, device=device)
        val_buf = torch.zeros(args.num_steps, device=device)

        raw_obs, _ = env.reset(seed=args.seed)
        obs_rms.update(raw_obs)
        next_done, ep_ret, ep_len, global_step = 0.0, 0.0, 0, 0
        snapshots = []  # (global_step, deterministic return, actor state, obs mean, obs var)
        num_iterations = -(-args.total_timesteps // args.num_steps)
        batch_size, minibatch_size = args.num_steps, args.num_steps // args.num_minibatches
        for iteration in range(1, num_iterations + 1):
            if args.anneal_lr:
                optimizer.param_groups[0]["lr"] = (1.0 - (iteration - 1.0) / num_iterations) * args.learning_rate
            for step in range(args.num_steps):
                global_step += 1
                x = torch.as_tensor(norm_obs(raw_obs), device=device).unsqueeze(0)
                obs_buf[step] = x[0]
                done_buf[step] = next_done
                with torch.no_grad():
                    action, logprob, _, value = agent.get_action_and_value(x)
                val_buf[step], act_buf[step], logp_buf[step] = value.flatten()[0], action[0], logprob[0]
                raw_obs, reward, term, trunc, _ = env.step(np.clip(action[0].cpu().numpy(), low, high))
                ep_ret, ep_len = ep_ret + reward, ep_len + 1
                # reward normalisation by the std of the running discounted return (gymnasium NormalizeReward)
                ret_acc = ret_acc * args.gamma + reward
                ret_rms.update(np.array([ret_acc]))
                rew_buf[step] = float(np.clip(reward / np.sqrt(ret_rms.var + 1e-8), -10, 10))
                next_done = float(term or trunc)
                if term or trunc:
                    print(f"global_step={global_step}, episodic_return={ep_ret:.1f}, length={ep_len}", flush=True)
                    raw_obs, _ = env.reset()
                    ep_ret, ep_len, ret_acc = 0.0, 0, 0.0
                obs_rms.update(raw_obs)

                if global_step % args.snapshot_every == 0:
                    pol = deterministic_policy(agent.actor_mean, obs_rms.mean, obs_rms.var, low, high)
                    _, det_ret, _ = rollout_trajectory(eval_env, pol, 10_000 + args.seed, args.max_len, 0, args.gamma_q)
                    state = {k: v.detach().cpu().clone() for k, v in agent.actor_mean.state_dict().items()}
                    snapshots.append((global_step, det_ret, state, obs_rms.mean.copy(), obs_rms.var.copy()))
                    save_snapshot(snap_dir, args.total_timesteps, *snapshots[-1])  # on disk now: an interrupt keeps it
                    sps = int(global_step / (time.time() - t0))
                    print(f"snapshot step={global_step} deterministic_return={det_ret:.1f} SPS={sps}", flush=True)

            # GAE, bootstrapping from the value of the last observation
            with torch.no_grad():
                x = torch.as_tensor(norm_obs(raw_obs), device=device).unsqueeze(0)
                next_value = agent.get_value(x).flatten()[0]
                advantages = torch.zeros_like(rew_buf)
                lastgaelam = 0.0
                for t in reversed(range(args.num_steps)):
                    nonterm = 1.0 - (next_done if t == args.num_steps - 1 else done_buf[t + 1])
                    nextval = next_value if t == args.num_steps - 1 else val_buf[t + 1]
                    delta = rew_buf[t] + args.gamma * nextval * nonterm - val_buf[t]
                    advantages[t] = lastgaelam = delta + args.gamma * args.gae_lambda * nonterm * lastgaelam
                returns = advantages + val_buf

            b_inds = np.arange(batch_size)
            for _ in range(args.update_epochs):
                np.random.shuffle(b_inds)
                for start in range(0, batch_size, minibatch_size):
                    mb = b_inds[start : start + minibatch_size]
                    _, newlogprob, entropy, newvalue = agent.get_action_and_value(obs_buf[mb], act_buf[mb])
                    ratio = (newlogprob - logp_buf[mb]).exp()
                    mb_adv = advantages[mb]
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                    pg_loss = torch.max(-mb_adv * ratio, -mb_adv * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef))
                    v_loss = 0.5 * ((newvalue.view(-1) - returns[mb]) ** 2).mean()
                    loss = pg_loss.mean() - args.ent_coef * entropy.mean() + v_loss * args.vf_coef
                    optimizer.zero_grad()
                    loss.backward()
                    nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                    optimizer.step()

    # the three datasets
    det_returns = [s[1] for s in snapshots]
    picks = pick_snapshots(det_returns, args.targets)
    summary = []
    for ds_id, idx in enumerate(picks):
        step, det_ret, state, mean, var = snapshots[idx]
        actor = Agent(obs_dim, act_dim).actor_mean
        actor.load_state_dict(state)
        pol = deterministic_policy(actor, mean, var, low, high)
        data, traj_returns = make_dataset(
            eval_env, pol, args.num_transitions, args.max_len, args.extra_steps, args.gamma_q, 20_000 + 100 * ds_id
        )
        path = dataset_paths(args)[0][ds_id]
        save_npz(
            path,
            **data,
            gamma=np.float32(args.gamma_q),
            env_id=np.str_(args.env_id),
            policy_return=np.float32(np.mean(traj_returns)),  # mean undiscounted return of the stored trajectories
            policy_step=np.int64(step),  # PPO step of the snapshot
            ppo_total_timesteps=np.int64(args.total_timesteps),
        )
        row = {
            "file": path, "id": ds_id, "snapshot_step": step, "snapshot_return": round(det_ret, 1),
            "trajectory_returns": [round(x, 1) for x in traj_returns], "n": int(len(data["rewards"])),
            "terminals": int(data["terminals"].sum()), "total_timesteps": args.total_timesteps, "seed": args.seed,
        }  # fmt: skip
        summary.append(row)
        print(json.dumps(row), flush=True)
    all_snaps = [(s[0], round(s[1], 1)) for s in snapshots]
    print(f"all snapshots (step, deterministic return): {all_snaps}")
    print(f"done in {time.time() - t0:.0f} s")
    summary_path = dataset_paths(args)[1]
    with open(summary_path + ".part", "w") as f:
        json.dump({"args": vars(args), "datasets": summary, "snapshots": all_snaps, "wall_s": time.time() - t0}, f)
    os.replace(summary_path + ".part", summary_path)
    print(f"wrote {', '.join(dataset_paths(args)[0])} and {summary_path}")
