"""benchmarks/sb3_sac.py, stable-baselines3's SAC with sac.py's flags and tags: a tiny run logs the evaluations
where the sweep reads them, and bad input is one line and exit 2."""

import pytest
from conftest import only_run_dir, read_scalars

pytest.importorskip("stable_baselines3")

SCRIPT = "benchmarks/sb3_sac.py"


@pytest.mark.slow
def test_tiny_run_logs_sac_tags_in_one_run_folder(run_script, tmp_path):
    p = run_script(SCRIPT, "--env-id", "Pendulum-v1", "--total-timesteps", 600, "--learning-starts", 200,
                   "--eval-every", 300, "--eval-episodes", 1, "--log-every", 100, "--buffer-size", 1000,
                   "--threads", 1, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "step=600 eval_return=" in p.stdout
    run = only_run_dir(tmp_path)
    assert run.name.startswith("Pendulum-v1__sb3_sac__1__")
    assert len(list(run.glob("events.out.tfevents.*"))) == 1  # SB3's own logger writes nothing
    scalars = read_scalars(run)
    assert [s for s, _ in scalars["eval/episodic_return"]] == [300, 600]
    assert [s for s, _ in scalars["charts/episodic_return"]] == [200, 400, 600]  # Pendulum: 200-step episodes
    assert [s for s, _ in scalars["charts/SPS"]] == list(range(100, 601, 100))
    for tag in ("losses/qf_loss", "losses/actor_loss", "losses/alpha"):  # SB3 trains from step 201 on
        assert [s for s, _ in scalars[tag]] == [300, 400, 500, 600], tag


def test_help_does_not_offer_resume(run_script):
    p = run_script(SCRIPT, "--help")
    assert p.returncode == 0 and "--env-id" in p.stdout
    assert "--resume" not in p.stdout  # benchmarks/sweep.py restarts such a script from scratch


@pytest.mark.parametrize("flags, message", [(("--env-id", "NoSuchEnv-v0"), "unknown environment"),
                                            (("--env-id", "CartPole-v1"), "continuous (Box) action space")])
def test_bad_input_is_one_line_and_exit_2(run_script, tmp_path, flags, message):
    p = run_script(SCRIPT, *flags)
    assert p.returncode == 2, (p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sb3_sac.py: error:") and message in lines[0], p.stderr
    assert not (tmp_path / "runs").exists()
