"""Offline policy evaluation on a dataset with a known true Q: FQE, DouBel, BRM, TTS and BC (DouBel paper, Sec. 6.1).

A 3x256 ReLU critic `Q(s,a) = phi_theta(s,a) . w + b` learns Q^pi of the deterministic policy that made the dataset
(`next_actions` = pi(s')). Every `--eval-every` gradient steps the squared Bellman error and the squared distance to
`q_true` are measured over the whole dataset (Table 1 is the final distance, Fig. 2 the curves).

Usage: python fqe_offline.py --dataset datasets/tiny_chain.npz --algo doubel --target-every 1 --lam 1.0
"""

import copy
import json
import math
import os
import random
import signal
import sys
import tempfile
import threading
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

# before torch: a Ctrl-C while it loads is one line, not a traceback
from runkit import fail, parse_flags, quiet_write_errors

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    """Offline policy evaluation. Dataset format: docs/datasets.md; tags and exit codes: docs/conventions.md"""
    dataset: str = "datasets/tiny_chain.npz"
    """the `.npz` dataset (format: docs/datasets.md)"""
    algo: Literal["fqe", "doubel", "brm", "tts", "bc"] = "doubel"
    """fqe | doubel (FQE + lam * head-detached residual) | brm | tts (two timescales) | bc (FQE + model losses)"""
    target_every: int = 1
    """gradient steps between two target-network copies (1: the target is the current network, detached)"""
    lam: float = 1.0
    """weight of the auxiliary loss (DouBel residual, or BC's model losses); Table 1 uses 1"""
    num_steps: int = 10000
    """gradient steps"""
    eval_every: int = 50
    """gradient steps between two evaluations over the whole dataset"""
    batch_size: int = 256
    """transitions per gradient step (sampled uniformly with replacement)"""
    lr: float = 3e-4
    """Adam learning rate (TTS: of the slow learner; its fast head uses `--tts-fast-mult` times this)"""
    tts_fast_mult: float = 10.0
    """TTS: learning-rate multiplier of the fast linear-TD head"""
    seed: int = 1
    """seed of Python, NumPy and torch"""
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment (part of the run folder's name)"""
    out_json: str | None = None
    """where to write the JSON summary (keys: docs/datasets.md); checked writable before training; none if not given"""
    save_model: bool = False
    """save the final weights to runs/<run_name>/model.pt"""
    threads: int = 1
    """torch CPU threads"""
    cuda: bool = True
    """use CUDA when available"""


REQUIRED_KEYS = {
    # key: (number of dimensions, which other array's shape it must equal)
    "observations": (2, None),
    "actions": (2, None),
    "rewards": (1, None),
    "next_observations": (2, "observations"),
    "next_actions": (2, "actions"),
    "terminals": (1, None),
    "q_true": (1, None),
}


def check_args(args):
    for name in ("lam", "lr", "tts_fast_mult"):  # every float flag: finite first, then in range
        if not math.isfinite(getattr(args, name)):
            fail(f"--{name.replace('_', '-')} must be a finite number, got {getattr(args, name)}")
    if args.lam < 0:
        fail(f"--lam must be >= 0, got {args.lam}")
    if args.target_every <= 0:
        fail(f"--target-every must be >= 1 (1: the target is the current network), got {args.target_every}")
    for name in ("num_steps", "eval_every", "batch_size", "threads"):
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if not args.lr > 0:
        fail(f"--lr must be positive, got {args.lr}")
    if not args.tts_fast_mult > 0:
        fail(f"--tts-fast-mult must be positive, got {args.tts_fast_mult}")
    if not 0 <= args.seed < 2**32:
        fail(f"--seed must be in [0, 2^32), got {args.seed}")
    for name in ("num_steps", "eval_every", "batch_size", "threads", "target_every"):  # 64-bit integers at most
        if getattr(args, name) >= (1024 if name == "threads" else 2**62):
            fail(f"--{name.replace('_', '-')} is too large, got {getattr(args, name)}")
    if not args.exp_name or "/" in args.exp_name or os.sep in args.exp_name or args.exp_name in (".", ".."):
        fail(f"--exp-name must be a plain name without path separators, got {args.exp_name!r}")


def mem_available():
    """Bytes of memory the kernel says a new allocation can get (/proc/meminfo MemAvailable); None if unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_fits(planned, what, device):
    """Refuse, before allocating, what cannot fit in the available (host or GPU) memory."""
    if device.type == "cuda":
        available, where = torch.cuda.mem_get_info(device)[0], "GPU memory free"
    else:
        available, where = mem_available(), "memory available (MemAvailable)"
    if available is not None and planned > available:
        fail(f"{what} needs about {planned / 2**30:.1f} GiB but only {available / 2**30:.1f} GiB of {where}")


def step_bytes(batch_size, obs_dim, act_dim, hidden=256):
    """Rough peak bytes of one gradient step: the gathered batch, and (s,a), (s',a') through three hidden layers
    with their activations and gradients (float32). An estimate within a small factor, for refusing the absurd."""
    rows = 2 * batch_size
    return rows * 4 * (2 * (obs_dim + act_dim + 1) + 2 * 3 * 2 * hidden) + batch_size * 8


def load_dataset(path):
    """The dataset as a dict of float32 numpy arrays (each held once), validated; any defect calls `fail`."""
    if os.path.isdir(path):
        fail(f"dataset {path!r} is a directory, not an .npz file")
    if not os.path.isfile(path):
        fail(f"dataset {path!r} not found")
    try:
        if not zipfile.is_zipfile(path):
            with open(path, "rb") as f:
                npy = f.read(6) == b"\x93NUMPY"
            fail(f"dataset {path!r} is " + ("a single .npy array, not" if npy else "not") + " an .npz file (a zip of"
                 " .npy arrays written by numpy.savez; format: docs/datasets.md)")
        with zipfile.ZipFile(path) as z:
            planned = sum(i.file_size for i in z.infolist())  # uncompressed bytes: what loading it takes
    except (OSError, zipfile.BadZipFile) as e:
        fail(f"cannot read dataset {path!r}: {type(e).__name__}: {e}")
    check_fits(planned, f"dataset {path!r}", torch.device("cpu"))
    try:
        with np.load(path, allow_pickle=False) as f:
            raw = {k: f[k] for k in f.files}
    except Exception as e:  # a pickled object array, a truncated or corrupt member
        fail(f"cannot read dataset {path!r}: {type(e).__name__}: {e}")
    for key, x in raw.items():
        if not isinstance(x, np.ndarray):  # a zip member without the .npy header: numpy hands back raw bytes
            fail(f"dataset {path!r} is not an .npz file: member {key!r} is not a .npy array")
    for key in [*REQUIRED_KEYS, "gamma", "env_id"]:
        if key not in raw:
            fail(f"dataset {path!r} has no key {key!r} (has: {', '.join(sorted(raw)) or 'none'})")
    for key, (ndim, _) in REQUIRED_KEYS.items():
        x = raw[key]
        if x.dtype.kind != "f":
            fail(f"dataset key {key!r} must be floating point (float32), got dtype {x.dtype}")
        if x.ndim != ndim:
            fail(f"dataset key {key!r} must have {ndim} dimension(s), got shape {x.shape}")
    n = raw["rewards"].shape[0]
    data = {}
    for key, (_, same_as) in REQUIRED_KEYS.items():
        x = raw[key]
        if x.shape[0] != n:
            fail(f"dataset key {key!r} has {x.shape[0]} rows but 'rewards' has {n} (N mismatch)")
        if same_as is not None and x.shape != raw[same_as].shape:
            fail(f"dataset key {key!r} has shape {x.shape}, must equal {same_as!r}'s shape {raw[same_as].shape}")
    for key in REQUIRED_KEYS:
        x = raw.pop(key)
        with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf: reported just below
            x32 = x.astype(np.float32, copy=False)  # no copy when the file holds float32 already (the format)
        bad = ~np.isfinite(x32)
        if bad.any():
            if x32 is not x and np.isfinite(x[bad]).all():
                fail(f"dataset key {key!r} has {int(bad.sum())} value(s) beyond float32's range (+-3.4e38)")
            fail(f"dataset key {key!r} has {int(bad.sum())} non-finite value(s)")
        data[key] = x32
        del x
    if n == 0:
        fail("dataset has no transitions")
    if data["observations"].shape[1] == 0 or data["actions"].shape[1] == 0:
        fail("dataset observations and actions need at least one column")
    if not np.all((data["terminals"] == 0) | (data["terminals"] == 1)):
        fail("dataset key 'terminals' must hold only 0 and 1")
    gamma = raw["gamma"]
    if gamma.shape != () or gamma.dtype.kind != "f" or not (0 <= float(gamma) < 1):
        fail(f"dataset key 'gamma' must be a finite float scalar in [0, 1), got {gamma!r}")
    if raw["env_id"].shape != () or raw["env_id"].dtype.kind != "U":
        fail(f"dataset key 'env_id' must be a string scalar, got {raw['env_id']!r}")
    data["gamma"], data["env_id"] = float(gamma), str(raw["env_id"])
    return data


def check_out_json(path):
    """`--out-json` must be writable BEFORE training: a bad path must not lose the run at the end."""
    if os.path.isdir(path):
        fail(f"--out-json {path!r} is a directory")
    parent = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(parent, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=parent, prefix=".fqe_offline_probe_"):
            pass
    except (FileExistsError, NotADirectoryError):
        fail(f"--out-json {path!r} is not writable: a part of its folder path is a file")
    except OSError as e:
        fail(f"--out-json {path!r} is not writable: {e.strerror or e}")


def make_run_dir(run_name):
    """A fresh `runs/<run_name>` (`_1`, `_2`, ... appended when two runs start in the same second)."""
    for k in range(1000):
        path = f"runs/{run_name}" + (f"_{k}" if k else "")
        try:
            os.makedirs(path)
            return path
        except FileExistsError:
            continue
        except OSError as e:  # `runs` is a file, a read-only working folder
            fail(f"cannot create the run folder {path!r}: {e.strerror or e}")
    fail(f"cannot create a fresh run folder for {run_name!r}")


class QNetwork(nn.Module):
    """Q(s,a) = phi(s,a) . w + b: `phi` the three 256-unit ReLU layers (theta), `head` the linear layer (w, b)."""

    def __init__(self, obs_dim, act_dim, hidden=256):
        super().__init__()
        self.phi = nn.Sequential(
            nn.Linear(obs_dim + act_dim, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
        )  # fmt: skip
        self.head = nn.Linear(hidden, 1)

    def features(self, s, a):
        return self.phi(torch.cat([s, a], dim=-1))

    def forward(self, s, a):
        return self.head(self.features(s, a)).squeeze(-1)


class AuxModels(nn.Module):
    """Parameters beside the critic: TTS's fast head `w` (prediction phi . w), BC's linear models `m` and `M`."""

    def __init__(self, algo, hidden=256):
        super().__init__()
        if algo == "tts":
            self.fast_head = nn.Linear(hidden, 1)
        if algo == "bc":
            self.m = nn.Linear(hidden, 1, bias=False)  # reward model r ~ m . phi(s,a)
            self.M = nn.Linear(hidden, hidden, bias=False)  # feature model phi_targ(s',a') ~ M phi(s,a)


def make_optimizers(algo, critic, aux, lr, tts_fast_mult=10.0):
    """Adam on the critic (and BC's models); TTS adds a second Adam on the fast head with `tts_fast_mult` x lr."""
    if algo == "tts":
        return [torch.optim.Adam(critic.parameters(), lr=lr), torch.optim.Adam(aux.parameters(), lr=lr * tts_fast_mult)]
    return [torch.optim.Adam([*critic.parameters(), *aux.parameters()], lr=lr)]


def predict(algo, critic, aux, s, a):
    """The evaluated Q: phi . w of the fast head for TTS, the critic's own head otherwise."""
    if algo == "tts":
        return aux.fast_head(critic.features(s, a)).squeeze(-1)
    return critic(s, a)


def compute_losses(algo, critic, critic_targ, aux, batch, gamma, lam):
    """{"loss": the tensor to backpropagate, and its parts} for one mini-batch (Sec. 6.1; docs/datasets.md).

    `critic_targ` is the target network, or None for `--target-every 1` (the target is then the current network,
    detached). Where the gradient flows through both, (s,a) and (s',a') go through the hidden layers in ONE pass.
    """
    s, a, r, s2, a2, d = batch
    n = s.shape[0]
    if algo in ("doubel", "brm", "tts"):
        # the loss differentiates through both phi(s,a) and phi(s',a'): one forward pass of the concatenated batch
        feat = critic.features(torch.cat([s, s2]), torch.cat([a, a2]))
        feat_sa, feat_next = feat[:n], feat[n:]
    else:
        # fqe / bc: only phi(s,a) is differentiated; (s',a') goes through the target (or the detached current)
        # network below, without a graph, so the backward pass does not pay for a half batch of zero gradients
        feat_sa, feat_next = critic.features(s, a), None
    q_sa = critic.head(feat_sa).squeeze(-1)
    discount = gamma * (1.0 - d)
    out = {"qf_values": q_sa.detach().mean()}

    if algo == "brm":
        # BRM: (r + gamma (1-d) Q(s',a') - Q(s,a))^2, the full gradient into theta and (w, b) through both Q's
        q_next = critic.head(feat_next).squeeze(-1)
        out["brm_loss"] = ((r + discount * q_next - q_sa) ** 2).mean()
        out["loss"] = out["brm_loss"]
        return out

    if algo == "tts":
        # TTS (Chung et al. 2018). Slow learner: theta and its own head w' on the mean squared TD error (MSTDE:
        # the gradient goes through both Q's). Fast learner: a separate linear head w by linear TD(0) on the
        # DETACHED features (semi-gradient: its target is detached too); it is the prediction phi . w.
        q_next = critic.head(feat_next).squeeze(-1)
        out["slow_loss"] = ((r + discount * q_next - q_sa) ** 2).mean()
        feat_d = feat.detach()
        v_sa = aux.fast_head(feat_d[:n]).squeeze(-1)
        with torch.no_grad():
            v_next = aux.fast_head(feat_d[n:]).squeeze(-1)
        out["fast_loss"] = ((v_sa - (r + discount * v_next)) ** 2).mean()
        out["loss"] = out["slow_loss"] + out["fast_loss"]  # disjoint parameters: each gets only its own gradient
        return out

    # FQE target T = r + gamma (1-d) Qtarg(s',a')
    with torch.no_grad():
        net_targ = critic if critic_targ is None else critic_targ
        feat_targ_next = feat_next.detach() if (feat_next is not None and critic_targ is None) else None
        if feat_targ_next is None:
            feat_targ_next = net_targ.features(s2, a2)
        target = r + discount * net_targ.head(feat_targ_next).squeeze(-1)
    out["qf_loss"] = ((q_sa - target) ** 2).mean()
    out["loss"] = out["qf_loss"]

    if algo == "doubel":
        # DouBel term (Alg. 2, line 2): the head's weights are detached, so only theta receives this gradient,
        # through both phi(s,a) and phi(s',a'); (w, b) is learned by the FQE term alone (line 3)
        q_sa_masked = F.linear(feat_sa, critic.head.weight.detach(), critic.head.bias.detach()).squeeze(-1)
        q_next_masked = F.linear(feat_next, critic.head.weight.detach(), critic.head.bias.detach()).squeeze(-1)
        out["doubel_loss"] = ((r + discount * q_next_masked - q_sa_masked) ** 2).mean()
        out["loss"] = out["loss"] + lam * out["doubel_loss"]
    elif algo == "bc":
        # BC (Chang et al. 2022): linear reward model |m . phi(s,a) - r|^2 and linear next-feature model
        # |M phi(s,a) - phi_targ(s',a')|^2 (squared norm over the features) against the target network's features
        reward_loss = ((aux.m(feat_sa).squeeze(-1) - r) ** 2).mean()
        feature_loss = ((aux.M(feat_sa) - feat_targ_next) ** 2).sum(-1).mean()
        out["bc_loss"] = reward_loss + feature_loss
        out["loss"] = out["loss"] + lam * out["bc_loss"]
    return out


@torch.no_grad()
def evaluate(algo, critic, aux, tensors, gamma, chunk=8192):
    """Over the WHOLE dataset: (squared Bellman error, squared distance to q_true), as 0-dim tensors."""
    s, a, r, s2, a2, d, q_true = tensors
    be, te = torch.zeros((), device=s.device), torch.zeros((), device=s.device)
    for i in range(0, s.shape[0], chunk):
        j = slice(i, i + chunk)
        n = s[j].shape[0]
        q = predict(algo, critic, aux, torch.cat([s[j], s2[j]]), torch.cat([a[j], a2[j]]))
        q_sa, q_next = q[:n], q[n:]
        be += ((r[j] + gamma * (1.0 - d[j]) * q_next - q_sa) ** 2).sum()
        te += ((q_sa - q_true[j]) ** 2).sum()
    return be / s.shape[0], te / s.shape[0]


if __name__ == "__main__":
    args = parse_flags(Args)
    check_args(args)
    data = load_dataset(args.dataset)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]
    dataset_bytes = sum(data[k].nbytes for k in REQUIRED_KEYS) if device.type == "cuda" else 0
    check_fits(dataset_bytes + step_bytes(args.batch_size, obs_dim, act_dim), f"--batch-size {args.batch_size}", device)
    if args.out_json:
        check_out_json(args.out_json)
    torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    run_dir = make_run_dir(f"{Path(args.dataset).stem}__{args.exp_name}__{args.seed}__{int(time.time())}")
    run_name = os.path.basename(run_dir)
    # ---- machinery: SIGTERM and SIGINT run the `finally` (the TensorBoard log is kept), exit 128 + the signal ----
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, _: sys.exit(128 + signum))
    writer = SummaryWriter(run_dir, flush_secs=10)
    threading.excepthook = quiet_write_errors  # its writer thread's OSError: reported once, in one line below
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()),
    )
    t0 = time.time()
    try:
        keys = ["observations", "actions", "rewards", "next_observations", "next_actions", "terminals", "q_true"]
        tensors = [torch.as_tensor(data[k], device=device) for k in keys]  # on the CPU: the numpy memory, no copy
        s_all, a_all, r_all, s2_all, a2_all, d_all, _ = tensors
        n_data, gamma = s_all.shape[0], data["gamma"]
        critic = QNetwork(s_all.shape[1], a_all.shape[1]).to(device)
        aux = AuxModels(args.algo).to(device)
        optimizers = make_optimizers(args.algo, critic, aux, args.lr, args.tts_fast_mult)
        # FQE / DouBel / BC with --target-every > 1 keep a target network; BRM and TTS have none
        use_target = args.algo in ("fqe", "doubel", "bc") and args.target_every > 1
        critic_targ = copy.deepcopy(critic).requires_grad_(False) if use_target else None
        # the batches are drawn from a generator of their own, and evaluation draws nothing: another --eval-every
        # trains the very same network
        gen = torch.Generator(device=device).manual_seed(args.seed)

        steps, bellman_errors, true_errors = [], [], []

        def log_eval(step, parts):
            be, te = evaluate(args.algo, critic, aux, tensors, gamma)
            values = {"eval/bellman_error": be.item(), "eval/true_error": te.item()}
            values.update({f"losses/{k}": v.item() for k, v in parts.items()})
            # ---- machinery: divergence stops the run here, at the latest one evaluation after it happened ----
            bad = [k for k, v in values.items() if not math.isfinite(v)]
            if bad:
                writer.flush()
                print(
                    f"fqe_offline.py: error: diverged at step {step}: {bad[0]} is {values[bad[0]]}; the TensorBoard "
                    f"log up to step {steps[-1] if steps else 0} is kept in {run_dir}, no JSON written",
                    file=sys.stderr,
                )
                raise SystemExit(3)
            steps.append(step)
            bellman_errors.append(values["eval/bellman_error"])
            true_errors.append(values["eval/true_error"])
            for k, v in values.items():
                writer.add_scalar(k, v, step)
            if step > 0:
                writer.add_scalar("charts/SPS", int(step / (time.time() - t0)), step)

        log_eval(0, {})
        for step in range(1, args.num_steps + 1):
            if critic_targ is not None and (step - 1) % args.target_every == 0:
                critic_targ.load_state_dict(critic.state_dict())  # hard copy every target_every gradient steps
            idx = torch.randint(0, n_data, (args.batch_size,), device=device, generator=gen)
            batch = (s_all[idx], a_all[idx], r_all[idx], s2_all[idx], a2_all[idx], d_all[idx])
            parts = compute_losses(args.algo, critic, critic_targ, aux, batch, gamma, args.lam)
            for opt in optimizers:
                opt.zero_grad(set_to_none=True)
            parts["loss"].backward()
            for opt in optimizers:
                opt.step()
            if step % args.eval_every == 0 or step == args.num_steps:
                log_eval(step, parts)  # the only host syncs: on evaluation steps

        wall_s = time.time() - t0
        summary = {
            "dataset": args.dataset,
            "algo": args.algo,
            "target_every": args.target_every,
            "lam": args.lam,
            "seed": args.seed,
            "steps": steps,
            "bellman_error": bellman_errors,
            "true_error": true_errors,
            "final_bellman_error": bellman_errors[-1],
            "final_true_error": true_errors[-1],
            "wall_s": wall_s,
        }
        if args.out_json:  # written to a temporary file, then renamed: never a half-written JSON
            tmp = f"{args.out_json}.{os.getpid()}.part"
            try:
                with open(tmp, "w") as f:
                    json.dump(summary, f, allow_nan=False)
                os.replace(tmp, args.out_json)
            except OSError as e:  # a full disk, a folder removed: the finished result is kept on stdout
                if os.path.lexists(tmp):
                    os.unlink(tmp)
                print(json.dumps(summary, allow_nan=False), flush=True)
                fail(f"cannot write {args.out_json}: {e.strerror}; the summary is printed on stdout", code=4)
        if args.save_model:
            torch.save({"critic": critic.state_dict(), "aux": aux.state_dict()}, f"{run_dir}/model.pt.part")
            os.replace(f"{run_dir}/model.pt.part", f"{run_dir}/model.pt")
        print(
            f"{run_name}: final bellman_error={bellman_errors[-1]:.4g} true_error={true_errors[-1]:.4g} "
            f"({args.num_steps} steps, {wall_s:.1f} s)"
        )
    finally:
        try:
            writer.close()
        except OSError as e:  # TensorBoard's writer raises here what its thread could not write
            fail(f"cannot write the TensorBoard log in {run_dir}: {e.strerror}", code=4)
