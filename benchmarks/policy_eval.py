"""The paper's Table 1 and Fig. 2 (Sec. 6.1): eight policy-evaluation columns over the datasets and seeds.

Each (dataset, column, seed) is one `fqe_offline.py --out-json` subprocess on one thread; `--workers` of them run at
a time. Finished runs are kept as JSON under `--raw-dir` and skipped on a rerun, so an interrupted benchmark resumes.
After each dataset the report is rewritten: `benchmarks/results/policy_eval.md` (mean and 95% CI of the final
squared distance to q_true, the paper's numbers beside ours) and one PNG of curves per dataset.

Usage: python benchmarks/policy_eval.py --seeds 5 --workers 2
"""

import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parent.parent

ALL_DATASETS = (
    "Hopper.1", "Walker2d.1", "HalfCheetah.1", "Ant.1",
    "Hopper.0", "Walker2d.0", "HalfCheetah.0", "Ant.0",
    "Hopper.2", "Walker2d.2", "HalfCheetah.2", "Ant.2",
)  # fmt: skip


@dataclass
class Args:
    datasets: tuple[str, ...] = ALL_DATASETS
    """dataset names under datasets/ (without .npz), run in this order"""
    seeds: int = 5
    """seeds 1..N per (dataset, column)"""
    num_steps: int = 10000
    """gradient steps per run (Table 1: 10K)"""
    eval_every: int = 50
    """gradient steps between evaluations"""
    workers: int = 2
    """runs at a time (one thread each)"""
    doubel_lam: float = 1.0
    """lam of DouBel (Table 1: 1)"""
    bc_lam: float = 1.0
    """lam of BC's model losses (the paper does not say; 1, as DouBel's)"""
    raw_dir: str = "benchmarks/results/policy_eval_raw"
    """one JSON per finished run"""
    out_md: str = "benchmarks/results/policy_eval.md"
    """the report"""
    report_only: bool = False
    """rewrite the report from the runs already in --raw-dir, run nothing"""
    run_command: str = ""
    """with --report-only: the command that made the runs (written in the report instead of this one)"""
    note: str = ""
    """a line added to the report's header (provenance of hand-placed runs, interruptions)"""


# (column, algo, target_every, which lam)
COLUMNS = [
    ("DouBel(1)", "doubel", 1, "doubel"),
    ("DouBel(20)", "doubel", 20, "doubel"),
    ("FQE(1)", "fqe", 1, None),
    ("FQE(20)", "fqe", 20, None),
    ("BRM", "brm", 1, None),
    ("TTS", "tts", 1, None),
    ("BC(1)", "bc", 1, "bc"),
    ("BC(20)", "bc", 20, "bc"),
]

# Table 1 of the paper (mean +- 95% CI, 20 runs), same column order
PAPER = {
    "Ant.0": "252.5 ± 7|229.3 ± 6|314.1 ± 30|235.4 ± 6|256.8 ± 1|263.1 ± 7|325.2 ± 26|235.4 ± 5",
    "Ant.1": "545.0 ± 22|484.8 ± 8|637.8 ± 31|494.0 ± 9|546.5 ± 1|544.2 ± 10|776.0 ± 75|503.2 ± 15",
    "Ant.2": "66.1 ± 5|55.4 ± 1|80.6 ± 4|57.4 ± 2|200.5 ± 1|174.4 ± 7|83.7 ± 3|59.6 ± 2",
    "Hopper.0": "126.0 ± 71|14.3 ± 2|269.2 ± 69|19.7 ± 4|6.4 ± 1|8.8 ± 2|570.0 ± 97|22.0 ± 7",
    "Hopper.1": "272.3 ± 56|95.4 ± 6|723.4 ± 158|107.9 ± 7|201.2 ± 12|126.3 ± 8|822.1 ± 204|99.0 ± 4",
    "Hopper.2": "634.5 ± 166|128.1 ± 9|1658.1 ± 245|175.2 ± 18|344.3 ± 20|247.5 ± 8|1297.7 ± 241|147.2 ± 8",
    "Walker2d.0": "241.5 ± 8|265.2 ± 11|450.2 ± 106|298.2 ± 7|1836.2 ± 39|629.8 ± 19|478.8 ± 98|310.6 ± 14",
    "Walker2d.1": "339.9 ± 15|357.8 ± 12|493.3 ± 55|380.3 ± 26|1240.4 ± 37|634.0 ± 14|496.2 ± 56|398.3 ± 21",
    "Walker2d.2": "251.1 ± 22|220.5 ± 6|412.6 ± 47|238.2 ± 16|475.5 ± 13|280.5 ± 4|360.9 ± 39|237.3 ± 17",
    "HalfCheetah.0": "17.6 ± 2|17.7 ± 1|29.8 ± 5|23.6 ± 2|23.0 ± 1|19.2 ± 1|51.1 ± 13|22.0 ± 1",
    "HalfCheetah.1": "141.3 ± 45|34.9 ± 7|788.5 ± 242|189.6 ± 122|420.8 ± 32|119.1 ± 24|1122.9 ± 198|101.9 ± 9",
    "HalfCheetah.2": "684.8 ± 15|690.5 ± 16|721.2 ± 25|724.0 ± 35|2771.6 ± 24|2089.2 ± 54|720.4 ± 14|723.3 ± 29",
}

# two-sided 95% Student-t quantiles, by degrees of freedom
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}


def mean_ci(x):
    """Mean and half-width of the Student-t 95% confidence interval of the mean."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return float(x.mean()), float("nan")
    t = T975.get(len(x) - 1, 1.96)
    return float(x.mean()), float(t * x.std(ddof=1) / np.sqrt(len(x)))


def raw_path(raw_dir, dataset, column, seed):
    """Absolute: the runs execute in a temporary folder."""
    name = column.replace("(", "").replace(")", "")
    return Path(raw_dir).resolve() / dataset / f"{name}__{seed}.json"


def check_stamp(raw_dir, dataset):
    """The runs kept for a dataset were made on this very file: a re-collected dataset must not reuse old runs.

    `<raw_dir>/<dataset>/dataset.sha256` holds the sha256 of `datasets/<dataset>.npz`; it is written the first time.
    """
    sha = hashlib.sha256((ROOT / "datasets" / f"{dataset}.npz").read_bytes()).hexdigest()
    stamp = Path(raw_dir) / dataset / "dataset.sha256"
    if stamp.exists() and stamp.read_text().strip() != sha:
        print(
            f"policy_eval.py: error: the runs in {stamp.parent} were made on another datasets/{dataset}.npz "
            f"(sha256 differs); delete that folder to rerun them",
            file=sys.stderr,
        )
        raise SystemExit(2)
    stamp.parent.mkdir(parents=True, exist_ok=True)
    stamp.write_text(sha + "\n")


def run_one(job):
    """One fqe_offline.py run as a subprocess; its JSON lands at `out` (written to a temp file, then renamed)."""
    args, dataset, (column, algo, target_every, lam_kind), seed, out = job
    lam = {"doubel": args.doubel_lam, "bc": args.bc_lam, None: 0.0}[lam_kind]
    tmp = out.with_suffix(".tmp")
    cmd = [
        sys.executable, str(ROOT / "fqe_offline.py"), "--dataset", str(ROOT / "datasets" / f"{dataset}.npz"),
        "--algo", algo, "--target-every", str(target_every), "--lam", str(lam), "--seed", str(seed),
        "--num-steps", str(args.num_steps), "--eval-every", str(args.eval_every), "--out-json", str(tmp),
        "--threads", "1", "--no-cuda", "--exp-name", f"{algo}{target_every}",
    ]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    with tempfile.TemporaryDirectory() as cwd:  # the TensorBoard events of benchmark runs are not kept
        p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if p.returncode != 0 or not tmp.exists():
        print(f"FAILED {dataset} {column} seed {seed}: {p.stderr.strip()[-500:]}", flush=True)
        return None
    tmp.rename(out)
    j = json.loads(out.read_text())
    print(
        f"{dataset:14s} {column:10s} seed {seed}: true_error {j['final_true_error']:.4g} ({j['wall_s']:.0f} s)",
        flush=True,
    )
    return j


def load_runs(raw_dir, dataset, column, seeds):
    runs = []
    for seed in range(1, seeds + 1):
        p = raw_path(raw_dir, dataset, column, seed)
        if p.exists():
            runs.append(json.loads(p.read_text()))
    return runs


def machine():
    cpu = platform.processor() or "?"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} CPU cores (`nproc`), {cpu}, {platform.system()} {platform.release()}"


def git_commit():
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        return out.stdout.strip() or "?"
    except OSError:
        return "?"


def plot_dataset(args, dataset, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    for i, (column, *_) in enumerate(COLUMNS):
        runs = load_runs(args.raw_dir, dataset, column, args.seeds)
        if not runs:
            continue
        steps = np.asarray(runs[0]["steps"])
        for ax, key in zip(axes, ("bellman_error", "true_error")):
            y = np.asarray([r[key] for r in runs], dtype=np.float64)
            color = f"C{i}"
            ax.plot(steps, y.mean(0), color=color, label=f"{column} (n={len(runs)})", lw=1.2)
            ax.fill_between(steps, np.quantile(y, 0.25, axis=0), np.quantile(y, 0.75, axis=0), color=color, alpha=0.2)
    axes[0].set_ylabel("squared Bellman error")
    axes[1].set_ylabel("squared distance to true Q")
    axes[1].set_xlabel("gradient steps")
    for ax in axes:
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].set_title(f"{dataset}: mean and 25/75% quantiles over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def dataset_info(dataset):
    with np.load(ROOT / "datasets" / f"{dataset}.npz", allow_pickle=False) as f:
        ret = float(f["policy_return"]) if "policy_return" in f.files else float("nan")
        ppo = int(f["ppo_total_timesteps"]) if "ppo_total_timesteps" in f.files else -1
        step = int(f["policy_step"]) if "policy_step" in f.files else -1
        return ret, ppo, step, float(np.abs(f["q_true"]).mean())


def fmt(m, c):
    return f"{m:.1f} ± {c:.1f}" if np.isfinite(c) else f"{m:.1f}"


def write_report(args, command, started):
    out_dir = Path(args.out_md).parent
    lines = [
        "# Offline policy evaluation: Table 1 and Fig. 2 of the paper, measured",
        "",
        "Final squared distance to the true Q (`final_true_error` of `fqe_offline.py`, after "
        f"{args.num_steps} gradient steps), mean ± 95% Student-t CI over the seeds; the paper's Table 1 "
        "(20 runs, its own datasets) in the line under ours. Lower is better.",
        "",
        f"- command: `{args.run_command or command}`"
        + (" (report rewritten with `--report-only`)" if args.report_only else ""),
        f"- git commit: `{git_commit()}` (HEAD when the report was written; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})",  # noqa: E501
        f"- machine: {machine()}; {args.workers} runs at a time, one thread each, CPU, shared with other jobs",
        f"- seeds: 1..{args.seeds} per cell; lam = {args.doubel_lam} for DouBel, {args.bc_lam} for BC; "
        "batch 256, Adam lr 3e-4, 3x256 ReLU network, evaluation every "
        f"{args.eval_every} steps over the whole dataset",
        *([f"- note: {args.note}"] if args.note else []),
        "",
    ]
    header = "| dataset | " + " | ".join(c for c, *_ in COLUMNS) + " |"
    lines += [header, "|" + "---|" * (len(COLUMNS) + 1)]
    verdicts, done, walls = [], [], []
    for dataset in args.datasets:
        cells = {}
        for column, *_ in COLUMNS:
            runs = load_runs(args.raw_dir, dataset, column, args.seeds)
            if runs:
                cells[column] = [r["final_true_error"] for r in runs]
                walls += [r["wall_s"] for r in runs]
        if not cells:
            continue
        done.append(dataset)
        row = []
        for column, *_ in COLUMNS:
            if column in cells:
                m, c = mean_ci(cells[column])
                n = len(cells[column])
                row.append(fmt(m, c) + ("" if n == args.seeds else f" (n={n})"))
            else:
                row.append("not run")
        lines.append(f"| **{dataset}** (ours) | " + " | ".join(row) + " |")
        if dataset in PAPER:
            lines.append(f"| {dataset} (paper) | " + " | ".join(PAPER[dataset].split("|")) + " |")

        def cmp(a, b, cells=cells):
            if a not in cells or b not in cells:
                return f"{a} vs {b}: not run"
            (ma, ca), (mb, cb) = mean_ci(cells[a]), mean_ci(cells[b])
            word = "beats" if ma < mb else "does not beat"
            sep = " (CIs apart)" if (ma + ca < mb - cb or mb + cb < ma - ca) else " (CIs overlap)"
            return f"{a} {word} {b}: {ma:.1f} vs {mb:.1f}{sep}"

        if dataset in PAPER:
            p = [float(x.split("±")[0]) for x in PAPER[dataset].split("|")]
            paper = {c: v for (c, *_), v in zip(COLUMNS, p)}
            in_paper = lambda a, b, paper=paper: "yes" if paper[a] < paper[b] else "no"  # noqa: E731
        else:
            in_paper = lambda a, b: "?"  # noqa: E731
        pairs = [("DouBel(1)", "FQE(1)"), ("DouBel(20)", "FQE(20)"), ("DouBel(20)", "BC(20)")]
        verdicts.append(f"- **{dataset}**: " + "; ".join(f"{cmp(a, b)} [paper: {in_paper(a, b)}]" for a, b in pairs))
    lines += ["", "## Orderings, per dataset (as measured; the paper's ordering in brackets)", "", *verdicts]
    lines += [
        "",
        "## Datasets",
        "",
        "| dataset | PPO budget (steps) | snapshot step | policy return (undiscounted, mean over the stored"
        " trajectories) | mean abs q_true |",
        "|---|---|---|---|---|",
    ]
    for dataset in done:
        ret, ppo, step, q = dataset_info(dataset)
        lines.append(f"| {dataset} | {ppo} | {step} | {ret:.1f} | {q:.1f} |")
    missing = [d for d in ALL_DATASETS if d not in done]
    if missing:
        lines += ["", f"Not run (did not fit the session's time on this machine): {', '.join(missing)}."]
    if walls:
        lines += [
            "",
            f"Wall time per run: mean {np.mean(walls):.0f} s, min {np.min(walls):.0f} s, max {np.max(walls):.0f} s "
            f"({len(walls)} runs, each on one thread beside other jobs on the shared machine).",
        ]
    lines += ["", "## Curves (Fig. 2 analogue)", ""]
    for dataset in done:
        png = out_dir / f"policy_eval_{dataset}.png"
        plot_dataset(args, dataset, png)
        lines.append(f"![{dataset}]({png.name})")
    Path(args.out_md).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    args = tyro.cli(Args)
    command = "python benchmarks/policy_eval.py " + " ".join(sys.argv[1:])
    for d in args.datasets:
        if not (ROOT / "datasets" / f"{d}.npz").exists():
            print(f"policy_eval.py: error: dataset datasets/{d}.npz not found", file=sys.stderr)
            raise SystemExit(2)
    for d in args.datasets:
        check_stamp(args.raw_dir, d)
    started = time.time()
    os.makedirs(Path(args.out_md).parent, exist_ok=True)
    if not args.report_only:
        jobs = []
        for dataset in args.datasets:
            # seed-major inside a dataset: if the time runs out, every column has its first seeds
            for seed in range(1, args.seeds + 1):
                for col in COLUMNS:
                    out = raw_path(args.raw_dir, dataset, col[0], seed)
                    if not out.exists():
                        jobs.append((args, dataset, col, seed, out))
        left = {d: sum(j[1] == d for j in jobs) for d in args.datasets}
        with ThreadPoolExecutor(args.workers) as pool:
            futures = {pool.submit(run_one, j): j[1] for j in jobs}
            for fut in as_completed(futures):
                dataset = futures[fut]
                if fut.exception() is not None:  # a broken run must not pass unnoticed
                    print(f"FAILED {dataset}: {fut.exception()!r}", flush=True)
                left[dataset] -= 1
                if left[dataset] == 0:  # a dataset is complete: rewrite the report now (commit as you go)
                    write_report(args, command, started)
                    print(f"--- {dataset} done, report written ({time.time() - started:.0f} s)", flush=True)
    write_report(args, command, started)
