"""``report.html`` renders in headless Chromium: every plot it embeds is on the screenshot, pixel for pixel.

``docs/tools/screenshot_report.py`` drives Chromium (Debian ``chromium``, which
``rig/setup`` installs where it runs as root with apt: CI does). The report is
made from the rig's objects in simulated time (hil.logs.synth). The page
shows the embedded PNGs at their own size, so each one must appear in the
screenshot exactly: the page decoded its ``data:`` URIs and laid them out.
"""

from __future__ import annotations

import base64
import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("screenshot_report", ROOT / "docs" / "tools" / "screenshot_report.py")
shot_tool = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(shot_tool)

pytestmark = pytest.mark.skipif(shot_tool.find_chromium() is None,
                                reason="no Chromium here; rig/setup installs it (apt-get install chromium), so CI runs this")


def _find(shot: np.ndarray, img: np.ndarray) -> tuple[int, int] | None:
    """Top-left corner where ``img`` appears exactly in ``shot``, or None."""
    h, w, _ = img.shape
    r = h // 2
    row = img[r].tobytes()
    for y in range(r, shot.shape[0] - (h - r) + 1):
        line = shot[y].tobytes()
        i = line.find(row)
        while i >= 0:
            if i % 3 == 0:
                x = i // 3
                if np.array_equal(shot[y - r:y - r + h, x:x + w], img):
                    return y - r, x
            i = line.find(row, i + 1)
    return None


def test_the_report_renders_with_every_plot(tmp_path, scenario_toml):
    from PIL import Image

    from hil.logs.analysis import analyse_run
    from hil.logs.report import write_report
    from hil.logs.synth import simulate_realtime_run

    (tmp_path / "s.toml").write_text(scenario_toml("screenshot"))
    folder = tmp_path / "runs" / "screenshot"
    folder.mkdir(parents=True)
    simulate_realtime_run(tmp_path / "s.toml", folder / "run.mcap", n_steps=800, seed=4, plant_wake_max_s=2e-4)
    page = write_report(analyse_run(folder), folder)
    out = tmp_path / "shot.png"
    assert shot_tool.main([str(page), "--out", str(out)]) == 0
    shot = np.asarray(Image.open(out).convert("RGB"))
    embedded = re.findall(r"alt='([a-z]+\.png)' src='data:image/png;base64,([A-Za-z0-9+/=]+)'",
                          page.read_text(encoding="utf-8"))
    assert {n for n, _ in embedded} == {"tracking.png", "trajectory.png", "jitter.png", "latency.png", "delay.png"}
    seen = []
    for name, b64 in embedded:
        (tmp_path / name).write_bytes(base64.b64decode(b64))
        img = np.asarray(Image.open(tmp_path / name).convert("RGB"))
        at = _find(shot, img)
        assert at is not None, f"{name} is not on the screenshot"
        seen.append((at[0], name))
    # in the page's order, one below the other
    assert [n for _, n in sorted(seen)] == [n for n, _ in embedded]
    assert shot.shape[1] == 1100 and shot.shape[0] > sum(
        np.asarray(Image.open(tmp_path / n)).shape[0] for n, _ in embedded)


def test_the_tool_says_what_is_missing_in_one_line(tmp_path, capsys, monkeypatch):
    assert shot_tool.main([str(tmp_path / "nope.html"), "--out", str(tmp_path / "x.png")]) == 2
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("CHROMIUM", raising=False)
    (tmp_path / "r.html").write_text("<p>x</p>")
    assert shot_tool.main([str(tmp_path / "r.html"), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "no such file" in err[0] and "no Chromium" in err[1]
