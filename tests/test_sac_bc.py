"""SAC + BC (sac_bc.py, App. A.2): where the model losses send their gradients, an end-to-end run, --lam 0 is sac.py
(T10) bit for bit, an exact resume with the models in the checkpoint, bad input. The gradient test imports the script's
own loss function."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import ROOT, default_signals, only_run_dir, read_scalars

import sac
import sac_bc

OBS_DIM, ACT_DIM, N, HIDDEN = 5, 3, 64, 32
GAMMA, LAM = 0.99, 0.3


def random_batch(seed=0):
    """A float64 batch in the script's own Batch type, with a few terminal transitions."""
    gen = torch.Generator().manual_seed(seed)
    rand = lambda *shape: torch.randn(*shape, generator=gen, dtype=torch.float64)
    dones = (torch.rand(N, generator=gen) < 0.25).double()
    assert 0 < dones.sum() < N
    batch = sac_bc.Batch(rand(N, OBS_DIM), rand(N, ACT_DIM), rand(N, OBS_DIM), rand(N), dones)
    next_actions, next_log_pi, target = rand(N, ACT_DIM), rand(N), rand(N)
    return batch, next_actions, next_log_pi, target


def grads(loss, params):
    """d loss / d params, with exact zeros where the loss does not depend on a parameter."""
    gs = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, gs)]


@pytest.mark.parametrize("layers", [2, 3])
def test_model_losses_reach_features_and_models_only(layers):
    torch.manual_seed(0)
    qf = sac_bc.SoftQNetwork(OBS_DIM, ACT_DIM, layers=layers, hidden=HIDDEN).double()
    qf_target = sac_bc.SoftQNetwork(OBS_DIM, ACT_DIM, layers=layers, hidden=HIDDEN).double()  # other weights
    models = sac_bc.LinearModels(HIDDEN).double()
    batch, next_actions, next_log_pi, target = random_batch()
    qf_loss, bc_loss, q = sac_bc.critic_loss(qf, batch, target, next_actions, LAM, models, qf_target)
    head, hidden = list(qf.head.parameters()), list(qf.phi.parameters())
    m, M, target_params = models.m.weight, models.M.weight, list(qf_target.parameters())

    # exactly zero gradient into the head (w, b) and into the target network (its features are read without a graph)
    for g in grads(bc_loss, head + target_params):
        assert torch.count_nonzero(g) == 0

    # the same losses written independently: phi by hand from the layers, the target's features with a graph of their
    # own, so that a missing detach in the script would show up as a gradient into the target network above
    def phi(net, s, a):
        x = torch.cat([s, a], 1)
        for layer in net.phi:
            x = layer(x)
        return x

    feat = phi(qf, batch.observations, batch.actions)
    feat_next = phi(qf_target, batch.next_observations, next_actions)
    reward_err = feat @ m[0] - batch.rewards  # m . phi(s, a) - r
    feature_err = feat @ M.T - feat_next  # M phi(s, a) - phi_targ(s', a')
    reference = LAM * (reward_err.pow(2).mean() + feature_err.pow(2).sum(1).mean())
    torch.testing.assert_close(bc_loss, reference, rtol=1e-12, atol=0)
    assert any(torch.count_nonzero(g) > 0 for g in grads(reference, target_params))  # undetached, it would move them
    for g, g_ref in zip(grads(bc_loss, hidden), grads(reference, hidden)):
        assert torch.count_nonzero(g) > 0
        torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-12)
    # m and M: the closed-form gradients of the two least-squares terms
    feat, feature_err, reward_err = feat.detach(), feature_err.detach(), reward_err.detach()
    g_m, g_M = grads(bc_loss, [m, M])
    torch.testing.assert_close(g_m[0], LAM * 2 / N * feat.T @ reward_err, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(g_M, LAM * 2 / N * feature_err.T @ feat, rtol=1e-10, atol=1e-12)
    assert torch.count_nonzero(g_m) > 0 and torch.count_nonzero(g_M) > 0

    # the FQE term is sac.py's, it does not touch m and M, and the head learns from it alone
    base_loss, base_q = sac.critic_loss(qf, batch, target)
    torch.testing.assert_close(qf_loss, base_loss, rtol=0, atol=0)
    torch.testing.assert_close(q, base_q, rtol=0, atol=0)
    assert all(torch.count_nonzero(g) == 0 for g in grads(qf_loss, [m, M]))
    total = grads(qf_loss + bc_loss, head)
    for g_total, g_fqe in zip(total, grads(base_loss, head)):
        torch.testing.assert_close(g_total, g_fqe, rtol=0, atol=0)

    # lam scales the whole auxiliary part, and lam = 0 leaves no gradient at all
    _, bc_zero, _ = sac_bc.critic_loss(qf, batch, target, next_actions, 0.0, models, qf_target)
    assert bc_zero == 0
    assert all(torch.count_nonzero(g) == 0 for g in grads(bc_zero, hidden + [m, M]))


# ---------------------------------------------------------------------------------------------------------------------
# Whole runs: one short Hopper run of sac_bc.py at its defaults (T10, lam 0.1) serves the end-to-end, --lam 0 and
# resume tests; its checkpoint at step 150 lands between two target copies (gradient step 51 of 201)

TOTAL, STARTS, EVERY = 300, 100, 150
FLAGS = ["--env-id", "Hopper-v4", "--threads", 1, "--total-timesteps", TOTAL, "--learning-starts", STARTS,
         "--eval-every", 150, "--eval-episodes", 1, "--log-every", 50, "--checkpoint-every", EVERY, "--save-model",
         "--batch-size", 64]
ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONHASHSEED="0")


def command(script, *args):
    return [sys.executable, str(ROOT / script), *map(str, args)]


def run(script, *args, cwd):
    result = subprocess.run(command(script, *args), cwd=cwd, env=ENV, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    return only_run_dir(cwd)


def load(path):
    return torch.load(path, weights_only=True)


def assert_same_tensors(a, b, nets):
    for net in nets:
        for key in a[net]:
            assert torch.equal(a[net][key], b[net][key]), f"{net}.{key} differs"


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """The run folder of `sac_bc.py` with FLAGS and its default lam and target rate."""
    return run("sac_bc.py", *FLAGS, cwd=tmp_path_factory.mktemp("default"))


TAGS = {"charts/episodic_return", "charts/episodic_length", "charts/SPS", "eval/episodic_return", "losses/qf_loss",
        "losses/bc_loss", "losses/bellman_error", "losses/qf_values", "losses/actor_loss", "losses/alpha",
        "losses/alpha_loss"}


def test_end_to_end_writes_the_documented_tags(default_run):
    scalars = read_scalars(default_run)
    assert TAGS <= set(scalars)
    assert "losses/doubel_loss" not in scalars and "losses/g_loss" not in scalars
    for tag, points in scalars.items():
        assert np.all(np.isfinite([v for _, v in points])), tag
    assert [s for s, _ in scalars["losses/bc_loss"]] == [100, 150, 200, 250, 300]
    assert all(v > 0 for _, v in scalars["losses/bc_loss"])
    assert [s for s, _ in scalars["eval/episodic_return"]] == [150, 300]
    model = load(default_run / "model.pt")  # loads back with weights_only=True
    assert {"actor", "qf1", "qf2", "bc1", "bc2"} <= set(model)  # m, M beside the networks, as sac_doubel_nb.py's g
    assert model["bc1"]["M.weight"].shape == (256, 256) and model["bc2"]["m.weight"].shape == (1, 256)


@pytest.mark.slow
def test_lam_zero_is_sac_t10_bit_for_bit(tmp_path, default_run):
    """sac_bc.py --lam 0 (its default --target-every 10) is sac.py --target-every 10, parameter for parameter: m and M
    draw their initial weights without moving the global generator."""
    (tmp_path / "sac").mkdir(), (tmp_path / "bc").mkdir()
    reference = load(run("sac.py", *FLAGS, "--target-every", 10, cwd=tmp_path / "sac") / "model.pt")
    lam_zero = load(run("sac_bc.py", *FLAGS, "--lam", 0, cwd=tmp_path / "bc") / "model.pt")
    assert_same_tensors(lam_zero, reference, ("actor", "qf1", "qf2"))
    with pytest.raises(AssertionError):  # and the default lam 0.1 does change the critics
        assert_same_tensors(load(default_run / "model.pt"), reference, ("qf1", "qf2"))


@pytest.mark.slow
def test_sigkill_then_resume_is_exact(tmp_path, default_run):
    """Killed after its first checkpoint and resumed, the run ends bit for bit where the default run ends: m, M and
    their Adam state are in the checkpoint."""
    proc = subprocess.Popen(command("sac_bc.py", *FLAGS), cwd=tmp_path, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, preexec_fn=default_signals)
    deadline = time.time() + 300
    while not list(tmp_path.glob("runs/*/checkpoint.pt")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
    run_dir = only_run_dir(tmp_path)
    assert load(run_dir / "checkpoint.pt")["loop"]["global_step"] == EVERY
    result = subprocess.run(command("sac_bc.py", "--resume", run_dir), cwd=tmp_path, env=ENV, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert f"resumed at step {EVERY}" in result.stdout

    a, b = load(default_run / "checkpoint.pt"), load(run_dir / "checkpoint.pt")
    assert a["loop"] == b["loop"] and a["loop"]["global_step"] == TOTAL
    assert_same_tensors(a, b, ("actor", "qf1", "qf2", "qf1_target", "qf2_target", "bc1", "bc2"))
    assert set(a["optimizers"]) == {"q_optimizer", "actor_optimizer", "a_optimizer", "bc_optimizer"}
    for key in a["optimizers"]:
        for i, state in a["optimizers"][key]["state"].items():
            for name, value in state.items():
                assert torch.equal(value, b["optimizers"][key]["state"][i][name]), f"{key} {i} {name}"
    scalars = [read_scalars(d) for d in (default_run, run_dir)]
    for s in scalars:
        del s["charts/SPS"]  # wall-clock time
    assert scalars[0] == scalars[1]


@pytest.mark.parametrize("args,message", [
    (["--lam", "-0.1"], "--lam"),
    (["--lam", "nan"], "--lam"),
    (["--lam", "inf"], "--lam"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, args, message):
    result = subprocess.run(command("sac_bc.py", *args), cwd=tmp_path, env=ENV, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip() and "Warn" not in line]
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith("sac_bc.py: error:"), result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "runs").exists()  # stopped before any work
