"""Where one loop step of sac.py, sac_doubel.py and sac_doubel_nb.py spends its time, and how far from the limit.

Each script runs unchanged, in this process (`runpy`, as `__main__`, one torch thread), under a tracer that sees
only two frames: the training loop and `update`. Every line of those two is charged with the CPU time until the
next one (its calls included; CPU time, so that other jobs on the machine move it little), and each line belongs
to one phase by its text: env step, action sampling, buffer add, buffer sample, critic step (the target, both
critics' losses, backward, Adam), actor step (actor and temperature losses, backward, Adam), target update,
logging, and the rest of the loop. The first --skip learning steps are not charged. The tracer costs a few
microseconds per line and per Python call; the table gives the untraced CPU time per step of the same command
beside it, so that cost is visible.

By operator: the same command under torch.profiler, the self CPU time of each op summed by group (matmuls,
ReLU forward and backward, copies, Adam), which tells how far the matmuls are from their isolated rate.

The limit: the matmul FLOPs of one step (torch.utils.flop_counter on the script's own steps, forward and
backward, the log steps' extras excluded) over the rate of one core's GEMM at the shapes that dominate
(256 x 256 x 256, fp32 and bf16), measured here.

    python benchmarks/profile_sac.py                   # prints the table
    python benchmarks/profile_sac.py --out benchmarks/results/sac_profile.md
"""

import os
import runpy
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, fail, parse_flags, provenance  # noqa: E402

SCRIPTS = ("sac.py", "sac_doubel.py", "sac_doubel_nb.py")
PHASES = ("env step", "action sampling", "buffer add", "buffer sample", "critic step", "actor step",
          "target update", "logging", "rest of the loop")


@dataclass
class Args:
    scripts: tuple[str, ...] = SCRIPTS
    """the scripts to profile, in the repository root"""
    script_dir: str = str(ROOT)
    """folder that holds the scripts (the repository root; or patched copies, to try a change)"""
    env_id: str = "Hopper-v4"
    """environment of every run"""
    learning_starts: int = 1000
    """random steps before learning (not charged)"""
    steps: int = 1000
    """learning steps per run"""
    skip: int = 200
    """learning steps not charged at the start of each run (allocator and cache warm-up)"""
    target_every: int = 0
    """--target-every of every run (0: Polyak, as stable-baselines3)"""
    log_every: int = 250
    """--log-every of every run"""
    extra: str = ""
    """more flags for every script, e.g. '--bf16'"""
    out: str = ""
    """markdown file to write (empty: print only); it must not exist unless --overwrite"""
    overwrite: bool = False
    """allow --out to replace an existing file"""
    child: str = ""
    """internal: profile this one script in this process and print its phase times"""


def classify(fn, text, in_critic):
    """The phase of one source line of the loop (`fn` '<module>') or of `update`."""
    if fn == "update":
        return "critic step" if in_critic else "actor step"
    t = text.strip()
    if "env.step(" in t or "env.reset(" in t or "reset_env(" in t:
        return "env step"
    if "actor(" in t or ".cpu().numpy()" in t or "action_space.sample()" in t:
        return "action sampling"
    if "rb.add(" in t:
        return "buffer add"
    if "rb.sample(" in t:
        return "buffer sample"
    if "target_param" in t or "target_every" in t or "gradient_steps" in t:
        return "target update"
    if any(w in t for w in ("writer.", "log_every", "bellman_error", "print(", "sps", "check_finite", ".item()")):
        return "logging"
    return "rest of the loop"


def profile_child(args):
    """Run one script under the line tracer; print 'phase seconds' lines and the number of charged steps."""
    import torch

    torch.set_num_threads(1)
    path = str(Path(args.script_dir) / args.child)
    lines = Path(path).read_text().splitlines()
    # the actor step of `update` starts with the line that samples a ~ pi(.|s) for the actor's loss
    critic_end = next(i for i, t in enumerate(lines) if "actor(data.observations)" in t)
    clock = time.process_time  # CPU time: what a phase costs, whatever share of the cores other jobs take
    phase_of = {}
    totals = dict.fromkeys(PHASES, 0.0)
    state = {"key": None, "t": 0.0, "charging": False, "steps": 0, "stack": []}
    starts = args.learning_starts + args.skip

    def charge(now):
        if state["key"] is not None and state["charging"]:
            totals[state["key"]] += now - state["t"]
        state["t"] = now

    def local(frame, event, arg):
        now = clock()
        charge(now)
        if event == "line":
            key = (frame.f_code.co_name, frame.f_lineno)
            if key not in phase_of:
                phase_of[key] = classify(key[0], lines[key[1] - 1], key[1] <= critic_end)
            state["key"] = phase_of[key]
            if key[0] == "<module>" and "global_step" in frame.f_locals:
                step = frame.f_locals["global_step"]
                state["charging"] = starts < step <= args.learning_starts + args.steps
                state["steps"] = max(0, min(step, args.learning_starts + args.steps) - starts)
        elif event == "return":
            state["stack"].pop()
            if state["stack"]:
                caller = state["stack"][-1]
                state["key"] = phase_of.get((caller.f_code.co_name, caller.f_lineno), state["key"])
        state["t"] = clock()
        return local

    def tracer(frame, event, arg):
        if frame.f_code.co_filename == path and frame.f_code.co_name in ("<module>", "update"):
            state["stack"].append(frame)
            return local
        return None

    sys.argv = [path, "--env-id", args.env_id, "--threads", "1", "--total-timesteps",
                str(args.learning_starts + args.steps), "--learning-starts", str(args.learning_starts),
                "--eval-every", "0", "--log-every", str(args.log_every), "--target-every", str(args.target_every),
                *args.extra.split()]
    sys.settrace(tracer)
    try:
        runpy.run_path(path, run_name="__main__")
    finally:
        sys.settrace(None)
    for phase in PHASES:
        print(f"PHASE {phase}={totals[phase]}")
    print(f"STEPS {state['steps']}")


# Runs a script unchanged as __main__, printing this process's CPU time whenever the script logs losses/qf_loss.
CLOCKED = """
import runpy, sys, time
from torch.utils.tensorboard import SummaryWriter
add_scalar = SummaryWriter.add_scalar
def clocked(self, tag, value, step=None, *args, **kwargs):
    if tag == "losses/qf_loss":
        print(f"CLOCK {step} {time.process_time()}", flush=True)
    return add_scalar(self, tag, value, step, *args, **kwargs)
SummaryWriter.add_scalar = clocked
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def untraced_sps(script, args, cwd):
    """Learning-phase steps per CPU-second of the same command without the tracer."""
    cmd = [sys.executable, "-c", CLOCKED, str(Path(args.script_dir) / script), "--env-id", args.env_id, "--threads",
           "1",
           "--total-timesteps", str(args.learning_starts + args.steps), "--learning-starts", str(args.learning_starts),
           "--eval-every", "0", "--log-every", str(args.log_every), "--target-every", str(args.target_every),
           *args.extra.split()]
    proc = run_checked(cmd, cwd)
    clock = [(int(w[1]), float(w[2])) for w in map(str.split, proc.stdout.splitlines()) if w[:1] == ["CLOCK"]]
    clock = [c for c in clock if c[0] > args.learning_starts + args.skip]
    return (clock[-1][0] - clock[0][0]) / (clock[-1][1] - clock[0][1])


def script_name(cmd):
    return next((Path(c).name for c in cmd[1:] if c.endswith(".py")), "a child")


def run_checked(cmd, cwd):
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = " | ".join(proc.stderr.strip().splitlines()[-3:])
        fail(f"{script_name(cmd)} failed (exit {proc.returncode}): {tail}", code=1)
    return proc


def matmul_flops(script, args):
    """Matmul FLOPs of one learning step (non-log), from torch's FLOP counter on the script's own run."""
    code = (
        "import runpy, sys, torch\n"
        "from torch.utils.flop_counter import FlopCounterMode\n"
        "torch.set_num_threads(1)\n"
        f"path = {str(Path(args.script_dir) / script)!r}\n"
        "def run(n):\n"
        f"    sys.argv = [path, '--env-id', {args.env_id!r}, '--threads', '1', '--total-timesteps', str(100 + n),\n"
        f"                '--learning-starts', '100', '--eval-every', '0', '--log-every', '100000',\n"
        f"                '--target-every', {str(args.target_every)!r}, *{args.extra.split()!r}]\n"
        "    with FlopCounterMode(display=False) as fc:\n"
        "        runpy.run_path(path, run_name='__main__')\n"
        "    return fc.get_total_flops()\n"
        "print('FLOPS', (run(30) - run(10)) / 20)\n"
    )
    import tempfile

    with tempfile.TemporaryDirectory() as cwd:
        proc = run_checked([sys.executable, "-c", code], cwd)
    return float(next(line.split()[1] for line in proc.stdout.splitlines() if line.startswith("FLOPS")))


# Operator groups of the torch.profiler table: self CPU time of each aten op / optimizer call, summed by group.
OP_GROUPS = (
    ("matmul (mm, addmm, bmm)", ("aten::mm", "aten::addmm", "aten::bmm")),
    ("ReLU and its backward", ("aten::clamp_min", "aten::relu", "aten::threshold_backward")),
    ("copies and casts (incl. addmm's bias broadcast)", ("aten::copy_", "aten::_to_copy", "aten::cat")),
    ("Adam and zero_grad", ("Optimizer.", "aten::_fused_adam_", "aten::_foreach_")),
)


def op_breakdown(script, args):
    """CPU ms per learning step by operator group: the script's run under torch.profiler (CPU activities)."""
    code = (
        "import runpy, sys, torch\n"
        "from torch.profiler import profile, ProfilerActivity\n"
        "torch.set_num_threads(1)\n"
        f"path = {str(Path(args.script_dir) / script)!r}\n"
        f"sys.argv = [path, '--env-id', {args.env_id!r}, '--threads', '1', '--total-timesteps',\n"
        f"            '{args.learning_starts + args.steps}', '--learning-starts', '{args.learning_starts}',\n"
        f"            '--eval-every', '0', '--log-every', '{args.log_every}',\n"
        f"            '--target-every', '{args.target_every}',\n"
        f"            *{args.extra.split()!r}]\n"
        "with profile(activities=[ProfilerActivity.CPU]) as prof:\n"
        "    runpy.run_path(path, run_name='__main__')\n"
        "for e in prof.key_averages():\n"
        "    print('OP', e.key.replace(' ', '_'), e.self_cpu_time_total)\n"
    )
    import tempfile

    with tempfile.TemporaryDirectory() as cwd:
        proc = run_checked([sys.executable, "-c", code], cwd)
    ops = {w[1]: float(w[2]) for w in map(str.split, proc.stdout.splitlines()) if w[:1] == ["OP"]}
    groups = {}
    for name, prefixes in OP_GROUPS:
        groups[name] = sum(v for k, v in ops.items() if any(k == p or (p.endswith(("_", ".")) and k.startswith(p))
                                                              for p in prefixes))
    groups["everything else"] = sum(ops.values()) - sum(groups.values())
    return {k: v / 1000 / args.steps for k, v in groups.items()}  # microseconds in all -> ms per learning step


def gemm_rate(dtype_name, n=256, reps=2000):
    """GFLOP/s (per CPU-second) of one core for an n x n x n matmul of the given dtype (median of 5 blocks)."""
    import torch

    torch.set_num_threads(1)
    dtype = getattr(torch, dtype_name)
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    for _ in range(50):
        a @ b
    rates = []
    for _ in range(5):
        start = time.process_time()
        for _ in range(reps // 5):
            a @ b
        rates.append(2 * n**3 * (reps // 5) / (time.process_time() - start) / 1e9)
    return statistics.median(rates)


def main(args):
    if args.child:
        return profile_child(args)
    for name in ("steps", "learning_starts", "log_every"):
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if not 0 <= args.skip < args.steps:
        fail(f"--skip must be in [0, --steps), got {args.skip}")
    if args.steps - args.skip < 2 * args.log_every:
        fail("--steps minus --skip must cover at least two --log-every windows (the untraced rate needs them)")
    for script in args.scripts:
        if not (Path(args.script_dir) / script).is_file():
            fail(f"no script {script} in {args.script_dir}")
    if args.out and Path(args.out).exists() and not args.overwrite:
        fail(f"{args.out} exists; pass --overwrite to replace it")
    if args.out and not os.access(Path(args.out).resolve().parent, os.W_OK):
        fail(f"cannot write {args.out}")
    import tempfile

    prov = provenance()
    fp32, bf16 = gemm_rate("float32"), gemm_rate("bfloat16")
    rows = {}
    for script in args.scripts:
        with tempfile.TemporaryDirectory() as cwd:
            cmd = [sys.executable, __file__, "--child", script, "--script-dir", args.script_dir, "--env-id",
                   args.env_id, "--learning-starts",
                   str(args.learning_starts), "--steps", str(args.steps), "--skip", str(args.skip),
                   "--target-every", str(args.target_every), "--log-every", str(args.log_every)]
            if args.extra:
                cmd += ["--extra", args.extra]
            proc = run_checked(cmd, cwd)
        times = {}
        for line in proc.stdout.splitlines():
            if line.startswith("PHASE "):
                phase, value = line[6:].rsplit("=", 1)
                times[phase] = float(value)
            elif line.startswith("STEPS "):
                steps = int(line.split()[1])
        with tempfile.TemporaryDirectory() as cwd:
            sps = untraced_sps(script, args, cwd)
        flops = matmul_flops(script, args)
        rows[script] = ({k: 1000 * v / steps for k, v in times.items()}, sps, flops, op_breakdown(script, args))
        ms = rows[script][0]
        print(f"{script}: " + ", ".join(f"{k} {v:.2f} ms" for k, v in ms.items())
              + f"; traced {sum(ms.values()):.2f} ms/step, untraced {1000 / sps:.2f} ms/step; "
              f"{flops / 1e6:.0f} MFLOP/step", flush=True)

    command = "python benchmarks/profile_sac.py " + " ".join(sys.argv[1:])
    out = ["# SAC family: where one learning step spends its time", "",
           f"Command: `{command}`  ",
           f"Commit `{prov['commit']}`; {prov['machine']}; Python {prov['python']}, torch {prov['torch']}; "
           f"{prov['date']}; 1-minute load average at the end {os.getloadavg()[0]:.2f}.  ",
           f"{args.env_id}, {args.learning_starts} random steps, then {args.steps} learning steps of which the "
           f"first {args.skip} are not charged; --target-every {args.target_every}, --log-every {args.log_every}, "
           f"one torch thread, seed 1{', flags ' + repr(args.extra) if args.extra else ''}.",
           "", "CPU milliseconds per learning step, by phase (line tracer; see the docstring of the script):", "",
           "| phase | " + " | ".join(f"`{s}`" for s in args.scripts) + " |",
           "|---|" + "---|" * len(args.scripts)]
    for phase in PHASES:
        out.append(f"| {phase} | " + " | ".join(f"{rows[s][0][phase]:.2f}" for s in args.scripts) + " |")
    out.append("| **total, traced** | " + " | ".join(f"**{sum(rows[s][0].values()):.2f}**" for s in args.scripts)
               + " |")
    out.append("| total, untraced (same command, no tracer, CPU time) | "
               + " | ".join(f"{1000 / rows[s][1]:.2f}" for s in args.scripts) + " |")
    out += ["", f"Physical limit of the matmuls on one core: GEMM 256x256x256 measured at {fp32:.0f} GFLOP/s fp32 "
            f"and {bf16:.0f} GFLOP/s bf16 (AMX where the CPU has it).", "",
            "| | " + " | ".join(f"`{s}`" for s in args.scripts) + " |", "|---|" + "---|" * len(args.scripts),
            "| matmul MFLOP per learning step (forward + backward, flop counter) | "
            + " | ".join(f"{rows[s][2] / 1e6:.0f}" for s in args.scripts) + " |",
            "| matmul time at the fp32 GEMM rate, ms | "
            + " | ".join(f"{rows[s][2] / fp32 / 1e6:.2f}" for s in args.scripts) + " |",
            "| matmul time at the bf16 GEMM rate, ms | "
            + " | ".join(f"{rows[s][2] / bf16 / 1e6:.2f}" for s in args.scripts) + " |",
            "| critic + actor step measured, ms | "
            + " | ".join(f"{rows[s][0]['critic step'] + rows[s][0]['actor step']:.2f}" for s in args.scripts) + " |"]
    out += ["", "CPU milliseconds per learning step by operator (self time of each op in torch.profiler over the "
            "whole run, random steps included, divided by the learning steps; the profiler adds about a "
            "microsecond per op):", "",
            "| operators | " + " | ".join(f"`{s}`" for s in args.scripts) + " |", "|---|" + "---|" * len(args.scripts)]
    for group in rows[args.scripts[0]][3]:
        out.append(f"| {group} | " + " | ".join(f"{rows[s][3][group]:.2f}" for s in args.scripts) + " |")
    out.append("| **all torch ops** | " + " | ".join(f"**{sum(rows[s][3].values()):.2f}**" for s in args.scripts)
               + " |")
    text = "\n".join(out) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main(parse_flags(Args))
