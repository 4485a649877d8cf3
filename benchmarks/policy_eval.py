"""The paper's Table 1 and Fig. 2 (Sec. 6.1): eight policy-evaluation columns over the datasets and seeds.

Each (dataset, column, seed) is one `fqe_offline.py --out-json` subprocess on one thread; `--workers` of them run at
a time. Finished runs are kept as JSON under `--raw-dir` (each stamped with the commit and machine that made it) and
skipped on a rerun, so an interrupted benchmark resumes. After each complete dataset the report is rewritten:
`--out-md` (per dataset: mean and 95% bootstrap CI of the final squared distance to q_true beside the paper's
numbers, ratios of geometric means with Welch t-intervals; across datasets: IQM and probability of improvement with
rliable's stratified bootstrap CIs), a summary figure against the paper's Table 1, an aggregate figure and one PNG of
curves per dataset. The report replaces an existing one only with `--overwrite`.

Usage: python benchmarks/policy_eval.py --seeds 5 --workers 2 --overwrite
       python benchmarks/policy_eval.py --report-only --overwrite   # rewrite the report from the raw runs
"""

import hashlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import warnings
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, fail, git_commit, machine, parse_flags, shown_path  # noqa: E402

ALL_DATASETS = (
    "Hopper.1", "Walker2d.1", "HalfCheetah.1", "Ant.1",
    "Hopper.0", "Walker2d.0", "HalfCheetah.0", "Ant.0",
    "Hopper.2", "Walker2d.2", "HalfCheetah.2", "Ant.2",
)  # fmt: skip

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
COLUMN_NAMES = tuple(c for c, *_ in COLUMNS)


@dataclass
class Args:
    datasets: tuple[str, ...] = ALL_DATASETS
    """dataset names under --dataset-dir (without .npz), run in this order"""
    columns: tuple[str, ...] = COLUMN_NAMES
    """which of the eight columns to run and report"""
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
    dataset_dir: str = "datasets"
    """folder of the `.npz` datasets (relative to the repository root unless absolute)"""
    raw_dir: str = "benchmarks/results/policy_eval_raw"
    """one JSON per finished run, and PROVENANCE.md: who made the runs, where (relative to the repository root)"""
    out_md: str = "benchmarks/results/policy_eval.md"
    """the report; its figures are written next to it (relative to the repository root unless absolute)"""
    overwrite: bool = False
    """replace an existing report and its figures (otherwise refused before any work)"""
    report_only: bool = False
    """rewrite the report from the runs already in --raw-dir, run nothing"""
    note: str = ""
    """a line added to --raw-dir's PROVENANCE.md (kept in every later report): hand-placed runs, interruptions"""
    bootstrap_reps: int = 5000
    """bootstrap resamples of every confidence interval (seeded: the report is reproducible)"""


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

# the comparisons the paper's text makes (X lower than Y is X better), for the per-dataset and aggregate verdicts
PAIRS = [("DouBel(1)", "FQE(1)"), ("DouBel(20)", "FQE(20)"), ("DouBel(20)", "BC(20)"), ("DouBel(1)", "BC(1)"),
         ("DouBel(1)", "BRM"), ("DouBel(1)", "TTS")]  # fmt: skip


def paper_cells(dataset):
    """{column: (mean, half-width)} of the paper's Table 1 row."""
    cells = [tuple(float(v) for v in x.split("±")) for x in PAPER[dataset].split("|")]
    return dict(zip(COLUMN_NAMES, cells))


# ---------------------------------------------------------------- statistics


def mean_ci(x, reps=5000, seed=0):
    """Arithmetic mean (what the paper's Table 1 reports) and the 95% BCa bootstrap CI of the mean.

    Squared errors are positive and right-skewed: a symmetric mean +- t-interval runs below zero (Ant.1 BC(1) was
    1032.4 +- 1259.9). A bootstrap interval stays inside the range the resampled means can take, so it is positive,
    and BCa corrects the percentile interval for the skew. With 5 seeds any interval is rough: read it as such.
    """
    from scipy import stats

    x = np.asarray(x, dtype=np.float64)
    m = float(x.mean())
    if len(x) < 2:
        return m, (float("nan"), float("nan"))
    if np.all(x == x[0]):
        return m, (m, m)
    res = stats.bootstrap((x,), np.mean, method="BCa", n_resamples=reps, random_state=np.random.default_rng(seed))
    lo, hi = res.confidence_interval
    if not (np.isfinite(lo) and np.isfinite(hi)):  # BCa degenerates on some tiny samples: the percentile interval
        res = stats.bootstrap((x,), np.mean, method="percentile", n_resamples=reps,
                              random_state=np.random.default_rng(seed))  # fmt: skip
        lo, hi = res.confidence_interval
    return m, (float(lo), float(hi))


def ratio_ci(x, y):
    """Ratio of geometric means of two columns' errors, exp(mean log x - mean log y), with the 95% Welch
    t-interval on the log errors (scipy's exact Student t for any n: no table, no 1.96 fallback).

    Errors spread multiplicatively (over seeds and datasets), so their logs are close to normal and the ratio is
    the natural effect size: 0.5 means half the error. The interval excludes 1 when the difference is significant.
    """
    from scipy import stats

    lx, ly = np.log(np.asarray(x, dtype=np.float64)), np.log(np.asarray(y, dtype=np.float64))
    diff = float(lx.mean() - ly.mean())
    if len(lx) < 2 or len(ly) < 2:
        return math.exp(diff), (float("nan"), float("nan"))
    if np.all(lx == lx[0]) and np.all(ly == ly[0]):
        return math.exp(diff), (math.exp(diff), math.exp(diff))
    lo, hi = stats.ttest_ind(lx, ly, equal_var=False).confidence_interval(0.95)
    return math.exp(diff), (math.exp(lo), math.exp(hi))


def aggregate(scores, reps, seed=0):
    """rliable across datasets, on normalised errors (lower is better): {column: (IQM, (lo, hi))} and
    {"X,Y": (P(X < Y), (lo, hi))}, with stratified bootstrap 95% CIs (runs resampled within each dataset)."""
    from rliable import library as rly
    from rliable import metrics

    iqm = lambda s: np.array([metrics.aggregate_iqm(s)])  # noqa: E731
    # probability of improvement P(X < Y): rliable's P(X > Y) on negated errors
    pairs = {f"{a},{b}": (-scores[a], -scores[b]) for a, b in PAIRS if a in scores and b in scores}
    with warnings.catch_warnings():  # rliable 1.2 passes a RandomState to arch, which warns that it is deprecated
        warnings.simplefilter("ignore", FutureWarning)
        pt, ci = rly.get_interval_estimates(scores, iqm, reps=reps, random_state=np.random.RandomState(seed))
        iqms = {k: (float(np.ravel(pt[k])[0]), tuple(float(v) for v in np.ravel(ci[k]))) for k in scores}
        poi = {}
        if pairs:
            pt, ci = rly.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=max(reps // 5, 200),
                                                random_state=np.random.RandomState(seed))  # fmt: skip
            poi = {k: (float(np.ravel(pt[k])[0]), tuple(float(v) for v in np.ravel(ci[k]))) for k in pairs}
    return iqms, poi


# ---------------------------------------------------------------- running


def resolve(path):
    return Path(path) if os.path.isabs(path) else ROOT / path


def dataset_file(args, dataset):
    return resolve(args.dataset_dir) / f"{dataset}.npz"


def raw_path(raw_dir, dataset, column, seed):
    """Absolute: the runs execute in a temporary folder."""
    name = column.replace("(", "").replace(")", "")
    return resolve(raw_dir).resolve() / dataset / f"{name}__{seed}.json"


def check_stamp(args, dataset, write):
    """The runs kept for a dataset were made on this very file: a re-collected dataset must not reuse old runs.

    `<raw_dir>/<dataset>/dataset.sha256` holds the sha256 of the dataset file; it is written by the first run.
    """
    sha = hashlib.sha256(dataset_file(args, dataset).read_bytes()).hexdigest()
    stamp = resolve(args.raw_dir) / dataset / "dataset.sha256"
    if stamp.exists() and stamp.read_text().strip() != sha:
        fail(f"the runs in {stamp.parent} were made on another {dataset}.npz (sha256 differs); delete that folder "
             "to rerun them")  # fmt: skip
    if write and not stamp.exists():
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(sha + "\n")


def check_args(args):
    """Everything that can be known before any run: one line and exit 2."""
    for name in ("workers", "seeds", "num_steps", "eval_every", "bootstrap_reps"):
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("doubel_lam", "bc_lam"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0):
            fail(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")
    unknown = [c for c in args.columns if c not in COLUMN_NAMES]
    if unknown or not args.columns:
        fail(f"unknown column(s) {unknown}; choose from {list(COLUMN_NAMES)}")
    if not args.datasets:
        fail("no --datasets given")
    for d in args.datasets:
        if not dataset_file(args, d).is_file():
            fail(f"dataset {dataset_file(args, d)} not found")
    out = resolve(args.out_md)
    if out.is_dir():
        fail(f"--out-md {out} is a directory")
    if out.exists() and not args.overwrite:
        fail(f"{args.out_md} exists; pass --overwrite to replace it (and its figures), or choose another --out-md")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out.parent, prefix=".policy_eval_probe_"):
            pass
    except OSError as e:
        fail(f"--out-md {args.out_md} is not writable: {e.strerror or e}")


def run_one(args, job):
    """One fqe_offline.py run as a subprocess; its JSON, stamped with commit and machine, lands at `out`
    (written to a temporary file, then renamed). Returns (json or None, the child's last stderr lines)."""
    dataset, (column, algo, target_every, lam_kind), seed, out, made_by = job
    lam = {"doubel": args.doubel_lam, "bc": args.bc_lam, None: 0.0}[lam_kind]
    tmp = out.with_suffix(".tmp")
    cmd = [
        sys.executable, str(ROOT / "fqe_offline.py"), "--dataset", str(dataset_file(args, dataset)),
        "--algo", algo, "--target-every", str(target_every), "--lam", str(lam), "--seed", str(seed),
        "--num-steps", str(args.num_steps), "--eval-every", str(args.eval_every), "--out-json", str(tmp),
        "--threads", "1", "--no-cuda", "--exp-name", f"{algo}{target_every}",
    ]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as cwd:  # the TensorBoard events of benchmark runs are not kept
        p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if p.returncode != 0 or not tmp.exists():
        tail = "\n".join(p.stderr.strip().splitlines()[-5:]) or "(no stderr)"
        print(f"FAILED {dataset} {column} seed {seed} (exit code {p.returncode}):\n{tail}", flush=True)
        tmp.unlink(missing_ok=True)
        return None
    j = json.loads(tmp.read_text())
    j["made_by"] = made_by
    j["dataset"] = shown_path(dataset_file(args, dataset))  # from the repository root: no machine's folders
    tmp.write_text(json.dumps(j))
    tmp.rename(out)
    print(
        f"{dataset:14s} {column:10s} seed {seed}: true_error {j['final_true_error']:.4g} ({j['wall_s']:.0f} s)",
        flush=True,
    )
    return j


def load_runs(args, dataset, column):
    runs = []
    for seed in range(1, args.seeds + 1):
        p = raw_path(args.raw_dir, dataset, column, seed)
        if p.exists():
            runs.append(json.loads(p.read_text()))
    return runs


def dataset_info(args, dataset):
    with np.load(dataset_file(args, dataset), allow_pickle=False) as f:
        ret = float(f["policy_return"]) if "policy_return" in f.files else float("nan")
        ppo = int(f["ppo_total_timesteps"]) if "ppo_total_timesteps" in f.files else -1
        step = int(f["policy_step"]) if "policy_step" in f.files else -1
        q = f["q_true"].astype(np.float64)
        return ret, ppo, step, float(np.abs(q).mean()), float(q.var())


# ---------------------------------------------------------------- figures

# one hue per method; (1) solid, (20) dashed
STYLE = {
    "DouBel(1)": ("C0", "-"), "DouBel(20)": ("C0", "--"), "FQE(1)": ("C1", "-"), "FQE(20)": ("C1", "--"),
    "BRM": ("C3", "-"), "TTS": ("C4", "-"), "BC(1)": ("C2", "-"), "BC(20)": ("C2", "--"),
}  # fmt: skip


def plot_dataset(args, dataset, path):
    """Fig. 2 analogue: median over seeds with the interquartile band, log scale, legend outside the axes."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(8.5, 6.5), sharex=True)
    for column in args.columns:
        runs = load_runs(args, dataset, column)
        if not runs:
            continue
        steps = np.asarray(runs[0]["steps"])
        color, ls = STYLE[column]
        for ax, key in zip(axes, ("bellman_error", "true_error")):
            y = np.asarray([r[key] for r in runs], dtype=np.float64)
            ax.plot(steps, np.median(y, 0), color=color, ls=ls, lw=1.4, label=f"{column} (n={len(runs)})")
            lo, hi = np.quantile(y, 0.25, axis=0), np.quantile(y, 0.75, axis=0)
            ax.fill_between(steps, lo, hi, color=color, alpha=0.22 if ls == "-" else 0.14, lw=0)
    axes[0].set_ylabel("squared Bellman error")
    axes[1].set_ylabel("squared distance to true Q")
    axes[1].set_xlabel("gradient steps")
    for ax in axes:
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both", lw=0.4)
    axes[0].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    axes[0].set_title(f"{dataset}: median over seeds, band = interquartile range (25-75%)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_table1(args, stats_by_dataset, path):
    """Per dataset: ours (mean, 95% bootstrap CI) vs the paper's (mean +- its 95% CI) for each column, log scale."""
    import matplotlib.pyplot as plt

    datasets = [d for d in args.datasets if d in stats_by_dataset]
    ncol = 4
    nrow = -(-len(datasets) // ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, 2.9 * nrow + 0.6), squeeze=False)
    for ax, dataset in zip(axes.flat, datasets):
        cells = stats_by_dataset[dataset]
        cols = [c for c in args.columns if c in cells]
        x = np.arange(len(cols))
        m = np.array([cells[c][0] for c in cols])
        lo, hi = np.array([cells[c][1][0] for c in cols]), np.array([cells[c][1][1] for c in cols])
        ax.errorbar(x - 0.15, m, yerr=[m - lo, hi - m], fmt="o", color="C0", ms=4, capsize=2, lw=1, label="ours")
        if dataset in PAPER:
            p = paper_cells(dataset)
            pm, ph = np.array([p[c][0] for c in cols]), np.array([p[c][1] for c in cols])
            plo = np.maximum(pm - ph, pm * 1e-3)  # the paper's symmetric intervals, clipped above 0 for the log axis
            ax.errorbar(x + 0.15, pm, yerr=[pm - plo, ph], fmt="s", color="0.35", ms=4, capsize=2, lw=1,
                        mfc="white", label="paper (Table 1)")  # fmt: skip
        ax.set_yscale("log")
        ax.set_xticks(x, cols, rotation=60, fontsize=7)
        ax.set_title(dataset, fontsize=9)
        ax.grid(alpha=0.3, which="both", lw=0.4)
    for ax in axes.flat[len(datasets):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper right", ncol=2, frameon=False)
    fig.suptitle("final squared distance to the true Q (log scale): dot = mean, whisker = 95% CI", y=0.995,
                 fontsize=10, x=0.02, ha="left")  # fmt: skip
    fig.tight_layout(rect=(0, 0, 1, 0.965))
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_aggregate(iqms, poi, path):
    """rliable's own plots: IQM of the normalised error with CIs, and probability of improvement."""
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    cols = list(iqms)
    colors = {c: STYLE[c][0] for c in cols}
    fig, axes = plot_utils.plot_interval_estimates(
        {c: np.array([iqms[c][0]]) for c in cols}, {c: np.array([[iqms[c][1][0]], [iqms[c][1][1]]]) for c in cols},
        metric_names=["IQM"], algorithms=cols[::-1], colors=colors, xlabel="error / Var(q_true) (lower is better)",
        subfigure_width=4.6, row_height=0.45, xlabel_y_coordinate=-0.16, max_ticks=6,
    )  # fmt: skip
    axes = np.atleast_1d(axes)
    axes[0].set_xlim(0, 1.08 * max(v[1][1] for v in iqms.values()))
    axes[0].set_title("IQM across datasets and seeds, 95% stratified bootstrap CI", fontsize=10)
    fig.savefig(str(path).replace(".png", "_iqm.png"), dpi=90, bbox_inches="tight")
    plt.close(fig)
    if poi:
        ax = plot_utils.plot_probability_of_improvement(
            {k: v[0] for k, v in poi.items()}, {k: np.array([v[1][0], v[1][1]]) for k, v in poi.items()},
            figsize=(5, 3.2), xlabel="P(X has the lower error than Y)",
        )  # fmt: skip
        ax.axvline(0.5, color="0.5", lw=0.8, ls=":")
        ax.set_title("probability of improvement, 95% CI", fontsize=10)
        ax.figure.savefig(str(path).replace(".png", "_poi.png"), dpi=90, bbox_inches="tight")
        plt.close(ax.figure)


# ---------------------------------------------------------------- report


def fmt_ci(m, ci):
    return f"{m:.1f} [{ci[0]:.1f}, {ci[1]:.1f}]" if np.isfinite(ci[0]) else f"{m:.1f}"


def write_report(args, command, failed):
    import matplotlib

    matplotlib.use("Agg")
    out_md = resolve(args.out_md)
    out_dir = out_md.parent
    prov_file = resolve(args.raw_dir) / "PROVENANCE.md"
    made_by = {}
    cells, stats_by_dataset, walls = {}, {}, []
    for dataset in args.datasets:
        for column in args.columns:
            runs = load_runs(args, dataset, column)
            if runs:
                cells.setdefault(dataset, {})[column] = [r["final_true_error"] for r in runs]
                walls += [r["wall_s"] for r in runs]
                for r in runs:
                    key = tuple(sorted(r.get("made_by", {"stamp": "none (made before runs were stamped)"}).items()))
                    made_by[key] = made_by.get(key, 0) + 1
    done = [d for d in args.datasets if d in cells]
    if not done:
        fail("no finished run in --raw-dir for these datasets and columns: the report is not rewritten", code=1)
    for dataset in done:
        stats_by_dataset[dataset] = {c: mean_ci(v, args.bootstrap_reps) for c, v in cells[dataset].items()}

    lines = [
        "# Offline policy evaluation: Table 1 and Fig. 2 of the paper, measured",
        "",
        "Final squared distance to the true Q (`final_true_error` of `fqe_offline.py`, after "
        f"{args.num_steps} gradient steps): the mean over seeds with its 95% BCa bootstrap confidence interval "
        f"({args.bootstrap_reps} resamples) in brackets; the paper's Table 1 (mean ± 95% CI, 20 runs, its own "
        "datasets) in the line under ours. Lower is better.",
        "",
        "## Provenance",
        "",
        f"- seeds: 1..{args.seeds} per cell; lam = {args.doubel_lam} for DouBel, {args.bc_lam} for BC; batch 256, Adam "
        f"lr 3e-4, 3x256 ReLU network, evaluation every {args.eval_every} steps over the whole dataset; each run one "
        "`fqe_offline.py` process on one thread, on the CPU",
        f"- the runs (from `{args.raw_dir}/PROVENANCE.md`):",
    ]
    if prov_file.exists():
        lines += [f"  {line}" for line in prov_file.read_text().strip().splitlines()]
    else:
        lines.append("  - (no PROVENANCE.md in the raw folder)")
    lines.append("- the runs' own stamps (`made_by` in each raw JSON): " + "; ".join(
        f"{n} run(s): " + ", ".join(f"{k} {v}" for k, v in key) for key, n in sorted(made_by.items(), key=str)))
    lines += [
        f"- this report: written by `{command}` at commit `{git_commit()}` on {machine()}, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}" + (" (from the raw runs; no run made)"
                                                                    if args.report_only else ""),
    ]
    if failed:
        lines.append(f"- {failed} run(s) of this invocation FAILED and are missing from the tables")
    lines += ["", "## Per dataset (Table 1)", ""]
    lines += ["| dataset | " + " | ".join(args.columns) + " |", "|" + "---|" * (len(args.columns) + 1)]
    for dataset in done:
        row = []
        for column in args.columns:
            if column in cells[dataset]:
                n = len(cells[dataset][column])
                row.append(fmt_ci(*stats_by_dataset[dataset][column]) + ("" if n == args.seeds else f" (n={n})"))
            else:
                row.append("not run")
        lines.append(f"| **{dataset}** (ours) | " + " | ".join(row) + " |")
        if dataset in PAPER:
            p = paper_cells(dataset)
            lines.append(f"| {dataset} (paper) | " + " | ".join(f"{p[c][0]:.1f} ± {p[c][1]:g}" for c in args.columns)
                         + " |")  # fmt: skip
    lines += ["", "![ours vs the paper](policy_eval_table1.png)", ""]

    lines += [
        "## Orderings, per dataset",
        "",
        "X/Y is the ratio of the geometric means of the two columns' final errors (0.5: X has half Y's error), with "
        "the 95% Welch t-interval on the log errors (scipy's Student t, exact for any n). **Bold**: the interval "
        "excludes 1 (the difference is significant at 5%, this comparison alone). [paper: whether the paper's mean "
        "of X is below its mean of Y.]",
        "",
    ]
    pairs = [(a, b) for a, b in PAIRS if a in args.columns and b in args.columns]
    for a, b in pairs:
        both = [d for d in done if a in cells[d] and b in cells[d]]
        ratios = [ratio_ci(cells[d][a], cells[d][b]) for d in both]
        lower = sum(r < 1 for r, _ in ratios)
        sig_lower, sig_higher = sum(ci[1] < 1 for _, ci in ratios), sum(ci[0] > 1 for _, ci in ratios)
        in_paper = sum(paper_cells(d)[a][0] < paper_cells(d)[b][0] for d in both if d in PAPER)
        lines.append(f"- {a} has the lower error than {b} on {lower} of {len(both)} datasets (significantly on "
                     f"{sig_lower}; significantly higher on {sig_higher}); in the paper on {in_paper} of "
                     f"{sum(d in PAPER for d in both)}")  # fmt: skip
    lines.append("")
    for dataset in done:
        parts = []
        for a, b in pairs:
            if a not in cells[dataset] or b not in cells[dataset]:
                continue
            r, (lo, hi) = ratio_ci(cells[dataset][a], cells[dataset][b])
            text = f"{a}/{b} {r:.2f} [{lo:.2f}, {hi:.2f}]"
            text = f"**{text}**" if (hi < 1 or lo > 1) else text
            if dataset in PAPER:
                p = paper_cells(dataset)
                text += f" [paper: {'yes' if p[a][0] < p[b][0] else 'no'}]"
            parts.append(text)
        lines.append(f"- **{dataset}**: " + "; ".join(parts))

    # across datasets: rliable on the errors normalised by Var(q_true)
    info = {d: dataset_info(args, d) for d in done}
    complete = [d for d in done if all(len(cells[d].get(c, [])) == args.seeds for c in args.columns)]
    lines += ["", "## Across datasets (rliable)", ""]
    if len(complete) >= 2:
        scores = {c: np.array([[cells[d][c][s] / info[d][4] for d in complete] for s in range(args.seeds)])
                  for c in args.columns}  # fmt: skip
        iqms, poi = aggregate(scores, args.bootstrap_reps)
        lines += [
            f"Each run's final error divided by the variance of `q_true` on its dataset (the error of the best "
            f"constant prediction, so 1 - R^2 of the Q estimate): datasets whose errors differ by 100x (HalfCheetah.0 "
            f"vs Walker2d) become comparable, with a scale that belongs to the dataset, not to one of the compared "
            f"methods, and is not noisy. Over the {len(complete)} datasets x {args.seeds} seeds: the interquartile "
            f"mean (IQM) with 95% stratified bootstrap CIs, and the probability that X's error is lower than Y's on a "
            f"dataset (rliable {_rliable_version()}, {args.bootstrap_reps} resamples for the IQM, "
            f"{max(args.bootstrap_reps // 5, 200)} for the probabilities, seed 0).",
            "",
            "| column | IQM of error / Var(q_true) [95% CI] |",
            "|---|---|",
            *[f"| {c} | {iqms[c][0]:.3f} [{iqms[c][1][0]:.3f}, {iqms[c][1][1]:.3f}] |" for c in args.columns],
            "",
            "| X vs Y | P(X's error < Y's) [95% CI] |",
            "|---|---|",
            *[f"| {k.replace(',', ' vs ')} | {v[0]:.2f} [{v[1][0]:.2f}, {v[1][1]:.2f}] |" for k, v in poi.items()],
            "",
            "![IQM](policy_eval_aggregate_iqm.png) ![probability of improvement](policy_eval_aggregate_poi.png)",
        ]
        plot_aggregate(iqms, poi, out_dir / "policy_eval_aggregate.png")
    else:
        lines.append(f"Needs at least two datasets with all {args.seeds} seeds of every column; have {len(complete)}.")

    lines += [
        "",
        "## Datasets",
        "",
        "| dataset | PPO budget (steps) | snapshot step | policy return (undiscounted, mean over the stored"
        " trajectories) | mean abs q_true | Var(q_true) |",
        "|---|---|---|---|---|---|",
    ]
    for dataset in done:
        ret, ppo, step, q, var = info[dataset]
        lines.append(f"| {dataset} | {ppo} | {step} | {ret:.1f} | {q:.1f} | {var:.1f} |")
    missing = [d for d in args.datasets if d not in done]
    if missing:
        lines += ["", f"Not run yet: {', '.join(missing)}."]
    if walls:
        lines += [
            "",
            f"Wall time per run: mean {np.mean(walls):.0f} s, min {np.min(walls):.0f} s, max {np.max(walls):.0f} s "
            f"({len(walls)} runs, each on one thread beside other jobs on the shared machine).",
        ]
    lines += ["", "## Curves (Fig. 2 analogue)", ""]
    plot_table1(args, stats_by_dataset, out_dir / "policy_eval_table1.png")
    for dataset in done:
        png = out_dir / f"policy_eval_{dataset}.png"
        plot_dataset(args, dataset, png)
        lines.append(f"![{dataset}]({png.name})")
    tmp = out_md.with_suffix(".md.part")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, out_md)


def _rliable_version():
    from importlib.metadata import version

    return version("rliable")


if __name__ == "__main__":
    args = parse_flags(Args)
    command = "python benchmarks/policy_eval.py " + " ".join(sys.argv[1:])
    check_args(args)
    for d in args.datasets:
        check_stamp(args, d, write=not args.report_only)
    failed = 0
    if not args.report_only:
        made_by = {"commit": git_commit(), "machine": machine(), "date": time.strftime("%Y-%m-%d", time.gmtime())}
        jobs = []
        for dataset in args.datasets:
            # seed-major inside a dataset: if the time runs out, every column has its first seeds
            for seed in range(1, args.seeds + 1):
                for col in COLUMNS:
                    out = raw_path(args.raw_dir, dataset, col[0], seed)
                    if col[0] in args.columns and not out.exists():
                        jobs.append((dataset, col, seed, out, made_by))
        if jobs or args.note:  # who made these runs, where: kept for every later report (also --report-only)
            prov = resolve(args.raw_dir) / "PROVENANCE.md"
            prov.parent.mkdir(parents=True, exist_ok=True)
            with open(prov, "a") as f:
                f.write(f"- {made_by['date']}: `{command}` at commit `{made_by['commit']}` on {made_by['machine']}: "
                        f"{len(jobs)} run(s) to make" + (f"; note: {args.note}" if args.note else "") + "\n")
        left = {d: sum(j[0] == d for j in jobs) for d in args.datasets}
        bad = {d: 0 for d in args.datasets}
        started = time.time()
        with ThreadPoolExecutor(args.workers) as pool:
            futures = {pool.submit(run_one, args, j): j[0] for j in jobs}
            for fut in as_completed(futures):
                dataset = futures[fut]
                if fut.exception() is not None or fut.result() is None:  # a broken run must not pass unnoticed
                    if fut.exception() is not None:
                        print(f"FAILED {dataset}: {fut.exception()!r}", flush=True)
                    bad[dataset] += 1
                    failed += 1
                left[dataset] -= 1
                more = sum(left.values()) > 0  # the last dataset's report is the final one, written below
                if left[dataset] == 0 and bad[dataset] == 0 and more:  # a dataset is complete: rewrite the report now
                    write_report(args, command, 0)
                    print(f"--- {dataset} done, report written ({time.time() - started:.0f} s)", flush=True)
        if jobs and failed == len(jobs):
            fail(f"all {failed} runs failed (their last stderr lines are above); the report is not rewritten", code=1)
    write_report(args, command, failed)
    if failed:
        fail(f"{failed} of the runs failed (their last stderr lines are above); the report lists only the others",
             code=1)  # fmt: skip
