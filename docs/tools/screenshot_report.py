"""Screenshot a run's ``report.html`` in headless Chromium, to see that it renders (and for docs/img/).

    python3 docs/tools/screenshot_report.py runs/slc_cdob_pid_0p1/report.html --out docs/img/report.png
    python3 docs/tools/screenshot_report.py runs/x/report.html --out /tmp/r.png --width 1100 --max-height 9000

Chromium (Debian ``chromium``; ``rig/setup`` installs it where it can) loads the
page from disk with no network (the report embeds its plots as ``data:`` URIs),
with a window as tall as ``--max-height``; the white band below the page's end
is cut off (Pillow). Exit 2 with one line when Chromium is missing or fails.
``tests/test_report_screenshot.py`` runs it on a report of the rig's objects.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = ["find_chromium", "screenshot"]

CANDIDATES = ("chromium", "chromium-browser", "chromium-headless-shell", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    """The Chromium executable on ``PATH`` (``$CHROMIUM`` first), or None."""
    env = os.environ.get("CHROMIUM")
    if env and shutil.which(env):
        return shutil.which(env)
    return next((shutil.which(c) for c in CANDIDATES if shutil.which(c)), None)


def _trim(png: Path, background=(255, 255, 255), margin: int = 16) -> tuple[int, int]:
    """Cut the uniform band below the content; returns the new size."""
    from PIL import Image

    with Image.open(png) as im:
        rgb = im.convert("RGB")
        bg = Image.new("RGB", rgb.size, background)
        from PIL import ImageChops

        box = ImageChops.difference(rgb, bg).getbbox()
        if box is None:
            return rgb.size
        bottom = min(rgb.size[1], box[3] + margin)
        rgb.crop((0, 0, rgb.size[0], bottom)).save(png)
        return rgb.size[0], bottom


def screenshot(page: Path, out: Path, *, width: int = 1100, max_height: int = 9000, timeout_s: float = 120.0,
               chromium: str | None = None) -> tuple[int, int]:
    """Render ``page`` to ``out`` (PNG); returns its ``(width, height)`` after trimming.

    Raises
    ------
    RuntimeError
        No Chromium, or it failed or wrote nothing.
    """
    exe = chromium or find_chromium()
    if exe is None:
        raise RuntimeError("no Chromium on PATH (Debian: apt-get install chromium; or set CHROMIUM)")
    page, out = Path(page).resolve(), Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hil-chromium-") as profile:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--mute-audio",
               "--no-first-run", "--disable-extensions", "--disable-background-networking",
               f"--user-data-dir={profile}", f"--window-size={width},{max_height}", f"--screenshot={out}",
               "--default-background-color=ffffffff", "--virtual-time-budget=5000", page.as_uri()]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    if r.returncode != 0 or not out.exists() or out.stat().st_size == 0:
        tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"chromium exited {r.returncode}: {tail[0][:200]}")
    return _trim(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("page", type=Path, help="report.html")
    ap.add_argument("--out", type=Path, required=True, help="PNG to write")
    ap.add_argument("--width", type=int, default=1100, help="window width [px] (default 1100)")
    ap.add_argument("--max-height", type=int, default=9000, help="window height [px] before trimming (default 9000)")
    args = ap.parse_args(argv)
    if not args.page.is_file():
        print(f"screenshot_report: error: no such file {args.page}", file=sys.stderr)
        return 2
    try:
        w, h = screenshot(args.page, args.out, width=args.width, max_height=args.max_height)
    except (RuntimeError, subprocess.TimeoutExpired) as exc:
        print(f"screenshot_report: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({w} x {h} px)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
