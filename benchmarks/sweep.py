"""Sweep runner: a grid of variants x environments x seeds x flag overrides, run here or on a SLURM cluster.

Each run is one subprocess `python <script> --env-id E --seed K --total-timesteps N --threads 1 [flags]` with
OMP_NUM_THREADS=1, started in its own job folder `<raw-dir>/<grid>/<variant>/<env>/seed<K>/`, so the script's
`runs/<run_name>/` lands inside it. Run by run resumable:
- a finished run (its job folder holds `result.json`, written only when the script exited 0) is never redone;
- an unfinished one, whatever ended its last attempt (interrupted or failed), restarts from its checkpoint when the
  script supports it (its `--help` mentions `--resume` and the folder holds `runs/*/checkpoint.pt`: `python
  <script> --resume runs/<run> <same flags>`), else from scratch (the half run's folder is deleted first); a
  checkpoint is deleted only when the script refused it on the last attempt (a resume that exited 2 with a line about
  the checkpoint: truncated, not its own), and the attempt that starts afresh says why (`scratch_reason`);
- a script stopped by a signal, by the runner or from outside it (a scheduler's SIGTERM or SIGUSR2, a `kill`: exit
  code 128 + the signal, or killed by one of those), is interrupted, never failed: its checkpoint stays and the next
  invocation resumes it (a SIGKILL from outside the runner, e.g. the out-of-memory killer, is a failure);
- a failed one (any other exit code but 0 and 3, diverged: a full disk's 4, the out-of-memory killer's SIGKILL)
  leaves `failed.json` (command, exit code, last 20 lines of stderr) and is tried again by the next invocation,
  resumed from its last checkpoint when it has one; the runner exits 1 at the end when any run failed or was
  stopped from outside, or when the report could not be written (its last line says why).
`result.json` holds the exact command(s) of every attempt, the commit and the script's git blob, the machine, the
wall time, the exit code, the start and end dates and whether the run was resumed. Commands and folders are written
from the repository root (`python sac.py --env-id ...`, `"cwd": "benchmarks/results/sweep_raw/..."`) and the
interpreter by its version, so that no record names a folder of the machine it ran on; `python sac.py ...` run from
the repository root repeats a run (its `runs/` folder then lands there).

Launchers: `local` (default) runs --workers subprocesses at a time on this machine; `slurm` submits the grid as a
job array through submitit: 90 s before a job's time limit SLURM sends SIGUSR2 to the job and its script, which
writes its checkpoint and exits, and submitit requeues the job, which resumes it; a preemption sends SIGTERM, on
which the script writes its checkpoint too, and the cluster's requeue (PreemptMode=REQUEUE) or a resubmission of
the grid resumes it. `submitit-local` is the same submitit code path on this machine (submitit's LocalExecutor),
which is how CI tests the cluster path.

After each finished run (and with --only-report, and at the end of any invocation that finds the page missing or
older than a finished run) the report is rewritten from the runs' TensorBoard logs:
benchmarks/results/sample_efficiency.md and its PNGs (final deterministic evaluation return per variant, mean and
95% t CI, IQM with rliable's bootstrap CI, the paper's Table 2 beside it, learning curves, squared Bellman error,
the paper's orderings marked holds / does not hold / undecided).

The defaults write under runs_benchmark/ (git-ignored). The committed study lives in benchmarks/results/ and is
extended with STUDY_FLAGS (`--raw-dir benchmarks/results/sweep_raw --out-md benchmarks/results/sample_efficiency.md`):

    python benchmarks/sweep.py --grid walker-must hopper-should lam-sweep --workers 2 \
        --raw-dir benchmarks/results/sweep_raw --out-md benchmarks/results/sample_efficiency.md --commit
                                                    # the whole study on this machine, one queue, resumable
    python benchmarks/sweep.py --grid walker-500k-entropy walker-500k-nb walker-500k-t10 --workers 2 \
        --raw-dir benchmarks/results/sweep_raw --out-md benchmarks/results/ --commit
                                                    # the 500K grids, one queue, each grid its own page there
    python benchmarks/sweep.py --grid paper --dry-run                        # the full Table 2 grid: 700 jobs
    python benchmarks/sweep.py --grid paper --launcher slurm --slurm-partition cpu --timeout-min 1440 \
        --slurm-extra account=myproj --slurm-setup 'module load gcc' --dry-run     # what sbatch gets
    python benchmarks/sweep.py --variants SAC DouBel --envs Hopper-v4 --seeds 1 2 3 --total-timesteps 50000 \
        --workers 2                                                          # your own grid, in runs_benchmark/
    python benchmarks/sweep.py --variants DouBel --envs Hopper-v4 --overrides lam=0.05 lam=0.2 \
        --flags checkpoint-every=10000                                       # script flags: one job per override
    python benchmarks/sweep.py --grid walker-must --only-report --raw-dir benchmarks/results/sweep_raw \
        --out-md benchmarks/results/sample_efficiency.md                    # rewrite the report from disk

A job folder that holds a run of another command (the grid changed, or two studies share --raw-dir), or a record
that cannot be read as the runner wrote it (a `result.json` or `attempts.json` truncated or hand-edited into another
shape, a folder or a link where the runner writes a file), stops the runner before it starts anything.

This file is the command line (Args, its checks, main); the grids and variants are in benchmarks/sweep_grids.py, the
runner (job states, attempts, the launchers, the commit) in benchmarks/sweep_runner.py, the report in
benchmarks/sweep_report.py.
"""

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

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import sweep_runner as runner  # noqa: E402
from common import fail, gym_registry, parse_flags  # noqa: E402
from sweep_grids import (  # noqa: E402
    GRID_FLAGS,
    GRIDS,
    OUT_MD,
    RAW_DIR,
    SCRIPTS_EVAL_EVERY,
    STUDY_GRIDS,
    VARIANTS,
    is_custom,
    is_custom_flags,
    list_jobs,
    script_flags,
    selected_grid,
)
from sweep_report import write_report  # noqa: E402
from sweep_runner import (  # noqa: E402
    OWN_SBATCH,
    Stop,
    check_records,
    check_scripts_committed,
    commit_run,
    job_done,
    queued_jobs,
    run_submitit,
    script_help,
    slurm_summary,
    stale_job,
)


@dataclass
class Args:
    """Runs a grid of training runs, resumably, here or on SLURM. The folders and the committed study: the top of
    benchmarks/sweep.py; the grids: benchmarks/sweep_grids.py; the report it writes:
    benchmarks/results/sample_efficiency.md."""

    grid: tuple[str, ...] = ("walker-must",)
    """named grid of benchmarks/sweep_grids.py, e.g. walker-must, paper (several grids: one queue, in order)"""
    variants: tuple[str, ...] = ()
    """run these variants (labels of VARIANTS in benchmarks/sweep_grids.py) instead of the grid's"""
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
    raw_dir: str = RAW_DIR
    """where the job folders go: <raw-dir>/<grid>/<variant>/<env>/seed<K>/ (the committed study: STUDY_FLAGS)"""
    out_md: str = OUT_MD
    """the report (its PNGs go beside it, named after it); for several grids of their own pages, the folder of
    their pages (FOLDER/: each grid's page FOLDER/<grid>.md, '-' as '_')"""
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


WARNINGS = []  # printed once every check has passed: a warning never comes before an error line
REPORT_COMMAND = "SWEEP_REPORT_COMMAND"  # the runner's command, for the header of a report its child writes
RUNNER_SET = ("--env-id", "--seed", "--total-timesteps", "--threads", "--resume")  # the runner sets these itself


def check_script_flags(args):
    """--overrides and --flags: NAME=VALUE items, not a flag the runner sets, and every name a flag of every script
    of the grid (its --help); the values are checked by the scripts, which stop with one line and exit 2."""
    for text in (*args.overrides, *([args.flags] if args.flags else [])):  # --flags' default is '': no flags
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
    registry = gym_registry(args.envs)
    bad_env = [e for e in args.envs if e not in registry]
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
    if not args.out_md.endswith(".md") or Path(args.out_md).is_dir():
        fail(f"--out-md is the report's markdown file (its PNGs go beside it), got '{args.out_md}'")
    if not (args.no_report or args.dry_run) and missing_report_libs():
        fail(f"the report needs {', '.join(missing_report_libs())}: pip install -r requirements-dev.txt "
             "(or pass --no-report)")
    for d in (args.raw_dir, str(Path(args.out_md).parent), args.submitit_dir):
        p = Path(d).resolve()
        while not p.exists():
            p = p.parent
        if not p.is_dir() or not os.access(p, os.W_OK):
            fail(f"cannot write under {d} ({p} is {'not a folder' if not p.is_dir() else 'not writable'})")


def missing_report_libs():
    """The report's statistics and plotting libraries (requirements-dev.txt, not requirements.txt) not installed."""
    import importlib.util

    return [m for m in ("matplotlib", "scipy", "rliable") if importlib.util.find_spec(m) is None]


def check_commands(per_grid):
    """Each distinct command of the grids (seeds aside) through its script's own parser and checks, in this process
    (the script imported, not run): a flag that every run would refuse (`--flags checkpoint-every=-1`) is one line
    and exit 2 here, before any run, instead of a grid of failed runs."""
    import contextlib
    import importlib.util
    import io

    seen, modules = set(), {}
    for _, _, jobs in per_grid:
        for j in jobs:
            argv = list(j["argv"])
            key = (j["script"], tuple(argv[:3] + argv[4:]))  # argv[3] is the seed
            if key in seen:
                continue
            seen.add(key)
            if j["script"] not in modules:
                name = f"_checked_{len(modules)}"  # in sys.modules: tyro resolves the flags' types through it
                spec = importlib.util.spec_from_file_location(name, ROOT / j["script"])
                modules[j["script"]] = sys.modules[name] = module = importlib.util.module_from_spec(spec)
                spec.loader.exec_module(module)
            module, saved, err, refused = modules[j["script"]], sys.argv, io.StringIO(), False
            if not all(hasattr(module, name) for name in ("Args", "check_args")) or "runkit" not in sys.modules:
                continue  # not one of our scripts (a test's stand-in): its runs check their own flags
            runkit, prog = sys.modules["runkit"], sys.modules["runkit"].PROG
            try:
                sys.argv = [j["script"], *argv]
                with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), \
                        warnings.catch_warnings():  # the scripts' notes ("v4 is out of date") are no news here
                    warnings.simplefilter("ignore")
                    module.check_args(runkit.parse_flags(module.Args, default=module.Args())).close()
            except SystemExit:
                refused = True
            finally:
                sys.argv, runkit.PROG = saved, prog  # this process's messages name sweep.py again
            if refused:
                line = (err.getvalue().strip().splitlines() or ["refused"])[-1].split("error: ", 1)[-1]
                fail(f"{j['script']} refuses the command of {j['variant']} {j['env']} seed {j['seed']}: {line}")


def check_action_spaces(grid):
    """Every variant's script suits every environment of the grid (SAC scripts: continuous actions; DQN scripts:
    discrete), or one line and exit 2 before any run: otherwise each run of the pair would fail at its start."""
    import gymnasium as gym

    gym_registry(grid.envs)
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


def check_grid_names(cli):
    """The --grid names: known, each once, and several only for the study's grids. Returns cli with them."""
    if not cli.grid:
        fail("--grid needs at least one grid name (known: " + ", ".join(GRIDS) + ")")
    cli = replace(cli, grid=tuple(dict.fromkeys(cli.grid)))  # a name given twice runs once
    for one in cli.grid:
        if one not in GRIDS:
            fail(f"unknown grid '{one}' (known: {', '.join(GRIDS)})")
    if len(cli.grid) > 1:  # one queue: the study's grids share one page; any other grid has its own
        if is_custom_flags(cli) or cli.seeds or cli.only_report:
            fail("several grids take no --variants, --envs, --overrides, --flags, --total-timesteps, --seeds or "
                 "--only-report: name one grid for those")
        study = [g for g in cli.grid if g in STUDY_GRIDS]
        if study and len(study) < len(cli.grid):
            fail(f"the study's grids ({', '.join(STUDY_GRIDS)}) share one page; run "
                 f"{', '.join(g for g in cli.grid if g not in STUDY_GRIDS)} apart from {', '.join(study)}")
        if not study and not (cli.out_md == OUT_MD or cli.out_md.endswith("/") or Path(cli.out_md).is_dir()):
            fail(f"several grids of their own pages take --out-md FOLDER/ (each grid's page FOLDER/<grid>.md), got "
                 f"'{cli.out_md}'")
    return cli


def page_of(cli, one):
    """The report page of grid `one`: --out-md, or, for several grids of their own pages, <grid>.md in --out-md's
    folder ('-' as '_': walker-500k-nb's is walker_500k_nb.md; the default --out-md's folder, runs_benchmark/)."""
    if len(cli.grid) == 1 or one in STUDY_GRIDS:
        return cli.out_md
    folder = Path(cli.out_md).parent if cli.out_md == OUT_MD else Path(cli.out_md)
    return str(folder / f"{one.replace('-', '_')}.md")


def grid_jobs(cli, one):
    """(Args of the named grid `one`, its Grid, its jobs), checked; the grid (maybe one of the flags' own) is
    registered in GRIDS and GRID_FLAGS under its folder name."""
    args = replace(cli, grid=one, out_md=page_of(cli, one))
    check_args(args)
    name, grid, GRID_FLAGS[name] = selected_grid(args)
    GRIDS[name] = grid
    flags = list(grid.common_flags)
    every = int(flags[flags.index("--eval-every") + 1]) if "--eval-every" in flags else SCRIPTS_EVAL_EVERY
    if not args.only_report and grid.total_timesteps < every:  # a smoke test of the runner may want that
        WARNINGS.append(f"sweep.py: warning: --total-timesteps {grid.total_timesteps:,} is below the scripts' "
                        f"evaluation interval ({every:,} steps): no run will have an evaluation for the report")
    if not args.only_report:
        check_action_spaces(grid)
    args.grid = name  # a grid with another budget has its own folders, and the report covers it alone
    jobs = list_jobs(args.grid, grid, args.raw_dir, args.seeds)
    for j in jobs:
        other = stale_job(j)
        if other:
            fail(f"{j['folder']} holds a run of another command ({other}); pass another --raw-dir")
    check_records(jobs)  # a corrupt or odd record, a folder that cannot be written: one line, before anything
    return args, grid, jobs


def dry_run(per_grid):
    """--dry-run: every job's command, and whether it is done (and for slurm what sbatch is given)."""
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `--dry-run | head` ends quietly
    for args, _, jobs in per_grid:
        n_done = sum(job_done(j) for j in jobs)
        print(f"# grid {args.grid}: {len(jobs)} jobs ({n_done} done), launcher {args.launcher}")
        if args.launcher == "slurm":
            print(slurm_summary(args, len(jobs) - n_done))
        for j in jobs:
            print(f"{'done' if job_done(j) else 'todo'}  cd {j['folder']} && OMP_NUM_THREADS=1 python "
                  f"{ROOT / j['script']} {' '.join(j['argv'])}")


def rewrite_report(args, grid, command):
    """The report of `grid` after a finished run (a bug in it must not stop the study). It is written by the sweep.py
    on disk now, in a child, not by the one this runner loaded hours ago: an edit of the report during a long sweep
    must not have the runner commit a page in the old format."""
    flags = [*shlex.split(GRID_FLAGS[grid]), "--only-report", "--raw-dir", args.raw_dir, "--out-md",
             args.out_md, "--submitit-dir", args.submitit_dir]
    try:
        p = subprocess.run([sys.executable, __file__, *flags], capture_output=True, text=True, errors="replace",
                           env=dict(os.environ, **{REPORT_COMMAND: command}), timeout=1800)
        if p.returncode != 0:
            last = (p.stderr.strip().splitlines() or [f"exit code {p.returncode}"])[-1]
            print(f"sweep.py: the report failed ({last}); the runs go on", flush=True)
            return last
        print((p.stdout.strip().splitlines() or ["report written"])[-1], flush=True)
        return None
    except Stop:
        raise
    except Exception as e:  # noqa: BLE001  (whatever sweep.py is on disk, the study goes on)
        print(f"sweep.py: the report failed ({type(e).__name__}: {e}); the runs go on", flush=True)
        return f"{type(e).__name__}: {e}"


def report_is_current(args, per_grid):
    """The page exists and is newer than every finished run it covers (a report that failed, or a runner stopped
    between a run and its report, leaves it stale: the next invocation writes it, even with no run left)."""
    out = Path(args.out_md)
    results = [Path(j["folder"]) / "result.json" for _, _, jobs in per_grid for j in jobs]
    newest = max((f.stat().st_mtime for f in results if f.exists()), default=None)
    return newest is None or (out.exists() and out.stat().st_mtime >= newest)


REPORT_FAILURES = {}  # the last report written of each page: None, or why it failed


def done_hook(per_grid, command):
    """What the launchers call after each finished run: the report of the run's grid, then the commit."""
    by_grid = {args.grid: args for args, _, _ in per_grid}

    def on_done(job):
        args = by_grid[job["grid"]]
        if not args.no_report:
            REPORT_FAILURES[args.out_md] = rewrite_report(args, job["grid"], command)
        if args.commit:
            try:
                commit_run(args, job)
            except Stop:
                raise
            except Exception as e:  # noqa: BLE001
                print(f"sweep.py: the commit failed ({type(e).__name__}: {e}); the runs go on", flush=True)

    return on_done


def launch(args, per_grid, on_done):
    """Run every grid's jobs with the launcher; returns (finished, failed, skipped, stopped from outside) counts."""
    jobs = [j for _, _, grid_jobs in per_grid for j in grid_jobs]
    if args.launcher == "local":  # one pool for all the grids: a core freed at the end of one starts the next
        return runner.run_local(args, jobs, on_done)  # looked up on its module: a test replaces it there
    # one job array (submitit folder) per grid
    check_scripts_committed(args, [j for j in jobs if not job_done(j)])
    for grid_args, _, _ in per_grid:  # a second array would run the same jobs beside the first
        ids = queued_jobs(grid_args) if args.launcher == "slurm" else []
        if ids:
            fail(f"grid {grid_args.grid} has {len(ids)} job(s) queued or running on SLURM ({ids[0]}...); "
                 "submit again when they have ended, or scancel them first")
    counts = (0, 0, 0, 0)
    for grid_args, _, grid_jobs in per_grid:
        counts = tuple(x + y for x, y in zip(counts, run_submitit(grid_args, grid_jobs, on_done)))
    return counts


def main():
    cli = check_grid_names(parse_flags(Args))
    per_grid = [grid_jobs(cli, one) for one in cli.grid]  # (Args of one named grid, Grid, its jobs), in order
    command = os.environ.get(REPORT_COMMAND) or "python benchmarks/sweep.py " + shlex.join(sys.argv[1:])
    if not cli.only_report:
        check_commands(per_grid)
    if not (cli.only_report or cli.dry_run):  # the first write; a folder os.access calls writable may not be (/proc)
        try:
            Path(cli.raw_dir).mkdir(parents=True, exist_ok=True)
        except OSError as e:
            fail(f"cannot make --raw-dir {cli.raw_dir}: {e.strerror}; pass another --raw-dir")
    for warning in WARNINGS:
        print(warning, file=sys.stderr)
    if cli.dry_run:
        dry_run(per_grid)
        return 0
    args = per_grid[0][0]
    if args.only_report:
        if args.grid in STUDY_GRIDS:  # the page covers every study grid with a finished run: their records too
            check_records([j for g in STUDY_GRIDS if g != args.grid for j in list_jobs(g, GRIDS[g], args.raw_dir)],
                          writes=False)
        write_report(args, command, rewritten=not os.environ.get(REPORT_COMMAND))
        return 0
    t0 = time.time()
    jobs = [j for _, _, grid_jobs in per_grid for j in grid_jobs]
    n_done, n_failed, n_skipped, n_stopped = launch(args, per_grid, done_hook(per_grid, command))
    left = sum(not job_done(j) for j in jobs)
    print(f"sweep {' '.join(a.grid for a, _, _ in per_grid)}: {n_done} runs finished now, {n_failed} failed, {left} "
          f"of {len(jobs)} not finished ({(time.time() - t0) / 60:.1f} min)", flush=True)
    pages = {}  # one page covers the study's grids; any other grid has its own
    for page in per_grid:
        pages.setdefault(page[0].out_md, []).append(page)
    for covered in pages.values():
        last = covered[-1][0]
        if not last.no_report and not report_is_current(last, covered):  # missing or stale: written now
            REPORT_FAILURES[last.out_md] = rewrite_report(last, last.grid, command)
            if REPORT_FAILURES[last.out_md] is None and last.commit:
                runner.commit_report(last)
    failed = {page: why for page, why in REPORT_FAILURES.items() if why is not None}
    if failed:  # the page on disk is not what the runs give
        print(f"sweep.py: error: the report failed ({next(iter(failed.values()))}); {', '.join(failed)} not up to "
              "date: fix the cause and run the same command again (or with --only-report)", file=sys.stderr)
        return 1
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
