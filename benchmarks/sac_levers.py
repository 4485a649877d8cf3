"""Speed levers of a SAC update on the CPU, each measured on the update alone, interleaved.

The update is sac.py's (its SoftQNetwork and Actor, loaded from the script; the critic step with the soft target
of both target critics, the actor and temperature step, Polyak targets), on random batches of Hopper-v4's shapes
(11-dim observations, 3-dim actions, batch 256), one torch thread. Variants:
- `eager`: as the script runs it;
- `compile`: the two loss functions under torch.compile (forward and backward compiled by AOTAutograd; the
  backward call, Adam and the target update stay eager);
- `compile (whole update)`: torch.compile of the whole update function, as the scripts' `--compile` does (its
  graph breaks at each `backward`; here the Polyak update is inside it, in the scripts it follows it);
- `bf16`: fp32 matmuls whose inputs oneDNN rounds to bf16 (`torch.backends.mkldnn.matmul.fp32_precision`, what
  the scripts' `--bf16` sets), where the CPU has bf16 units;
- `bf16 + compile`.
Each variant runs in its own child process, the variants in turn for --rounds rounds; CPU milliseconds per update,
median over the rounds. Then the matmul shapes of the update, alone: two 256x256x256 matmuls vs one batched (bmm)
vs one of 512 rows (does fusing the two critics raise the GEMM rate?), and the small matmuls (14-wide input layer,
1-wide head) in fp32 and with bf16 inputs.

    python benchmarks/sac_levers.py                                   # prints the tables
    python benchmarks/sac_levers.py --out runs_benchmark/sac_levers.md
"""

import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, fail, parse_flags, provenance  # noqa: E402

VARIANTS = ("eager", "compile", "compile (whole update)", "bf16", "bf16 + compile")


@dataclass
class Args:
    rounds: int = 3
    """rounds of the variants in turn"""
    updates: int = 300
    """timed updates per variant and round (after 60 untimed ones, compilation included)"""
    variants: tuple[str, ...] = VARIANTS
    """variants of the update to time"""
    out: str = ""
    """markdown file to write (empty: print only); it must not exist unless --overwrite"""
    overwrite: bool = False
    """allow --out to replace an existing file"""
    child: str = ""
    """internal: time this one variant in this process"""


def bf16_supported():
    import torch

    return torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()


def time_update(variant, updates):
    """CPU ms per update of sac.py's update in one variant (this process)."""
    import runpy
    import types

    import numpy as np
    import torch
    import torch.nn.functional as F

    torch.set_num_threads(1)
    if "bf16" in variant:
        torch.backends.mkldnn.matmul.fp32_precision = "bf16"
    lib = types.ModuleType("sac_lib")  # a real module, so that torch.compile can look the classes' globals up
    lib.__dict__.update(runpy.run_path(str(ROOT / "sac.py"), run_name="sac_lib"))
    sys.modules["sac_lib"] = lib
    torch.manual_seed(0)
    obs_dim, act_dim, batch = 11, 3, 256
    actor = lib.Actor(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim))
    qf1, qf2, qf1_target, qf2_target = (lib.SoftQNetwork(obs_dim, act_dim) for _ in range(4))
    qf_params = list(qf1.parameters()) + list(qf2.parameters())
    qf_target_params = list(qf1_target.parameters()) + list(qf2_target.parameters())
    log_alpha = torch.zeros(1, requires_grad=True)
    q_optimizer = torch.optim.Adam(qf_params, lr=3e-4, fused=True)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=3e-4, fused=True)
    a_optimizer = torch.optim.Adam([log_alpha], lr=3e-4, fused=True)

    def critic_losses(data, alpha):
        with torch.no_grad():
            next_actions, next_log_pi = actor(data.next_observations)
            qf_next_target = torch.min(qf1_target(data.next_observations, next_actions),
                                       qf2_target(data.next_observations, next_actions)).view(-1)
            target = data.rewards + 0.99 * (1 - data.dones) * (qf_next_target - alpha * next_log_pi)
        return (F.mse_loss(qf1(data.observations, data.actions).view(-1), target)
                + F.mse_loss(qf2(data.observations, data.actions).view(-1), target))

    def actor_losses(data, alpha):
        actions_pi, log_pi = actor(data.observations)
        qf_pi = torch.min(qf1(data.observations, actions_pi), qf2(data.observations, actions_pi)).view(-1)
        return (alpha * log_pi - qf_pi).mean() - (log_alpha * (log_pi - 1.0).detach()).mean()

    if "compile" in variant and "whole" not in variant:
        critic_losses, actor_losses = torch.compile(critic_losses), torch.compile(actor_losses)

    def update(data):
        alpha = log_alpha.exp().detach()
        qf_loss = critic_losses(data, alpha)
        q_optimizer.zero_grad()
        qf_loss.backward()
        q_optimizer.step()
        loss = actor_losses(data, alpha)
        actor_optimizer.zero_grad()
        a_optimizer.zero_grad()
        loss.backward(inputs=[*actor.parameters(), log_alpha])
        actor_optimizer.step()
        a_optimizer.step()
        with torch.no_grad():
            for param, target_param in zip(qf_params, qf_target_params):
                target_param.lerp_(param, 0.005)

    if "whole" in variant:
        update = torch.compile(update)
    batches = [lib.Batch(torch.randn(batch, obs_dim), torch.rand(batch, act_dim) * 2 - 1, torch.randn(batch, obs_dim),
                         torch.randn(batch), torch.zeros(batch)) for _ in range(50)]
    for i in range(60):
        update(batches[i % 50])
    start = time.process_time()
    for i in range(updates):
        update(batches[i % 50])
    return 1000 * (time.process_time() - start) / updates


def matmul_us(reps=400):
    """CPU microseconds of the update's matmul shapes alone: fp32, then with bf16 inputs where supported."""
    import torch

    torch.set_num_threads(1)

    def clock(f):
        for _ in range(50):
            f()
        start = time.process_time()
        for _ in range(reps):
            f()
        return 1e6 * (time.process_time() - start) / reps

    x, w, x512 = torch.randn(256, 256), torch.randn(256, 256), torch.randn(512, 256)
    xb, wb = torch.randn(2, 256, 256), torch.randn(2, 256, 256)
    xs, ws, wh = torch.randn(256, 14), torch.randn(14, 256), torch.randn(256, 1)
    shapes = {
        "two 256x256x256 matmuls (one per critic)": lambda: (x @ w, x @ w),
        "one bmm of 2x256x256x256 (the critics batched)": lambda: torch.bmm(xb, wb),
        "one 512x256x256 matmul ((s,a) and (s',a') in one pass)": lambda: x512 @ w,
        "input layer, 256x14x256": lambda: xs @ ws,
        "head, 256x256x1": lambda: x @ wh,
    }
    rows = {name: [clock(f)] for name, f in shapes.items()}
    if bf16_supported():
        torch.backends.mkldnn.matmul.fp32_precision = "bf16"
        for name, f in shapes.items():
            rows[name].append(clock(f))
    return rows


def main(args):
    if args.child:
        print(f"MS {time_update(args.child, args.updates)}")
        return
    if args.rounds < 1 or args.updates < 1:
        fail(f"--rounds and --updates must be >= 1, got {args.rounds} and {args.updates}")
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        fail(f"unknown variant(s) {unknown} (known: {', '.join(VARIANTS)})")
    variants = [v for v in args.variants if "bf16" not in v or bf16_supported()]
    if not variants:
        fail("no variant left to time: this CPU has no bf16 units")
    if args.out and Path(args.out).exists() and not args.overwrite:
        fail(f"{args.out} exists; pass --overwrite to replace it")
    if args.out and not os.access(Path(args.out).resolve().parent, os.W_OK):
        fail(f"cannot write {args.out}")
    prov = provenance()
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    times = {v: [] for v in variants}
    for r in range(args.rounds):
        for v in variants[r % len(variants):] + variants[:r % len(variants)]:
            proc = subprocess.run([sys.executable, __file__, "--child", v, "--updates", str(args.updates)],
                                  capture_output=True, text=True, env=env, cwd=ROOT)
            if proc.returncode != 0:
                fail(f"variant '{v}' failed: {' | '.join(proc.stderr.strip().splitlines()[-3:])}", code=1)
            times[v].append(float(next(w[1] for w in map(str.split, proc.stdout.splitlines()) if w[:1] == ["MS"])))
            print(f"round {r + 1}/{args.rounds}: {v:16s} {times[v][-1]:.2f} ms per update", flush=True)
    shapes = matmul_us()
    command = "python benchmarks/sac_levers.py " + " ".join(sys.argv[1:])
    base = statistics.median(times[variants[0]])  # the first variant timed (`eager` unless --variants says otherwise)
    out = ["# Speed levers of a SAC update on the CPU", "", f"Command: `{command}`  ",
           f"Commit `{prov['commit']}`; {prov['machine']}; Python {prov['python']}, torch {prov['torch']}; "
           f"{prov['date']}; 1-minute load average at the end {os.getloadavg()[0]:.2f}.  ",
           f"sac.py's update (2 critics, actor, temperature, Polyak targets) on random batches of Hopper-v4's shapes, "
           f"batch 256, one thread; {args.updates} timed updates per variant and round, {args.rounds} rounds in turn.",
           "", f"| variant | CPU ms per update (median) | each round | vs `{variants[0]}` |", "|---|---|---|---|"]
    for v in variants:
        m = statistics.median(times[v])
        out.append(f"| {v} | {m:.2f} | {', '.join(f'{t:.2f}' for t in times[v])} | {base / m:.2f}x |")
    out += ["", "The update's matmul shapes alone, CPU microseconds per call:", "",
            "| shape | fp32 | bf16 inputs |", "|---|---|---|"]
    for name, us in shapes.items():
        out.append(f"| {name} | {us[0]:.0f} | {f'{us[1]:.0f}' if len(us) > 1 else 'no bf16 units'} |")
    text = "\n".join(out) + "\n"
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main(parse_flags(Args))
