"""Screenshots of the operator page as a desktop, a 10-inch tablet and a phone show it (Chromium, headless).

`make demo` takes them after its mission, so they show a real run: the ground the controller saw,
the trail coloured by the estimated mu, the route and the goal. Of any running gateway (a `wayfast up
--profile sim` driven somewhere with `wayfast goal X Y`, say), once it holds ground and a trail:

    python -m deploy.ui_shots "http://127.0.0.1:8080/?token=TOKEN" --out docs/ui

Each PNG is kept small: its colours reduced to a palette of 256 (the page is mostly flat colour).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
# name: (CSS width, height, device pixels per CSS pixel, a touch screen)
SIZES = {"desktop": (1400, 900, 1, False), "tablet": (1280, 800, 1.5, True), "phone": (390, 844, 2, True)}
PALETTE_COLOURS = 256


def shrink_png(path: Path) -> None:
    """Rewrite the PNG at `path` with a palette of PALETTE_COLOURS colours (a third to a quarter of the bytes)."""
    from PIL import Image

    with Image.open(path) as image:
        small = image.convert("RGB").quantize(colors=PALETTE_COLOURS, method=Image.Quantize.FASTOCTREE,
                                              dither=Image.Dither.NONE)
    small.save(path, optimize=True)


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
                shrink_png(path)
                paths.append(path)
                context.close()
        finally:
            browser.close()
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.ui_shots", description=__doc__.split("\n\n")[0])
    parser.add_argument("url", help="the operator page with its token: http://HOST:8080/?token=TOKEN")
    parser.add_argument("--out", type=Path, default=Path("docs/ui"), help="folder for operator-<size>.png")
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for ground, trail and camera")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    paths = operator_screenshots(args.url, args.out, args.timeout)
    for path in paths:
        print(path)
    return 0 if paths else 1


if __name__ == "__main__":
    sys.exit(main())
