"""stable-baselines3 2.9.2's SAC with sac.py's flags, evaluation and TensorBoard tags: a baseline, not a tutorial.

The paper's SAC is stable-baselines3's SAC with its MuJoCo settings. This script runs that library on the same
settings and logs what sac.py logs, so that the sweep's `sb3-baseline` grid (Walker2d-v4, 100K steps, 5 seeds)
checks that our sac.py is as strong as the library, with the same target entropy (MBPO's) on both sides:

    python benchmarks/sb3_sac.py --env-id Walker2d-v4 --seed 1 --total-timesteps 100000 --threads 1

stable-baselines3 is not in requirements.txt: `pip install -r benchmarks/requirements-speed.txt`. There is no
checkpoint: a stopped run starts again from scratch. Run folder and tags: docs/conventions.md.
"""

import math
import os
import signal
import sys
import time
import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from common import fail, parse_flags
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams


@dataclass
class Args:
    """Flags of this benchmark; those it shares with sac.py have sac.py's names and defaults."""
    exp_name: str = "sb3_sac"
    """the name of this experiment, part of the run folder's name"""
    seed: int = 1
    """seed of Python, NumPy, torch and the environment (stable-baselines3's seed=)"""
    cuda: bool = True
    """use CUDA when it is available"""
    threads: int = 1
    """torch CPU threads (0: torch's default, all cores); 1 keeps a run fast when other jobs share the cores"""
    env_id: str = "Hopper-v4"
    """the Gymnasium id of a continuous-action environment"""
    total_timesteps: int = 1_000_000
    """environment steps in the whole run"""
    buffer_size: int = 1_000_000
    """replay buffer capacity"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """Polyak coefficient of the targets"""
    batch_size: int = 256
    """minibatch size of each gradient step"""
    learning_starts: int = 10_000
    """steps of uniformly random actions before the first gradient step"""
    learning_rate: float = 3e-4
    """Adam learning rate of the actor, the critics and the temperature"""
    target_entropy: float | None = None
    """target entropy of the temperature; default: MBPO's value for the environment, else -dim(A)"""
    eval_every: int = 10_000
    """evaluate the deterministic policy every N environment steps (0: never)"""
    eval_episodes: int = 5
    """episodes per evaluation"""
    log_every: int = 1_000
    """write the losses and SPS to TensorBoard every N environment steps"""


# Target entropies of MBPO (Janner et al., 2019), as in sac.py and the paper's Table 3; -dim(A) elsewhere.
MBPO_TARGET_ENTROPY = {"Hopper": -1.0, "Walker2d": -3.0, "Ant": -4.0, "HalfCheetah": -3.0, "Humanoid": -2.0}
# stable-baselines3's logger keys -> sac.py's tags (SB3's critic_loss is the mean over the two critics, like ours)
LOSS_TAGS = {"train/critic_loss": "losses/qf_loss", "train/actor_loss": "losses/actor_loss",
             "train/ent_coef": "losses/alpha", "train/ent_coef_loss": "losses/alpha_loss"}


def make_env(env_id):
    """gym.make; an id that cannot be made is bad input, Gymnasium's "out of date" warning (the -v4 tasks) is muted."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*is out of date.*")
        try:
            return gym.make(env_id)
        except Exception as e:
            fail(f"cannot make environment '{env_id}': {type(e).__name__}: {(str(e).splitlines() or [''])[0]}")


def check_args(args):
    """Bad input stops here, before any work: one line on stderr, exit 2. Returns the training environment."""
    for name, value in vars(args).items():
        if isinstance(value, float) and not math.isfinite(value):
            fail(f"--{name.replace('_', '-')} must be finite, got {value}")
    if not 0.0 <= args.gamma <= 1.0 or not args.learning_rate > 0 or not 0.0 < args.tau <= 1.0:
        fail(f"--gamma must be in [0, 1], --tau in (0, 1] and --learning-rate > 0, "
             f"got {args.gamma}, {args.tau} and {args.learning_rate}")
    if not 0 <= args.seed < 2**32:
        fail(f"--seed must be in [0, 2**32), got {args.seed}")
    if not args.exp_name or args.exp_name in (".", "..") or any(c in args.exp_name for c in "/\\" + os.sep):
        fail(f"--exp-name must be a plain folder name (no path separators), got '{args.exp_name}'")
    for name in ("total_timesteps", "buffer_size", "batch_size", "eval_episodes", "log_every"):
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if args.learning_starts < 1 or args.eval_every < 0 or args.threads < 0:
        fail("--learning-starts must be >= 1, --eval-every and --threads >= 0")
    if args.env_id not in gym.registry:
        fail(f"unknown environment '{args.env_id}' (not in Gymnasium's registry)")
    env = make_env(args.env_id)
    if not isinstance(env.action_space, gym.spaces.Box):
        fail(f"SAC needs a continuous (Box) action space; {args.env_id} has {env.action_space}")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        fail(f"SAC here needs a flat Box observation space; {args.env_id} has {env.observation_space}")
    return env


def evaluate(model, env, episodes):
    """Mean undiscounted return of the deterministic policy (tanh of the mean) over `episodes` episodes."""
    returns = []
    for _ in range(episodes):
        obs, _ = env.reset()
        done, episodic_return = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            episodic_return += float(reward)
            done = terminated or truncated
        returns.append(episodic_return)
    return float(np.mean(returns))


if __name__ == "__main__":
    args = parse_flags(Args)
    try:
        from stable_baselines3 import SAC
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.logger import Logger
        from stable_baselines3.common.monitor import Monitor
    except ImportError:
        fail("stable-baselines3 is not installed: pip install -r benchmarks/requirements-speed.txt")
    env = Monitor(check_args(args))  # Monitor: each finished episode's return and length in its info["episode"]

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    eval_env = make_env(args.env_id)
    eval_env.reset(seed=args.seed + 10_000)
    target_entropy = args.target_entropy
    if target_entropy is None:
        target_entropy = MBPO_TARGET_ENTROPY.get(args.env_id.split("-")[0], -float(env.action_space.shape[0]))
    # Learning starts one step later than in sac.py: SB3 acts randomly for steps 1..learning_starts like sac.py,
    # but trains after step N only when N > learning_starts (sac.py: N >= learning_starts), one gradient step fewer
    model = SAC("MlpPolicy", env, learning_rate=args.learning_rate, buffer_size=args.buffer_size,
                learning_starts=args.learning_starts, batch_size=args.batch_size, tau=args.tau, gamma=args.gamma,
                train_freq=1, gradient_steps=1, ent_coef="auto", target_entropy=float(target_entropy),
                policy_kwargs=dict(net_arch=[256, 256]), seed=args.seed, device=device, verbose=0)
    model.set_logger(Logger(folder=None, output_formats=[]))  # no SB3 files: its values are read back below

    for i in range(10_000):  # runs/<env>__<exp>__<seed>__<time>, or _1, _2 ...: never another run's folder
        run_dir = os.path.join("runs", f"{args.env_id.replace('/', '-')}__{args.exp_name}__{args.seed}__"
                                       f"{int(time.time())}" + (f"_{i}" if i else ""))
        try:
            os.makedirs(run_dir)
            break
        except FileExistsError:
            continue
        except OSError as e:
            fail(f"cannot create the run folder {run_dir}: {e.strerror}")
    writer = SummaryWriter(run_dir, flush_secs=10)
    table = "\n".join(f"|{key}|{value}|" for key, value in vars(args).items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
    flags = {k: v if isinstance(v, (bool, int, float, str)) else str(v) for k, v in vars(args).items()}
    for summary in hparams(flags, {"eval/episodic_return": 0.0, "charts/episodic_return": 0.0}):
        writer.file_writer.add_summary(summary)

    stop, diverged = [], []  # SIGTERM / SIGINT: finish the step, close the log, exit 128 + the signal

    def on_signal(signum, _):
        if stop and signum == signal.SIGINT:
            os.write(2, b"quit at once\n")
            sys.exit(130)
        stop.append(signum)
        os.write(2, b"stopping after this step (no checkpoint: a rerun starts from scratch)\n")

    class Logging(BaseCallback):
        """sac.py's logging and evaluation. SB3 calls it after each env step N (num_timesteps = N), before that
        step's transition is stored and its gradient step is taken."""

        def _on_training_start(self):
            self.last_return, self.window = float("nan"), (0, time.time())

        def _on_step(self):
            step = self.num_timesteps
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.last_return = float(info["episode"]["r"])
                    writer.add_scalar("charts/episodic_return", self.last_return, step)
                    writer.add_scalar("charts/episodic_length", info["episode"]["l"], step)
            if step % args.log_every == 0:
                values = self.model.logger.name_to_value  # the last gradient step's values (step - 1)
                for key, tag in LOSS_TAGS.items():
                    if key in values:
                        writer.add_scalar(tag, values[key], step)
                        if not math.isfinite(values[key]):
                            diverged.append(f"diverged at step {step}: {tag} is {values[key]}")
                sps = int((step - self.window[0]) / (time.time() - self.window[1]))
                self.window = step, time.time()
                writer.add_scalar("charts/SPS", sps, step)
                if step % (5 * args.log_every) == 0:
                    print(f"step={step} return={self.last_return:.1f} SPS={sps}", flush=True)
            if args.eval_every > 0 and step % args.eval_every == 0:
                eval_return = evaluate(self.model, eval_env, args.eval_episodes)
                writer.add_scalar("eval/episodic_return", eval_return, step)
                print(f"step={step} eval_return={eval_return:.1f}", flush=True)
            return not (stop or diverged)

    handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    print(f"run: {run_dir} (stable-baselines3 SAC, device {device}, {torch.get_num_threads()} threads, "
          f"target entropy {target_entropy})", flush=True)
    try:
        model.learn(total_timesteps=args.total_timesteps, callback=Logging())
        if diverged:
            print(f"sb3_sac.py: error: {diverged[0]}", file=sys.stderr)
            sys.exit(3)
        if stop:
            print(f"stopped by signal {stop[0]} at step {model.num_timesteps}", flush=True)
            sys.exit(128 + stop[0])
    finally:  # an interrupted run keeps everything it has logged
        writer.close()
        env.close()
        eval_env.close()
        for s, handler in handlers.items():
            signal.signal(s, handler)
