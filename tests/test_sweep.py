"""benchmarks/sweep.py: bad flags, the job lists, resume after a kill (no finished run redone), the submitit path
under submitit's LocalExecutor, and the report's numbers against an independent computation."""

import calendar
import contextlib
import io
import json
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import stats

ROOT = Path(__file__).resolve().parent.parent
SWEEP = ROOT / "benchmarks" / "sweep.py"
sys.path.insert(0, str(ROOT / "benchmarks"))
import sweep  # noqa: E402
import sweep_grids  # noqa: E402
import sweep_report  # noqa: E402
import sweep_runner  # noqa: E402


def run_sweep(*args, timeout=300):
    """`python benchmarks/sweep.py <args>` from the repository root; a dry run in this process (sweep_here)."""
    if "--dry-run" in map(str, args):
        return sweep_here(*args)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return subprocess.run([sys.executable, str(SWEEP), *map(str, args)], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


def sweep_here(*args):
    """sweep.py's main() in this process, as `python benchmarks/sweep.py <args>` from the repository root, for what
    starts no job (dry runs, refusals): the same exit code, stdout and stderr, without a torch import each."""
    argv, out, err = [str(SWEEP), *map(str, args)], io.StringIO(), io.StringIO()
    saved = sys.argv, os.getcwd(), sys.modules["runkit"].PROG if "runkit" in sys.modules else None
    sys.argv = argv
    os.chdir(ROOT)
    if saved[2] is not None:  # as a new process has it: runkit.PROG from argv[0], not from a script run before
        sys.modules["runkit"].PROG = "sweep.py"
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = sweep.main()
            except SystemExit as e:
                code = e.code
    finally:
        sys.argv = saved[0]
        os.chdir(saved[1])
        if saved[2] is not None:
            sys.modules["runkit"].PROG = saved[2]
    code = 0 if code is None else code if isinstance(code, int) else 1
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())


def run_sweep_help(script):
    return subprocess.run([sys.executable, str(ROOT / script), "--help"], capture_output=True, text=True).stdout


def tiny_args(tmp_path, *extra):
    """The tiny grid into tmp_path; --allow-dirty: a teammate's uncommitted edit of dqn.py must not stall the test."""
    return ["--grid", "tiny", "--raw-dir", tmp_path / "raw", "--out-md", tmp_path / "report.md",
            "--submitit-dir", tmp_path / "submitit", "--allow-dirty", *extra]


def results(tmp_path):
    """{job folder: (mtime_ns, text)} of every result.json under the tiny grid."""
    return {p.parent: (p.stat().st_mtime_ns, p.read_text()) for p in (tmp_path / "raw").rglob("result.json")}


@pytest.mark.parametrize("flags, message", [
    (["--grid", "nope"], "unknown grid 'nope'"),
    (["--workers", "0"], "--workers must be >= 1"),
    (["--grid", "tiny", "--seeds", "7"], "not in grid tiny"),
    (["--mem-gb", "nan"], "--mem-gb must be a finite number"),
    (["--launcher", "pbs"], "unknown launcher 'pbs'"),
    (["--raw-dir", "{file}/raw", "--dry-run"], "cannot write under {file}/raw"),
    # a folder that os.access calls writable for root and that cannot be made: before any job, not a traceback
    (["--grid", "tiny", "--raw-dir", "/proc/sweep-test", "--no-report"], "/proc/sweep-test"),
    (["--variants", "SAC", "PPO", "--dry-run"], "unknown variant(s) ['PPO']"),
    (["--envs", "Hopper-v99", "--dry-run"], "unknown environment(s) ['Hopper-v99']"),
    (["--total-timesteps", "-5", "--dry-run"], "--total-timesteps and --seeds must be >= 0"),
    (["--variants", "SAC", "--seeds", "4294967296", "--dry-run"], "--seeds must be < 2^32, got [4294967296]"),
    (["--variants", "DouBel", "--flags", "nope=1", "--dry-run"], "sac_doubel.py has no flag --nope (from 'nope=1'"),
    (["--variants", "DouBel", "--overrides", "seed=3", "--dry-run"], "--seed in 'seed=3': the runner sets it"),
    (["--variants", "DouBel", "--overrides", "lam 0.2", "--dry-run"], "script flags are NAME=VALUE items"),
    (["--variants", "SAC", "DouBel", "--overrides", "lam=0.2", "--dry-run"], "sac.py has no flag --lam"),
    (["--variants", "SAC", "--flags", "eval=5", "--dry-run"], "sac.py has no flag --eval"),  # not --eval-every
    (["--variants", "DQN", "--envs", "Hopper-v4"], "DQN (dqn.py) needs a discrete action space; Hopper-v4 has Box"),
    (["--variants", "SAC", "--envs", "CartPole-v1"], "SAC (sac.py) needs a continuous (Box) action space"),
    (["--out-md", "{dir}", "--dry-run"], "--out-md is the report's markdown file"),
    # --dry-run runs each script's own checks on the grid's commands: what every run would refuse stops here
    (["--grid", "tiny", "--flags", "checkpoint-every=-1", "--dry-run"],
     "dqn.py refuses the command of DQN CartPole-v1 seed 1: --checkpoint-every must be >= 0"),
    (["--grid", "tiny", "--flags", "exp-name=../x", "--dry-run"], "--exp-name must be a plain folder name"),
])  # fmt: skip
def test_bad_flags_one_line_exit_2(flags, message, tmp_path):
    (tmp_path / "file").write_text("a file, not a folder")
    p = sweep_here(*[f.format(file=tmp_path / "file", dir=tmp_path) for f in flags])
    message = message.format(file=tmp_path / "file", dir=tmp_path)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sweep.py: error: ") and message in lines[0], p.stderr
    assert p.stdout == ""


@pytest.mark.slow
def test_dry_run_lists_every_job_seed_major(tmp_path):
    p = run_sweep("--grid", "paper", "--dry-run", "--raw-dir", tmp_path / "raw")
    assert p.returncode == 0, p.stderr
    jobs = [line for line in p.stdout.splitlines() if line.startswith("todo")]
    assert len(jobs) == 5 * 7 * 20 and p.stdout.startswith("# grid paper: 700 jobs (0 done)")
    assert all("--total-timesteps 500000 --threads 1" in j for j in jobs)
    # seed-major: the first 35 jobs are seed 1 of every (environment, column), then seed 2 begins
    assert all("--seed 1 " in j for j in jobs[:35]) and "--seed 2 " in jobs[35]
    for env in ("Walker2d-v4", "Ant-v4", "Hopper-v4", "Humanoid-v4", "HalfCheetah-v4"):
        assert sum(f"--env-id {env} " in j for j in jobs) == 140
    assert sum("sac.py --env-id" in j and "--critic-layers 3" in j for j in jobs) == 100  # SAC (H3)
    assert not (tmp_path / "raw").exists()  # a dry run writes nothing
    p = run_sweep("--grid", "walker-must", "--dry-run", "--raw-dir", tmp_path / "raw")
    jobs = [line for line in p.stdout.splitlines() if line.startswith("todo")]
    scripts = [re.search(r"/(\w+\.py) --env-id", j).group(1) for j in jobs[:5]]
    assert scripts == ["sac.py", "sac.py", "sac_doubel.py", "sac_doubel_nb.py", "sac_bc.py"] and len(jobs) == 25
    assert "--target-every 10" in jobs[1] and "--target-every" not in jobs[0]


@pytest.mark.slow
def test_own_grid_gets_its_own_folders_and_the_defaults_leave_the_committed_study_alone(tmp_path):
    p = run_sweep("--variants", "SAC", "DouBel", "--envs", "Hopper-v4", "--seeds", "7", "8", "--total-timesteps",
                  "20000", "--dry-run", "--raw-dir", tmp_path / "raw")
    assert p.returncode == 0 and p.stdout.startswith("# grid custom-20000steps: 4 jobs (0 done)"), p.stderr
    jobs = [line for line in p.stdout.splitlines() if line.startswith("todo")]
    assert [re.search(r"/(\w+\.py) --env-id Hopper-v4 --seed (\d) --total-timesteps 20000 ", j).groups()
            for j in jobs] == [("sac.py", "7"), ("sac_doubel.py", "7"), ("sac.py", "8"), ("sac_doubel.py", "8")]
    assert all(f"{tmp_path}/raw/custom-20000steps/" in j for j in jobs)
    p = run_sweep("--grid", "walker-must", "--total-timesteps", "3000", "--dry-run", "--raw-dir", tmp_path / "raw")
    assert p.stdout.startswith("# grid walker-must-3000steps: 25 jobs"), p.stdout  # never the 100K runs' folders
    assert p.stderr.strip() == ("sweep.py: warning: --total-timesteps 3,000 is below the scripts' evaluation interval "
                                "(10,000 steps): no run will have an evaluation for the report"), p.stderr
    p = run_sweep("--grid", "lam-sweep", "--variants", "SAC", "--envs", "Hopper-v4", "--total-timesteps", "2000",
                  "--dry-run", "--raw-dir", tmp_path / "raw")  # the named grid's --lam overrides are not SAC's
    assert p.stdout.startswith("# grid custom-2000steps: 3 jobs") and "--lam" not in p.stdout, p.stdout
    p = run_sweep("--grid", "walker-must", "--total-timesteps", "100000", "--seeds", "1", "--dry-run", "--raw-dir",
                  tmp_path / "raw")  # the grid's own budget: the named grid, seed 1 of it
    assert p.stdout.startswith("# grid walker-must: 5 jobs"), p.stdout
    # the command the report prints for an own grid rebuilds it
    args = sweep.Args(grid="walker-must", variants=("SAC (T10)",), envs=("Hopper-v4",), seeds=(4,), total_timesteps=900)
    name, grid, flags = sweep_grids.selected_grid(args)
    p = run_sweep(*shlex.split(flags), "--dry-run", "--raw-dir", tmp_path / "raw")
    assert name == "custom-900steps" and p.stdout.startswith("# grid custom-900steps: 1 jobs"), (flags, p.stderr)
    assert "--seed 4 --total-timesteps 900 --threads 1 --target-every 10" in p.stdout
    assert grid.note == "" and sweep_grids.GRIDS["walker-must"].note  # the named grid's note is about its own runs
    # script flags: --overrides crossed with every variant, --flags added to every run; the report's command rebuilds it
    args = sweep.Args(grid="walker-must", variants=("DouBel", "DouBel (NB)"), envs=("Hopper-v4",), seeds=(1,),
                      overrides=("lam=0.05", "lam=0.2,tau=0.01"), flags="checkpoint-every=10000,save-model")
    name, grid, flags = sweep_grids.selected_grid(args)
    p = run_sweep(*shlex.split(flags), "--dry-run", "--raw-dir", tmp_path / "raw")
    jobs = [line for line in p.stdout.splitlines() if line.startswith("todo")]
    assert p.returncode == 0 and len(jobs) == 4, p.stdout + p.stderr
    assert jobs[1].endswith("sac_doubel.py --env-id Hopper-v4 --seed 1 --total-timesteps 100000 --threads 1 --lam 0.2 "
                            "--tau 0.01 --checkpoint-every 10000 --save-model"), jobs[1]
    assert "/custom-100000steps/DouBel_NB__lam_0.05/Hopper-v4/seed1 " in jobs[2]
    p = run_sweep("--grid", "lam-sweep", "--flags", "save-model", "--dry-run", "--raw-dir", tmp_path / "raw")
    assert p.stdout.count("--lam ") == 15 and p.stdout.count("--checkpoint-every 10000 --save-model") == 15, p.stdout
    # no flags: runs_benchmark/ (git-ignored), not the committed benchmarks/results/
    p = run_sweep("--grid", "walker-must", "--dry-run")
    assert p.returncode == 0 and f"{ROOT}/runs_benchmark/sweep_raw/walker-must/SAC/" in p.stdout, p.stdout
    assert "benchmarks/results" not in p.stdout


@pytest.mark.slow
def test_several_study_grids_are_one_queue_and_each_run_gets_its_own_grids_report(tmp_path, monkeypatch):
    p = run_sweep("--grid", "hopper-should", "lam-sweep", "hopper-should", "--dry-run", "--raw-dir", tmp_path / "raw")
    assert p.returncode == 0, p.stderr
    assert [line for line in p.stdout.splitlines() if line.startswith("#")] == [  # a name given twice runs once
        "# grid hopper-should: 15 jobs (0 done), launcher local", "# grid lam-sweep: 15 jobs (0 done), launcher local"]
    for bad, message in ((["--seeds", "1"], "several grids take no"), (["--only-report"], "several grids take no"),
                         (["--total-timesteps", "2000"], "several grids take no"),
                         (["--envs", "Ant-v4"], "several grids take no"),
                         (["tiny"], "the study's grids (walker-must, hopper-should, lam-sweep) share one page; run "
                                    "tiny apart from hopper-should, lam-sweep"),
                         (["nope"], "unknown grid 'nope'")):
        p = run_sweep("--grid", "hopper-should", "lam-sweep", *bad, "--dry-run", "--raw-dir", tmp_path / "raw")
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and message in p.stderr, (bad, p.stderr)
    p = run_sweep("--grid", "--dry-run")
    assert p.returncode == 2 and "--grid needs at least one grid name" in p.stderr, p.stderr
    calls, children = [], []

    def fake_run_local(args, jobs, on_done):  # what the local launcher is given, and one finished run of each grid
        calls.append((args.workers, [j["grid"] for j in jobs]))
        on_done(jobs[0])
        on_done(jobs[-1])
        return 2, 0, 0, 0

    def fake_run(cmd, **kwargs):
        children.append(cmd)
        return SimpleNamespace(returncode=0, stdout="report: x", stderr="")

    monkeypatch.setattr(sweep_runner, "run_local", fake_run_local)
    monkeypatch.setattr(subprocess, "run", fake_run)
    monkeypatch.setattr(sys, "argv", ["sweep.py", "--grid", "hopper-should", "lam-sweep", "--workers", "2",
                                      "--raw-dir", str(tmp_path / "raw"), "--out-md", str(tmp_path / "se.md")])
    assert sweep.main() == 0
    assert calls == [(2, ["hopper-should"] * 15 + ["lam-sweep"] * 15)]  # one pool: a freed core starts the next grid
    assert [c[2:5] for c in children] == [["--grid", "hopper-should", "--only-report"],
                                          ["--grid", "lam-sweep", "--only-report"]]
    # grids of their own pages (the 500K ones): one queue, each run's report on its grid's page in --out-md's folder
    p = run_sweep("--grid", "walker-500k-nb", "walker-500k-t10", "--dry-run", "--raw-dir", tmp_path / "raw",
                  "--out-md", tmp_path / "pages.md")
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "take --out-md FOLDER/" in p.stderr, p.stderr
    calls.clear()
    children.clear()
    monkeypatch.setattr(sys, "argv", ["sweep.py", "--grid", "walker-500k-nb", "walker-500k-t10", "--workers", "2",
                                      "--raw-dir", str(tmp_path / "raw"), "--out-md", f"{tmp_path}/pages/"])
    assert sweep.main() == 0
    assert calls == [(2, ["walker-500k-nb"] * 8 + ["walker-500k-t10"] * 3)]
    assert [(c[2:5], c[c.index("--out-md") + 1]) for c in children] == [
        (["--grid", "walker-500k-nb", "--only-report"], str(tmp_path / "pages" / "walker_500k_nb.md")),
        (["--grid", "walker-500k-t10", "--only-report"], str(tmp_path / "pages" / "walker_500k_t10.md"))]
    assert sweep.page_of(sweep.Args(grid=("walker-500k-nb", "dqn-a4")), "dqn-a4") == "runs_benchmark/dqn_a4.md"
    # submitit: the second grid's uncommitted script stops the runner before the first grid's array is submitted
    submitted = []
    monkeypatch.setattr(sweep_runner, "script_state", lambda script: "uncommitted" if script == "sac_bc.py" else "ok")
    monkeypatch.setattr(sweep_runner, "make_executor", lambda *a: submitted.append(a))
    monkeypatch.setattr(sys, "argv", ["sweep.py", "--grid", "hopper-should", "walker-must", "--launcher",
                                      "submitit-local", "--raw-dir", str(tmp_path / "raw2")])
    with pytest.raises(SystemExit) as e:
        sweep.main()
    assert e.value.code == 2 and submitted == []


@pytest.mark.slow
def test_a_folder_holding_another_command_stops_the_runner(tmp_path):
    p = run_sweep(*tiny_args(tmp_path, "--dry-run"))
    first = next(line for line in p.stdout.splitlines() if line.startswith("todo")).split(" && ")[0][len("todo  cd "):]
    Path(first).mkdir(parents=True)  # a run of another budget left in the folder the tiny grid's first job uses
    (Path(first) / "attempts.json").write_text(json.dumps([{"cmd": ["python", "dqn.py", "--env-id", "CartPole-v1",
                                                                    "--total-timesteps", "999"]}]))
    p = run_sweep(*tiny_args(tmp_path))
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "holds a run of another command" in p.stderr, p.stderr
    assert "--total-timesteps 999" in p.stderr and not (tmp_path / "report.md").exists()


def test_prepare_resumes_from_checkpoint_only_when_the_script_can(tmp_path):
    resumable = tmp_path / "resumable.py"
    resumable.write_text("import sys\nprint('--resume PATH  resume the run in PATH')\n")
    plain = tmp_path / "plain.py"
    plain.write_text("print('usage: plain.py [--seed N]')\n")
    for script, expect_resume in ((resumable, True), (plain, False)):
        folder = tmp_path / script.stem / "seed1"
        (folder / "runs" / "Env__x__1__123").mkdir(parents=True)
        (folder / "runs" / "Env__x__1__123" / "checkpoint.pt").write_bytes(b"x")
        job = {"script": str(script), "argv": ["--env-id", "Env", "--seed", "1"], "folder": str(folder)}
        cmd, resumed, reason = sweep_runner.prepare(job)
        assert resumed == expect_resume
        if expect_resume:
            assert cmd[1:] == [str(script), "--resume", "runs/Env__x__1__123", "--env-id", "Env", "--seed", "1"]
            assert (folder / "runs" / "Env__x__1__123" / "checkpoint.pt").exists() and reason is None
        else:  # from scratch: the half run is gone, and the attempt will say why
            assert cmd[1:] == [str(script), "--env-id", "Env", "--seed", "1"] and not (folder / "runs").exists()
            assert reason == f"{plain} has no --resume, so its checkpoint cannot be resumed"
    # a run that failed (a full disk's exit 4, the out-of-memory killer's SIGKILL, any failure) resumes from its
    # checkpoint: failed.json reports the failure and deletes nothing; so does a resume refused for another reason
    # than its checkpoint (a flag that contradicts it), and one that found the run finished
    folder = tmp_path / "resumable" / "seed1"
    job = {"script": str(resumable), "argv": [], "folder": str(folder)}
    for rc, resumed, line in ((4, False, ""), (-9, True, ""), (1, True, "Traceback: checkpoint.pt"),
                              (2, True, "resumable.py: error: --lam 0.3 contradicts the run being resumed (0.1)"),
                              (2, True, "resumable.py: error: --resume runs/x: the run is finished (step 9 of 9)")):
        (folder / "failed.json").write_text(json.dumps({"rc": rc}))
        (folder / "stderr.log").write_text(line + "\n")
        (folder / "attempts.json").write_text(json.dumps([{"resumed": resumed, "rc": rc}]))
        assert sweep_runner.prepare(job)[1:] == (True, None), (rc, line)
        assert (folder / "runs" / "Env__x__1__123" / "checkpoint.pt").read_bytes() == b"x"
        assert (folder / "failed.json").exists()
    # only a resume that the script refused for its checkpoint (exit 2, its line about checkpoint.pt) starts afresh
    refused = "resumable.py: error: --resume runs/Env__x__1__123: checkpoint.pt cannot be read (truncated or corrupt?)"
    (folder / "stderr.log").write_text(f"warning: something\n{refused}\n")
    cmd, resumed, reason = sweep_runner.prepare(job)
    assert not resumed and reason == f"the script refused the checkpoint: {refused}"
    assert not (folder / "runs").exists() and not (folder / "failed.json").exists()
    assert json.loads((folder / "attempts.json").read_text()) == [{"resumed": True, "rc": 2}]  # the journal stays


def test_overrides_without_flags_make_one_job_each(tmp_path):
    """--overrides alone: --flags' empty default is no flag spec to check (it was refused as "got ''")."""
    p = run_sweep("--grid", "tiny", "--variants", "DQN + DouBel", "--overrides", "lam=0.1", "lam=0.3", "--dry-run",
                  "--raw-dir", tmp_path / "raw")
    assert p.returncode == 0, p.stderr
    jobs = [line for line in p.stdout.splitlines() if line.startswith("todo")]
    assert len(jobs) == 4 and p.stdout.startswith("# grid custom-300steps: 4 jobs (0 done)"), p.stdout
    assert [j.endswith(f"--threads 1 --lam {lam}") for j, lam in zip(jobs, ("0.1", "0.3") * 2)] == [True] * 4, jobs
    assert "/DQN_plus_DouBel__lam_0.3/CartPole-v1/seed2 " in jobs[3] and not (tmp_path / "raw").exists()


def odd_record(tmp_path, kind):
    """A tiny grid job whose folder holds one odd record (kind), and the text its message must hold."""
    raw = tmp_path / "raw"
    job = sweep_grids.list_jobs("tiny", sweep_grids.GRIDS["tiny"], raw, (1,))[0]
    folder = Path(job["folder"])
    folder.mkdir(parents=True)
    records = {"result-truncated": ("result.json", '{"machine": "m", "wall_s": 1'),
               "result-list": ("result.json", "[]"),
               "result-missing-keys": ("result.json", "{}"),
               "result-attempts-string": ("result.json", '{"machine": "m", "attempts": "python dqn.py"}'),
               "attempts-truncated": ("attempts.json", '[{"cmd": ["python", "dqn.py"'),
               "attempts-not-utf8": ("attempts.json", b"\xff\xfe\x00["),
               "attempts-dict": ("attempts.json", '{"cmd": ["python", "dqn.py"]}'),
               "attempts-cmd-string": ("attempts.json", '[{"cmd": "python dqn.py", "rc": 0}]'),
               "attempts-no-start": ("attempts.json", '[{"resumed": false}]'),
               "attempts-rc-string": ("attempts.json", '[{"rc": "0"}]')}
    if kind in records:
        name, text = records[kind]
        (folder / name).write_bytes(text if isinstance(text, bytes) else text.encode())
        return job, folder / name, "remove it"
    if kind.endswith("-folder"):  # a folder where the runner reads or writes a file
        path = {"result-folder": folder / "result.json", "attempts-folder": folder / "attempts.json",
                "failed-folder": folder / "failed.json", "lock-folder": folder.parent / ".seed1.lock",
                "tmp-folder": folder / "attempts.json.tmp", "run-lock-folder": folder / "runs" / "r" / ".lock"}[kind]
        path.mkdir(parents=True)
        return job, path, "remove it"
    if kind in ("stdout-link", "lock-link"):
        path = folder / "stdout.log" if kind == "stdout-link" else folder.parent / ".seed1.lock"
        os.symlink(tmp_path / "victim", path)
        return job, path, "is a link"
    if kind == "raw-dir-under-a-file":  # the grid's folder is a file: no job folder can be made
        folder.rmdir()
        folder.parent.rmdir()
        folder.parent.parent.rmdir()
        (raw / "tiny").rmdir()
        (raw / "tiny").write_text("a file")
        return job, raw / "tiny", "pass another --raw-dir"
    assert kind == "raw-dir-not-writable"
    return job, folder.parent, "make it writable or pass another --raw-dir"


@pytest.mark.parametrize("kind", [
    "result-truncated", "result-list", "result-missing-keys", "result-attempts-string", "attempts-truncated",
    "attempts-not-utf8", "attempts-dict", "attempts-cmd-string", "attempts-no-start", "attempts-rc-string",
    "result-folder", "attempts-folder", "failed-folder", "lock-folder", "tmp-folder", "run-lock-folder",
    "stdout-link", "lock-link", "raw-dir-under-a-file", "raw-dir-not-writable"])  # fmt: skip
def test_an_odd_record_or_job_folder_is_one_line_before_anything_is_written(tmp_path, kind, monkeypatch, capsys):
    """What the runner and the report read (result.json, attempts.json) and write (the folder, its lock, the logs,
    the records' temporary files), checked for every job before any starts: one line naming the file and what to
    do, exit 2, and nothing written (the victim of a planted link untouched)."""
    (tmp_path / "victim").write_text("precious")
    job, path, remedy = odd_record(tmp_path, kind)
    if kind == "raw-dir-not-writable":  # this test may run as root, whom os.access lets write anywhere
        access = os.access
        monkeypatch.setattr(os, "access", lambda p, mode: Path(p) != path and access(p, mode))
    before = sorted((str(f), f.is_dir() or f.read_bytes()) for f in tmp_path.rglob("*"))
    with pytest.raises(SystemExit) as stopped:
        sweep_runner.check_records([job])
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and len(err.splitlines()) == 1 and ": error: " in err, err
    assert str(path) in err and remedy in err, err
    assert sorted((str(f), f.is_dir() or f.read_bytes()) for f in tmp_path.rglob("*")) == before


def test_the_runner_refuses_a_corrupt_record_before_any_job_starts(tmp_path):
    p = run_sweep(*tiny_args(tmp_path, "--dry-run"))
    first = next(line for line in p.stdout.splitlines() if line.startswith("todo")).split(" && ")[0][len("todo  cd "):]
    Path(first).mkdir(parents=True)
    (Path(first) / "result.json").write_text('{"grid": "tiny", "machine": ')  # a copy cut short
    p = run_sweep(*tiny_args(tmp_path))
    assert p.returncode == 2 and p.stdout == "", p.stdout + p.stderr
    assert p.stderr == (f"sweep.py: error: {first}/result.json is not JSON (truncated or corrupt? JSONDecodeError): "
                        "fix it, or remove it and the job runs again\n")
    assert [f.name for f in (tmp_path / "raw").rglob("*") if f.is_file()] == ["result.json"]
    assert not (tmp_path / "report.md").exists()


def test_the_runner_never_writes_through_a_link_planted_at_its_files(tmp_path, capsys):
    """write_json's temporary file, the logs and the job's lock are made anew or opened without following a link: a
    link planted there (by a hostile user, or a copy that kept links) never has its target overwritten."""
    victim = tmp_path / "victim"
    victim.write_text("precious")
    target = tmp_path / "attempts.json"
    os.symlink(victim, str(target) + ".tmp")
    sweep_runner.write_json(target, [{"rc": 0}])
    assert victim.read_text() == "precious" and json.loads(target.read_text()) == [{"rc": 0}]
    assert not os.path.lexists(str(target) + ".tmp") and not target.is_symlink()
    Path(str(target) + ".tmp").write_text("left by a killed runner")  # a plain file there is replaced too
    sweep_runner.write_json(target, [])
    assert json.loads(target.read_text()) == [] and not os.path.lexists(str(target) + ".tmp")
    os.symlink(victim, tmp_path / "stderr.log")
    with pytest.raises(OSError):
        sweep_runner.open_log(tmp_path / "stderr.log")
    folder, job = fake_job(tmp_path)  # the job's lock, a link: the job is not started
    folder.mkdir(parents=True)
    os.symlink(victim, folder.parent / ".seed1.lock")
    assert not sweep_runner.Attempt(job).start() and "skips V E seed 1: cannot open its lock" in capsys.readouterr().out
    os.unlink(folder.parent / ".seed1.lock")
    (folder / "runs" / "r").mkdir(parents=True)  # a run to resume (from scratch, the folder would be wiped first)
    (folder / "runs" / "r" / "checkpoint.pt").write_text("state")
    os.symlink(victim, folder / "stdout.log")  # the stdout log, a link: not started, nothing recorded
    assert not sweep_runner.Attempt(job).start() and "cannot open" in capsys.readouterr().out
    assert victim.read_text() == "precious" and not (folder / "attempts.json").exists()


REFUSING_SCRIPT = """
import os, sys
if "--help" in sys.argv:
    print("--resume PATH   continue the run in PATH from its checkpoint.pt")
elif "--resume" in sys.argv:
    print(f"refuses.py: error: --resume {sys.argv[sys.argv.index('--resume') + 1]}: checkpoint.pt is not a checkpoint "
          "refuses.py can resume: its loop is not what this script writes", file=sys.stderr)
    sys.exit(2)
else:
    os.makedirs("runs/r2", exist_ok=True)
"""


def test_a_refused_checkpoint_starts_afresh_and_the_attempt_says_why(tmp_path, capsys):
    """The script refuses the checkpoint it was asked to resume (exit 2, its line about checkpoint.pt): that attempt
    records the line, and the next one starts from scratch, with the reason in attempts.json and said once."""
    script = tmp_path / "refuses.py"
    script.write_text(REFUSING_SCRIPT)
    folder = tmp_path / "raw" / "seed1"
    (folder / "runs" / "r").mkdir(parents=True)
    (folder / "runs" / "r" / "checkpoint.pt").write_text("from an older version")
    (folder / "attempts.json").write_text(json.dumps([{"resumed": False, "rc": 4}]))  # a full disk, say
    job = {"grid": "g", "variant": "V", "env": "E", "seed": 1, "script": str(script), "argv": ["--seed", "1"],
           "folder": str(folder)}
    attempt = sweep_runner.Attempt(job)
    assert attempt.start() and attempt.resumed
    assert attempt.finish(attempt.proc.wait()) == "failed"
    line = "refuses.py: error: --resume runs/r: checkpoint.pt is not a checkpoint refuses.py can resume: its loop"
    assert attempt.record["checkpoint_refused"].startswith(line)
    assert (folder / "runs" / "r" / "checkpoint.pt").exists()  # kept until the next attempt decides
    capsys.readouterr()
    attempt = sweep_runner.Attempt(job)
    assert attempt.start() and not attempt.resumed
    assert attempt.finish(attempt.proc.wait()) == "done"
    out = capsys.readouterr().out
    assert out.count("V E seed 1 starts from scratch: the script refused the checkpoint: " + line) == 1, out
    attempts = json.loads((folder / "attempts.json").read_text())
    assert [(a["resumed"], a["rc"]) for a in attempts] == [(False, 4), (True, 2), (False, 0)]
    assert attempts[2]["scratch_reason"].startswith(f"the script refused the checkpoint: {line}")
    assert "scratch_reason" not in attempts[1] and not (folder / "runs" / "r").exists()
    assert json.loads((folder / "result.json").read_text())["attempts"] == attempts


@pytest.mark.slow
def test_a_real_checkpoint_survives_a_failure_and_only_its_refusal_restarts_the_run(tmp_path):
    """dqn.py's own checkpoint: an attempt that failed (exit 4, a full disk) leaves it, and the next attempt resumes
    it; truncated, dqn.py refuses it (runkit's line), and only then does the next attempt start afresh."""
    job = sweep_grids.list_jobs("tiny", sweep_grids.GRIDS["tiny"], tmp_path / "raw", (1,))[0]
    folder = Path(job["folder"])
    folder.mkdir(parents=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    p = subprocess.run([sys.executable, str(ROOT / "dqn.py"), *job["argv"], "--checkpoint-every", "100"], cwd=folder,
                       env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    (ckpt,) = folder.glob("runs/*/checkpoint.pt")  # the job's own command, as a runner killed at its end leaves it
    saved = ckpt.read_bytes()
    (folder / "attempts.json").write_text(json.dumps([{"cmd": ["python", "dqn.py", *job["argv"]], "resumed": False,
                                                       "rc": 4, "start": "2026-01-01 00:00:00 UTC"}]))
    (folder / "failed.json").write_text(json.dumps({"rc": 4, "stderr_tail": ["No space left on device"]}))
    sweep_runner.check_records([job])
    cmd, resumed, reason = sweep_runner.prepare(job)
    assert resumed and reason is None and cmd[2:4] == ["--resume", str(ckpt.parent.relative_to(folder))]
    assert ckpt.read_bytes() == saved and (folder / "failed.json").exists()
    ckpt.write_bytes(saved[: len(saved) // 2])  # cut short
    attempt = sweep_runner.Attempt(job)
    assert attempt.start() and attempt.resumed
    assert attempt.finish(attempt.proc.wait()) == "failed", (folder / "stderr.log").read_text()
    line = attempt.record["checkpoint_refused"]
    assert line.startswith(f"dqn.py: error: --resume {ckpt.parent.relative_to(folder)}: checkpoint.pt cannot be read")
    cmd, resumed, reason = sweep_runner.prepare(job)
    assert not resumed and reason == f"the script refused the checkpoint: {line}" and "--resume" not in cmd
    assert not (folder / "runs").exists() and len(json.loads((folder / "attempts.json").read_text())) == 2


@pytest.mark.slow
def test_killed_mid_grid_resumes_without_redoing_a_finished_run(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, str(SWEEP), *map(str, tiny_args(tmp_path, "--seeds", "1",
                                                                             "--no-report"))],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while not results(tmp_path) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    second = tmp_path / "raw" / "tiny" / "DQN_plus_DouBel" / "CartPole-v1" / "seed1"
    log = second / "stdout.log"  # "run: ..." is printed once the script's SIGTERM handler is in place
    while not (log.exists() and "run: " in log.read_text()) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)  # kill the runner while the second run is going
    stopped_at = time.time()
    out, err = proc.communicate(timeout=120)
    # the script saw the SIGTERM (it is not blocked in the child) and stopped at once, not SIGKILLed after the grace
    assert time.time() - stopped_at < 60, (out, err)
    assert json.loads((second / "attempts.json").read_text())[0]["rc"] == 128 + signal.SIGTERM, (out, err)
    assert proc.returncode == 128 + signal.SIGTERM, (out, err)
    first = results(tmp_path)
    assert len(first) == 1 and "stopped DQN + DouBel CartPole-v1 seed 1" in out, (out, err)
    assert not (second / "result.json").exists() and not (second / "failed.json").exists()

    p = run_sweep(*tiny_args(tmp_path, "--seeds", "1"))
    assert p.returncode == 0, p.stdout + p.stderr
    after = results(tmp_path)
    assert len(after) == 2 and all(after[k] == v for k, v in first.items())  # the finished run was not touched
    assert "DQN CartPole-v1 seed 1" not in p.stdout and "done   DQN + DouBel CartPole-v1 seed 1" in p.stdout
    result = json.loads((second / "result.json").read_text())
    assert len(result["attempts"]) == 2 and result["rc"] == 0 and not result["attempts"][0]["resumed"]
    # the second attempt resumes the first from its checkpoint when the script has --resume, else starts afresh
    resumed = "--resume" in result["attempts"][1]["cmd"]
    assert result["resumed"] is resumed and resumed == ("--resume" in run_sweep_help("dqn_doubel.py"))
    first_part = result["attempts"][0]["wall_s"] if resumed else 0.0  # a deleted half run's time is not the run's
    assert result["wall_s"] == round(first_part + result["attempts"][1]["wall_s"], 1)
    assert len(list((second / "runs").iterdir())) == 1  # one run folder: resumed in place, or the half run deleted
    assert result["attempts"][0]["cmd"][:3] == ["python", "dqn_doubel.py", "--env-id"]  # no machine's paths
    assert result["command"] == " ".join(result["attempts"][1]["cmd"])  # the command that finished the run
    for key in ("commit", "machine", "wall_s", "start", "end", "script_blob"):
        assert result[key], key
    # what ran is the script and the run module it imports, each by its git blob, in every attempt and the result
    runkit_blob = subprocess.run(["git", "hash-object", str(ROOT / "runkit.py")], capture_output=True,
                                 text=True).stdout.strip()
    assert result["module_blobs"] == {"runkit.py": runkit_blob} == result["attempts"][0]["module_blobs"]
    assert f"+ runkit.py `{runkit_blob[:7]}`" in (tmp_path / "report.md").read_text()
    # the report, written after each run by a child (the sweep.py on disk), names the runner's command and both runs
    report = (tmp_path / "report.md").read_text()
    assert f"- command: `python benchmarks/sweep.py --grid tiny --raw-dir {tmp_path / 'raw'} " in report
    assert "| DQN | 1 (1) |" in report and "| DQN + DouBel | 1 (1) |" in report

    p = run_sweep(*tiny_args(tmp_path, "--seeds", "1", "--no-report"))  # everything done: nothing is redone
    assert p.returncode == 0 and "0 runs finished now" in p.stdout and "starts" not in p.stdout, p.stdout
    assert results(tmp_path) == after


def children_of(pid):
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


@pytest.mark.parametrize("target", ["script", "process group"])
@pytest.mark.slow
def test_a_script_stopped_by_a_signal_is_interrupted_not_failed_and_resumes(tmp_path, target):
    """SIGTERM to the script alone (a `kill`, a scheduler's preemption) or to the runner's whole process group
    (Ctrl-C, `timeout`, SLURM signalling every process): the script writes its checkpoint, even though the runner
    passes its own SIGTERM on a moment later; the run is interrupted, never failed; the next invocation resumes it."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = tmp_path / "runner.log"
    with open(out, "w") as log:
        proc = subprocess.Popen([sys.executable, str(SWEEP), *map(str, tiny_args(
            tmp_path, "--seeds", "1", "--total-timesteps", "20000", "--no-report"))], cwd=ROOT, env=env, stdout=log,
            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    grid = replace(sweep_grids.GRIDS["tiny"], total_timesteps=20000)
    job = sweep_grids.list_jobs("tiny-20000steps", grid, tmp_path / "raw", seeds=(1,))[0]  # DQN, the first to run
    folder = Path(job["folder"])
    deadline = time.time() + 120
    while not ((folder / "stdout.log").exists() and "run: " in (folder / "stdout.log").read_text()):
        assert time.time() < deadline and proc.poll() is None, out.read_text()
        time.sleep(0.1)
    if target == "script":
        (script,) = children_of(proc.pid)
        os.kill(script, signal.SIGTERM)
        while "stopped DQN CartPole-v1 seed 1 by a signal from outside" not in out.read_text():
            assert time.time() < deadline and proc.poll() is None, out.read_text()
            time.sleep(0.1)
        assert "FAILED" not in out.read_text()
        proc.send_signal(signal.SIGTERM)  # the runner, which went on with the next run
    else:
        os.killpg(proc.pid, signal.SIGTERM)
    assert proc.wait(timeout=120) == 128 + signal.SIGTERM, out.read_text()
    assert json.loads((folder / "attempts.json").read_text())[0]["rc"] == 128 + signal.SIGTERM, out.read_text()
    assert not (folder / "failed.json").exists() and not (folder / "result.json").exists()
    assert list(folder.glob("runs/*/checkpoint.pt")), out.read_text()  # written on the first signal
    cmd, resumed, _ = sweep_runner.prepare(job)
    assert resumed and "--resume" in cmd


def test_submitit_job_whose_script_a_signal_stopped_is_not_failed(tmp_path, monkeypatch):
    """On SLURM the signal reaches the script too; when submitit's own handler does not requeue the job, the job
    ends with an error that says the run is resumable, and leaves no failed.json."""
    monkeypatch.setattr(sweep_runner, "INTERRUPT_WAIT_S", 0)
    folder, job = fake_job(tmp_path)
    job_obj = sweep_runner.submitit_job_class()()

    def kill_the_script():
        deadline = time.time() + 60
        while not (folder / "started").exists() and time.time() < deadline:
            time.sleep(0.05)
        os.kill(int((folder / "started").read_text()), signal.SIGTERM)

    import threading

    threading.Thread(target=kill_the_script, daemon=True).start()
    with pytest.raises(RuntimeError, match="not failed: its checkpoint stays"):
        job_obj(job)
    assert (folder / "runs" / "r" / "checkpoint.pt").exists() and not (folder / "failed.json").exists()
    assert json.loads((folder / "attempts.json").read_text())[0]["rc"] == 143
    assert sweep_runner.prepare(job)[1]  # the next submission resumes it


@pytest.mark.slow
def test_slurm_dry_run_says_what_it_submits_and_a_queued_array_is_not_submitted_twice(tmp_path, monkeypatch):
    p = run_sweep("--grid", "tiny", "--launcher", "slurm", "--slurm-partition", "cpu", "--slurm-extra", "account=me",
                  "qos=low", "--slurm-setup", "module load python", "--dry-run", "--raw-dir", tmp_path / "raw")
    assert p.returncode == 0, p.stderr
    head = p.stdout.splitlines()[1]
    for part in ("4 jobs", "--job-name=sweep-tiny", "--partition=cpu", "--time=1440", "--cpus-per-task=1", "--mem=8GB",
                 "%256", "--signal=USR2@90", "--account=me --qos=low", "module load python", sys.executable):
        assert part in head, (part, head)
    for bad, message in ((["--slurm-extra", "account"], "--slurm-extra takes KEY=VALUE options"),
                         (["--slurm-extra", "time=60"], "time has its own flag (--timeout-min)")):
        p = run_sweep("--grid", "tiny", "--launcher", "slurm", *bad, "--dry-run", "--raw-dir", tmp_path / "raw")
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and message in p.stderr, p.stderr
    # a cluster, faked: srun and squeue on PATH; squeue lists this grid's array as queued
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, body in (("srun", "exit 0"), ("squeue", 'echo "$@" > ' + str(tmp_path / "squeue.args") + '; echo 41_3')):
        (bin_dir / name).write_text(f"#!/bin/sh\n{body}\n")
        (bin_dir / name).chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    submitted, make_executor = [], sweep_runner.make_executor
    monkeypatch.setattr(sweep_runner, "make_executor", lambda *a: submitted.append(a))
    monkeypatch.setattr(sys, "argv", ["sweep.py", *map(str, tiny_args(tmp_path, "--launcher", "slurm"))])
    with pytest.raises(SystemExit) as e:
        sweep.main()
    assert e.value.code == 2 and submitted == []
    assert "-n sweep-tiny-" in (tmp_path / "squeue.args").read_text()  # the grid's name, with a hash of its flags
    a, b = (sweep.Args(grid="tiny", raw_dir=str(tmp_path / d)) for d in "ab")  # two studies: two names
    assert sweep_runner.job_name(a) != sweep_runner.job_name(b) and sweep_runner.job_name(a).startswith("sweep-tiny-")
    # what the executor is given (submitit builds it against the fake srun)
    args = sweep.Args(grid="tiny", slurm_partition="cpu", slurm_extra=("account=me",), slurm_setup=("module load x",),
                      submitit_dir=str(tmp_path / "submitit"))
    params = make_executor(args, local=False)._executor.parameters
    assert params["partition"] == "cpu" and params["additional_parameters"] == {"account": "me"}
    assert params["setup"] == ["module load x"] and params["array_parallelism"] == 256


@pytest.mark.slow
def test_submitit_local_executor_runs_the_grid_and_a_rerun_redoes_nothing(tmp_path):
    p = run_sweep(*tiny_args(tmp_path, "--launcher", "submitit-local", "--seeds", "2", "--workers", "2",
                             "--no-report"))
    assert p.returncode == 0, p.stdout + p.stderr
    done = results(tmp_path)
    assert len(done) == 2, p.stdout + p.stderr
    for folder in done:
        result = json.loads((folder / "result.json").read_text())
        assert result["rc"] == 0 and result["seed"] == 2 and "--seed 2 " in result["command"]
        assert (folder / "runs").exists()
    assert list((tmp_path / "submitit").rglob("*_submitted.pkl"))  # it went through submitit
    p = run_sweep(*tiny_args(tmp_path, "--launcher", "submitit-local", "--seeds", "2", "--workers", "2",
                             "--no-report"))
    assert p.returncode == 0 and "0 runs finished now" in p.stdout, p.stdout + p.stderr
    assert results(tmp_path) == done


def fake_run(raw, grid, variant, seed, evals, bellman, total=100_000):
    """A finished job folder, as the runner leaves it, with TensorBoard scalars we choose."""
    from torch.utils.tensorboard import SummaryWriter

    (job,) = [j for j in sweep_grids.list_jobs(grid, sweep_grids.GRIDS[grid], raw) if j["variant"] == variant
              and j["seed"] == seed]  # a variant with its override, e.g. "DouBel (H3) --lam 0.01"
    folder = Path(job["folder"])
    writer = SummaryWriter(str(folder / "runs" / f"run{seed}"))
    for k, v in enumerate(evals):
        writer.add_scalar("eval/episodic_return", v, (k + 1) * total // len(evals))
    for k, v in enumerate(bellman):
        writer.add_scalar("losses/bellman_error", v, (k + 1) * total // len(bellman))
    writer.close()
    (folder / "result.json").write_text(json.dumps({"commit": "abc1234", "machine": "test machine", "wall_s": 60.0}))


def test_the_report_libraries_are_checked_before_any_run(monkeypatch, capsys):
    monkeypatch.setattr(sweep, "missing_report_libs", lambda: ["rliable"])
    with pytest.raises(SystemExit) as stopped:
        sweep.check_args(replace(sweep.Args(), grid="tiny"))
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and len(err.splitlines()) == 1, err
    assert "the report needs rliable: pip install -r requirements-dev.txt (or pass --no-report)" in err
    sweep.check_args(replace(sweep.Args(), grid="tiny", no_report=True))  # no report, no need of them


@pytest.mark.slow
def test_a_stale_report_is_written_with_no_run_left_and_a_failed_one_ends_in_an_error(tmp_path):
    """The page is rewritten by the next invocation when it is missing or older than a finished run, even with no
    run left to do; a report that cannot be written is exit 1 and the last line says so. The page names the flags
    the runs added (the tiny grid's are not the defaults), says nothing of commits without --commit, and has a
    sentence instead of a figure when no run logged a loss."""
    raw, page = tmp_path / "raw", tmp_path / "report.md"
    for variant in ("DQN", "DQN + DouBel"):
        fake_run(raw, "tiny", variant, 1, [10.0, 20.0], [], total=300)
    p = run_sweep(*tiny_args(tmp_path, "--seeds", "1"))
    assert p.returncode == 0 and "0 runs finished now" in p.stdout, p.stdout + p.stderr
    text = page.read_text()
    assert "| DQN | 1 (1) | 300 | 20 (n=1) |" in text and "paper Table 2" not in text
    assert "grid `tiny`: `--learning-starts 100 --eval-every 150 --eval-episodes 1 --buffer-size 1000" in text
    assert "Every run uses its script's defaults" not in text and "commits the page" not in text
    assert "No figure: no finished run logged" in text and not list(tmp_path.glob("report_*losses.png"))
    result = next(raw.rglob("result.json"))
    os.utime(page, (time.time() - 3600, time.time() - 3600))  # a page older than a run
    (tmp_path / "report.md.tmp").mkdir()  # and the page cannot be written
    p = run_sweep(*tiny_args(tmp_path, "--seeds", "1"))
    last = p.stderr.strip().splitlines()[-1]
    assert p.returncode == 1 and last.startswith("sweep.py: error: the report failed ("), p.stdout + p.stderr
    (tmp_path / "report.md.tmp").rmdir()
    p = run_sweep(*tiny_args(tmp_path, "--seeds", "1"))
    assert p.returncode == 0 and page.stat().st_mtime >= result.stat().st_mtime, p.stdout + p.stderr


@pytest.mark.parametrize("doubel, verdict", [
    ([3600.0, 3700.0, 3500.0], "**DouBel beats SAC on Walker2d-v4 at 500,000 steps**"),
    ([500.0, 600.0, 400.0], "**SAC beats DouBel on Walker2d-v4 at 500,000 steps, against the paper's Table 2**"),
    ([1500.0, 2500.0, 2100.0], "**Whether DouBel beats SAC on Walker2d-v4 at 500,000 steps is undecided**"),
])  # fmt: skip
def test_the_500k_page_states_the_headline_in_one_sentence_with_its_ci(tmp_path, doubel, verdict):
    raw, sac = tmp_path / "raw", [2000.0, 2500.0, 1500.0]
    for variant, finals in (("SAC", sac), ("DouBel", doubel)):
        for seed, final in enumerate(finals, 1):
            fake_run(raw, "walker-500k", variant, seed, [final / 2, final], [10.0, 10.0], total=500_000)
    p = run_sweep("--grid", "walker-500k", "--only-report", "--raw-dir", raw, "--out-md", tmp_path / "w.md")
    assert p.returncode == 0, p.stderr
    a, b = np.array(doubel), np.array(sac)  # Welch's t, computed here
    va, vb = a.var(ddof=1) / 3, b.var(ddof=1) / 3
    h = stats.t.ppf(0.975, (va + vb) ** 2 / (va**2 / 2 + vb**2 / 2)) * math.sqrt(va + vb)
    d = a.mean() - b.mean()
    text = (tmp_path / "w.md").read_text()
    assert verdict in text, text
    assert (f"the difference of the mean final returns is {d:.0f}, 95% CI [{d - h:.0f}, {d + h:.0f}] (3 and 3 runs)"
            in text)


SAC_AT_3 = [3500.0, 3300.0, 3400.0, 3700.0, 3900.0]


@pytest.mark.parametrize("sac6, verdict", [
    ([4200.0, 4500.0, 4100.0, 3900.0, 4600.0], "**The target entropy does not explain the paper's weaker SAC: this "
                                               "cause is ruled out.** With stable-baselines3's -6, SAC is stronger "
                                               "still"),
    ([3300.0, 3800.0, 3500.0, 3600.0, 3900.0], "this cause is ruled out.** With stable-baselines3's -6, SAC is no "
                                               "weaker"),
    ([2500.0, 2700.0, 2400.0, 2800.0, 2600.0], "**The target entropy can explain the paper's weaker SAC**"),
    ([3000.0, 3100.0, 3050.0, 2950.0, 3020.0], "**The target entropy explains part of the paper's weaker SAC, not "
                                               "all of it**"),
    ([2500.0, 2700.0, 2400.0, 2800.0], "The verdict on the target entropy waits for every seed of SAC at both "
                                       "targets (4 of 5 finished at -6, 5 of 5 at -3)."),
])  # fmt: skip
def test_the_entropy_page_rules_the_target_entropy_in_or_out_from_the_welch_ci(tmp_path, sac6, verdict):
    """walker-500k-entropy's 2x2: target -3 from walker-500k's runs of seeds 1-5 on disk, target -6 from this grid's;
    the one bold sentence follows the Welch CI of SAC at -6 minus SAC at -3 and the paper's 2608 against SAC at -6's
    t interval, and waits while a seed of SAC is missing."""
    raw = tmp_path / "raw"
    for seed, final in enumerate(SAC_AT_3, 1):
        fake_run(raw, "walker-500k", "SAC", seed, [final / 2, final], [10.0, 10.0], total=500_000)
        fake_run(raw, "walker-500k", "DouBel", seed, [final / 2, final + 100], [10.0, 10.0], total=500_000)
    grid = sweep_grids.GRIDS["walker-500k-entropy"]
    runs = {("Walker2d-v4", "SAC (entropy -6)"): [(None, None, {"eval/episodic_return": [(500_000, v)]})
                                                  for v in sac6]}
    text = "\n".join(sweep_report.entropy_lines(raw, grid, runs))
    assert verdict in text, text
    assert "- DouBel at target -6 against DouBel at target -3: not testable yet" in text
    a, b = np.array(sac6), np.array(SAC_AT_3)  # Welch's t and the t interval, computed here
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    h = stats.t.ppf(0.975, (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))) * math.sqrt(va + vb)
    d, ha = a.mean() - b.mean(), stats.t.ppf(0.975, len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a))
    assert f"difference {d:.0f}, 95% Welch CI [{d - h:.0f}, {d + h:.0f}]." in text
    assert f"SAC at -6's 95% interval [{a.mean() - ha:.0f}, {a.mean() + ha:.0f}]." in text
    if len(a) == 5:
        assert f"SAC at -6 − SAC at -3 = {d:.0f}, 95% Welch CI [{d - h:.0f}, {d + h:.0f}] (5 and 5 runs)" in text
        assert (d + h < 0) == ("is below SAC at target -3" in text) == ("ruled out" not in text)
        assert (a.mean() - ha <= 2608 <= a.mean() + ha) == ("2608 ± 449, is inside" in text)


def test_each_fifth_of_the_budget_says_how_many_runs_once():
    """The milestone table: one run is its value with (n=1), two are mean ± t CI with (n=2), none is a dash."""
    evals = {"eval/episodic_return": [(100, 10.0), (200, 20.0)]}
    runs = {("E", "A"): [(None, None, evals)], ("E", "B"): [(None, None, evals), (None, None, evals)]}
    lines = sweep_report.milestone_lines("E", ["A", "B", "C"], runs, 200, [], parts=2)
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")[1:]]
            for line in lines if line.startswith("| ") and not line.startswith("| variant")}
    assert rows == {"A": ["10 (n=1)", "20 (n=1)"], "B": ["10 ± 0 (n=2)", "20 ± 0 (n=2)"], "C": ["-", "-"]}, lines



def test_three_readings_of_the_return_and_their_welch_intervals():
    """Each 500K page reads a run three ways (final evaluation, training episodes of the last 50K steps, mean of
    all evaluations), and each pair's difference under each with its Welch interval: here B's runs are A's + 100
    under every reading, with equal spreads, so each difference is 100 and its interval symmetric around it."""
    def run(shift, noise):
        return (None, None, {"eval/episodic_return": [(250_000, 0.0 + shift), (500_000, 1000.0 + shift + noise)],
                             "charts/episodic_return": [(440_000, 5000.0), (460_000, 600.0 + shift + noise),
                                                        (490_000, 800.0 + shift + noise)]})
    runs = {("E", "A"): [run(0, n) for n in (0, 10, 30)], ("E", "B"): [run(100, n) for n in (0, 10, 30)]}
    assert sweep_report.training_return(run(0, 0)[2], 500_000) == 700.0  # the 440K episode is outside the window
    assert sweep_report.eval_mean(run(0, 0)[2]) == 500.0
    lines = sweep_report.readings_lines("E", ["A", "B"], runs, 500_000, [("B", "A")])
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")[1:]]
            for line in lines if line.startswith("| ") and not line.startswith("| variant")}
    assert [c.split(" ± ")[0] for c in rows["A"]] == ["1013", "713", "507"], rows
    assert [c.split(" ± ")[0] for c in rows["B"]] == ["1113", "813", "607"], rows
    diff = next(line for line in lines if line.startswith("- B − A: "))
    for name in ("final evaluation 100 [", "training episodes, last 50K steps 100 [", "mean of all evaluations 100 ["):
        assert name in diff, diff


def test_the_nb_page_shows_the_bias_corrections_losses_over_the_last_50k_steps(tmp_path):
    """walker-500k-nb's loss table: per run the mean of g_loss, doubel_loss and qf_loss over the last 50K steps (an
    early value is outside the window), then mean over the runs; without walker-500k's runs only NB's row."""
    grid = sweep_grids.GRIDS["walker-500k-nb"]

    def run(g):
        return (None, None, {"losses/g_loss": [(100_000, 1e6), (460_000, g), (500_000, g + 2.0)],
                             "losses/doubel_loss": [(460_000, -0.5), (500_000, -0.5)],
                             "losses/qf_loss": [(500_000, 20.0)]})
    lines = sweep_report.nb_loss_lines(tmp_path, grid, {("Walker2d-v4", "DouBel (NB)"): [run(3.0), run(5.0)]})
    rows = [line for line in lines if line.startswith("| DouBel")]
    assert rows == ["| DouBel (NB) | 5 ± 13 (n=2) | -0.5 ± 0 (n=2) | 20 ± 0 (n=2) |"]  # g: runs 4 and 6, t CI
    assert sweep_report.nb_loss_lines(tmp_path, grid, {}) == []


def test_a_dip_is_a_second_half_evaluation_below_half_the_best_before_it():
    """Fig. 5's erratic seeds, counted: a low first-half value and a value low only against a later best are no dip;
    a run without a dip says 0, and every run is listed by seed."""
    erratic = {"eval/episodic_return": [(100, 1000.0), (150, 10.0), (200, 400.0), (300, 600.0), (350, 3000.0),
                                        (400, 1400.0)]}
    steady = {"eval/episodic_return": [(100, 50.0), (200, 900.0), (400, 800.0)]}
    assert sweep_report.run_dips(erratic, 400) == [(200, 400.0), (400, 1400.0)]
    assert sweep_report.run_dips(steady, 400) == []
    runs = {("E", "A"): [({"seed": 2}, {}, erratic), ({"seed": 1}, {}, steady)]}
    lines = sweep_report.dips_lines("E", ["A", "B"], runs, 400)
    assert [line for line in lines if line.startswith("| A")] == ["| A | 1 of 2 | 2 | 1: 0; 2: 2, lowest 400 (200) |"]
    assert not any(line.startswith("| B") for line in lines)
    assert sweep_report.dips_lines("E", ["B"], runs, 400) == []

def report_row(text, variant):
    (row,) = [line for line in text.splitlines()  # the returns table: "| variant | n (seeds) | ..."
              if line.startswith(f"| {variant} |") and re.match(r"\| [^|]+ \| \d+ \([\d,]*\) \|", line)]
    return [c.strip() for c in row.strip("|").split("|")]


def test_the_verdict_counts_agree_with_their_verbs():
    """'1 holds' but '0 hold' and '2 hold': the summary's counts read as English at any count."""
    assert [sweep_report.counted(n, "hold") for n in (0, 1, 2)] == ["0 hold", "1 holds", "2 hold"]
    wording = "do not hold (the opposite is significant)"
    assert sweep_report.counted(1, wording) == "1 does not hold (the opposite is significant)"
    assert sweep_report.counted(1, "are undecided") == "1 is undecided"
    assert sweep_report.counted(3, "are undecided") == "3 are undecided"
    assert [sweep_report.orderings(n) for n in (1, 6)] == ["1 ordering", "6 orderings"]


def test_each_machine_is_named_once_and_the_variants_point_at_it():
    """Machine strings hold commas, so a page names each machine once, numbered, and says which ran each variant."""
    a, b = "2 CPU cores (`nproc`), AMD EPYC, Linux x1", "2 CPU cores (`nproc`), AMD EPYC, Linux x2"
    grid = SimpleNamespace(total_timesteps=1000, common_flags=(), variants=("SAC", "DouBel"))

    def runs(sac, doubel):
        made = {"SAC": sac, "DouBel": doubel}
        return {("E", v): [({"seed": k}, {"commit": "abc", "machine": m, "wall_s": 60.0}, {})
                           for k, m in enumerate(made[v], 1)] for v in made}
    where = sweep_report.grid_runs_lines(grid, runs([a, b], [b]))[1]
    assert where.startswith(f"- machines: (1) {a}; (2) {b}; by variant: SAC on (1) and (2), DouBel on (2); "), where
    assert "not a speed comparison between variants" in where
    assert f"(2) {b}; every variant ran on each; " in sweep_report.grid_runs_lines(grid, runs([a, b], [b, a]))[1]
    assert sweep_report.grid_runs_lines(grid, runs([a], [a]))[1] == f"- machine(s): {a}; one torch thread per run"


def test_report_numbers_match_an_independent_computation(tmp_path):
    raw = tmp_path / "raw"
    finals = {"SAC": [2000.0, 2500.0, 1500.0], "SAC (T10)": [300.0, 200.0, 350.0], "DouBel": [2100.0, 2600.0, 1700.0]}
    for variant, values in finals.items():
        for seed, final in enumerate(values, 1):
            # SAC (T10): an early transient at 25K steps, then 10^(3 + seed % 2) from 50K on (the second half)
            be = [1e9] + [10.0 ** (3 + seed % 2)] * 3 if variant == "SAC (T10)" else [1.0 + 0.1 * seed] * 4
            fake_run(raw, "walker-must", variant, seed, [50.0, final / 3, final / 2, 0.9 * final, final], be)
    fake_run(raw, "walker-must", "DouBel (NB)", 1, [50.0, 70.0], [1.0], total=40_000)  # started, not finished
    fake_run(raw, "lam-sweep", "DouBel (H3) --lam 0.01", 1, [50.0, 900.0], [1.0])
    fake_run(raw, "hopper-should", "SAC", 1, [50.0, 70.0], [1.0], total=40_000)  # a grid with no finished run
    # SAC seed 1 was restarted afresh under blob bbb (aaa's partial run deleted), then resumed under ccc
    (job,) = [j for j in sweep_grids.list_jobs("walker-must", sweep_grids.GRIDS["walker-must"], raw)
              if j["variant"] == "SAC" and j["seed"] == 1]
    attempts = [{"resumed": r, "script_blob": b * 14, "script_last_commit": b[0] * 7, "wall_s": 60.0}
                for r, b in ((False, "aaa"), (False, "bbb"), (True, "ccc"))]
    result = json.loads((Path(job["folder"]) / "result.json").read_text())
    (Path(job["folder"]) / "result.json").write_text(json.dumps(dict(result, attempts=attempts)))
    (job,) = [j for j in sweep_grids.list_jobs("walker-must", sweep_grids.GRIDS["walker-must"], raw)
              if j["variant"] == "DouBel (NB)" and j["seed"] == 1]
    (Path(job["folder"]) / "result.json").unlink()
    (Path(job["folder"]) / "attempts.json").write_text(json.dumps([{"resumed": False, "wall_s": 600.0, "rc": 143}]))
    (job,) = sweep_grids.list_jobs("hopper-should", sweep_grids.GRIDS["hopper-should"], raw)[:1]
    (Path(job["folder"]) / "result.json").unlink()
    out = tmp_path / "se.md"
    p = run_sweep("--grid", "walker-must", "--only-report", "--raw-dir", raw, "--out-md", out)
    assert p.returncode == 0, p.stderr
    text = out.read_text()
    assert "PARTIAL: 9 of 25 runs finished" in text and "`abc1234`" in text
    # only the grids with a finished run: the runner commits finished runs only, so a clone rebuilds the same page
    assert "## Grid `lam-sweep`" in text and "## Grid `hopper-should`" not in text
    assert ("- DouBel (NB) Walker2d-v4 seed 1: logged up to step 40,000 of 100,000 after 10 min; last evaluation 70 "
            "at step 40,000 (1 attempt(s))") in text
    assert report_row(text, "DouBel (NB)")[1] == "0 ()"  # an unfinished run is no result
    for variant, values in finals.items():
        row = report_row(text, variant)
        x = np.array(values)
        half = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
        assert row[1] == "3 (1,2,3)" and row[2] == "100,000"
        assert row[3] == f"{x.mean():.0f} ± {half:.0f}"
        assert row[4] == f"{stats.trim_mean(x, 0.25):.0f} (n<5: no CI)"  # IQM of 3 values: their mean
        assert row[5] == ", ".join(f"{s}: {v:.0f}" for s, v in enumerate(values, 1))
    assert report_row(text, "SAC")[6] == "2608 ± 449" and report_row(text, "DouBel")[6] == "3684 ± 160"
    assert report_row(text, "SAC (T10)")[6] == "381 ± 191" and report_row(text, "SAC + BC (T10)")[1] == "0 ()"
    claims = {line.split(":")[0]: line for line in text.splitlines() if line.startswith("- ") and "Paper:" in line}
    assert "**holds**" in claims["- DouBel > SAC (T10) (final return)"]
    assert "undecided" in claims["- DouBel > SAC (final return)"]
    assert "**holds**" in claims["- SAC (T10) Bellman error > DouBel's"]
    assert "**does not hold**" not in text
    assert "overlap" not in claims["- DouBel > SAC (final return)"]  # Walker2d: 3684 ± 160 vs 2608 ± 449
    # the second look: each run's mean of its evaluations at 80K and 100K (0.9 final and final), Welch's CI
    a, b = 0.95 * np.array(finals["DouBel"]), 0.95 * np.array(finals["SAC"])
    va, vb = a.var(ddof=1) / 3, b.var(ddof=1) / 3
    half = stats.t.ppf(0.975, (va + vb) ** 2 / (va**2 / 2 + vb**2 / 2)) * math.sqrt(va + vb)
    d = a.mean() - b.mean()
    assert (f"last fifth of the run (each run's mean of its evaluations from step 80,000 on): undecided, DouBel "
            f"{a.mean():.0f} ± {stats.t.ppf(0.975, 2) * a.std(ddof=1) / math.sqrt(3):.0f} (n=3) vs SAC {b.mean():.0f}"
            ) in claims["- DouBel > SAC (final return)"]
    assert f"difference {d:.0f} [{d - half:.0f}, {d + half:.0f}]. Paper:" in claims["- DouBel > SAC (final return)"]
    assert "each run's mean over its evaluations from 80% of the budget on, 2 per run (median), instead of" in text
    # every variant's Bellman error (seed k of SAC (T10): 1e9 at 25K, 10^(3 + k % 2) after); script and flags
    per_seed = "1: 1e+04, 2: 1e+03, 3: 1e+04"
    peaks = "1: 1e+09 (25,000), 2: 1e+09 (25,000), 3: 1e+09 (25,000)"
    assert f"| SAC (T10) | 3 | {10 ** (11 / 3):.3g} | {per_seed} | {per_seed} | {peaks} |" in text
    assert "(steps >= 50,000 of a 100,000-step run)" in text
    assert "| SAC (T10) | `sac.py --target-every 10` |" in text
    assert "| DouBel | Walker2d-v4 | 2 | 2600 | 1 (0) | - (-) | 1.0 |" in text  # provenance: a run without attempts
    assert f"| SAC | Walker2d-v4 | 1 | 2000 | 3 (1) | `{'b' * 7}`, `{'c' * 7}` ✱ (bbbbbbb, ccccccc) | 2.0 |" in text
    assert "Resumed under a newer script version: SAC Walker2d-v4 seed 1." in text
    assert ("**In short** (Walker2d-v4; finished runs per variant: SAC 3, SAC (T10) 3, DouBel 3, DouBel (NB) 0, SAC + "
            "BC (T10) 0). Of the 6 orderings tested below, on the final return (Table 2's statistic)"
            " and the Bellman error: 3 hold (DouBel > SAC (T10), SAC > SAC (T10), SAC (T10)'s Bellman error > "
            "DouBel's); 0 do not hold (the opposite is significant); 1 is undecided (DouBel > SAC); 2 cannot be "
            "tested yet, with fewer than 2 runs on a side (DouBel (NB) > SAC, DouBel > SAC + BC (T10)). Mean final "
            f"return as a share of the paper's Table 2 mean at 500K steps: SAC {100 * 2000 / 2608:.0f}%, SAC (T10) "
            f"{100 * 850 / 3 / 381:.0f}%, DouBel {100 * 6400 / 3 / 3684:.0f}% (at 100,000 steps, 20% of") in text
    # the summary sits under its environment's heading, above the table
    assert re.search(r"### Walker2d-v4: final deterministic evaluation return\n\n\*\*In short\*\* \(Walker2d-v4;", text)
    # a grid whose variants the paper orders nowhere (the lam sweep) gets no "0 orderings" sentence
    assert "**In short** (Walker2d-v4; finished runs per variant: DouBel (H3) --lam 0.01 1, " in text
    assert "Of the 0 orderings" not in text
    # ... but App. A.3's 0.05 > 0.1 and our reading of its two ends, on the return only, untestable with one run
    assert ("Of the 3 orderings tested below, on the final return: 0 hold; 0 do not hold (the "
            "opposite is significant); 0 are undecided; 3 cannot be tested yet, with fewer than 2 runs on a side "
            "(DouBel (H3) --lam 0.05 > DouBel (H3) --lam 0.1, DouBel (H3) --lam 0.1 > DouBel (H3) --lam 0.01, "
            "DouBel (H3) --lam 0.1 > DouBel (H3) --lam 0.5)") in text
    assert "Paper: our reading of App. A.3 / Fig. 8, which states no final-return ordering here: with lam 0.01" in text
    assert "- DouBel (H3) --lam 0.1 > DouBel (H3) --lam 0.5 (final return): undecided (fewer than 2 runs" in text
    assert ("DouBel (H3) --lam 0.1 (no finished run) vs DouBel (H3) --lam 0.01 900 (n=1). Over the last fifth of "
            "the run (each run's mean of its evaluations from step 80,000 on): undecided, DouBel (H3) --lam 0.1 (no "
            "finished run) vs DouBel (H3) --lam 0.01 900 (n=1). Paper: our reading of App. A.3") in text
    for png in ("se_walker-must_Walker2d-v4_returns.png", "se_walker-must_Walker2d-v4_bellman.png"):
        assert (tmp_path / png).stat().st_size > 5000


def test_a_claimed_ordering_says_where_the_papers_own_difference_is_not_significant():
    def returns(env):
        labels = ("SAC", "SAC (T10)", "DouBel", "DouBel (NB)")
        return {(a, b): ev for a, b, what, ev in sweep_report.claims_for(env, labels) if what == "return"}

    # Ant: SAC 3323 ± 334 > DouBel 2978 ± 408: 345 apart, half-width hypot(334, 408) = 527: not significant
    ant = returns("Ant-v4")
    assert ant["SAC", "DouBel"].endswith("SAC 3323 ± 334 vs DouBel 2978 ± 408; the paper's own difference, 345 ± 527 "
                                         "(from its two CIs), is not significant")
    assert "significant" not in ant["SAC", "SAC (T10)"]  # 3521 apart
    # Hopper: SAC 2778 ± 248 > DouBel 2387 ± 300: 391 apart, hypot(248, 300) = 389: just significant (the two CIs
    # overlap, a stricter test); every Hopper pair is
    hopper = returns("Hopper-v4")
    assert set(hopper) == {("SAC", "DouBel"), ("DouBel", "SAC (T10)"), ("SAC", "DouBel (NB)"), ("SAC", "SAC (T10)")}
    assert not any("significant" in ev for ev in hopper.values())


def dqn_run(seed, q_values, returns, bellman, diverged=False):
    """An in-memory finished run as the report reads it: (job, result.json, scalars)."""
    steps = range(1000, 1000 * (len(q_values) + 1), 1000)
    scalars = {"losses/qf_values": list(zip(steps, q_values)), "losses/bellman_error": list(zip(steps, bellman)),
               "charts/episodic_return": list(zip(steps, returns))}
    return {"seed": seed}, {"diverged": diverged}, scalars


def test_the_dqn_page_counts_the_runs_whose_values_ran_away_and_says_so_in_its_paragraph():
    """A run ran away when its batch mean of Q(s,a) climbed above RUNAWAY x the best return any run on the
    environment recorded (here 10): 25 (2.5x) is counted, 15 (1.5x) is not, nor a transient below the line."""
    assert sweep_report.RUNAWAY == 2
    runs = {("E", "DQN"): [dqn_run(1, [5.0, 25.0, 8.0], [3.0, 10.0, 4.0], [1.0, 1.0, 1.0]),
                           dqn_run(2, [5.0, 15.0, 8.0], [2.0, 6.0, 7.0], [1.0, 1.0, 1.0])],
            ("E", "DQN + DouBel"): [dqn_run(1, [5.0, 6.0, 7.0], [1.0, 2.0, 3.0], [0.1, 0.1, 0.1]),
                                    dqn_run(2, [5.0, 6.0, 19.0], [1.0, 2.0, 3.0], [0.1, 0.1, 0.1])]}
    lines, counts = sweep_report.value_table("E", ["DQN", "DQN + DouBel"], runs)
    assert counts == {"DQN": ([1], 2), "DQN + DouBel": ([], 2)}
    rows = [line for line in lines if line.startswith("| DQN")]
    assert rows[0] == "| DQN | 2 | 1 (1) | 1: 25 (2,000; 2.5x), 2: 15 (2,000; 1.5x) | 1: 8, 2: 8 |", rows
    assert "best undiscounted episode return any run on E recorded, **10**" in lines[0]
    grid = SimpleNamespace(envs=("E",), variants=("DQN", "DQN + DouBel"))
    facts = {"E": {"verdicts": [("DQN + DouBel > DQN", (1.0, -2.0, 4.0))], "values": counts}}
    (text, _) = sweep_report.dqn_findings(grid, runs, facts)
    assert "Of the paper's 1 ordering over the environments, on the final return: 1 is undecided." in text
    assert "DQN 1, DQN + DouBel 0.1: it falls at every step as lam grows" in text
    assert "No run's values became non-finite" in text
    assert "ran away (above 2x the best return recorded) in 1 of 4 runs: DQN 1 of 2, DQN + DouBel 0 of 2" in text
    assert "holds here only in the sense that no value became non-finite." in text  # no DouBel run ran away
    runs["E", "DQN"][1] = dqn_run(2, [5.0, 15.0, 8.0], [2.0, 6.0, 7.0], [1.0, 1.0, 1.0], diverged=True)
    (text, _) = sweep_report.dqn_findings(grid, runs, facts)
    assert "1 run(s) diverged to a non-finite value (exit code 3)." in text and "holds here only" not in text


FAKE_SCRIPT = """
import os, signal, sys, time
if "--help" in sys.argv:
    print("--resume PATH   continue the run in PATH from its checkpoint.pt")
    sys.exit(0)
if "--resume" in sys.argv:
    assert os.path.exists(os.path.join(sys.argv[sys.argv.index("--resume") + 1], "checkpoint.pt"))
    sys.exit(0)
os.makedirs("runs/r", exist_ok=True)
def on_term(*_):
    open("runs/r/checkpoint.pt", "w").write("state")
    sys.exit(143)
signal.signal(signal.SIGTERM, on_term)
open("started", "w").write(str(os.getpid()))
while True:
    time.sleep(0.05)
"""


def fake_job(tmp_path):
    """A job (and its folder) whose script is FAKE_SCRIPT."""
    script = tmp_path / "fake.py"
    script.write_text(FAKE_SCRIPT)
    folder = tmp_path / "raw" / "seed1"
    return folder, {"grid": "g", "variant": "V", "env": "E", "seed": 1, "script": str(script), "argv": ["--seed", "1"],
                    "folder": str(folder)}


def test_submitit_checkpoint_stops_the_script_and_the_requeued_job_resumes(tmp_path):
    """What submitit does on preemption or time-out: call checkpoint() in the job, then run what it returns."""
    import submitit

    folder, job = fake_job(tmp_path)
    job_obj = sweep_runner.submitit_job_class()()
    assert isinstance(job_obj, submitit.helpers.Checkpointable)
    attempt = sweep_runner.Attempt(job)
    assert attempt.start() and not attempt.resumed
    job_obj.attempt = attempt  # as __call__ leaves it while the script runs
    deadline = time.time() + 60
    while not (folder / "started").exists() and time.time() < deadline:
        time.sleep(0.05)
    delayed = job_obj.checkpoint(job)  # preemption: SIGTERM to the script, which writes its checkpoint
    assert isinstance(delayed, submitit.helpers.DelayedSubmission) and delayed.args == (job,)
    assert attempt.proc.returncode == 143 and (folder / "runs" / "r" / "checkpoint.pt").exists()
    assert not (folder / "result.json").exists() and not (folder / "failed.json").exists()
    assert delayed.result() == "done"  # the requeued job
    result = json.loads((folder / "result.json").read_text())
    assert result["resumed"] is True and [a["resumed"] for a in result["attempts"]] == [False, True]
    assert result["attempts"][1]["cmd"][2:4] == ["--resume", "runs/r"] and result["attempts"][0]["rc"] == 143
    assert result["wall_s"] == round(sum(a["wall_s"] for a in result["attempts"]), 1)  # a resumed run: both parts
    assert not (folder / "runs" / "r" / "checkpoint.pt").exists()  # a finished run keeps no checkpoint


def test_a_script_that_failed_just_before_a_stop_is_failed_and_its_job_not_requeued(tmp_path):
    """The stop (the runner's Ctrl-C, SLURM's SIGUSR2 to the job) comes after the script failed on its own and before
    the runner saw it: the run is failed, not interrupted, and submitit does not requeue it (it would only resume
    a failing run)."""
    script = tmp_path / "fails.py"
    script.write_text("import sys; sys.exit(1)\n")
    folder = tmp_path / "raw" / "seed1"
    job = {"grid": "g", "variant": "V", "env": "E", "seed": 1, "script": str(script), "argv": [],
           "folder": str(folder)}
    job_obj = sweep_runner.submitit_job_class()()
    attempt = sweep_runner.Attempt(job)
    assert attempt.start()
    os.waitid(os.P_PID, attempt.proc.pid, os.WEXITED | os.WNOWAIT)  # it has exited; nobody has reaped it yet
    job_obj.attempt = attempt  # as __call__ leaves it while the script runs
    with pytest.raises(RuntimeError, match="rc 1; see .*failed.json"):
        job_obj.checkpoint(job)
    assert not attempt.stopping and (folder / "failed.json").exists()
    assert json.loads((folder / "attempts.json").read_text())[0]["rc"] == 1
    with pytest.raises(RuntimeError, match="rc 1"):  # a second signal (or one after __call__ saw it) neither
        job_obj.checkpoint(job)


def test_a_script_killed_by_sigkill_from_outside_is_a_failure(tmp_path):
    """SIGKILL from outside the runner is the out-of-memory killer: the run fails (failed.json, the runner's exit
    code 1), and the next invocation resumes it from its last periodic checkpoint: hours of steps are not thrown
    away."""
    folder, job = fake_job(tmp_path)
    attempt = sweep_runner.Attempt(job)
    assert attempt.start()
    deadline = time.time() + 60
    while not (folder / "started").exists() and time.time() < deadline:
        time.sleep(0.05)
    (folder / "runs" / "r" / "checkpoint.pt").write_text("state")  # the last periodic checkpoint before the kill
    os.kill(attempt.proc.pid, signal.SIGKILL)
    assert attempt.finish(attempt.proc.wait()) == "failed" and (folder / "failed.json").exists()
    assert json.loads((folder / "attempts.json").read_text())[0]["rc"] == -signal.SIGKILL
    cmd, resumed, reason = sweep_runner.prepare(job)
    assert resumed and cmd[2:4] == ["--resume", "runs/r"] and reason is None
    assert (folder / "runs" / "r" / "checkpoint.pt").read_text() == "state"


def test_an_attempt_whose_runner_was_killed_is_closed_with_its_last_write(tmp_path):
    """A runner killed with SIGKILL leaves an attempt without exit code; the next one closes it at the folder's last
    write, so the run's wall time still counts that part."""
    folder = tmp_path / "seed1"
    (folder / "runs" / "r").mkdir(parents=True)
    start = calendar.timegm(time.strptime("2026-12-15 01:00:00", "%Y-%m-%d %H:%M:%S"))
    (folder / "attempts.json").write_text(json.dumps([{"start": "2026-12-15 01:00:00 UTC", "resumed": False}]))
    events = folder / "runs" / "r" / "events.out.tfevents.1"
    events.write_text("x")
    os.utime(events, (start + 600, start + 600))
    (folder / "stdout.log").write_text("step=5000")
    os.utime(folder / "stdout.log", (start + 590, start + 590))
    os.utime(folder / "attempts.json", (start + 5000, start + 5000))  # the journal itself does not count
    attempts = sweep_runner.load_attempts(folder, sweep_runner.last_write(folder))
    assert attempts[0]["rc"] is None and attempts[0]["end_estimated"] is True
    assert attempts[0]["wall_s"] == 600.0 and attempts[0]["end"] == "2026-12-15 01:10:00 UTC"
    assert sweep_runner.run_wall_s(attempts + [{"resumed": True, "wall_s": 100.0}]) == 700.0
    assert "rc" not in sweep_runner.load_attempts(folder)[0]  # without a last write (reading only): left as it is
    # a folder that kept only its journal (a new checkout: its logs and checkpoint were git-ignored): the attempt is
    # closed as lost, with no wall time, and a result's start is that of the attempt its steps come from
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "attempts.json").write_text(json.dumps([{"start": "2026-12-15 01:00:00 UTC", "resumed": False}]))
    assert sweep_runner.last_write(bare) is None
    lost = sweep_runner.load_attempts(bare, None, close=True)
    assert lost[0]["lost"] is True and lost[0]["end"] is None and lost[0]["wall_s"] == 0.0
    redo = [{"start": "2026-12-20 10:00:00 UTC", "resumed": False, "wall_s": 50.0}]
    assert sweep_runner.made_attempts(lost + redo) == redo and sweep_runner.run_wall_s(lost + redo) == 50.0


@pytest.mark.slow
def test_the_committed_study_page_is_what_its_committed_runs_give(tmp_path):
    """Every table row, ordering and summary of benchmarks/results/sample_efficiency.md, recomputed from the TensorBoard
    logs committed under benchmarks/results/sweep_raw: a hand edit, a stale page, or a change of the report whose page
    was not rewritten (`--only-report` with the page's own flags) fails here."""
    results = ROOT / "benchmarks" / "results"
    p = run_sweep("--grid", "walker-must", "--only-report", "--raw-dir", results / "sweep_raw", "--out-md",
                  tmp_path / "sample_efficiency.md")
    assert p.returncode == 0, p.stderr

    def numbers(text):
        return [line for line in text.splitlines()
                if line.startswith(("| ", "**In short**", "**PARTIAL", "All ")) or "Paper:" in line]

    committed = numbers((results / "sample_efficiency.md").read_text())
    assert len(committed) >= 10
    assert numbers((tmp_path / "sample_efficiency.md").read_text()) == committed


def test_attempts_in_a_dirty_checkout_are_checked_against_their_commits_script():
    def git(*a):
        return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()

    head, blob = git("rev-parse", "--short", "HEAD"), git("rev-parse", "HEAD:sac.py")
    results = [{"script": "sac.py", "variant": "SAC", "seed": 1, "attempts": [{"commit": f"{head}+dirty",
                                                                                "script_blob": blob}]},
               {"script": "sac.py", "variant": "SAC", "seed": 2, "attempts": [{"commit": f"{head}+dirty",
                                                                                "script_blob": "0" * 40}]},
               {"script": "sac.py", "variant": "SAC", "seed": 3, "attempts": [{"commit": "0000000+dirty",
                                                                                "script_blob": blob},
                                                                               {"commit": head, "script_blob": blob,
                                                                                "resumed": True}]},
               # an attempt whose steps were deleted (a later one started afresh) is not what the run holds
               {"script": "sac.py", "variant": "SAC", "seed": 4, "attempts": [{"commit": f"{head}+dirty",
                                                                                "script_blob": "0" * 40},
                                                                               {"commit": head, "script_blob": blob}]}]
    assert sweep_report.dirty_scripts_line(results).endswith(
        "is that commit's version in 1 of 3 such attempts; it differs in SAC seed 2; 1 not checkable here (commit or "
        "blob missing))")


def test_commit_takes_the_run_and_any_finished_run_left_uncommitted(tmp_path, monkeypatch):
    """A runner stopped between a run's result.json and its commit leaves a run the page counts and git lacks; the
    next commit takes it too, so a clone rebuilds the committed page."""
    def git(*a):
        return subprocess.run(["git", *a], cwd=tmp_path, capture_output=True, text=True, check=True).stdout

    git("init", "-q")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "--allow-empty", "-m", "root")
    monkeypatch.setenv("GIT_AUTHOR_NAME", "t")
    monkeypatch.setenv("GIT_AUTHOR_EMAIL", "t@t")
    monkeypatch.setenv("GIT_COMMITTER_NAME", "t")
    monkeypatch.setenv("GIT_COMMITTER_EMAIL", "t@t")
    monkeypatch.setattr(sweep_runner, "ROOT", tmp_path)
    raw = tmp_path / "raw"
    folders = [raw / "g" / "V" / "E" / f"seed{k}" for k in (1, 2, 3)]
    for folder in folders:
        (folder / "runs" / "r").mkdir(parents=True)
        (folder / "attempts.json").write_text("[]")
        (folder / "runs" / "r" / "events.out.tfevents.1").write_text("e")
        (folder / "runs" / "r" / "checkpoint.pt").write_text("big")
    for folder in folders[:2]:
        (folder / "result.json").write_text("{}")  # seed 3 is still running
    (tmp_path / "page.md").write_text("page")
    monkeypatch.chdir(tmp_path)  # a relative --raw-dir, as the study's, and the job's folder absolute, as the runner's
    args = SimpleNamespace(raw_dir="raw", out_md="page.md")
    sweep_runner.commit_run(args, {"folder": str(folders[0]), "grid": "g", "variant": "V", "env": "E", "seed": 1})
    assert sorted(git("ls-files").split()) == sorted(
        ["page.md"] + [f"raw/g/V/E/seed{k}/{f}" for k in (1, 2)
                       for f in ("attempts.json", "result.json", "runs/r/events.out.tfevents.1")])
    assert "(and 1 finished run(s) not committed before)" in git("log", "-1", "--format=%s")
