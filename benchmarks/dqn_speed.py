"""Steps per second of dqn.py and dqn_doubel.py, side by side, on MinAtar/Breakout-v1 and LunarLander-v3.

Each script runs as a user would run it (a subprocess, --threads 1, OMP_NUM_THREADS=1), the two scripts in turn
so that a change in the machine's load hits both alike. The figure is the training-phase rate: environment steps
per second between two of the script's own charts/SPS log points after --learning-starts (one gradient step of
batch 256 per environment step), read from the TensorBoard events' wall times. A second part times one gradient
step in-process: dqn.py's loss and dqn_doubel.py's loss, each with fused and with for-each Adam, taking their
steps in turn.

    python benchmarks/dqn_speed.py            # writes benchmarks/results/dqn_speed.md
"""

import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # the scripts, imported for their loss functions

import dqn  # noqa: E402
import dqn_doubel  # noqa: E402


@dataclass
class Args:
    env_ids: tuple[str, ...] = ("MinAtar/Breakout-v1", "LunarLander-v3")
    """environments to time"""
    repeats: int = 2
    """runs of each script per environment; the table gives the median (0: skip that part)"""
    learning_starts: int = 1_000
    """environment steps before the first gradient step"""
    measure_steps: int = 2_000
    """training steps timed, after as many again of warm-up past --learning-starts"""
    update_steps: int = 200
    """gradient steps timed in-process per variant (0: skip that part)"""
    out: str = str(ROOT / "benchmarks" / "results" / "dqn_speed.md")
    """where the markdown table goes"""


def training_sps(script, env_id, args, cwd):
    """Environment steps per second of `script` between two log points after learning has started."""
    warm = args.learning_starts + args.measure_steps // 2
    total = warm + args.measure_steps
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, str(ROOT / script), "--env-id", env_id, "--threads", "1", "--total-timesteps", str(total),
           "--learning-starts", str(args.learning_starts), "--eval-every", "0", "--log-every", "500",
           "--buffer-size", "100000"]
    subprocess.run(cmd, cwd=cwd, env=env, check=True, capture_output=True)
    run_dir = max((Path(cwd) / "runs").iterdir(), key=lambda p: p.stat().st_mtime)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    points = {e.step: e.wall_time for e in acc.Scalars("charts/SPS")}
    assert "losses/qf_loss" in acc.Tags()["scalars"]  # it did train
    return (total - warm) / (points[total] - points[warm])


def update_ms(steps, env_id="MinAtar/Breakout-v1"):
    """Milliseconds per gradient step (batch 256) of each loss variant with fused and for-each Adam.

    The variants take their steps in turn, one each per round, so that the machine's changing load hits all alike.
    Returns {(variant, fused): median ms}.
    """
    torch.manual_seed(0)
    env = dqn.check_args(dqn.Args(env_id=env_id))
    space = env.observation_space
    rb = dqn.ReplayBuffer(10_000, space.shape, space.dtype, torch.device("cpu"))
    obs, _ = env.reset(seed=0)
    for _ in range(2_000):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rb.add(obs, next_obs, action, reward, terminated)
        obs = env.reset()[0] if terminated or truncated else next_obs
    obs_dim, n_actions = rb.observations[0].numel(), int(env.action_space.n)

    losses = {VARIANTS[0]: lambda q, t, data: dqn.dqn_loss(q, t, data, 0.99)[0],
              VARIANTS[1]: lambda q, t, data: dqn_doubel.dqn_loss(q, t, data, 0.99, 0.2)[0]}
    runs = {}
    for variant in VARIANTS:
        for fused in (True, False):
            q_network, target_network = dqn.QNetwork(obs_dim, n_actions), dqn.QNetwork(obs_dim, n_actions)
            optimizer = torch.optim.Adam(q_network.parameters(), lr=3e-4, fused=fused)
            runs[variant, fused] = (q_network, target_network, optimizer, [])
    for i in range(steps + 20):
        data = rb.sample(256)
        for (variant, _), (q_network, target_network, optimizer, times) in runs.items():
            start = time.perf_counter()
            loss = losses[variant](q_network, target_network, data)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if i >= 20:  # after a warm-up
                times.append(time.perf_counter() - start)
    return {key: 1000 * statistics.median(run[3]) for key, run in runs.items()}


VARIANTS = ("dqn.py", "dqn_doubel.py")


def machine():
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor())
    return (f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}, torch {torch.__version__}")


if __name__ == "__main__":
    args = tyro.cli(Args)
    torch.set_num_threads(1)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "dqn.py", "dqn_doubel.py"], cwd=ROOT,
                           capture_output=True, text=True).stdout
    load_before = os.getloadavg()
    lines = [
        "# DQN family: steps per second",
        "",
        f"Command: `python benchmarks/dqn_speed.py --repeats {args.repeats} --learning-starts {args.learning_starts}"
        f" --measure-steps {args.measure_steps} --update-steps {args.update_steps}`  ",
        f"Commit: {commit.strip()}{' (dqn*.py modified)' if dirty else ''}; machine: {machine()}  ",
        f"Date: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; load average before: "
        f"{load_before[0]:.2f} (the machine is shared: figures move with its load)",
        "",
        "Training-phase steps per second (one gradient step of batch 256 per environment step, --threads 1, seed 1),",
        f"median of {args.repeats} runs each (each run in brackets), the scripts alternated:",
        "",
        "| environment | dqn.py | dqn_doubel.py | dqn_doubel / dqn |",
        "|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for env_id in args.env_ids if args.repeats > 0 else ():
            sps = {"dqn.py": [], "dqn_doubel.py": []}
            for r in range(args.repeats):
                for script in sps:
                    cwd = Path(tmp) / f"{env_id.replace('/', '-')}-{script}-{r}"
                    cwd.mkdir()
                    sps[script].append(training_sps(script, env_id, args, cwd))
                    print(f"{env_id} {script} run {r}: {sps[script][-1]:.1f} steps/s", flush=True)
            a, b = statistics.median(sps["dqn.py"]), statistics.median(sps["dqn_doubel.py"])
            each = {script: ", ".join(f"{v:.0f}" for v in values) for script, values in sps.items()}
            lines.append(f"| {env_id} | {a:.0f} ({each['dqn.py']}) | {b:.0f} ({each['dqn_doubel.py']}) | {b / a:.2f} |")
    if args.update_steps > 0:
        lines += ["", f"One gradient step in-process (MinAtar/Breakout-v1, batch 256, 1 thread), median of "
                  f"{args.update_steps}, the four variants in turn, ms:", "",
                  "| loss | fused Adam | for-each Adam |", "|---|---|---|"]
        ms = update_ms(args.update_steps)
        for variant in VARIANTS:
            lines.append(f"| {variant} | {ms[variant, True]:.2f} | {ms[variant, False]:.2f} |")
            print(lines[-1], flush=True)
    lines += ["", f"Load average after: {os.getloadavg()[0]:.2f}"]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
