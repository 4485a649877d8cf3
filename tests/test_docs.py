"""The documentation cannot go stale: the walkthrough quotes the real diffs, the README's commands exist, the
contracts the code points to are in the repository."""

import importlib.util
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
WALKTHROUGH = ROOT / "docs" / "walkthrough.md"
README = ROOT / "README.md"
# spelled in two parts so that this file does not match itself
FORBIDDEN = re.compile(r"\.\./" + r"shared|DESIGN" + r"\.md|/work/" + r"shared")


def diff_u(a, b):
    """The body lines of `diff -u a b` (no ---/+++ header), right-stripped, each hunk's @@ line kept."""
    if shutil.which("diff") is None:
        pytest.fail("GNU diff is needed: the walkthrough quotes `diff -u` (difflib groups hunks differently)")
    out = subprocess.run(["diff", "-u", a, b], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode in (0, 1), out.stderr
    return [line.rstrip() for line in out.stdout.splitlines()[2:]]


def quoted_hunks(text):
    """[((a, b), [body lines])] of every ```diff block, under the latest `<!-- diff -u a b -->` marker."""
    blocks, pair, cur = [], None, None
    for line in text.splitlines():
        m = re.fullmatch(r"<!-- diff -u (\S+) (\S+) -->", line.strip())
        if m:
            pair = (m.group(1), m.group(2))
        elif cur is None and line.strip() == "```diff":
            assert pair is not None, "a ```diff block before any <!-- diff -u a b --> marker"
            cur = []
        elif cur is not None and line.strip() == "```":
            blocks.append((pair, cur))
            cur = None
        elif cur is not None and not line.startswith("@@"):
            cur.append(line.rstrip())
    assert cur is None, "an unclosed ```diff block"
    return blocks


def contains_run(haystack, needle):
    """Whether `needle` appears in `haystack` as a contiguous run of lines."""
    n = len(needle)
    return any(haystack[i : i + n] == needle for i in range(len(haystack) - n + 1))


def test_walkthrough_quotes_the_current_diffs():
    blocks = quoted_hunks(WALKTHROUGH.read_text())
    pairs = {pair for pair, _ in blocks}
    assert pairs == {("sac.py", "sac_doubel.py"), ("sac_doubel.py", "sac_doubel_nb.py")}, pairs
    for (a, b), body in blocks:
        assert body, f"an empty ```diff block for {a} -> {b}"
        assert any(line[:1] in "+-" for line in body), f"a block without a change line for {a} -> {b}: {body[:3]}"
        current = diff_u(a, b)
        assert contains_run(current, body), (
            f"docs/walkthrough.md quotes a hunk that `diff -u {a} {b}` no longer shows; first quoted line: "
            f"{body[0]!r}. Update the page from the current diff."
        )


def test_walkthrough_covers_every_changed_line():
    """Every + or - line of both diffs is quoted on the page: a change the page does not explain is a change the
    diff should not show (the diffs show the idea and nothing else)."""
    blocks = quoted_hunks(WALKTHROUGH.read_text())
    for a, b in [("sac.py", "sac_doubel.py"), ("sac_doubel.py", "sac_doubel_nb.py")]:
        quoted = [line for pair, body in blocks if pair == (a, b) for line in body]
        missing = [line for line in diff_u(a, b) if line[:1] in "+-" and line not in quoted]
        assert not missing, f"`diff -u {a} {b}` changes lines docs/walkthrough.md does not quote: {missing[:5]}"


def test_contiguity_check_can_fail():
    """The check above rejects a quoted hunk with one line edited, and one with its lines out of order."""
    current = diff_u("sac.py", "sac_doubel.py")
    body = max((b for pair, b in quoted_hunks(WALKTHROUGH.read_text()) if pair == ("sac.py", "sac_doubel.py")), key=len)
    assert contains_run(current, body)
    assert not contains_run(current, [*body[:-1], body[-1] + " # edited"])
    assert not contains_run(current, body[::-1])


def tracked_text_files():
    """The repository's files (git's list when there is one), text only."""
    try:
        names = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.splitlines()
        paths = [ROOT / n for n in names]
    except (OSError, subprocess.CalledProcessError):
        skip = {".venv", ".venv-ci", "runs", ".git"}
        paths = [p for p in ROOT.rglob("*") if not skip & set(p.relative_to(ROOT).parts)]
    for p in paths:
        if p.is_file() and p.suffix in {".py", ".md", ".sh", ".txt", ".toml", ".cfg", ".yml", ".yaml", ""}:
            try:
                yield p, p.read_text()
            except (UnicodeDecodeError, OSError):
                continue


def test_no_file_points_outside_the_repository():
    """Every contract the project relies on is written in the repository (docs/), not in the team's notes."""
    offenders = [f"{p.relative_to(ROOT)}:{text[: m.start()].count(chr(10)) + 1}"
                 for p, text in tracked_text_files() for m in FORBIDDEN.finditer(text)]
    assert not offenders, f"point at docs/ instead: {offenders}"


def test_readme_commands_name_scripts_that_exist():
    scripts = set(re.findall(r"\bpython3? (?:-m \S+ )?([\w/.-]+\.py)\b", README.read_text()))
    assert {"sac.py", "sac_doubel.py", "fqe_offline.py"} <= scripts, scripts
    missing = sorted(s for s in scripts if not (ROOT / s).is_file())
    assert not missing, f"README runs scripts that do not exist: {missing}"


def test_readme_test_command_is_the_one_ci_runs():
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip().startswith("python -m pytest")]
    assert len(ci) == 1, ci
    assert re.search(rf"^{re.escape(ci[0])}$", README.read_text(), re.M), f"README must show `{ci[0]}` verbatim"


def test_relative_links_resolve():
    """Every relative link of README, CONTRIBUTING and docs/ points at a file of the repository."""
    broken = []
    for page in [README, ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+://|#|mailto:", target):
                continue
            if not (page.parent / target.split("#")[0]).exists():
                broken.append(f"{page.relative_to(ROOT)} -> {target}")
    assert not broken, broken


def test_dataset_page_documents_every_key_the_loader_requires():
    """docs/datasets.md (where fqe_offline.py's --help points) names every key, with its dtype."""
    import fqe_offline

    page = (ROOT / "docs" / "datasets.md").read_text()
    for key in [*fqe_offline.REQUIRED_KEYS, "gamma", "env_id"]:
        assert re.search(rf"^\| `{key}` \|", page, re.M), f"docs/datasets.md has no table row for `{key}`"


def test_conventions_page_names_every_tag_the_scripts_log():
    """Every literal TensorBoard tag (charts/..., losses/..., eval/...) in a script is documented."""
    page = (ROOT / "docs" / "conventions.md").read_text()
    scripts = [p for p in ROOT.glob("*.py")] + [ROOT / "datasets" / "collect.py"]
    tags = {t for p in scripts if p.is_file() for t in re.findall(r"[\"'](charts|losses|eval)/(\w+)[\"']",
                                                                  p.read_text())}
    assert len(tags) >= 10, tags
    missing = sorted(f"{a}/{b}" for a, b in tags if f"`{a}/{b}`" not in page)
    assert not missing, f"docs/conventions.md does not document: {missing}"


def test_readme_snippet_is_the_code():
    """The README's DouBel snippet is copied from sac_doubel.py: each of its lines is a line of the script."""
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "README shows the DouBel lines in a ```python block"
    code = {line.strip() for line in (ROOT / "sac_doubel.py").read_text().splitlines()}
    stale = [line for line in blocks[0].splitlines() if line.strip() and line.strip() not in code]
    assert not stale, f"README's snippet is not in sac_doubel.py any more: {stale}"
    assert any(".detach()" in line for line in blocks[0].splitlines())


def test_readme_flag_defaults_are_the_scripts_defaults():
    """Each default in README's flag table is the `Args` default of the script(s) of its column."""
    import dataclasses
    import importlib

    columns = [["sac"], ["sac_doubel", "sac_doubel_nb", "sac_bc"], ["dqn", "dqn_doubel"]]
    defaults = {m: {f.name: f.default for f in dataclasses.fields(importlib.import_module(m).Args)}
                for col in columns for m in col}

    def shown(value):
        if value is None or value is False:
            return "off"
        return "on" if value is True else str(value)

    rows = [line for line in README.read_text().splitlines() if line.startswith("| `--")]
    checked = 0
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        if len(cells) != 5:
            continue
        flags = [f.replace("-", "_") for f in re.findall(r"`--([\w-]+)`", cells[0])]
        previous = None
        for col, cell in zip(columns, cells[1:4]):
            if cell == "same":
                cell = previous
            previous = cell
            per_script = cell.split(" / ") if len(col) == 2 and " / " in cell else [cell] * len(col)
            for module, text in zip(col, per_script):
                if text.strip() == "-":
                    assert all(f not in defaults[module] for f in flags), (module, flags)
                    continue
                values = re.findall(r"`([^`]*)`", text) or [text.strip()] * len(flags)
                assert len(values) == len(flags), row
                for flag, value in zip(flags, values):
                    assert flag in defaults[module], f"README's flag table: {module}.py has no --{flag}"
                    assert shown(defaults[module][flag]) == value, (
                        f"README says --{flag} defaults to {value!r} in {module}.py; it is {defaults[module][flag]!r}")
                    checked += 1
    assert checked >= 20, checked


def test_every_training_script_has_the_common_flags():
    """The flags docs/conventions.md promises for every training script are fields of each one's Args."""
    import dataclasses
    import importlib

    line = next(ln for ln in (ROOT / "docs" / "conventions.md").read_text().split("\n- ")
                if ln.startswith("Flags every training script has:"))
    flags = [f.replace("-", "_") for f in re.findall(r"`--(?:no-)?([\w-]+)`", line.split(":", 1)[1])]
    assert len(flags) >= 10, flags
    for module in ["sac", "sac_doubel", "sac_doubel_nb", "sac_bc", "dqn", "dqn_doubel"]:
        fields = {f.name for f in dataclasses.fields(importlib.import_module(module).Args)}
        missing = [f for f in flags if f not in fields]
        assert not missing, f"{module}.py lacks --{missing[0].replace('_', '-')}, which docs/conventions.md promises"


@pytest.mark.parametrize("script", ["sac.py", "sac_doubel.py", "sac_doubel_nb.py", "sac_bc.py", "dqn.py",
                                    "dqn_doubel.py", "enjoy.py", "fqe_offline.py", "datasets/collect.py"])
def test_help_names_the_docs_page(script):
    """`--help` prints the Args docstring: it must lead a user to the contracts written in docs/."""
    result = subprocess.run([sys.executable, str(ROOT / script), "--help"], capture_output=True, text=True,
                            timeout=120, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert result.returncode == 0, result.stderr
    pages = re.findall(r"docs/[a-z_-]+\.md", result.stdout)
    assert pages and all((ROOT / page).is_file() for page in pages), result.stdout[:400]


# The lines of the baseline that each pair diff removes: the docstring, the target cadence the paper pairs with the
# method (T10), the loss with its new terms, the update's call and backward, and (NB, BC) the checkpoint's extra
# networks. The variants are kept in step with their baseline by hand; a shared line changed in one file and not in
# the other shows up here as a new `-` line.
SAC_DOCSTRING = [
    '"""Soft Actor-Critic with the stable-baselines3 MuJoCo settings (Table 3 of the paper).',
    'The baseline of "Why not both? Combining Bellman losses in deep reinforcement learning"',
    "(Sec. 6.2). Each critic is written as features phi_theta(s, a) and a linear head (w, b), so that",
    "`diff -u sac.py sac_doubel.py` shows what DouBel adds and nothing else.",
    "",
    "    python sac.py --env-id Walker2d-v4                     # SAC",
    "    python sac.py --env-id Walker2d-v4 --target-every 10   # SAC (T10): hard target copy every 10 steps",
    "    python sac.py --env-id Walker2d-v4 --critic-layers 3   # SAC (H3)",
    "    python sac.py --resume runs/<run>                      # continue a stopped run exactly, from its checkpoint",
]
SAC_LOSS = [
    "    target_every: int = 0",
    "def critic_loss(qf, data, target):",
    '    """The FQE loss of one critic, (Q(s,a) - T)^2 (Alg. 2, line 3). Returns (qf_loss, Q(s,a))."""',
    "    return qf_loss, q",
    "            qf1_loss, qf1_a_values = critic_loss(qf1, data, target)",
    "            qf2_loss, qf2_a_values = critic_loss(qf2, data, target)",
    "            qf_loss.backward()",
]
SAC_NETS = [
    '                "log_alpha": log_alpha}',
    '        optimizers = {"q_optimizer": q_optimizer, "actor_optimizer": actor_optimizer, "a_optimizer": a_optimizer}',
    '        obs = run.start(rb, nets, optimizers, model_keys=("actor", "qf1", "qf2"))',
]
PAIR_CHANGES = {
    ("sac.py", "sac_doubel.py"): SAC_DOCSTRING + SAC_LOSS,
    ("sac.py", "sac_doubel_nb.py"): SAC_DOCSTRING + SAC_LOSS + SAC_NETS,
    ("sac.py", "sac_bc.py"): SAC_DOCSTRING + SAC_LOSS + SAC_NETS,
    ("dqn.py", "dqn_doubel.py"): [
        '"""DQN with the paper\'s Table 4 settings, the baseline of DouBel\'s discrete-action experiments.',
        '"Why not both? Combining Bellman losses in deep reinforcement learning", App. A.4. The Q-network is',
        "written as features phi_theta(s) and a linear head (w, b), one output per action, so that",
        "    python dqn.py --env-id MinAtar/Breakout-v1   # also Asterix, Freeway, Seaquest, SpaceInvaders; "
        "LunarLander-v3",
        "    python dqn.py --resume runs/<run>            # continue a stopped run exactly, from its checkpoint",
        "def dqn_loss(q_network, target_network, data, gamma):",
        '    """The FQE loss of DQN, (Q(s,a) - T)^2 (Alg. 2 without the DouBel term). Returns (the loss, the '
        'scalars to log)."""',
        "    return qf_loss, {",
        "            loss, info = dqn_loss(q_network, target_network, data, args.gamma)",
    ],
}  # fmt: skip


@pytest.mark.parametrize("pair", list(PAIR_CHANGES), ids="->".join)
def test_each_pair_diff_changes_only_the_methods_own_lines(pair):
    removed = [line[1:] for line in diff_u(*pair) if line.startswith("-")]
    assert removed == PAIR_CHANGES[pair], (
        f"`diff -u {pair[0]} {pair[1]}` changes other lines of {pair[0]} than the method's own: "
        f"{[line for line in removed if line not in PAIR_CHANGES[pair]][:3]} (a shared line edited in one file only?)"
    )


def test_readme_smoke_table_is_what_the_smoke_benchmark_measures():
    """The README's smoke commands are benchmarks/smoke_times.py's, in order: its numbers come from that script."""
    spec = importlib.util.spec_from_file_location("smoke_times", ROOT / "benchmarks" / "smoke_times.py")
    smoke = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(smoke)
    text = README.read_text()
    table = text[text.index("| script | smoke command |"):].split("\n\n")[0].splitlines()[2:]
    assert [re.search(r"`([^`]+)`", row).group(1) for row in table] == [cmd for _, cmd in smoke.SMOKE]
    assert "benchmarks/results/smoke_times.md" in text


def test_every_results_page_is_listed_in_the_results_notes():
    """docs/results-notes.md is the index of benchmarks/results/: a new page that it does not link is lost there."""
    notes = (ROOT / "docs" / "results-notes.md").read_text()
    pages = sorted(p.name for p in (ROOT / "benchmarks" / "results").glob("*.md"))
    assert len(pages) >= 10
    assert [p for p in pages if f"](../benchmarks/results/{p})" not in notes] == []


# an absolute path: a slash at the start of a token, then at least two path components
ABSOLUTE_PATH = re.compile(r"""(?:^|[\s"'`(=,\[])(/[A-Za-z][\w.+-]*/[\w./+-]+)""", re.M)
# the one a page needs: install_sizes.md measured the CPU wheel from a local wheel folder, and says so
NAMED_ON_PURPOSE = {"benchmarks/results/install_sizes.md": {"/opt/wheels"}}


def test_no_committed_record_names_a_folder_of_the_machine_it_was_made_on():
    """Results pages, result.json / attempts.json, raw JSON and logs give commands from the repository root
    (`python sac.py ...`) and the interpreter by its version: an absolute path (a virtual environment, a scratch
    folder, a home) says where a developer worked, not how to reproduce the result."""
    files = subprocess.run(["git", "ls-files", "benchmarks/results", "datasets/logs"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()
    assert len(files) > 100
    found = {}
    for name in files:
        try:
            text = (ROOT / name).read_text(encoding="utf-8")
        except (UnicodeDecodeError, FileNotFoundError):  # TensorBoard events, PNGs
            continue
        paths = set(ABSOLUTE_PATH.findall(text)) - NAMED_ON_PURPOSE.get(name, set())
        if paths:
            found[name] = sorted(paths)[:3]
    assert found == {}, f"{len(found)} committed records hold absolute paths, e.g. {list(found.items())[:3]}"
