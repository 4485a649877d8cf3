"""Steps per second of sac.py, sac_doubel.py and sac_doubel_nb.py during learning, measured side by side.

Each round runs the three scripts one after the other with the same flags (the order rotates every round), and
reads the learning-phase speed from the wall-clock times of their own TensorBoard events: (last logged step -
first logged step) / (time between them). The figures are medians over the rounds; the 1-minute load average
before each run is recorded, because on a shared 2-core machine other processes change the absolute numbers.

    python benchmarks/sac_speed.py --steps 3000 --rounds 3 --threads 1
    python benchmarks/sac_speed.py --compile    # the same with --compile (~30 s of compilation per run)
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

import tyro
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ["sac.py", "sac_doubel.py", "sac_doubel_nb.py"]


@dataclass
class Args:
    env_id: str = "Hopper-v4"
    """environment of every run"""
    steps: int = 3000
    """learning steps timed per run (after a 1000-step random warm-up that is not timed)"""
    rounds: int = 3
    """runs of each script; the figure is the median"""
    threads: int = 1
    """--threads of every run"""
    compile: bool = False
    """pass --compile to every run (its first logged window holds the compilation and is not timed)"""
    target_every: int = 10
    """--target-every of every run, so the three differ only by the idea"""
    out: str = str(ROOT / "benchmarks" / "results" / "sac_speed.md")
    """markdown file to write"""


def learning_sps(run_dir, skip):
    """Steps per second between the `skip`-th and the last logged losses/qf_loss event."""
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    events = acc.Scalars("losses/qf_loss")[skip:]
    return (events[-1].step - events[0].step) / (events[-1].wall_time - events[0].wall_time)


def run_once(script, args, workdir):
    warmup, log_every = 1000, 250
    cmd = [sys.executable, str(ROOT / script), "--env-id", args.env_id, "--threads", str(args.threads),
           "--total-timesteps", str(warmup + args.steps), "--learning-starts", str(warmup), "--eval-every", "0",
           "--log-every", str(log_every), "--target-every", str(args.target_every)]
    if args.compile:
        cmd.append("--compile")
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    load = os.getloadavg()[0]
    subprocess.run(cmd, cwd=workdir, env=env, check=True, capture_output=True)
    (run_dir,) = [p for p in (Path(workdir) / "runs").iterdir()]
    # skip the first window (warm-up of the allocator; with --compile, the compilation)
    sps = learning_sps(run_dir, skip=1 if not args.compile else 2)
    subprocess.run(["rm", "-rf", str(run_dir)], check=True)
    return sps, load


def main(args):
    results = {script: [] for script in SCRIPTS}
    loads = []
    for r in range(args.rounds):
        order = SCRIPTS[r % 3:] + SCRIPTS[: r % 3]
        for script in order:
            with tempfile.TemporaryDirectory() as workdir:
                sps, load = run_once(script, args, workdir)
            results[script].append(sps)
            loads.append(load)
            print(f"round {r}: {script:18s} {sps:6.1f} steps/s  (load average {load:.2f})", flush=True)

    median = {s: statistics.median(v) for s, v in results.items()}
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()
    cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
               platform.processor())
    command = "python benchmarks/sac_speed.py " + " ".join(sys.argv[1:])
    lines = [
        "# SAC family: steps per second during learning",
        "",
        f"Command: `{command}`  ",
        f"Commit: `{commit}`; machine: {cpu}, {os.cpu_count()} cores, torch threads {args.threads}; "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}  ",
        f"{args.env_id}, --target-every {args.target_every}, {args.steps} timed learning steps per run, "
        f"{args.rounds} rounds, compile={args.compile}, seed 1. "
        f"1-minute load average before the runs: {min(loads):.2f} to {max(loads):.2f} "
        "(above the thread count means other processes shared the cores).",
        "",
        "| script | steps/s (median) | all rounds | time per step vs sac.py |",
        "|---|---|---|---|",
    ]
    for script in SCRIPTS:
        ratio = median["sac.py"] / median[script]
        rounds = ", ".join(f"{v:.1f}" for v in results[script])
        lines.append(f"| `{script}` | {median[script]:.1f} | {rounds} | {ratio:.2f}x |")
    lines += ["", "The paper reports DouBel at ~1.2x and DouBel (NB) at ~1.5x the execution time of SAC (App. A.1)."]
    text = "\n".join(lines) + "\n"
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main(tyro.cli(Args))
