"""The browser UI end to end in a real browser: Debian's chromium driven by Playwright for Python.

Loads the page, paints a stroke on an uploaded support, saves it to the library, runs a
transfer on a target and checks that the result image shown equals what the API returns.
Screenshots go to the test's folder (and to ``$AFFCORRS_UI_SCREENSHOTS`` when set).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from helpers.library import write_pngs
from helpers.server import running, unpng

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

pytestmark = [
    pytest.mark.slow,
    pytest.mark.needs(
        CHROMIUM.exists(),
        "needs Debian's chromium at /usr/bin/chromium (apt-get install chromium; .ci/run installs it)",
    ),
]


def test_paint_save_transfer_in_browser(service, tmp_path):
    import base64

    import httpx
    from playwright.sync_api import sync_playwright

    app, lib = service
    files = write_pngs(tmp_path / "in")
    shots = tmp_path / "screens"
    shots.mkdir()
    with running(app) as url, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=ARGS, headless=True)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        requests: list[str] = []
        page.on("request", lambda r: requests.append(r.url))
        page.goto(url + "/")
        page.wait_for_selector("body[data-ready='1']")
        page.wait_for_function("document.getElementById('library-select').options.length > 1")  # the mug
        page.set_input_files("#support-file", str(files["support"]))
        page.wait_for_selector("#part-list li")
        # paint the handle (support pixels rows 40-60, columns 80-110 of 96 x 128) with a 10 px brush
        page.fill("#brush-size", "10")
        page.dispatch_event("#brush-size", "input")
        box = page.locator("#support-canvas").bounding_box()
        sx, sy = box["width"] / 128, box["height"] / 96
        page.mouse.move(box["x"] + 84 * sx, box["y"] + 50 * sy)
        page.mouse.down()
        for col in range(86, 108, 2):
            page.mouse.move(box["x"] + col * sx, box["y"] + 50 * sy)
        page.mouse.up()
        page.fill("#support-name", "cup")
        page.fill("#support-class", "mug")
        page.screenshot(path=str(shots / "1_painted.png"))
        page.click("#save-support")
        page.wait_for_selector("#save-status.ok")
        assert "saved cup" in page.text_content("#save-status")
        saved = lib.get("cup")
        m = saved.load_mask("grasp")
        assert saved.skills == {"grasp": "grasp"} and saved.cls == "mug"
        rows, cols = np.nonzero(m)
        assert 40 <= rows.min() and rows.max() <= 60 and 78 <= cols.min() and cols.max() <= 112 and m.sum() > 150
        # transfer to the target
        assert page.input_value("#target-support") == "cup"
        page.set_input_files("#target-files", str(files["target"]))
        page.click("#run-transfer")
        page.wait_for_selector("#progress:not([hidden])")
        page.wait_for_selector(".result-overlay", timeout=60_000)
        page.wait_for_function("document.getElementById('progress-text').textContent.startsWith('done')")
        page.screenshot(path=str(shots / "2_result.png"), full_page=True)
        shown = page.get_attribute(".result-overlay", "src")
        # the target part of the overlay is shown at the heatmaps' scale, its legend panel beside it
        page.wait_for_function("document.querySelector('.result-overlay').style.width !== ''")
        shown_w = page.evaluate("document.querySelector('.result-overlay').getBoundingClientRect().width")
        heat_w = page.evaluate("document.querySelector('.result-heatmap').getBoundingClientRect().width")
        heat = page.get_attribute(".result-heatmap", "src")
        mask_link = page.get_attribute(".download-mask", "href")
        browser.close()
        api = httpx.post(
            url + "/v1/transfer",
            timeout=60,
            json={"support": "cup", "target": base64.b64encode(files["target"].read_bytes()).decode(), "scores": True},
        ).json()
    assert errors == []
    assert all(r.startswith(url) or r.startswith("data:") or r.startswith("blob:") for r in requests), requests
    assert np.array_equal(unpng(shown), unpng(api["overlay_png"]))
    assert np.array_equal(unpng(heat), unpng(api["parts"]["grasp"]["heatmap_png"]))
    assert np.array_equal(unpng(mask_link), unpng(api["parts"]["grasp"]["mask_png"]))
    ov = unpng(shown)
    assert ov.shape[0] == 96 and ov.shape[1] > 128  # the target and its legend panel
    assert shown_w == pytest.approx(heat_w * ov.shape[1] / 128, abs=1.5)
    out = os.environ.get("AFFCORRS_UI_SCREENSHOTS")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        for p in shots.iterdir():
            shutil.copy(p, Path(out) / p.name)
    assert (shots / "2_result.png").stat().st_size > 10_000
