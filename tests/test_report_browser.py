"""The run report as a user opens it: ``report.html`` in headless Chromium (Debian's
``chromium`` package, driven by playwright without its own browsers). The 3D view must
draw (its container reports ``data-state="ready"``), its canvas must show the scene (not
a blank background) and turn when dragged, and the page must raise no console error.

Skips, with the reason, where Chromium or playwright is absent (``.ci/run`` installs
Chromium; a user's setup does not need it)."""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from ecsv_recon.config import load_config
from ecsv_recon.pipeline import run_pipeline

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
FLAGS = ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync"]
BACKGROUND = (0x1D, 0x20, 0x24)  # the viewer's clear colour (viewer.js, VIEWER_CSS)


@pytest.fixture(scope="module")
def report(tiny_seq, tmp_path_factory) -> Path:
    """A small run with its report (GT poses, SGBM depth, no TTT: a few seconds)."""
    out = tmp_path_factory.mktemp("report") / "run"
    cfg = load_config(None, ["poses.backend=gt", "ttt.enabled=false", "depth.backend=sgbm",
                             "export.depth_previews=2", "export.colmap=false", "export.nerfstudio=false",
                             "export.depth=false",
                             "fusion.scene_share=0"])  # the 160x120 clip's far depth is scattered fragments
    run_pipeline(tiny_seq, out, cfg)
    return out / "report.html"


def _png_array(png: bytes) -> np.ndarray:
    import cv2

    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def test_report_html_is_one_offline_file(report):
    """Nothing is fetched: no src/href to anything but inline data, three.js inlined once."""
    text = report.read_text()
    refs = re.findall(r"""(?:src|href)\s*=\s*['"]([^'"]*)['"]""", text)
    assert refs and all(r.startswith("data:") for r in refs)
    assert text.count("var ECSV_THREE=") == 1 and "id='ecsv-viewer-data'" in text
    payload = json.loads(re.search(r"<script type='application/json' id='ecsv-viewer-data'>(.*?)</script>",
                                   text, re.S).group(1))
    assert payload["mesh"]["triangles"] > 100 and payload["cloud"]["points"] > 100 and len(payload["cameras"]) == 4
    idx = np.frombuffer(base64.b64decode(payload["mesh"]["indices"]), "<u4")
    assert idx.size == 3 * payload["mesh"]["triangles"] and idx.max() < payload["mesh"]["vertices"]


def _need(what: str) -> None:
    """Skip with the reason, or fail where CI asks for the browser (.ci/run sets ECSV_REQUIRE_BROWSER)."""
    if os.environ.get("ECSV_REQUIRE_BROWSER"):
        pytest.fail(f"{what}, and ECSV_REQUIRE_BROWSER is set")
    pytest.skip(what)


def test_report_opens_in_chromium_and_the_3d_view_draws(report, tmp_path):
    if CHROMIUM is None:
        _need("chromium is not installed (Debian: apt-get install chromium)")
    try:
        import playwright.sync_api as playwright
    except ImportError:
        _need("playwright (the test extra) is not installed")
    errors: list[str] = []
    with playwright.sync_playwright() as p:
        # playwright's launch() gives the browser a new empty profile (its own --user-data-dir)
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 900})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            requests: list[str] = []
            page.on("request", lambda r: requests.append(r.url))
            page.goto(report.as_uri())
            page.wait_for_selector("#ecsv-viewer:not([data-state=loading])", timeout=30_000)
            state = page.get_attribute("#ecsv-viewer", "data-state")
            assert state == "ready", f"viewer state {state!r}: {page.inner_text('.ecsv-viewer-msg')}; {errors}"
            viewer = page.locator("#ecsv-viewer canvas")
            viewer.scroll_into_view_if_needed()
            page.wait_for_timeout(200)
            before = _png_array(viewer.screenshot())
            box = viewer.bounding_box()
            x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
            page.mouse.move(x, y)
            page.mouse.down()
            page.mouse.move(x + 250, y + 40, steps=8)
            page.mouse.up()
            page.wait_for_timeout(200)
            after = _png_array(viewer.screenshot())
            shots = tmp_path / "screens"
            shots.mkdir()
            (shots / "page.png").write_bytes(page.screenshot(full_page=True))
            (shots / "viewer.png").write_bytes(viewer.screenshot())
        finally:
            browser.close()
    assert errors == []
    assert all(u.startswith(("file:", "data:")) for u in requests), requests  # offline
    h, w = before.shape[:2]
    assert w >= 600 and h >= 300
    # not blank: a good part of the canvas is scene, not the clear colour, and it varies
    scene = np.abs(before.astype(int) - BACKGROUND).sum(axis=2) > 30
    assert scene.mean() > 0.15, f"only {scene.mean():.1%} of the canvas differs from the background"
    assert before[scene].std() > 10
    # the camera path (orange/yellow lines) is drawn
    r, g, b = (before[..., k].astype(int) for k in range(3))
    assert ((r > 200) & (g > 90) & (b < 80)).sum() > 50, "no camera path (orange) in the view"
    # dragging orbits the view
    moved = np.abs(after.astype(int) - before.astype(int)).sum(axis=2) > 30
    assert moved.mean() > 0.05
