"""Screenshots of the operator page as a desktop, a 10-inch tablet and a phone show it (Chromium, headless).

`make demo` takes them after its mission, so they show a real run: the ground the controller saw,
the trail coloured by the estimated mu, the route and the goal.
"""
from __future__ import annotations

import os
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
# name: (CSS width, height, device pixels per CSS pixel, a touch screen)
SIZES = {"desktop": (1400, 900, 1, False), "tablet": (1280, 800, 1.5, True), "phone": (390, 844, 2, True)}


def operator_screenshots(url: str, out: Path, timeout_s: float = 30.0) -> list[Path]:
    """One PNG per SIZES entry in `out`, each once the page shows the ground map and a trail, fitted
    to the whole mission; [] (and why, on the console) without Chromium."""
    if not os.path.exists(CHROMIUM):
        print(f"no screenshots of the operator page: {CHROMIUM} missing (apt-get install -y chromium)")
        return []
    from playwright.sync_api import sync_playwright

    paths = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            for name, (width, height, scale, touch) in SIZES.items():
                context = browser.new_context(viewport={"width": width, "height": height}, device_scale_factor=scale,
                                              has_touch=touch, is_mobile=touch and width < 600)
                page = context.new_page()
                page.goto(url)
                page.wait_for_function("window.wayfast.tiles.size > 0 && window.wayfast.trailPoints().length > 1"
                                       " && window.wayfast.cameraBitmap !== null", timeout=1000 * timeout_s)
                page.evaluate("window.wayfast.fitAll()")
                page.wait_for_timeout(300)  # a few frames drawn
                path = out / f"operator-{name}.png"
                page.screenshot(path=str(path))
                paths.append(path)
                context.close()
        finally:
            browser.close()
    return paths
