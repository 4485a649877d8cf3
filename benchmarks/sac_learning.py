"""Learning curves of the SAC family on one environment: returns and squared Bellman error (the paper's Fig. 4).

Runs each script with its own defaults (sac.py: Polyak targets; sac_doubel*.py: --target-every 10 --lam 0.1)
for --steps environment steps and each seed, two runs at a time with one thread each, then writes
benchmarks/results/sac_learning_<env>.md (final evaluation returns, mean over seeds) and a PNG of the curves.

    python benchmarks/sac_learning.py --env-id Hopper-v4 --steps 30000 --seeds 1
"""

import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import tyro  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = {"SAC": ["sac.py"], "SAC (T10)": ["sac.py", "--target-every", "10"], "DouBel": ["sac_doubel.py"],
            "DouBel (NB)": ["sac_doubel_nb.py"]}


@dataclass
class Args:
    env_id: str = "Hopper-v4"
    """environment of every run"""
    steps: int = 30_000
    """environment steps per run"""
    seeds: list[int] = field(default_factory=lambda: [1])
    """seeds; every variant runs each"""
    variants: list[str] = field(default_factory=lambda: ["SAC", "DouBel", "DouBel (NB)"])
    """which of SAC, 'SAC (T10)', DouBel, 'DouBel (NB)'"""
    eval_every: int = 5000
    """--eval-every of every run"""
    learning_starts: int = 10_000
    """--learning-starts of every run"""
    workers: int = 2
    """runs at a time, one thread each"""
    workdir: str = "runs_benchmark"
    """where the runs write their TensorBoard folders"""


def run(args, variant, seed):
    script, *flags = VARIANTS[variant]
    out = Path(args.workdir) / f"{variant.replace(' ', '_').replace('(', '').replace(')', '')}__{seed}"
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(ROOT / script), "--env-id", args.env_id, "--total-timesteps", str(args.steps),
           "--seed", str(seed), "--threads", "1", "--eval-every", str(args.eval_every),
           "--learning-starts", str(args.learning_starts), *flags]
    start = time.time()
    subprocess.run(cmd, cwd=out, env=dict(os.environ, OMP_NUM_THREADS="1"), check=True, capture_output=True)
    (run_dir,) = sorted((out / "runs").iterdir())[-1:]
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    curves = {tag: np.array([(e.step, e.value) for e in acc.Scalars(tag)])
              for tag in ("eval/episodic_return", "losses/bellman_error", "losses/qf_loss")}
    print(f"{variant} seed {seed}: final eval return {curves['eval/episodic_return'][-1, 1]:.1f} "
          f"({time.time() - start:.0f} s)", flush=True)
    return variant, seed, curves, " ".join(cmd[1:]).replace(str(ROOT) + "/", "")


def main(args):
    for variant in args.variants:
        if variant not in VARIANTS:
            sys.exit(f"unknown variant {variant!r}; choose from {list(VARIANTS)}")
    jobs = [(v, s) for s in args.seeds for v in args.variants]
    with ThreadPoolExecutor(args.workers) as pool:
        results = list(pool.map(lambda job: run(args, *job), jobs))

    env = args.env_id.split("-")[0].lower()
    out_dir = ROOT / "benchmarks" / "results"
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    rows = []
    for variant in args.variants:
        runs = [c for v, _, c, _ in results if v == variant]
        for ax, tag in zip(axes, ("eval/episodic_return", "losses/bellman_error")):
            steps = runs[0][tag][:, 0]
            values = np.stack([c[tag][:, 1] for c in runs])
            ax.plot(steps, values.mean(0), label=variant)
            if len(runs) > 1:
                ax.fill_between(steps, values.min(0), values.max(0), alpha=0.2)
        finals = [c["eval/episodic_return"][-1, 1] for c in runs]
        rows.append(f"| {variant} | {np.mean(finals):.1f} | {', '.join(f'{f:.1f}' for f in finals)} |")
    axes[0].set(title=f"{args.env_id}: deterministic evaluation return", xlabel="environment steps")
    axes[1].set(title="squared soft Bellman error of the current critics", xlabel="environment steps", yscale="log")
    axes[0].legend()
    fig.tight_layout()
    png = out_dir / f"sac_learning_{env}.png"
    fig.savefig(png, dpi=100)

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()
    cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    lines = [f"# SAC family on {args.env_id}, {args.steps} steps", "",
             f"Command: `python benchmarks/sac_learning.py {' '.join(sys.argv[1:])}`  ",
             f"Commit `{commit}`; {cpu}, {os.cpu_count()} cores, one torch thread per run; seeds {args.seeds}; "
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.", "",
             "| variant | final eval return (mean) | per seed |", "|---|---|---|", *rows, "",
             f"![curves]({png.name})", "", "Each run:", ""]
    lines += [f"- `python {cmd}`" for _, _, _, cmd in results]
    (out_dir / f"sac_learning_{env}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(tyro.cli(Args))
