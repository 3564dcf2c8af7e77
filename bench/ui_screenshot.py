"""The README's UI screenshot: the demo mugs annotated and transferred in the browser UI.

Serves ``vgg16_hed`` (offline weights) on a temporary library, paints the support's
``grasp`` and ``contain`` parts with the brush in Debian's chromium (Playwright), saves the
support, transfers to the demo target and writes ``docs/ui.png``.

    python bench/ui_screenshot.py --out docs/ui.png
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from affcorrs.demo import make_example  # noqa: E402
from affcorrs.serve.app import ServiceSettings, create_app  # noqa: E402
from helpers.server import running  # noqa: E402

ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def paint(page, mask: np.ndarray, step: int = 8) -> None:
    """Brush strokes along every ``step``-th row of ``mask`` (canvas coordinates from its box)."""
    box = page.locator("#support-canvas").bounding_box()
    h, w = mask.shape
    sx, sy = box["width"] / w, box["height"] / h
    for r in range(0, h, step):
        cols = np.flatnonzero(mask[r])
        if cols.size < 3:
            continue
        page.mouse.move(box["x"] + (cols[0] + 3) * sx, box["y"] + r * sy)
        page.mouse.down()
        page.mouse.move(box["x"] + (cols[-1] - 3) * sx, box["y"] + r * sy, steps=6)
        page.mouse.up()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/ui.png")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    ex = make_example()
    s_img, s_parts, _ = ex["support"]
    t_img, _, _ = ex["target"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        Image.fromarray(s_img).save(tmp / "mug_red.png")
        Image.fromarray(t_img).save(tmp / "mug_blue.png")
        app = create_app(ServiceSettings(library=tmp / "lib", backbone="vgg16_hed"))
        with running(app) as url, sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS, headless=True)
            page = browser.new_page(viewport={"width": 1180, "height": 900})
            page.goto(url + "/")
            page.wait_for_selector("body[data-ready='1']")
            page.set_input_files("#support-file", str(tmp / "mug_red.png"))
            page.wait_for_selector("#part-list li")
            page.fill("#brush-size", "18")
            page.dispatch_event("#brush-size", "input")
            paint(page, s_parts["grasp"])
            page.fill("#new-part-name", "contain")
            page.click("#add-part")
            page.select_option("#part-list li:nth-child(2) .part-skill", "contain")
            paint(page, s_parts["contain"])
            page.fill("#support-class", "mug")
            page.click("#save-support")
            page.wait_for_selector("#save-status.ok")
            page.set_input_files("#target-files", str(tmp / "mug_blue.png"))
            page.click("#run-transfer")
            page.wait_for_function(
                "document.getElementById('progress-text').textContent.startsWith('done')", timeout=120_000
            )
            page.screenshot(path=str(tmp / "full.png"), full_page=True)
            browser.close()
        img = Image.open(tmp / "full.png").convert("RGB")
        img = img.resize((img.width * 3 // 4, img.height * 3 // 4), Image.LANCZOS)
        img.quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(args.out, optimize=True)
    print(f"wrote {args.out} ({Path(args.out).stat().st_size // 1024} KB)")


if __name__ == "__main__":
    main()
