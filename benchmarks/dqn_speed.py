"""Steps per second of dqn.py and dqn_doubel.py, side by side, on MinAtar/Breakout-v1 and LunarLander-v3.

Each script runs as a user would run it (a subprocess, --threads 1, OMP_NUM_THREADS=1), the two scripts in turn
so that a change in the machine's load hits both alike. The figure is the training-phase rate: environment steps
per second between two of the script's own charts/SPS log points after --learning-starts (one gradient step of
batch 256 per environment step), read from the TensorBoard events' wall times. A second part times one gradient
step in-process: dqn.py's loss, the same loss with the one-pass torch.cat forward of s and s' that dqn_doubel.py
uses, and dqn_doubel.py's loss, each with fused and with for-each Adam.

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
    """runs of each script per environment; the table gives the median"""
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


def update_ms(module, concat, fused, steps, env_id="MinAtar/Breakout-v1"):
    """Milliseconds per gradient step (batch 256) of a module's loss on a filled buffer."""
    torch.manual_seed(0)
    env = module.check_args(module.Args(env_id=env_id))
    space = env.observation_space
    rb = module.ReplayBuffer(10_000, space.shape, space.dtype, torch.device("cpu"))
    obs, _ = env.reset(seed=0)
    for _ in range(2_000):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rb.add(obs, next_obs, action, reward, terminated)
        obs = env.reset()[0] if terminated or truncated else next_obs
    obs_dim, n_actions = rb.observations[0].numel(), int(env.action_space.n)
    q_network, target_network = module.QNetwork(obs_dim, n_actions), module.QNetwork(obs_dim, n_actions)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=3e-4, fused=fused)

    def loss_fn(data):
        if module is dqn_doubel:
            return dqn_doubel.dqn_loss(q_network, target_network, data, 0.99, 0.2)[0]
        if concat:  # dqn.py's loss, but with dqn_doubel.py's single forward pass over torch.cat([s, s'])
            feat_sa, _ = q_network.features(torch.cat([data.observations, data.next_observations])).chunk(2)
            with torch.no_grad():
                target = data.rewards + 0.99 * (1 - data.dones) * target_network(data.next_observations).max(1).values
            q_sa = q_network.head(feat_sa).gather(1, data.actions[:, None]).view(-1)
            return torch.nn.functional.mse_loss(q_sa, target)
        return dqn.dqn_loss(q_network, target_network, data, 0.99)[0]

    times = []
    for i in range(steps + 20):
        data = rb.sample(256)
        start = time.perf_counter()
        loss = loss_fn(data)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if i >= 20:
            times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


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
        f"median of {args.repeats} runs each, the scripts alternated:",
        "",
        "| environment | dqn.py | dqn_doubel.py | dqn_doubel / dqn |",
        "|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for env_id in args.env_ids:
            sps = {"dqn.py": [], "dqn_doubel.py": []}
            for r in range(args.repeats):
                for script in sps:
                    cwd = Path(tmp) / f"{env_id.replace('/', '-')}-{script}-{r}"
                    cwd.mkdir()
                    sps[script].append(training_sps(script, env_id, args, cwd))
                    print(f"{env_id} {script} run {r}: {sps[script][-1]:.1f} steps/s", flush=True)
            a, b = statistics.median(sps["dqn.py"]), statistics.median(sps["dqn_doubel.py"])
            lines.append(f"| {env_id} | {a:.0f} | {b:.0f} | {b / a:.2f} |")
    if args.update_steps > 0:
        lines += ["", f"One gradient step in-process (MinAtar/Breakout-v1, batch 256, 1 thread), median of "
                  f"{args.update_steps}, ms:", "", "| loss | fused Adam | for-each Adam |", "|---|---|---|"]
        for name, module, concat in [("dqn.py (phi(s) alone)", dqn, False),
                                     ("dqn.py with the torch.cat([s, s']) pass", dqn, True),
                                     ("dqn_doubel.py", dqn_doubel, True)]:
            fused, foreach = (update_ms(module, concat, f, args.update_steps) for f in (True, False))
            lines.append(f"| {name} | {fused:.2f} | {foreach:.2f} |")
            print(lines[-1], flush=True)
    lines += ["", f"Load average after: {os.getloadavg()[0]:.2f}"]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
