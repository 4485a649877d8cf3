"""Steps per second of stable-baselines3 DQN, dqn.py and dqn_doubel.py, side by side in one run.

Every program runs as a subprocess with one torch thread (OMP_NUM_THREADS=1, --threads 1 or
torch.set_num_threads(1)), the same environment and the same settings: a 3x256 ReLU Q-network, batch 256, Adam
3e-4, gamma 0.99, one gradient step per environment step (train_freq 1) after --warmup steps, the target copied
every gradient step, epsilon-greedy exploration decaying over the first 10% of the run. The timed window is
the same for all: from the end of learning step --skip to the end of learning step --steps. Our scripts run
unchanged as `__main__` in a child that reads the wall clock and its CPU time whenever the script logs
losses/qf_loss (every 250 steps); stable-baselines3's window is read by a callback at the same two steps.
stable-baselines3 keeps its own defaults where ours have no counterpart: the Huber loss and gradient clipping at
norm 10. The programs take turns, the order rotating every round; the figures are medians over the rounds.

    python benchmarks/dqn_speed.py                                   # prints the table, writes nothing
    python benchmarks/dqn_speed.py --out benchmarks/results/dqn_speed.md --overwrite

Needs `pip install -r benchmarks/requirements-speed.txt` (stable-baselines3, a benchmark-only dependency).
"""

import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CLOCKED, ROOT, fail, gym_registry, parse_flags, provenance, run_checked, shown_dir  # noqa: E402

SB3 = "stable-baselines3 DQN"
OURS = ("dqn.py", "dqn_doubel.py")
LOG_EVERY = 250


@dataclass
class Args:
    env_ids: tuple[str, ...] = ("MinAtar/Breakout-v1", "LunarLander-v3")
    """environments, each timed on its own"""
    warmup: int = 1000
    """environment steps before learning starts (not timed)"""
    steps: int = 2000
    """learning steps per run (a multiple of 250)"""
    skip: int = 250
    """learning steps at the start of each run that are not timed (a multiple of 250, below --steps)"""
    rounds: int = 3
    """runs of each program per environment; the figure is the median"""
    threads: int = 1
    """torch threads of every run (and OMP_NUM_THREADS)"""
    programs: tuple[str, ...] = (SB3, *OURS)
    """which programs to run: 'stable-baselines3 DQN', dqn.py, dqn_doubel.py"""
    script_dir: str = str(ROOT)
    """folder that holds our two scripts (the repository root; or patched copies, to try a change)"""
    extra: str = ""
    """more flags for our scripts only"""
    out: str = ""
    """markdown file to write (empty: print only); an existing file is kept unless --overwrite"""
    overwrite: bool = False
    """allow --out to replace an existing file"""
    sb3_child: str = ""
    """internal: run stable-baselines3 once on this environment in this process and print its steps/s"""


def sb3_child(args):
    """One stable-baselines3 DQN run; prints 'SPS <steps/s>' for the timed window."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(args.threads)
    gym_registry([args.sb3_child])
    start, end = args.warmup + args.skip, args.warmup + args.steps
    clock = {}

    class Clock(BaseCallback):
        """Reads the clock after environment steps `start` and `end` (SB3 trains after each step's callback)."""

        def _on_step(self):
            if self.num_timesteps in (start, end):
                clock[self.num_timesteps] = time.perf_counter(), time.process_time()
            return True

    env = gym.make(args.sb3_child)
    model = DQN("MlpPolicy", env, learning_rate=3e-4, buffer_size=100_000, learning_starts=args.warmup,
                batch_size=256, gamma=0.99, train_freq=1, gradient_steps=1, target_update_interval=1,
                exploration_fraction=0.1, exploration_initial_eps=1.0, exploration_final_eps=0.05,
                policy_kwargs=dict(net_arch=[256, 256, 256]), seed=1, device="cpu", verbose=0)
    model.learn(total_timesteps=end, callback=Clock())
    for i, what in enumerate(("wall", "cpu")):
        print(f"SPS {what} {(end - start) / (clock[end][i] - clock[start][i])}")


def check(args):
    """Bad input stops here, before any run: one line on stderr, exit 2."""
    for name in ("warmup", "steps", "rounds", "threads"):
        if getattr(args, name) <= 0:
            fail(f"--{name} must be > 0, got {getattr(args, name)}")
    if args.steps % LOG_EVERY or args.skip % LOG_EVERY or not 0 <= args.skip < args.steps:
        fail(f"--steps and --skip must be multiples of {LOG_EVERY} with 0 <= --skip < --steps, "
             f"got --steps {args.steps} --skip {args.skip}")
    if not args.programs or len(set(args.programs)) != len(args.programs):
        fail("--programs must name at least one program, each once")
    if not args.env_ids:
        fail("--env-ids must name at least one environment")
    for program in args.programs:
        if program != SB3 and program not in OURS:
            fail(f"unknown program {program!r}; choose from {[SB3, *OURS]}")
        if program != SB3 and not (Path(args.script_dir) / program).is_file():
            fail(f"{program} is not in {args.script_dir}")
    if SB3 in args.programs:
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            fail("stable-baselines3 is not installed: pip install -r benchmarks/requirements-speed.txt")
    import warnings

    import gymnasium as gym

    registry = gym_registry(args.env_ids)
    for env_id in args.env_ids:
        if env_id not in registry:
            fail(f"unknown environment '{env_id}'")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            action_space = gym.make(env_id).action_space
        if not isinstance(action_space, gym.spaces.Discrete):
            fail(f"{env_id} has no discrete action space")
    if args.out:
        out = Path(args.out)
        if out.exists() and not args.overwrite:
            fail(f"{args.out} exists; pass --overwrite to replace it")
        if not out.resolve().parent.is_dir() or not os.access(out.resolve().parent, os.W_OK):
            fail(f"cannot write {args.out} (no such folder, or not writable)")




def run_once(program, env_id, args):
    """(steps per second, steps per CPU-second) of one run of `program` over the timed window."""
    start, end = args.warmup + args.skip, args.warmup + args.steps
    with tempfile.TemporaryDirectory() as cwd:
        if program == SB3:
            cmd = [sys.executable, __file__, "--sb3-child", env_id, "--warmup", str(args.warmup),
                   "--steps", str(args.steps), "--skip", str(args.skip), "--threads", str(args.threads)]
            proc = run_checked(cmd, cwd, args.threads, label=program)
            sps = {w[1]: float(w[2]) for w in map(str.split, proc.stdout.splitlines()) if w[:1] == ["SPS"]}
            return sps["wall"], sps["cpu"]
        cmd = [sys.executable, "-c", CLOCKED, str(Path(args.script_dir) / program), "--env-id", env_id, "--threads",
               str(args.threads), "--total-timesteps", str(end), "--learning-starts", str(args.warmup),
               "--eval-every", "0", "--log-every", str(LOG_EVERY), "--buffer-size", "100000", "--batch-size", "256",
               "--target-every", "1", "--train-frequency", "1", "--exploration-fraction", "0.1",
               *args.extra.split()]
        proc = run_checked(cmd, cwd, args.threads, label=program)
    clock = {int(w[1]): (float(w[2]), float(w[3])) for w in map(str.split, proc.stdout.splitlines())
             if w[:1] == ["CLOCK"]}
    if start not in clock or end not in clock:
        fail(f"{program} logged no losses/qf_loss at steps {start} and {end}: it did not train", code=1)
    return tuple((end - start) / (clock[end][i] - clock[start][i]) for i in (0, 1))


def busy_processes(limit=6):
    """The processes using the most CPU right now, other than this benchmark's (for the report)."""
    ps = subprocess.run(["ps", "-eo", "pid,ppid,pcpu,args", "--sort=-pcpu"], capture_output=True, text=True).stdout
    rows = []
    for line in ps.splitlines()[1:]:
        pid, ppid, pcpu, cmd = line.split(None, 3)
        if os.getpid() in (int(pid), int(ppid)) or float(pcpu) < 5 or cmd.startswith("ps "):
            continue
        cmd = " ".join(Path(w).name if w.startswith("/") else w for w in cmd.split()[:4])
        rows.append(f"{cmd[:70]} ({pcpu}%)")
    return rows[:limit]


def main(args):
    if args.sb3_child:
        return sb3_child(args)
    check(args)
    prov = provenance()
    busy_before = busy_processes()
    results = {(e, p): [] for e in args.env_ids for p in args.programs}
    loads = []
    n = len(args.programs)
    for env_id in args.env_ids:
        for r in range(args.rounds):
            for program in args.programs[r % n:] + args.programs[: r % n]:
                loads.append(os.getloadavg()[0])
                sps = run_once(program, env_id, args)
                if not all(math.isfinite(v) and v > 0 for v in sps):
                    fail(f"{program} gave a non-finite or non-positive rate ({sps})", code=1)
                results[env_id, program].append(sps)
                print(f"{env_id} round {r + 1}/{args.rounds}: {program:22s} {sps[0]:6.1f} steps/s, "
                      f"{sps[1]:6.1f} steps/CPU-s (load average {loads[-1]:.2f})", flush=True)
    busy_after = busy_processes()

    command = "python benchmarks/dqn_speed.py " + " ".join(a if " " not in a else repr(a) for a in sys.argv[1:])
    lines = [
        "# DQN family and stable-baselines3 DQN: steps per second during learning, one run",
        "",
        f"Command: `{command}`  ",
        f"Commit `{prov['commit']}`; {prov['machine']}; Python {prov['python']}, torch {prov['torch']}; "
        f"{prov['date']}.  ",
        f"{args.warmup} steps before learning, then {args.steps} learning steps (one gradient step of batch 256 per "
        f"environment step, target copied every step, 3x256 networks), the last {args.steps - args.skip} timed; "
        f"{args.threads} torch thread(s) per run; seed 1; {args.rounds} rounds per environment, the programs in "
        f"turn; our scripts from {shown_dir(args.script_dir)}{' with ' + args.extra if args.extra else ''}.  ",
        f"1-minute load average before each run: {min(loads):.2f} to {max(loads):.2f} on {os.cpu_count()} cores. "
        "Other busy processes (ps %CPU, averaged over each one's life) at the start: "
        + ("; ".join(busy_before) or "none") + ". At the end: " + ("; ".join(busy_after) or "none") + ".",
    ]
    for i, (unit, what) in enumerate((("steps/s", "Wall clock: steps per second, what a user waits for"),
                                      ("steps/CPU-s", "CPU time: steps per CPU-second of the process, what a step "
                                       "costs, much less moved by how many other jobs share the cores"))):
        value = {k: [r[i] for r in rs] for k, rs in results.items()}
        median = {k: statistics.median(v) for k, v in value.items()}
        lines += ["", f"{what}:", "",
                  f"| environment | program | {unit} (median) | each round | speed vs stable-baselines3 | time per "
                  "step vs `dqn.py` |", "|---|---|---|---|---|---|"]
        for env_id in args.env_ids:
            for p in args.programs:
                vs_sb3 = f"{median[env_id, p] / median[env_id, SB3]:.2f}x" if SB3 in args.programs else "-"
                vs_dqn = f"{median[env_id, 'dqn.py'] / median[env_id, p]:.2f}x" if "dqn.py" in args.programs else "-"
                name = p if p == SB3 else f"`{p}`"
                each = ", ".join(f"{v:.1f}" for v in value[env_id, p])
                lines.append(f"| {env_id} | {name} | {median[env_id, p]:.1f} | {each} | {vs_sb3} | {vs_dqn} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main(parse_flags(Args))
