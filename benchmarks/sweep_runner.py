"""The sweep's runner: a job's state on disk (done, stale, resumable), one attempt at a job (Attempt: lock, start,
record result.json / failed.json with the run's provenance), the launchers (local: a pool of subprocesses;
submitit-local and slurm: submitit job arrays) and the git commit of a finished run. How a run is resumed or
redone: the docstring of benchmarks/sweep.py."""

import calendar
import fcntl
import getpass
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from common import fail, provenance, shown_path
from sweep_grids import GRID_FLAGS

ROOT = Path(__file__).resolve().parent.parent
TIME_FORMAT = "%Y-%m-%d %H:%M:%S UTC"  # the attempts' start and end dates

# The training scripts' exit code for a run whose values stopped being finite: the run is over, and that is its
# result (SAC (T10) blowing up is what the paper reports), so it is recorded as finished, with "diverged": true.
DIVERGED = 3
# A script stopped by a signal: it exits 128 + the signal after writing its checkpoint (SIGINT, SIGTERM, SIGUSR2:
# the training scripts' stop signals), or one of them killed it (its last periodic checkpoint stays). Not SIGKILL:
# from outside the runner that is the out-of-memory killer, and resuming would only meet it again.
STOPPED = {128 + s for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2)} | {
    -s for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR2)}
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR2)  # USR2: a local sweep inside an sbatch job
INTERRUPT_WAIT_S = 120  # submitit: how long a job whose script a signal stopped waits for its own requeue signal


def job_done(job):
    return (Path(job["folder"]) / "result.json").exists()


def shown_cmd(cmd):
    """[interpreter, script, flags...] as the records keep it: `python <script from the repository root> flags...`;
    the interpreter's version is in the record's "python"."""
    return ["python", shown_path(cmd[1], outside="path"), *cmd[2:]]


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


def load_attempts(folder, last_write=None, close=False):
    """The job's attempts so far. One that never got an exit code (its runner was killed) is closed here: its end
    is the folder's last write before this attempt (`end_estimated`), so its wall time still counts. With `close`
    and no last write (the folder kept its journal and nothing else: no log, events file or checkpoint, as in a
    checkout that carried over only the files git does not ignore), it is closed as `lost`: none of its steps is in
    the run, which starts again from scratch."""
    p = Path(folder) / "attempts.json"
    attempts = json.loads(p.read_text()) if p.exists() else []
    for a in attempts:
        if "rc" in a:
            continue
        if last_write is not None:
            start = calendar.timegm(time.strptime(a["start"], TIME_FORMAT))
            a.update(rc=None, end=time.strftime(TIME_FORMAT, time.gmtime(last_write)),
                     wall_s=round(max(0.0, last_write - start), 1), end_estimated=True)
        elif close:
            a.update(rc=None, end=None, wall_s=0.0, lost=True)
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
        holder = run_in_use(self.folder)
        if holder:  # e.g. a person's --resume of this run: the script allows one writer per run folder
            print(f"skips {self.job['variant']} {self.job['env']} seed {self.job['seed']}: its run folder is in use "
                  f"by process {holder}", flush=True)
            self.release()
            return False
        written = last_write(self.folder)  # before prepare(), which may delete a half run
        self.cmd, self.resumed = prepare(self.job)
        self.attempts = load_attempts(self.folder, written, close=True)
        self.record = {"cmd": shown_cmd(self.cmd), "cwd": shown_path(self.folder, outside="path"),
                       "resumed": self.resumed, "start": time.strftime(TIME_FORMAT, time.gmtime()),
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
        self.record.update(rc=rc, end=time.strftime(TIME_FORMAT, time.gmtime()), wall_s=round(wall, 1))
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
                      "command": " ".join(shown_cmd(self.cmd)), "commands": [a["cmd"] for a in self.attempts],
                      "rc": rc, "diverged": rc == DIVERGED, "resumed": any(a["resumed"] for a in self.attempts),
                      "start": made_attempts(self.attempts)[0]["start"], "end": self.record["end"],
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
        write_json(self.folder / "failed.json", {"command": " ".join(shown_cmd(self.cmd)), "rc": rc,
                                                 "stderr_tail": lines, "end": self.record["end"],
                                                 "wall_s": round(wall, 1)})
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


def run_in_use(folder):
    """The pid held in the lock of a run folder inside the job folder, if a live process holds that lock (the
    training scripts hold runs/<run>/.lock for their lifetime), else None."""
    for path in sorted(Path(folder).glob("runs/*/.lock")):
        with open(path) as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return f.read().strip() or "?"
            fcntl.flock(f, fcntl.LOCK_UN)
    return None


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


class Stop(Exception):
    pass


def ready_job(args, pending, warned):
    """The first pending job whose script is ready (committed, or there with --allow-dirty), or None; a script that
    is not is named once (warned: the scripts named so far)."""
    for job in pending:
        state = "ok" if args.allow_dirty and (ROOT / job["script"]).exists() else script_state(job["script"])
        if state == "ok":
            return job
        if job["script"] not in warned:
            warned.add(job["script"])
            print(f"waiting: {job['script']} is {state}; its runs come when it is committed", flush=True)
    return None


def fill_slots(args, pending, running, warned):
    """Start ready jobs, in order, until --workers scripts run (moved from pending to running). Returns whether any
    started."""
    started = False
    while len(running) < args.workers:
        nxt = ready_job(args, pending, warned)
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
            print(f"{how} {nxt['variant']} {nxt['env']} seed {nxt['seed']}: {' '.join(attempt.cmd)}", flush=True)
            started = True
    return started


def reap(running, on_done, outcomes):
    """Record every running script that has exited (removed from running; outcomes counts each outcome)."""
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
        outcomes[outcome] += 1  # "interrupted": a signal from outside the runner stopped the script
        if outcome == "done":
            on_done(attempt.job)


def stop_running(running, signum):
    """The runner got a stop signal: SIGTERM to every running script (each writes its checkpoint), record them,
    and exit 128 + the signal."""
    for s in STOP_SIGNALS:  # a second Ctrl-C must not cut the clean stop short (the scripts do not see it)
        signal.signal(s, signal.SIG_IGN)
    print(f"sweep.py: stopping: SIGTERM to {len(running)} running script(s), which keep their logs", flush=True)
    for attempt in running:
        rc = attempt.terminate()
        report_line(attempt.job, attempt.finish(rc if rc is not None else -15), attempt)
    raise SystemExit(128 + signum) from None


def run_local(args, jobs, on_done):
    """--workers scripts at a time, in the jobs' order; jobs whose script is not ready (missing or uncommitted) are
    passed over and tried again each time a slot frees (waiting up to --wait-scripts-min when nothing else is left).
    Returns (finished, failed, skipped, stopped from outside) counts."""
    pending = [j for j in jobs if not job_done(j)]
    running, outcomes = [], Counter()

    def stop(signum, frame):
        raise Stop(signum)

    old = {s: signal.signal(s, stop) for s in STOP_SIGNALS}
    waited_since, warned = None, set()
    try:
        while pending or running:
            started = fill_slots(args, pending, running, warned)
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
            reap(running, on_done, outcomes)
    except Stop as e:
        stop_running(running, e.args[0])
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return outcomes["done"], outcomes["failed"], len(pending), outcomes["interrupted"]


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
    # the job processes unpickle SweepJob (this module) and functions of benchmarks/common.py: put benchmarks/ on
    # their path (sbatch and the local executor pass the environment on)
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


def commit_report(args):
    """Commit the report and its PNGs alone (written at the end of an invocation that found it missing or stale)."""
    out = Path(args.out_md)
    paths = [os.path.relpath(f.resolve(), ROOT) for f in (out, *sorted(out.parent.glob(f"{out.stem}_*.png")))
             if f.exists()]
    if not paths or any(p.startswith("..") for p in paths):
        return
    msg = f"sweep: {out.name} rewritten (it was missing or older than its runs)"
    p = git("add", "-f", "--", *paths)
    if p.returncode == 0:
        p = git("commit", "-q", "-m", msg, "--", *paths)
    print(f"committed: {msg}" if p.returncode == 0 else f"sweep.py: git commit failed: {p.stderr.strip()}",
          flush=True)
