"""Steps per second of stable-baselines3 SAC, sac.py, sac_doubel.py and sac_doubel_nb.py, side by side in one run.

Every program runs as a subprocess with one torch thread (OMP_NUM_THREADS=1, --threads 1 or
torch.set_num_threads(1)), the same environment and the same settings: Polyak 0.005 (--target-every 0, or
--target-every N for our three), batch 256, Adam 3e-4, 2x256 networks, MBPO's target entropy, one gradient step per
environment step after --warmup uniformly random steps. The timed window is the same for all: from the end of
learning step --skip to the end of learning step --steps. Our scripts run unchanged as `__main__` in a child that
reads the clocks whenever the script logs losses/qf_loss (every 250 steps); stable-baselines3's window is read by
a callback at the same two environment steps. Two clocks: the wall clock (what a user waits for) and the child's
CPU time (what a step costs, much less sensitive to how many other jobs share the cores). The programs take
turns, one run each per round, the order rotating, so that the machine's load hits all alike; the figures are
medians over the rounds. Load averages and the other busy processes are recorded in the report, because on a
shared machine they move the absolute numbers.

    python benchmarks/sac_speed.py                                   # prints the table, writes nothing
    python benchmarks/sac_speed.py --out benchmarks/results/sac_speed.md --overwrite
    python benchmarks/sac_speed.py --programs "stable-baselines3 SAC" sac.py "sac.py --bf16"   # the opt-in bf16
    python benchmarks/sac_speed.py --learning-check                  # does --bf16 learn as fp32 does? (hours)
    python benchmarks/sac_speed.py --learning-check --check-dir benchmarks/results --check-seeds 4 5 6  # extend ours

The learning check (`--learning-check`) runs sac_doubel.py (--check-script) for 30K steps (10K random, 20K learning)
on Hopper-v4 and Walker2d-v4, seeds 1-3, fp32 and --bf16, ONE run at a time, one thread each; each finished run
is kept as JSON in <check-dir>/speed_learning_check_raw/ (so the check resumes where it stopped), and the report
<check-dir>/speed_learning_check.md + .png (final returns, Bellman-error curves) is rewritten after every run.
The committed check is --check-dir benchmarks/results (from the repository root); the default, runs_benchmark,
leaves it alone.

Needs `pip install -r benchmarks/requirements-speed.txt` (stable-baselines3, a benchmark-only dependency).
"""

import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CLOCKED, ROOT, fail, parse_flags, provenance, run_checked, shown_dir, shown_path  # noqa: E402

SB3 = "stable-baselines3 SAC"
OURS = ("sac.py", "sac_doubel.py", "sac_doubel_nb.py")
LOG_EVERY = 250
# MBPO's target entropies, as in our scripts (Table 3 of the paper); -dim(A) elsewhere
MBPO_TARGET_ENTROPY = {"Hopper": -1.0, "Walker2d": -3.0, "Ant": -4.0, "HalfCheetah": -3.0, "Humanoid": -2.0}


@dataclass
class Args:
    env_id: str = "Hopper-v4"
    """environment of every run"""
    warmup: int = 1000
    """uniformly random environment steps before learning starts (not timed)"""
    steps: int = 2000
    """learning steps per run (a multiple of 250)"""
    skip: int = 250
    """learning steps at the start of each run that are not timed (a multiple of 250, below --steps)"""
    rounds: int = 3
    """runs of each program; the figure is the median"""
    threads: int = 1
    """torch threads of every run (and OMP_NUM_THREADS)"""
    target_every: int = 0
    """--target-every of our scripts (0: Polyak with tau 0.005, as stable-baselines3)"""
    programs: tuple[str, ...] = (SB3, *OURS)
    """programs to run: 'stable-baselines3 SAC' or one of our scripts, each optionally with its own flags
    ('sac_doubel.py --bf16', 'sac.py --threads 2')"""
    script_dir: str = str(ROOT)
    """folder that holds our three scripts (the repository root; or patched copies, to try a change)"""
    extra: str = ""
    """more flags for our scripts only, e.g. '--bf16' or '--compile'"""
    out: str = ""
    """markdown file to write (empty: print only); an existing file is kept unless --overwrite"""
    overwrite: bool = False
    """allow --out to replace an existing file"""
    learning_check: bool = False
    """run the learning check of --bf16 instead of the speed benchmark (see the docstring)"""
    check_script: str = "sac_doubel.py"
    """script of the learning check (in --script-dir)"""
    check_envs: tuple[str, ...] = ("Hopper-v4", "Walker2d-v4")
    """environments of the learning check"""
    check_seeds: tuple[int, ...] = (1, 2, 3)
    """seeds of the learning check"""
    check_steps: int = 30_000
    """environment steps of each learning-check run"""
    check_dir: str = "runs_benchmark"
    """learning check: folder of its runs (speed_learning_check_raw/) and report (ours: benchmarks/results)"""
    report_only: bool = False
    """learning check: rewrite the report from the runs kept so far, run nothing"""
    sb3_child: bool = False
    """internal: run stable-baselines3 once in this process and print its steps/s"""


def target_entropy(env_id, act_dim):
    return MBPO_TARGET_ENTROPY.get(env_id.split("-")[0], -float(act_dim))


def sb3_child(args):
    """One stable-baselines3 SAC run; prints 'SPS wall <steps/s>' and 'SPS cpu <steps/CPU-s>' of the window."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(args.threads)
    start, end = args.warmup + args.skip, args.warmup + args.steps
    clock = {}

    class Clock(BaseCallback):
        """Reads the clock after environment steps `start` and `end` (SB3 trains after each step's callback)."""

        def _on_step(self):
            if self.num_timesteps in (start, end):
                clock[self.num_timesteps] = time.perf_counter(), time.process_time()
            return True

    env = gym.make(args.env_id)
    model = SAC("MlpPolicy", env, learning_rate=3e-4, buffer_size=1_000_000, learning_starts=args.warmup,
                batch_size=256, tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1,
                target_entropy=target_entropy(args.env_id, env.action_space.shape[0]),
                policy_kwargs=dict(net_arch=[256, 256]), seed=1, device="cpu", verbose=0)
    model.learn(total_timesteps=end, callback=Clock())
    for i, what in enumerate(("wall", "cpu")):
        print(f"SPS {what} {(end - start) / (clock[end][i] - clock[start][i])}")


def check(args):
    """Bad input stops here, before any run: one line on stderr, exit 2."""
    for name in ("warmup", "steps", "rounds", "threads"):
        if getattr(args, name) <= 0:
            fail(f"--{name} must be > 0, got {getattr(args, name)}")
    if args.steps % LOG_EVERY or args.skip % LOG_EVERY or not 0 <= args.skip < args.steps:
        fail(f"--steps and --skip must be multiples of {LOG_EVERY} with 0 <= --skip < --steps, "
             f"got --steps {args.steps} --skip {args.skip}")
    if args.target_every < 0:
        fail(f"--target-every must be >= 0, got {args.target_every}")
    if not args.programs or len(set(args.programs)) != len(args.programs):
        fail("--programs must name at least one program, each once")
    for program in args.programs:
        name, flags, threads = parse_program(program, args.threads)
        if name != SB3 and name not in OURS:
            fail(f"unknown program {program!r}; a program is one of {[SB3, *OURS]}, then flags for it")
        if name == SB3 and flags:
            fail(f"{program!r}: stable-baselines3 takes no flags but --threads")
        if threads < 0 or (threads == 0 and name == SB3):
            fail(f"{program!r}: --threads must be > 0 (or 0, torch's default of all cores, for our scripts)")
        if name != SB3 and not (Path(args.script_dir) / name).is_file():
            fail(f"{name} is not in {args.script_dir}")
    if SB3 in args.programs:
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            fail("stable-baselines3 is not installed: pip install -r benchmarks/requirements-speed.txt")
    import warnings

    import gymnasium as gym

    if args.env_id not in gym.registry:
        fail(f"unknown environment '{args.env_id}'")
    with warnings.catch_warnings():  # gymnasium's deprecation notice of the -v4 ids: not this benchmark's news
        warnings.simplefilter("ignore")
        action_space = gym.make(args.env_id).action_space
    if not isinstance(action_space, gym.spaces.Box):
        fail(f"{args.env_id} has no continuous (Box) action space")
    if args.out:
        out = Path(args.out)
        if out.exists() and not args.overwrite:
            fail(f"{args.out} exists; pass --overwrite to replace it")
        if not out.resolve().parent.is_dir() or not os.access(out.resolve().parent, os.W_OK):
            fail(f"cannot write {args.out} (no such folder, or not writable)")


def parse_program(program, default_threads):
    """'sac.py --bf16 --threads 2' -> ('sac.py', ['--bf16'], 2): a program, its own flags, its thread count."""
    name = SB3 if program.startswith(SB3) else program.split()[0] if program.split() else ""
    words = program[len(name):].split()
    threads = default_threads
    if "--threads" in words:
        i = words.index("--threads")
        try:
            threads = int(words[i + 1])
        except (IndexError, ValueError):
            threads = 0
        words = words[:i] + words[i + 2:]
    return name, words, threads




def run_once(program, args):
    """(steps per second, steps per CPU-second) of one run of `program` over the timed window."""
    name, flags, threads = parse_program(program, args.threads)
    start, end = args.warmup + args.skip, args.warmup + args.steps
    with tempfile.TemporaryDirectory() as cwd:
        if name == SB3:
            cmd = [sys.executable, __file__, "--sb3-child", "--env-id", args.env_id, "--warmup", str(args.warmup),
                   "--steps", str(args.steps), "--skip", str(args.skip), "--threads", str(threads)]
            proc = run_checked(cmd, cwd, threads, label=program)
            sps = {w[1]: float(w[2]) for w in map(str.split, proc.stdout.splitlines()) if w[:1] == ["SPS"]}
            return sps["wall"], sps["cpu"]
        cmd = [sys.executable, "-c", CLOCKED, str(Path(args.script_dir) / name), "--env-id", args.env_id,
               "--threads", str(threads), "--total-timesteps", str(end), "--learning-starts", str(args.warmup),
               "--eval-every", "0", "--log-every", str(LOG_EVERY), "--target-every", str(args.target_every),
               *args.extra.split(), *flags]
        proc = run_checked(cmd, cwd, threads, label=program)
    clock = {int(w[1]): (float(w[2]), float(w[3])) for w in map(str.split, proc.stdout.splitlines())
             if w[:1] == ["CLOCK"]}
    if start not in clock or end not in clock:
        fail(f"{program} logged no losses/qf_loss at steps {start} and {end}", code=1)
    return tuple((end - start) / (clock[end][i] - clock[start][i]) for i in (0, 1))


def busy_processes(limit=6):
    """The processes using the most CPU right now, other than this benchmark's (for the report)."""
    ps = subprocess.run(["ps", "-eo", "pid,ppid,pcpu,args", "--sort=-pcpu"], capture_output=True, text=True).stdout
    mine = {os.getpid()}
    rows = []
    for line in ps.splitlines()[1:]:
        pid, ppid, pcpu, cmd = line.split(None, 3)
        if int(pid) in mine or int(ppid) in mine or float(pcpu) < 5 or cmd.startswith("ps "):
            continue
        cmd = " ".join(Path(w).name if w.startswith("/") else w for w in cmd.split()[:4])
        rows.append(f"{cmd[:70]} ({pcpu}%)")
    return rows[:limit]

VARIANT_FLAGS = {"fp32": [], "bf16": ["--bf16"]}


def check_paths(args):
    """(folder of the learning check's runs, its report) under --check-dir."""
    return Path(args.check_dir) / "speed_learning_check_raw", Path(args.check_dir) / "speed_learning_check.md"


def learning_check(args):
    """Run the missing learning-check runs one at a time, rewriting the report after each."""
    import hashlib
    import json

    from common import read_scalars

    script = Path(args.script_dir) / args.check_script
    if not script.is_file():
        fail(f"{script} does not exist")
    if args.check_steps <= 10_000 or not args.check_seeds or not args.check_envs:
        fail("--check-steps must be > 10000 (the scripts' --learning-starts), with at least one seed and env")
    check_raw, _ = check_paths(args)
    try:
        if not args.report_only:  # --report-only makes no folder
            check_raw.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        fail(f"cannot write to --check-dir {args.check_dir}: {e.strerror}")
    if check_raw.exists() and not (os.access(check_raw, os.W_OK) and os.access(check_raw.parent, os.W_OK)):
        fail(f"cannot write to --check-dir {args.check_dir}")
    jobs = [(env_id, variant, seed) for seed in args.check_seeds for env_id in args.check_envs
            for variant in VARIANT_FLAGS]
    for env_id, variant, seed in [] if args.report_only else jobs:
        out = check_raw / f"{env_id}__{variant}__{seed}.json"
        if out.exists():
            continue
        cmd = [sys.executable, str(script), "--env-id", env_id, "--seed", str(seed), "--threads", "1",
               "--total-timesteps", str(args.check_steps), "--eval-every", "5000", "--eval-episodes", "5",
               *VARIANT_FLAGS[variant]]
        start = time.time()
        with tempfile.TemporaryDirectory() as cwd:
            run_checked(cmd, cwd, 1)
            (run_dir,) = list((Path(cwd) / "runs").iterdir())
            scalars = read_scalars(run_dir)
        record = {"env_id": env_id, "variant": variant, "seed": seed, "wall_s": time.time() - start,
                  "command": " ".join([Path(c).name if i < 2 else c for i, c in enumerate(cmd)]),
                  "script": shown_path(script), "script_sha256": hashlib.sha256(script.read_bytes()).hexdigest()[:12],
                  "provenance": provenance(), "load_average_end": os.getloadavg()[0],
                  "curves": {tag: scalars[tag] for tag in ("eval/episodic_return", "losses/bellman_error",
                                                           "losses/qf_loss", "charts/episodic_return")}}
        tmp = out.with_suffix(".tmp")
        tmp.write_text(json.dumps(record))
        tmp.rename(out)
        final = record["curves"]["eval/episodic_return"][-1][1]
        print(f"{env_id} {variant} seed {seed}: final eval return {final:.1f} ({record['wall_s']:.0f} s)", flush=True)
        learning_check_report(args)
    learning_check_report(args)


def learning_check_report(args):
    """<check-dir>/speed_learning_check.md and .png from the runs kept in <check-dir>/speed_learning_check_raw/."""
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    check_raw, check_md = check_paths(args)
    runs = [json.loads(p.read_text()) for p in sorted(check_raw.glob("*.json"))]
    if not runs:
        print("no learning-check runs yet")
        return
    envs = [e for e in args.check_envs if any(r["env_id"] == e for r in runs)]
    lines = ["# Learning check of --bf16: fp32 and bf16 side by side", "",
             f"Command: `python benchmarks/sac_speed.py --learning-check --check-dir {args.check_dir}` (one run at a "
             "time; each run's own command, commit, machine and script checksum in `speed_learning_check_raw/*.json`)."
             "  ",
             "Script(s): " + ", ".join(sorted({f"{Path(r['script']).name} (sha256 {r['script_sha256']}, "
                                                f"commit {r['provenance']['commit']})" for r in runs})) + ".  ",
             "Machine(s): " + "; ".join(sorted({r["provenance"]["machine"] for r in runs})) + ".  ",
             f"Each run: {args.check_steps} environment steps (10K uniformly random, then one gradient step per step),"
             " one torch thread, deterministic evaluation of 5 episodes every 5000 steps; the Bellman error is "
             "`losses/bellman_error` (squared soft Bellman residual of the current critics on the batch, every "
             "1000 steps).", "",
             "| environment | variant | seeds done | final eval return, each seed | mean | Bellman error, mean of the "
             "last 5 logs, each seed | learning steps/s, each seed |", "|---|---|---|---|---|---|---|"]
    for env_id in envs:
        for variant in VARIANT_FLAGS:
            rs = sorted((r for r in runs if r["env_id"] == env_id and r["variant"] == variant),
                        key=lambda r: r["seed"])
            if not rs:
                lines.append(f"| {env_id} | {variant} | 0 | - | - | - | - |")
                continue
            finals = [r["curves"]["eval/episodic_return"][-1][1] for r in rs]
            be = [np.mean([v for _, v in r["curves"]["losses/bellman_error"][-5:]]) for r in rs]
            sps = [(args.check_steps - 10_000) / r["wall_s"] for r in rs]
            lines.append(f"| {env_id} | {variant} | {', '.join(str(r['seed']) for r in rs)} | "
                         f"{', '.join(f'{v:.1f}' for v in finals)} | {np.mean(finals):.1f} | "
                         f"{', '.join(f'{v:.3g}' for v in be)} | {', '.join(f'{v:.0f}' for v in sps)} |")
    lines += ["", "Steps/s here are wall-clock over the whole run (random steps, evaluations and a machine shared "
              "with other jobs included): a rough figure; `sac_speed.py` measures speed properly.", "",
              "![fp32 vs bf16](speed_learning_check.png)", ""]
    fig, axes = plt.subplots(len(envs), 2, figsize=(11, 3.6 * len(envs)), squeeze=False)
    colors = {"fp32": "tab:blue", "bf16": "tab:orange"}
    for row, env_id in enumerate(envs):
        for col, tag in enumerate(("eval/episodic_return", "losses/bellman_error")):
            ax = axes[row][col]
            for r in runs:
                if r["env_id"] == env_id:
                    xy = np.array(r["curves"][tag])
                    ax.plot(xy[:, 0], xy[:, 1], color=colors[r["variant"]], alpha=0.8, lw=1.2,
                            label=f"{r['variant']} seed {r['seed']}")
            ax.set_title(f"{env_id}: {tag}")
            ax.set_xlabel("environment step")
            if tag == "losses/bellman_error":
                ax.set_yscale("log")
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(check_md.with_suffix(".png"), dpi=110)
    plt.close(fig)
    marker = "<!-- conclusion -->"
    old = check_md.read_text() if check_md.exists() else ""
    conclusion = old[old.index(marker):] if marker in old else f"{marker}\n## Conclusion\n\n(to be written)\n"
    check_md.write_text("\n".join(lines) + "\n" + conclusion)
    print(f"wrote {check_md} ({len(runs)} runs)")


def report(args, prov, results, loads, busy_before, rounds_done):
    """The markdown tables of the rounds done so far; results[program] = [(steps/s, steps/CPU-s), ...]."""
    busy_now = busy_processes()
    command = "python benchmarks/sac_speed.py " + " ".join(a if " " not in a else repr(a) for a in sys.argv[1:])
    timed = args.steps - args.skip
    partial = "" if rounds_done == args.rounds else f" (partial: {rounds_done} of {args.rounds} rounds done)"
    sac = "sac.py" if "sac.py" in results else None
    lines = [
        f"# SAC family and stable-baselines3 SAC: steps per second during learning, one run{partial}",
        "",
        f"Command: `{command}`  ",
        f"Commit `{prov['commit']}`; {prov['machine']}; Python {prov['python']}, torch {prov['torch']}; "
        f"{prov['date']}.  ",
        f"{args.env_id}; {args.warmup} random steps, then {args.steps} learning steps (one gradient step of batch "
        f"256 per environment step), the last {timed} timed; {args.threads} torch thread(s) per run unless the "
        f"program says otherwise; seed 1; our scripts (from {shown_dir(args.script_dir)}) with "
        f"--target-every {args.target_every}{' ' + args.extra if args.extra else ''}; {rounds_done} rounds, the "
        "programs in turn, the order rotating.  ",
        f"1-minute load average before each run: {min(loads):.2f} to {max(loads):.2f} on {os.cpu_count()} cores. "
        "Other busy processes (ps %CPU, averaged over each one's life) at the start: "
        + ("; ".join(busy_before) or "none") + ". Now: " + ("; ".join(busy_now) or "none") + ".",
    ]
    for i, (unit, what) in enumerate((("steps/s", "Wall clock: steps per second, what a user waits for"),
                                      ("steps/CPU-s", "CPU time: steps per CPU-second of the process, what a step "
                                       "costs, much less moved by how many other jobs share the cores"))):
        value = {p: [r[i] for r in rs] for p, rs in results.items()}
        median = {p: statistics.median(v) for p, v in value.items()}

        def per_round(p, q, value=value):
            """Median over the rounds of p's rate over q's in the same round (both under that round's load)."""
            return statistics.median(a / b for a, b in zip(value[p], value[q]))

        lines += ["", f"{what}:", "",
                  f"| program | {unit} (median) | each round | speed vs stable-baselines3 (ratio of medians; median"
                  " of per-round ratios) | time per step vs `sac.py` (same two) |",
                  "|---|---|---|---|---|"]
        for p in args.programs:
            vs_sb3 = f"{median[p] / median[SB3]:.2f}x; {per_round(p, SB3):.2f}x" if SB3 in median else "-"
            vs_sac = f"{median[sac] / median[p]:.2f}x; {per_round(sac, p):.2f}x" if sac else "-"
            name = p if p.startswith(SB3) else f"`{p}`"
            lines.append(f"| {name} | {median[p]:.1f} | {', '.join(f'{v:.1f}' for v in value[p])} | {vs_sb3} "
                         f"| {vs_sac} |")
    lines += ["", "Our speed targets: `sac.py` >= 2x and `sac_doubel.py` >= 1.5x stable-baselines3; DouBel <= 1.2x "
              "and DouBel (NB) <= 1.35x the time per step of `sac.py` (the paper, App. A.1: ~1.2x and ~1.5x)."]
    return "\n".join(lines) + "\n"


def main(args):
    if args.sb3_child:
        return sb3_child(args)
    if args.learning_check:
        return learning_check(args)
    check(args)
    prov = provenance()
    busy_before = busy_processes()
    results = {p: [] for p in args.programs}
    loads = []
    n = len(args.programs)
    for r in range(args.rounds):
        for program in args.programs[r % n:] + args.programs[: r % n]:
            load = os.getloadavg()[0]
            sps = run_once(program, args)
            if not all(math.isfinite(v) and v > 0 for v in sps):
                fail(f"{program} gave a non-finite or non-positive rate ({sps})", code=1)
            results[program].append(sps)
            loads.append(load)
            print(f"round {r + 1}/{args.rounds}: {program:22s} {sps[0]:6.1f} steps/s, {sps[1]:6.1f} steps/CPU-s "
                  f"(load average {load:.2f})", flush=True)
        text = report(args, prov, results, loads, busy_before, r + 1)
        if args.out:  # after every round: a stopped benchmark keeps the rounds it finished
            Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main(parse_flags(Args))
