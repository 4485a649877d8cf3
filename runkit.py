"""The run machinery of the training scripts (sac.py, sac_doubel.py, sac_doubel_nb.py, sac_bc.py, dqn.py,
dqn_doubel.py): what a run needs but the algorithm is not. A student can skip this file; a script reaches it through
`RunArgs` (the flags every script shares, which its `Args` extends), `Run` (start, steps, log), `fail` and the checks
its `check_args` calls. It holds the flags parsing with one-line errors, seeding, the run folder and its lock, the
TensorBoard writer and HPARAMS, signals, divergence, checkpoint writing, validation and exact restore, the episode
log that resume replays, W&B and the progress line. What each does for a user: docs/conventions.md.

A script copied elsewhere takes this file with it; nothing here imports a script.
"""

import atexit
import contextlib
import errno
import hashlib
import io
import math
import os
import random
import shutil
import signal
import stat
import sys
import threading
import time
import warnings
from dataclasses import dataclass, fields
from traceback import extract_tb

PROG = os.path.basename(sys.argv[0])  # the script named in every message; parse_flags sets it from the flags' class


def interrupted_early(signum, _):
    """Ctrl-C before the run has started (importing torch, parsing, making the environments, restoring a checkpoint):
    nothing has been written yet."""
    os.write(2, f"{PROG}: interrupted before the run started: nothing was written\n".encode())
    os._exit(130)  # not SystemExit: raised inside an import or a C++ call, it would abort or read as another error


if os.path.dirname(os.path.abspath(getattr(sys.modules["__main__"], "__file__", None) or "")) == os.path.dirname(
        os.path.abspath(__file__)):  # `python sac.py` (not pytest, not a benchmark): one line from the first import on
    signal.signal(signal.SIGINT, interrupted_early)

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import tyro
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams


@dataclass
class RunArgs:
    """The flags every training script shares, which its `Args` extends: how a run executes, where it writes, how it
    resumes. --cuda and --bf16 also change what it computes (other kernels, other rounding), not what it means."""
    exp_name: str = ""
    """the name of this experiment, part of the run folder's name ("": the script's name, e.g. sac)"""
    cuda: bool = True
    """use CUDA when it is available"""
    threads: int = 1
    """torch CPU threads (0: torch's default, all cores); 1 keeps a run fast when other jobs share the cores"""
    bf16: bool = False
    """matmuls in bf16 on CPUs with bf16 units (AMX, AVX512-BF16); weights, activations, Adam stay fp32"""
    save_model: bool = False
    """save the networks to runs/<run_name>/model.pt at the end, at each checkpoint and on SIGINT/SIGTERM/SIGUSR2"""
    capture_video: bool = False
    """record the first episode of each evaluation as an MP4 in runs/<run_name>/videos/"""
    checkpoint_every: int = 50_000
    """write runs/<run_name>/checkpoint.pt every N env steps, at the end and on SIGINT/SIGTERM/SIGUSR2 (0: never)"""
    resume: str | None = None
    """continue the run in this folder (runs/<run_name>) from its checkpoint.pt, exactly, with its stored flags"""
    track: bool = False
    """log the run to Weights & Biases too (pip install wandb): its TensorBoard scalars, flags and videos"""
    wandb_project_name: str = "doubel"
    """the W&B project of --track"""
    wandb_entity: str | None = None
    """the W&B entity (user or team) of --track; default: your W&B default entity"""

    def __post_init__(self):
        if self.exp_name == "":  # the script that defines these flags, e.g. "sac" for sac.py
            self.exp_name = os.path.splitext(script_of(type(self)))[0]


def script_of(cls):
    """The file name of the script that defines `cls` (sac.py; the module run as __main__ too)."""
    return os.path.basename(getattr(sys.modules.get(cls.__module__), "__file__", None) or sys.argv[0])

DIVERGED = 3  # exit code of a run whose values stopped being finite (2: bad input; 130/140/143: SIGINT/SIGUSR2/SIGTERM)
UNWRITABLE = 4  # exit code of a run that could not write its outputs (a folder made read-only, a full disk)
BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones")
NOTED = set()
QUIT = []  # a second Ctrl-C came: the save it interrupts quits unsaved (exit 130), the old file intact
SAVING = []  # a save_atomic is writing: a second Ctrl-C then waits for torch.save, which must not be interrupted


class Diverged(Exception):
    """A non-finite value: the run stops, keeps its logs and its last good checkpoint, and exits with DIVERGED."""


class Run:
    """One training run. `Run(Args, check_args, make_env)` parses and checks the flags (those stored in the checkpoint
    with --resume), seeds Python, NumPy and torch, and makes both environments; `start` creates the run folder, or
    restores the checkpoint, and the TensorBoard writer; `steps` yields the environment steps and, after each, logs
    the throughput, saves on schedule and stops on a signal; `log` writes losses, refusing non-finite ones. Used as
    `with Run(...) as run:` it closes the log and the environments whatever happens, and exits DIVERGED on Diverged."""

    def __init__(self, args_cls, check_args, make_env):
        self.sigint = signal.getsignal(signal.SIGINT)
        if self.sigint is interrupted_early:  # restored at the end: Python's own Ctrl-C from then on
            self.sigint = signal.default_int_handler
        signal.signal(signal.SIGINT, interrupted_early)  # until start() installs the stop handler: one line, exit 130
        args = parse_flags(args_cls, default=args_cls())  # (--help shows exp_name's default: the script's name)
        self.ckpt = load_checkpoint(args.resume, args_cls) if args.resume is not None else None
        self.args = args = resume_args(args_cls, self.ckpt, args.resume) if self.ckpt is not None else args
        self.lock = lock_run_dir(args.resume) if args.resume is not None else None  # one writer per run folder
        if args.capture_video:
            os.environ.setdefault("MUJOCO_GL", "egl")  # MuJoCo renders headless; before the first MuJoCo env is made
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame's rgb_array frames (CartPole, LunarLander)
        env = check_args(args)
        random.seed(args.seed)
        np.random.seed(args.seed)
        torch.manual_seed(args.seed)
        if args.threads > 0:
            torch.set_num_threads(args.threads)
        if args.bf16:  # oneDNN rounds each fp32 matmul's inputs to bf16 and accumulates in fp32: no casts, fp32 outputs
            torch.backends.mkldnn.matmul.fp32_precision = "bf16"
        self.device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
        env.action_space.seed(args.seed)
        self.env = EpisodeLog(env)
        self.eval_env = open_env(make_env, args.env_id, render=args.capture_video)
        self.eval_env.reset(seed=args.seed + 10_000)
        self.eval_env.action_space.seed(args.seed + 10_000)  # never sampled; seeded so that a checkpoint is repeatable
        self.writer, self.handlers, self.stop, self.step, self.uploaded = None, {}, [], 0, set()

    def start(self, rb, nets, optimizers, model_keys):
        """Create the run folder and reset the environment, or restore the checkpoint (networks and targets,
        optimizers, replay buffer, generators, the episode in progress); returns the first observation."""
        args, ckpt = self.args, self.ckpt
        self.rb, self.nets, self.optimizers, self.model_keys = rb, nets, optimizers, model_keys
        modules = [m for net in nets.values() if isinstance(net, nn.Module) for m in net.modules()]
        widths = sum(m.out_features for m in modules if isinstance(m, nn.Linear))  # activations kept per sample
        params = sum(p.numel() for net in nets.values() for p in (net.parameters() if isinstance(net, nn.Module)
                                                                    else [net]))
        check_memory(4 * (8 * args.batch_size * widths + 4 * params), self.device, "a minibatch through the networks",
                     "--batch-size")  # float32: activations and their gradients (with room); weights, grads, Adam
        self.run_dir = args.resume or make_run_dir(
            f"{args.env_id.replace('/', '-')}__{args.exp_name}__{args.seed}__{int(time.time())}")
        self.lock = self.lock or lock_run_dir(self.run_dir)
        if ckpt is not None:  # before anything is loaded or written (W&B, videos)
            check_fits(ckpt, nets, optimizers, rb, self.env, self.eval_env, args.resume)
        if args.track:  # before the TensorBoard writer, which W&B then mirrors
            try:
                start_wandb(args, self.run_dir)
            except SystemExit:  # W&B cannot start: a new run leaves no folder behind
                if ckpt is None:
                    self.lock.close()
                    shutil.rmtree(self.run_dir, ignore_errors=True)
                raise
        if args.capture_video:  # recording renders only: it draws from no generator and does not change the training
            self.eval_env = record_video(self.eval_env, f"{self.run_dir}/videos",
                                         lambda episode: episode % args.eval_episodes == 0, "rl-video")
        if ckpt is None:
            obs = self.env.reset(seed=args.seed)[0]
        else:
            obs = restore(ckpt, nets, optimizers, rb, self.env, self.eval_env)
            self.step = ckpt["loop"]["global_step"]
        self.start_step = self.step
        # SIGTERM (a cluster's preemption), SIGUSR2 (SLURM's warning before the time limit, as submitit asks for it)
        # or SIGINT: finish the step, save, exit 128 + the signal (143 / 140 / 130)
        self.handlers = {s: signal.signal(s, self.on_signal) for s in (signal.SIGTERM, signal.SIGUSR2, signal.SIGINT)}
        self.handlers[signal.SIGINT] = self.sigint
        threading.excepthook = quiet_write_errors  # the writer's thread: its OSError is reported once, by __exit__
        self.writer = SummaryWriter(self.run_dir, flush_secs=10, purge_step=self.step + 1 if ckpt is not None else None)
        if ckpt is None:
            log_flags(self.writer, {**vars(args), "device": str(self.device)})
        print(f"run: {self.run_dir} (device {self.device}, {torch.get_num_threads()} threads)"
              + (f", resumed at step {self.step}" if ckpt is not None else ""))
        return obs

    def steps(self):
        """global_step = start + 1, ..., --total-timesteps; after each step's body: throughput, checkpoint, signal."""
        args = self.args
        window_step, window_time = self.step, time.time()
        for global_step in range(self.start_step + 1, args.total_timesteps + 1):
            self.step = global_step
            if args.capture_video:
                self.eval_env.name_prefix = f"step{global_step}"
            yield global_step
            if global_step % args.log_every == 0:  # throughput of the last window, not since the start
                upload_videos(self)
                sps = int((global_step - window_step) / (time.time() - window_time))
                window_step, window_time = global_step, time.time()
                self.writer.add_scalar("charts/SPS", sps, global_step)
                if global_step % (5 * args.log_every) == 0:
                    left = int((args.total_timesteps - global_step) / max(sps, 1))  # at the last window's rate
                    print(f"step={global_step} ({global_step / args.total_timesteps:.0%}) return="
                          f"{self.env.last_return:.1f} SPS={sps} left={left // 3600}h{left % 3600 // 60:02d}m",
                          flush=True)
            if self.stop or (args.checkpoint_every > 0 and global_step % args.checkpoint_every == 0):
                self.save(checkpoint=args.checkpoint_every > 0)
            if self.stop:
                print(f"stopped by signal {self.stop[0]} at step {global_step}" + (
                    f"; resume with --resume {self.run_dir}" if args.checkpoint_every > 0 else ""), flush=True)
                sys.exit(128 + self.stop[0])
        self.save(checkpoint=args.checkpoint_every > 0 and self.step % args.checkpoint_every != 0)
        if args.save_model:
            print(f"model saved to {self.run_dir}/model.pt")

    def log(self, info, step):
        """Write {tag: tensor} to TensorBoard: the only steps that read values back from the device. A diverged run
        stops here, before it logs a NaN."""
        values = {tag: value.item() for tag, value in info.items()}
        check_finite(values)
        for tag, value in values.items():
            self.writer.add_scalar(tag, value, step)

    def save(self, checkpoint):
        """checkpoint.pt (if asked) and, with --save-model, model.pt, both atomically; never from NaN parameters."""
        self.writer.flush()  # everything logged up to this step is on disk before the checkpoint that resumes after it
        log = self.env
        loop = {"global_step": self.step, "episodic_return": log.episodic_return,
                "episodic_length": log.episodic_length, "last_return": log.last_return}
        if checkpoint:
            save_checkpoint(f"{self.run_dir}/checkpoint.pt", self.args, self.nets, self.optimizers, self.rb, loop,
                            log.episode, log.obs, log.env, self.eval_env)
        if self.args.save_model:
            check_finite({f"{k}'s parameters": torch.cat([p.reshape(-1) for p in self.nets[k].parameters()])
                          for k in self.model_keys})
            save_atomic({"script": PROG, "args": vars(self.args),
                         **{k: self.nets[k].state_dict() for k in self.model_keys}}, f"{self.run_dir}/model.pt")

    def on_signal(self, signum, _):
        """Only a second Ctrl-C exits at once: a repeated SIGTERM or SIGUSR2 (a scheduler or a process group signals
        every process) must not cut the save short."""
        if not self.stop:
            self.stop.append(signum)
            os.write(2, b"stopping after this step, saving first (a second Ctrl-C quits at once, unsaved)\n")
        elif signum == signal.SIGINT:
            os.write(2, b"quit unsaved: the run keeps its last periodic checkpoint\n")
            QUIT.append(signum)
            if not SAVING:  # raised inside torch.save, SystemExit would abort the process: save_atomic exits instead
                sys.exit(130)

    def __enter__(self):
        return self

    def __exit__(self, kind, error, traceback):
        """An interrupted run keeps everything it has logged; a diverged one also its last good checkpoint; one whose
        outputs cannot be written (a full disk, a removed folder) says which file, in one line, and exits UNWRITABLE."""
        unwritable = error if kind is not None and issubclass(kind, OSError) else None
        if unwritable is not None and not unwritable.filename and any(
                "tensorboard" in frame.filename for frame in extract_tb(traceback)):  # the writer's, re-raised here
            unwritable = OSError(unwritable.errno, unwritable.strerror, events_file(self.writer))
        for what, close in ((events_file(self.writer), self.writer and self.writer.close), ("", self.env.close),
                            ("", self.eval_env.close)):  # the evaluation env writes the video of its last episode
            try:
                close and close()
            except OSError as e:  # TensorBoard's writer raises here what its thread could not write
                unwritable = unwritable or (OSError(e.errno, e.strerror, what) if what and not e.filename else e)
        if self.args.track and self.writer is not None:
            try:
                import wandb

                upload_videos(self)
                wandb.finish(exit_code=0 if kind is None else 1)
            except BaseException as e:  # W&B never fails the training: its own files are W&B's to sync
                print(f"{PROG}: warning: W&B could not finish ({type(e).__name__}: {first_line(e)}); the run's own "
                      "files are complete", file=sys.stderr)
                # W&B's own exit-time teardown (registered before this, so it runs after) would print the same
                # failure again as a traceback: the warning above has said it
                atexit.register(lambda: setattr(sys, "stderr", open(os.devnull, "w")))
        if self.lock is not None:  # the OS would drop it at exit; main() called in a process that goes on needs it
            self.lock.close()
        for s, handler in self.handlers.items():  # a stopping run ignores a repeated signal until it exits
            signal.signal(s, signal.SIG_IGN if self.stop or QUIT else handler)
        if not self.handlers:
            signal.signal(signal.SIGINT, self.sigint)
        if kind is not None and issubclass(kind, Diverged):
            print(f"{PROG}: error: diverged at step {self.step}: {error}", file=sys.stderr)
            sys.exit(DIVERGED)
        if kind is not None and (issubclass(kind, MemoryError) or issubclass(kind, RuntimeError) and (
                "allocate" in str(error) or "out of memory" in str(error))):
            if self.ckpt is None and self.step == getattr(self, "start_step", 0) and getattr(self, "run_dir", None):
                self.lock.close()
                shutil.rmtree(self.run_dir, ignore_errors=True)  # a new run that never took a step: no folder left
            fail(f"cannot allocate memory ({first_line(error)}); lower --buffer-size or --batch-size")
        if unwritable is not None:  # e.g. from save_atomic: the last good files stay
            what = f"{unwritable.filename}: {unwritable.strerror}" if unwritable.filename else str(unwritable)
            print(f"{PROG}: error: cannot write at step {self.step}: {what}; the last good checkpoint is kept",
                  file=sys.stderr)
            sys.exit(UNWRITABLE)


def quiet_write_errors(hook_args):
    """threading.excepthook: a TensorBoard writer thread's OSError (a full disk) is silent here, because the main
    thread raises it again and reports it in one line; anything else as Python would."""
    if not issubclass(hook_args.exc_type, OSError):
        threading.__excepthook__(hook_args)


def events_file(writer):
    """The path of a SummaryWriter's events file, to name it in a message ("" without a writer)."""
    event_writer = getattr(getattr(writer, "file_writer", None), "event_writer", None)
    return getattr(event_writer, "_file_name", "") or (writer.log_dir if writer is not None else "")


def first_line(error):
    """An exception's message, first line only."""
    return (str(error).strip().splitlines() or [""])[0][:200]


class EpisodeLog(gym.Wrapper):
    """The training environment with its log of the episode in progress: the return and length, given in
    info["episode"] when it ends (as Gymnasium's RecordEpisodeStatistics does), and what replays the episode on
    resume (the generators' states before its reset, the reset's seed, the actions since, and for MinAtar the
    sticky action, which carries over from the last episode)."""

    def __init__(self, env):
        super().__init__(env)
        self.episode, self.episodic_return, self.episodic_length, self.last_return = {}, 0.0, 0, float("nan")

    def reset(self, *, seed=None, options=None):
        sticky = getattr(getattr(self.env.unwrapped, "game", None), "last_action", None)
        self.episode = {"rngs": {k: get_rng(r) for k, r in env_rngs(self.env).items()}, "seed": seed, "sticky": sticky,
                        "actions": []}
        self.episodic_return, self.episodic_length = 0.0, 0
        self.obs, info = self.env.reset(seed=seed)
        return self.obs, info

    def step(self, action):
        self.obs, reward, terminated, truncated, info = self.env.step(action)
        self.episode["actions"].append(action)
        self.episodic_return, self.episodic_length = self.episodic_return + float(reward), self.episodic_length + 1
        if terminated or truncated:
            self.last_return = self.episodic_return
            info = {**info, "episode": {"r": self.episodic_return, "l": self.episodic_length}}
        return self.obs, reward, terminated, truncated, info


def fail(message, code=2):
    """Bad input: one line on stderr and exit code 2, before any work is done."""
    print(f"{PROG}: error: {message}", file=sys.stderr)
    sys.exit(code)


def parse_flags(cls, **kwargs):
    """tyro.cli, with a flag it cannot parse as one line and exit 2 like all bad input (tyro would draw a box).
    Messages from here on name the script that defines `cls`."""
    global PROG
    PROG = script_of(cls)
    if any(a in ("-h", "--help") for a in sys.argv[1:]):
        return tyro.cli(cls, **kwargs)
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            flags = tyro.cli(cls, **kwargs)
    except SystemExit as e:
        if not e.code:
            raise
        rows = [line.strip(" │╭╮╰╯─|+") for line in captured.getvalue().splitlines()]  # a box, or its ASCII form
        rule = [not row.strip("-") for row in rows]  # empty, or the box's ASCII rule
        text = [i for i, r in enumerate(rule) if not r]  # title, message lines (wrapped), helptext lines
        start = text[1] if len(text) > 1 else len(rows)
        end = next((i for i in range(start, len(rows)) if rule[i]), len(rows))  # the message ends at a rule
        fail(f"{' '.join(rows[start:end]) or 'cannot parse the command line'} (see --help)")
    sys.stderr.write(captured.getvalue())
    return flags


def check_common(args):
    """The checks every script shares: finite floats, gamma, learning rate, seed, run name, checkpoint cadence.
    Messages from here on name the script whose flags these are."""
    global PROG
    PROG = script_of(type(args))
    for name, value in vars(args).items():
        if isinstance(value, float) and not math.isfinite(value):
            fail(f"--{name.replace('_', '-')} must be finite, got {value}")
    if not 0.0 <= args.gamma <= 1.0 or not args.learning_rate > 0:
        fail(f"--gamma must be in [0, 1] and --learning-rate > 0, got {args.gamma} and {args.learning_rate}")
    if not 0 <= args.seed < 2**32:
        fail(f"--seed must be in [0, 2**32), got {args.seed}")
    if not args.exp_name or args.exp_name in (".", "..") or any(c in args.exp_name for c in "/\\" + os.sep):
        fail(f"--exp-name must be a plain folder name (no path separators), got '{args.exp_name}'")
    if args.checkpoint_every < 0:
        fail(f"--checkpoint-every must be >= 0 (0: no checkpoints), got {args.checkpoint_every}")
    if args.bf16 and not (torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()):
        fail("--bf16 needs a CPU with bf16 matmul units (AVX512-BF16 or AMX); this one has none")
    if args.track:
        try:
            import wandb  # noqa: F401
        except ImportError:
            fail("--track logs to Weights & Biases, which is not installed: pip install wandb")
    for name in ("total_timesteps", "buffer_size", "batch_size", "eval_episodes", "log_every"):
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if args.learning_starts < 1 or args.eval_every < 0 or not 0 <= args.threads <= 1024:
        fail("--learning-starts must be >= 1, --eval-every >= 0 and --threads in [0, 1024]")
    for name, value in vars(args).items():  # sizes and counts: torch and NumPy take 64-bit integers at most
        if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 2**62:
            fail(f"--{name.replace('_', '-')} is too large, got {value}")


def open_env(make_env, env_id, **kwargs):
    """make_env(env_id); an id that cannot be made is one line and exit 2; Gymnasium's "out of date" warning a note."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            env = make_env(env_id, **kwargs)
        except Exception as e:  # e.g. Hopper-v3 (mujoco-py), Pusher-v4 (mujoco<3), phys2d/* (jax), GymV26 (shimmy)
            if env_id not in gym.registry:
                fail(f"unknown environment '{env_id}' (not in Gymnasium's registry)")
            fail(f"cannot make environment '{env_id}': {type(e).__name__}: {(str(e).splitlines() or [''])[0]}")
    for w in caught:
        if "is out of date" not in str(w.message):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        elif env_id not in NOTED:
            NOTED.add(env_id)
            print(f"note: {env_id} is out of date in Gymnasium {gym.__version__} (a newer version exists); "
                  "kept because the paper used it")
    return env


def check_memory(nbytes, device, what="the replay buffer", flag="--buffer-size"):
    """Refuse what cannot fit in the memory available now, or in this process's own limit (ulimit -v), before it is
    allocated (stable-baselines3 warns likewise)."""
    if device.type == "cuda":
        available = torch.cuda.mem_get_info(device)[0]
    else:
        try:
            with open("/proc/meminfo") as f:
                available = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
        except (OSError, StopIteration, ValueError):
            return  # no /proc/meminfo (not Linux): no check
        try:
            import resource

            limit = resource.getrlimit(resource.RLIMIT_AS)[0]
            if limit != resource.RLIM_INFINITY:
                with open("/proc/self/status") as f:
                    used = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:"))
                available = min(available, max(0, limit - used))
        except (ImportError, OSError, StopIteration, ValueError):
            pass
    if nbytes > available:
        fail(f"{what} needs {nbytes / 2**30:.2f} GiB but {available / 2**30:.2f} GiB of {device.type} memory is "
             f"available; lower {flag}")


def make_run_dir(run_name):
    """Create runs/<run_name>, else runs/<run_name>_1, _2, ...: two runs started in the same second never share one."""
    for i in range(10_000):
        path = os.path.join("runs", run_name if i == 0 else f"{run_name}_{i}")
        try:
            os.makedirs(path)
            return path
        except FileExistsError:
            continue
        except OSError as e:
            fail(f"cannot create the run folder {path}: {e.strerror}")
    fail(f"cannot create the run folder runs/{run_name}: 10000 folders of that name exist")


def lock_run_dir(run_dir):
    """One writer per run folder: an exclusive lock on <run_dir>/.lock, held until the process exits (the OS drops it
    when the process dies, so a killed run leaves no stale lock); a second writer is bad input, named by its pid."""
    try:
        import fcntl
    except ImportError:  # not POSIX (Windows): no lock
        return None
    path = os.path.join(run_dir, ".lock")
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)  # never through a link it did not make
    except OSError as e:
        link, folder = e.errno == errno.ELOOP, e.errno == errno.EISDIR
        fail(f"{path} is a symbolic link; a run folder's lock is its own file: remove the link" if link
             else f"{path} is not a regular file: remove it" if folder
             else f"cannot write in the run folder {run_dir}: {e.strerror}")
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        fail(f"{path} is not a regular file: remove it")
    f = os.fdopen(fd, "r+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        fail(f"{run_dir} is in use by process {f.read().strip() or '?'}: one run at a time writes to a run folder")
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


def start_wandb(args, run_dir):
    """--track, as CleanRL has it: a W&B run named after the run folder, the flags as its config, the TensorBoard
    scalars synced, the videos uploaded; --resume continues the same W&B run (its id comes from the folder's name)."""
    import wandb

    name = os.path.basename(os.path.normpath(run_dir))
    try:
        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, name=name, config=vars(args),
                   id=hashlib.sha1(name.encode()).hexdigest()[:16], resume="allow", sync_tensorboard=True,
                   save_code=True)  # W&B's files in ./wandb, as CleanRL's: inside the run folder it would sync itself
    except Exception as e:  # not logged in, no network, a bad entity
        fail(f"--track: W&B cannot start ({type(e).__name__}: {first_line(e)}); run `wandb login`, or set "
             "WANDB_MODE=offline")


def upload_videos(run):
    """--track --capture-video: hand each MP4 the evaluations have written since the last call to W&B (its own
    monitor_gym expects Gymnasium 0.x's recorder, and a glob given to wandb.save only covers the files it finds)."""
    folder = os.path.join(run.run_dir, "videos")
    if not (run.args.track and run.args.capture_video and os.path.isdir(folder)):
        return
    import wandb

    for name in sorted(set(os.listdir(folder)) - run.uploaded):
        if name.endswith(".mp4"):
            run.uploaded.add(name)
            wandb.save(os.path.join(folder, name), base_path=run.run_dir, policy="now")


def record_video(env, folder, episode_trigger, name_prefix):
    """env recording the episodes episode_trigger picks into folder as MP4s: from the MuJoCo model's tracking camera,
    every frame exactly once, as uint8 frames an encoder takes (--capture-video here, enjoy.py's too)."""
    track_camera(env)
    return RecordVideo(VideoFrames(env), folder, episode_trigger=episode_trigger, name_prefix=name_prefix,
                       disable_logger=True)


def track_camera(env):
    """Render a MuJoCo locomotion task from its model's camera "track", which follows the body: Gymnasium's default
    free camera stays where the episode began, and a policy that walks leaves the picture within seconds."""
    renderer = getattr(env.unwrapped, "mujoco_renderer", None)
    if renderer is not None:
        import mujoco

        camera = mujoco.mj_name2id(env.unwrapped.model, mujoco.mjtObj.mjOBJ_CAMERA, "track")
        if camera >= 0:
            renderer.camera_id = camera


class VideoFrames(gym.Wrapper):
    """Frames an MP4 encoder takes: uint8 RGB, even sides, at least 160 pixels (MinAtar renders 10x10 floats)."""

    def render(self):
        frame = self.env.render()
        if frame.dtype != np.uint8:  # floats in [0, 1]
            frame = (np.clip(frame, 0.0, 1.0) * 255).round().astype(np.uint8)
        scale = -(-160 // max(frame.shape[:2]))
        if scale > 1:
            frame = frame.repeat(scale, 0).repeat(scale, 1)
        return frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2]


class RecordVideo(gym.wrappers.RecordVideo):
    """Gymnasium's RecordVideo, writing each frame exactly once: moviepy 2.2.1's ImageSequenceClip repeats and skips
    frames (its frame start times are float32, moviepy issue #2412) and can drop the last one (#2507)."""

    def stop_recording(self):
        from moviepy.video.io.ImageSequenceClip import ImageSequenceClip

        if self.recorded_frames:
            n, fps = len(self.recorded_frames), self.frames_per_sec
            clip = ImageSequenceClip(self.recorded_frames, fps=fps)
            clip.images_starts = [(i - 0.5) / fps for i in range(n)]  # frame i is read at t = i / fps
            clip.duration = clip.end = (n + 0.5) / fps  # moviepy writes int(duration * fps) frames: n
            clip.write_videofile(os.path.join(self.video_folder, f"{self._video_name}.mp4"), logger=None)
        self.recorded_frames, self.recording, self._video_name = [], False, None


def log_flags(writer, flags):
    """The flags (and the device) as a text table and in the HPARAMS tab, in this run's own events."""
    table = "\n".join(f"|{key}|{value}|" for key, value in flags.items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
    flags = {k: v if isinstance(v, (bool, int, float, str)) else str(v) for k, v in flags.items()}
    for summary in hparams(flags, {"eval/episodic_return": 0.0, "charts/episodic_return": 0.0}):
        writer.file_writer.add_summary(summary)


def check_finite(values):
    """Raise Diverged naming the first non-finite value of {name: float or tensor}; tensors sync with the host."""
    for name, value in values.items():
        if not (math.isfinite(value) if isinstance(value, float) else bool(torch.isfinite(value).all())):
            raise Diverged(f"{name} is {value if isinstance(value, float) else 'not finite'}")


def plain(x):
    """NumPy arrays and scalars, tuples -> lists and numbers: what torch.load(weights_only=True) reads back."""
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    return x.tolist() if isinstance(x, (np.ndarray, np.generic)) else x


def get_rng(rng):
    return rng.get_state(legacy=False) if isinstance(rng, np.random.RandomState) else rng.bit_generator.state


def set_rng(rng, state):
    if isinstance(rng, np.random.RandomState):
        rng.set_state(state)
    else:
        rng.bit_generator.state = state


def env_rngs(env):
    """The environment's own generators: Gymnasium's np_random and its action space's (MinAtar: game.random too)."""
    rngs = {"np_random": env.unwrapped.np_random, "action_space": env.action_space.np_random}
    if isinstance(getattr(getattr(env.unwrapped, "game", None), "random", None), np.random.RandomState):
        rngs["game.random"] = env.unwrapped.game.random
    return rngs


def save_atomic(obj, path):
    """Write path.tmp, then rename it over path: a kill or a full disk never leaves a truncated file behind, and no
    file is written through a link (one planted at path or path.tmp is replaced, its target untouched). A second
    Ctrl-C during the write lets torch.save finish, then quits (exit 130) with the old file intact."""
    tmp = path + ".tmp"
    SAVING.append(tmp)
    try:
        if os.path.lexists(tmp):
            os.unlink(tmp)  # a leftover of a killed save, or a link: removed, never followed
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644), "wb") as f:
            torch.save(obj, f)
        if QUIT:
            raise SystemExit(130)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if QUIT:  # the second Ctrl-C: quit unsaved
            raise SystemExit(130) from None
        if isinstance(e, RuntimeError):  # torch reports a write that failed (a full disk) as a RuntimeError
            raise OSError(f"{tmp}: {str(e).strip().splitlines()[-1]}") from e
        raise
    finally:
        SAVING.pop()
    os.replace(tmp, path)


def save_checkpoint(path, args, nets, optimizers, rb, loop, episode, obs, env, eval_env):
    """Everything the run needs to continue exactly; tensors, numbers, strings, lists and dicts only."""
    for k, net in nets.items():  # never a checkpoint of non-finite parameters: the last good one stays
        check_finite({f"{k}'s parameters": torch.cat([p.reshape(-1) for p in net.parameters()])
                      if isinstance(net, nn.Module) else net})
    n = len(rb)
    save_atomic({
        "script": PROG, "args": vars(args),
        **{k: net.state_dict() if isinstance(net, nn.Module) else net.detach() for k, net in nets.items()},
        "optimizers": {k: opt.state_dict() for k, opt in optimizers.items()},
        "replay_buffer": {"pos": rb.pos, "full": rb.full,  # the filled part only (a slice would save it all)
                          **{k: getattr(rb, k)[:n].clone() if n < rb.size else getattr(rb, k) for k in BUFFER_FIELDS}},
        "loop": loop,
        "episode": plain({**episode, "actions": np.array(episode["actions"]), "obs": np.asarray(obs)}),
        "env_rngs": plain({k: get_rng(r) for k, r in env_rngs(env).items()}),
        "eval_env_rngs": plain({k: get_rng(r) for k, r in env_rngs(eval_env).items()}),
        "rng": {"python": plain(random.getstate()), "numpy": plain(np.random.get_state(legacy=False)),
                "torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []},
    }, path)


def load_checkpoint(run_dir, args_cls):
    """The checkpoint of run_dir, checked; a missing, truncated, corrupt or foreign file is one line and exit 2."""
    path = os.path.join(run_dir, "checkpoint.pt")
    if os.path.islink(path):
        fail(f"--resume {run_dir}: checkpoint.pt is a symbolic link; a run resumes from its own checkpoint only")
    if not os.path.isfile(path):
        fail(f"--resume {run_dir}: no checkpoint.pt in it")
    try:
        with warnings.catch_warnings():  # torch warns of a foreign pickle protocol before it refuses the file
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        fail(f"--resume {run_dir}: checkpoint.pt cannot be read (truncated or corrupt?): {type(e).__name__}")
    keys = {"script", "args", "optimizers", "replay_buffer", "loop", "episode", "env_rngs", "eval_env_rngs", "rng"}
    if not isinstance(ckpt, dict) or not keys <= set(ckpt) or ckpt["script"] != PROG:
        fail(f"--resume {run_dir}: checkpoint.pt was not written by {PROG}")
    check_checkpoint(ckpt, args_cls, run_dir)
    return ckpt


def unfit(run_dir, what):
    fail(f"--resume {run_dir}: checkpoint.pt is not a checkpoint {PROG} can resume: {what}")


ADDED_FLAGS = {"bf16"}  # flags a checkpoint of an earlier version may lack (the DQN scripts' before runkit.py):
# their defaults are what that version computed


def check_checkpoint(ckpt, args_cls, run_dir):
    """Every key and type that the restore reads and that needs no environment, checked before one is made: the
    flags' types, the loop's counters, the episode to replay, the replay buffer's fields and every generator state
    (set into a scratch generator of its kind, so that a state of the wrong shape fails here)."""
    kinds = {f.name: getattr(f.type, "__args__", (f.type,)) for f in fields(args_cls)}  # `float | None`: both
    if not isinstance(ckpt["args"], dict):
        unfit(run_dir, "its flags are not a dict")
    for key, value in ckpt["args"].items():
        if key in kinds and not any(type(value) is t or (t is float and type(value) is int) for t in kinds[key]):
            unfit(run_dir, f"its flag {key} is {value!r}, not of the flag's type")
    if missing := sorted(set(kinds) - set(ckpt["args"]) - ADDED_FLAGS):  # a default would silently replace it
        unfit(run_dir, f"its flags lack {', '.join(missing)}")
    loop, episode, buffer, rng = ckpt["loop"], ckpt["episode"], ckpt["replay_buffer"], ckpt["rng"]
    number = (int, float)
    parts = {
        "loop": lambda: type(loop["global_step"]) is int and loop["global_step"] >= 0 and type(
            loop["episodic_length"]) is int and type(loop["episodic_return"]) in number and type(
            loop["last_return"]) in number,
        "episode": lambda: type(episode["actions"]) is list and all(
            type(a) in (int, float, list) for a in episode["actions"]) and type(episode["seed"]) in (int, type(None))
        and type(episode["sticky"]) in (int, type(None)) and type(episode["obs"]) in (int, float, list) and all(
            scratch_rng(state) for state in episode["rngs"].values()),
        "env_rngs": lambda: all(scratch_rng(state) for state in ckpt["env_rngs"].values()),
        "eval_env_rngs": lambda: all(scratch_rng(state) for state in ckpt["eval_env_rngs"].values()),
        "rng": lambda: scratch_rngs(rng),
        "replay_buffer": lambda: type(buffer["pos"]) is int and type(buffer["full"]) is bool and all(
            isinstance(buffer[k], torch.Tensor) and len(buffer[k]) == len(buffer["rewards"]) for k in BUFFER_FIELDS)
        and 0 <= buffer["pos"] <= len(buffer["rewards"]),
        "optimizers": lambda: all(type(o["state"]) is dict and type(o["param_groups"]) is list
                                  for o in ckpt["optimizers"].values()),
    }
    for part, fits in parts.items():
        try:
            ok = fits()
        except Exception:  # a missing key, a list where a dict belongs, a generator state of the wrong shape
            ok = False
        if not ok:
            unfit(run_dir, f"its {part} is not what this script writes")


def scratch_rngs(rng):
    """Whether the stored Python, NumPy and torch generator states fit scratch generators of their kinds."""
    random.Random().setstate((rng["python"][0], tuple(rng["python"][1]), rng["python"][2]))
    np.random.RandomState().set_state(rng["numpy"])
    torch.Generator().set_state(rng["torch"])
    return type(rng["cuda"]) is list


def scratch_rng(state):
    """Whether a stored NumPy generator state (Gymnasium's PCG64, MinAtar's MT19937) fits a generator of its kind."""
    if state["bit_generator"] == "MT19937":
        np.random.RandomState().set_state(state)
    else:
        np.random.PCG64().state = state
    return True


def check_fits(ckpt, nets, optimizers, rb, env, eval_env, run_dir):
    """The stored networks, optimizer states, replay buffer and generators against those these flags built, before
    anything is loaded or written: a network of another shape, a moment of Adam of another shape, a buffer of
    another width or capacity, a generator the environment does not have."""
    for k, net in nets.items():
        want = net.state_dict() if isinstance(net, nn.Module) else {"": net}
        got = ckpt.get(k) if isinstance(net, nn.Module) else {"": ckpt.get(k)}
        if not isinstance(got, dict) or set(got) != set(want) or any(
                not isinstance(got[n], torch.Tensor) or got[n].shape != t.shape or got[n].dtype != t.dtype
                for n, t in want.items()):
            unfit(run_dir, f"its {k} is not the network these flags build")
    for k, opt in optimizers.items():
        params = [p for group in opt.param_groups for p in group["params"]]
        stored = ckpt["optimizers"].get(k)
        try:
            ok = [len(g["params"]) for g in stored["param_groups"]] == [len(g["params"]) for g in opt.param_groups]
            ok = ok and all(set(g) == set(mine) and all(same_kind(g[key], mine[key]) for key in mine if key != "params")
                            for g, mine in zip(stored["param_groups"], opt.param_groups))
            ok = ok and all(0 <= i < len(params) and all(isinstance(t, torch.Tensor) and t.shape in (
                params[i].shape, ()) for t in s.values()) for i, s in stored["state"].items())
        except Exception:
            ok = False
        if not ok:
            unfit(run_dir, f"its {k} is not the state of these flags' optimizer")
    buffer = ckpt["replay_buffer"]
    for k in BUFFER_FIELDS:
        mine = getattr(rb, k)
        if buffer[k].shape[1:] != mine.shape[1:] or buffer[k].dtype != mine.dtype or len(buffer[k]) > rb.size or (
                buffer["full"] and len(buffer[k]) != rb.size) or buffer["pos"] >= rb.size:
            unfit(run_dir, f"its replay buffer's {k} do not fit the buffer these flags build")
    for name, stored, rngs in (("env_rngs", ckpt["env_rngs"], env_rngs(env)), ("episode's generators",
                               ckpt["episode"]["rngs"], env_rngs(env)), ("eval_env_rngs", ckpt["eval_env_rngs"],
                               env_rngs(eval_env))):
        if set(stored) != set(rngs) or any(get_rng(r)["bit_generator"] != stored[k]["bit_generator"]
                                           for k, r in rngs.items()):
            unfit(run_dir, f"its {name} are not those of {env.spec.id}")


def same_kind(stored, mine):
    """Whether an optimizer setting read from a checkpoint has the kind of the one these flags make: a number for a
    number, a bool for a bool, None for None, a sequence of as many for a sequence (Adam's betas)."""
    if isinstance(mine, bool) or mine is None or isinstance(mine, str):
        return type(stored) is type(mine)
    if isinstance(mine, (int, float)):
        return type(stored) in (int, float) or (isinstance(stored, torch.Tensor) and stored.numel() == 1)
    if isinstance(mine, torch.Tensor):
        return isinstance(stored, torch.Tensor) and stored.shape == mine.shape
    if isinstance(mine, (list, tuple)):
        return isinstance(stored, (list, tuple)) and len(stored) == len(mine) and all(map(same_kind, stored, mine))
    return True


def resume_args(args_cls, ckpt, run_dir):
    """The stored flags; the command line may repeat them, but a flag that contradicts them is bad input."""
    try:
        stored = args_cls(**dict(ckpt["args"], resume=run_dir))
    except TypeError:
        fail(f"--resume {run_dir}: checkpoint.pt has flags this {PROG} does not know")
    args = parse_flags(args_cls, default=stored)  # the command line parsed again, over the stored flags
    for key, value in vars(args).items():
        if value != getattr(stored, key):
            fail(f"--{key.replace('_', '-')} {value} contradicts the run being resumed ({getattr(stored, key)})")
    if ckpt["loop"]["global_step"] >= args.total_timesteps:
        fail(f"--resume {run_dir}: the run is finished (step {ckpt['loop']['global_step']} of {args.total_timesteps})")
    if not os.access(run_dir, os.W_OK):
        fail(f"--resume {run_dir}: the folder is not writable")
    return args


def restore(ckpt, nets, optimizers, rb, episode_log, eval_env):
    """Load a checkpoint into a freshly built run; replay the episode in progress; returns its observation."""
    try:
        with torch.no_grad():
            for k, net in nets.items():
                if isinstance(net, nn.Module):
                    net.load_state_dict(ckpt[k])
                else:
                    net.copy_(ckpt[k])
        for k, opt in optimizers.items():
            opt.load_state_dict(ckpt["optimizers"][k])
        buffer = ckpt["replay_buffer"]
        for k in BUFFER_FIELDS:
            getattr(rb, k)[: len(buffer[k])] = buffer[k]
        rb.pos, rb.full = buffer["pos"], buffer["full"]
    except (KeyError, RuntimeError, ValueError, TypeError) as e:
        fail(f"--resume: checkpoint.pt does not match the networks these flags build: {type(e).__name__}: "
             + " ".join(str(e).split()))
    # The observation alone does not determine a MuJoCo state: replay the episode from its reset instead (same
    # generator states, same seed, same actions) and check that it reaches the stored observation bit for bit
    stored, env = ckpt["episode"], episode_log.env
    env.reset(seed=ckpt["args"]["seed"])  # first as the run did: generators an env shares (MinAtar) are shared again
    for k, rng in env_rngs(env).items():
        set_rng(rng, stored["rngs"][k])
    if stored["sticky"] is not None:
        env.unwrapped.game.last_action = stored["sticky"]
    try:
        obs = env.reset(seed=stored["seed"])[0]
        for action in stored["actions"]:
            obs = env.step(np.asarray(action, dtype=env.action_space.dtype) if isinstance(action, list) else action)[0]
        target = np.asarray(stored["obs"], dtype=np.asarray(obs).dtype)
    except Exception as e:  # an action of another shape or outside the action space
        fail(f"--resume: checkpoint.pt's episode cannot be replayed in {env.spec.id}: {type(e).__name__}")
    if np.asarray(obs).shape != target.shape or np.asarray(obs).tobytes() != target.tobytes():
        fail(f"--resume: {env.spec.id} replays its episode to another state: it cannot be resumed mid-episode")
    episode_log.episode, episode_log.obs = stored, obs
    episode_log.episodic_return, episode_log.episodic_length, episode_log.last_return = (
        ckpt["loop"][k] for k in ("episodic_return", "episodic_length", "last_return"))
    for rngs, states in ((env_rngs(env), ckpt["env_rngs"]), (env_rngs(eval_env), ckpt["eval_env_rngs"])):
        for k, rng in rngs.items():
            set_rng(rng, states[k])
    rng = ckpt["rng"]
    random.setstate((rng["python"][0], tuple(rng["python"][1]), rng["python"][2]))
    np.random.set_state(rng["numpy"])
    torch.set_rng_state(rng["torch"])
    if rng["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    return obs
