"""The sweep's report: benchmarks/results/sample_efficiency.md and its PNGs, from the finished runs' TensorBoard
logs (statistics, the tables per grid and environment, the paper's orderings, the figures, every run's
provenance). write_report is what benchmarks/sweep.py calls after each finished run and with --only-report."""

import calendar
import json
import math
import os
import subprocess
import time
from pathlib import Path

import numpy as np
from common import gym_registry, provenance, read_scalars
from sweep_grids import (
    GRID_FLAGS,
    GRIDS,
    OUT_MD,
    PAPER_TABLE2,
    RAW_DIR,
    STUDY_GRIDS,
    TABLE2_COLUMNS,
    VARIANT_NOTES,
    VARIANTS,
    list_jobs,
    slug,
)
from sweep_runner import ROOT, TIME_FORMAT, job_done, load_attempts, made_attempts, run_wall_s


def mean_ci(x):
    """Mean and half-width of the 95% Student-t CI of the mean (nan with fewer than 2 values)."""
    from scipy import stats

    x = np.asarray(x, dtype=np.float64)
    if len(x) == 0:
        return float("nan"), float("nan")
    if len(x) < 2:
        return float(x.mean()), float("nan")
    return float(x.mean()), float(stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x)))


def diff_ci(a, b):
    """95% CI of mean(a) - mean(b), Welch's t (unequal variances); None with fewer than 2 values on a side."""
    from scipy import stats

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(a) < 2 or len(b) < 2:
        return None
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    d = a.mean() - b.mean()
    se = math.sqrt(va + vb)
    if se == 0:
        return d, d, d
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    h = stats.t.ppf(0.975, dof) * se
    return d, d - h, d + h


def iqm_ci(x, reps=2000):
    """Interquartile mean and its 95% percentile-bootstrap CI, by rliable (fixed seed: the report is reproducible)."""
    from rliable import library as rly
    from rliable import metrics

    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return (float(x.mean()) if len(x) else float("nan")), float("nan"), float("nan")
    np.random.seed(0)
    point, interval = rly.get_interval_estimates({"v": x.reshape(-1, 1)},
                                                 lambda s: np.array([metrics.aggregate_iqm(s)]), reps=reps)
    return float(point["v"][0]), float(interval["v"][0, 0]), float(interval["v"][1, 0])


def job_scalars(folder):
    """The scalars of the job folder's run (read_scalars: honours purge_step of resumed runs)."""
    runs = Path(folder) / "runs"
    scalars = {}
    for d in sorted(p for p in runs.iterdir() if p.is_dir()) if runs.exists() else []:
        scalars.update(read_scalars(d))  # one run folder per job (a from-scratch restart deletes the old one)
    return scalars


def load_run(job):
    """The finished job's result.json and its scalars."""
    folder = Path(job["folder"])
    return json.loads((folder / "result.json").read_text()), job_scalars(folder)


def final_eval(scalars):
    """(step, value) of eval/episodic_return at its last logged step, or None."""
    pts = scalars.get("eval/episodic_return", [])
    return pts[-1] if pts else None


def late_return(scalars, budget, frac=0.2):
    """(mean of eval/episodic_return over the evaluations at steps >= (1 - frac) x budget, how many), or None when
    the run has none there (a run that diverged before): for a 100K-step run evaluated every 10K, the 80K, 90K and
    100K evaluations."""
    vals = [v for s, v in scalars.get("eval/episodic_return", []) if s >= (1 - frac) * budget]
    return (float(np.mean(vals)), len(vals)) if vals else None


def curve_band(runs, tag):
    """Steps common to every run, with mean and 95% t half-width per step."""
    from scipy import stats

    series = [dict(r[2].get(tag, [])) for r in runs]  # r = (job, result, scalars)
    steps = sorted(set.intersection(*(set(s) for s in series))) if series else []
    if not steps:
        return None
    y = np.array([[s[k] for k in steps] for s in series], dtype=np.float64)
    m = y.mean(0)
    h = stats.t.ppf(0.975, len(y) - 1) * y.std(0, ddof=1) / math.sqrt(len(y)) if len(y) > 1 else np.zeros_like(m)
    return np.array(steps), m, h


def table2_cell(env, variant):
    variant = {"SAC (SB3)": "SAC"}.get(variant, variant)  # the paper's SAC is stable-baselines3's
    base = env.split("-")[0]
    row = PAPER_TABLE2.get(base)
    if row is None or variant not in TABLE2_COLUMNS:
        return "-"
    return row[TABLE2_COLUMNS.index(variant)]


def num(x, digits=0):
    """x rounded for a table, never "-0"."""
    return f"{round(x, digits) + 0.0:.{digits}f}"


def fmt(m, h, digits=0):
    if not np.isfinite(m):
        return "-"
    return f"{num(m, digits)} ± {num(h, digits)}" if np.isfinite(h) else f"{num(m, digits)} (n=1)"


def no_value(has_runs, thing):
    """What an empty side of a claim lacks: a finished run, or `thing` in its finished runs."""
    return f"(no {thing})" if has_runs else "(no finished run)"


def fmt_n(vals, none="(no finished run)"):
    """mean ± CI (n=N) of a list; fmt already says (n=1) where there is no CI; `none` for an empty list."""
    if len(vals) == 0:
        return none
    s = fmt(*mean_ci(vals))
    return s if "(n=" in s else f"{s} (n={len(vals)})"


def late_bellman(scalars, frac=0.5):
    """log10 of the median squared Bellman error over the last `frac` of the run's logged steps."""
    pts = scalars.get("losses/bellman_error", [])
    if not pts:
        return None
    last = pts[-1][0]
    vals = [v for s, v in pts if s >= (1 - frac) * last]
    med = float(np.median(vals))
    return math.log10(med) if med > 0 and np.isfinite(med) else (float("inf") if not np.isfinite(med) else None)


# (a, b, what, paper's evidence): the paper claims mean(a) > mean(b) for the quantity
# Pairs whose order the paper reports. For the pairs in Table 2 the claimed direction is that of the paper's means for
# the same environment (e.g. on Hopper its SAC beats its DouBel), and the evidence says where the paper's own
# difference is not significant (on Ant, its SAC above its DouBel); the others hold for every environment.
TABLE2_PAIRS = [("DouBel", "SAC (T10)"), ("DouBel", "SAC"), ("DouBel (NB)", "SAC"), ("SAC", "SAC (T10)"),
                ("DouBel (H3)", "SAC (H3)")]
# the 500K grids' question, one plain sentence each
HEADLINES = [("DouBel", "SAC"), ("DouBel (H3)", "SAC (H3)"), ("DouBel (entropy -6)", "SAC (entropy -6)")]
OTHER_CLAIMS = [
    ("DouBel (entropy -6)", "SAC (entropy -6)", "return", "Table 2 / Sec. 6.2 (DouBel > SAC), here with "
     "stable-baselines3's target entropy -dim(A) in both"),
    # App. A.4 / Fig. 9 (20 runs each, the target replaced at every gradient step)
    ("DQN + DouBel (lam 0.2)", "DQN + DouBel (lam 0.1)", "return", "App. A.4 / Fig. 9: \"the value of lambda = 0.2 "
     "seems to perform best on all the tasks\""),
    ("DQN + DouBel (lam 0.2)", "DQN + DouBel (lam 0.05)", "return", "App. A.4 / Fig. 9: \"the value of lambda = 0.2 "
     "seems to perform best on all the tasks\""),
    ("DQN + DouBel (lam 0.2)", "DQN", "return", "App. A.4 / Fig. 9: \"we observe on several games "
     "improvements of DouBel over DQN\" (not on every game)"),
    ("SAC (SB3)", "SAC", "return", "not the paper's claim but its premise: its SAC is stable-baselines3's, so "
     "\"holds\" here would mean sac.py is significantly weaker than the library the paper built on"),
    ("DouBel", "SAC + BC (T10)", "return", "App. A.2 / Fig. 7: the model losses do not stabilise FQE at a target "
     "update of 10 the way DouBel does"),
    ("SAC (T10)", "DouBel", "bellman", "Fig. 4 / Sec. 6.2: with the fast target the Bellman error of SAC (T10) blows "
     "up, DouBel's remains a lot more contained"),
    # App. A.3 / Fig. 8 (the lam sweep) states one ordering ("0.05 slightly outperforming" 0.1) and describes the two
    # ends in words, not as final returns; those two are our reading of it, tested on the final return like the rest
    ("DouBel (H3) --lam 0.05", "DouBel (H3) --lam 0.1", "return", "App. A.3 / Fig. 8: \"the value of 0.05 slightly "
     "outperforming the value of lambda = 0.1\" (0.05, 0.1 and 0.2 \"perform rather similarly\")"),
    ("DouBel (H3) --lam 0.1", "DouBel (H3) --lam 0.01", "return", "our reading of App. A.3 / Fig. 8, which states no "
     "final-return ordering here: with lam 0.01 \"SAC shows signs of instability\" (as lam goes to 0 DouBel becomes "
     "SAC (T10)); the sharp drops in return it names are on Ant-v4"),
    ("DouBel (H3) --lam 0.1", "DouBel (H3) --lam 0.5", "return", "our reading of App. A.3 / Fig. 8, which states no "
     "final-return ordering here: with lam 0.5 and 1.0 \"learning becomes slow\" (no sharp drops)"),
]


def claims_for(env, labels):
    """(a, b, quantity, the paper's evidence) for each claim 'a > b' whose two variants are in the grid."""
    base = env.split("-")[0]
    out = []
    for a, b in TABLE2_PAIRS:
        if base in PAPER_TABLE2 and a in labels and b in labels:
            pa, pb = (PAPER_TABLE2[base][TABLE2_COLUMNS.index(v)] for v in (a, b))
            (ma, ha), (mb, hb) = ((float(x) for x in cell.split(" ± ")) for cell in (pa, pb))
            if ma < mb:
                a, b, pa, pb = b, a, pb, pa
            # the paper's difference and its 95% half-width from the two CIs (normal approximation, 20 runs each)
            d, h = abs(ma - mb), math.hypot(ha, hb)
            weak = (f"; the paper's own difference, {num(d)} ± {num(h)} (from its two CIs), is not significant"
                    if d <= h else "")
            out.append((a, b, "return", f"Table 2 ({base}, 500K steps): {a} {pa} vs {b} {pb}{weak}"))
    return out + [c for c in OTHER_CLAIMS if c[0] in labels and c[1] in labels]


def verdict(ci, claim_gt=True):
    if ci is None:
        return "undecided (fewer than 2 runs on a side)"
    d, lo, hi = ci
    if lo > 0:
        return "**holds**" if claim_gt else "**does not hold**"
    if hi < 0:
        return "**does not hold** (the opposite is significant)"
    return "undecided (the 95% CI of the difference contains 0)"


def progress_lines(grid, todo):
    """Report lines for the runs started and not finished: how far each got, and in how long."""
    out = []
    started = [j for j in todo if list(Path(j["folder"]).glob("runs/*/events.out.tfevents.*"))]
    if started:
        out += ["Runs started and not finished (in progress, or interrupted: the next invocation resumes them "
                "from their checkpoint when one was written):", ""]
    for j in started:
        sc = job_scalars(j["folder"])
        step = max((pts[-1][0] for pts in sc.values() if pts), default=0)
        ev = final_eval(sc)
        attempts = load_attempts(j["folder"])
        spent = sum(a.get("wall_s", 0.0) for a in made_attempts(attempts))
        last = attempts[-1] if attempts else {}
        if last and "rc" not in last:  # running now
            spent += time.time() - calendar.timegm(time.strptime(last["start"], TIME_FORMAT))
        out.append(f"- {j['variant']} {j['env']} seed {j['seed']}: logged up to step {step:,} of "
                     f"{grid.total_timesteps:,} after {spent / 60:.0f} min"
                     + (f"; last evaluation {ev[1]:.0f} at step {ev[0]:,}" if ev else "")
                     + f" ({len(attempts)} attempt(s))")
    if started:
        out.append("")
    return out


def bellman_table(labels, runs_per_label, total, dqn=False):
    """Every variant's squared Bellman error: each run's median and largest value over its second half, and its
    largest value over the whole run with the step it was logged at."""
    residual = ("the squared residual r + gamma (1-d) max_a' Q(s',a') - Q(s,a) of the Q-network" if dqn else
                "the mean over the two critics of each one's squared soft Bellman residual, r + gamma (Q(s',a') - "
                "alpha log pi(a'|s')) - Q(s,a)")
    out = [f"`losses/bellman_error` (every `--log-every` steps, on the training batch: {residual}, "
           "the critic bootstrapping on itself, no target network), every variant that logs it. The second half of "
           "a run is its logged steps from half of its "
           f"last logged step on (steps >= {total // 2:,} of a {total:,}-step run). A largest value far above the "
           "second half's is a transient (its step says when), not a lasting divergence.", "",
           "| variant | runs | second half: geometric mean over runs of each run's median | per seed: median, "
           "second half | per seed: largest, second half | per seed: largest over the run (at step) |",
           "|---|---|---|---|---|---|"]
    for lab, rs in zip(labels, runs_per_label):
        per = []
        for r in rs:
            pts, median = r[2].get("losses/bellman_error", []), late_bellman(r[2])
            if median is None:
                continue
            late = max(v for s, v in pts if s >= 0.5 * pts[-1][0])
            peak = max(pts, key=lambda p: p[1])  # the first step holding the largest value
            per.append((r[0]["seed"], median, late, peak))
        if not per:
            continue
        per.sort(key=lambda t: t[0])
        out.append(f"| {lab} | {len(per)} | {10 ** np.mean([t[1] for t in per]):.3g} | "
                   + ", ".join(f"{seed}: {10 ** m:.3g}" for seed, m, _, _ in per) + " | "
                   + ", ".join(f"{seed}: {late:.3g}" for seed, _, late, _ in per) + " | "
                   + ", ".join(f"{seed}: {v:.3g} ({s:,})" for seed, _, _, (s, v) in per) + " |")
    return out + [""] if len(out) > 4 else []


def dirty_scripts_line(results):
    """For the attempts made in a checkout with uncommitted changes (+dirty): did the script that ran (its git blob)
    equal the script of the commit named? Returns the sentence for the report."""
    same, other, unknown = 0, [], 0
    for result in results:
        for a in made_attempts(result.get("attempts", [])):
            commit = a.get("commit", "")
            if not commit.endswith("+dirty"):
                continue
            try:
                p = subprocess.run(["git", "rev-parse", f"{commit[:-6]}:{result.get('script', '?')}"], cwd=ROOT,
                                   capture_output=True, text=True)
            except OSError:  # no git here
                p = None
            if p is None or p.returncode != 0 or "script_blob" not in a:
                unknown += 1
            elif p.stdout.strip() == a["script_blob"]:
                same += 1
            else:
                other.append(f"{result.get('variant')} seed {result.get('seed')}")
    return (f" (+dirty: other files of the checkout had uncommitted changes; the script that ran, by its git blob, "
            f"is that commit's version in {same} of {same + len(other) + unknown} such attempts"
            + (f"; it differs in {', '.join(other)}" if other else "")
            + (f"; {unknown} not checkable here (commit or blob missing)" if unknown else "") + ")")


def version(attempt):
    """The code an attempt ran, by git blob: the script's, and since issue 48 the run module's it imports
    (`abc1234` + runkit.py `def5678`); an attempt recorded before has the script's alone, which then held it all."""
    modules = attempt.get("module_blobs") or {}
    return f"`{attempt.get('script_blob', '?')[:7]}`" + "".join(f" + {m} `{b[:7]}`" for m, b in sorted(modules.items()))


def provenance_lines(runs):
    """Every finished run: its attempts, whether it resumed from a checkpoint, the script versions it ran under."""
    crossed = []
    out = ["<details><summary>Every finished run: attempts, script versions, wall time</summary>", "",
           "A stopped run resumes from its checkpoint, exactly (resumed), or starts afresh when it had none (the "
           "partial run is deleted). The script versions (git blobs of the script, and of the run module it imports "
           "where it does) are those of the attempts the run's steps come from; a second one is marked ✱ (the run "
           "was resumed under a newer script), and `git diff` of the last "
           "commits in brackets shows what changed in the script between them.", "",
           "| variant | env | seed | final return | attempts (resumed) | script versions (last commit) | wall min |",
           "|---|---|---|---|---|---|---|"]
    for (env, lab), rs in runs.items():
        for job, result, scalars in sorted(rs, key=lambda r: r[0]["seed"]):
            attempts = result.get("attempts", [])
            made = made_attempts(attempts)  # the attempts whose steps the run holds (earlier ones were deleted)
            blobs = list(dict.fromkeys(version(a) for a in made))
            commits = list(dict.fromkeys(a.get("script_last_commit", "?") for a in made))
            if len(blobs) > 1:
                crossed.append(f"{lab} {env} seed {job['seed']}")
            fe = final_eval(scalars)
            wall = run_wall_s(attempts) if attempts else result.get("wall_s", 0.0)
            out.append(f"| {lab} | {env} | {job['seed']} | {num(fe[1]) if fe else '-'} | {len(attempts) or 1} "
                       f"({sum(bool(a.get('resumed')) for a in attempts)}) | "
                       + (", ".join(b + (" ✱" if i else "") for i, b in enumerate(blobs)) or "-")
                       + f" ({', '.join(commits) or '-'}) | {wall / 60:.1f} |")
    out += ["", (f"Resumed under a newer script version: {', '.join(crossed)}." if crossed else
                 "No run was resumed under another script version."), "", "</details>", ""]
    return out


def verdict_groups(verdicts):
    """{verdict wording: [claims]} of [(claim, CI of the difference or None)], in the order the page states them."""
    groups = {"hold": [], "do not hold (the opposite is significant)": [], "are undecided": [],
              "cannot be tested yet, with fewer than 2 runs on a side": []}
    for claim, ci in verdicts:
        groups[list(groups)[3 if ci is None else 0 if ci[1] > 0 else 1 if ci[2] < 0 else 2]].append(claim)
    return groups


SINGULAR = {"hold": "holds", "do not hold (the opposite is significant)": "does not hold (the opposite is significant)",
            "are undecided": "is undecided"}  # verdict_groups' wordings after a count of 1


def counted(n, wording):
    """'1 holds', '2 hold', '1 is undecided': a verdict_groups wording after its count, its verb agreeing."""
    return f"{n} {SINGULAR.get(wording, wording) if n == 1 else wording}"


def orderings(n):
    """'1 ordering', '3 orderings'."""
    return f"{n} ordering" + ("" if n == 1 else "s")


def summary_lines(env, labels, finals, verdicts, budget):
    """What the runs show, in two sentences made from the numbers below them (so it cannot go stale)."""
    groups = verdict_groups(verdicts)
    seeds = ", ".join(f"{lab} {len(finals[lab])}" for lab in labels)
    out = [f"**In short** ({env}; finished runs per variant: {seeds})."]
    if verdicts:
        bellman = any("Bellman" in claim for claim, _ in verdicts)
        out[0] += (f" Of the {orderings(len(verdicts))} tested below, on the final return"
                   + (" (Table 2's statistic) and the Bellman error" if bellman else "") + ": "
                   + "; ".join(counted(len(c), k) + (f" ({', '.join(c)})" if c else "") for k, c in groups.items()
                               if c or k != list(groups)[3]) + ".")
    paper_mean = {lab: float(table2_cell(env, lab).split()[0]) for lab in labels if table2_cell(env, lab) != "-"}
    pct = [f"{lab} {100 * np.mean(finals[lab]) / paper_mean[lab]:.0f}%" for lab in labels
           if finals[lab] and paper_mean.get(lab, 0) > 0]
    if pct:
        out[0] += (" Mean final return as a share of the paper's Table 2 mean at 500K steps: " + ", ".join(pct)
                   + f" (at {budget:,} steps, {budget / 500_000:.0%} of the paper's budget).")
    return out + [""]


def dir_flags(args):
    """The --raw-dir / --out-md flags that reproduce this report's folders (none for the defaults)."""
    flags = []
    for flag, value, default in (("--raw-dir", args.raw_dir, RAW_DIR), ("--out-md", args.out_md, OUT_MD)):
        if Path(value).resolve() != (ROOT / default).resolve():
            rel = Path(value).resolve()
            flags.append(f"{flag} {rel.relative_to(ROOT) if rel.is_relative_to(ROOT) else rel}")
    return (" " + " ".join(flags)) if flags else ""


def report_grids(args):
    """The grids the page covers: the study grids with a finished run (the only files the runner commits, so a clone
    rebuilds the same page), or the grid asked for alone (also when no study grid has a finished run yet, e.g.
    --only-report of a study not started)."""
    if args.grid not in STUDY_GRIDS:
        return [args.grid]
    return [g for g in STUDY_GRIDS if any((Path(args.raw_dir) / g).glob("*/*/seed*/result.json"))] or [args.grid]


TITLES = {
    "dqn-a4": "# DQN with and without DouBel, the target replaced at every gradient step (App. A.4, Fig. 9)",
    "sb3-baseline": "# sac.py beside stable-baselines3's SAC, the library the paper's SAC is (Walker2d-v4, 100K steps)",
    "walker-500k": "# Table 2 at the paper's budget: SAC and DouBel on Walker2d-v4, 500K steps",
    "walker-500k-h3": "# Table 2 at the paper's budget, three-layer critics: SAC (H3) and DouBel (H3) on Walker2d-v4",
    "walker-500k-entropy": "# Target entropy -6 against -3: SAC and DouBel on Walker2d-v4, 500K steps (Table 2's SAC)",
    "walker-500k-nb": "# DouBel (NB), no bias correction, at the paper's budget: Walker2d-v4, 500K steps (Table 2)",
    "walker-500k-t10": "# SAC (T10), a hard target copy every 10 steps, at the paper's budget: Walker2d-v4, 500K steps",
}


# flags that change nothing a run computes (where it writes, how often it saves, what it records besides)
MACHINERY_FLAGS = ("--checkpoint-every", "--save-model", "--capture-video", "--exp-name", "--track",
                   "--wandb-project-name", "--wandb-entity", "--no-cuda", "--cuda")


def changed_flags(grid):
    """The flags every run of `grid` adds that change what it computes (its --flags, a grid's own settings)."""
    flags, out = list(grid.common_flags), []
    for i, f in enumerate(flags):
        if f.startswith("--") and f not in MACHINERY_FLAGS:
            out += [f] + ([flags[i + 1]] if i + 1 < len(flags) and not flags[i + 1].startswith("--") else [])
    return out


def header_lines(args, command, rewritten, dirs):
    """The page's title and what every grid shares: how the runs were made, when and by what the page was written."""
    grids = report_grids(args)
    dqn = all(VARIANTS[v][0].startswith("dqn") for g in grids for v in GRIDS[g].variants)
    h3 = any("--critic-layers" in VARIANTS[v][1] for g in grids for v in GRIDS[g].variants)
    settings = ("Table 4's settings where it gives them: a 3x256 Q-network, Adam 3e-4, 10K steps before learning, "
                "epsilon decayed over the first 10% of the run, one gradient step per environment step, the target "
                "replaced at every gradient step, DouBel lam 0.2; the batch of 256, the games and the budget are "
                "ours" if dqn else
                "the paper's Table 3 settings: 2x256 critics and actor" + (" (the H3 variants' critics, "
                "`--critic-layers 3`: 3x256)" if h3 else "") + ", Adam 3e-4, batch 256, 10K random steps, one "
                "gradient step per environment step; DouBel lam 0.1 and a target copy every 10 gradient steps")
    changed = {g: changed_flags(GRIDS[g]) for g in grids}
    changed = {g: f for g, f in changed.items() if f}
    at_500k = all(GRIDS[g].total_timesteps == 500_000 for g in grids)
    seeds = max(len(GRIDS[g].seeds) for g in grids)
    defaults = (f"Every run uses its script's defaults ({settings}) and its variant's flags (the table under each "
                "grid's heading)" + ("." if dqn or at_500k else "; only the budget differs from the paper.")
                if not changed else
                f"The runs use their scripts' defaults ({settings}) and their variant's flags (the table under each "
                "grid's heading), **except what these flags set, which every run of the grid adds: "
                + "; ".join(f"grid `{g}`: `{' '.join(f)}`" for g, f in changed.items())
                + "**; so these are not the paper's settings.")
    commits = "--commit" in command.split()
    grid = grids[0] if len(grids) == 1 else "<grid>"  # several: each one's name, below
    return [
        TITLES.get(args.grid, "# Sample efficiency of SAC with a fast target, with and without DouBel (Table 2, "
                   "Fig. 4, Fig. 6, App. A)"),
        "",
        "Written by `benchmarks/sweep.py` from the TensorBoard logs of the runs under "
        f"`{args.raw_dir}` (regenerated after every finished run). " + defaults,
        ("**Fig. 9 shows curves of 20 runs per variant at a budget the paper does not state; ours are at the budget "
         "stated per table with fewer seeds, so only the orderings are compared.**" if dqn else
         f"**The paper's Table 2 is at 500K environment steps, this page's budget, with 20 seeds to our {seeds}: "
         "its numbers stand beside ours, and its orderings are tested.**" if at_500k else
         "**The paper's numbers are at 500K environment steps and 20 seeds; ours at the budget stated per table, "
         "so they are not expected to match; the orderings are what is compared.**"),
        "",
        (f"- runs made by `python benchmarks/sweep.py --grid {grid}{dirs}` (resumable; each run's exact command is "
         f"in its `result.json`); this page rewritten by `{command}`" if rewritten
         else f"- command: `{command}`"),
        f"- report written: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, on top of HEAD "
        f"`{provenance()['commit']}`" + (" (the runner commits the page after it writes it)" if commits else ""),
        ("- Table 4 gives no batch size; the DQN scripts use 256, as the SAC experiments (Table 3)." if dqn else
         "- Table 3 prints the burn-in as `10e+4` and the replay size as `10e+6`; the scripts read them as 1e4 and "
         "1e6 (stable-baselines3's MuJoCo values, which Sec. 6.2 says it uses)." if at_500k else
         "- Table 3 prints the burn-in as `10e+4` and the replay size as `10e+6`; the scripts read them as 1e4 and "
         "1e6 (stable-baselines3's MuJoCo values, which Sec. 6.2 says it uses); a literal 1e5 burn-in would leave a "
         "100K-step run without a single gradient step."),
        "- A run whose values stop being finite ends with the scripts' exit code 3 (diverged); the runner records "
        "it as finished (`\"diverged\": true` in its `result.json`) and the tables mark it †; its final return "
        "is its last evaluation before it diverged (which flatters the diverged variant).",
        "",
    ]


def grid_runs_lines(grid, runs):
    """Where and how a grid's finished runs (runs: (env, variant) -> [(job, result, scalars)]) were made: commits,
    machines, wall times, the command, and the variants' scripts and flags."""
    commits = sorted({a.get("commit", "?") for rs in runs.values() for r in rs
                      for a in (made_attempts(r[1]["attempts"]) if r[1].get("attempts") else [r[1]])})
    machines = sorted({r[1]["machine"] for rs in runs.values() for r in rs})
    per_variant = {}
    for (_, v), rs in runs.items():
        per_variant.setdefault(v, set()).update(r[1]["machine"] for r in rs)
    ids = {m: f"({i})" for i, m in enumerate(machines, 1)}  # each machine named once, then by its number
    where = (f"- machine(s): {'; '.join(machines)}; one torch thread per run" if len(machines) <= 1 else
             "- machines: " + "; ".join(f"{i} {m}" for m, i in ids.items())
             + ("; every variant ran on each" if all(m == set(machines) for m in per_variant.values()) else
                "; by variant: " + ", ".join(f"{v} on {' and '.join(ids[x] for x in sorted(m))}"
                                             for v, m in per_variant.items()))
             + "; one torch thread per run (the wall times below are not a speed comparison between variants)")
    walls = [run_wall_s(r[1]["attempts"]) if "attempts" in r[1] else r[1]["wall_s"] for rs in runs.values()
             for r in rs]
    dirty = dirty_scripts_line([r[1] for rs in runs.values() for r in rs]) if any(
        c.endswith("+dirty") for c in commits) else ""
    return [f"- runs made at commit(s): {', '.join(f'`{c}`' for c in commits)}{dirty}", where,
            f"- wall time per run: median {np.median(walls) / 60:.1f} min (min {min(walls) / 60:.1f}, max "
            f"{max(walls) / 60:.1f}), shared machine; an attempt whose partial run was deleted (restarted "
            "from scratch) is not counted", *variants_lines(grid)]


def variants_lines(grid):
    """What every run of the grid runs: the command's shape and each variant's script and flags."""
    return [f"- each run: `python <script> --env-id <env> --seed <K> --total-timesteps {grid.total_timesteps} "
            "--threads 1 <variant flags>" + "".join(" " + f for f in grid.common_flags) + "` in its job "
            "folder (exact commands in each `result.json`)", "",
            "| variant | script and flags |", "|---|---|",
            *(f"| {v} | `{VARIANTS[v][0]}{''.join(' ' + f for f in VARIANTS[v][1])}`"
              + (f" ({VARIANT_NOTES[v]})" if v in VARIANT_NOTES else "") + " |" for v in grid.variants), ""]


def final_row(env, lab, rs, budget, paper=True):
    """One variant's row of the final-return table (with paper: its Table 2 cell too): (row, final returns, (late
    mean, count) per run, notes on the runs that diverged)."""
    fe = [(r[0]["seed"], final_eval(r[2])) for r in rs]
    fe = [(s, f) for s, f in fe if f is not None]
    vals = [f[1] for _, f in fe]
    late = [x for x in (late_return(r[2], budget) for r in rs) if x is not None]
    steps = sorted({f[0] for _, f in fe})
    m, h = mean_ci(vals)
    iq, lo, hi = iqm_ci(vals) if vals else (float("nan"),) * 3
    iq_s = ("-" if not vals else f"{num(iq)} (n<5: no CI)" if len(vals) < 5
            else f"{num(iq)} [{num(lo)}, {num(hi)}]" if np.isfinite(lo) else num(iq))
    div = {r[0]["seed"]: r[1].get("diverged_line", "diverged") for r in rs if r[1].get("diverged")}
    notes = [f"{lab} seed {s}: {line.strip()}" for s, line in sorted(div.items())]
    per = ", ".join(f"{s}: {num(f[1])}{'†' if s in div else ''}" for s, f in sorted(fe, key=lambda t: t[0]))
    nan = any(not np.isfinite(v) for v in vals)
    row = (f"| {lab} | {len(vals)} ({','.join(str(s) for s, _ in sorted(fe))}) | "
           f"{','.join(f'{s:,}' for s in steps) or '-'} | {fmt(m, h)}{' NaN!' if nan else ''} | "
           f"{iq_s} | {per or '-'} |" + (f" {table2_cell(env, lab)} |" if paper else ""))
    return row, vals, late, notes


def return_claim(a, b, evidence, finals, lates, has_runs, budget):
    """The line of a claim 'a > b' on the final return (and its second look, the last fifth), and its CI."""
    ci = diff_ci(finals[a], finals[b])
    fa, fb = (fmt(*mean_ci(finals[v])) if finals[v] else no_value(has_runs[v], "evaluation") for v in (a, b))
    nums = (f"{a} {fa} vs {b} {fb}"
            + (f", difference {num(ci[0])} [{num(ci[1])}, {num(ci[2])}]" if ci else ""))
    late = diff_ci(lates[a], lates[b])
    nums += (f". Over the last fifth of the run (each run's mean of its evaluations from step "
             f"{0.8 * budget:,.0f} on): {verdict(late).split(' (')[0]}, {a} "
             f"{fmt_n(lates[a], no_value(has_runs[a], 'evaluation in the last fifth'))} vs {b} "
             f"{fmt_n(lates[b], no_value(has_runs[b], 'evaluation in the last fifth'))}"
             + (f", difference {num(late[0])} [{num(late[1])}, {num(late[2])}]" if late else ""))
    return f"- {a} > {b} (final return): {verdict(ci)}. {nums}. Paper: {evidence}.", ci


def bellman_claim(a, b, evidence, runs_a, runs_b, labels):
    """The line of a claim 'a's Bellman error > b's' (runs_a, runs_b: their finished runs), and its CI."""
    la = [x for x in (late_bellman(r[2]) for r in runs_a) if x is not None]
    lb = [x for x in (late_bellman(r[2]) for r in runs_b) if x is not None]
    ci = diff_ci(la, lb)
    nums = (f"median squared Bellman error over the second half of each run, geometric mean over "
            f"runs: {a} {10 ** np.mean(la):.3g} (n={len(la)}) vs {b} {10 ** np.mean(lb):.3g} "
            f"(n={len(lb)})" if la and lb else "no Bellman error logged" if runs_a and runs_b
            else "no finished run on a side yet")
    if ci:
        nums += (f"; ratio {10 ** ci[0]:.3g}x, 95% CI [{10 ** ci[1]:.3g}x, {10 ** ci[2]:.3g}x] "
                 "(Welch t on log10)")
    return (f"- {a} Bellman error > {b}'s: {verdict(ci)}. {nums}. Paper: {evidence}."
            + (f" ({b}'s loss holds lam times this very residual, so part of the gap is by "
               "construction" + ("; the Bellman table below has plain SAC beside it" if "SAC"
                                 in labels else "") + ".)" if b.startswith("DouBel") else "")), ci


def orderings_lines(env, labels, runs, finals, lates, late_counts, budget):
    """The paper's orderings between the grid's variants, each with its verdict at this budget. Returns (lines,
    [(claim, CI of the difference)])."""
    claims = claims_for(env, labels)
    if not claims:
        return [], []
    lines = ["Orderings the paper claims, at this budget (95% Welch-t CI of the difference of means, "
             "for the Bellman error of the runs' log10 medians, i.e. of the log of the ratio; holds = CI "
             "above 0 (a ratio above 1), does not hold = CI below 0, else undecided). The verdict is on "
             "the final return, Table 2's statistic; the one on the last fifth of the run is a second "
             "look, not counted in the summary ("
             + (f"less noisy: each run's mean over its evaluations from 80% of the budget on, "
                f"{np.median(late_counts):.0f} per run (median), instead of its last one"
                if late_counts and np.median(late_counts) > 1 else
                "no finished run has an evaluation there yet" if not late_counts else
                "here one evaluation per run, so mostly the final return again") + "):", ""]
    verdicts = []
    has_runs = {lab: bool(runs.get((env, lab))) for lab in labels}
    for a, b, what, evidence in claims:
        if what == "return":
            line, ci = return_claim(a, b, evidence, finals, lates, has_runs, budget)
            verdicts.append((f"{a} > {b}", ci))
        else:
            line, ci = bellman_claim(a, b, evidence, runs.get((env, a), []), runs.get((env, b), []), labels)
            verdicts.append((f"{a}'s Bellman error > {b}'s", ci))
        lines.append(line)
    return lines + [""], verdicts


def nothing_logged(what):
    return (f"No figure: no finished run logged {what} (the losses are written every `--log-every` steps once "
            "learning has started; these runs were shorter than that).")


def returns_figure(path, env, g, labels, runs):
    """The learning curves: left, mean and 95% t band over the seeds; right, every run. Returns the page's lines."""
    import matplotlib.pyplot as plt

    if not any(runs.get((env, lab)) for lab in labels):
        return []
    if not any(r[2].get("eval/episodic_return") for lab in labels for r in runs.get((env, lab), [])):
        return ["No learning curves: no finished run has an evaluation (`--eval-every` is larger than the runs, "
                "or 0).", ""]
    fig, (ax, ax_runs) = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
    seen = []  # every run's values: the band of a 2-seed mean (t = 12.7) must not set the axis
    for i, lab in enumerate(labels):
        rs = runs.get((env, lab), [])
        band = curve_band(rs, "eval/episodic_return") if rs else None
        if band is None:
            continue
        x, m, h = band
        ax.plot(x, m, color=f"C{i}", label=f"{lab} (n={len(rs)})")
        ax.fill_between(x, m - h, m + h, color=f"C{i}", alpha=0.2)
        for k, r in enumerate(rs):
            pts = r[2].get("eval/episodic_return", [])
            seen += [v for _, v in pts]
            ax_runs.plot(*zip(*pts), color=f"C{i}", lw=0.8, alpha=0.8, label=lab if k == 0 else None)
    if seen:
        lo, hi = min(seen), max(seen)
        ax.set_ylim(lo - 0.05 * (hi - lo + 1), hi + 0.05 * (hi - lo + 1))
    for a, title in ((ax, f"{env}: mean and 95% t CI over seeds ({g})"), (ax_runs, "every run")):
        a.set_xlabel("environment steps")
        a.set_title(title)
        a.grid(alpha=0.3)
    ax.set_ylabel("deterministic eval return")
    ax.legend(fontsize=8)
    if seen:
        ax_runs.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [f"![learning curves]({path.name})", "",
            f"`{path.name}`: `eval/episodic_return` against environment steps, mean and 95% t band "
            "over the seeds (steps every run logged), the axis limited to the runs' own values; right, "
            "every run.", ""]


def bellman_figure(path, env, g, labels, runs):
    """Every run's squared Bellman error, log scale (Fig. 4 has SAC (T10) and DouBel; the others for scale). Returns
    the page's lines (none when no variant has a finished run)."""
    import matplotlib.pyplot as plt

    if not any(runs.get((env, lab)) for lab in labels):
        return []
    if not any(r[2].get("losses/bellman_error") for lab in labels for r in runs.get((env, lab), [])):
        return [nothing_logged("`losses/bellman_error`"), ""]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, lab in enumerate(labels):
        for k, r in enumerate(runs.get((env, lab), [])):
            pts = r[2].get("losses/bellman_error", [])
            if pts:
                ax.plot(*zip(*pts), color=f"C{i}", lw=0.8, alpha=0.8,
                        label=f"{lab} (each of {len(runs[(env, lab)])} runs)" if k == 0 else None)
    ax.set_yscale("log")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("squared Bellman error (losses/bellman_error)")
    ax.set_title(f"{env}: every run, log scale (Fig. 4 style, {g})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    shown = [lab for lab in labels if any(r[2].get("losses/bellman_error") for r in runs.get((env, lab), []))]
    missing = [lab for lab in labels if lab not in shown]
    return [f"![Bellman error]({path.name})", "",
            f"`{path.name}`: `losses/bellman_error` of every run of {', '.join(shown)}, as logged "
            "(every `--log-every` steps)" + (f"; none from {', '.join(missing)} (no finished run yet, or its "
                                             "script logs no Bellman error)" if missing else "") + ".", ""]


def random_return_line(env, episodes=20, seed=0):
    """The page's reference: the mean undiscounted return of uniformly random actions (DQN grids' environments)."""
    import gymnasium as gym

    gym_registry([env])
    e = gym.make(env)
    e.action_space.seed(seed)
    returns = []
    for k in range(episodes):
        e.reset(seed=seed + k)
        done, total = False, 0.0
        while not done:
            _, r, terminated, truncated, _ = e.step(e.action_space.sample())
            total, done = total + float(r), terminated or truncated
        returns.append(total)
    e.close()
    m, h = mean_ci(returns)
    return [f"A uniformly random policy scores {fmt(m, h, 1)} here (mean ± 95% t CI over {episodes} episodes, "
            f"reset seeds {seed}-{seed + episodes - 1}; computed when the page is written).", ""]


RUNAWAY = 2  # a run's value estimates ran away above RUNAWAY x the best return any run on the environment reached


def value_table(env, labels, runs):
    """DQN grids: did the value estimates run away? Each run's largest batch mean of Q(s,a) (`losses/qf_values`) and
    its last one, against the best episode return any run on env recorded. Returns (the page's lines, {variant:
    (the seeds that ran away, runs)})."""
    tags = ("charts/episodic_return", "eval/episodic_return")
    rs_all = [r for lab in labels for r in runs.get((env, lab), [])]
    returns = [v for r in rs_all for tag in tags for _, v in r[2].get(tag, [])]
    if not returns or not any(r[2].get("losses/qf_values") for r in rs_all):
        return [], {}
    best = max(returns)
    out = [f"`losses/qf_values` (every `--log-every` steps: the mean of Q(s,a) over the training batch) against the "
           f"best undiscounted episode return any run on {env} recorded, **{best:.3g}** (training episodes and "
           "evaluations). App. A.4 says FQE \"did not diverge\" in these environments even at a target update "
           "of 1. A run whose values become non-finite stops with exit code 3 (†); the looser sense is counted "
           f"here: a run *ran away* when its batch mean of Q(s,a) climbed above {RUNAWAY}x the best return "
           "recorded. A value is a discounted sum of rewards (gamma 0.99), so a batch mean above every return any "
           f"policy here reached overestimates; the factor {RUNAWAY} leaves room for a policy better than any "
           "seen. The ratios are shown, to judge by another line.", "",
           "| variant | runs | ran away (seeds) | per seed: largest batch mean of Q(s,a) (at step"
           + ("; x the best return" if best > 0 else "") + ") | per seed: last |", "|---|---|---|---|---|"]
    counts = {}
    for lab in labels:
        per = sorted((r[0]["seed"], max(pts, key=lambda p: p[1]), pts[-1][1])
                     for r in runs.get((env, lab), []) if (pts := r[2].get("losses/qf_values")))
        if not per:
            continue
        away = [seed for seed, (_, v), _ in per if v > RUNAWAY * best]
        counts[lab] = (away, len(per))
        out.append(f"| {lab} | {len(per)} | {len(away)}" + (f" ({', '.join(map(str, away))})" if away else "")
                   + " | " + ", ".join(f"{seed}: {v:.3g} ({s:,}" + (f"; {v / best:.2g}x" if best > 0 else "") + ")"
                                       for seed, (s, v), _ in per)
                   + " | " + ", ".join(f"{seed}: {last:.3g}" for seed, _, last in per) + " |")
    return out + [""], counts


def dqn_findings(grid, runs, facts):
    """The DQN grids' plain paragraph, made from the numbers of the tables below it (so it cannot go stale): the
    paper's orderings over all environments, the Bellman error against lam, and the value estimates that ran away."""
    groups = verdict_groups([(f"{claim} on {env}", ci) for env in grid.envs
                             for claim, ci in facts.get(env, {}).get("verdicts", [])])
    n = sum(len(c) for c in groups.values())
    if not n:
        return []
    out = [f"**What the runs show** (written from the tables below, so it changes as they do). Of the paper's "
           f"{orderings(n)} over the environments, on the final return: "
           + "; ".join(counted(len(c), k) + (f" ({', '.join(c)})" if c and k != "are undecided" else "")
                       for k, c in groups.items() if c) + "."]
    if not groups["hold"] and not groups["do not hold (the opposite is significant)"]:
        out.append("At these seeds nothing here confirms or contradicts \"lambda = 0.2 seems to perform best on all "
                   "the tasks\", nor DouBel's improvements over DQN: the seeds spread too far for either.")
    labels = list(grid.variants)
    for env in grid.envs:
        geo = {}
        for lab in labels:
            logs = [x for x in (late_bellman(r[2]) for r in runs.get((env, lab), [])) if x is not None]
            if logs:
                geo[lab] = 10 ** np.mean(logs)
        if len(geo) == len(labels):
            vals = [geo[lab] for lab in labels]
            trend = ("it falls at every step as lam grows (DQN is lam 0)" if all(a > b for a, b in zip(vals, vals[1:]))
                     else "it does not fall steadily as lam grows (DQN is lam 0)")
            out.append(f"Bellman error on {env} (geometric mean of the runs' second-half medians), "
                       + ", ".join(f"{lab} {geo[lab]:.3g}" for lab in labels) + f": {trend}.")
    if len(out) > 2:
        out.append("(DouBel's loss holds lam times this very residual, so part of a fall with lam is by "
                   "construction.)")
    counts = {}
    for env in grid.envs:
        for lab, (away, total) in facts.get(env, {}).get("values", {}).items():
            a, t = counts.get(lab, (0, 0))
            counts[lab] = (a + len(away), t + total)
    diverged = sum(bool(r[1].get("diverged")) for rs in runs.values() for r in rs)
    if counts:
        away = sum(a for a, _ in counts.values())
        out.append((f"{diverged} run(s) diverged to a non-finite value (exit code 3)." if diverged else
                    "No run's values became non-finite (none stopped with exit code 3).")
                   + f" The value estimates ran away (above {RUNAWAY}x the best return recorded) in {away} of "
                   f"{sum(t for _, t in counts.values())} runs: "
                   + ", ".join(f"{lab} {a} of {t}" for lab, (a, t) in counts.items()) + "; by environment, "
                   + ", ".join(f"{env} {sum(len(w) for w, _ in facts[env]['values'].values())}"
                               for env in grid.envs if facts.get(env, {}).get("values")) + ".")
        if away and not diverged:
            dq = [counts[lab] for lab in counts if "DouBel" in lab]
            da, dt = sum(a for a, _ in dq), sum(t for _, t in dq)
            out.append("So App. A.4's \"FQE did not diverge\" holds here only in the sense that no value became "
                       "non-finite" + (f"; the DouBel term did not prevent it (DouBel runs {da} of {dt})." if da
                                       else "."))
    return [" ".join(out), ""]


def losses_figure(path, env, g, labels, runs):
    """DQN grids: the median over seeds of losses/qf_loss, losses/doubel_loss and losses/bellman_error per variant,
    log scale (does FQE diverge at a target update of 1? App. A.4 says it did not). Returns the page's lines."""
    import matplotlib.pyplot as plt

    tags = ("losses/qf_loss", "losses/doubel_loss", "losses/bellman_error")
    if not any(runs.get((env, lab)) for lab in labels):
        return []
    if not any(r[2].get(tag) for tag in tags for lab in labels for r in runs.get((env, lab), [])):
        return [nothing_logged("`losses/qf_loss`, `losses/doubel_loss` or `losses/bellman_error`"), ""]
    fig, axes = plt.subplots(1, 4, figsize=(20, 4.0))
    for ax, tag in zip(axes, tags):
        for i, lab in enumerate(labels):
            curves = [dict(r[2].get(tag, [])) for r in runs.get((env, lab), [])]
            steps = sorted(set.intersection(*(set(c) for c in curves))) if curves and all(curves) else []
            if steps:
                ax.plot(steps, [np.median([c[t] for c in curves]) for t in steps], color=f"C{i}",
                        label=f"{lab} (n={len(curves)})")
        ax.set_yscale("log")
        ax.set_xlabel("environment steps")
        ax.set_title(f"{tag}, median over seeds", fontsize=10)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    ax = axes[3]
    for i, lab in enumerate(labels):
        for k, r in enumerate(runs.get((env, lab), [])):
            pts = r[2].get("losses/qf_values", [])
            if pts:
                ax.plot(*zip(*pts), color=f"C{i}", lw=0.8, alpha=0.8, label=lab if k == 0 else None)
    ax.set_yscale("symlog", linthresh=10)
    ax.set_xlabel("environment steps")
    ax.set_title("losses/qf_values, every run", fontsize=10)
    fig.suptitle(env)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [f"![losses]({path.name})", "",
            f"`{path.name}`: the FQE loss, the DouBel term (`lam R^2`; DQN has none) and the squared Bellman "
            "error of the current network, each the median over the seeds at every logged step, log scale; right, "
            "every run's batch mean of Q(s,a) (symmetric log scale, linear within ±10), where a run whose values "
            "ran away shows.", ""]


MILESTONE_GRIDS = ("walker-500k", "walker-500k-h3", "walker-500k-entropy", "walker-500k-nb", "walker-500k-t10")


def dqn_grid(grid):
    return all(VARIANTS[v][0].startswith("dqn") for v in grid.variants)


def headline_lines(env, labels, finals, budget):
    """The 500K grids: does DouBel beat SAC at the paper's budget? One plain sentence per pair, whichever way the
    95% Welch-t CI of the difference of mean final returns falls."""
    out = []
    for a, b in HEADLINES:
        if a not in labels or b not in labels:
            continue
        ci = diff_ci(finals[a], finals[b])
        where = f"on {env} at {budget:,} steps"
        if ci is None:
            out.append(f"**{a} against {b} {where}: not testable yet (fewer than 2 finished runs on a side).**")
            continue
        nums = (f"the difference of the mean final returns is {num(ci[0])}, 95% CI [{num(ci[1])}, {num(ci[2])}] "
                f"({len(finals[a])} and {len(finals[b])} runs)")
        out.append(f"**{a} beats {b} {where}**: {nums}." if ci[1] > 0 else
                   f"**{b} beats {a} {where}, against the paper's Table 2**: {nums}." if ci[2] < 0 else
                   f"**Whether {a} beats {b} {where} is undecided**: {nums}, an interval that contains 0.")
    return out + [""] if out else []


def milestone_lines(env, labels, runs, budget, claims, parts=5):
    """The 500K grids: eval/episodic_return at each fifth of the budget (100K, ..., 500K steps), per variant mean ±
    95% t CI and IQM [bootstrap CI], and each return ordering's verdict there."""
    steps = [budget * k // parts for k in range(1, parts + 1)]
    at = {lab: {t: [v for r in runs.get((env, lab), []) for s, v in r[2].get("eval/episodic_return", []) if s == t]
                for t in steps} for lab in labels}
    lines = [f"#### {env}: the same statistics at each fifth of the budget", "",
             "`eval/episodic_return` at exactly that step (runs that have logged it); mean ± 95% t CI, and IQM "
             "[95% bootstrap CI] from 5 runs on.", "",
             "| variant | " + " | ".join(f"{t // 1000}K" for t in steps) + " |", "|---|" + "---|" * len(steps)]
    for lab in labels:
        cells = []
        for t in steps:
            vals = at[lab][t]
            cell = fmt_n(vals, none="-")
            if len(vals) >= 5:
                m, lo, hi = iqm_ci(vals)
                cell += f"; IQM {num(m)} [{num(lo)}, {num(hi)}]"
            cells.append(cell)
        lines.append(f"| {lab} | " + " | ".join(cells) + " |")
    lines.append("")
    for a, b, what, _ in claims:
        if what == "return":
            lines.append(f"- {a} > {b}: " + "; ".join(
                f"{t // 1000}K {verdict(diff_ci(at[a][t], at[b][t])).split(' (')[0]}" for t in steps) + ".")
    return lines + [""]


def run_dips(scalars, budget):
    """A run's collapses, as Fig. 5 shows them: [(step, value)] of its evaluations at steps >= budget / 2 that fall
    below half of the best evaluation the run made before them."""
    best, dips = -math.inf, []
    for s, v in scalars.get("eval/episodic_return", []):
        if s >= budget / 2 and v < 0.5 * best:
            dips.append((s, v))
        best = max(best, v)
    return dips


def lowest_dip(dips):
    """', lowest 812 (341,000)': the lowest of a run's [(step, return)] dips and its step; '' for a run without."""
    if not dips:
        return ""
    step, value = min(dips, key=lambda p: p[1])
    return f", lowest {value:.0f} ({step:,})"


def dips_lines(env, labels, runs, budget):
    """The 500K grids: how many runs of each variant collapse and recover in their second half (the paper's Fig. 5:
    a few SAC (H3) seeds are erratic, all 20 DouBel (H3) runs stable)."""
    lines = [f"#### {env}: collapses in the second half of a run (the paper's Fig. 5)", "",
             f"A dip is an evaluation at a step >= {budget // 2:,} below half of the best evaluation the run made "
             "before it (a policy that had learned, then lost it for a while); every run's curve is in the right "
             "panel of the learning curves below.", "",
             "| variant | runs with a dip | dips, all runs | per seed: dips, lowest (at step) |", "|---|---|---|---|"]
    for lab in labels:
        per = sorted((r[0]["seed"], run_dips(r[2], budget)) for r in runs.get((env, lab), []))  # (job, result, scalars)
        if not per:
            continue
        cells = [f"{seed}: {len(d)}{lowest_dip(d)}" for seed, d in per]
        lines.append(f"| {lab} | {sum(1 for _, d in per if d)} of {len(per)} | {sum(len(d) for _, d in per)} | "
                     + "; ".join(cells) + " |")
    return lines + [""] if len(lines) > 6 else []


def training_return(scalars, budget, window=50_000):
    """The mean of charts/episodic_return over the training episodes that ended in the last `window` steps (the
    stochastic policy, as it trained), or None."""
    vals = [v for s, v in scalars.get("charts/episodic_return", []) if s > budget - window]
    return float(np.mean(vals)) if vals else None


def eval_mean(scalars):
    """The mean of every eval/episodic_return of the run (the area under its learning curve, per evaluation)."""
    vals = [v for _, v in scalars.get("eval/episodic_return", [])]
    return float(np.mean(vals)) if vals else None


READINGS = (("final evaluation", lambda sc, budget: (final_eval(sc) or (None, None))[1]),
            ("training episodes, last 50K steps", training_return),
            ("mean of all evaluations", lambda sc, budget: eval_mean(sc)))


def readings_lines(env, labels, runs, budget, pairs):
    """The 500K grids: each variant under three readings of the paper's "mean episodic return", and each pair's
    difference under each, with its 95% Welch-t CI, so that no verdict hangs on one reading of the metric."""
    per = {lab: [[f(r[2], budget) for r in runs.get((env, lab), [])] for _, f in READINGS] for lab in labels}
    per = {lab: [[v for v in vals if v is not None] for vals in rows] for lab, rows in per.items()}
    lines = [f"#### {env}: three readings of the return", "",
             "Table 2 reports a \"mean episodic return\" after 500K steps. Per run: its final deterministic "
             "evaluation (the tables above), the mean return of the training episodes (the stochastic policy) that "
             "ended in the last 50K steps (`charts/episodic_return`), and the mean of all its evaluations (the area "
             "under its curve). Mean ± 95% t CI over the runs.", "",
             "| variant | " + " | ".join(name for name, _ in READINGS) + " |", "|---|" + "---|" * len(READINGS)]
    for lab in labels:
        if any(per[lab]):
            lines.append(f"| {lab} | " + " | ".join(fmt_n(vals, none="-") for vals in per[lab]) + " |")
    lines.append("")
    for a, b in pairs:
        cells = []
        for i, (name, _) in enumerate(READINGS):
            ci = diff_ci(per[a][i], per[b][i])
            cells.append(f"{name} {num(ci[0])} [{num(ci[1])}, {num(ci[2])}]" if ci else f"{name}: fewer than 2 runs")
        lines.append(f"- {a} − {b}: " + "; ".join(cells) + ".")
    return lines + [""]


def temperature_lines(env, labels, runs, budget, window=50_000):
    """The SAC grids at 500K: the temperature (losses/alpha) and the policy's entropy (losses/entropy, logged since
    the entropy study) over the last 50K steps, per variant: what the target entropy changes."""
    rows = []
    for lab in labels:
        rs = runs.get((env, lab), [])
        alpha = [np.mean(v) for r in rs if (v := [x for s, x in r[2].get("losses/alpha", []) if s > budget - window])]
        ent = [np.mean(v) for r in rs if (v := [x for s, x in r[2].get("losses/entropy", []) if s > budget - window])]
        if alpha:
            rows.append(f"| {lab} | {fmt_ci3(alpha)} | "
                        f"{fmt_ci3(ent) if ent else '- (not logged by the scripts of these runs)'} |")
    if not rows:
        return []
    return [f"#### {env}: the temperature and the policy's entropy, last 50K steps", "",
            "Per run, the mean of `losses/alpha` and of `losses/entropy` (the batch's mean -log pi(a|s)) over the "
            "last 50K steps; mean ± 95% t CI over the runs.", "",
            "| variant | alpha | entropy |", "|---|---|---|", *rows, ""]


def fmt_ci3(vals):
    """mean ± CI of small quantities (alpha, entropy), three significant digits."""
    m, h = mean_ci(vals)
    return f"{m:.3g} ± {h:.2g} (n={len(vals)})" if np.isfinite(h) else f"{m:.3g} (n={len(vals)})"


def env_lines(out, g, grid, env, jobs, runs, facts=None):
    """One environment of a grid: the summary, the final-return table, the orderings, the Bellman table, the
    figures (written beside the page, out); facts (a dict) gets the environment's verdicts and value counts."""
    labels = [lab for lab in dict.fromkeys(j["variant"] for j in jobs if j["env"] == env)]
    paper = any(table2_cell(env, lab) != "-" for lab in labels)  # the DQN grids have no Table 2 column
    table = ["`eval/episodic_return` at the last evaluation of each run (the mean over the script's "
             "evaluation episodes of the deterministic policy); mean ± 95% CI (Student t over seeds) and "
             "interquartile mean [95% percentile-bootstrap CI] by rliable (below 5 runs the IQM of n values "
             "is their mean or median and a bootstrap CI is close to the seeds' range, so none is shown). "
             + (f"This grid's runs add `{' '.join(changed_flags(grid))}` to their scripts' defaults."
                if changed_flags(grid) else
                "With the DQN scripts' defaults an evaluation is 10 greedy episodes every 10K steps, and learning "
                "starts at 10K." if all(VARIANTS[v][0].startswith("dqn") for v in grid.variants) else
                "With the SAC scripts' defaults an evaluation is 5 episodes every 10K steps, and learning "
                "starts at 10K."),
             "",
             "| variant | runs (seeds) | last eval step | mean ± 95% CI | IQM [95% CI] | per seed |"
             + (" paper Table 2, 500K steps, mean ± 95% CI, 20 runs |" if paper else ""),
             "|---|---|---|---|---|---|" + ("---|" if paper else "")]
    finals, lates, late_counts, diverged_notes = {}, {}, [], []
    for lab in labels:
        row, finals[lab], late, notes = final_row(env, lab, runs.get((env, lab), []), grid.total_timesteps, paper)
        table.append(row)
        lates[lab] = [m for m, _ in late]
        late_counts += [k for _, k in late]
        diverged_notes += notes
    table.append("")
    if diverged_notes:
        table += ["† the run diverged (the script stopped with exit code 3 on a non-finite value); its value is"
                  " its last evaluation before that, which flatters the diverged variant. "
                  + "; ".join(diverged_notes), ""]
    orderings, verdicts = orderings_lines(env, labels, runs, finals, lates, late_counts, grid.total_timesteps)
    table += orderings
    if g in MILESTONE_GRIDS:
        table = headline_lines(env, labels, finals, grid.total_timesteps) + table
        table += milestone_lines(env, labels, runs, grid.total_timesteps, claims_for(env, labels))
        table += dips_lines(env, labels, runs, grid.total_timesteps)
        pairs = [(a, b) for a, b, what, _ in claims_for(env, labels) if what == "return"]
        table += readings_lines(env, labels, runs, grid.total_timesteps, pairs)
        if not dqn_grid(grid):
            table += temperature_lines(env, labels, runs, grid.total_timesteps)
    dqn = all(VARIANTS[v][0].startswith("dqn") for v in grid.variants)
    table += bellman_table(labels, [runs.get((env, lab), []) for lab in labels], grid.total_timesteps, dqn)
    values, counts = value_table(env, labels, runs) if dqn else ([], {})
    table += values
    if facts is not None:
        facts[env] = {"verdicts": verdicts, "values": counts}
    figure = f"{out.stem}_{g}_{slug(env)}"
    return ([f"### {env}: final deterministic evaluation return", "",
             *summary_lines(env, labels, finals, verdicts, grid.total_timesteps),
             *(random_return_line(env) if dqn else []), *table]
            + returns_figure(out.parent / f"{figure}_returns.png", env, g, labels, runs)
            + (losses_figure(out.parent / f"{figure}_losses.png", env, g, labels, runs) if dqn else
               bellman_figure(out.parent / f"{figure}_bellman.png", env, g, labels, runs)))


def entropy_lines(raw_dir, grid, runs):
    """walker-500k-entropy's question, as a 2x2: (SAC, DouBel) x (MBPO's target entropy -3, walker-500k's runs of the
    same seeds; stable-baselines3's -dim(A) = -6, this grid's), the paper's cells beside them, and three sentences:
    is SAC at -6 below SAC at -3, is the paper's SAC inside SAC at -6's interval, does DouBel > SAC hold at -6."""
    env, budget = grid.envs[0], grid.total_timesteps
    base = [j for j in list_jobs("walker-500k", GRIDS["walker-500k"], raw_dir, seeds=grid.seeds) if job_done(j)]
    cells = {(v, "-3"): [final_eval(load_run(j)[1]) for j in base if j["variant"] == v] for v in ("SAC", "DouBel")}
    for v in ("SAC", "DouBel"):
        cells[(v, "-6")] = [final_eval(r[2]) for r in runs.get((env, f"{v} (entropy -6)"), [])]
    cells = {k: [f[1] for f in fs if f is not None] for k, fs in cells.items()}
    lines = [f"### {env}: the target entropy, -3 (MBPO's, Table 3: the scripts' default) against -6 (-dim(A): "
             "stable-baselines3's default, the library the paper's SAC is)", "",
             f"Final deterministic evaluation at {budget:,} steps; mean ± 95% t CI (n runs), IQM from 5 runs on. "
             f"Target -3: the runs of grid `walker-500k` with this grid's seeds ({grid.seeds[0]}-{grid.seeds[-1]}; "
             "all 8 of its seeds are on [walker_500k.md](walker_500k.md)); target -6: this grid's.", "",
             "| variant | target -3 | target -6 | paper Table 2 (20 runs) |", "|---|---|---|---|"]
    for v in ("SAC", "DouBel"):
        row = []
        for t in ("-3", "-6"):
            vals = cells[(v, t)]
            cell = fmt_n(vals, none="(no finished run)")
            if len(vals) >= 5:
                m, lo, hi = iqm_ci(vals)
                cell += f"; IQM {num(m)} [{num(lo)}, {num(hi)}]"
            row.append(cell)
        lines.append(f"| {v} | {row[0]} | {row[1]} | {table2_cell(env, v)} |")
    lines.append("")

    def sentence(a, b, name_a, name_b, lower_is_news):
        ci = diff_ci(cells[a], cells[b])
        if ci is None:
            return f"- {name_a} against {name_b}: not testable yet (fewer than 2 finished runs on a side)."
        nums = f"difference {num(ci[0])}, 95% Welch CI [{num(ci[1])}, {num(ci[2])}]"
        word = ("below" if ci[2] < 0 else "above" if ci[1] > 0 else "not significantly different from")
        return f"- {name_a} is {word} {name_b}: {nums}."

    lines.append(sentence(("SAC", "-6"), ("SAC", "-3"), "SAC at target -6", "SAC at target -3", True))
    lines.append(sentence(("DouBel", "-6"), ("DouBel", "-3"), "DouBel at target -6", "DouBel at target -3", True))
    m, h = mean_ci(cells[("SAC", "-6")])
    paper_m, paper_h = (float(x) for x in table2_cell(env, "SAC").split(" ± "))
    if np.isfinite(h):
        inside = m - h <= paper_m <= m + h
        lines.append(f"- The paper's SAC, {num(paper_m)} ± {num(paper_h)}, is {'inside' if inside else 'outside'} "
                     f"SAC at -6's 95% interval [{num(m - h)}, {num(m + h)}].")
    else:
        lines.append("- Whether the paper's SAC lies inside SAC at -6's interval: not testable yet.")
    lines.append(sentence(("DouBel", "-6"), ("SAC", "-6"), "DouBel at target -6", "SAC at target -6", False))
    lines += ["", target_entropy_verdict(cells[("SAC", "-6")], cells[("SAC", "-3")], len(grid.seeds), paper_m,
                                         paper_h)]
    return lines + [""]


def target_entropy_verdict(sac6, sac3, n_seeds, paper_m, paper_h):
    """The grid's question in one bold sentence, once every seed of SAC has a final at both targets: the target
    entropy explains the paper's weaker SAC only if SAC at -6 is below SAC at -3 (Welch CI) and the paper's SAC mean
    is inside SAC at -6's 95% interval; SAC at -6 not below SAC at -3 rules this cause out."""
    if len(sac6) < n_seeds or len(sac3) < n_seeds:
        return (f"The verdict on the target entropy waits for every seed of SAC at both targets ({len(sac6)} of "
                f"{n_seeds} finished at -6, {len(sac3)} of {n_seeds} at -3).")
    d, lo, hi = diff_ci(sac6, sac3)
    m, h = mean_ci(sac6)
    inside = m - h <= paper_m <= m + h
    nums = (f"SAC at -6 − SAC at -3 = {num(d)}, 95% Welch CI [{num(lo)}, {num(hi)}] ({len(sac6)} and {len(sac3)} "
            f"runs); the paper's SAC, {num(paper_m)} ± {num(paper_h)}, is {'inside' if inside else 'outside'} SAC at "
            f"-6's interval [{num(m - h)}, {num(m + h)}]")
    if hi >= 0:
        return (f"**The target entropy does not explain the paper's weaker SAC: this cause is ruled out.** With "
                f"stable-baselines3's -6, SAC is {'stronger still' if lo > 0 else 'no weaker'}: {nums}.")
    if inside:
        return (f"**The target entropy can explain the paper's weaker SAC**: at -6, SAC falls to the paper's: {nums}.")
    return (f"**The target entropy explains part of the paper's weaker SAC, not all of it**: at -6, SAC is weaker, "
            f"but not as weak as the paper's: {nums}.")


def other_grid_finals(raw_dir, grid_name, variant, seeds):
    """{seed: final evaluation} of another grid's finished runs of `variant` (a page that compares across grids)."""
    out = {}
    for j in list_jobs(grid_name, GRIDS[grid_name], raw_dir, seeds=seeds):
        if j["variant"] == variant and job_done(j) and (f := final_eval(load_run(j)[1])) is not None:
            out[j["seed"]] = f[1]
    return out


def against_lines(raw_dir, grid, runs, label, paper_label, others):
    """walker-500k-nb and walker-500k-t10: the grid's one variant against its Table 2 cell and against walker-500k's
    runs of the same seeds (others: their labels there), each difference with its 95% Welch-t CI."""
    env = grid.envs[0]
    mine = [f[1] for r in runs.get((env, label), []) if (f := final_eval(r[2])) is not None]
    m, h = mean_ci(mine)
    paper = table2_cell(env, paper_label)
    lines = [f"### {env}: {label} against Table 2 and against walker-500k's runs", ""]
    if paper != "-":
        pm, ph = (float(x) for x in paper.split(" ± "))
        lines.append(f"- {label}: {fmt_n(mine)}; the paper's {paper} (20 runs) is "
                     + ("not testable yet." if not np.isfinite(h) else
                        f"{'inside' if m - h <= pm <= m + h else 'outside'} its 95% interval [{num(m - h)}, "
                        f"{num(m + h)}]."))
    for other in others:
        theirs = list(other_grid_finals(raw_dir, "walker-500k", other, grid.seeds).values())
        ci = diff_ci(mine, theirs)
        lines.append(f"- {label} − {other} (walker-500k, seeds {grid.seeds[0]}-{grid.seeds[-1]}, {fmt_n(theirs)}): "
                     + (f"{num(ci[0])}, 95% Welch CI [{num(ci[1])}, {num(ci[2])}]: "
                        + ("higher" if ci[1] > 0 else "lower" if ci[2] < 0 else "undecided") + "."
                        if ci else "not testable yet (fewer than 2 finished runs on a side)."))
    return lines + [""]


def nb_loss_lines(raw_dir, grid, runs, window=50_000):
    """walker-500k-nb: the bias correction at work. Per run, the mean over the last 50K steps of g's regression loss
    and of the DouBel and FQE losses, beside walker-500k's DouBel of the same seeds (which has no g)."""
    env, budget = grid.envs[0], grid.total_timesteps
    theirs = [(j, *load_run(j)) for j in list_jobs("walker-500k", GRIDS["walker-500k"], raw_dir, seeds=grid.seeds)
              if j["variant"] == "DouBel" and job_done(j)]
    tags = ("losses/g_loss", "losses/doubel_loss", "losses/qf_loss")
    rows = []
    for lab, rs in (("DouBel (NB)", runs.get((env, "DouBel (NB)"), [])), ("DouBel (walker-500k)", theirs)):
        cells = []
        for tag in tags:
            vals = [np.mean(v) for r in rs if (v := [x for s, x in r[2].get(tag, []) if s > budget - window])]
            cells.append(fmt_ci3(vals) if vals else "-")
        if rs:
            rows.append(f"| {lab} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    return [f"#### {env}: the bias correction's losses, last {window // 1000}K steps", "",
            "`losses/g_loss` is the value network g's regression loss (g(s') - V(s'))^2 (Alg. 2, line 4): how "
            "closely g tracks the next state's value that the correction needs; `losses/doubel_loss` is lam x the "
            "residual term (for NB with the correction subtracted, so it can be negative), `losses/qf_loss` FQE's "
            "loss, per critic. Per run, the mean over the logged steps; mean ± 95% t CI over the runs.", "",
            "| variant | g_loss | doubel_loss | qf_loss |", "|---|---|---|---|", *rows, ""]


def grid_lines(args, out, g, dirs):
    """One grid's section of the page: its runs, a table per environment, every run's provenance, what is left."""
    grid = GRIDS[g]
    jobs = list_jobs(g, grid, args.raw_dir)
    done = [j for j in jobs if job_done(j)]
    runs = {}
    for j in done:
        runs.setdefault((j["env"], j["variant"]), []).append((j, *load_run(j)))
    total = len(jobs)
    lines = [f"## Grid `{g}`: {', '.join(grid.envs)}, {grid.total_timesteps:,} environment steps, seeds "
             f"{grid.seeds[0]}-{grid.seeds[-1]}", ""]
    if grid.note:
        lines += [grid.note + ".", ""]
    partial = len(done) < total
    lines += [(f"**PARTIAL: {len(done)} of {total} runs finished.** Every number below may change as the "
               "remaining runs land; with fewer than 2 runs a variant has no CI."
               if partial else f"All {total} runs finished."), ""]
    rerun = f"python benchmarks/sweep.py {GRID_FLAGS.get(g, '--grid ' + g)} --workers 2{dirs}"
    if not done:
        return (lines + variants_lines(grid) + [f"Nothing finished yet. Run: `{rerun}`", ""]
                + progress_lines(grid, jobs))
    lines += grid_runs_lines(grid, runs)
    if g == "walker-500k-entropy":
        lines += entropy_lines(args.raw_dir, grid, runs)
    if g == "walker-500k-nb":
        lines += against_lines(args.raw_dir, grid, runs, "DouBel (NB)", "DouBel (NB)", ("DouBel", "SAC"))
        lines += nb_loss_lines(args.raw_dir, grid, runs)
    if g == "walker-500k-t10":
        lines += against_lines(args.raw_dir, grid, runs, "SAC (T10)", "SAC (T10)", ("SAC", "DouBel"))
    facts, per_env = {}, []
    for env in grid.envs:
        per_env += env_lines(out, g, grid, env, jobs, runs, facts)
    if all(VARIANTS[v][0].startswith("dqn") for v in grid.variants):
        lines += dqn_findings(grid, runs, facts)
    lines += per_env
    lines += provenance_lines(runs)
    todo = [j for j in jobs if not job_done(j)]
    lines += progress_lines(grid, todo)
    if todo:
        lines += [f"Still to run ({len(todo)}): `{rerun}` "
                  "(resumes; `--dry-run` lists them).", ""]
    return lines


def other_grids_lines(dirs):
    """The page's last section: the commands of the study's grids and of the paper's full Table 2."""
    return ["## The other grids", "",
            f"- `python benchmarks/sweep.py --grid walker-must --workers 2{dirs}`: the must grid (25 runs), "
            "resumes.",
            f"- `python benchmarks/sweep.py --grid hopper-should --workers 2{dirs}`: Hopper-v4, SAC, SAC (T10), "
            "DouBel, 5 seeds, 100K steps (15 runs).",
            f"- `python benchmarks/sweep.py --grid lam-sweep --workers 2{dirs}`: App. A.3's lam in "
            "{0.01, 0.05, 0.1, 0.2, 0.5}, DouBel with a 3-layer critic (as A.3 says), Walker2d-v4, 3 seeds, "
            "100K steps (15 runs).",
            "- `python benchmarks/sweep.py --grid paper --launcher slurm --slurm-partition <partition> "
            "--timeout-min 1440 --array-parallelism 256`: Table 2 in full (5 environments x 7 columns x 20 seeds, "
            "500K steps: 700 jobs) as one SLURM array through submitit; a job that is preempted or reaches its "
            "time limit is requeued and resumes from its checkpoint. `--dry-run` lists the jobs and what sbatch is "
            "given; `--slurm-extra account=<a> qos=<q>` adds sbatch options, `--slurm-setup '<shell line>'` runs "
            "lines before each script; the jobs run this checkout's Python and scripts by their paths, so the "
            "compute nodes must see them (and `--raw-dir`) at the same paths; while the array is queued or "
            "running, the same command refuses to submit it again (it asks `squeue`).",
            f"- `python benchmarks/sweep.py --grid walker-must hopper-should lam-sweep --workers 2{dirs}`: the "
            "three study grids as one queue, in that order (what is finished is skipped).", ""]


def write_report(args, command, rewritten):
    """The page (args.out_md) and its PNGs, written atomically (a reader never sees half a page)."""
    import matplotlib

    matplotlib.use("Agg")

    out = Path(args.out_md)
    out.parent.mkdir(parents=True, exist_ok=True)
    dirs = dir_flags(args)
    lines = header_lines(args, command, rewritten, dirs)
    for g in report_grids(args):
        lines += grid_lines(args, out, g, dirs)
    if set(report_grids(args)) <= set(STUDY_GRIDS):  # the 100K study's page; the other pages give their own command
        lines += other_grids_lines(dirs)
    tmp = Path(str(out) + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, out)
    print(f"report: {out}", flush=True)
