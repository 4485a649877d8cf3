"""The SAC family: gradient masking, equivalences, determinism, episode boundaries, end-to-end runs, learning,
bad input. The gradient tests import the scripts' own loss functions; what runkit.py does for every script
(signals, divergence, checkpoints, the run folder) is tested in test_runkit.py."""

import os
import runpy
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import (
    ROOT,
    assert_same_parameters,
    exits_2_with_one_line,
    main_here,
    only_run_dir,
    read_scalars,
    saved_model,
)
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData

import sac
import sac_doubel
import sac_doubel_nb

OBS_DIM, ACT_DIM, N = 5, 3, 64
GAMMA, LAM = 0.99, 0.3


def random_batch(module, seed=0):
    """A float64 batch in the script's own Batch type, with a few terminal transitions."""
    gen = torch.Generator().manual_seed(seed)
    rand = lambda *shape: torch.randn(*shape, generator=gen, dtype=torch.float64)
    dones = (torch.rand(N, generator=gen) < 0.25).double()
    assert 0 < dones.sum() < N
    batch = module.Batch(rand(N, OBS_DIM), rand(N, ACT_DIM), rand(N, OBS_DIM), rand(N), dones)
    next_actions, next_log_pi, target = rand(N, ACT_DIM), rand(N), rand(N)
    return batch, next_actions, next_log_pi, target


def make_critic(module, seed=0, layers=2):
    torch.manual_seed(seed)
    return module.SoftQNetwork(OBS_DIM, ACT_DIM, layers=layers, hidden=32).double()


def grads(loss, params):
    """d loss / d params, with exact zeros where the loss does not depend on a parameter."""
    gs = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, gs)]


def unmasked_residual(qf, batch, next_actions, next_log_pi, alpha):
    """R = r + gamma (1-d) (Q(s',a') - alpha log pi) - Q(s,a), computed independently and with NO detach."""
    v_next = qf(batch.next_observations, next_actions).view(-1) - alpha * next_log_pi
    return batch.rewards + GAMMA * (1 - batch.dones) * v_next - qf(batch.observations, batch.actions).view(-1), v_next


@pytest.mark.parametrize("layers", [2, 3])
def test_doubel_term_reaches_hidden_layers_only(layers):
    qf = make_critic(sac_doubel, layers=layers)
    batch, next_actions, next_log_pi, target = random_batch(sac_doubel)
    alpha = torch.tensor(0.2, dtype=torch.float64)
    qf_loss, doubel_loss, q = sac_doubel.critic_loss(qf, batch, target, next_actions, next_log_pi, alpha, GAMMA, LAM)
    head, hidden = list(qf.head.parameters()), list(qf.phi.parameters())

    # the head (w, b) gets exactly zero gradient from the DouBel term
    for g in grads(doubel_loss, head):
        assert torch.count_nonzero(g) == 0
    # the hidden layers get the gradient of the same residual computed with an unmasked head ...
    residual, _ = unmasked_residual(qf, batch, next_actions, next_log_pi, alpha)
    reference = LAM * residual.pow(2).mean()
    torch.testing.assert_close(doubel_loss, reference, rtol=1e-12, atol=0)
    for g, g_ref in zip(grads(doubel_loss, hidden), grads(reference, hidden)):
        assert torch.count_nonzero(g) > 0
        torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-12)
    # ... which, unmasked, would also have moved the head: the mask is what keeps it out
    assert any(torch.count_nonzero(g) > 0 for g in grads(reference, head))

    # the FQE term is sac.py's, and its gradient is untouched by the DouBel term
    base_loss, base_q = sac.critic_loss(qf, batch, target)
    torch.testing.assert_close(qf_loss, base_loss, rtol=0, atol=0)
    torch.testing.assert_close(q, base_q, rtol=0, atol=0)
    params = head + hidden
    total = grads(qf_loss + doubel_loss, params)
    for g_total, g_fqe, g_doubel in zip(total, grads(base_loss, params), grads(doubel_loss, params)):
        torch.testing.assert_close(g_total, g_fqe + g_doubel, rtol=1e-12, atol=1e-14)
    for g_total, g_fqe in zip(total[: len(head)], grads(base_loss, head)):
        torch.testing.assert_close(g_total, g_fqe, rtol=0, atol=0)


def test_bias_correction_reaches_hidden_layers_only_and_g_learns_from_its_own_loss():
    qf = make_critic(sac_doubel_nb)
    torch.manual_seed(1)
    g = sac_doubel_nb.ValueNetwork(OBS_DIM, hidden=32).double()
    batch, next_actions, next_log_pi, target = random_batch(sac_doubel_nb)
    alpha = torch.tensor(0.2, dtype=torch.float64)
    g_next = g(batch.next_observations)
    qf_loss, doubel_loss, q, v_next = sac_doubel_nb.critic_loss(qf, batch, target, next_actions, next_log_pi, alpha,
                                                                GAMMA, LAM, g_next[:, 0])
    head, hidden, g_params = list(qf.head.parameters()), list(qf.phi.parameters()), list(g.parameters())

    for gr in grads(doubel_loss, head) + grads(doubel_loss, g_params):  # neither (w, b) nor g's beta
        assert torch.count_nonzero(gr) == 0
    residual, v_ref = unmasked_residual(qf, batch, next_actions, next_log_pi, alpha)
    reference = LAM * (residual.pow(2) - GAMMA**2 * (1 - batch.dones) * (g_next[:, 0].detach() - v_ref).pow(2)).mean()
    torch.testing.assert_close(doubel_loss, reference, rtol=1e-12, atol=0)
    for gr, g_ref in zip(grads(doubel_loss, hidden), grads(reference, hidden)):
        torch.testing.assert_close(gr, g_ref, rtol=1e-10, atol=1e-12)
    # the correction changes the gradient: it is not a no-op
    plain = sac_doubel.critic_loss(qf, batch, target, next_actions, next_log_pi, alpha, GAMMA, LAM)[1]
    assert not torch.allclose(grads(doubel_loss, hidden)[0], grads(plain, hidden)[0])

    # g's regression target is the critic's soft value of s', detached: g's loss moves g and nothing else
    assert not v_next.requires_grad
    torch.testing.assert_close(v_next, v_ref.detach(), rtol=1e-12, atol=1e-12)
    g_loss = torch.nn.functional.mse_loss(g_next, torch.stack([v_next, v_next], 1))
    assert all(torch.count_nonzero(gr) > 0 for gr in grads(g_loss, g_params))
    assert all(torch.count_nonzero(gr) == 0 for gr in grads(g_loss, head + hidden))
    # the FQE term is untouched
    torch.testing.assert_close(qf_loss, sac.critic_loss(qf, batch, target)[0], rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------------------------------
# Whole runs

FAST = ["--env-id", "Hopper-v4", "--threads", "1", "--save-model", "--eval-episodes", "1", "--batch-size", 64]


@pytest.mark.slow
def test_lam_zero_is_sac_bit_for_bit(tmp_path):
    """sac_doubel.py --lam 0 --target-every 0 and sac_doubel_nb.py --lam 0 are sac.py, parameter for parameter."""
    flags = FAST + ["--total-timesteps", 500, "--learning-starts", 250, "--eval-every", 0, "--target-every", 0]
    models = {}
    for script, extra in [("sac.py", []), ("sac_doubel.py", ["--lam", 0]), ("sac_doubel_nb.py", ["--lam", 0]),
                          ("sac_doubel.py", ["--lam", 0.1])]:
        cwd = tmp_path / f"{script}{extra}"
        cwd.mkdir()
        # in this process (no new interpreter): the runs are compared, their start-up is tested elsewhere
        result = main_here(script, *flags, *extra, cwd=cwd)
        assert result.returncode == 0, result.stderr
        models[script, tuple(extra)] = saved_model(cwd)
    reference = models["sac.py", ()]
    assert_same_parameters(models["sac_doubel.py", ("--lam", 0)], reference)
    assert_same_parameters(models["sac_doubel_nb.py", ("--lam", 0)], reference)
    with pytest.raises(AssertionError):  # and lam > 0 does change the critics
        assert_same_parameters(models["sac_doubel.py", ("--lam", 0.1)], reference)


TAGS = {"charts/episodic_return", "charts/episodic_length", "charts/SPS", "eval/episodic_return", "losses/qf_loss",
        "losses/bellman_error", "losses/qf_values", "losses/actor_loss", "losses/alpha"}


@pytest.mark.parametrize("script,extra_tags", [("sac.py", set()), ("sac_doubel.py", {"losses/doubel_loss"}),
                                               ("sac_doubel_nb.py", {"losses/doubel_loss", "losses/g_loss"})])
def test_end_to_end_writes_the_documented_tags(run_script, tmp_path, script, extra_tags):
    result = run_script(script, *FAST, "--total-timesteps", 600, "--learning-starts", 200, "--eval-every", 300,
                        "--log-every", 200, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    scalars = read_scalars(only_run_dir(tmp_path))
    assert TAGS | extra_tags <= set(scalars)
    assert ("losses/g_loss" in scalars) == ("losses/g_loss" in extra_tags)
    for tag, points in scalars.items():
        assert np.all(np.isfinite([v for _, v in points])), tag
    assert [s for s, _ in scalars["losses/qf_loss"]] == [200, 400, 600]
    assert [s for s, _ in scalars["eval/episodic_return"]] == [300, 600]
    model = saved_model(tmp_path)  # loads back with weights_only=True
    # Gymnasium's "out of date" warning for the paper's v4 ids is one clean line, without ANSI codes
    assert result.stdout.count(f"note: Hopper-v4 is out of date in Gymnasium {gym.__version__} (a newer version "
                               "exists); kept because the paper used it\n") == 1, result.stdout
    assert "\x1b[" not in result.stdout + result.stderr and "out of date" not in result.stderr
    # the flags are in the HPARAMS tab, written into the run's own folder (add_hparams would have made a second one)
    run_dir = only_run_dir(tmp_path)
    assert not [p for p in run_dir.iterdir() if p.is_dir()]
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    session = HParamsPluginData.FromString(acc.PluginTagToContent("hparams")["_hparams_/session_start_info"])
    hparams = session.session_start_info.hparams
    assert hparams["target_every"].number_value == (0 if script == "sac.py" else 10)
    assert hparams["env_id"].string_value == "Hopper-v4"
    assert ("lam" in hparams) == (script != "sac.py")
    experiment = HParamsPluginData.FromString(acc.PluginTagToContent("hparams")["_hparams_/experiment"])
    assert "eval/episodic_return" in {m.name.tag for m in experiment.experiment.metric_infos}
    assert set(model) == {"script", "args", "actor", "qf1", "qf2"} | ({"g"} if script == "sac_doubel_nb.py" else set())
    assert model["script"] == script and model["args"]["env_id"] == "Hopper-v4" and model["args"]["log_every"] == 200


@pytest.mark.slow
def test_same_seed_same_logs(run_script, tmp_path):
    logs = []
    for i in range(2):
        cwd = tmp_path / str(i)
        cwd.mkdir()
        result = run_script("sac_doubel_nb.py", *FAST, "--total-timesteps", 600, "--learning-starts", 300,
                            "--eval-every", 300, "--log-every", 100, cwd=cwd)
        assert result.returncode == 0, result.stderr
        scalars = read_scalars(only_run_dir(cwd))
        del scalars["charts/SPS"]  # wall-clock time, the one thing allowed to differ
        logs.append(scalars)
    assert logs[0] == logs[1]
    assert len(logs[0]["losses/doubel_loss"]) == 4  # steps 300, 400, 500, 600


@pytest.mark.parametrize("script", ["sac.py", "sac_doubel.py", "sac_doubel_nb.py"])
@pytest.mark.slow
def test_log_every_does_not_change_training(tmp_path, script):
    """Logging reads the update's own a', evaluation and checkpoints draw from no training generator: --log-every 50
    with no evaluation or checkpoint, and --log-every 250 with an evaluation and a checkpoint mid-run, train the same
    networks, bit for bit."""
    models = []
    for log_every, points, every in ((50, 6, 0), (250, 2, 300)):  # logs at 250, 300, ..., 500 or at 250, 500
        cwd = tmp_path / str(log_every)
        cwd.mkdir()
        # in this process (no new interpreter): the runs are compared, their start-up is tested elsewhere
        result = main_here(script, *FAST, "--total-timesteps", 500, "--learning-starts", 250, "--eval-every", every,
                            "--checkpoint-every", every, "--log-every", log_every, cwd=cwd)
        assert result.returncode == 0, result.stderr
        assert len(read_scalars(only_run_dir(cwd))["losses/bellman_error"]) == points
        models.append(saved_model(cwd))
    assert_same_parameters(*models)


# ---------------------------------------------------------------------------------------------------------------------
# The temperature with narrow action bounds (Humanoid-v4: +-0.4)


@pytest.mark.parametrize("module", [sac, sac_doubel, sac_doubel_nb])
def test_entropy_is_measured_in_the_squashed_space(module):
    """With bounds +-0.4 in 17 dimensions (Humanoid-v4), the largest entropy the policy can reach is above every MBPO
    target: log pi is a density over tanh's [-1, 1]^d, not over environment units (where the ceiling is -3.79)."""
    act_dim, bound = 17, 0.4
    actor = module.Actor(3, act_dim, np.full(act_dim, -bound), np.full(act_dim, bound), hidden=8)
    torch.manual_seed(0)
    best = -np.inf
    with torch.no_grad():
        actor.mean.weight.zero_(), actor.mean.bias.zero_(), actor.log_std.weight.zero_()
        for log_std in np.linspace(-2, 2, 21):  # mean 0, the widest useful spread lies in between
            actor.log_std.bias.fill_(log_std)
            actions, log_pi = actor(torch.zeros(4096, 3))
            assert actions.abs().max() <= bound
            best = max(best, -log_pi.mean().item())
    assert best > max(module.MBPO_TARGET_ENTROPY.values()) + 1, best
    assert best < act_dim * np.log(2)  # the uniform distribution on [-1, 1]^17 bounds it


@pytest.mark.slow
def test_humanoid_temperature_falls(run_script, tmp_path):
    """On Humanoid-v4 (MBPO target entropy -2), alpha falls from 1 in the first updates, as it does on Hopper."""
    result = run_script("sac.py", "--env-id", "Humanoid-v4", "--threads", "1", "--total-timesteps", 900,
                        "--learning-starts", 300, "--eval-every", 0, "--log-every", 300, "--buffer-size", 1000,
                        "--checkpoint-every", 0, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    alphas = [v for _, v in read_scalars(only_run_dir(tmp_path))["losses/alpha"]]
    assert alphas[0] == 1.0 and alphas[-1] < 0.9, alphas


# ---------------------------------------------------------------------------------------------------------------------
# Episode boundaries: a scripted environment that terminates and truncates

MAX_STEPS = 5  # time limit; even episodes terminate earlier, at step TERMINATE_AT


class ScriptedEnv(gym.Env):
    """obs = (episode, t). Even episodes terminate at t = 3; odd ones run into the 5-step time limit."""

    TERMINATE_AT = 3
    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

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


gym.register("DouBelScripted-v0", entry_point=ScriptedEnv, max_episode_steps=MAX_STEPS)


@pytest.mark.parametrize("script", ["sac.py", "sac_doubel.py", "sac_doubel_nb.py"])
def test_replay_buffer_at_episode_boundaries(script, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    steps = 40
    monkeypatch.setattr(sys, "argv", [script, "--env-id", "DouBelScripted-v0", "--total-timesteps", str(steps),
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


# ---------------------------------------------------------------------------------------------------------------------
# Learning on a small budget


@pytest.mark.slow
def test_sac_learns_pendulum(run_script, tmp_path):
    """A random policy scores about -1200 on Pendulum-v1; after 5000 steps (batch 64) SAC scores far above it."""
    result = run_script("sac.py", "--env-id", "Pendulum-v1", "--threads", "1", "--total-timesteps", 5000,
                        "--learning-starts", 1000, "--eval-every", 5000, "--eval-episodes", 5, "--batch-size", 64,
                        "--checkpoint-every", 0, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    scalars = read_scalars(only_run_dir(tmp_path))
    final_return = scalars["eval/episodic_return"][-1][1]
    assert final_return > -400, final_return


# ---------------------------------------------------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize("script,args,message", [
    ("sac.py", ["--env-id", "NoSuchEnv-v0"], "unknown environment"),
    ("sac.py", ["--env-id", "CartPole-v1"], "continuous (Box) action space"),
    ("sac.py", ["--target-every", "-1"], "--target-every"),
    ("sac.py", ["--batch-size", "0"], "--batch-size"),
    ("sac_doubel.py", ["--lam", "-0.1"], "--lam"),
    ("sac_doubel.py", ["--env-id", "MountainCar-v0"], "continuous (Box) action space"),
    ("sac_doubel_nb.py", ["--lam", "-1"], "--lam"),
    ("sac_doubel_nb.py", ["--env-id", "Hopper-v99"], "unknown environment"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, script, args, message):
    result = main_here(script, *args, cwd=tmp_path)  # the script's main, in this process (a shell's run: test_runkit)
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip() and "Warn" not in line]
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith(f"{script}: error:"), result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "runs").exists()  # stopped before any work


# ---------------------------------------------------------------------------------------------------------------------
# Guards: every float flag finite and in range, the seed, the run name, ids that cannot be made (in-process: fast)

NAN, INF = float("nan"), float("inf")
GUARDS = [
    ({"gamma": NAN}, "--gamma must be finite"), ({"gamma": 1.5}, "--gamma must be in [0, 1]"),
    ({"gamma": -1.0}, "--gamma must be in [0, 1]"), ({"learning_rate": INF}, "--learning-rate must be finite"),
    ({"learning_rate": 0.0}, "--learning-rate > 0"), ({"learning_rate": -1.0}, "--learning-rate > 0"),
    ({"lam": NAN}, "--lam must be finite"), ({"lam": INF}, "--lam must be finite"),
    ({"target_entropy": NAN}, "--target-entropy must be finite"), ({"target_entropy": -INF}, "--target-entropy"),
    ({"tau": NAN}, "--tau must be finite"), ({"tau": 0.0}, "--tau must be in (0, 1]"),
    ({"seed": -1}, "--seed must be in [0, 2**32)"), ({"seed": 2**32}, "--seed must be in [0, 2**32)"),
    ({"exp_name": "/../x"}, "--exp-name"), ({"exp_name": "a/b"}, "--exp-name"), ({"exp_name": ".."}, "--exp-name"),
    ({"checkpoint_every": -1}, "--checkpoint-every"),
    ({"env_id": "Hopper-v3"}, "cannot make environment 'Hopper-v3'"),
    ({"env_id": "Pusher-v4"}, "cannot make environment 'Pusher-v4'"),
    ({"env_id": "phys2d/CartPole-v1"}, "cannot make environment 'phys2d/CartPole-v1'"),
    ({"env_id": "tabular/Blackjack-v0"}, "cannot make environment 'tabular/Blackjack-v0'"),
    ({"env_id": "GymV26Environment-v0"}, "cannot make environment 'GymV26Environment-v0'"),
]


@pytest.mark.parametrize("module", [sac, sac_doubel, sac_doubel_nb])
@pytest.mark.parametrize("flags,message", GUARDS)
def test_guards_exit_2_with_one_line(capsys, module, flags, message):
    if not all(hasattr(module.Args, k) for k in flags):
        pytest.skip("not a flag of this script")
    script = os.path.basename(module.__file__)
    exits_2_with_one_line(capsys, lambda: module.check_args(module.Args(**flags)), script, message)


@pytest.mark.parametrize("script,args,message", [
    ("sac_doubel.py", ["--gamma", "nan"], "--gamma must be finite"),
    ("sac.py", ["--buffer-size", 10**12], "the replay buffer needs"),  # refused before it is allocated
    ("sac_doubel_nb.py", ["--env-id", "Pusher-v4"], "cannot make environment 'Pusher-v4'"),
])
def test_guards_from_the_command_line(run_script, tmp_path, script, args, message):
    result = run_script(script, *args, timeout=120)
    assert result.returncode == 2, result.stderr
    assert result.stderr.splitlines() == [line for line in result.stderr.splitlines() if message in line]
    assert len(result.stderr.splitlines()) == 1 and result.stderr.startswith(f"{script}: error:"), result.stderr
    assert not (tmp_path / "runs").exists()
