"""The sweep's grids: the variants (label -> script and flags), the named grids, the paper's Table 2, and the job
list a grid makes (one job per variant x environment x seed x override, seed-major). Used by benchmarks/sweep.py
(its command line and docstring say how to run them) and its runner and report modules."""

import re
import shlex
from dataclasses import dataclass, replace
from pathlib import Path

# What a variant's script does by default that its label names (the report's variants table).
VARIANT_NOTES = {"SAC": "Polyak-averaged target, the script's default",
                 "DouBel": "its defaults: --target-every 10 --lam 0.1",
                 "DouBel (NB)": "its defaults: --target-every 10 --lam 0.1",
                 "SAC + BC (T10)": "its defaults: --target-every 10 --lam 0.1",
                 "DQN": "its defaults: the target replaced every gradient step (--target-every 1)",
                 "DQN + DouBel": "its defaults: --target-every 1 --lam 0.2",
                 "SAC (SB3)": "stable-baselines3 2.9.2's SAC, the flags and evaluation of sac.py"}
# label -> (script, flags). Every script's defaults are the paper's Table 3 settings; only the budget changes.
VARIANTS = {
    "SAC": ("sac.py", ()),
    "SAC (T10)": ("sac.py", ("--target-every", "10")),
    "SAC (H3)": ("sac.py", ("--critic-layers", "3")),
    "DouBel": ("sac_doubel.py", ()),  # --target-every 10 --lam 0.1 are its defaults
    "DouBel (NB)": ("sac_doubel_nb.py", ()),
    "DouBel (H3)": ("sac_doubel.py", ("--critic-layers", "3")),
    # the temperature's target at -dim(A) = -6 on Walker2d (stable-baselines3's and the SAC paper's default), where
    # the scripts' default is MBPO's -3 (Table 3)
    "SAC (entropy -6)": ("sac.py", ("--target-entropy", "-6")),
    "DouBel (entropy -6)": ("sac_doubel.py", ("--target-entropy", "-6")),
    "DouBel (NB, H3)": ("sac_doubel_nb.py", ("--critic-layers", "3")),
    "SAC + BC (T10)": ("sac_bc.py", ()),  # --target-every 10 is its default
    "DQN": ("dqn.py", ()),
    "DQN + DouBel": ("dqn_doubel.py", ()),  # --lam 0.2 is its default
    "DQN + DouBel (lam 0.2)": ("dqn_doubel.py", ()),  # the same runs as "DQN + DouBel", labelled for dqn-a4
    "DQN + DouBel (lam 0.05)": ("dqn_doubel.py", ("--lam", "0.05")),
    "DQN + DouBel (lam 0.1)": ("dqn_doubel.py", ("--lam", "0.1")),
    # stable-baselines3's own SAC, the library the paper's SAC is (benchmarks/sb3_sac.py; not in requirements.txt)
    "SAC (SB3)": ("benchmarks/sb3_sac.py", ()),
}


@dataclass(frozen=True)
class Grid:
    variants: tuple
    """labels of VARIANTS"""
    envs: tuple
    seeds: tuple
    total_timesteps: int
    overrides: tuple = ((),)
    """flag lists crossed with every variant (one job per variant x override); () = the variant as it is"""
    common_flags: tuple = ()
    """flags added to every job (after the variant's and the override's)"""
    note: str = ""
    borrows: tuple = ()
    """(variant, grid) pairs: that variant's runs are the other grid's, the same command, read there, never rerun"""


SAC5 = ("SAC", "SAC (T10)", "DouBel", "DouBel (NB)", "SAC + BC (T10)")
TABLE2_COLUMNS = ("DouBel", "DouBel (NB)", "SAC", "SAC (T10)", "DouBel (H3)", "DouBel (NB, H3)", "SAC (H3)")
LAMS = ("0.01", "0.05", "0.1", "0.2", "0.5")

GRIDS = {
    "walker-must": Grid(SAC5, ("Walker2d-v4",), (1, 2, 3, 4, 5), 100_000,
                        note="The runs resumed under a newer version of their script up to commit 7321454 (SAC "
                             "(T10), DouBel (NB) and SAC + BC (T10), seed 2: ✱ in the last table) crossed versions "
                             "that differ in flag parsing and help text only, not in what a run computes (`git diff "
                             "363074c 9de220f -- sac.py`, `git diff 9de220f a8395e0 -- sac_doubel_nb.py sac_bc.py`)"),
    # --checkpoint-every 10000: a hard kill (SIGKILL, a machine that stops at once) loses at most 10K steps of a
    # run, not the scripts' default 50K; checkpoints do not change what a run computes (tests/test_resume.py)
    "hopper-should": Grid(("SAC", "SAC (T10)", "DouBel"), ("Hopper-v4",), (1, 2, 3, 4, 5), 100_000,
                          common_flags=("--checkpoint-every", "10000")),
    # App. A.3: "The experimental setting is that of Sec. 6.2, using a three hidden layer critic."
    "lam-sweep": Grid(("DouBel (H3)",), ("Walker2d-v4",), (1, 2, 3), 100_000,
                      overrides=tuple(("--lam", lam) for lam in LAMS), common_flags=("--checkpoint-every", "10000"),
                      note="App. A.3 runs the lam sweep with a three hidden layer critic, so this grid does too. "
                           "What A.3 reports (Fig. 8, 20 seeds, 500K steps): lam 0.05, 0.1 and 0.2 perform rather "
                           "similarly (0.05 slightly above 0.1); 0.01 shows signs of instability (as lam goes to 0 "
                           "DouBel becomes SAC (T10)); with 0.5 and 1.0 learning becomes slow rather than unstable"),
    # Table 2: 5 environments x 7 columns, 20 seeds, 500K steps (a cluster's job; the HalfCheetah H3 cells are
    # "-" in the paper, run here all the same so the table has no hole)
    "paper": Grid(TABLE2_COLUMNS, ("Walker2d-v4", "Ant-v4", "Hopper-v4", "Humanoid-v4", "HalfCheetah-v4"),
                  tuple(range(1, 21)), 500_000),
    # Is sac.py as strong as the library the paper built on? stable-baselines3 SAC beside walker-must's SAC runs
    "sb3-baseline": Grid(("SAC (SB3)", "SAC"), ("Walker2d-v4",), (1, 2, 3, 4, 5), 100_000,
                         borrows=(("SAC", "walker-must"),),
                         note="The SAC runs are walker-must's (the same commands, read from its folders); only "
                              "stable-baselines3's are this grid's own"),
    # Table 2's budget on the environment of its largest gap; seeds 1-5 of both come before 6-8 (seed-major order)
    "walker-500k": Grid(("SAC", "DouBel"), ("Walker2d-v4",), tuple(range(1, 9)), 500_000,
                        common_flags=("--checkpoint-every", "10000"),
                        note="Seed 1 started again from scratch three times: a run's checkpoint, logs and events "
                             "are git-ignored, and each time they were lost with the session checkout that held "
                             "them (SAC / DouBel at 280K / 215K steps on b0abd36's scripts, then at 260K / 200K and "
                             "365K / 290K on 5e541d9's); none of those steps is in the runs shown. DouBel seed 4 and "
                             "SAC seed 5 were lost the same way at 411K and 255K steps (the session-side copy meant "
                             "to carry them sat under a git-ignored path) and started again from scratch on "
                             "5e541d9's scripts: their first 40 and 25 evaluations (to 400K and 250K) equal the lost "
                             "runs' exactly, DouBel's across the lost run's resume at 144K. Runs resumed under a newer "
                             "script version (✱ in the "
                             "last table) cross versions that `python benchmarks/bitwise_check.py --base b0abd36` "
                             "found to compute the same, bit for bit (checkpoints, models, every logged scalar but "
                             "SPS): [bitwise_check.md](bitwise_check.md). Reading the 16 runs against Table 2: "
                             "our DouBel lands on the paper's DouBel, but our Polyak-averaged SAC is far stronger "
                             "than the paper's SAC (every one of its 8 seeds ends above Table 2's SAC mean), so the "
                             "paper's DouBel-over-SAC gap does not appear here: DouBel > SAC is undecided at every "
                             "fifth of the budget. Why the paper's SAC was weaker is not known. It is not the target "
                             "entropy: at stable-baselines3's -6 instead of Table 3's -3, SAC ends higher still "
                             "and DouBel > SAC stays undecided ([walker_500k_entropy.md](walker_500k_entropy.md)); "
                             "and sac.py is not significantly weaker than stable-baselines3's SAC at 100K steps "
                             "([sb3_baseline.md](sb3_baseline.md))"),
    "walker-500k-h3": Grid(("DouBel (H3)", "SAC (H3)"), ("Walker2d-v4",), (1, 2, 3, 4, 5), 500_000,
                           common_flags=("--checkpoint-every", "10000")),
    # Is the paper's weaker SAC its target entropy? Table 3 gives MBPO's -3 (walker-500k's runs); stable-baselines3,
    # whose SAC the paper used, defaults to -dim(A) = -6. --save-model: seed 1's policies are committed to watch
    "walker-500k-entropy": Grid(("SAC (entropy -6)", "DouBel (entropy -6)"), ("Walker2d-v4",), (1, 2, 3, 4, 5),
                                500_000, common_flags=("--checkpoint-every", "10000", "--save-model"),
                                note="Seed 1 of both variants started on 4dc705f's scripts (d00ab40's with the "
                                     "losses/entropy tag added, as that session recorded; its work never landed, so "
                                     "the commit is not in this history), before the machinery moved into runkit.py, "
                                     "and was stopped at 110,468 and 88,063 steps; it resumes on the runkit.py "
                                     "scripts, which `python benchmarks/bitwise_check.py --base d00ab40` found to "
                                     "compute the same, bit for bit ([bitwise_check.md](bitwise_check.md)); "
                                     "such a run is marked ✱ in the last table.\n\n"
                                     "![DouBel (entropy -6), seed 1, 500K steps](walker_500k_entropy_doubel_seed1.gif)"
                                     "\n\nThe seed-1 DouBel (entropy -6) policy at 500K steps (its committed "
                                     "`model.pt`): the first 4 s of one deterministic episode (return 5302 over "
                                     "1000 steps), made by `python benchmarks/policy_gif.py benchmarks/results/"
                                     "sweep_raw/walker-500k-entropy/DouBel_entropy_-6/Walker2d-v4/seed1/runs/"
                                     "Walker2d-v4__sac_doubel__1__1798137134/model.pt --out benchmarks/results/"
                                     "walker_500k_entropy_doubel_seed1.gif`, which records it with `enjoy.py "
                                     "--capture-video --episodes 1 --seed 1`"),
    # Table 2's DouBel (NB) cell at the paper's budget (walker-500k has its SAC and DouBel)
    "walker-500k-nb": Grid(("DouBel (NB)",), ("Walker2d-v4",), tuple(range(1, 9)), 500_000,
                           common_flags=("--checkpoint-every", "10000", "--save-model")),
    # Table 2's SAC (T10) cell (381 ± 191): does the fast hard target stay broken at 500K steps, or recover?
    "walker-500k-t10": Grid(("SAC (T10)",), ("Walker2d-v4",), (1, 2, 3), 500_000,
                            common_flags=("--checkpoint-every", "10000", "--save-model")),
    # App. A.4 / Fig. 9: the target network replaced every gradient step (the DQN scripts' default) in every variant
    "dqn-a4": Grid(("DQN", "DQN + DouBel (lam 0.05)", "DQN + DouBel (lam 0.1)", "DQN + DouBel (lam 0.2)"),
                   ("MinAtar/Breakout-v1", "MinAtar/SpaceInvaders-v1", "LunarLander-v3"), (1, 2, 3), 100_000,
                   common_flags=("--checkpoint-every", "10000"),
                   note="DQN seed 1 ran on the scripts of 6a214cf, the later runs on those of b0abd36 or newer "
                        "(a run resumed under a newer version than it started on is marked ✱ in the last table); "
                        "`python benchmarks/bitwise_check.py --base 6a214cf` and `--base b0abd36` found every "
                        "version to compute the same, bit for bit "
                        "([bitwise_check_6a214cf.md](bitwise_check_6a214cf.md), [bitwise_check.md](bitwise_check.md)). "
                        "App. A.4 names LunarLander-v2, which Gymnasium 1.x no longer has; LunarLander-v3 is the same "
                        "task with v2's bug fixes. The paper does not say which MinAtar games Fig. 9 shows, nor their "
                        "budget. With the target replaced at every gradient step, the target network is the online "
                        "one whenever a loss is computed, so the FQE residual and DouBel's R are the same number "
                        "(`losses/doubel_loss` is lam x `losses/qf_loss` at every logged step of every run, to float32 "
                        "rounding): here DouBel changes only the hidden layers' gradient, which gains lam times R^2's "
                        "path through phi(s') (the residual-gradient term) and has its path through phi(s) scaled by "
                        "1 + lam; the head's gradient is FQE's"),
    # tests: two DQN variants on CartPole, a few hundred steps
    "tiny": Grid(("DQN", "DQN + DouBel"), ("CartPole-v1",), (1, 2), 300,
                 common_flags=("--learning-starts", "100", "--eval-every", "150", "--eval-episodes", "1",
                               "--buffer-size", "1000", "--batch-size", "32", "--log-every", "50")),
}
STUDY_GRIDS = ("walker-must", "hopper-should", "lam-sweep")  # the report covers those with a finished run
# The committed study's folders. The defaults write under runs_benchmark/ (git-ignored), so that no command without
# these flags adds runs to, or rewrites, a committed file.
STUDY_FLAGS = "--raw-dir benchmarks/results/sweep_raw --out-md benchmarks/results/sample_efficiency.md"
# The defaults of --raw-dir and --out-md (git-ignored).
RAW_DIR = "runs_benchmark/sweep_raw"
OUT_MD = "runs_benchmark/sample_efficiency.md"

# The paper's Table 2: undiscounted return after 500K training steps, mean ± 95% CI over 20 runs (copied verbatim).
PAPER_TABLE2 = {
    "Walker2d": ("3684 ± 160", "3606 ± 122", "2608 ± 449", "381 ± 191", "4275 ± 179", "3928 ± 151", "3478 ± 490"),
    "Ant": ("2978 ± 408", "3613 ± 435", "3323 ± 334", "-198 ± 208", "3801 ± 582", "3717 ± 623", "3290 ± 525"),
    "Hopper": ("2387 ± 300", "2356 ± 283", "2778 ± 248", "1676 ± 400", "2844 ± 243", "3077 ± 212", "2864 ± 186"),
    "Humanoid": ("4947 ± 71", "5005 ± 51", "4567 ± 109", "4848 ± 81", "5170 ± 68", "5229 ± 36", "4823 ± 528"),
    "HalfCheetah": ("9347 ± 206", "9216 ± 129", "8847 ± 412", "8260 ± 379", "-", "-", "-"),
}

SCRIPTS_EVAL_EVERY = 10_000  # every training script's --eval-every default
GRID_FLAGS = {}  # folder name of a grid -> the --grid ... flags that rebuild it (the report's commands)


def slug(text):
    """'DouBel (NB, H3)' -> 'DouBel_NB_H3'; '--lam 0.01' -> 'lam0.01'."""
    return re.sub(r"[^A-Za-z0-9.-]+", "_", text.replace("--", "").replace("+", "plus")).strip("_")


def script_flags(text):
    """'lam=0.2,save-model' -> ('--lam', '0.2', '--save-model')."""
    out = []
    for item in filter(None, text.split(",")):
        name, eq, value = item.partition("=")
        out += [f"--{name}", value] if eq else [f"--{name}"]
    return tuple(out)


def is_custom(args):
    """Whether the flags make a grid of their own (other variants, environments, script flags or budget than the
    named grid)."""
    base = GRIDS[args.grid]
    own = args.variants or args.envs or args.overrides or args.flags
    return bool(own) or args.total_timesteps not in (0, base.total_timesteps)


def is_custom_flags(args):
    """Whether any flag that makes a grid of its own is given (before the grid is known)."""
    return bool(args.variants or args.envs or args.total_timesteps or args.overrides or args.flags)


def selected_grid(args):
    """(folder name, Grid, the --grid ... flags that rebuild it): the named grid, or one of the flags' own.

    Own variants, environments or script flags make `custom-<N>steps`: own variants or environments drop the named
    grid's overrides and common flags (they belong to its variants), --overrides replaces its overrides and --flags
    adds to its common flags; another budget alone makes `<grid>-<N>steps`. --seeds picks seeds of a named grid,
    and sets the seeds of an own grid."""
    base = GRIDS[args.grid]
    if not is_custom(args):
        return args.grid, base, f"--grid {args.grid}"
    own = bool(args.variants or args.envs or args.overrides or args.flags)
    own_variants = bool(args.variants or args.envs)
    overrides = (tuple(script_flags(o) for o in args.overrides) if args.overrides
                 else ((),) if own_variants else base.overrides)
    common = (() if own_variants else base.common_flags) + script_flags(args.flags)
    grid = replace(base, variants=args.variants or base.variants, envs=args.envs or base.envs,
                   seeds=args.seeds or base.seeds, total_timesteps=args.total_timesteps or base.total_timesteps,
                   overrides=overrides, common_flags=common, note="")  # the note is about the named grid's runs
    flags = [f"--grid {args.grid}"]
    flags += ["--variants " + " ".join(shlex.quote(v) for v in args.variants)] if args.variants else []
    flags += ["--envs " + " ".join(args.envs)] if args.envs else []
    flags += ["--overrides " + " ".join(args.overrides)] if args.overrides else []
    flags += [f"--flags {args.flags}"] if args.flags else []
    flags += ["--seeds " + " ".join(map(str, grid.seeds)), f"--total-timesteps {grid.total_timesteps}"]
    name = f"custom-{grid.total_timesteps}steps" if own else f"{args.grid}-{grid.total_timesteps}steps"
    return name, grid, " ".join(flags)


def list_jobs(grid_name, grid, raw_dir, seeds=()):
    """Seed-major: seed 1 of every variant and environment, then seed 2, ... (partial results cover all variants)."""
    jobs = []
    for seed in seeds or grid.seeds:
        for env in grid.envs:
            for variant in grid.variants:
                for override in grid.overrides:
                    script, flags = VARIANTS[variant]
                    label = variant + (" " + " ".join(override) if override else "")
                    vslug = slug(variant) + ("__" + slug("_".join(override)) if override else "")
                    home = dict(grid.borrows).get(variant, grid_name)  # a borrowed variant's runs are elsewhere
                    folder = Path(raw_dir).resolve() / home / vslug / env.replace("/", "-") / f"seed{seed}"
                    argv = ["--env-id", env, "--seed", str(seed), "--total-timesteps", str(grid.total_timesteps),
                            "--threads", "1", *flags, *override, *grid.common_flags]
                    jobs.append({"grid": grid_name, "variant": label, "env": env, "seed": seed, "script": script,
                                 "argv": argv, "folder": str(folder)})
    return jobs
