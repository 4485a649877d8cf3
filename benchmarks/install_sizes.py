"""The README's install sizes and Python range: what `pip install -r requirements.txt` downloads, measured.

For each Python version, pip resolves requirements.txt without installing anything (`pip install --dry-run
--ignore-installed --only-binary=:all: --python-version V --target <tmp> --report`) against PyPI, with no pip
configuration of this machine (PIP_CONFIG_FILE=/dev/null, no PIP_* variables), then the size of every wheel it picked
is read from its download URL (an HTTP HEAD; a file:// URL: the file). On Linux x86-64 that is PyPI's CUDA build of
torch and its nvidia-*, cuda-* and triton wheels; the rest is what the CPU install adds to the CPU torch wheel,
whose size comes from a second dry run against `--cpu-source` (PyTorch's CPU index by default). A Python version
for which some requirement has no wheel is reported with pip's error line.

    python benchmarks/install_sizes.py                                  # prints the table
    python benchmarks/install_sizes.py --out runs_benchmark/install_sizes.md
    # where download.pytorch.org cannot be reached but its CPU wheel lies in a folder:
    python benchmarks/install_sizes.py --cpu-source="--no-index --find-links /opt/wheels"
"""

import concurrent.futures
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, fail, git_commit, machine  # noqa: E402

TORCH_PIN = "torch==2.13.0"
CUDA_PREFIXES = ("torch", "nvidia-", "cuda-", "triton")  # the wheels the CUDA build adds (torch included)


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
    """(wheels [(name, url)], None) of a dry run for `python`, or (None, pip's last error line)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--quiet",
               "--only-binary=:all:", "--python-version", python, "--target", str(Path(tmp) / "target"),
               "--report", str(report), *pip_args]
        p = subprocess.run(cmd, env=pip_env(), capture_output=True, text=True, timeout=1800)
        if p.returncode != 0:
            lines = [line for line in p.stderr.splitlines() if line.startswith("ERROR")] or p.stderr.splitlines()
            return None, (lines[0] if lines else f"pip exited with {p.returncode}")
        items = json.loads(report.read_text())["install"]
    return [(i["metadata"]["name"].lower(), i["download_info"]["url"]) for i in items], None


def size(url):
    """Bytes of the file at url (HTTP HEAD's Content-Length; a file:// URL: the file's size)."""
    parsed = urllib.parse.urlparse(url)
    if parsed.scheme == "file":
        return os.path.getsize(urllib.parse.unquote(parsed.path))
    for attempt in range(3):
        try:
            with urllib.request.urlopen(urllib.request.Request(url, method="HEAD"), timeout=60) as r:
                return int(r.headers["Content-Length"])
        except OSError:
            if attempt == 2:
                raise
            time.sleep(2.0)


def sizes(wheels):
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        return dict(zip([name for name, _ in wheels], pool.map(size, [url for _, url in wheels])))


def mb(n):
    return f"{n / 1e6:,.0f} MB"


def main():
    args = tyro.cli(Args)
    req = ROOT / "requirements.txt"
    if args.out and Path(args.out).exists() and not args.overwrite:
        fail(f"{args.out} exists; pass --overwrite to replace it")
    if args.out and not os.access(Path(args.out).resolve().parent, os.W_OK):
        fail(f"cannot write {args.out}")
    for v in args.python:
        if not all(part.isdigit() for part in v.split(".")) or len(v.split(".")) != 2:
            fail(f"--python {v!r}: expected MAJOR.MINOR, e.g. 3.12")
    rows, notes = [], []
    for v in args.python:
        wheels, error = resolve(v, "-r", str(req))
        if wheels is None:
            rows.append(f"| {v} | no: {error} | | | | |")
            print(f"Python {v}: {error}", flush=True)
            continue
        s = sizes(wheels)
        cuda = {n: b for n, b in s.items() if n.startswith(CUDA_PREFIXES)}
        extra = sorted(n for n in cuda if n != "torch")
        rest = sum(b for n, b in s.items() if n not in cuda)
        rows.append(f"| {v} | yes | {len(s)} | {mb(sum(s.values()))} | {mb(sum(cuda.values()))} (torch + {len(extra)} "
                    f"nvidia-*, cuda-*, triton wheels) | {mb(rest)} |")
        print(f"Python {v}: {len(s)} wheels, {mb(sum(s.values()))}; torch and {len(extra)} CUDA wheels "
              f"{mb(sum(cuda.values()))}; the rest {mb(rest)}", flush=True)
        if v == args.python[0]:
            notes.append(f"The {len(extra)} CUDA wheels with Python {v}: {', '.join(extra)}.")
    cpu, error = resolve(args.python[0], "--no-deps", *shlex.split(args.cpu_source), TORCH_PIN)
    if cpu is None:
        cpu_line = f"CPU torch (Python {args.python[0]}, `{args.cpu_source}`): not resolved: {error}"
    else:
        (name, url), = cpu
        cpu_line = (f"CPU torch (Python {args.python[0]}, `pip ... {args.cpu_source} {TORCH_PIN}`): "
                    f"`{urllib.parse.unquote(url.rsplit('/', 1)[-1])}`, {mb(size(url))}")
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
        "size is its download's Content-Length. Linux x86-64, so PyPI's torch is its CUDA build. "
        "\"The rest\" is what `pip install -r requirements.txt` adds once the CPU torch is installed.", "",
        "| Python | resolves | wheels | download, all | torch and its CUDA wheels | the rest |",
        "|---|---|---|---|---|---|", *rows, "", cpu_line + ".", "", *notes, ""])
    print(text)
    if args.out:
        Path(args.out).write_text(text)
        print(f"written: {args.out}")


def pip_version():
    p = subprocess.run([sys.executable, "-m", "pip", "--version"], env=pip_env(), capture_output=True, text=True)
    return p.stdout.split()[1] if p.returncode == 0 else "?"


if __name__ == "__main__":
    main()
