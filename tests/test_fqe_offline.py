"""fqe_offline.py: learning on a finite MDP with an exact Q^pi, the logged errors, gradient masking, bad input."""

import json
from pathlib import Path

import runkit

import numpy as np
import pytest
import torch
from conftest import ROOT, only_run_dir, read_scalars

import fqe_offline as fo


@pytest.fixture(autouse=True)
def named_fqe_offline(monkeypatch):
    """Messages name fqe_offline.py, as its parse_flags makes them do when it runs (here its checks run alone)."""
    monkeypatch.setattr(runkit, "PROG", "fqe_offline.py")

TINY = ROOT / "datasets" / "tiny_chain.npz"
JSON_KEYS = {
    "dataset", "algo", "target_every", "lam", "seed", "steps", "bellman_error", "true_error",
    "final_bellman_error", "final_true_error", "wall_s",
}  # fmt: skip


def load(path):
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def numpy_errors(model_path, data, algo):
    """Squared Bellman error and squared distance to q_true of the saved network, recomputed in float64 numpy."""
    sd = torch.load(model_path, weights_only=True)
    w = {k: v.double().numpy() for k, v in sd["critic"].items()}
    aux = {k: v.double().numpy() for k, v in sd["aux"].items()}

    def q(s, a):
        x = np.concatenate([s, a], axis=1).astype(np.float64)
        for i in (0, 2, 4):
            x = np.maximum(x @ w[f"phi.{i}.weight"].T + w[f"phi.{i}.bias"], 0.0)
        if algo == "tts":
            return x @ aux["fast_head.weight"][0] + aux["fast_head.bias"][0]
        return x @ w["head.weight"][0] + w["head.bias"][0]

    q_sa = q(data["observations"], data["actions"])
    q_next = q(data["next_observations"], data["next_actions"])
    target = data["rewards"] + float(data["gamma"]) * (1 - data["terminals"]) * q_next
    return np.mean((target - q_sa) ** 2), np.mean((q_sa - data["q_true"]) ** 2)


def test_tiny_chain_q_true_is_the_fixed_point():
    """The committed tiny dataset's q_true solves Q = r + gamma (1-d) Q(s', pi(s')) exactly."""
    d = load(TINY)
    rows = {(tuple(o), tuple(a)): q for o, a, q in zip(d["observations"], d["actions"], d["q_true"])}
    for o2, a2, r, t, q in zip(d["next_observations"], d["next_actions"], d["rewards"], d["terminals"], d["q_true"]):
        q_next = 0.0 if t else rows[(tuple(o2), tuple(a2))]
        assert q == pytest.approx(r + float(d["gamma"]) * q_next, abs=1e-5)
    assert 0 < d["terminals"].sum() < len(d["terminals"])


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["fqe", "doubel", "brm"])
def test_learns_true_q_and_logs_exact_errors(algo, run_script, tmp_path):
    """On the tiny chain, distance to Q^pi goes near zero; logged errors equal a numpy recomputation."""
    out = tmp_path / "out.json"
    args = ["--dataset", TINY, "--algo", algo, "--num-steps", 1200, "--lr", 1e-3, "--batch-size", 32]
    p = run_script("fqe_offline.py", *args, "--eval-every", 50, "--out-json", out, "--save-model", "--threads", 1)
    assert p.returncode == 0, p.stderr
    j = json.loads(out.read_text())
    assert set(j) == JSON_KEYS
    assert j["steps"] == list(range(0, 1201, 50))
    assert (j["algo"], j["target_every"], j["lam"], j["seed"]) == (algo, 1, 1.0, 1)
    te = j["true_error"]
    assert te[0] > 10  # an untrained network is far from Q^pi (values up to 8)
    assert j["final_true_error"] == te[-1] < 0.01 * te[0]
    assert min(te[len(te) // 2 :]) < 1e-2
    # the logged numbers are the whole-dataset errors of the final network
    run = only_run_dir(tmp_path)
    be, te_np = numpy_errors(run / "model.pt", load(TINY), algo)
    assert j["final_bellman_error"] == pytest.approx(be, rel=1e-3, abs=1e-6)
    assert j["final_true_error"] == pytest.approx(te_np, rel=1e-3, abs=1e-6)
    scalars = read_scalars(run)
    assert [s for s, _ in scalars["eval/true_error"]] == j["steps"]
    np.testing.assert_allclose([v for _, v in scalars["eval/true_error"]], te, rtol=1e-6)
    np.testing.assert_allclose([v for _, v in scalars["eval/bellman_error"]], j["bellman_error"], rtol=1e-6)
    assert any(k.startswith("losses/") for k in scalars)


@pytest.mark.parametrize("algo, target_every", [("tts", 1), pytest.param("bc", 20, marks=pytest.mark.slow)])
def test_other_algos_log_exact_errors(algo, target_every, run_script, tmp_path):
    """TTS (prediction = fast head) and BC with a target network: logged errors equal the numpy recomputation."""
    out = tmp_path / "out.json"
    args = ["--dataset", TINY, "--algo", algo, "--target-every", target_every, "--num-steps", 20, "--eval-every", 10]
    p = run_script("fqe_offline.py", *args, "--out-json", out, "--save-model")
    assert p.returncode == 0, p.stderr
    j = json.loads(out.read_text())
    assert j["steps"] == [0, 10, 20] and j["target_every"] == target_every
    be, te = numpy_errors(only_run_dir(tmp_path) / "model.pt", load(TINY), algo)
    assert j["final_bellman_error"] == pytest.approx(be, rel=1e-5)
    assert j["final_true_error"] == pytest.approx(te, rel=1e-5)
    if algo == "bc":  # on the CPU one seed gives identical numbers run after run
        again = tmp_path / "again.json"
        assert run_script("fqe_offline.py", *args, "--out-json", again).returncode == 0
        j2 = json.loads(again.read_text())
        assert (j2["true_error"], j2["bellman_error"]) == (j["true_error"], j["bellman_error"])


# ---------------------------------------------------------------- gradients


def setup(algo, seed=0, n=16, obs_dim=5, act_dim=2):
    torch.manual_seed(seed)
    critic, aux = fo.QNetwork(obs_dim, act_dim), fo.AuxModels(algo)
    g = torch.Generator().manual_seed(seed + 1)
    batch = (
        torch.randn(n, obs_dim, generator=g), torch.randn(n, act_dim, generator=g), torch.rand(n, generator=g),
        torch.randn(n, obs_dim, generator=g), torch.randn(n, act_dim, generator=g),
        (torch.rand(n, generator=g) < 0.25).float(),
    )  # fmt: skip
    return critic, aux, batch


def grads(loss, params):
    gs = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, gs)]


def full_residual(critic, batch, gamma):
    """r + gamma (1-d) Q(s',a') - Q(s,a) with nothing detached, through the same one-pass forward."""
    s, a, r, s2, a2, d = batch
    feat = critic.features(torch.cat([s, s2]), torch.cat([a, a2]))
    q = critic.head(feat).squeeze(-1)
    return r + gamma * (1 - d) * q[len(s) :] - q[: len(s)]


def test_doubel_term_reaches_theta_only():
    critic, aux, batch = setup("doubel")
    gamma, lam = 0.9, 0.7
    phi, head = list(critic.phi.parameters()), list(critic.head.parameters())
    parts = fo.compute_losses("doubel", critic, None, aux, batch, gamma, lam)
    g_res_head = grads(parts["doubel_loss"], head)
    assert all(torch.count_nonzero(g) == 0 for g in g_res_head)  # (w, b) get exactly zero from the DouBel term
    # theta gets exactly the gradient of the same residual computed with an un-detached head
    g_res_phi = grads(parts["doubel_loss"], phi)
    g_full_phi = grads((full_residual(critic, batch, gamma) ** 2).mean(), phi)
    for g1, g2 in zip(g_res_phi, g_full_phi):
        assert torch.count_nonzero(g1) > 0
        torch.testing.assert_close(g1, g2, rtol=1e-6, atol=1e-9)
    # adding the DouBel term leaves the FQE term's gradient as it is: head exactly, theta additively
    g_tot = grads(parts["loss"], phi + head)
    g_fqe = grads(parts["qf_loss"], phi + head)
    for gt, gf in zip(g_tot[len(phi) :], g_fqe[len(phi) :]):
        assert torch.equal(gt, gf)
    for gt, gf, gr in zip(g_tot[: len(phi)], g_fqe[: len(phi)], g_res_phi):
        torch.testing.assert_close(gt, gf + lam * gr, rtol=1e-5, atol=1e-8)
    # and the FQE term is plain FQE: (Q(s,a) - T)^2 with T from the detached network
    fqe_only = fo.compute_losses("fqe", critic, None, aux, batch, gamma, lam)
    assert torch.equal(fqe_only["loss"], parts["qf_loss"])


def test_fqe_target_has_no_gradient():
    """FQE's gradient is (Q(s,a) - T) dQ(s,a): nothing flows through Q(s',a'), with or without a target network."""
    critic, aux, batch = setup("fqe")
    s, a, r, s2, a2, d = batch
    params = list(critic.parameters())
    with torch.no_grad():
        target = r + 0.9 * (1 - d) * critic(s2, a2)
    expected = grads(((critic(s, a) - target) ** 2).mean(), params)
    for targ in (None, __import__("copy").deepcopy(critic)):
        got = grads(fo.compute_losses("fqe", critic, targ, aux, batch, 0.9, 1.0)["loss"], params)
        for g1, g2 in zip(got, expected):
            torch.testing.assert_close(g1, g2, rtol=1e-5, atol=1e-8)


def test_brm_gets_the_full_gradient():
    critic, aux, batch = setup("brm")
    params = list(critic.parameters())
    loss = fo.compute_losses("brm", critic, None, aux, batch, 0.9, 1.0)["loss"]
    g = grads(loss, params)
    g_full = grads((full_residual(critic, batch, 0.9) ** 2).mean(), params)
    for g1, g2 in zip(g, g_full):
        assert torch.count_nonzero(g1) > 0  # every parameter, the head included
        torch.testing.assert_close(g1, g2, rtol=1e-5, atol=1e-7)
    # ... and through Q(s',a') too: the semi-gradient (next value detached) is different
    s, a, r, s2, a2, d = batch
    semi = ((r + 0.9 * (1 - d) * critic(s2, a2).detach() - critic(s, a)) ** 2).mean()
    assert not torch.allclose(grads(semi, params)[0], g[0])


def test_tts_fast_head_is_10x_faster_and_feature_free():
    critic, aux, batch = setup("tts")
    lr = 1e-3
    opts = fo.make_optimizers("tts", critic, aux, lr)
    assert [o.param_groups[0]["lr"] for o in opts] == [lr, 10 * lr]
    parts = fo.compute_losses("tts", critic, None, aux, batch, 0.9, 1.0)
    crit_params, fast = list(critic.parameters()), list(aux.parameters())
    assert all(torch.count_nonzero(g) == 0 for g in grads(parts["fast_loss"], crit_params))  # features: none
    assert all(torch.count_nonzero(g) > 0 for g in grads(parts["fast_loss"], fast))
    assert all(torch.count_nonzero(g) == 0 for g in grads(parts["slow_loss"], fast))
    assert all(torch.count_nonzero(g) > 0 for g in grads(parts["slow_loss"], crit_params))
    # one Adam step moves each weight by about lr * sign(grad): the fast head by 10 lr, the slow head by lr
    before_fast, before_head = aux.fast_head.weight.detach().clone(), critic.head.weight.detach().clone()
    for o in opts:
        o.zero_grad()
    parts["loss"].backward()
    for o in opts:
        o.step()
    step_fast = (aux.fast_head.weight.detach() - before_fast).abs().median()
    step_slow = (critic.head.weight.detach() - before_head).abs().median()
    assert step_fast == pytest.approx(10 * lr, rel=1e-3) and step_slow == pytest.approx(lr, rel=1e-3)
    # the prediction is phi . w of the fast head
    s, a = batch[0], batch[1]
    torch.testing.assert_close(fo.predict("tts", critic, aux, s, a), aux.fast_head(critic.features(s, a)).squeeze(-1))


def test_bc_models_get_their_gradient_and_the_head_does_not():
    critic, aux, batch = setup("bc")
    parts = fo.compute_losses("bc", critic, None, aux, batch, 0.9, 1.0)
    assert all(torch.count_nonzero(g) == 0 for g in grads(parts["bc_loss"], list(critic.head.parameters())))
    assert all(torch.count_nonzero(g) > 0 for g in grads(parts["bc_loss"], list(aux.parameters())))
    assert all(torch.count_nonzero(g) > 0 for g in grads(parts["bc_loss"], list(critic.phi.parameters())))


# ---------------------------------------------------------------- bad input


def write_bad(tmp_path, **changes):
    d = load(TINY)
    for k, v in changes.items():
        if v is None:
            del d[k]
        else:
            d[k] = v
    path = tmp_path / "bad.npz"
    np.savez(path, **d)
    return path


BAD = {
    "missing key": ({"q_true": None}, "no key 'q_true'"),
    "wrong shape": ({"rewards": np.zeros((18, 1), np.float32)}, "'rewards' must have 1 dimension"),
    "N mismatch": ({"q_true": np.zeros(17, np.float32)}, "N mismatch"),
    "next shape": ({"next_actions": np.zeros((18, 2), np.float32)}, "must equal 'actions'"),
    "NaN": ({"observations": np.full((18, 10), np.nan, np.float32)}, "non-finite"),
    "dtype": ({"terminals": np.zeros(18, np.int64)}, "floating point"),
    "gamma": ({"gamma": np.float32(1.5)}, "'gamma'"),
    "gamma NaN": ({"gamma": np.float32("nan")}, "'gamma' must be a finite float scalar in [0, 1)"),
    "float64 beyond float32": ({"q_true": np.full(18, 1e39)}, "'q_true' has 18 value(s) beyond float32's range"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_dataset_is_one_clear_line(case, tmp_path, capsys):
    changes, expected = BAD[case]
    with pytest.raises(SystemExit) as e:
        fo.load_dataset(str(write_bad(tmp_path, **changes)))
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fqe_offline.py: error: ") and expected in err[0], err


@pytest.mark.parametrize(
    "args, expected",
    [
        (["--dataset", "NAN"], "non-finite"),
        (["--lam", "-1"], "--lam"),
    ],
)
def test_bad_input_exits_2_before_any_work(args, expected, run_script, tmp_path):
    if args[1] == "NAN":
        args = ["--dataset", write_bad(tmp_path, rewards=np.full(18, np.inf, np.float32))]
    else:
        args = ["--dataset", TINY, *args]
    p = run_script("fqe_offline.py", *args)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fqe_offline.py: error:") and expected in lines[0], p.stderr
    assert "Traceback" not in p.stderr
    assert not (Path(tmp_path) / "runs").exists()  # stopped before any work


@pytest.mark.parametrize(
    "change, expected",
    [
        ({"lam": -0.1}, "--lam must be >= 0"),
        ({"lam": float("nan")}, "--lam must be a finite number, got nan"),
        ({"lam": float("inf")}, "--lam must be a finite number, got inf"),
        ({"lr": float("inf")}, "--lr must be a finite number, got inf"),
        ({"lr": float("nan")}, "--lr must be a finite number"),
        ({"lr": 0.0}, "--lr must be positive"),
        ({"tts_fast_mult": 0.0}, "--tts-fast-mult must be positive"),
        ({"tts_fast_mult": -1.0}, "--tts-fast-mult must be positive"),
        ({"tts_fast_mult": float("inf")}, "--tts-fast-mult must be a finite number"),
        ({"target_every": 0}, "--target-every"),
        ({"target_every": -3}, "--target-every"),
        ({"seed": -1}, "--seed must be in [0, 2^32)"),
        ({"seed": 2**32}, "--seed must be in [0, 2^32)"),
        ({"threads": 10**11}, "--threads is too large"),
        ({"num_steps": 2**63}, "--num-steps is too large"),
        ({"exp_name": "/../x"}, "--exp-name must be a plain name"),
    ],
)
def test_bad_flags_are_one_clear_line(change, expected, capsys):
    args = fo.Args(**change)
    with pytest.raises(SystemExit) as e:
        fo.check_args(args)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fqe_offline.py: error: ") and expected in err[0], err


def test_not_an_npz_is_named_for_what_it_is(tmp_path, capsys):
    """A directory, a CSV, a lone .npy and a zip of raw members (named like the keys) each get their own line."""
    import zipfile

    csv = tmp_path / "data.csv"
    csv.write_text("observations,actions\n1,2\n")
    npy = tmp_path / "data.npy"
    np.save(npy, np.zeros(3, np.float32))
    fake = tmp_path / "fake.npz"
    with zipfile.ZipFile(fake, "w") as z:
        for key in fo.REQUIRED_KEYS:
            z.writestr(key, b"0,1,2")
    cases = [
        (tmp_path, "is a directory"),
        (csv, "is not an .npz file"),
        (npy, "is a single .npy array, not an .npz file"),
        (fake, "is not an .npz file: member 'observations' is not a .npy array"),
        (tmp_path / "missing.npz", "not found"),
    ]
    for path, expected in cases:
        with pytest.raises(SystemExit) as e:
            fo.load_dataset(str(path))
        assert e.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("fqe_offline.py: error: ") and expected in err[0], (path, err)


def test_dataset_is_held_once(tmp_path):
    """Loading keeps one float32 copy of the arrays: the peak is the data itself, not the data twice."""
    import tracemalloc

    rng = np.random.default_rng(0)
    n = 100_000
    d = load(TINY)
    d.update(observations=rng.random((n, 10), np.float32), next_observations=rng.random((n, 10), np.float32),
             actions=rng.random((n, 1), np.float32), next_actions=rng.random((n, 1), np.float32),
             rewards=rng.random(n, np.float32), q_true=rng.random(n, np.float32), terminals=np.zeros(n, np.float32))
    np.savez(tmp_path / "big.npz", **d)
    size = sum(v.nbytes for k, v in d.items() if k in fo.REQUIRED_KEYS)
    tracemalloc.start()
    try:
        data = fo.load_dataset(str(tmp_path / "big.npz"))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert sum(data[k].nbytes for k in fo.REQUIRED_KEYS) == size
    assert peak < 1.3 * size, (peak, size)  # was 2x: every float32 cast copied


def test_run_folders_are_unique(tmp_path, monkeypatch, capsys):
    """Two runs started in the same second get two folders; a `runs` that is a file is one line, exit 2."""
    monkeypatch.chdir(tmp_path)
    a, b = fo.make_run_dir("x__fqe__1__100"), fo.make_run_dir("x__fqe__1__100")
    assert a != b and Path(a).is_dir() and Path(b).is_dir()
    monkeypatch.chdir(tmp_path / a)
    Path("runs").write_text("a file")
    with pytest.raises(SystemExit) as e:
        fo.make_run_dir("x__fqe__1__100")
    assert e.value.code == 2 and "cannot create the run folder" in capsys.readouterr().err


def one_line(p, code, expected, script="fqe_offline.py"):
    assert p.returncode == code, (p.returncode, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{script}: error:") and expected in lines[0], p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.parametrize(
    "flags, expected",
    [
        (["--lr", "inf"], "--lr must be a finite number"),
        (["--batch-size", "3000000000"], "GiB of memory available"),  # grew to 23 GB before being killed
        (["--out-json", "FILE/out.json"], "--out-json"),  # a path under a file: known before training now
    ],
)
def test_refused_before_any_work(flags, expected, run_script, tmp_path):
    (tmp_path / "FILE").write_text("a file, not a folder")
    flags = [str(tmp_path / f) if f.startswith("FILE") else f for f in flags]
    p = run_script("fqe_offline.py", "--dataset", TINY, *flags, "--num-steps", 5)
    one_line(p, 2, expected)
    assert not (tmp_path / "runs").exists()  # stopped before any work


def test_divergence_stops_with_exit_3_and_keeps_the_log(run_script, tmp_path):
    """A real divergence (a huge --lr): stopped at the first evaluation after it, one line, no NaN in any JSON."""
    out = tmp_path / "out.json"
    args = ["--dataset", TINY, "--algo", "fqe", "--lr", 1e10, "--num-steps", 200, "--eval-every", 50]
    p = run_script("fqe_offline.py", *args, "--out-json", out)
    one_line(p, 3, "diverged at step 50: eval/")
    assert " is nan" in p.stderr or " is inf" in p.stderr
    assert not out.exists() and not list(tmp_path.glob("*.part"))
    scalars = read_scalars(only_run_dir(tmp_path))  # the log up to the divergence is kept, and holds no NaN
    assert [s for s, _ in scalars["eval/true_error"]] == [0]
    assert all(np.isfinite(v) for points in scalars.values() for _, v in points)


@pytest.mark.slow
def test_eval_every_does_not_change_training(run_script, tmp_path):
    """Evaluation draws no training randomness: two --eval-every end with bitwise-identical networks."""
    finals = []
    for every in (3, 10):
        cwd = tmp_path / str(every)
        cwd.mkdir()
        args = ["--dataset", TINY, "--algo", "doubel", "--num-steps", 30, "--eval-every", every, "--batch-size", 8]
        p = run_script("fqe_offline.py", *args, "--save-model", cwd=cwd)
        assert p.returncode == 0, p.stderr
        finals.append(torch.load(only_run_dir(cwd) / "model.pt", weights_only=True))
    for part in ("critic", "aux"):
        assert finals[0][part].keys() == finals[1][part].keys()
        for k in finals[0][part]:
            assert torch.equal(finals[0][part][k], finals[1][part][k]), k


def test_sigterm_keeps_the_log(tmp_path):
    """A killed run (SIGTERM) runs its `finally` and exits 128 + 15: what it logged is flushed and kept (the writer
    flushes every 10 s on its own; without the handler the table written at the start was lost with the process)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, str(ROOT / "fqe_offline.py"), "--dataset", str(TINY), "--num-steps", "100000000"]
    p = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not list(tmp_path.glob("runs/*/events.*")) and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(2.0)  # into the training loop
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=60)
    finally:
        p.kill()
    assert p.returncode == 128 + signal.SIGTERM, err
    acc = EventAccumulator(str(only_run_dir(tmp_path)))
    acc.Reload()
    assert "hyperparameters/text_summary" in acc.Tags()["tensors"]


def test_an_output_that_cannot_be_written_is_exit_4_and_one_line(tmp_path):
    """A file-size limit (a full disk, as the writes see it) that the events file or the summary outgrows: exit 4,
    one line naming what could not be written, no traceback; the finished summary, if it was the JSON that failed, is
    on stdout."""
    import subprocess
    import sys

    cmd = (f"ulimit -f 4; exec {sys.executable} {ROOT / 'fqe_offline.py'} --dataset {TINY} --num-steps 300 "
           f"--eval-every 1 --no-cuda --out-json {tmp_path / 'x.json'}")
    p = subprocess.run(["bash", "-c", cmd], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 4 and len(p.stderr.splitlines()) == 1, p.stderr
    assert p.stderr.startswith("fqe_offline.py: error: cannot write ") and "Traceback" not in p.stderr, p.stderr
    if "x.json" in p.stderr:
        assert json.loads(p.stdout.splitlines()[-1])["final_true_error"] >= 0
