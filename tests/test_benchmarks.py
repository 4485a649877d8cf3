"""Benchmark guards: bad input is one line and exit 2, failed runs are never a success, no default command replaces
a committed file, a rewritten report keeps the provenance of the runs, and the statistics are the right ones."""

import importlib.util
import json
import shutil

import numpy as np
import pytest
from conftest import ROOT

TINY = ROOT / "datasets" / "tiny_chain.npz"


def load_module(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


pe = load_module("policy_eval")


def one_line(p, code, expected, script):
    assert p.returncode == code, (p.returncode, p.stdout[-2000:], p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{script}: error:") and expected in lines[0], p.stderr
    assert "Traceback" not in p.stderr


# ---------------------------------------------------------------- statistics


def test_mean_ci_of_a_skewed_positive_error_stays_positive():
    """Ant.1 BC(1)'s five final errors: mean +- t-CI was 1032.4 +- 1259.9 (below zero); the bootstrap CI is not."""
    x = [json.loads(p.read_text())["final_true_error"]
         for p in sorted((ROOT / "benchmarks/results/policy_eval_raw/Ant.1").glob("BC1__*.json"))]  # fmt: skip
    assert len(x) == 5
    m, (lo, hi) = pe.mean_ci(x, reps=2000)
    assert m == pytest.approx(np.mean(x))
    assert min(x) <= lo < m < hi <= max(x)
    assert pe.mean_ci([3.0, 3.0, 3.0]) == (3.0, (3.0, 3.0))


def test_ratio_ci_is_welch_t_on_log_errors_with_the_exact_quantile():
    """For n = 20 (the paper's seeds) too: the Student t quantile, not a table's 1.96 fallback."""
    from scipy import stats

    rng = np.random.default_rng(0)
    x, y = np.exp(rng.normal(0.0, 0.5, 20)), np.exp(rng.normal(0.7, 0.9, 20))
    r, (lo, hi) = pe.ratio_ci(x, y)
    lx, ly = np.log(x), np.log(y)
    vx, vy = lx.var(ddof=1) / 20, ly.var(ddof=1) / 20
    df = (vx + vy) ** 2 / (vx**2 / 19 + vy**2 / 19)
    half = stats.t.ppf(0.975, df) * np.sqrt(vx + vy)
    d = lx.mean() - ly.mean()
    assert r == pytest.approx(np.exp(d))
    assert (lo, hi) == pytest.approx((np.exp(d - half), np.exp(d + half)), rel=1e-9)
    assert stats.t.ppf(0.975, df) > 1.96 * 1.02  # the old table's fallback was too narrow here


def test_aggregate_iqm_and_probability_of_improvement():
    """Lower error is better: a column that is lower everywhere has P(lower) = 1 and the smaller IQM."""
    rng = np.random.default_rng(0)
    base = rng.uniform(1, 2, size=(5, 4))
    scores = {"DouBel(1)": base, "FQE(1)": base + 1.0}
    iqms, poi = pe.aggregate(scores, reps=300)
    assert iqms["DouBel(1)"][0] < iqms["FQE(1)"][0]
    lo, hi = iqms["DouBel(1)"][1]
    assert lo <= iqms["DouBel(1)"][0] <= hi
    assert poi["DouBel(1),FQE(1)"][0] == pytest.approx(1.0)


# ---------------------------------------------------------------- policy_eval.py


def tiny_datasets(tmp_path, *names, broken=False):
    folder = tmp_path / "ds"
    folder.mkdir()
    for name in names:
        if broken:  # no q_true: fqe_offline.py refuses it with exit 2
            with np.load(TINY) as f:
                np.savez(folder / f"{name}.npz", **{k: f[k] for k in f.files if k != "q_true"})
        else:
            shutil.copy(TINY, folder / f"{name}.npz")
    return folder


# the scripts a user runs (the modules sweep.py imports, like common.py, have no command line of their own)
BENCHMARKS = sorted(p.name for p in (ROOT / "benchmarks").glob("*.py") if '__name__ == "__main__"' in p.read_text())


@pytest.mark.parametrize("script", BENCHMARKS)
def test_a_flag_tyro_cannot_parse_is_one_line_and_exit_2(run_script, script):
    """tyro draws a box for a flag it cannot parse; every benchmark turns it into one line, as the training scripts."""
    p = run_script(f"benchmarks/{script}", "--no-such-flag", "1")
    one_line(p, 2, "--no-such-flag", script)


def test_policy_eval_bad_input_is_one_line(run_script, tmp_path):
    p = run_script("benchmarks/policy_eval.py", "--workers", 0, "--out-md", tmp_path / "pe.md")
    one_line(p, 2, "--workers must be positive", "policy_eval.py")
    p = run_script("benchmarks/policy_eval.py", "--columns", "FQE(3)", "--out-md", tmp_path / "pe.md")
    one_line(p, 2, "unknown column", "policy_eval.py")
    # the committed report is not replaced by a default command
    p = run_script("benchmarks/policy_eval.py", "--report-only")
    one_line(p, 2, "exists; pass --overwrite", "policy_eval.py")


def test_policy_eval_refuses_runs_made_on_another_dataset(run_script, tmp_path):
    """A re-collected dataset must not silently reuse the benchmark runs kept for the old file."""
    raw = tmp_path / "raw"
    (raw / "tiny_chain").mkdir(parents=True)
    (raw / "tiny_chain" / "dataset.sha256").write_text("0" * 64 + "\n")
    args = ["--datasets", "tiny_chain", "--raw-dir", raw, "--out-md", tmp_path / "pe.md", "--report-only"]
    p = run_script("benchmarks/policy_eval.py", *args)
    one_line(p, 2, "sha256", "policy_eval.py")
    assert not (tmp_path / "pe.md").exists()  # stopped before any work


def test_policy_eval_failed_runs_are_a_failure(run_script, tmp_path):
    """Every run failing: exit 1, the child's own error line shown, no (empty) report written."""
    folder = tiny_datasets(tmp_path, "broken", broken=True)
    args = ["--datasets", "broken", "--dataset-dir", folder, "--columns", "FQE(1)", "--seeds", 1, "--num-steps", 10,
            "--raw-dir", tmp_path / "raw", "--out-md", tmp_path / "pe.md"]  # fmt: skip
    p = run_script("benchmarks/policy_eval.py", *args)
    assert p.returncode == 1, (p.stdout, p.stderr)
    assert "FAILED broken FQE(1) seed 1 (exit code 2)" in p.stdout
    assert "fqe_offline.py: error: dataset" in p.stdout and "no key 'q_true'" in p.stdout  # the child's stderr
    assert "all 1 runs failed" in p.stderr
    assert not (tmp_path / "pe.md").exists()


@pytest.mark.slow
def test_policy_eval_report_keeps_the_runs_provenance(run_script, tmp_path):
    """Runs are stamped with their commit and machine; --report-only (by anyone, anywhere) keeps that and the notes,
    and stamps the report writer separately. The aggregate goes through rliable."""
    folder = tiny_datasets(tmp_path, "tiny_a", "tiny_b")
    common = ["--datasets", "tiny_a", "tiny_b", "--dataset-dir", folder, "--columns", "DouBel(1)", "FQE(1)",
              "--seeds", 1, "--num-steps", 20, "--eval-every", 10, "--raw-dir", tmp_path / "raw",
              "--out-md", tmp_path / "pe.md", "--bootstrap-reps", 200]  # fmt: skip
    p = run_script("benchmarks/policy_eval.py", *common, "--note", "made by the test")
    assert p.returncode == 0, (p.stdout[-3000:], p.stderr)
    run = json.loads((tmp_path / "raw" / "tiny_a" / "FQE1__1.json").read_text())
    assert set(run["made_by"]) == {"commit", "machine", "date"} and run["final_true_error"] > 0
    prov = (tmp_path / "raw" / "PROVENANCE.md").read_text()
    assert "made by the test" in prov and "4 run(s) to make" in prov
    first = (tmp_path / "pe.md").read_text()
    for png in ("table1", "aggregate_iqm", "aggregate_poi", "tiny_a", "tiny_b"):
        assert (tmp_path / f"policy_eval_{png}.png").stat().st_size > 0
    assert "| DouBel(1) |" in first and "DouBel(1) vs FQE(1) |" in first
    # a second writer without --overwrite is refused; with it, the runs' provenance survives
    p = run_script("benchmarks/policy_eval.py", *common, "--report-only")
    one_line(p, 2, "exists; pass --overwrite", "policy_eval.py")
    p = run_script("benchmarks/policy_eval.py", *common, "--report-only", "--overwrite")
    assert p.returncode == 0, p.stderr
    report = (tmp_path / "pe.md").read_text()
    assert prov.strip().splitlines()[0] in report  # the runs' own line, with its note
    assert f"4 run(s): commit {run['made_by']['commit']}" in report
    assert "(from the raw runs; no run made)" in report
    assert (tmp_path / "raw" / "PROVENANCE.md").read_text() == prov  # --report-only makes no run and adds nothing


# ---------------------------------------------------------------- sac_learning.py, doubel_forward.py


def test_sac_learning_shows_the_failed_child_and_exits_non_zero(run_script, tmp_path):
    args = ["--env-id", "CartPole-v1", "--variants", "SAC", "--steps", 100, "--eval-every", 100]
    p = run_script("benchmarks/sac_learning.py", *args, "--out-dir", tmp_path / "out")
    assert p.returncode == 1, (p.stdout, p.stderr)
    assert "FAILED SAC seed 1 (exit code 2)" in p.stdout and "sac.py: error:" in p.stdout  # the child's own line
    assert "1 of 1 runs failed" in p.stderr
    assert not (tmp_path / "out" / "sac_learning_cartpole.md").exists()


def test_sac_learning_never_replaces_a_report_unasked(tmp_path, monkeypatch, capsys):
    sl = load_module("sac_learning")
    monkeypatch.setattr(sl, "ROOT", tmp_path)
    args = sl.Args()
    sl.check_args(args)  # the default: a fresh folder, not benchmarks/results
    assert args.out_dir.startswith(str(tmp_path / "runs_benchmark" / "sac_learning__"))
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "sac_learning_hopper.md").write_text("committed")
    with pytest.raises(SystemExit) as e:
        sl.check_args(sl.Args(out_dir=str(tmp_path / "results")))
    assert e.value.code == 2 and "exists; pass --overwrite" in capsys.readouterr().err
    sl.check_args(sl.Args(out_dir=str(tmp_path / "results"), overwrite=True))
    for bad in ({"workers": 0}, {"steps": 0}, {"eval_every": 10**9}, {"variants": ["PPO"]}, {"seeds": []}):
        with pytest.raises(SystemExit) as e:
            sl.check_args(sl.Args(out_dir=str(tmp_path / "x"), **bad))
        assert e.value.code == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.parametrize("script, flags, expected", [
    ("doubel_forward.py", ["--repeats", 0], "--repeats must be positive"),
    ("doubel_forward.py", ["--iters", 0], "--iters must be positive"),
    ("doubel_forward.py", ["--out", "EXISTING"], "exists; pass --overwrite"),
    ("install_sizes.py", ["--python", "3"], "--python '3': expected MAJOR.MINOR"),  # before pip runs
    ("install_sizes.py", ["--out", "EXISTING"], "exists; pass --overwrite"),
    ("sac_speed.py", ["--learning-check", "--check-dir", "/proc/nope"], "cannot write to --check-dir /proc/nope"),
    ("policy_gif.py", ["no-such-model.pt"], "no such model file: no-such-model.pt"),
    ("policy_gif.py", ["EXISTING", "--out", "EXISTING"], "--out must end in .gif"),
    ("policy_gif.py", ["EXISTING", "--seconds", "nan"], "--seconds in (0, 60]"),
])  # fmt: skip
def test_benchmark_bad_input_is_one_line_and_leaves_the_output(script, flags, expected, run_script, tmp_path):
    (tmp_path / "EXISTING").write_text("committed")
    flags = [tmp_path / f if f == "EXISTING" else f for f in flags]
    p = run_script(f"benchmarks/{script}", *flags)
    one_line(p, 2, expected, script)
    assert (tmp_path / "EXISTING").read_text() == "committed"


def test_speed_learning_check_writes_where_it_is_told_and_by_default_not_over_the_committed_one(run_script, tmp_path):
    committed = ROOT / "benchmarks" / "results" / "speed_learning_check.md"
    before = committed.read_text()
    raw = tmp_path / "mine" / "speed_learning_check_raw"
    raw.mkdir(parents=True)
    for p in sorted((committed.parent / "speed_learning_check_raw").glob("Hopper-v4__*__1.json")):
        shutil.copy(p, raw)
    p = run_script("benchmarks/sac_speed.py", "--learning-check", "--report-only", "--check-dir", tmp_path / "mine")
    assert p.returncode == 0, p.stderr
    page = (tmp_path / "mine" / "speed_learning_check.md").read_text()
    assert f"--learning-check --check-dir {tmp_path / 'mine'}`" in page
    assert "| Hopper-v4 | fp32 | 1 |" in page and "| Hopper-v4 | bf16 | 1 |" in page and "| Walker2d-v4 |" not in page
    p = run_script("benchmarks/sac_speed.py", "--learning-check", "--report-only")  # the default folder: none yet
    assert p.returncode == 0 and "no learning-check runs yet" in p.stdout, p.stderr
    assert not (tmp_path / "runs_benchmark").exists()  # and --report-only makes none
    assert load_module("sac_speed").Args().check_dir == "runs_benchmark"
    assert committed.read_text() == before
