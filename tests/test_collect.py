"""datasets/collect.py: exact q_true on scripted rollouts (terminations, the max-length cut, extra steps), bad input
refused before the PPO, output that never replaces a file unasked, snapshots kept as they are taken."""

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import ROOT, default_signals

spec = importlib.util.spec_from_file_location("collect", ROOT / "datasets" / "collect.py")
collect = importlib.util.module_from_spec(spec)
spec.loader.exec_module(collect)

import runkit  # noqa: E402  (collect.py has put the repository's top on sys.path)


@pytest.fixture(autouse=True)
def named_collect(monkeypatch):
    """Messages name collect.py, as its parse_flags makes them do when it runs (here its checks run alone)."""
    monkeypatch.setattr(runkit, "PROG", "collect.py")

GAMMA = 0.9


class ScriptedEnv:
    """Deterministic env: obs = [t, reset seed], reward r_t = rewards[t], terminates after `terminate_at` steps."""

    def __init__(self, rewards, terminate_at=None):
        self.rewards, self.terminate_at = rewards, terminate_at

    def reset(self, seed=None):
        self.t, self.seed = 0, float(seed)
        return np.array([0.0, self.seed], dtype=np.float32), {}

    def step(self, action):
        r = self.rewards[self.t]
        self.t += 1
        terminated = self.terminate_at is not None and self.t >= self.terminate_at
        return np.array([float(self.t), self.seed], dtype=np.float32), r, terminated, False, {}


def policy(obs):
    return np.array([0.5 * obs[0] - 1.0], dtype=np.float32)


def independent_q(rewards, start, end):
    """sum_{k=start}^{end-1} gamma^(k-start) r_k, term by term."""
    return sum(GAMMA ** (k - start) * rewards[k] for k in range(start, end))


REWARDS = np.random.default_rng(0).uniform(-1, 2, size=100).round(3)


def test_discounted_returns():
    q = collect.discounted_returns(REWARDS[:30], GAMMA)
    np.testing.assert_allclose(q, [independent_q(REWARDS, t, 30) for t in range(30)], rtol=1e-12)


def test_termination_ends_the_return():
    env = ScriptedEnv(REWARDS, terminate_at=7)
    data, ret, _ = collect.rollout_trajectory(env, policy, seed=3, max_len=10, extra_steps=20, gamma=GAMMA)
    assert len(data["rewards"]) == 7
    np.testing.assert_array_equal(data["terminals"], [0, 0, 0, 0, 0, 0, 1])
    np.testing.assert_allclose(data["q_true"], [independent_q(REWARDS, t, 7) for t in range(7)], rtol=1e-5)
    assert ret == pytest.approx(REWARDS[:7].sum(), rel=1e-5)


def test_cut_at_max_len_adds_the_unstored_extra_steps():
    env = ScriptedEnv(REWARDS)
    data, ret, _ = collect.rollout_trajectory(env, policy, seed=3, max_len=10, extra_steps=20, gamma=GAMMA)
    assert len(data["rewards"]) == 10 and data["terminals"].sum() == 0  # the cut is no termination
    # q_true of the stored steps includes the 20 unstored ones: exact up to gamma^(30 - t)
    np.testing.assert_allclose(data["q_true"], [independent_q(REWARDS, t, 30) for t in range(10)], rtol=1e-5)
    assert not np.allclose(data["q_true"], [independent_q(REWARDS, t, 10) for t in range(10)], rtol=1e-3)
    assert ret == pytest.approx(REWARDS[:10].sum(), rel=1e-5)  # the return is the stored part's
    # s' of the last stored step is the real observation after step 10, and a' = pi(s')
    np.testing.assert_array_equal(data["next_observations"][-1], [10.0, 3.0])
    np.testing.assert_array_equal(data["next_actions"], [policy(o) for o in data["next_observations"]])
    np.testing.assert_array_equal(data["observations"][1:], data["next_observations"][:-1])


def test_termination_during_the_extra_steps():
    env = ScriptedEnv(REWARDS, terminate_at=15)
    data, _, _ = collect.rollout_trajectory(env, policy, seed=0, max_len=10, extra_steps=20, gamma=GAMMA)
    assert len(data["rewards"]) == 10 and data["terminals"].sum() == 0
    np.testing.assert_allclose(data["q_true"], [independent_q(REWARDS, t, 15) for t in range(10)], rtol=1e-5)


def test_termination_exactly_at_the_cut():
    env = ScriptedEnv(REWARDS, terminate_at=10)
    data, _, _ = collect.rollout_trajectory(env, policy, seed=0, max_len=10, extra_steps=20, gamma=GAMMA)
    assert data["terminals"][-1] == 1
    np.testing.assert_allclose(data["q_true"], [independent_q(REWARDS, t, 10) for t in range(10)], rtol=1e-5)


def test_dataset_is_whole_trajectories_then_a_cut_one():
    env = ScriptedEnv(REWARDS, terminate_at=7)
    data, returns = collect.make_dataset(env, policy, 17, max_len=10, extra_steps=20, gamma=GAMMA, seed=5)
    assert len(data["rewards"]) == 17 and len(returns) == 3  # 7 + 7 + 3 of a third trajectory
    np.testing.assert_array_equal(data["terminals"].nonzero()[0], [6, 13])
    expected = [independent_q(REWARDS, t, 7) for t in range(7)] * 2 + [independent_q(REWARDS, t, 7) for t in range(3)]
    np.testing.assert_allclose(data["q_true"], expected, rtol=1e-5)  # the cut trajectory's q_true stays exact
    np.testing.assert_array_equal(data["observations"][:, 1], [5] * 7 + [6] * 7 + [7] * 3)  # one reset seed each
    for k in ("observations", "actions", "rewards", "next_observations", "next_actions", "terminals", "q_true"):
        assert data[k].dtype == np.float32 and data[k].shape[0] == 17


def test_pick_snapshots():
    assert collect.pick_snapshots([100, 900, 1500, 2100, 3000, 2500], (1000, 2000)) == [1, 3, 4]


def test_deterministic_policy_is_the_actor_mean_on_normalised_obs():
    torch.manual_seed(0)
    agent = collect.Agent(4, 2)
    mean, var = np.array([1.0, -2.0, 0.5, 0.0]), np.array([4.0, 1.0, 0.25, 9.0])
    low, high = np.full(2, -1.0, np.float32), np.full(2, 1.0, np.float32)
    pol = collect.deterministic_policy(agent.actor_mean, mean, var, low, high)
    obs = np.array([3.0, 0.0, -1.0, 2.0])
    x = torch.as_tensor(np.clip((obs - mean) / np.sqrt(var + 1e-8), -10, 10), dtype=torch.float32)
    expected = agent.actor_mean(x).detach().clamp(-1, 1).numpy()
    np.testing.assert_allclose(pol(obs), expected, rtol=1e-5, atol=1e-6)


COMMITTED = sorted((ROOT / "datasets").glob("[A-Z]*.[0-9].npz"))


@pytest.mark.parametrize("path", COMMITTED, ids=[p.stem for p in COMMITTED])
def test_committed_dataset_is_consistent(path):
    """Format of docs/datasets.md, and q_true[t] = r[t] + gamma q_true[t+1] along every stored trajectory."""
    with np.load(path, allow_pickle=False) as f:
        d = {k: f[k] for k in f.files}
    n = len(d["rewards"])
    assert n == 5000 and d["observations"].ndim == 2 and d["actions"].ndim == 2
    for k in ("observations", "actions", "rewards", "next_observations", "next_actions", "terminals", "q_true"):
        assert d[k].dtype == np.float32 and d[k].shape[0] == n and np.isfinite(d[k]).all(), k
    assert str(d["env_id"]).startswith(path.stem.split(".")[0]) and float(d["gamma"]) == pytest.approx(0.99)
    gamma = float(d["gamma"])
    # consecutive rows of one trajectory: s'_t = s_{t+1}; there q_true chains exactly (float32 rounding aside)
    same = np.all(d["next_observations"][:-1] == d["observations"][1:], axis=1) & (d["terminals"][:-1] == 0)
    assert same.sum() > 0.9 * n
    lhs, rhs = d["q_true"][:-1][same], d["rewards"][:-1][same] + gamma * d["q_true"][1:][same]
    np.testing.assert_allclose(lhs, rhs, rtol=1e-4, atol=1e-2)
    # a terminal transition's q_true is its reward alone
    term = d["terminals"] == 1
    np.testing.assert_allclose(d["q_true"][term], d["rewards"][term], rtol=1e-6)
    # the policy is deterministic: a' at s'_t is the action taken at s_{t+1}
    np.testing.assert_array_equal(d["next_actions"][:-1][same], d["actions"][1:][same])


# ---------------------------------------------------------------- bad input, output, snapshots


def one_line(err, expected):
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("collect.py: error: ") and expected in lines[0], err


@pytest.mark.parametrize(
    "change, expected",
    [
        ({"gamma_q": float("nan")}, "--gamma-q must be a finite number"),  # wrote NaN datasets
        ({"gamma_q": 1.0}, "--gamma-q must be in [0, 1)"),
        ({"learning_rate": float("nan")}, "--learning-rate must be a finite number"),
        ({"learning_rate": 0.0}, "--learning-rate must be positive"),
        ({"gae_lambda": 2.0}, "--gae-lambda must be in [0, 1]"),
        ({"targets": (float("inf"),)}, "--targets must be finite"),
        ({"num_steps": 0}, "--num-steps must be positive"),
        ({"num_minibatches": 0}, "--num-minibatches must be positive"),
        ({"num_minibatches": 4096}, "cannot exceed the batch"),
        ({"threads": 0}, "--threads must be positive"),
        ({"seed": -1}, "--seed must be in [0, 2^32)"),
        ({"snapshot_every": 10**7}, "no snapshot to keep"),  # crashed at the very end, after all the PPO
        ({"env_id": "CartPole-v1"}, "Discrete action space"),
        ({"env_id": "CarRacing-v3"}, "image or dict observations"),
        ({"env_id": "NoSuchEnv-v0"}, "cannot make environment"),
        ({"out_dir": "FILE"}, "is a file, not a folder"),
        ({"out_dir": "TAKEN"}, "exists; pass --overwrite"),
    ],
)
def test_bad_input_is_refused_before_the_ppo(change, expected, tmp_path, capsys):
    (tmp_path / "FILE").write_text("a file")
    (tmp_path / "TAKEN").mkdir()
    (tmp_path / "TAKEN" / "Hopper.1.npz").write_bytes(b"committed")
    change = {k: str(tmp_path / v) if k == "out_dir" else v for k, v in change.items()}
    args = collect.Args(**{"out_dir": str(tmp_path / "out"), **change})
    with pytest.raises(SystemExit) as e:
        collect.check_args(args)
    assert e.value.code == 2
    one_line(capsys.readouterr().err, expected)
    assert (tmp_path / "TAKEN" / "Hopper.1.npz").read_bytes() == b"committed"


def test_out_of_date_warning_is_one_clean_line(capsys):
    """Gymnasium's raw ANSI deprecation warning for the paper's v4 ids becomes one plain note, once per id."""
    collect.NOTED.discard("Hopper-v4")
    for _ in range(2):
        collect.make_env("Hopper-v4").close()
    out, err = capsys.readouterr()
    note = f"note: Hopper-v4 is out of date in Gymnasium {gym.__version__} (a newer version exists); kept because the"
    assert out.splitlines() == [note + " paper used it"]
    assert "\x1b[" not in out + err and "out of date" not in err
    collect.make_env("Pendulum-v1").close()  # the latest version: no note
    assert capsys.readouterr().out == ""


TINY_PPO = ["--env-id", "Hopper-v4", "--total-timesteps", 64, "--num-steps", 32, "--num-minibatches", 4,
            "--snapshot-every", 32, "--num-transitions", 20, "--max-len", 10, "--extra-steps", 5]  # fmt: skip


@pytest.mark.slow
def test_default_command_never_replaces_committed_files(run_script, tmp_path):
    """From a folder holding datasets/ (the repository root), the default writes to a fresh runs/collect/ folder;
    `--out-dir datasets` is refused without --overwrite; the snapshots on disk remake the same datasets."""
    (tmp_path / "datasets").mkdir()
    committed = tmp_path / "datasets" / "Hopper.0.npz"
    committed.write_bytes(b"26 minutes of PPO")
    p = run_script("datasets/collect.py", *TINY_PPO)
    assert p.returncode == 0, p.stderr
    assert committed.read_bytes() == b"26 minutes of PPO"
    (out,) = (tmp_path / "runs" / "collect").iterdir()
    assert sorted(f.name for f in out.iterdir()) == [
        "Hopper.0.npz", "Hopper.1.npz", "Hopper.2.npz", "Hopper.collect.json", "Hopper.snapshots",
    ]  # fmt: skip
    assert sorted(f.name for f in (out / "Hopper.snapshots").iterdir()) == ["step_000000032.npz", "step_000000064.npz"]
    assert json.loads((out / "Hopper.collect.json").read_text())["snapshots"][0][0] == 32
    # the committed folder is never replaced unasked
    p = run_script("datasets/collect.py", *TINY_PPO, "--out-dir", "datasets")
    assert p.returncode == 2
    one_line(p.stderr, "exists; pass --overwrite")
    assert committed.read_bytes() == b"26 minutes of PPO"
    # the snapshots kept on disk make the very same datasets, without PPO
    p = run_script("datasets/collect.py", *TINY_PPO, "--from-snapshots", out / "Hopper.snapshots", "--out-dir", "again")
    assert p.returncode == 0, p.stderr
    for i in range(3):
        with np.load(out / f"Hopper.{i}.npz") as a, np.load(tmp_path / "again" / f"Hopper.{i}.npz") as b:
            assert a.files == b.files
            for k in a.files:
                np.testing.assert_array_equal(a[k], b[k])


def test_bad_flag_from_the_command_line(run_script, tmp_path):
    p = run_script("datasets/collect.py", "--gamma-q", "nan")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    one_line(p.stderr, "--gamma-q must be a finite number")
    assert not (tmp_path / "runs").exists()


def test_tiny_chain_is_remade_only_when_asked(run_script, tmp_path):
    """make_tiny_chain.py's default path is the committed file: refused unless --overwrite; the remade file holds
    exactly the committed arrays."""
    (tmp_path / "datasets").mkdir()
    target = tmp_path / "datasets" / "tiny_chain.npz"
    target.write_bytes(b"committed")
    p = run_script("datasets/make_tiny_chain.py")
    assert p.returncode == 2 and target.read_bytes() == b"committed"
    one_line(p.stderr.replace("make_tiny_chain.py", "collect.py"), "exists; pass --overwrite")
    assert run_script("datasets/make_tiny_chain.py", "--overwrite").returncode == 0
    with np.load(target) as a, np.load(ROOT / "datasets" / "tiny_chain.npz") as b:
        assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)


def test_collect_all_needs_overwrite_to_replace_the_committed_datasets(tmp_path):
    """Run on a copy (its `cd "$(dirname "$0")/.."` lands in tmp_path), so a broken guard cannot touch the real ones."""
    (tmp_path / "datasets").mkdir()
    shutil.copy(ROOT / "datasets" / "collect_all.sh", tmp_path / "datasets")
    p = subprocess.run(["bash", str(tmp_path / "datasets" / "collect_all.sh"), "Hopper-v4=1000"], capture_output=True,
                       text=True, cwd=tmp_path, timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--overwrite" in p.stderr, p.stderr
    assert sorted(q.name for q in tmp_path.rglob("*")) == ["collect_all.sh", "datasets"]  # nothing made


@pytest.mark.slow
def test_ctrl_c_is_one_line_and_keeps_every_snapshot(run_script, tmp_path):
    """Ctrl-C while torch loads: one line, exit 130, nothing written. Ctrl-C during the PPO: one line that says where
    the snapshots are, exit 130; they are all whole and `--from-snapshots` makes the datasets from them. A snapshot
    that cannot be read is one line, not a traceback."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, str(ROOT / "datasets" / "collect.py"), *map(str, TINY_PPO), "--total-timesteps", "10000000"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_signals)
    time.sleep(0.3)  # importing torch
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err == "collect.py: interrupted before the PPO started: nothing was written\n"
    assert not (tmp_path / "runs").exists()

    proc = subprocess.Popen([*cmd, "--out-dir", "out"], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=default_signals)
    seen = 0
    while seen < 3:  # three snapshots taken, the PPO going on
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
        seen += line.startswith("snapshot step=")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    snaps = tmp_path / "out" / "Hopper.snapshots"
    assert proc.returncode == 130 and len(err.splitlines()) == 1, err
    assert err.startswith("collect.py: interrupted: ") and f"--from-snapshots {snaps.relative_to(tmp_path)}" in err
    kept, total = collect.load_snapshots(snaps)
    assert len(kept) >= 3 and total == 10_000_000
    p = run_script("datasets/collect.py", *TINY_PPO, "--from-snapshots", snaps, "--out-dir", "again")
    assert p.returncode == 0, p.stderr
    assert sorted(f.name for f in (tmp_path / "again").glob("Hopper.*.npz")) == [f"Hopper.{i}.npz" for i in range(3)]

    (snaps / "step_999999999.npz").write_bytes(b"cut short by a full disk")
    with pytest.raises(SystemExit) as e:
        collect.load_snapshots(snaps)
    assert e.value.code == 2
