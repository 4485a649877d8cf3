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
# from outside the runner that is the out-of-memory killer, a failure (failed.json, the runner's exit code 1); the
# next invocation resumes it from its last periodic checkpoint all the same, like any failed run that has one.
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
    try:
        attempts = json.loads(p.read_bytes()) if p.exists() else []
    except (OSError, ValueError, RecursionError):  # check_records says what is wrong with it
        return None
    first = attempts[0] if isinstance(attempts, list) and attempts else {}
    first = first.get("cmd") if isinstance(first, dict) else None
    if not (first and isinstance(first, list) and all(isinstance(c, str) for c in first)):
        return None  # nothing to compare with (a journal written by hand, or by an older runner)
    argv = first[2:]
    if argv[:1] == ["--resume"]:  # a first attempt that resumed (its journal was lost): compare what follows
        argv = argv[2:]
    return None if argv == job["argv"] else " ".join(first[1:])


RECORDS = {"result.json": "fix it, or remove it and the job runs again",
           "attempts.json": "fix it, or remove it (the job's journal of attempts; its run stays)",
           "failed.json": "remove it (it only reports the last failure)"}
ATTEMPT_KEYS = {"resumed": ((bool,), "true or false"), "rc": ((int, type(None)), "an integer or null"),
                "wall_s": ((int, float), "a number"), "start": ((str, type(None)), "a date or null"),
                "commit": ((str,), "a string"), "script_blob": ((str,), "a string"),
                "script_last_commit": ((str,), "a string"), "machine": ((str,), "a string"),
                "checkpoint_refused": ((str,), "a string")}
RESULT_KEYS = {"wall_s": ((int, float), "a number"), "commit": ((str,), "a string"), "diverged": ((bool,), "true or "
               "false"), "diverged_line": ((str,), "a string"), "script": ((str,), "a string")}


def typed(record, keys):
    """'"KEY" VALUE, not TYPE' for the first key of the record (a dict) not of its type, or None (a missing key is
    no concern here)."""
    for key, (kinds, what) in keys.items():
        if key in record and type(record[key]) not in kinds:
            return f'"{key}" {json.dumps(record[key])[:40]}, not {what}'
    return None


def attempts_problem(attempts, journal=True):
    """Why a list of attempts (attempts.json, the journal; result.json's "attempts", all ended) is not what the
    runner and the report read, or None."""
    if not isinstance(attempts, list):
        return f"holds {type(attempts).__name__}, not a list of attempts"
    for i, a in enumerate(attempts, 1):
        if not isinstance(a, dict):
            return f"has attempt {i} as {type(a).__name__}, not an object"
        why = typed(a, ATTEMPT_KEYS)
        cmd, blobs = a.get("cmd", []), a.get("module_blobs") or {}
        if why is None and not (isinstance(cmd, list) and all(isinstance(c, str) for c in cmd)):
            why = '"cmd" not a list of strings'
        if why is None and not (isinstance(blobs, dict) and all(isinstance(b, str) for b in blobs.values())):
            why = '"module_blobs" not an object of strings'
        if why is None and journal and "rc" not in a:  # running, or its runner was killed: closed from its start
            try:
                time.strptime(a.get("start"), TIME_FORMAT)
            except (TypeError, ValueError):
                why = f'no "rc" and no "start" date ({TIME_FORMAT})'
        if why:
            return f"has attempt {i} with {why}"
    return None


def result_problem(result):
    """Why result.json's content is not what the report reads (its "machine", its wall time), or None."""
    if not isinstance(result, dict):
        return f"holds {type(result).__name__}, not an object"
    if not isinstance(result.get("machine"), str):
        return 'has no "machine" string'
    if "attempts" in result:
        why = attempts_problem(result["attempts"], journal=False)
        if why:
            return f'has "attempts" that {why}'
    elif type(result.get("wall_s")) not in (int, float):
        return 'has neither "attempts" nor a "wall_s" number'
    why = typed(result, RESULT_KEYS)
    return why and f"has {why}"


def record_problem(path):
    """Why a job folder's record (result.json, attempts.json, failed.json) cannot be read as the runner and the report
    read it, or None (also when it does not exist)."""
    if not os.path.lexists(path):
        return None
    if not path.is_file():
        return ("is a folder, not a file" if path.is_dir() else "is a link to nothing" if path.is_symlink() else
                "is not a regular file")
    if path.name == "failed.json":  # never read: it reports the last failure to people
        return None
    try:
        content = json.loads(path.read_bytes())
    except OSError as e:
        return f"cannot be read ({e.strerror})"
    except (ValueError, RecursionError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        return f"is not JSON (truncated or corrupt? {type(e).__name__})"
    return (result_problem if path.name == "result.json" else attempts_problem)(content)


def folder_problem(folder):
    """Why the job folder cannot be made or written (the runner writes in it and its lock beside it), or None."""
    p = folder
    while not os.path.lexists(p):
        p = p.parent
    if not p.is_dir():
        return (f"{folder} is not a folder: remove it" if p == folder else
                f"cannot make {folder}: {p} is not a folder; remove it") + " or pass another --raw-dir"
    for d in (p, p.parent) if p == folder else (p,):
        if not os.access(d, os.W_OK | os.X_OK):
            return f"cannot write in {d} (for {folder}): make it writable or pass another --raw-dir"
    return None


def check_records(jobs, writes=True):
    """Every record of the jobs' folders as the runner and the report read it (JSON of the right shape, files not
    folders), and with writes every entry the runner writes (the folder, its lock, stdout.log and stderr.log, a
    record's temporary file), before any job starts and before anything is written: a bad one is one line naming
    the file and what to do, and exit 2."""
    for job in jobs:
        folder = Path(job["folder"])
        for name, remedy in RECORDS.items():
            why = record_problem(folder / name)
            if why:
                fail(f"{folder / name} {why}: {remedy}")
        if not writes:
            continue
        lock = folder.parent / f".{folder.name}.lock"
        if os.path.lexists(lock) and (lock.is_symlink() or not lock.is_file()):
            fail(f"{lock}, the runner's lock of {folder.name}, is {'a link' if lock.is_symlink() else 'not a file'}: "
                 "remove it")
        if job_done(job):
            continue
        why = folder_problem(folder)
        if why:
            fail(why)
        for name in ("stdout.log", "stderr.log"):
            log = folder / name
            if os.path.lexists(log) and (log.is_symlink() or not log.is_file()):
                fail(f"{log} is {'a link' if log.is_symlink() else 'not a file'} (the runner appends to it and "
                     "writes through no link): remove it")
        for path in (folder / f"{n}.tmp" for n in RECORDS):  # write_json removes a file or a link there
            if path.is_dir() and not path.is_symlink():
                fail(f"{path} is a folder, where the runner writes a file: remove it")
        for path in sorted(folder.glob("runs/*/.lock")) + sorted(folder.glob("runs/*/*.tmp")):  # the script's
            if path.is_symlink() or path.is_dir():
                fail(f"{path} is {'a link' if path.is_symlink() else 'a folder'}, where the script writes a file: "
                     "remove it")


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


MODULES = ("runkit.py",)  # the repository's modules a script may import: what ran is the script and these


def script_identity(script):
    """The git blob hashes of the script as it is on disk now and of each module of MODULES it imports (what exactly
    ran: the training scripts import runkit.py), and the script's last commit."""
    path = ROOT / script
    blob = lambda p: subprocess.run(["git", "hash-object", str(p)], cwd=ROOT, capture_output=True,
                                    text=True).stdout.strip()
    last = subprocess.run(["git", "log", "-1", "--format=%h", "--", script], cwd=ROOT, capture_output=True,
                          text=True).stdout.strip()
    try:
        text = path.read_text(errors="replace")
    except OSError:
        text = ""
    imported = [m for m in MODULES if (ROOT / m).is_file() and any(
        line.startswith((f"from {m[:-3]} import ", f"import {m[:-3]}")) for line in text.splitlines())]
    return {"script_blob": blob(path), "module_blobs": {m: blob(ROOT / m) for m in imported},
            "script_last_commit": last or "?"}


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


NEW_FILE = os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC  # never through a link someone planted there


def write_json(path, obj):
    """Atomic: a temporary file renamed over the target, so a kill never leaves half a JSON. The temporary file is
    made anew (an entry already at its name, a file or a link, is removed first, never written through)."""
    tmp = str(path) + ".tmp"
    if os.path.islink(tmp) or os.path.isfile(tmp):
        os.unlink(tmp)
    with os.fdopen(os.open(tmp, NEW_FILE | os.O_EXCL, 0o644), "w") as f:
        f.write(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def open_log(path):
    """The job's stdout.log or stderr.log, appended to; a link at its name is refused (OSError), not followed."""
    return os.fdopen(os.open(path, NEW_FILE | os.O_APPEND, 0o644), "a")


def refusal_line(lines):
    """The script's last error line when it refuses the checkpoint it was asked to resume (runkit.py's `--resume
    <dir>: checkpoint.pt ...` lines, and an episode that cannot be replayed), else None. Not `the run is finished`
    (the run is done), nor a refusal of the command or the folder (another flag, not writable, in use)."""
    errors = [line.strip() for line in lines if ": error: " in line]
    last = errors[-1] if errors else ""
    if ": error: --resume" in last and ("checkpoint.pt" in last or "cannot be resumed" in last) and (
            "the run is finished" not in last):
        return last
    return None


def refused_checkpoint(folder, attempts):
    """The script's line refusing the job's checkpoint, when the last attempt was a resume that it refused (exit 2),
    else None: the only case in which a run with a checkpoint starts again from scratch."""
    last = attempts[-1] if attempts else {}
    if not (last.get("resumed") and last.get("rc") == 2):
        return None
    return last.get("checkpoint_refused") or refusal_line(tail(Path(folder) / "stderr.log"))


def prepare(job):
    """Decide how the job (not finished) starts: resume from its checkpoint, whatever ended the attempt before
    (stopped, failed: a full disk, the out-of-memory killer), or from scratch in a clean folder when it has none, its
    script has no --resume, or the script refused the checkpoint on the last attempt.

    Returns the command (argv list, run with cwd = the job folder), whether it resumes, and why a checkpoint was
    not resumed (None when there was none to resume, or it resumes).
    """
    folder = Path(job["folder"])
    script = str(ROOT / job["script"])
    ckpts = sorted(folder.glob("runs/*/checkpoint.pt"))
    attempts = load_attempts(folder)
    refused = refused_checkpoint(folder, attempts) if ckpts else None
    resumable = bool(ckpts) and supports_resume(job["script"])
    if resumable and not refused:
        run = ckpts[-1].parent.relative_to(folder)
        return [sys.executable, script, "--resume", str(run), *job["argv"]], True, None
    reason = (f"the script refused the checkpoint: {refused}" if refused else
              f"{job['script']} has no --resume, so its checkpoint cannot be resumed" if ckpts else None)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    if attempts:  # the journal of earlier (interrupted / failed) attempts survives the clean-up
        write_json(folder / "attempts.json", attempts)
    return [sys.executable, script, *job["argv"]], False, reason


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

    def where(self):
        return f"{self.job['variant']} {self.job['env']} seed {self.job['seed']}"

    def start(self):
        lock = self.folder.parent / f".{self.folder.name}.lock"  # outside the folder prepare() wipes
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as e:  # check_records has found the folder writable: a file system that says otherwise
            print(f"skips {self.where()}: cannot make {self.folder} ({e.strerror})", flush=True)
            return False
        try:
            self.lock = os.fdopen(os.open(lock, NEW_FILE, 0o644), "w")
        except OSError as e:  # a link or a folder there (check_records refuses them before any job starts)
            print(f"skips {self.where()}: cannot open its lock {lock} ({e.strerror}): remove it", flush=True)
            return False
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
        self.cmd, self.resumed, reason = prepare(self.job)
        try:
            self.stdout = open_log(self.folder / "stdout.log")
        except OSError as e:  # a link there (check_records refuses it before any job starts)
            print(f"skips {self.where()}: cannot open {self.folder / 'stdout.log'} ({e.strerror}): remove it",
                  flush=True)
            self.release()
            return False
        try:
            self.stderr = open_log(self.folder / "stderr.log")
        except OSError as e:
            print(f"skips {self.where()}: cannot open {self.folder / 'stderr.log'} ({e.strerror}): remove it",
                  flush=True)
            self.stdout.close()
            self.release()
            return False
        self.attempts = load_attempts(self.folder, written, close=True)
        self.record = {"cmd": shown_cmd(self.cmd), "cwd": shown_path(self.folder, outside="path"),
                       "resumed": self.resumed, "start": time.strftime(TIME_FORMAT, time.gmtime()),
                       **({"scratch_reason": reason} if reason else {}),
                       **script_identity(self.job["script"]), **provenance()}
        if reason:
            print(f"{self.where()} starts from scratch: {reason}", flush=True)
        self.attempts.append(self.record)
        write_json(self.folder / "attempts.json", self.attempts)
        self.t0 = time.time()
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
        lines = tail(self.folder / "stderr.log")
        refused = refusal_line(lines) if rc == 2 and self.resumed and not self.stopping else None
        if refused:  # the next attempt starts from scratch (prepare), and says why
            self.record["checkpoint_refused"] = refused
        write_json(self.folder / "attempts.json", self.attempts)
        if self.stopping or rc in STOPPED:  # by the runner, or from outside: resumable, not failed
            self.release()
            return "interrupted"
        if rc == 2 and self.resumed and any("the run is finished" in line for line in lines):
            rc = 0  # the runner died after the script's last checkpoint and before result.json: it did finish
        if rc in (0, DIVERGED):
            result = {"grid": self.job["grid"], "variant": self.job["variant"], "env": self.job["env"],
                      "seed": self.job["seed"], "script": self.job["script"], "argv": self.job["argv"],
                      "command": " ".join(shown_cmd(self.cmd)), "commands": [a.get("cmd") for a in self.attempts],
                      "rc": rc, "diverged": rc == DIVERGED, "resumed": any(a.get("resumed") for a in self.attempts),
                      "start": made_attempts(self.attempts)[0].get("start"), "end": self.record["end"],
                      "wall_s": run_wall_s(self.attempts),
                      "wall_s_last_attempt": round(wall, 1), "commit": self.record["commit"],
                      "script_blob": self.record["script_blob"],
                      "module_blobs": self.record.get("module_blobs", {}), "machine": self.record["machine"],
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
        if not path.is_file():  # check_records refuses a folder or a link there
            continue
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
        # a failed run is not requeued: the job ends with the failure (the next invocation resumes the run from its
        # checkpoint, or starts it afresh when it has none or the script refused it)
        if self.failed:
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
    # and seed 1's policy, where the run saved one (--save-model: about 1 MB, for `enjoy.py` on a fresh clone)
    files = [f for d in (folder, *others)
             for f in (d / "result.json", d / "attempts.json", *sorted(d.glob("runs/*/events.out.tfevents.*")),
                       *(sorted(d.glob("runs/*/model.pt")) if d.name == "seed1" else ()))]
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
