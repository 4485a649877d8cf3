"""A short GIF of a saved policy, for a results page: `enjoy.py --capture-video` records one deterministic episode
as an MP4, and the first seconds of it become a small GIF (moviepy, as the MP4 itself).

    python benchmarks/policy_gif.py benchmarks/results/sweep_raw/<grid>/<variant>/<env>/seed1/runs/<run>/model.pt \
        --out runs_benchmark/policy.gif

It prints enjoy.py's line (the episode's return and length) and the GIF's size; the MP4 is written to a temporary
folder and removed. The same model, seed and flags give the same frames on the same machine.
"""

import os
import shlex
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, fail, parse_flags, run_checked  # noqa: E402


@dataclass
class Args:
    model: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="MODEL")] = ""
    """a model.pt or checkpoint.pt of one of the training scripts"""
    out: str = "runs_benchmark/policy.gif"
    """GIF to write; it must not exist unless --overwrite"""
    overwrite: bool = False
    """allow --out to replace an existing file"""
    seed: int = 1
    """enjoy.py's --seed: the episode's reset seed"""
    seconds: float = 4.0
    """length of the clip, from the episode's start (the whole episode if it is shorter)"""
    fps: int = 10
    """frames per second of the GIF (the MP4 has the environment's render fps; frames are dropped to match)"""
    width: int = 200
    """width of the GIF in pixels (height follows)"""


def main():
    args = parse_flags(Args)
    if not args.model:
        fail("give the model file: python benchmarks/policy_gif.py <run>/model.pt")
    if not os.path.isfile(args.model):
        fail(f"no such model file: {args.model}")
    if not (0 < args.seconds <= 60 and 1 <= args.fps <= 60 and 16 <= args.width <= 2000):
        fail(f"--seconds in (0, 60], --fps in [1, 60], --width in [16, 2000]; got {args.seconds}, {args.fps}, "
             f"{args.width}")
    out = Path(args.out)
    if out.suffix.lower() != ".gif":
        fail(f"--out must end in .gif, got {args.out}")
    if out.exists() and not args.overwrite:
        fail(f"{args.out} exists; pass --overwrite to replace it")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        fail(f"cannot create {out.parent}: {error}")
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, str(ROOT / "enjoy.py"), args.model, "--capture-video", "--episodes", "1",
               "--seed", str(args.seed), "--video-dir", tmp]
        print("$", shlex.join(["python", "enjoy.py", *cmd[2:-2]]), flush=True)
        proc = run_checked(cmd, ROOT, threads=1, label="enjoy.py")
        print(proc.stdout.strip(), flush=True)
        mp4s = sorted(Path(tmp).glob("*.mp4"))
        if not mp4s:
            fail("enjoy.py wrote no MP4", code=1)
        from moviepy import VideoFileClip

        with VideoFileClip(str(mp4s[0])) as clip:
            short = clip.subclipped(0, min(args.seconds, clip.duration)).resized(width=args.width)
            part = out.with_name("." + out.name + ".part.gif")
            if os.path.lexists(part):  # a leftover, or a link someone planted: never written through
                os.unlink(part)
            short.write_gif(str(part), fps=args.fps, logger=None)
            os.replace(part, out)
            print(f"{out}: {out.stat().st_size / 1024:.0f} KiB, {short.duration:.1f} s at {args.fps} fps, "
                  f"{short.w}x{short.h} (of the MP4's {clip.duration:.1f} s at {clip.fps:g} fps)")


if __name__ == "__main__":
    main()
