"""DouBel needs phi_theta(s, a) and phi_theta(s', a'): one forward pass over the concatenated batch, or two?

Times forward + backward of sac_doubel.py's critic loss for one critic, as written (two passes), against a
variant that concatenates the batch and splits the features. The two are interleaved over many repetitions and
the medians compared, so that a busy machine slows both alike. Writes a markdown table to --out: by default a fresh
runs_benchmark/doubel_forward__<unix time>.md (the committed page: `--out benchmarks/results/doubel_forward.md
--overwrite`).

    python benchmarks/doubel_forward.py --threads 1
"""

import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, fail, parse_flags, provenance  # noqa: E402

sys.path.insert(0, str(ROOT))
import sac_doubel  # noqa: E402  (the script's own critic and loss)


@dataclass
class Args:
    threads: int = 1
    """torch CPU threads"""
    batch_size: int = 256
    """minibatch size, as in the scripts"""
    obs_dim: int = 11
    """Hopper-v4's observation size"""
    act_dim: int = 3
    """Hopper-v4's action size"""
    repeats: int = 30
    """interleaved measurements of each variant"""
    iters: int = 50
    """forward + backward passes per measurement"""
    out: str | None = None
    """markdown file to write (default: a fresh runs_benchmark/doubel_forward__<unix time>.md)"""
    overwrite: bool = False
    """replace --out if it exists (otherwise refused before any measurement)"""


def check_args(args):
    """Impossible sizes and an output that would replace a file: one line, exit 2, before any measurement."""
    for name in ("threads", "batch_size", "obs_dim", "act_dim", "repeats", "iters"):
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.out is None:
        args.out = str(ROOT / "runs_benchmark" / f"doubel_forward__{int(time.time())}.md")
    out = Path(args.out)
    if out.is_dir():
        fail(f"--out {out} is a directory")
    if out.exists() and not args.overwrite:
        fail(f"{out} exists; pass --overwrite to replace it, or choose another --out")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out.parent, prefix=".doubel_forward_probe_"):
            pass
    except OSError as e:
        fail(f"--out {out} is not writable: {e.strerror or e}")


def one_pass_loss(qf, data, next_actions, next_log_pi, target, alpha, gamma, lam):
    """sac_doubel.critic_loss with phi of (s, a) and (s', a') from one forward pass over the concatenated batch."""
    feat_sa, feat_next = qf.features(torch.cat([data.observations, data.next_observations]),
                                     torch.cat([data.actions, next_actions])).chunk(2)
    q = qf.head(feat_sa).view(-1)
    qf_loss = F.mse_loss(q, target)
    w, b = qf.head.weight.detach(), qf.head.bias.detach()
    q_masked = F.linear(feat_sa, w, b).view(-1)
    v_next_masked = F.linear(feat_next, w, b).view(-1) - alpha * next_log_pi
    residual = data.rewards + gamma * (1 - data.dones) * v_next_masked - q_masked
    return qf_loss, lam * residual.pow(2).mean(), q


def main(args):
    check_args(args)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    n = args.batch_size
    qf = sac_doubel.SoftQNetwork(args.obs_dim, args.act_dim)
    data = sac_doubel.Batch(torch.randn(n, args.obs_dim), torch.randn(n, args.act_dim), torch.randn(n, args.obs_dim),
                            torch.randn(n), torch.zeros(n))
    next_actions, next_log_pi, target = torch.randn(n, args.act_dim), torch.randn(n), torch.randn(n)
    variants = {"two passes (sac_doubel.py)": sac_doubel.critic_loss, "one concatenated pass": one_pass_loss}
    a, b = (f(qf, data, next_actions, next_log_pi, target, 0.2, 0.99, 0.1) for f in variants.values())
    torch.testing.assert_close(a[0] + a[1], b[0] + b[1])  # the same loss either way

    def measure(loss_fn):
        start = time.perf_counter()
        for _ in range(args.iters):
            qf.zero_grad()
            qf_loss, doubel_loss, _ = loss_fn(qf, data, next_actions, next_log_pi, target, 0.2, 0.99, 0.1)
            (qf_loss + doubel_loss).backward()
        return (time.perf_counter() - start) / args.iters * 1e3

    times = {name: [] for name in variants}
    for fn in variants.values():
        measure(fn)  # warm-up
    for _ in range(args.repeats):
        for name, fn in variants.items():
            times[name].append(measure(fn))
    prov = provenance()
    lines = ["# DouBel critic loss: one forward pass or two", "",
             f"Command: `python benchmarks/doubel_forward.py {' '.join(sys.argv[1:])}`  ",
             f"Commit `{prov['commit']}`, {prov['machine']}, {prov['date']}, {args.threads} torch thread(s), "
             f"batch {n}, "
             f"obs {args.obs_dim} + act {args.act_dim}, 2x256 critic; 1-minute load average "
             f"{os.getloadavg()[0]:.2f}; median of {args.repeats} x {args.iters} forward+backward passes.", "",
             "| variant | ms per forward+backward (median) |", "|---|---|"]
    lines += [f"| {name} | {statistics.median(v):.3f} |" for name, v in times.items()]
    text = "\n".join(lines) + "\n"
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main(parse_flags(Args))
