"""The README's install sizes and Python range: what `pip install -r requirements.txt` downloads, measured.

For each Python version, pip resolves requirements.txt without installing anything (`pip install --dry-run
--ignore-installed --only-binary=:all: --python-version V --target <tmp> --report`) against PyPI, with no pip
configuration of this machine (PIP_CONFIG_FILE=/dev/null, no PIP_* variables), then the size of every wheel it picked
is read from its download URL (an HTTP HEAD; a file:// URL: the file). On Linux x86-64 that is PyPI's CUDA build of
torch and its nvidia-*, cuda-* and triton wheels, then torch's other dependencies (sympy, networkx, ...: the
README's first CPU line fetches these with the CPU torch), then the rest (its second line). The CPU torch wheel's
size comes from a second dry run against `--cpu-source` (PyTorch's CPU index by default). A Python version for
which some requirement has no wheel is reported with pip's error line.

    python benchmarks/install_sizes.py                                  # prints the table
    python benchmarks/install_sizes.py --out runs_benchmark/install_sizes.md
    # where download.pytorch.org cannot be reached but its CPU wheel lies in a folder:
    python benchmarks/install_sizes.py --cpu-source="--no-index --find-links /opt/wheels"
"""

import concurrent.futures
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, fail, git_commit, machine, parse_flags  # noqa: E402

TORCH_PIN = "torch==2.13.0"


@dataclass
class Args:
    python: list[str] = field(default_factory=lambda: ["3.11", "3.12", "3.13", "3.14"])
    """Python versions to resolve requirements.txt for"""
    cpu_source: str = "--index-url https://download.pytorch.org/whl/cpu"
    """pip flags that find the CPU build of torch (the README's first install line)"""
    out: str = ""
    """markdown file to write (empty: print only); it must not exist unless --overwrite"""
    overwrite: bool = False
    """allow --out to replace an existing file"""


def pip_env():
    """This machine's pip configuration left out: the sizes are what a user's plain pip gets from PyPI."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIP_")}
    return dict(env, PIP_CONFIG_FILE=os.devnull, PIP_DISABLE_PIP_VERSION_CHECK="1")


def resolve(python, *pip_args):
    """(the dry run's report, None), or (None, pip's first error line)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--quiet",
               "--only-binary=:all:", "--python-version", python, "--target", str(Path(tmp) / "target"),
               "--report", str(report), *pip_args]
        try:
            p = subprocess.run(cmd, env=pip_env(), capture_output=True, text=True, timeout=1800)
        except subprocess.TimeoutExpired:
            return None, "pip took more than 30 minutes"
        if p.returncode != 0:  # the requirement pip could not satisfy, and why (a Requires-Python it skipped)
            lines = [line for line in p.stderr.splitlines() if line.startswith("ERROR")] or p.stderr.splitlines()
            main = next((line for line in lines if "Could not find a version" in line), lines[0] if lines else "")
            why = [line.removeprefix("ERROR: ") for line in lines if "Requires-Python" in line and line != main]
            return None, (main + (f" ({why[0]})" if why else "")) or f"pip exited with {p.returncode}"
        return json.loads(report.read_text()), None


def wheels(report):
    """{canonical name: (download URL, requires_dist)} of the wheels a report installs."""
    return {canonicalize_name(i["metadata"]["name"]): (i["download_info"]["url"],
                                                       i["metadata"].get("requires_dist", []))
            for i in report["install"]}


def torch_dependencies(picked, environment):
    """The names torch needs, directly or not, among the picked wheels (markers evaluated as pip did)."""
    seen, todo = set(), ["torch"]
    while todo:
        for line in picked[todo.pop()][1]:
            req = Requirement(line)
            name = canonicalize_name(req.name)
            if name in picked and name not in seen and (req.marker is None or req.marker.evaluate(
                    dict(environment, extra=""))):
                seen.add(name)
                todo.append(name)
    return seen


def is_cuda(name):
    """torch itself and the wheels only its CUDA build brings."""
    return name in ("torch", "triton") or name.startswith(("nvidia-", "cuda-"))


def size(url):
    """Bytes of the file at url (HTTP HEAD's Content-Length; a file:// URL: the file's size)."""
    parsed = urllib.parse.urlparse(url)
    if parsed.scheme == "file":
        return os.path.getsize(urllib.parse.unquote(parsed.path))
    for attempt in range(3):
        try:
            with urllib.request.urlopen(urllib.request.Request(url, method="HEAD"), timeout=60) as r:
                return int(r.headers["Content-Length"])
        except (OSError, KeyError, TypeError, ValueError) as e:
            if attempt == 2:
                fail(f"no size for {url}: {type(e).__name__}: {e}", code=1)
            time.sleep(2.0)


def sizes(urls):
    """{name: bytes} for {name: url}, eight HEAD requests at a time."""
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        return dict(zip(urls, pool.map(size, urls.values())))


def mb(n):
    return f"{n / 1e6:,.0f} MB"


def main():
    args = parse_flags(Args)
    req = ROOT / "requirements.txt"
    if platform.system() != "Linux" or platform.machine() != "x86_64":
        fail(f"measures the Linux x86-64 install (PyPI's CUDA torch); this is {platform.system()} {platform.machine()}")
    if not args.python:
        fail("--python needs at least one version, e.g. --python 3.11")
    for v in args.python:
        if not all(part.isdigit() for part in v.split(".")) or len(v.split(".")) != 2:
            fail(f"--python {v!r}: expected MAJOR.MINOR, e.g. 3.12")
    if args.out and Path(args.out).exists() and not args.overwrite:
        fail(f"{args.out} exists; pass --overwrite to replace it")
    if args.out and not os.access(Path(args.out).resolve().parent, os.W_OK):
        fail(f"cannot write {args.out}")
    rows, notes, first = [], [], None
    for v in args.python:
        report, error = resolve(v, "-r", str(req))
        if report is None:
            rows.append(f"| {v} | no: {error} | | | | | |")
            print(f"Python {v}: {error}", flush=True)
            continue
        picked = wheels(report)
        env = dict(report["environment"], python_version=v, python_full_version=f"{v}.0")
        deps = torch_dependencies(picked, env) - {n for n in picked if is_cuda(n)}
        b = sizes({n: url for n, (url, _) in picked.items()})
        cuda = [n for n in b if is_cuda(n)]
        groups = [sum(b[n] for n in cuda), sum(b[n] for n in deps), sum(b[n] for n in b if n not in deps | set(cuda))]
        rows.append(f"| {v} | yes | {len(b)} | {mb(sum(b.values()))} | {mb(groups[0])} (torch + {len(cuda) - 1} "
                    f"nvidia-*, cuda-*, triton wheels) | {mb(groups[1])} ({len(deps)} wheels) | {mb(groups[2])} |")
        print(rows[-1], flush=True)
        if first is None:
            first = (v, groups, deps)
            notes.append(f"With Python {v}: the {len(cuda) - 1} CUDA wheels are "
                         f"{', '.join(sorted(n for n in cuda if n != 'torch'))}; torch's other dependencies are "
                         f"{', '.join(sorted(deps))}.")
    python = first[0] if first else args.python[0]
    cpu, error = resolve(python, "--no-deps", *shlex.split(args.cpu_source), TORCH_PIN)
    if cpu is None:
        cpu_line = f"CPU torch (Python {python}, `{args.cpu_source}`): not resolved: {error}."
    else:
        ((_, (url, _)),) = wheels(cpu).items()
        cpu_bytes = size(url)
        cpu_line = (f"CPU torch (Python {python}, `pip ... {args.cpu_source} {TORCH_PIN}`): "
                    f"`{urllib.parse.unquote(url.rsplit('/', 1)[-1])}`, {mb(cpu_bytes)}.")
        if first:
            groups = first[1]
            cpu_line += (f" The README's CPU install, Python {python}: its first line (the CPU torch wheel and "
                         f"torch's {len(first[2])} other dependencies, at their PyPI sizes) about "
                         f"{mb(cpu_bytes + groups[1])}, its second line (the rest) {mb(groups[2])}, "
                         f"{mb(cpu_bytes + groups[1] + groups[2])} in all.")
    if args.cpu_source != Args.cpu_source:
        notes.append(f"The CPU wheel was found with `--cpu-source={args.cpu_source}` instead of PyTorch's CPU index "
                     f"(`{Args.cpu_source}`), for a machine that cannot reach download.pytorch.org.")
    print(cpu_line, flush=True)

    command = "python benchmarks/install_sizes.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    text = "\n".join([
        "# Install sizes: what `pip install -r requirements.txt` downloads", "",
        f"Command: `{command.strip()}`  ",
        f"Commit `{git_commit()}`, {machine()}, pip {pip_version()}, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
        "",
        "pip resolves requirements.txt for each Python version against PyPI with no local pip configuration and "
        "installs nothing (`--dry-run --only-binary=:all: --python-version V --target <tmp>`); each picked wheel's "
        "size is its download's Content-Length. Linux x86-64, so PyPI's torch is its CUDA build.", "",
        "| Python | resolves | wheels | download, all | torch and its CUDA wheels | torch's other dependencies | "
        "the rest |", "|---|---|---|---|---|---|---|", *rows, "", cpu_line, "", *(x for n in notes for x in (n, ""))])
    print(text)
    if args.out:
        Path(args.out).write_text(text)
        print(f"written: {args.out}")


def pip_version():
    p = subprocess.run([sys.executable, "-m", "pip", "--version"], env=pip_env(), capture_output=True, text=True)
    return p.stdout.split()[1] if p.returncode == 0 else "?"


if __name__ == "__main__":
    main()
