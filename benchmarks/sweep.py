"""Sweep runner: a grid of variants x environments x seeds x flag overrides, run here or on a SLURM cluster.

Each run is one subprocess `python <script> --env-id E --seed K --total-timesteps N --threads 1 [flags]` with
OMP_NUM_THREADS=1, started in its own job folder `<raw-dir>/<grid>/<variant>/<env>/seed<K>/`, so the script's
`runs/<run_name>/` lands inside it. Run by run resumable:
- a finished run (its job folder holds `result.json`, written only when the script exited 0) is never redone;
- an interrupted one restarts from its checkpoint when the script supports it (its `--help` mentions `--resume`
  and the folder holds `runs/*/checkpoint.pt`: `python <script> --resume runs/<run> <same flags>`), else from
  scratch (the half run's folder is deleted first);
- a script stopped by a signal, by the runner or from outside it (a scheduler's SIGTERM or SIGUSR2, a `kill`: exit
  code 128 + the signal, or killed by one of those), is interrupted, never failed: its checkpoint stays and the next
  invocation resumes it (a SIGKILL from outside the runner, e.g. the out-of-memory killer, is a failure);
- a failed one (any other exit code but 0 and 3, diverged) leaves `failed.json` (command, exit code, last 20 lines
  of stderr) and is tried again, from scratch, by the next invocation; the runner exits 1 at the end when any run
  failed or was stopped from outside.
`result.json` holds the exact command(s) of every attempt, the commit and the script's git blob, the machine, the
wall time, the exit code, the start and end dates and whether the run was resumed.

Launchers: `local` (default) runs --workers subprocesses at a time on this machine; `slurm` submits the grid as a
job array through submitit: 90 s before a job's time limit SLURM sends SIGUSR2 to the job and its script, which
writes its checkpoint and exits, and submitit requeues the job, which resumes it; a preemption sends SIGTERM, on
which the script writes its checkpoint too, and the cluster's requeue (PreemptMode=REQUEUE) or a resubmission of
the grid resumes it. `submitit-local` is the same submitit code path on this machine (submitit's LocalExecutor),
which is how CI tests the cluster path.

After each finished run (and with --only-report) the report is rewritten from the runs' TensorBoard logs:
benchmarks/results/sample_efficiency.md and its PNGs (final deterministic evaluation return per variant, mean and
95% t CI, IQM with rliable's bootstrap CI, the paper's Table 2 beside it, learning curves, squared Bellman error,
the paper's orderings marked holds / does not hold / undecided).

The defaults write under runs_benchmark/ (git-ignored). The committed study lives in benchmarks/results/ and is
extended with STUDY_FLAGS (`--raw-dir benchmarks/results/sweep_raw --out-md benchmarks/results/sample_efficiency.md`):

    python benchmarks/sweep.py --grid walker-must hopper-should lam-sweep --workers 2 \
        --raw-dir benchmarks/results/sweep_raw --out-md benchmarks/results/sample_efficiency.md --commit
                                                    # the whole study on this machine, one queue, resumable
    python benchmarks/sweep.py --grid paper --dry-run                        # the full Table 2 grid: 700 jobs
    python benchmarks/sweep.py --grid paper --launcher slurm --slurm-partition cpu --timeout-min 1440 \
        --slurm-extra account=myproj --slurm-setup 'module load gcc' --dry-run     # what sbatch gets
    python benchmarks/sweep.py --variants SAC DouBel --envs Hopper-v4 --seeds 1 2 3 --total-timesteps 50000 \
        --workers 2                                                          # your own grid, in runs_benchmark/
    python benchmarks/sweep.py --variants DouBel --envs Hopper-v4 --overrides lam=0.05 lam=0.2 \
        --flags checkpoint-every=10000                                       # script flags: one job per override
    python benchmarks/sweep.py --grid walker-must --only-report --raw-dir benchmarks/results/sweep_raw \
        --out-md benchmarks/results/sample_efficiency.md                    # rewrite the report from disk

A job folder that holds a run of another command (the grid changed, or two studies share --raw-dir) stops the
runner before it starts anything.
"""

import calendar
import fcntl
import functools
import getpass
import hashlib
import json
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
from common import fail, parse_flags, provenance, read_scalars  # noqa: E402

# ---------------------------------------------------------------------------------------------------------------
# Variants and grids
# ---------------------------------------------------------------------------------------------------------------

# What a variant's script does by default that its label names (the report's variants table).
VARIANT_NOTES = {"SAC": "Polyak-averaged target, the script's default",
                 "DouBel": "its defaults: --target-every 10 --lam 0.1",
                 "DouBel (NB)": "its defaults: --target-every 10 --lam 0.1",
                 "SAC + BC (T10)": "its defaults: --target-every 10 --lam 0.1",
                 "DQN": "its defaults: the target replaced every gradient step (--target-every 1)",
                 "DQN + DouBel": "its defaults: --target-every 1 --lam 0.2",
                 "SAC (SB3)": "stable-baselines3 2.9.2's SAC, the flags and evaluation of sac.py"}
# label -> (script, flags). Every script's defaults are the paper's Table 3 settings; only the budget changes.
VARIANTS = {
    "SAC": ("sac.py", ()),
    "SAC (T10)": ("sac.py", ("--target-every", "10")),
    "SAC (H3)": ("sac.py", ("--critic-layers", "3")),
    "DouBel": ("sac_doubel.py", ()),  # --target-every 10 --lam 0.1 are its defaults
    "DouBel (NB)": ("sac_doubel_nb.py", ()),
    "DouBel (H3)": ("sac_doubel.py", ("--critic-layers", "3")),
    "DouBel (NB, H3)": ("sac_doubel_nb.py", ("--critic-layers", "3")),
    "SAC + BC (T10)": ("sac_bc.py", ()),  # --target-every 10 is its default
    "DQN": ("dqn.py", ()),
    "DQN + DouBel": ("dqn_doubel.py", ()),  # --lam 0.2 is its default
    "DQN + DouBel (lam 0.2)": ("dqn_doubel.py", ()),  # the same runs as "DQN + DouBel", labelled for dqn-a4
    "DQN + DouBel (lam 0.05)": ("dqn_doubel.py", ("--lam", "0.05")),
    "DQN + DouBel (lam 0.1)": ("dqn_doubel.py", ("--lam", "0.1")),
    # stable-baselines3's own SAC, the library the paper's SAC is (benchmarks/sb3_sac.py; not in requirements.txt)
    "SAC (SB3)": ("benchmarks/sb3_sac.py", ()),
}


@dataclass(frozen=True)
class Grid:
    variants: tuple
    """labels of VARIANTS"""
    envs: tuple
    seeds: tuple
    total_timesteps: int
    overrides: tuple = ((),)
    """flag lists crossed with every variant (one job per variant x override); () = the variant as it is"""
    common_flags: tuple = ()
    """flags added to every job (after the variant's and the override's)"""
    note: str = ""


SAC5 = ("SAC", "SAC (T10)", "DouBel", "DouBel (NB)", "SAC + BC (T10)")
TABLE2_COLUMNS = ("DouBel", "DouBel (NB)", "SAC", "SAC (T10)", "DouBel (H3)", "DouBel (NB, H3)", "SAC (H3)")
LAMS = ("0.01", "0.05", "0.1", "0.2", "0.5")

GRIDS = {
    "walker-must": Grid(SAC5, ("Walker2d-v4",), (1, 2, 3, 4, 5), 100_000,
                        note="The runs resumed under a newer version of their script up to commit 7321454 (SAC "
                             "(T10), DouBel (NB) and SAC + BC (T10), seed 2: ✱ in the last table) crossed versions "
                             "that differ in flag parsing and help text only, not in what a run computes (`git diff "
                             "363074c 9de220f -- sac.py`, `git diff 9de220f a8395e0 -- sac_doubel_nb.py sac_bc.py`)"),
    # --checkpoint-every 10000: a hard kill (SIGKILL, a machine that stops at once) loses at most 10K steps of a
    # run, not the scripts' default 50K; checkpoints do not change what a run computes (tests/test_resume.py)
    "hopper-should": Grid(("SAC", "SAC (T10)", "DouBel"), ("Hopper-v4",), (1, 2, 3, 4, 5), 100_000,
                          common_flags=("--checkpoint-every", "10000")),
    # App. A.3: "The experimental setting is that of Sec. 6.2, using a three hidden layer critic."
    "lam-sweep": Grid(("DouBel (H3)",), ("Walker2d-v4",), (1, 2, 3), 100_000,
                      overrides=tuple(("--lam", lam) for lam in LAMS), common_flags=("--checkpoint-every", "10000"),
                      note="App. A.3 runs the lam sweep with a three hidden layer critic, so this grid does too. "
                           "What A.3 reports (Fig. 8, 20 seeds, 500K steps): lam 0.05, 0.1 and 0.2 perform rather "
                           "similarly (0.05 slightly above 0.1); 0.01 shows signs of instability (as lam goes to 0 "
                           "DouBel becomes SAC (T10)); with 0.5 and 1.0 learning becomes slow rather than unstable"),
    # Table 2: 5 environments x 7 columns, 20 seeds, 500K steps (a cluster's job; the HalfCheetah H3 cells are
    # "-" in the paper, run here all the same so the table has no hole)
    "paper": Grid(TABLE2_COLUMNS, ("Walker2d-v4", "Ant-v4", "Hopper-v4", "Humanoid-v4", "HalfCheetah-v4"),
                  tuple(range(1, 21)), 500_000),
    # Is sac.py as strong as the library the paper built on? stable-baselines3 SAC beside walker-must's SAC runs
    "sb3-baseline": Grid(("SAC (SB3)",), ("Walker2d-v4",), (1, 2, 3, 4, 5), 100_000),
    # Table 2's budget on the environment of its largest gap; seeds 1-5 of both come before 6-8 (seed-major order)
    "walker-500k": Grid(("SAC", "DouBel"), ("Walker2d-v4",), tuple(range(1, 9)), 500_000,
                        common_flags=("--checkpoint-every", "10000")),
    "walker-500k-h3": Grid(("DouBel (H3)", "SAC (H3)"), ("Walker2d-v4",), (1, 2, 3, 4, 5), 500_000,
                           common_flags=("--checkpoint-every", "10000")),
    # App. A.4 / Fig. 9: the target network replaced every gradient step (the DQN scripts' default) in every variant
    "dqn-a4": Grid(("DQN", "DQN + DouBel (lam 0.05)", "DQN + DouBel (lam 0.1)", "DQN + DouBel (lam 0.2)"),
                   ("MinAtar/Breakout-v1", "MinAtar/SpaceInvaders-v1", "LunarLander-v3"), (1, 2, 3), 100_000,
                   common_flags=("--checkpoint-every", "10000")),
    # tests: two DQN variants on CartPole, a few hundred steps
    "tiny": Grid(("DQN", "DQN + DouBel"), ("CartPole-v1",), (1, 2), 300,
                 common_flags=("--learning-starts", "100", "--eval-every", "150", "--eval-episodes", "1",
                               "--buffer-size", "1000", "--batch-size", "32", "--log-every", "50")),
}
STUDY_GRIDS = ("walker-must", "hopper-should", "lam-sweep")  # the report covers those with a finished run
# The committed study's folders. The defaults write under runs_benchmark/ (git-ignored), so that no command without
# these flags adds runs to, or rewrites, a committed file.
STUDY_FLAGS = "--raw-dir benchmarks/results/sweep_raw --out-md benchmarks/results/sample_efficiency.md"

# The paper's Table 2: undiscounted return after 500K training steps, mean ± 95% CI over 20 runs (copied verbatim).
PAPER_TABLE2 = {
    "Walker2d": ("3684 ± 160", "3606 ± 122", "2608 ± 449", "381 ± 191", "4275 ± 179", "3928 ± 151", "3478 ± 490"),
    "Ant": ("2978 ± 408", "3613 ± 435", "3323 ± 334", "-198 ± 208", "3801 ± 582", "3717 ± 623", "3290 ± 525"),
    "Hopper": ("2387 ± 300", "2356 ± 283", "2778 ± 248", "1676 ± 400", "2844 ± 243", "3077 ± 212", "2864 ± 186"),
    "Humanoid": ("4947 ± 71", "5005 ± 51", "4567 ± 109", "4848 ± 81", "5170 ± 68", "5229 ± 36", "4823 ± 528"),
    "HalfCheetah": ("9347 ± 206", "9216 ± 129", "8847 ± 412", "8260 ± 379", "-", "-", "-"),
}


@dataclass
class Args:
    """Runs a grid of training runs, resumably, here or on SLURM. The grids, the folders and the committed study:
    the top of benchmarks/sweep.py; the report it writes: benchmarks/results/sample_efficiency.md."""

    grid: tuple[str, ...] = ("walker-must",)
    """named grid: walker-must, hopper-should, lam-sweep, paper, tiny (several study grids: one queue, in order)"""
    variants: tuple[str, ...] = ()
    """run these variants (labels of the table at the top of this file) instead of the grid's"""
    envs: tuple[str, ...] = ()
    """run on these environment ids instead of the grid's"""
    total_timesteps: int = 0
    """environment steps per run instead of the grid's (0: the grid's); folders <grid>-<N>steps, custom-<N>steps"""
    workers: int = 1
    """runs at a time (local and submitit-local launchers), one thread each"""
    seeds: tuple[int, ...] = ()
    """run only these seeds of the grid (empty: all of them)"""
    overrides: tuple[str, ...] = ()
    """script flags crossed with every variant, one job each: lam=0.05 lam=0.2 (several in one: lam=0.2,tau=0.01)"""
    flags: str = ""
    """script flags added to every run: checkpoint-every=10000,learning-starts=5000 (a bare name: a switch)"""
    launcher: str = "local"
    """local (a subprocess pool here), submitit-local (submitit's LocalExecutor here) or slurm (submitit)"""
    raw_dir: str = "runs_benchmark/sweep_raw"
    """where the job folders go: <raw-dir>/<grid>/<variant>/<env>/seed<K>/ (the committed study: STUDY_FLAGS)"""
    out_md: str = "runs_benchmark/sample_efficiency.md"
    """the report (its PNGs go beside it, named after it)"""
    dry_run: bool = False
    """list the jobs (one command each, and whether each is done) and run nothing"""
    only_report: bool = False
    """rewrite the report from the runs on disk, run nothing"""
    no_report: bool = False
    """do not write the report"""
    commit: bool = False
    """git-commit each finished run's small files (result.json, attempts.json, TensorBoard events) and the report"""
    allow_dirty: bool = False
    """run a script that has uncommitted changes or is not in git (the default waits for it to be committed)"""
    wait_scripts_min: float = 30.0
    """when only jobs whose script is missing or uncommitted remain, wait this long for it (minutes) before giving up"""
    slurm_partition: str = ""
    """slurm: the partition (empty: the cluster's default)"""
    timeout_min: int = 1440
    """slurm / submitit-local: time limit of each job, minutes (a job that reaches it is requeued and resumes)"""
    cpus_per_task: int = 1
    """slurm: CPUs per job"""
    mem_gb: float = 8.0
    """slurm: memory per job, GB"""
    array_parallelism: int = 256
    """slurm: at most this many jobs of the array run at once (slurm_array_parallelism)"""
    max_requeues: int = 5
    """slurm / submitit-local: requeues after time-outs before a job is given up (preemptions do not count)"""
    submitit_dir: str = "runs/submitit"
    """submitit's own folder (pickled jobs, per-job stdout and stderr logs)"""
    slurm_extra: tuple[str, ...] = ()
    """slurm: more sbatch options, KEY=VALUE each (e.g. account=myproj qos=normal), submitit's additional parameters"""
    slurm_setup: tuple[str, ...] = ()
    """slurm: shell lines each job runs before its script (e.g. 'module load python/3.11'), submitit's slurm_setup"""


# ---------------------------------------------------------------------------------------------------------------
# Jobs
# ---------------------------------------------------------------------------------------------------------------


def slug(text):
    """'DouBel (NB, H3)' -> 'DouBel_NB_H3'; '--lam 0.01' -> 'lam0.01'."""
    return re.sub(r"[^A-Za-z0-9.-]+", "_", text.replace("--", "").replace("+", "plus")).strip("_")


def is_custom(args):
    """Whether the flags make a grid of their own (other variants, environments, script flags or budget than the
    named grid)."""
    base = GRIDS[args.grid]
    own = args.variants or args.envs or args.overrides or args.flags
    return bool(own) or args.total_timesteps not in (0, base.total_timesteps)


def is_custom_flags(args):
    """Whether any flag that makes a grid of its own is given (before the grid is known)."""
    return bool(args.variants or args.envs or args.total_timesteps or args.overrides or args.flags)


def selected_grid(args):
    """(folder name, Grid, the --grid ... flags that rebuild it): the named grid, or one of the flags' own.

    Own variants, environments or script flags make `custom-<N>steps`: own variants or environments drop the named
    grid's overrides and common flags (they belong to its variants), --overrides replaces its overrides and --flags
    adds to its common flags; another budget alone makes `<grid>-<N>steps`. --seeds picks seeds of a named grid,
    and sets the seeds of an own grid."""
    base = GRIDS[args.grid]
    if not is_custom(args):
        return args.grid, base, f"--grid {args.grid}"
    own = bool(args.variants or args.envs or args.overrides or args.flags)
    own_variants = bool(args.variants or args.envs)
    overrides = (tuple(script_flags(o) for o in args.overrides) if args.overrides
                 else ((),) if own_variants else base.overrides)
    common = (() if own_variants else base.common_flags) + script_flags(args.flags)
    grid = replace(base, variants=args.variants or base.variants, envs=args.envs or base.envs,
                   seeds=args.seeds or base.seeds, total_timesteps=args.total_timesteps or base.total_timesteps,
                   overrides=overrides, common_flags=common, note="")  # the note is about the named grid's runs
    flags = [f"--grid {args.grid}"]
    flags += ["--variants " + " ".join(shlex.quote(v) for v in args.variants)] if args.variants else []
    flags += ["--envs " + " ".join(args.envs)] if args.envs else []
    flags += ["--overrides " + " ".join(args.overrides)] if args.overrides else []
    flags += [f"--flags {args.flags}"] if args.flags else []
    flags += ["--seeds " + " ".join(map(str, grid.seeds)), f"--total-timesteps {grid.total_timesteps}"]
    name = f"custom-{grid.total_timesteps}steps" if own else f"{args.grid}-{grid.total_timesteps}steps"
    return name, grid, " ".join(flags)


REPORT_COMMAND = "SWEEP_REPORT_COMMAND"  # the runner's command, for the header of a report its child writes
SCRIPTS_EVAL_EVERY = 10_000  # every training script's --eval-every default
GRID_FLAGS = {}  # folder name of a grid -> the --grid ... flags that rebuild it (the report's commands)


def stale_job(job):
    """A job folder that holds a run of another command (the grid changed, or --raw-dir mixes two studies)."""
    p = Path(job["folder"]) / "attempts.json"
    if not p.exists():
        return None
    first = (json.loads(p.read_text()) or [{}])[0].get("cmd")
    if not first:  # nothing to compare with (a journal written by hand, or by an older runner)
        return None
    argv = first[2:]
    if argv[:1] == ["--resume"]:  # a first attempt that resumed (its journal was lost): compare what follows
        argv = argv[2:]
    return None if argv == job["argv"] else " ".join(first[1:])


def list_jobs(grid_name, grid, raw_dir, seeds=()):
    """Seed-major: seed 1 of every variant and environment, then seed 2, ... (partial results cover all variants)."""
    jobs = []
    for seed in seeds or grid.seeds:
        for env in grid.envs:
            for variant in grid.variants:
                for override in grid.overrides:
                    script, flags = VARIANTS[variant]
                    label = variant + (" " + " ".join(override) if override else "")
                    vslug = slug(variant) + ("__" + slug("_".join(override)) if override else "")
                    folder = Path(raw_dir).resolve() / grid_name / vslug / env.replace("/", "-") / f"seed{seed}"
                    argv = ["--env-id", env, "--seed", str(seed), "--total-timesteps", str(grid.total_timesteps),
                            "--threads", "1", *flags, *override, *grid.common_flags]
                    jobs.append({"grid": grid_name, "variant": label, "env": env, "seed": seed, "script": script,
                                 "argv": argv, "folder": str(folder)})
    return jobs


# The training scripts' exit code for a run whose values stopped being finite: the run is over, and that is its
# result (SAC (T10) blowing up is what the paper reports), so it is recorded as finished, with "diverged": true.
DIVERGED = 3
# A script stopped by a signal: it exits 128 + the signal after writing its checkpoint (SIGINT, SIGTERM, SIGUSR2:
# the training scripts' stop signals), or one of them killed it (its last periodic checkpoint stays). Not SIGKILL:
# from outside the runner that is the out-of-memory killer, and resuming would only meet it again.
STOPPED = {128 + s for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2)} | {
    -s for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2)}


def job_done(job):
    return (Path(job["folder"]) / "result.json").exists()


def script_state(script):
    """'ok', 'missing', 'untracked' or 'modified' (uncommitted changes) for a script of the repository."""
    path = ROOT / script
    if not path.exists():
        return "missing"
    tracked = subprocess.run(["git", "ls-files", "--error-unmatch", script], cwd=ROOT, capture_output=True)
    if tracked.returncode != 0:
        return "untracked"
    dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", script], cwd=ROOT, capture_output=True)
    return "ok" if dirty.returncode == 0 else "modified"


def script_identity(script):
    """The git blob hash of the script as it is on disk now (what exactly ran) and its last commit."""
    path = ROOT / script
    blob = subprocess.run(["git", "hash-object", str(path)], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    last = subprocess.run(["git", "log", "-1", "--format=%h", "--", script], cwd=ROOT, capture_output=True,
                          text=True).stdout.strip()
    return {"script_blob": blob, "script_last_commit": last or "?"}


_HELP_CACHE = {}


def script_help(script):
    """The script's --help text (cached per file version)."""
    path = ROOT / script
    key = (script, path.stat().st_mtime_ns)
    if key not in _HELP_CACHE:
        p = subprocess.run([sys.executable, str(path), "--help"], capture_output=True, text=True,
                           env=child_env(), timeout=300)
        _HELP_CACHE[key] = p.stdout
    return _HELP_CACHE[key]


def supports_resume(script):
    """The script's --help mentions --resume."""
    return "--resume" in script_help(script)


RUNNER_SET = ("--env-id", "--seed", "--total-timesteps", "--threads", "--resume")  # the runner sets these itself


def script_flags(text):
    """'lam=0.2,save-model' -> ('--lam', '0.2', '--save-model')."""
    out = []
    for item in filter(None, text.split(",")):
        name, eq, value = item.partition("=")
        out += [f"--{name}", value] if eq else [f"--{name}"]
    return tuple(out)


def check_script_flags(args):
    """--overrides and --flags: NAME=VALUE items, not a flag the runner sets, and every name a flag of every script
    of the grid (its --help); the values are checked by the scripts, which stop with one line and exit 2."""
    for text in (*args.overrides, args.flags):
        bad = [i for i in text.split(",") if not re.fullmatch(r"[a-z][a-z0-9-]*(=[^\s=]+)?", i)]
        if bad or not text.strip(","):
            fail(f"script flags are NAME=VALUE items joined by commas (lam=0.2,tau=0.01), got '{text}'")
        names = [t for t in script_flags(text) if t.startswith("--")]
        taken = [n for n in names if n in RUNNER_SET]
        if taken:
            fail(f"{' '.join(taken)} in '{text}': the runner sets it (use --envs, --seeds, --total-timesteps)")
        for variant in args.variants or GRIDS[args.grid].variants:
            script = VARIANTS[variant][0]
            unknown = [n for n in names if not re.search(rf"(?<![\w-]){re.escape(n)}(?![\w-])", script_help(script))]
            if unknown:
                fail(f"{script} has no flag {' '.join(unknown)} (from '{text}'; see python {script} --help)")


def child_env():
    return dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


def write_json(path, obj):
    """Atomic: a temporary file renamed over the target, so a kill never leaves half a JSON."""
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def prepare(job):
    """Decide how the job (not finished) starts: resume from its checkpoint, or from scratch in a clean folder.

    Returns the command (argv list, run with cwd = the job folder) and whether it resumes.
    """
    folder = Path(job["folder"])
    script = str(ROOT / job["script"])
    ckpts = sorted(folder.glob("runs/*/checkpoint.pt"))
    failed = (folder / "failed.json").exists()
    if ckpts and not failed and supports_resume(job["script"]):
        run = ckpts[-1].parent.relative_to(folder)
        return [sys.executable, script, "--resume", str(run), *job["argv"]], True
    attempts = load_attempts(folder)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    if attempts:  # the journal of earlier (interrupted / failed) attempts survives the clean-up
        write_json(folder / "attempts.json", attempts)
    return [sys.executable, script, *job["argv"]], False


def load_attempts(folder, last_write=None):
    """The job's attempts so far. One that never got an exit code (its runner was killed) is closed here: its end
    is the folder's last write before this attempt (`end_estimated`), so its wall time still counts."""
    p = Path(folder) / "attempts.json"
    attempts = json.loads(p.read_text()) if p.exists() else []
    for a in attempts:
        if "rc" not in a and last_write is not None:
            start = calendar.timegm(time.strptime(a["start"], "%Y-%m-%d %H:%M:%S UTC"))
            a.update(rc=None, end=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(last_write)),
                     wall_s=round(max(0.0, last_write - start), 1), end_estimated=True)
    return attempts


def last_write(folder):
    """The newest modification time of the job folder's files (logs, TensorBoard events, checkpoint)."""
    times = [f.stat().st_mtime for f in Path(folder).rglob("*") if f.is_file() and not f.name.endswith(".json")]
    return max(times, default=None)


def tail(path, n=20):
    try:
        return Path(path).read_text(errors="replace").splitlines()[-n:]
    except OSError:
        return []


class Attempt:
    """One attempt at one job: lock the folder, start the script, and on its exit write result.json / failed.json."""

    def __init__(self, job):
        self.job = job
        self.folder = Path(job["folder"])
        self.proc = None
        self.stopping = False  # the runner stops the script
        self.outcome = None

    def start(self):
        self.folder.mkdir(parents=True, exist_ok=True)
        self.lock = open(self.folder.parent / f".{self.folder.name}.lock", "w")  # outside the folder prepare() wipes
        try:
            fcntl.flock(self.lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.lock.close()
            return False  # another runner holds this job
        if job_done(self.job):
            self.release()
            return False
        written = last_write(self.folder)  # before prepare(), which may delete a half run
        self.cmd, self.resumed = prepare(self.job)
        self.attempts = load_attempts(self.folder, written)
        self.record = {"cmd": self.cmd, "cwd": str(self.folder), "resumed": self.resumed,
                       "start": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                       **script_identity(self.job["script"]), **provenance()}
        self.attempts.append(self.record)
        write_json(self.folder / "attempts.json", self.attempts)
        self.t0 = time.time()
        self.stdout = open(self.folder / "stdout.log", "a")
        self.stderr = open(self.folder / "stderr.log", "a")
        # its own process group: a terminal's Ctrl-C or `timeout` reaches the runner alone, which passes it on once
        self.proc = subprocess.Popen(self.cmd, cwd=self.folder, env=child_env(), stdout=self.stdout,
                                     stderr=self.stderr, stdin=subprocess.DEVNULL, preexec_fn=die_with_parent,
                                     process_group=0)
        return True

    def finish(self, rc):
        """The child exited with rc: record it (once). Returns 'done', 'failed' or 'interrupted'."""
        if self.outcome is None:
            self.outcome = self._finish(rc)
        return self.outcome

    def _finish(self, rc):
        self.stdout.close()
        self.stderr.close()
        wall = time.time() - self.t0
        self.record.update(rc=rc, end=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), wall_s=round(wall, 1))
        write_json(self.folder / "attempts.json", self.attempts)
        if self.stopping or rc in STOPPED:  # by the runner, or from outside: resumable, not failed
            self.release()
            return "interrupted"
        lines = tail(self.folder / "stderr.log")
        if rc == 2 and self.resumed and any("the run is finished" in line for line in lines):
            rc = 0  # the runner died after the script's last checkpoint and before result.json: it did finish
        if rc in (0, DIVERGED):
            result = {"grid": self.job["grid"], "variant": self.job["variant"], "env": self.job["env"],
                      "seed": self.job["seed"], "script": self.job["script"], "argv": self.job["argv"],
                      "command": " ".join(self.cmd), "commands": [a["cmd"] for a in self.attempts],
                      "rc": rc, "diverged": rc == DIVERGED, "resumed": any(a["resumed"] for a in self.attempts),
                      "start": self.attempts[0]["start"], "end": self.record["end"],
                      "wall_s": run_wall_s(self.attempts),
                      "wall_s_last_attempt": round(wall, 1), "commit": self.record["commit"],
                      "script_blob": self.record["script_blob"], "machine": self.record["machine"],
                      "python": self.record["python"], "torch": self.record["torch"], "attempts": self.attempts}
            (self.folder / "failed.json").unlink(missing_ok=True)
            if rc == DIVERGED:
                result["diverged_line"] = next((x for x in reversed(lines) if "diverged" in x), "")
            write_json(self.folder / "result.json", result)
            for ckpt in self.folder.glob("runs/*/checkpoint.pt*"):  # big, and a finished run is never resumed
                ckpt.unlink()
            self.release()
            return "done"
        write_json(self.folder / "failed.json", {"command": " ".join(self.cmd), "rc": rc, "stderr_tail": lines,
                                                 "end": self.record["end"], "wall_s": round(wall, 1)})
        self.release()
        return "failed"

    def terminate(self, grace_s=120):
        """SIGTERM the script (it writes its checkpoint and closes its logs), wait, SIGKILL if it hangs. A script
        that already exited on its own is not stopped: its exit code says how it ended (finished, failed)."""
        if self.proc is None:
            return None
        rc = self.proc.poll()
        if rc is not None:
            return rc
        self.stopping = True
        try:
            os.kill(self.proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        deadline = time.time() + grace_s
        while time.time() < deadline:
            try:
                pid, status = os.waitpid(self.proc.pid, os.WNOHANG)
            except ChildProcessError:  # already reaped
                return self.proc.returncode
            if pid:
                self.proc.returncode = os.waitstatus_to_exitcode(status)
                return self.proc.returncode
            time.sleep(0.2)
        self.proc.kill()
        return self.proc.wait()

    def release(self):
        try:
            fcntl.flock(self.lock, fcntl.LOCK_UN)
            self.lock.close()
        except (OSError, ValueError):
            pass


def made_attempts(attempts):
    """The attempts whose steps the run holds: its last from-scratch attempt and the resumes after it (the attempts
    before that were deleted with their folder; they stay listed in result.json's attempts)."""
    start = max((i for i, a in enumerate(attempts) if not a.get("resumed")), default=0)
    return attempts[start:]


def run_wall_s(attempts):
    """Wall time of the run as it stands (its made_attempts)."""
    return round(sum(a.get("wall_s", 0.0) for a in made_attempts(attempts)), 1)


def die_with_parent():
    """Popen's preexec_fn: the script gets SIGTERM if the runner dies (even by SIGKILL), so no orphan keeps running
    in a job folder that a restarted runner cleans up; SIGINT's default is restored (shells' background jobs
    ignore it); and the stop signals, which the runner blocks while it starts a script, are unblocked: a child
    inherits the signal mask, and a script that cannot see SIGTERM cannot write its checkpoint when stopped."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def report_line(job, outcome, attempt):
    where = f"{job['variant']} {job['env']} seed {job['seed']}"
    wall = attempt.record.get("wall_s", 0.0)
    if outcome == "done":
        note = ", DIVERGED (exit 3): recorded as finished" if attempt.record.get("rc") == DIVERGED else ""
        print(f"done   {where} ({wall:.0f} s{', resumed' if attempt.resumed else ''}{note})", flush=True)
    elif outcome == "failed":
        oom = " (SIGKILL: out of memory? dmesg or sacct say)" if attempt.record["rc"] == -signal.SIGKILL else ""
        print(f"FAILED {where}: rc {attempt.record['rc']}{oom}; last lines of its stderr:", flush=True)
        for line in tail(attempt.folder / "stderr.log"):
            print(f"    {line}", flush=True)
    elif attempt.stopping:
        print(f"stopped {where} (interrupted; the next invocation resumes it)", flush=True)
    else:
        print(f"stopped {where} by a signal from outside the runner (rc {attempt.record['rc']}); not failed: the "
              "next invocation resumes it", flush=True)


# ---------------------------------------------------------------------------------------------------------------
# Launchers
# ---------------------------------------------------------------------------------------------------------------


class Stop(Exception):
    pass


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR2)  # USR2: a local sweep inside an sbatch job
INTERRUPT_WAIT_S = 120  # submitit: how long a job whose script a signal stopped waits for its own requeue signal


def run_local(args, jobs, on_done):
    """--workers scripts at a time, in the jobs' order; jobs whose script is not ready (missing or uncommitted) are
    passed over and tried again each time a slot frees (waiting up to --wait-scripts-min when nothing else is left).
    Returns (finished, failed, skipped, stopped from outside) counts."""
    pending = [j for j in jobs if not job_done(j)]
    running, n_done, n_failed, n_stopped = [], 0, 0, 0

    def stop(signum, frame):
        raise Stop(signum)

    old = {s: signal.signal(s, stop) for s in STOP_SIGNALS}
    waited_since, warned = None, set()
    try:
        while pending or running:
            started = False
            while len(running) < args.workers:
                nxt = None
                for job in pending:
                    state = "ok" if args.allow_dirty and (ROOT / job["script"]).exists() else script_state(
                        job["script"])
                    if state == "ok":
                        nxt = job
                        break
                    if job["script"] not in warned:
                        warned.add(job["script"])
                        print(f"waiting: {job['script']} is {state}; its runs come when it is committed", flush=True)
                if nxt is None:
                    break
                pending.remove(nxt)
                attempt = Attempt(nxt)
                # a stop signal waits until the script is started and listed as running, so it is never orphaned
                signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
                try:
                    ok = attempt.start()
                    if ok:
                        running.append(attempt)
                finally:
                    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
                if ok:
                    how = "resumes" if attempt.resumed else "starts"
                    print(f"{how} {nxt['variant']} {nxt['env']} seed {nxt['seed']}: {' '.join(attempt.cmd)}",
                          flush=True)
                    started = True
            if not running:
                if not pending:
                    break
                waited_since = waited_since or time.time()
                if time.time() - waited_since > 60 * args.wait_scripts_min:
                    break
                time.sleep(min(30.0, 60 * args.wait_scripts_min))
                continue
            waited_since = None
            if not started:
                time.sleep(0.5)
            for attempt in list(running):
                signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)  # a stop comes before or after the record
                try:
                    rc = attempt.proc.poll()
                    if rc is None:
                        continue
                    running.remove(attempt)
                    outcome = attempt.finish(rc)
                finally:
                    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
                report_line(attempt.job, outcome, attempt)
                n_done += outcome == "done"
                n_failed += outcome == "failed"
                n_stopped += outcome == "interrupted"  # a signal from outside the runner stopped the script
                if outcome == "done":
                    on_done(attempt.job)
    except Stop as e:
        for s in STOP_SIGNALS:  # a second Ctrl-C must not cut the clean stop short (the scripts do not see it)
            signal.signal(s, signal.SIG_IGN)
        print(f"sweep.py: stopping: SIGTERM to {len(running)} running script(s), which keep their logs", flush=True)
        for attempt in running:
            rc = attempt.terminate()
            report_line(attempt.job, attempt.finish(rc if rc is not None else -15), attempt)
        raise SystemExit(128 + e.args[0]) from None
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return n_done, n_failed, len(pending), n_stopped


def failure_line(job, rc):
    return f"{job['variant']} {job['env']} seed {job['seed']}: rc {rc}; see {job['folder']}/failed.json"


class SweepJob:
    """The callable each submitit job runs: one grid job. Checkpointable (defined in submitit_job_class below), so
    that on SIGUSR2 (the time-limit warning) submitit calls checkpoint(), which waits for the script to write its
    checkpoint and exit (it got the same signal; else it is told with SIGTERM) and returns a DelayedSubmission of
    this same job: the requeued job resumes it. A job whose script failed (before the signal too) is not requeued."""

    def __init__(self):
        self.attempt = None
        self.failed = None  # why the script failed, once it has: a failed run is not requeued

    def __call__(self, job):
        os.environ.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        if job_done(job):
            return "done"
        attempt = Attempt(job)
        if not attempt.start():
            return "busy"  # another process holds the job (or it just finished)
        self.attempt = attempt
        rc = None
        while rc is None:
            time.sleep(1.0)
            rc = attempt.proc.poll()
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR2})  # submitit's checkpoint() comes after the record
        try:
            outcome = attempt.finish(rc)
            self.attempt = None
            if outcome == "failed":
                self.failed = failure_line(job, rc)
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGUSR2})
        report_line(job, outcome, attempt)
        if outcome == "failed":
            raise RuntimeError(self.failed)
        if outcome == "interrupted":  # SLURM signals every process of the job: give submitit's handler its turn
            time.sleep(INTERRUPT_WAIT_S)  # (it requeues the job and exits); else a resubmission resumes the run
            raise RuntimeError(f"{job['variant']} {job['env']} seed {job['seed']}: stopped by a signal (rc {rc}) "
                               "from outside the runner; not failed: its checkpoint stays, a resubmission resumes it")
        return outcome

    def checkpoint(self, job):
        import submitit

        attempt, self.attempt = self.attempt, None
        if attempt is not None and attempt.proc is not None:
            # the script got the same SIGUSR2 and is saving (the runner's SIGTERM is then ignored), or it is told now
            rc = attempt.terminate(grace_s=600) if attempt.proc.returncode is None else attempt.proc.returncode
            if attempt.finish(rc if rc is not None else -15) == "failed":  # it had failed just before the signal
                self.failed = failure_line(job, rc)
        if self.failed:  # not requeued: the job ends with the failure (the next invocation starts the run afresh)
            raise RuntimeError(self.failed)
        return submitit.helpers.DelayedSubmission(self, job)

    def __getstate__(self):  # the running script's handle stays with the process that started it
        return {"attempt": None, "failed": None}


def submitit_job_class():
    import submitit

    return type("CheckpointableSweepJob", (SweepJob, submitit.helpers.Checkpointable), {})


OWN_SBATCH = {"partition": "--slurm-partition", "time": "--timeout-min", "cpus-per-task": "--cpus-per-task",
              "mem": "--mem-gb", "array": "--array-parallelism", "signal": "submitit's USR2, which the scripts save on",
              "job-name": "sweep-<grid>-<hash>, which the resubmission check looks for"}


def job_name(args):
    """sweep-<grid>-<hash of the grid's flags and --raw-dir>: two grids or two studies never share a name."""
    key = f"{GRID_FLAGS.get(args.grid, args.grid)}|{Path(args.raw_dir).resolve()}"
    return f"sweep-{args.grid}-{hashlib.sha1(key.encode()).hexdigest()[:8]}"


def slurm_summary(args, n_jobs):
    """What --launcher slurm submits, in sbatch's words (the --dry-run header)."""
    extra = "".join(f" --{kv.split('=', 1)[0].replace('_', '-')}={kv.split('=', 1)[1]}" for kv in args.slurm_extra)
    setup = f"; before the script each job runs: {'; '.join(args.slurm_setup)}" if args.slurm_setup else ""
    return (f"# slurm: one job array of {n_jobs} jobs through submitit, sbatch --job-name={job_name(args)} "
            f"--partition={args.slurm_partition or '(the cluster default)'} --time={args.timeout_min} "
            f"--cpus-per-task={args.cpus_per_task} --mem={args.mem_gb:g}GB --array=...%{args.array_parallelism} "
            f"--signal=USR2@90{extra}{setup}. On USR2, 90 s before the time limit, each script writes its "
            f"checkpoint and the job is requeued (up to {args.max_requeues} times) and resumes; a preempted script "
            f"(SIGTERM) writes its checkpoint too, and the requeued or resubmitted job resumes it. "
            f"Each job runs {sys.executable} on {ROOT}: the compute nodes need the same paths; the runs "
            f"and their checkpoints go under {Path(args.raw_dir).resolve()} (a shared file system).")


def queued_jobs(args):
    """Job ids of this grid's array still queued or running on SLURM (squeue), [] when none."""
    if shutil.which("squeue") is None:
        print("sweep.py: warning: no squeue on PATH: cannot check for a queued array of this grid", file=sys.stderr)
        return []
    p = subprocess.run(["squeue", "-h", "-u", getpass.getuser(), "-n", job_name(args), "-o", "%i"],
                       capture_output=True, text=True)
    if p.returncode != 0:
        print(f"sweep.py: warning: squeue failed ({p.stderr.strip()}): cannot check for a queued array of this grid",
              file=sys.stderr)
    return p.stdout.split() if p.returncode == 0 else []


def make_executor(args, local):
    import submitit

    folder = Path(args.submitit_dir).resolve() / args.grid / "%j"
    if local:
        ex = submitit.AutoExecutor(folder=folder, cluster="local", local_max_num_timeout=args.max_requeues)
        ex.update_parameters(timeout_min=args.timeout_min, name=job_name(args))
    else:
        ex = submitit.AutoExecutor(folder=folder, cluster="slurm", slurm_max_num_timeout=args.max_requeues)
        params = dict(timeout_min=args.timeout_min, cpus_per_task=args.cpus_per_task, mem_gb=args.mem_gb,
                      slurm_array_parallelism=args.array_parallelism, name=job_name(args), nodes=1,
                      tasks_per_node=1)
        if args.slurm_partition:
            params["slurm_partition"] = args.slurm_partition
        if args.slurm_extra:
            params["slurm_additional_parameters"] = dict(kv.split("=", 1) for kv in args.slurm_extra)
        if args.slurm_setup:
            params["slurm_setup"] = list(args.slurm_setup)
        ex.update_parameters(**params)
    return ex


def check_scripts_committed(args, jobs):
    """submitit: a job runs the script as it is when it starts, maybe hours later: it must be committed (or
    --allow-dirty), checked for every grid before anything is submitted."""
    for j in jobs:
        state = script_state(j["script"])
        if state != "ok" and not (args.allow_dirty and state != "missing"):
            fail(f"{j['script']} is {state}; commit it first (or --allow-dirty)")


def run_submitit(args, jobs, on_done):
    """slurm: submit every unfinished job as one array and return (the runs go on on the cluster; rerun with
    --only-report to read them). submitit-local: submit --workers jobs at a time and wait for each wave."""
    pending = [j for j in jobs if not job_done(j)]  # their scripts were checked by main, for every grid
    # the job processes unpickle functions of benchmarks/common.py: put it on their path (sbatch and the local
    # executor pass the environment on)
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT / "benchmarks"), os.environ.get("PYTHONPATH"))
                                               if p)
    job_obj = submitit_job_class()()
    local = args.launcher == "submitit-local"
    ex = make_executor(args, local)
    if not local:
        submitted = ex.map_array(job_obj, pending) if pending else []
        array = submitted[0].job_id.split("_")[0] if submitted else "-"
        print(f"submitted {len(submitted)} jobs to SLURM as array {array}; submitit logs in "
              f"{Path(args.submitit_dir) / args.grid}; read the runs later with --only-report", flush=True)
        return 0, 0, 0, 0
    n_done = n_failed = n_stopped = 0
    for i in range(0, len(pending), args.workers):
        wave = pending[i:i + args.workers]
        for job, sj in zip(wave, ex.map_array(job_obj, wave)):
            try:
                outcome = sj.result()
            except Exception as e:  # noqa: BLE001 - a failed job: its failed.json has the details
                why = str(e).strip().splitlines()[-1]
                stopped = "not failed:" in why  # a signal from outside stopped it: the next invocation resumes it
                print(f"{'stopped' if stopped else 'FAILED'} {job['variant']} {job['env']} seed {job['seed']}: {why}",
                      flush=True)
                n_failed += not stopped
                n_stopped += stopped
                continue
            print(f"{outcome} {job['variant']} {job['env']} seed {job['seed']} (submitit job {sj.job_id})", flush=True)
            if outcome == "done":
                n_done += 1
                on_done(job)
    return n_done, n_failed, 0, n_stopped


# ---------------------------------------------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------------------------------------------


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


def load_run(job):
    """The finished job's result.json and its scalars (read_scalars: honours purge_step of resumed runs)."""
    folder = Path(job["folder"])
    result = json.loads((folder / "result.json").read_text())
    run_dirs = sorted(p for p in (folder / "runs").iterdir() if p.is_dir()) if (folder / "runs").exists() else []
    scalars = {}
    for d in run_dirs:  # one run folder per job (a from-scratch restart deletes the old one)
        scalars.update(read_scalars(d))
    return result, scalars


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
TABLE2_PAIRS = [("DouBel", "SAC (T10)"), ("DouBel", "SAC"), ("DouBel (NB)", "SAC"), ("SAC", "SAC (T10)")]
OTHER_CLAIMS = [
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
        sc = {}
        for d in sorted(p for p in (Path(j["folder"]) / "runs").iterdir() if p.is_dir()):
            sc.update(read_scalars(d))
        step = max((pts[-1][0] for pts in sc.values() if pts), default=0)
        ev = final_eval(sc)
        attempts = load_attempts(j["folder"])
        spent = sum(a.get("wall_s", 0.0) for a in attempts[max((i for i, a in enumerate(attempts)
                                                                if not a.get("resumed")), default=0):])
        last = attempts[-1] if attempts else {}
        if last and "rc" not in last:  # running now
            spent += time.time() - calendar.timegm(time.strptime(last["start"], "%Y-%m-%d %H:%M:%S UTC"))
        out.append(f"- {j['variant']} {j['env']} seed {j['seed']}: logged up to step {step:,} of "
                     f"{grid.total_timesteps:,} after {spent / 60:.0f} min"
                     + (f"; last evaluation {ev[1]:.0f} at step {ev[0]:,}" if ev else "")
                     + f" ({len(attempts)} attempt(s))")
    if started:
        out.append("")
    return out


def bellman_table(labels, runs_per_label, total):
    """Every variant's squared Bellman error: each run's median and largest value over its second half, and its
    largest value over the whole run with the step it was logged at."""
    out = ["`losses/bellman_error` (every `--log-every` steps, on the training batch: the mean over the two "
           "critics of each one's squared soft Bellman residual, r + gamma (Q(s',a') - alpha log pi(a'|s')) - Q(s,a), "
           "the critic bootstrapping on itself, no target network), every variant. The second half of a run is its "
           "logged steps from half of its "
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


def provenance_lines(runs):
    """Every finished run: its attempts, whether it resumed from a checkpoint, the script versions it ran under."""
    crossed = []
    out = ["<details><summary>Every finished run: attempts, script versions, wall time</summary>", "",
           "A stopped run resumes from its checkpoint, exactly (resumed), or starts afresh when it had none (the "
           "partial run is deleted). The script versions (git blobs) are those of the attempts the run's steps come "
           "from; a second one is marked ✱ (the run was resumed under a newer script), and `git diff` of the last "
           "commits in brackets shows what changed in the script between them.", "",
           "| variant | env | seed | final return | attempts (resumed) | script versions (last commit) | wall min |",
           "|---|---|---|---|---|---|---|"]
    for (env, lab), rs in runs.items():
        for job, result, scalars in sorted(rs, key=lambda r: r[0]["seed"]):
            attempts = result.get("attempts", [])
            made = made_attempts(attempts)  # the attempts whose steps the run holds (earlier ones were deleted)
            blobs = list(dict.fromkeys(a.get("script_blob", "?")[:7] for a in made))
            commits = list(dict.fromkeys(a.get("script_last_commit", "?") for a in made))
            if len(blobs) > 1:
                crossed.append(f"{lab} {env} seed {job['seed']}")
            fe = final_eval(scalars)
            wall = run_wall_s(attempts) if attempts else result.get("wall_s", 0.0)
            out.append(f"| {lab} | {env} | {job['seed']} | {num(fe[1]) if fe else '-'} | {len(attempts) or 1} "
                       f"({sum(bool(a.get('resumed')) for a in attempts)}) | "
                       + (", ".join(f"`{b}`" + (" ✱" if i else "") for i, b in enumerate(blobs)) or "-")
                       + f" ({', '.join(commits) or '-'}) | {wall / 60:.1f} |")
    out += ["", (f"Resumed under a newer script version: {', '.join(crossed)}." if crossed else
                 "No run was resumed under another script version."), "", "</details>", ""]
    return out


def summary_lines(env, labels, finals, verdicts, budget):
    """What the runs show, in two sentences made from the numbers below them (so it cannot go stale)."""
    groups = {"hold": [], "do not hold (the opposite is significant)": [], "are undecided": [],
              "cannot be tested yet (fewer than 2 runs on a side)": []}
    for claim, ci in verdicts:
        key = list(groups)[3 if ci is None else 0 if ci[1] > 0 else 1 if ci[2] < 0 else 2]
        groups[key].append(claim)
    seeds = ", ".join(f"{lab} {len(finals[lab])}" for lab in labels)
    out = [f"**In short** ({env}; finished runs per variant: {seeds})."]
    if verdicts:
        bellman = any("Bellman" in claim for claim, _ in verdicts)
        out[0] += (f" Of the paper's {len(verdicts)} orderings between these variants, on the final return"
                   + (" (Table 2's statistic) and the Bellman error" if bellman else "") + ": "
                   + "; ".join(f"{len(c)} {k}" + (f" ({', '.join(c)})" if c else "") for k, c in groups.items()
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
    for flag, value, default in (("--raw-dir", args.raw_dir, Args.raw_dir), ("--out-md", args.out_md, Args.out_md)):
        if Path(value).resolve() != (ROOT / default).resolve():
            rel = Path(value).resolve()
            flags.append(f"{flag} {rel.relative_to(ROOT) if rel.is_relative_to(ROOT) else rel}")
    return (" " + " ".join(flags)) if flags else ""


def write_report(args, command, rewritten):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.out_md)
    out.parent.mkdir(parents=True, exist_ok=True)
    # the study grids with a finished run (the only files the runner commits, so a clone rebuilds the same page)
    # (the grid asked for alone when none has one yet, e.g. --only-report of a study not started)
    grids = ([g for g in STUDY_GRIDS if any((Path(args.raw_dir) / g).glob("*/*/seed*/result.json"))] or [args.grid]
             if args.grid in STUDY_GRIDS else [args.grid])
    stem = out.stem
    dirs = dir_flags(args)
    lines = [
        "# Sample efficiency of SAC with a fast target, with and without DouBel (Table 2, Fig. 4, Fig. 6, App. A)",
        "",
        "Written by `benchmarks/sweep.py` from the TensorBoard logs of the runs under "
        f"`{args.raw_dir}` (regenerated after every finished run). Every run uses its script's defaults (the "
        "paper's Table 3 settings: 2x256 critics and actor, Adam 3e-4, batch 256, 10K random steps, one gradient "
        "step per environment step; DouBel lam 0.1 and a target copy every 10 gradient steps) and its variant's "
        "flags (the table under each grid's heading); only the budget differs from the paper.",
        "**The paper's numbers are at 500K environment steps and 20 seeds; ours at the budget stated per table, "
        "so they are not expected to match; the orderings are what is compared.**",
        "",
        (f"- runs made by `python benchmarks/sweep.py --grid <grid>{dirs}` (resumable; each run's exact command is "
         f"in its `result.json`); this page rewritten by `{command}`" if rewritten
         else f"- command: `{command}`"),
        f"- report written: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, on top of HEAD "
        f"`{provenance()['commit']}` (the runner commits the page after it writes it)",
        "- Table 3 prints the burn-in as `10e+4` and the replay size as `10e+6`; the scripts read them as 1e4 and "
        "1e6 (stable-baselines3's MuJoCo values, which Sec. 6.2 says it uses); a literal 1e5 burn-in would leave a "
        "100K-step run without a single gradient step.",
        "- A run whose values stop being finite ends with the scripts' exit code 3 (diverged); the runner records "
        "it as finished (`\"diverged\": true` in its `result.json`) and the tables mark it †; its final return "
        "is its last evaluation before it diverged (which flatters the diverged variant).",
        "",
    ]
    for g in grids:
        grid = GRIDS[g]
        jobs = list_jobs(g, grid, args.raw_dir)
        done = [j for j in jobs if job_done(j)]
        runs = {}
        for j in done:
            runs.setdefault((j["env"], j["variant"]), []).append((j, *load_run(j)))
        total = len(jobs)
        lines += [f"## Grid `{g}`: {', '.join(grid.envs)}, {grid.total_timesteps:,} environment steps, seeds "
                  f"{grid.seeds[0]}-{grid.seeds[-1]}", ""]
        if grid.note:
            lines += [grid.note + ".", ""]
        partial = len(done) < total
        lines += [(f"**PARTIAL: {len(done)} of {total} runs finished.** Every number below may change as the "
                   "remaining runs land; with fewer than 2 runs a variant has no CI."
                   if partial else f"All {total} runs finished."), ""]
        if not done:
            rerun = f"python benchmarks/sweep.py {GRID_FLAGS.get(g, '--grid ' + g)} --workers 2{dirs}"
            lines += [f"Nothing finished yet. Run: `{rerun}`", ""]
            lines += progress_lines(grid, jobs)
            continue
        commits = sorted({a.get("commit", "?") for rs in runs.values() for r in rs
                          for a in (made_attempts(r[1]["attempts"]) if r[1].get("attempts") else [r[1]])})
        machines = sorted({r[1]["machine"] for rs in runs.values() for r in rs})
        walls = [run_wall_s(r[1]["attempts"]) if "attempts" in r[1] else r[1]["wall_s"] for rs in runs.values()
                 for r in rs]
        dirty = dirty_scripts_line([r[1] for rs in runs.values() for r in rs]) if any(
            c.endswith("+dirty") for c in commits) else ""
        lines += [f"- runs made at commit(s): {', '.join(f'`{c}`' for c in commits)}{dirty}",
                  f"- machine(s): {'; '.join(machines)}; one torch thread per run",
                  f"- wall time per run: median {np.median(walls) / 60:.1f} min (min {min(walls) / 60:.1f}, max "
                  f"{max(walls) / 60:.1f}), shared machine; an attempt whose partial run was deleted (restarted "
                  "from scratch) is not counted",
                  f"- each run: `python <script> --env-id <env> --seed <K> --total-timesteps {grid.total_timesteps} "
                  "--threads 1 <variant flags>" + "".join(" " + f for f in grid.common_flags) + "` in its job "
                  "folder (exact commands in each `result.json`)", "",
                  "| variant | script and flags |", "|---|---|",
                  *(f"| {v} | `{VARIANTS[v][0]}{''.join(' ' + f for f in VARIANTS[v][1])}`"
                    + (f" ({VARIANT_NOTES[v]})" if v in VARIANT_NOTES else "") + " |" for v in grid.variants), ""]
        for env in grid.envs:
            labels = [lab for lab in dict.fromkeys(j["variant"] for j in jobs if j["env"] == env)]
            lines += [f"### {env}: final deterministic evaluation return", "",
                      "`eval/episodic_return` at the last evaluation of each run (the mean over the script's "
                      "evaluation episodes of the deterministic policy); mean ± 95% CI (Student t over seeds) and "
                      "interquartile mean [95% percentile-bootstrap CI] by rliable (below 5 runs the IQM of n values "
                      "is their mean or median and a bootstrap CI is close to the seeds' range, so none is shown). "
                      "With the SAC scripts' defaults an evaluation is 5 episodes every 10K steps, and learning "
                      "starts at 10K.",
                      "",
                      "| variant | runs (seeds) | last eval step | mean ± 95% CI | IQM [95% CI] | per seed | "
                      "paper Table 2, 500K steps, mean ± 95% CI, 20 runs |", "|---|---|---|---|---|---|---|"]
            summary_at = len(lines) - 4  # the summary goes under the heading, above the table
            finals, lates, late_counts, diverged_notes = {}, {}, [], []
            for lab in labels:
                rs = runs.get((env, lab), [])
                fe = [(r[0]["seed"], final_eval(r[2])) for r in rs]
                fe = [(s, f) for s, f in fe if f is not None]
                vals = [f[1] for _, f in fe]
                finals[lab] = vals
                late = [x for x in (late_return(r[2], grid.total_timesteps) for r in rs) if x is not None]
                lates[lab] = [m for m, _ in late]
                late_counts += [k for _, k in late]
                steps = sorted({f[0] for _, f in fe})
                m, h = mean_ci(vals)
                iq, lo, hi = iqm_ci(vals) if vals else (float("nan"),) * 3
                iq_s = ("-" if not vals else f"{num(iq)} (n<5: no CI)" if len(vals) < 5
                        else f"{num(iq)} [{num(lo)}, {num(hi)}]" if np.isfinite(lo) else num(iq))
                div = {r[0]["seed"]: r[1].get("diverged_line", "diverged") for r in rs if r[1].get("diverged")}
                diverged_notes += [f"{lab} seed {s}: {line.strip()}" for s, line in sorted(div.items())]
                per = ", ".join(f"{s}: {num(f[1])}{'†' if s in div else ''}" for s, f in sorted(fe, key=lambda t: t[0]))
                nan = any(not np.isfinite(v) for v in vals)
                lines.append(f"| {lab} | {len(vals)} ({','.join(str(s) for s, _ in sorted(fe))}) | "
                             f"{','.join(f'{s:,}' for s in steps) or '-'} | {fmt(m, h)}{' NaN!' if nan else ''} | "
                             f"{iq_s} | {per or '-'} | {table2_cell(env, lab)} |")
            lines.append("")
            if diverged_notes:
                lines += ["† the run diverged (the script stopped with exit code 3 on a non-finite value); its value is"
                          " its last evaluation before that, which flatters the diverged variant. "
                          + "; ".join(diverged_notes), ""]
            # orderings
            claims = claims_for(env, labels)
            if claims:
                lines += ["Orderings the paper claims, at this budget (95% Welch-t CI of the difference of means, "
                          "for the Bellman error of the runs' log10 medians, i.e. of the log of the ratio; holds = CI "
                          "above 0 (a ratio above 1), does not hold = CI below 0, else undecided). The verdict is on "
                          "the final return, Table 2's statistic; the one on the last fifth of the run is a second "
                          "look, not counted in the summary ("
                          + (f"less noisy: each run's mean over its evaluations from 80% of the budget on, "
                              f"{np.median(late_counts):.0f} per run (median), instead of its last one"
                             if late_counts and np.median(late_counts) > 1 else
                             "here one evaluation per run, so mostly the final return again") + "):", ""]
            verdicts = []
            has_runs = {lab: bool(runs.get((env, lab))) for lab in labels}
            for a, b, what, evidence in claims:
                if what == "return":
                    ci = diff_ci(finals[a], finals[b])
                    fa, fb = (fmt(*mean_ci(finals[v])) if finals[v] else no_value(has_runs[v], "evaluation")
                              for v in (a, b))
                    nums = (f"{a} {fa} vs {b} {fb}"
                            + (f", difference {num(ci[0])} [{num(ci[1])}, {num(ci[2])}]" if ci else ""))
                    late = diff_ci(lates[a], lates[b])
                    nums += (f". Over the last fifth of the run (each run's mean of its evaluations from step "
                             f"{0.8 * grid.total_timesteps:,.0f} on): {verdict(late).split(' (')[0]}, {a} "
                             f"{fmt_n(lates[a], no_value(has_runs[a], 'evaluation in the last fifth'))} vs {b} "
                             f"{fmt_n(lates[b], no_value(has_runs[b], 'evaluation in the last fifth'))}"
                             + (f", difference {num(late[0])} [{num(late[1])}, {num(late[2])}]" if late else ""))
                    lines.append(f"- {a} > {b} (final return): {verdict(ci)}. {nums}. Paper: {evidence}.")
                    verdicts.append((f"{a} > {b}", ci))
                else:
                    la = [x for x in (late_bellman(r[2]) for r in runs.get((env, a), [])) if x is not None]
                    lb = [x for x in (late_bellman(r[2]) for r in runs.get((env, b), [])) if x is not None]
                    ci = diff_ci(la, lb)
                    nums = (f"median squared Bellman error over the second half of each run, geometric mean over "
                            f"runs: {a} {10 ** np.mean(la):.3g} (n={len(la)}) vs {b} {10 ** np.mean(lb):.3g} "
                            f"(n={len(lb)})" if la and lb else "no Bellman error logged" if runs.get((env, a)) and
                            runs.get((env, b)) else "no finished run on a side yet")
                    if ci:
                        nums += (f"; ratio {10 ** ci[0]:.3g}x, 95% CI [{10 ** ci[1]:.3g}x, {10 ** ci[2]:.3g}x] "
                                 "(Welch t on log10)")
                    lines.append(f"- {a} Bellman error > {b}'s: {verdict(ci)}. {nums}. Paper: {evidence}."
                                 + (f" ({b}'s loss holds lam times this very residual, so part of the gap is by "
                                    "construction" + ("; the Bellman table below has plain SAC beside it" if "SAC"
                                                      in labels else "") + ".)" if b.startswith("DouBel") else ""))
                    verdicts.append((f"{a}'s Bellman error > {b}'s", ci))
            if claims:
                lines.append("")
            lines += bellman_table(labels, [runs.get((env, lab), []) for lab in labels], grid.total_timesteps)
            lines[summary_at:summary_at] = summary_lines(env, labels, finals, verdicts, grid.total_timesteps)
            # figures
            env_tag = slug(env)
            fig_curve = out.parent / f"{stem}_{g}_{env_tag}_returns.png"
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
            fig.savefig(fig_curve, dpi=90)
            plt.close(fig)
            lines += [f"![learning curves]({fig_curve.name})", "",
                      f"`{fig_curve.name}`: `eval/episodic_return` against environment steps, mean and 95% t band "
                      "over the seeds (steps every run logged), the axis limited to the runs' own values; right, "
                      "every run.", ""]
            be_labels = list(labels)  # Fig. 4 has SAC (T10) and DouBel; the others for scale
            if any(runs.get((env, lab)) for lab in be_labels):
                fig_be = out.parent / f"{stem}_{g}_{env_tag}_bellman.png"
                fig, ax = plt.subplots(figsize=(7, 4.2))
                for i, lab in enumerate(labels):
                    if lab not in be_labels:
                        continue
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
                fig.savefig(fig_be, dpi=90)
                plt.close(fig)
                shown = [lab for lab in be_labels if runs.get((env, lab))]
                missing = [lab for lab in be_labels if lab not in shown]
                lines += [f"![Bellman error]({fig_be.name})", "",
                          f"`{fig_be.name}`: `losses/bellman_error` of every run of {', '.join(shown)}, as logged "
                          "(every `--log-every` steps)" + (f"; no finished run yet: {', '.join(missing)}"
                                                           if missing else "") + ".", ""]
        lines += provenance_lines(runs)
        todo = [j for j in jobs if not job_done(j)]
        lines += progress_lines(grid, todo)
        if todo:
            rerun = f"python benchmarks/sweep.py {GRID_FLAGS.get(g, '--grid ' + g)} --workers 2{dirs}"
            lines += [f"Still to run ({len(todo)}): `{rerun}` "
                      "(resumes; `--dry-run` lists them).", ""]
    lines += ["## The other grids", "",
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
    tmp = Path(str(out) + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, out)
    print(f"report: {out}", flush=True)


def git(*argv, tries=30):
    """git in the repository, retried while another process holds index.lock (a shared checkout)."""
    for _ in range(tries):
        p = subprocess.run(["git", *argv], cwd=ROOT, capture_output=True, text=True)
        if p.returncode == 0 or "index.lock" not in p.stderr:
            return p
        time.sleep(2.0)
    return p


def commit_run(args, job):
    """Commit the finished run's small files and the report; nothing else of the checkout (`git commit -- paths`)."""
    folder = Path(job["folder"])
    # and any other finished run the page counts but git does not hold yet (a runner stopped between the two), so
    # that a clone rebuilds the committed page
    tracked = set(git("ls-files", "--", os.path.relpath(Path(args.raw_dir).resolve(), ROOT)).stdout.splitlines())
    others = [f.parent for f in sorted(Path(args.raw_dir).glob("*/*/*/seed*/result.json"))
              if f.parent.resolve() != folder.resolve() and os.path.relpath(f.resolve(), ROOT) not in tracked]
    files = [f for d in (folder, *others)
             for f in (d / "result.json", d / "attempts.json", *sorted(d.glob("runs/*/events.out.tfevents.*")))]
    out = Path(args.out_md)
    files += [out, *sorted(out.parent.glob(f"{out.stem}_*.png"))]
    paths = [os.path.relpath(f.resolve(), ROOT) for f in files if f.exists()]
    if any(p.startswith("..") for p in paths):
        print("sweep.py: --commit: the files are outside the repository; not committed", flush=True)
        return
    msg = (f"sweep {job['grid']}: {job['variant']} {job['env']} seed {job['seed']} finished; "
           f"{os.path.basename(str(out))} rewritten"
           + (f" (and {len(others)} finished run(s) not committed before)" if others else ""))
    p = git("add", "-f", "--", *paths)
    if p.returncode == 0:
        p = git("commit", "-q", "-m", msg, "--", *paths)
    print(f"committed: {msg}" if p.returncode == 0 else f"sweep.py: git commit failed: {p.stderr.strip()}",
          flush=True)


# ---------------------------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------------------------


def check_args(args):
    """The flags of one named grid (main has checked the names)."""
    if args.launcher not in ("local", "submitit-local", "slurm"):
        fail(f"unknown launcher '{args.launcher}' (local, submitit-local or slurm)")
    if args.workers < 1:
        fail(f"--workers must be >= 1, got {args.workers}")
    for name in ("timeout_min", "cpus_per_task", "array_parallelism"):
        if getattr(args, name) < 1:
            fail(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.max_requeues < 0:
        fail(f"--max-requeues must be >= 0, got {args.max_requeues}")
    for name in ("mem_gb", "wait_scripts_min"):
        v = getattr(args, name)
        if not math.isfinite(v) or v < 0 or (name == "mem_gb" and v == 0):
            fail(f"--{name.replace('_', '-')} must be a finite number > 0, got {v}")
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        fail(f"unknown variant(s) {unknown} (known: {', '.join(VARIANTS)})")
    if args.overrides or args.flags:
        check_script_flags(args)
    bad_env = [e for e in args.envs if e not in gym_registry()]
    if bad_env:
        fail(f"unknown environment(s) {bad_env} (not in Gymnasium's registry)")
    if args.total_timesteps < 0 or any(s < 0 for s in args.seeds):
        fail(f"--total-timesteps and --seeds must be >= 0, got {args.total_timesteps} and {list(args.seeds)}")
    if any(s >= 2**32 for s in args.seeds):  # the scripts' own limit (numpy's seeds), before a grid of failures
        fail(f"--seeds must be < 2^32, got {[s for s in args.seeds if s >= 2**32]}")
    bad = [s for s in args.seeds if s not in GRIDS[args.grid].seeds]
    if bad and not is_custom(args):
        seeds = GRIDS[args.grid].seeds
        fail(f"--seeds {bad} not in grid {args.grid} (seeds {seeds[0]}-{seeds[-1]}; any seeds with --variants, "
             "--envs or --total-timesteps)")
    if args.dry_run and args.only_report:
        fail("--dry-run and --only-report exclude each other")
    for kv in args.slurm_extra:
        key = kv.split("=", 1)[0]
        if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_-]*=\S.*", kv):
            fail(f"--slurm-extra takes KEY=VALUE options (e.g. account=myproj), got '{kv}'")
        if key.replace("_", "-") in OWN_SBATCH:
            fail(f"--slurm-extra {kv}: {key} has its own flag ({OWN_SBATCH[key.replace('_', '-')]})")
    if args.launcher == "slurm" and not args.dry_run and not args.only_report and shutil.which("srun") is None:
        fail("--launcher slurm needs a SLURM cluster (no `srun` on PATH); use --dry-run to list the jobs here")
    for d in (args.raw_dir, str(Path(args.out_md).parent), args.submitit_dir):
        p = Path(d).resolve()
        while not p.exists():
            p = p.parent
        if not p.is_dir() or not os.access(p, os.W_OK):
            fail(f"cannot write under {d} ({p} is {'not a folder' if not p.is_dir() else 'not writable'})")


def check_action_spaces(grid):
    """Every variant's script suits every environment of the grid (SAC scripts: continuous actions; DQN scripts:
    discrete), or one line and exit 2 before any run: otherwise each run of the pair would fail at its start."""
    import gymnasium as gym

    gym_registry()
    for env_id in grid.envs:
        try:
            with warnings.catch_warnings():  # gymnasium's "v4 is out of date" is no news here
                warnings.simplefilter("ignore")
                env = gym.make(env_id)
            space = env.action_space
            env.close()
        except Exception as e:  # noqa: BLE001
            fail(f"cannot make environment '{env_id}': {type(e).__name__}: {(str(e).splitlines() or [''])[0]}")
        discrete = isinstance(space, gym.spaces.Discrete)
        for v in grid.variants:
            script = VARIANTS[v][0]
            if script.startswith("dqn") != discrete:
                fail(f"{v} ({script}) needs a {'discrete' if script.startswith('dqn') else 'continuous (Box)'} "
                     f"action space; {env_id} has {space}")


@functools.cache
def gym_registry():
    import gymnasium as gym

    try:  # MinAtar's games are registered by their own package
        import minatar.gym

        minatar.gym.register_envs()
    except ImportError:
        pass
    return gym.registry


def main():
    cli = parse_flags(Args)
    if not cli.grid:
        fail("--grid needs at least one grid name (known: " + ", ".join(GRIDS) + ")")
    cli = replace(cli, grid=tuple(dict.fromkeys(cli.grid)))  # a name given twice runs once
    for one in cli.grid:
        if one not in GRIDS:
            fail(f"unknown grid '{one}' (known: {', '.join(GRIDS)})")
    if len(cli.grid) > 1:  # one report page covers several grids only for the study's grids
        if is_custom_flags(cli) or cli.seeds or cli.only_report:
            fail("several grids take no --variants, --envs, --overrides, --flags, --total-timesteps, --seeds or "
                 "--only-report: name one grid for those")
        others = [g for g in cli.grid if g not in STUDY_GRIDS]
        if others:
            fail(f"several grids run as one queue only for the study's grids ({', '.join(STUDY_GRIDS)}), whose "
                 f"one page covers them all; run {', '.join(others)} on its own")
    per_grid = []  # (Args of one named grid, Grid, its jobs), in the order given
    for one in cli.grid:
        args = replace(cli, grid=one)
        check_args(args)
        name, grid, GRID_FLAGS[name] = selected_grid(args)
        GRIDS[name] = grid
        flags = list(grid.common_flags)
        every = int(flags[flags.index("--eval-every") + 1]) if "--eval-every" in flags else SCRIPTS_EVAL_EVERY
        if not args.only_report and grid.total_timesteps < every:  # a smoke test of the runner may want that
            print(f"sweep.py: warning: --total-timesteps {grid.total_timesteps:,} is below the scripts' evaluation "
                  f"interval ({every:,} steps): no run will have an evaluation for the report", file=sys.stderr)
        if not args.only_report:
            check_action_spaces(grid)
        args.grid = name  # a grid with another budget has its own folders, and the report covers it alone
        jobs = list_jobs(args.grid, grid, args.raw_dir, args.seeds)
        for j in jobs:
            other = stale_job(j)
            if other:
                fail(f"{j['folder']} holds a run of another command ({other}); pass another --raw-dir")
        per_grid.append((args, grid, jobs))
    command = os.environ.get(REPORT_COMMAND) or "python benchmarks/sweep.py " + shlex.join(sys.argv[1:])
    if cli.dry_run:
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `--dry-run | head` ends quietly
        for args, _, jobs in per_grid:
            n_done = sum(job_done(j) for j in jobs)
            print(f"# grid {args.grid}: {len(jobs)} jobs ({n_done} done), launcher {args.launcher}")
            if args.launcher == "slurm":
                print(slurm_summary(args, len(jobs) - n_done))
            for j in jobs:
                print(f"{'done' if job_done(j) else 'todo'}  cd {j['folder']} && OMP_NUM_THREADS=1 python "
                      f"{ROOT / j['script']} {' '.join(j['argv'])}")
        return 0
    args, _, jobs = per_grid[0]
    if args.only_report:
        write_report(args, command, rewritten=not os.environ.get(REPORT_COMMAND))
        return 0

    def on_done(job):
        """After each finished run: the report (a bug in it must not stop the study), then the commit. The report is
        written by the sweep.py on disk now, in a child, not by the one this runner loaded hours ago: an edit of the
        report during a long sweep must not have the runner commit a page in the old format."""
        if not args.no_report:
            flags = [*shlex.split(GRID_FLAGS[job["grid"]]), "--only-report", "--raw-dir", args.raw_dir, "--out-md",
                     args.out_md, "--submitit-dir", args.submitit_dir]
            try:
                p = subprocess.run([sys.executable, __file__, *flags], capture_output=True, text=True, errors="replace",
                                   env=dict(os.environ, **{REPORT_COMMAND: command}), timeout=1800)
                if p.returncode != 0:
                    last = (p.stderr.strip().splitlines() or [f"exit code {p.returncode}"])[-1]
                    print(f"sweep.py: the report failed ({last}); the runs go on", flush=True)
                else:
                    print((p.stdout.strip().splitlines() or ["report written"])[-1], flush=True)
            except Stop:
                raise
            except Exception as e:  # noqa: BLE001  (whatever sweep.py is on disk, the study goes on)
                print(f"sweep.py: the report failed ({type(e).__name__}: {e}); the runs go on", flush=True)
        if args.commit:
            try:
                commit_run(args, job)
            except Stop:
                raise
            except Exception as e:  # noqa: BLE001
                print(f"sweep.py: the commit failed ({type(e).__name__}: {e}); the runs go on", flush=True)

    t0 = time.time()
    jobs = [j for _, _, grid_jobs in per_grid for j in grid_jobs]
    if args.launcher == "local":  # one pool for all the grids: a core freed at the end of one starts the next
        n_done, n_failed, n_skipped, n_stopped = run_local(args, jobs, on_done)
    else:  # one job array (submitit folder) per grid
        check_scripts_committed(args, [j for j in jobs if not job_done(j)])
        for grid_args, _, _ in per_grid:  # a second array would run the same jobs beside the first
            ids = queued_jobs(grid_args) if args.launcher == "slurm" else []
            if ids:
                fail(f"grid {grid_args.grid} has {len(ids)} job(s) queued or running on SLURM ({ids[0]}...); "
                     "submit again when they have ended, or scancel them first")
        n_done = n_failed = n_skipped = n_stopped = 0
        for grid_args, _, grid_jobs in per_grid:
            counts = run_submitit(grid_args, grid_jobs, on_done)
            n_done, n_failed, n_skipped, n_stopped = (x + y for x, y in zip((n_done, n_failed, n_skipped, n_stopped),
                                                                            counts))
    left = sum(not job_done(j) for j in jobs)
    print(f"sweep {' '.join(a.grid for a, _, _ in per_grid)}: {n_done} runs finished now, {n_failed} failed, {left} "
          f"of {len(jobs)} not finished ({(time.time() - t0) / 60:.1f} min)", flush=True)
    if n_skipped:
        print(f"sweep.py: {n_skipped} runs not started: their script is missing or uncommitted", file=sys.stderr)
    if n_failed:
        print(f"sweep.py: error: {n_failed} run(s) failed (see their failed.json)", file=sys.stderr)
        return 1
    if n_stopped:
        print(f"sweep.py: {n_stopped} run(s) stopped by a signal from outside the runner; the same command resumes "
              "them", file=sys.stderr)
    return 1 if ((n_skipped or n_stopped) and args.launcher != "slurm") else 0


if __name__ == "__main__":
    sys.exit(main())
