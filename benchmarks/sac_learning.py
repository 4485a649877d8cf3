"""Learning curves of the SAC family on one environment: returns and squared Bellman error (the paper's Fig. 4).

Runs each script with its own defaults (sac.py: Polyak targets; sac_doubel*.py: --target-every 10 --lam 0.1)
for --steps environment steps and each seed, two runs at a time with one thread each, then writes
sac_learning_<env>.md (final evaluation returns, mean over seeds) and a PNG of the curves into --out-dir: by default
a fresh runs_benchmark/sac_learning__<unix time>/ (the committed page: `--out-dir benchmarks/results --overwrite`).
A run that fails stops the benchmark: its last stderr lines are shown and the exit code is 1.

    python benchmarks/sac_learning.py --env-id Hopper-v4 --steps 30000 --seeds 1
"""

import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, fail, parse_flags, provenance, read_scalars  # noqa: E402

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
    out_dir: str | None = None
    """folder of sac_learning_<env>.md/.png (default: a fresh runs_benchmark/sac_learning__<unix time>/)"""
    overwrite: bool = False
    """replace sac_learning_<env>.md/.png already in --out-dir (otherwise refused before any run)"""
    workdir: str | None = None
    """where the runs write their TensorBoard folders (default: <out-dir>/runs)"""


TAGS = ("eval/episodic_return", "losses/bellman_error", "losses/qf_loss")


def check_args(args):
    """Bad input and an output that would replace a file: one line, exit 2, before any run."""
    for name in ("steps", "eval_every", "workers"):
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.learning_starts < 0:
        fail(f"--learning-starts must be >= 0, got {args.learning_starts}")
    if args.eval_every > args.steps:
        fail(f"--eval-every ({args.eval_every}) exceeds --steps ({args.steps}): no evaluation would be logged")
    if not args.seeds or any(not 0 <= s < 2**32 for s in args.seeds):
        fail(f"--seeds must be one or more seeds in [0, 2^32), got {args.seeds}")
    for variant in args.variants:
        if variant not in VARIANTS:
            fail(f"unknown variant {variant!r}; choose from {list(VARIANTS)}")
    if not args.variants:
        fail("no --variants given")
    if args.out_dir is None:
        args.out_dir = str(ROOT / "runs_benchmark" / f"sac_learning__{int(time.time())}")
    out = Path(args.out_dir)
    if out.exists() and not out.is_dir():
        fail(f"--out-dir {out} is a file, not a folder")
    env = args.env_id.split("-")[0].lower()
    taken = [p for p in (out / f"sac_learning_{env}.md", out / f"sac_learning_{env}.png") if p.exists()]
    if taken and not args.overwrite:
        fail(f"{taken[0]} exists; pass --overwrite to replace it, or choose another --out-dir")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".sac_learning_probe_"):
            pass
    except OSError as e:
        fail(f"--out-dir {out} is not writable: {e.strerror or e}")
    if args.workdir is None:
        args.workdir = str(out / "runs")


def run(args, variant, seed):
    """One training run as a subprocess in its own folder; (variant, seed, curves, command) or (.., None, stderr)."""
    script, *flags = VARIANTS[variant]
    out = Path(args.workdir) / f"{variant.replace(' ', '_').replace('(', '').replace(')', '')}__{seed}"
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(ROOT / script), "--env-id", args.env_id, "--total-timesteps", str(args.steps),
           "--seed", str(seed), "--threads", "1", "--eval-every", str(args.eval_every),
           "--learning-starts", str(args.learning_starts), *flags]
    start = time.time()
    p = subprocess.run(cmd, cwd=out, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True)
    command = " ".join(cmd[1:]).replace(str(ROOT) + "/", "")
    runs = sorted((out / "runs").iterdir()) if (out / "runs").is_dir() else []
    if p.returncode != 0 or not runs:
        tail = "\n".join(p.stderr.strip().splitlines()[-5:]) or "(no stderr)"
        print(f"FAILED {variant} seed {seed} (exit code {p.returncode}): python {command}\n{tail}", flush=True)
        return variant, seed, None, command
    scalars = read_scalars(runs[-1])
    missing = [t for t in TAGS if not scalars.get(t)]
    if missing:
        print(f"FAILED {variant} seed {seed}: no {', '.join(missing)} logged in {runs[-1]}", flush=True)
        return variant, seed, None, command
    curves = {tag: np.array(scalars[tag]) for tag in TAGS}
    print(f"{variant} seed {seed}: final eval return {curves['eval/episodic_return'][-1, 1]:.1f} "
          f"({time.time() - start:.0f} s)", flush=True)
    return variant, seed, curves, command


def main(args):
    check_args(args)
    jobs = [(v, s) for s in args.seeds for v in args.variants]
    with ThreadPoolExecutor(args.workers) as pool:
        results = list(pool.map(lambda job: run(args, *job), jobs))
    failed = [(v, s) for v, s, c, _ in results if c is None]
    if failed:
        fail(f"{len(failed)} of {len(results)} runs failed ({', '.join(f'{v} seed {s}' for v, s in failed)}; "
             "their last stderr lines are above); no report written", code=1)

    env = args.env_id.split("-")[0].lower()
    out_dir = Path(args.out_dir)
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

    prov = provenance()
    lines = [f"# SAC family on {args.env_id}, {args.steps} steps", "",
             f"Command: `python benchmarks/sac_learning.py {' '.join(sys.argv[1:])}`  ",
             f"Commit `{prov['commit']}`; {prov['machine']}, one torch thread per run; seeds {args.seeds}; "
             f"{prov['date']}.", "",
             "| variant | final eval return (mean) | per seed |", "|---|---|---|", *rows, "",
             f"![curves]({png.name})", "", "Each run:", ""]
    lines += [f"- `python {cmd}`" for _, _, _, cmd in results]
    (out_dir / f"sac_learning_{env}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(parse_flags(Args))
