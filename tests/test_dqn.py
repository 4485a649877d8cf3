"""The DQN family: gradient masking, lam = 0 equivalence, determinism, episode boundaries, the environments,
end-to-end runs, learning, bad input. The gradient tests import the scripts' own loss functions; what runkit.py
does for every script (signals, divergence, checkpoints, the run folder) is tested in test_runkit.py."""

import os
import runpy
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import ROOT, main_here, only_run_dir, read_scalars

import dqn
import dqn_doubel

OBS_SHAPE, N_ACTIONS, N = (3, 4), 5, 64  # a 2-D observation, as MinAtar's grids: the network flattens it
GAMMA, LAM = 0.99, 0.3


def random_batch(module, seed=0):
    """A float64 batch in the script's own Batch type, with a few terminal transitions."""
    gen = torch.Generator().manual_seed(seed)
    rand = lambda *shape: torch.randn(*shape, generator=gen, dtype=torch.float64)
    dones = (torch.rand(N, generator=gen) < 0.25).double()
    assert 0 < dones.sum() < N
    actions = torch.randint(0, N_ACTIONS, (N,), generator=gen)
    return module.Batch(rand(N, *OBS_SHAPE), actions, rand(N, *OBS_SHAPE), rand(N), dones)


def make_networks(module, seed=0):
    """A Q-network and a target network with different weights (as between two target copies)."""
    torch.manual_seed(seed)
    obs_dim = int(np.prod(OBS_SHAPE))
    return (module.QNetwork(obs_dim, N_ACTIONS, hidden=32).double(),
            module.QNetwork(obs_dim, N_ACTIONS, hidden=32).double())


def grads(loss, params):
    """d loss / d params, with exact zeros where the loss does not depend on a parameter."""
    gs = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, gs)]


def unmasked_residual(q_network, batch, detach_next=False):
    """R = r + gamma (1-d) max_a' Q(s',a') - Q(s,a) with the head NOT detached, the same two forward passes."""
    q, q_next = q_network(batch.observations), q_network(batch.next_observations)
    v_next = q_next.max(1).values
    v_next = v_next.detach() if detach_next else v_next
    return batch.rewards + GAMMA * (1 - batch.dones) * v_next - q.gather(1, batch.actions[:, None]).view(-1)


def test_doubel_term_reaches_hidden_layers_only():
    q_network, target_network = make_networks(dqn_doubel)
    batch = random_batch(dqn_doubel)
    loss, info = dqn_doubel.dqn_loss(q_network, target_network, batch, GAMMA, LAM)
    qf_loss, doubel_loss = info["losses/qf_loss"], info["losses/doubel_loss"]
    head, hidden = list(q_network.head.parameters()), list(q_network.phi.parameters())

    # the head (w, b) gets exactly zero gradient from the DouBel term
    for g in grads(doubel_loss, head):
        assert torch.count_nonzero(g) == 0
    # the hidden layers get exactly the gradient of the same residual computed with an unmasked head ...
    reference = LAM * unmasked_residual(q_network, batch).pow(2).mean()
    assert torch.equal(doubel_loss, reference)
    for g, g_ref in zip(grads(doubel_loss, hidden), grads(reference, hidden)):
        assert torch.count_nonzero(g) > 0
        assert torch.equal(g, g_ref)
    # ... which agrees with the residual computed independently, with two forward passes
    q_next = q_network(batch.next_observations).max(1).values
    q_sa = q_network(batch.observations).gather(1, batch.actions[:, None]).view(-1)
    independent = LAM * (batch.rewards + GAMMA * (1 - batch.dones) * q_next - q_sa).pow(2).mean()
    for g, g_ref in zip(grads(doubel_loss, hidden), grads(independent, hidden)):
        torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-12)
    # ... through both Q(s,a) and max_a' Q(s',a'): dropping the s' path (a semi-gradient) changes it
    semi = LAM * unmasked_residual(q_network, batch, detach_next=True).pow(2).mean()
    for g, g_semi in zip(grads(doubel_loss, hidden), grads(semi, hidden)):
        assert not torch.allclose(g, g_semi)
    # ... and, unmasked, it would also have moved the head: the mask is what keeps it out
    assert all(torch.count_nonzero(g) > 0 for g in grads(reference, head))

    # the FQE term is dqn.py's, and its gradient is untouched by the DouBel term
    base_loss, base_info = dqn.dqn_loss(q_network, target_network, batch, GAMMA)
    assert torch.equal(qf_loss, base_loss)
    assert torch.equal(info["losses/qf_values"], base_info["losses/qf_values"])
    params = head + hidden
    for g, g_base in zip(grads(qf_loss, params), grads(base_loss, params)):
        assert torch.equal(g, g_base)
    total = grads(loss, params)
    for g_total, g_fqe, g_doubel in zip(total, grads(base_loss, params), grads(doubel_loss, params)):
        torch.testing.assert_close(g_total, g_fqe + g_doubel, rtol=1e-12, atol=1e-14)
    for g_total, g_fqe in zip(total[: len(head)], grads(base_loss, head)):  # the head: FQE's gradient, bit for bit
        assert torch.equal(g_total, g_fqe)
    # the target network gets no gradient at all
    assert all(torch.count_nonzero(g) == 0 for g in grads(loss, list(target_network.parameters())))


def test_fqe_target_uses_the_target_network_and_stops_at_termination():
    q_network, target_network = make_networks(dqn)
    batch = random_batch(dqn)
    loss, info = dqn.dqn_loss(q_network, target_network, batch, GAMMA)
    with torch.no_grad():
        target = batch.rewards + GAMMA * (1 - batch.dones) * target_network(batch.next_observations).max(1).values
        q_sa = q_network(batch.observations).gather(1, batch.actions[:, None]).view(-1)
    torch.testing.assert_close(loss, (q_sa - target).pow(2).mean(), rtol=1e-12, atol=0)
    # the logged Bellman error is the current network's own residual, and does not build a graph
    error = dqn_doubel.bellman_error(q_network, batch, GAMMA)
    torch.testing.assert_close(error, unmasked_residual(q_network, batch).pow(2).mean(), rtol=1e-12, atol=0)
    assert not error.requires_grad


# ---------------------------------------------------------------------------------------------------------------------
# The environments

MINATAR = ["MinAtar/Asterix-v1", "MinAtar/Breakout-v1", "MinAtar/Freeway-v1", "MinAtar/Seaquest-v1",
           "MinAtar/SpaceInvaders-v1"]


@pytest.mark.parametrize("env_id", MINATAR + ["LunarLander-v3", "CartPole-v1"])
def test_environments_make_step_and_replay(env_id):
    env = dqn_doubel.check_args(dqn_doubel.Args(env_id=env_id))
    space = env.observation_space
    obs, _ = env.reset(seed=0)
    rb = dqn_doubel.ReplayBuffer(100, space.shape, space.dtype, torch.device("cpu"))
    env.action_space.seed(0)
    for _ in range(20):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rb.add(obs, next_obs, action, reward, terminated)
        obs = env.reset()[0] if terminated or truncated else next_obs
    if env_id.startswith("MinAtar"):  # bool 10x10xC grids, kept as bool in the buffer
        assert space.dtype == np.bool_ and space.shape[:2] == (10, 10)
        assert rb.observations.dtype == torch.bool
    batch = rb.sample(8)
    assert batch.observations.dtype == torch.float32 and batch.observations.shape == (8, *space.shape)
    obs_dim = int(np.prod(space.shape))
    q = dqn_doubel.QNetwork(obs_dim, env.action_space.n)(batch.observations)
    assert q.shape == (8, env.action_space.n)
    assert len(q_layers := [m for m in dqn_doubel.QNetwork(obs_dim, 2).phi if isinstance(m, torch.nn.Linear)]) == 3
    assert all(layer.out_features == 256 for layer in q_layers)  # Table 4: 3 x 256
    env.close()


# ---------------------------------------------------------------------------------------------------------------------
# Whole runs

FAST = ["--threads", "1", "--save-model", "--eval-episodes", "2", "--buffer-size", 10_000]


def saved_model(cwd, key="q_network"):
    model = torch.load(only_run_dir(cwd) / "model.pt", weights_only=True)
    return model if key is None else model[key]


def same_parameters(a, b):
    return all(torch.equal(a[key], b[key]) for key in a)


@pytest.mark.slow
def test_lam_zero_is_dqn_bit_for_bit(tmp_path):
    """dqn_doubel.py --lam 0 is dqn.py, parameter for parameter, after 300 gradient steps (batch 64) on MinAtar."""
    flags = FAST + ["--env-id", "MinAtar/Breakout-v1", "--total-timesteps", 600, "--learning-starts", 301,
                    "--eval-every", 0, "--batch-size", 64]
    models = {}
    for script, extra in [("dqn.py", []), ("dqn_doubel.py", ["--lam", 0]), ("dqn_doubel.py", ["--lam", 0.2])]:
        cwd = tmp_path / f"{script}{extra}"
        cwd.mkdir()
        # in this process (no new interpreter): the runs are compared, their start-up is tested elsewhere
        result = main_here(script, *flags, *extra, cwd=cwd)
        assert result.returncode == 0, result.stderr
        models[script, tuple(extra)] = saved_model(cwd)
    reference = models["dqn.py", ()]
    assert same_parameters(models["dqn_doubel.py", ("--lam", 0)], reference)
    assert not same_parameters(models["dqn_doubel.py", ("--lam", 0.2)], reference)  # and lam > 0 does change it


TAGS = {"charts/episodic_return", "charts/episodic_length", "charts/SPS", "eval/episodic_return", "losses/qf_loss",
        "losses/bellman_error", "losses/qf_values"}


@pytest.mark.parametrize("script", ["dqn.py", "dqn_doubel.py"])
@pytest.mark.parametrize("env_id", ["MinAtar/SpaceInvaders-v1", pytest.param("LunarLander-v3", marks=pytest.mark.slow)])
def test_end_to_end_writes_the_documented_tags(run_script, tmp_path, script, env_id):
    result = run_script(script, *FAST, "--env-id", env_id, "--total-timesteps", 1500, "--learning-starts", 750,
                        "--batch-size", 64, "--eval-every", 750, "--log-every", 250, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "step=1500 eval_return=" in result.stdout
    scalars = read_scalars(only_run_dir(tmp_path))
    extra_tags = {"losses/doubel_loss"} if script == "dqn_doubel.py" else set()
    assert TAGS | extra_tags <= set(scalars)
    assert ("losses/doubel_loss" in scalars) == bool(extra_tags)
    for tag, points in scalars.items():
        assert np.all(np.isfinite([v for _, v in points])), tag
    assert [s for s, _ in scalars["losses/qf_loss"]] == [750, 1000, 1250, 1500]
    assert [s for s, _ in scalars["eval/episodic_return"]] == [750, 1500]
    assert len(scalars["charts/episodic_return"]) == len(scalars["charts/episodic_length"]) >= 1
    model = saved_model(tmp_path, key=None)
    assert set(model) == {"script", "args", "q_network"}
    assert model["script"] == script and model["args"]["env_id"] == env_id and model["args"]["log_every"] == 250
    assert set(model["q_network"]) == {f"phi.{i}.{p}" for i in (0, 2, 4) for p in ("weight", "bias")} | {
        "head.weight", "head.bias"}


@pytest.mark.slow
def test_same_seed_same_logs(tmp_path):
    logs = []
    for i, seed in enumerate([1, 1, 2]):
        cwd = tmp_path / str(i)
        cwd.mkdir()
        # in this process (no new interpreter): the runs are compared; sac.py's same-seed test runs in real processes
        result = main_here("dqn_doubel.py", *FAST, "--env-id", "MinAtar/Breakout-v1", "--seed", seed,
                            "--total-timesteps", 600, "--learning-starts", 300, "--batch-size", 64, "--eval-every", 300,
                            "--log-every", 100, cwd=cwd)
        assert result.returncode == 0, result.stderr
        scalars = read_scalars(only_run_dir(cwd))
        del scalars["charts/SPS"]  # wall-clock time, the one thing allowed to differ
        logs.append(scalars)
    assert logs[0] == logs[1]
    assert len(logs[0]["losses/doubel_loss"]) == 4  # steps 300, 400, 500, 600
    assert logs[0] != logs[2]  # and the seed is what fixes them


# ---------------------------------------------------------------------------------------------------------------------
# Episode boundaries: a scripted environment that terminates and truncates

MAX_STEPS = 5  # time limit; even episodes terminate earlier, at step TERMINATE_AT


class ScriptedEnv(gym.Env):
    """obs = (episode, t). Even episodes terminate at t = 3; odd ones run into the 5-step time limit."""

    TERMINATE_AT = 3
    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def __init__(self):
        self.episode, self.t = -1, 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return np.array([self.episode, 0], np.float32), {}

    def step(self, action):
        self.t += 1
        terminated = self.episode % 2 == 0 and self.t == self.TERMINATE_AT
        return np.array([self.episode, self.t], np.float32), float(self.t), terminated, False, {}


gym.register("DQNScripted-v0", entry_point=ScriptedEnv, max_episode_steps=MAX_STEPS)


@pytest.mark.parametrize("script", ["dqn.py", "dqn_doubel.py"])
def test_replay_buffer_at_episode_boundaries(script, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    steps = 40
    monkeypatch.setattr(sys, "argv", [script, "--env-id", "DQNScripted-v0", "--total-timesteps", str(steps),
                                      "--learning-starts", "1000", "--eval-every", "0", "--threads", "1"])
    runpy.run_path(str(ROOT / script), run_name="__main__")
    rb = torch.load(only_run_dir(tmp_path) / "checkpoint.pt", weights_only=True)["replay_buffer"]  # at the run's end
    assert rb["pos"] == steps and len(rb["observations"]) == steps  # every step stored once: none lost, none extra
    obs, next_obs = rb["observations"].numpy(), rb["next_observations"].numpy()
    dones, rewards = rb["dones"].numpy(), rb["rewards"].numpy()
    # no transition crosses two episodes: s' is s one step later, in the same episode
    np.testing.assert_array_equal(next_obs[:, 0], obs[:, 0])
    np.testing.assert_array_equal(next_obs[:, 1], obs[:, 1] + 1)
    np.testing.assert_array_equal(rewards, next_obs[:, 1])
    even = next_obs[:, 0] % 2 == 0
    # termination (even episodes, at t = 3) stops the bootstrap; nothing else does
    np.testing.assert_array_equal(dones, (even & (next_obs[:, 1] == ScriptedEnv.TERMINATE_AT)).astype(np.float32))
    # truncation (odd episodes, at the time limit) keeps d = 0 and stores the real last observation, not a reset
    truncated = ~even & (next_obs[:, 1] == MAX_STEPS)
    assert truncated.sum() >= 3 and dones[truncated].sum() == 0
    assert next_obs[:, 1].max() == MAX_STEPS and next_obs[even, 1].max() == ScriptedEnv.TERMINATE_AT
    # each episode starts from its reset observation
    starts = obs[:, 1] == 0
    np.testing.assert_array_equal(obs[starts, 0], np.arange(starts.sum()))
    assert set(rb["actions"].tolist()) == {0, 1}  # the actions stored are the ones taken, epsilon-greedy


# ---------------------------------------------------------------------------------------------------------------------
# Learning on a small budget

LEARN = ["--env-id", "CartPole-v1", "--threads", "1", "--total-timesteps", 10_000, "--learning-starts", 1000,
         "--batch-size", 64, "--train-frequency", 2, "--exploration-fraction", 0.25, "--eval-every", 2500,
         "--eval-episodes", 5, "--checkpoint-every", 0]


@pytest.mark.slow
@pytest.mark.parametrize("script", ["dqn.py", "dqn_doubel.py"])
def test_learns_cartpole(run_script, tmp_path, script):
    """A random policy scores about 22 on CartPole-v1 (500 at most); within 10,000 steps DQN scores several hundred."""
    result = run_script(script, *LEARN, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    returns = [v for _, v in read_scalars(only_run_dir(tmp_path))["eval/episodic_return"]]
    assert max(returns) >= 300, returns


# ---------------------------------------------------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize("script,args,message", [
    ("dqn.py", ["--env-id", "NoSuchEnv-v0"], "unknown environment"),
    ("dqn.py", ["--env-id", "MinAtar/NoSuchGame-v1"], "unknown environment"),
    ("dqn.py", ["--env-id", "Pendulum-v1"], "discrete (Discrete) action space"),
    ("dqn.py", ["--target-every", "-1"], "--target-every"),
    ("dqn.py", ["--target-every", "0"], "--target-every"),
    ("dqn_doubel.py", ["--lam", "-0.1"], "--lam"),
    ("dqn_doubel.py", ["--batch-size", "0"], "--batch-size"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, script, args, message):
    result = main_here(script, *args, cwd=tmp_path)  # the script's main, in this process (a shell's run: test_runkit)
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith(f"{script}: error:"), result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "runs").exists()  # stopped before any work


@pytest.mark.parametrize("script", ["dqn.py", "dqn_doubel.py"])
@pytest.mark.slow
def test_log_every_does_not_change_training(tmp_path, script):
    """Logging reads the update's own batch and draws from no generator (epsilon-greedy uses Python's random, the
    batches torch's), nor do evaluation and checkpoints: --log-every 25 with neither, and --log-every 150 with an
    evaluation and a checkpoint mid-run, train the same network, bit for bit."""
    models = []
    for log_every, points, every in ((25, 7, 0), (150, 2, 200)):  # logs at 150, 175, ..., 300 or at 150, 300
        cwd = tmp_path / str(log_every)
        cwd.mkdir()
        # in this process (no new interpreter): the runs are compared, their start-up is tested elsewhere
        result = main_here(script, *FAST, "--env-id", "CartPole-v1", "--total-timesteps", 300, "--learning-starts",
                            150, "--batch-size", 32, "--eval-every", every, "--checkpoint-every", every, "--log-every",
                            log_every, cwd=cwd)
        assert result.returncode == 0, result.stderr
        assert len(read_scalars(only_run_dir(cwd))["losses/bellman_error"]) == points
        models.append(saved_model(cwd))
    assert same_parameters(*models)


NAN, INF = float("nan"), float("inf")
GUARDS = [
    ({"gamma": NAN}, "--gamma must be finite"), ({"gamma": 2.0}, "--gamma must be in [0, 1]"),
    ({"learning_rate": INF}, "--learning-rate must be finite"), ({"learning_rate": 0.0}, "--learning-rate > 0"),
    ({"lam": NAN}, "--lam must be finite"), ({"lam": INF}, "--lam must be finite"),
    ({"start_e": NAN}, "--start-e must be finite"), ({"end_e": INF}, "--end-e must be finite"),
    ({"exploration_fraction": NAN}, "--exploration-fraction must be finite"),
    ({"seed": -1}, "--seed must be in [0, 2**32)"), ({"seed": 2**32}, "--seed must be in [0, 2**32)"),
    ({"exp_name": "../x"}, "--exp-name"), ({"checkpoint_every": -5}, "--checkpoint-every"),
    ({"env_id": "phys2d/CartPole-v1"}, "cannot make environment 'phys2d/CartPole-v1'"),
    ({"env_id": "tabular/Blackjack-v0"}, "cannot make environment 'tabular/Blackjack-v0'"),
    ({"env_id": "GymV26Environment-v0"}, "cannot make environment 'GymV26Environment-v0'"),
]


@pytest.mark.parametrize("module", [dqn, dqn_doubel])
@pytest.mark.parametrize("flags,message", GUARDS)
def test_guards_exit_2_with_one_line(capsys, module, flags, message):
    if not all(hasattr(module.Args, k) for k in flags):
        pytest.skip("not a flag of this script")
    with pytest.raises(SystemExit) as stopped:
        module.check_args(module.Args(**flags))
    err = capsys.readouterr().err
    script = os.path.basename(module.__file__)
    assert stopped.value.code == 2 and len(err.splitlines()) == 1, err
    assert err.startswith(f"{script}: error: ") and message in err, err


@pytest.mark.parametrize("module", [dqn, dqn_doubel])
def test_minatar_video_without_seaborn_is_one_line(capsys, monkeypatch, module):
    """MinAtar renders with seaborn, which the runtime requirements do not pin: say so before any work."""
    find_spec = module.importlib.util.find_spec
    monkeypatch.setattr(module.importlib.util, "find_spec", lambda name, *a: None if name == "seaborn"
                        else find_spec(name, *a))
    with pytest.raises(SystemExit) as stopped:
        module.check_args(module.Args(env_id="MinAtar/Breakout-v1", capture_video=True))
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and len(err.splitlines()) == 1 and "needs seaborn" in err, err
    module.check_args(module.Args(env_id="MinAtar/Breakout-v1", capture_video=False))  # without video: fine
