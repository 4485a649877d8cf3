"""The README's smoke table and its Walker2d estimate: what each script's short command costs, measured.

Runs every smoke command of the README (SMOKE below; tests/test_docs.py checks that the README shows exactly these)
one after the other, each in a fresh temporary folder with one thread, and reports its CPU time (user + sys of
the child, what a step costs) and wall time (what this machine took, other jobs included). Then the rate behind
the README's time estimate for the paper's main run: `sac_doubel.py` on Walker2d-v4, environment steps per
CPU-second between environment steps 2000 and 6000 (learning starts at 1000).

    python benchmarks/smoke_times.py                                  # prints the table
    python benchmarks/smoke_times.py --out runs_benchmark/smoke_times.md
"""

import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CLOCKED, ROOT, fail, parse_flags, provenance, run_checked  # noqa: E402

SMOKE_FLAGS = "--total-timesteps 3000 --learning-starts 1000 --eval-every 1000 --threads 1"
SMOKE = (
    ("SAC", f"python sac.py --env-id Hopper-v4 {SMOKE_FLAGS}"),
    ("DouBel", f"python sac_doubel.py --env-id Hopper-v4 {SMOKE_FLAGS}"),
    ("DouBel (NB)", f"python sac_doubel_nb.py --env-id Hopper-v4 {SMOKE_FLAGS}"),
    ("SAC + BC", f"python sac_bc.py --env-id Hopper-v4 {SMOKE_FLAGS}"),
    ("DQN", f"python dqn.py --env-id CartPole-v1 {SMOKE_FLAGS}"),
    ("DQN + DouBel", f"python dqn_doubel.py --env-id CartPole-v1 {SMOKE_FLAGS}"),
    ("offline DouBel", "python fqe_offline.py --dataset datasets/tiny_chain.npz --algo doubel --target-every 1 --lam 1 "
                       "--num-steps 1200 --lr 1e-3 --batch-size 32 --out-json runs/doubel.json"),
)
RATE_CMD = ["sac_doubel.py", "--env-id", "Walker2d-v4", "--total-timesteps", "6000", "--learning-starts", "1000",
            "--eval-every", "0", "--log-every", "500", "--threads", "1"]


@dataclass
class Args:
    out: str = ""
    """markdown file to write (empty: print only); it must not exist unless --overwrite"""
    overwrite: bool = False
    """allow --out to replace an existing file"""
    skip_rate: bool = False
    """skip the Walker2d-v4 rate (about 2 minutes of CPU)"""


def timed(command):
    """(CPU seconds, wall seconds) of one smoke command, run from a fresh folder holding the repository's files."""
    argv = command.split()
    with tempfile.TemporaryDirectory() as cwd:
        (Path(cwd) / "datasets").mkdir()
        shutil.copy(ROOT / "datasets" / "tiny_chain.npz", Path(cwd) / "datasets")
        argv = [sys.executable, str(ROOT / argv[1]), *argv[2:]]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.time()
        proc = subprocess.run(argv, cwd=cwd, capture_output=True, text=True,
                              env=dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1"))
        wall = time.time() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        print("\n".join(proc.stderr.strip().splitlines()[-5:]), file=sys.stderr)
        fail(f"`{command}` failed with exit code {proc.returncode}", code=1)
    return after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime, wall


def walker_rate():
    """Environment steps per CPU-second of sac_doubel.py on Walker2d-v4 between steps 2000 and 6000."""
    with tempfile.TemporaryDirectory() as cwd:
        proc = run_checked([sys.executable, "-c", CLOCKED, str(ROOT / RATE_CMD[0]), *RATE_CMD[1:]], cwd, 1)
    clock = {int(w[1]): float(w[3]) for w in map(str.split, proc.stdout.splitlines()) if w[:1] == ["CLOCK"]}
    return (6000 - 2000) / (clock[6000] - clock[2000])


def main(args):
    if args.out and Path(args.out).exists() and not args.overwrite:
        fail(f"{args.out} exists; pass --overwrite to replace it")
    if args.out and not os.access(Path(args.out).resolve().parent, os.W_OK):
        fail(f"cannot write {args.out}")
    prov = provenance()
    load = os.getloadavg()[0]
    rows = []
    for name, command in SMOKE:
        cpu, wall = timed(command)
        rows.append((name, command, cpu, wall))
        print(f"{name}: {cpu:.0f} s CPU, {wall:.0f} s wall", flush=True)
    rate = None if args.skip_rate else walker_rate()
    out = ["# What the README's commands cost", "",
           f"Command: `python benchmarks/smoke_times.py {' '.join(sys.argv[1:])}`  ",
           f"Commit `{prov['commit']}`; {prov['machine']}; Python {prov['python']}, torch {prov['torch']}; "
           f"{prov['date']}; 1-minute load average {load:.2f} at the start, {os.getloadavg()[0]:.2f} at the end.", "",
           "Each command ran once, seed 1, one thread, from a fresh folder. CPU time is user + sys of the process;",
           "wall time is what this machine took, with whatever else it was running. Machines differ in speed; the",
           "last column, each command's CPU time over SAC's on the same machine, is what carries over to another.", "",
           "| script | smoke command | CPU time (wall time) | CPU time relative to SAC's |", "|---|---|---|---|"]
    sac_cpu = rows[0][2]  # SMOKE starts with SAC
    out += [f"| {name} | `{command}` | {cpu:.0f} s ({wall:.0f} s) | {cpu / sac_cpu:.2f} |"
            for name, command, cpu, wall in rows]
    if rate is not None:
        hours = (1_000_000 - 10_000) / rate / 3600
        out += ["", f"`python {' '.join(RATE_CMD)}`: {rate:.0f} environment steps per CPU-second between steps 2000 "
                f"and 6000, so the paper's 1M-step Walker2d run (`python sac_doubel.py --env-id Walker2d-v4 "
                f"--target-every 10 --lam 0.1 --threads 1`) needs about {hours:.1f} h of learning on one core at "
                "this rate, plus its 100 evaluations."]
    text = "\n".join(out) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main(parse_flags(Args))
