"""Proof that a change to the scripts computes exactly what an older version computed, bit for bit.

For each script, the version at `--base` (`git show <rev>:<script>`) and the current one (the working tree, or
`--current <file>`) each run one short fixed command (CASES below: learning, an episode boundary, a wrapped replay
buffer, target copies, evaluations, a checkpoint mid-run and one at the end), each from a fresh temporary folder
holding its own copy of the script and of the run module it imports (`runkit.py`, of the same version; none before
it existed), on the CPU with one thread. Then it compares, bit for bit: the exit codes; every
TensorBoard scalar, each tag, step and value, except `charts/SPS` (a clock); everything in the final `checkpoint.pt`
and `model.pt` (networks, optimizers, replay buffer, generators, loop counters, the episode in progress), except
the evaluation environment's action-space generator, which the scripts leave unseeded (SKIPPED_KEYS), with the
flags (`args`) compared on the keys both versions have (a newer version may add a flag, or log a new scalar tag:
listed, not a difference);
`fqe_offline.py`'s `model.pt` and `--out-json` summary, less its `wall_s`. Text summaries (the flags table) are not
compared. Two runs at a time (the machine has two cores).

    python benchmarks/bitwise_check.py --base HEAD                      # the working tree against HEAD, all scripts
    python benchmarks/bitwise_check.py --base HEAD~3 --scripts sac.py dqn.py
    python benchmarks/bitwise_check.py --base HEAD --scripts dqn.py --current <(git show HEAD:dqn.py)  # self-check
    python benchmarks/bitwise_check.py --base HEAD --out-md runs/bitwise_check.md

One line per case, `<script>: identical (N tensors, M scalars)` or `<script>: DIFFERENT: <the first difference>`
(scalars first, the earliest step of any tag; then the files, by key path). Exit 0 when every case is identical,
1 otherwise (a run that fails in both versions is a failure too), 2 on bad input.
"""

import json
import os
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from multiprocessing.pool import ThreadPool
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, fail, parse_flags, provenance, read_scalars  # noqa: E402

SHORT = ("--total-timesteps 1500 --learning-starts 500 --eval-every 500 --eval-episodes 1 --log-every 100 "
         "--checkpoint-every 700 --buffer-size 1000 --batch-size 64 --seed 3 --threads 1 --no-cuda --save-model")
SAC = f"--env-id Hopper-v4 {SHORT}"  # sac.py: Polyak targets every step; the others: copies every 10 steps
DQN = f"{SHORT} --target-every 10 --exploration-fraction 0.5"
FQE = (f"--dataset {ROOT / 'datasets' / 'tiny_chain.npz'} --lam 1 --num-steps 600 --eval-every 50 --lr 1e-3 "
       "--batch-size 32 --seed 3 --threads 1 --no-cuda --save-model --out-json x.json")
CASES = (  # (label, script, flags): the label is the script, and the environment or algorithm where it has two
    ("sac.py", "sac.py", SAC),
    ("sac_doubel.py", "sac_doubel.py", SAC),
    ("sac_doubel_nb.py", "sac_doubel_nb.py", SAC),
    ("sac_bc.py", "sac_bc.py", SAC),
    ("dqn.py", "dqn.py", f"--env-id CartPole-v1 {DQN}"),
    ("dqn_doubel.py", "dqn_doubel.py", f"--env-id CartPole-v1 {DQN}"),
    ("dqn_doubel.py (MinAtar/Breakout-v1)", "dqn_doubel.py", f"--env-id MinAtar/Breakout-v1 {DQN}"),
    ("fqe_offline.py", "fqe_offline.py", f"--algo doubel --target-every 1 {FQE}"),
    ("fqe_offline.py (tts)", "fqe_offline.py", f"--algo tts --target-every 5 {FQE}"),
)
SCRIPTS = tuple(dict.fromkeys(script for _, script, _ in CASES))
MODULES = ("runkit.py",)  # what the scripts import from the repository, copied beside each version's script
SKIPPED_TAGS = {"charts/SPS"}
# Generators that nothing seeds nor draws from, so Gymnasium seeds them from the OS on first use and two runs of one
# version store different states: the evaluation environment's action space (evaluation is deterministic), and in
# MinAtar Gymnasium's np_random (MinAtar's reset(seed) seeds its game.random only, never calling Env.reset(seed)).
# (The scripts seed the evaluation action space since the restructuring of issue 22; older versions do not.) And
# `loop.gradient_steps`, which the DQN scripts stored before that restructuring and derive from the step since: a
# counter that differed would show in every scalar and parameter after the first target copy.
SKIPPED_KEYS = {"eval_env_rngs.action_space", "loop.gradient_steps"}
SKIPPED_MINATAR = {"env_rngs.np_random", "eval_env_rngs.np_random", "episode.rngs.np_random"}


@dataclass
class Args:
    """Runs old and new versions of the scripts and compares them bit for bit (docs: the module's docstring)."""

    base: str = "HEAD"
    """the git revision whose scripts are the reference (`git show <rev>:<script>`); default: HEAD"""
    scripts: list[str] = field(default_factory=lambda: list(SCRIPTS))
    """the scripts to check"""
    current: str | None = None
    """the new version of the one script named by --scripts (None: the working tree's file)"""
    out_md: str | None = None
    """also write a markdown summary to this file"""


def run(source, script, flags, folder, modules):
    """Run `source` (the script's text) as `folder/<script>` from `folder`, with the modules it imports of the same
    version beside it ({file name: text}); returns (exit code, stderr, run dir)."""
    folder.mkdir()
    (folder / script).write_bytes(source)
    for name, text in modules.items():
        (folder / name).write_bytes(text)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONHASHSEED="0")
    try:
        p = subprocess.run([sys.executable, script, *flags.split()], cwd=folder, env=env, capture_output=True,
                           timeout=600)
    except subprocess.TimeoutExpired:
        return 124, "timed out after 600 s", None
    runs = sorted((folder / "runs").iterdir()) if (folder / "runs").is_dir() else []
    return p.returncode, " ".join(p.stderr.decode(errors="replace").split()), runs[0] if len(runs) == 1 else None


def same_float(a, b):
    return struct.pack("<d", a) == struct.pack("<d", b)  # bit for bit: NaN equals NaN, -0.0 is not 0.0


def first_diff(a, b, path, counts, skip=SKIPPED_KEYS, args_key=False):
    """The first difference of two nested structures as `path: what`, or None; counts the tensors compared."""
    import torch

    if path in skip:
        return None
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):
        if a.dtype != b.dtype or a.shape != b.shape:
            return f"{path}: {a.dtype}{list(a.shape)} vs {b.dtype}{list(b.shape)}"
        counts["tensors"] += 1
        fa, fb = (x.detach().cpu().contiguous().reshape(-1) for x in (a, b))
        bytes_a, bytes_b = fa.view(torch.uint8), fb.view(torch.uint8)
        if not torch.equal(bytes_a, bytes_b):
            i = int((bytes_a != bytes_b).nonzero()[0]) // a.element_size()
            return f"{path}[{i}] (flat): {fa[i].item()!r} vs {fb[i].item()!r}"
        return None
    if type(a) is not type(b):
        return f"{path}: {type(a).__name__} vs {type(b).__name__}"
    if isinstance(a, dict):
        keys = [k for k in a if k in b]  # (a key in `skip` may be on one side only)
        if args_key:  # flags: compared where both versions have them; the others listed
            counts["args only in old"] += [k for k in a if k not in b]
            counts["args only in new"] += [k for k in b if k not in a]
        elif {k for k in a if f"{path}.{k}" not in skip} != {k for k in b if f"{path}.{k}" not in skip}:
            return f"{path}: keys only in old {sorted(set(a) - set(b))}, only in new {sorted(set(b) - set(a))}"
        for k in keys:
            d = first_diff(a[k], b[k], f"{path}.{k}" if path else str(k), counts, skip, not path and k == "args")
            if d:
                return d
        return None
    if isinstance(a, (list, tuple)):
        if len(a) != len(b):
            return f"{path}: length {len(a)} vs {len(b)}"
        diffs = (first_diff(x, y, f"{path}[{i}]", counts, skip) for i, (x, y) in enumerate(zip(a, b)))
        return next((d for d in diffs if d), None)
    if isinstance(a, float):
        return None if same_float(a, b) else f"{path}: {a!r} vs {b!r}"
    return None if a == b else f"{path}: {a!r} vs {b!r}"


def scalar_diff(old, new, counts):
    """The difference at the earliest step among all tags (where a changed computation shows first), or None."""
    tags_old, tags_new = set(old) - SKIPPED_TAGS, set(new) - SKIPPED_TAGS
    if tags_old - tags_new:
        return f"scalar tags only in old {sorted(tags_old - tags_new)}, only in new {sorted(tags_new - tags_old)}"
    counts["tags only in new"] = sorted(tags_new - tags_old)  # a newer version may log more: listed, not a difference
    diffs = []
    for tag in sorted(tags_old):
        a, b = old[tag], new[tag]
        counts["scalars"] += len(a)
        at = next((i for i, (x, y) in enumerate(zip(a, b)) if x[0] != y[0] or not same_float(x[1], y[1])), None)
        if at is not None:
            (sa, va), (sb, vb) = a[at], b[at]
            diffs.append((min(sa, sb), f"scalar {tag} at step {sa}: {va!r} vs {vb!r}" if sa == sb else
                          f"scalar {tag}: point {at} at step {sa} vs step {sb}"))
        elif len(a) != len(b):
            n = min(len(a), len(b))
            diffs.append(((a if len(a) > n else b)[n][0], f"scalar {tag}: {len(a)} points vs {len(b)}"))
    return min(diffs)[1] if diffs else None


def compare(old_run, new_run, skip):
    """One case's two runs, (exit code, stderr, run dir) each, compared; returns its line's text after `<label>: `."""
    import torch

    (code_a, err_a, dir_a), (code_b, err_b, dir_b) = old_run, new_run
    if code_a != code_b:
        return f"DIFFERENT: exit code {code_a} vs {code_b} (stderr: {(err_a or err_b)[-300:]})"
    if code_a != 0 or dir_a is None or dir_b is None:
        return f"FAILED: both versions exited with {code_a} (stderr: {err_a[-300:]})"
    counts = {"tensors": 0, "scalars": 0, "args only in old": [], "args only in new": [], "tags only in new": []}
    if d := scalar_diff(read_scalars(dir_a), read_scalars(dir_b), counts):
        return f"DIFFERENT: {d}"
    for name in ("checkpoint.pt", "model.pt", "x.json"):
        files = [d / name if name.endswith(".pt") else d.parent.parent / name for d in (dir_a, dir_b)]
        if files[0].exists() != files[1].exists():
            return f"DIFFERENT: {name} written by {'old' if files[0].exists() else 'new'} only"
        if not files[0].exists():
            continue
        if name.endswith(".pt"):
            a, b = (torch.load(f, map_location="cpu", weights_only=True) for f in files)
        else:
            a, b = ({k: v for k, v in json.loads(f.read_text()).items() if k != "wall_s"} for f in files)
        if d := first_diff(a, b, "", counts, skip):
            return f"DIFFERENT: {name}: {d}"
    extra = "".join(f"; {k}: {', '.join(dict.fromkeys(v))}" for k, v in counts.items() if isinstance(v, list) and v)
    return f"identical ({counts['tensors']} tensors, {counts['scalars']} scalars{extra})"


def main(args):
    t0 = time.time()
    if unknown := [s for s in args.scripts if s not in SCRIPTS]:
        fail(f"unknown script {unknown[0]} (known: {', '.join(SCRIPTS)})")
    if args.current is not None and len(args.scripts) != 1:
        fail("--current needs --scripts to name exactly one script")
    git = lambda *a: subprocess.run(["git", *a], cwd=ROOT, capture_output=True)
    if git("rev-parse", "--verify", "--quiet", f"{args.base}^{{commit}}").returncode != 0:
        fail(f"--base {args.base}: not a git revision")
    old, new = {}, {}
    for script in args.scripts:
        p = git("show", f"{args.base}:{script}")
        if p.returncode != 0:
            fail(f"--base {args.base} has no {script}")
        old[script] = p.stdout
        try:
            new[script] = Path(args.current or ROOT / script).read_bytes()  # read once: edits later don't count
        except OSError as e:
            fail(f"cannot read {args.current or ROOT / script}: {e.strerror}")
    # the run module the scripts import (since issue 48), of each version; a revision before it has none
    old_modules = {m: p.stdout for m in MODULES if (p := git("show", f"{args.base}:{m}")).returncode == 0}
    new_modules = {m: (ROOT / m).read_bytes() for m in MODULES if (ROOT / m).is_file()}
    prov = provenance()  # the commit whose scripts were just read (later edits of the tree do not count)
    if args.out_md:
        try:
            Path(args.out_md).touch()
        except OSError as e:
            fail(f"--out-md {args.out_md}: {e.strerror}")
    cases = [c for c in CASES if c[1] in args.scripts]
    results = []
    with tempfile.TemporaryDirectory(prefix="bitwise_check_") as tmp, ThreadPool(2) as pool:  # two runs at a time
        jobs = [(source[script], script, flags, Path(tmp) / f"{i}_{side}", modules) for i, (_, script, flags) in
                enumerate(cases) for source, side, modules in ((old, "old", old_modules), (new, "new", new_modules))]
        runs = pool.imap(lambda job: run(*job), jobs)  # in order: each case's old run, then its new one
        for label, _, flags in cases:
            line = compare(next(runs), next(runs), SKIPPED_KEYS | (SKIPPED_MINATAR if "MinAtar/" in flags else set()))
            print(f"{label}: {line}", flush=True)
            results.append((label, line))
    ok = all(line.startswith("identical") for _, line in results)
    wall = time.time() - t0
    print(f"{'all identical' if ok else 'NOT identical'}: {len(results)} cases against {args.base}, {wall:.0f} s")
    if args.out_md:
        rows = "\n".join(f"| `{label}` | {line} |" for label, line in results)
        Path(args.out_md).write_text(
            f"# Bitwise check against `{args.base}`\n\n`python benchmarks/bitwise_check.py --base {args.base} "
            f"--scripts {' '.join(args.scripts)}`{' --current ' + args.current if args.current else ''}: "
            f"{'all identical' if ok else 'NOT identical'}, {wall:.0f} s wall on {prov['machine']} "
            f"(commit {prov['commit']}, Python {prov['python']}, torch {prov['torch']}, {prov['date']}).\n\n"
            f"| case | result |\n|---|---|\n{rows}\n")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main(parse_flags(Args))
