"""Drive the rerun web viewer in headless Chromium (Debian's, through Playwright) and tell a
rendered view from the loading screen by the robots' colours in the screenshot.

Used by tests/test_viz_browser.py and docs/screenshot.py. Never `playwright install`: the
browser is /usr/bin/chromium (apt-get install chromium).
"""

from __future__ import annotations

import importlib.util
import io
import time
from pathlib import Path

import numpy as np

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
"""Software rendering (no GPU here) and no calls home."""
TOLERANCE = 10
"""Per-channel distance within which a pixel counts as a robot's colour."""


def missing() -> str | None:
    """Why the browser cannot run here, or None."""
    if not CHROMIUM.exists():
        return f"{CHROMIUM} is absent (apt-get install chromium)"
    if importlib.util.find_spec("playwright") is None:
        return "the playwright package is absent (pip install -e '.[test]')"
    return None


def colour_pixels(png: bytes, colours: np.ndarray) -> list[int]:
    """How many pixels of the image are within TOLERANCE of each RGB colour."""
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    return [
        int(np.all(np.abs(rgb - c[:3].astype(np.int16)) <= TOLERANCE, axis=-1).sum())
        for c in colours
    ]


def capture_rendered(
    url: str,
    path: Path,
    colours: np.ndarray,
    timeout_s: float,
    min_pixels: int = 30,
    size: tuple[int, int] = (1600, 1000),
    hold_s: float = 0.0,
) -> list[int]:
    """Load `url`, screenshot it until every colour covers `min_pixels` pixels (then `hold_s`
    seconds more of live view), save the last screenshot to `path` and return its pixel
    counts (the last ones on a timeout)."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import sync_playwright

    deadline = time.monotonic() + timeout_s
    counts = [0] * len(colours)
    png = b""
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": size[0], "height": size[1]})
            page.goto(url, wait_until="load", timeout=timeout_s * 1000)
            page.wait_for_selector("canvas", timeout=timeout_s * 1000)
            while True:
                left_ms = max(1000.0, (deadline - time.monotonic()) * 1000)
                try:  # a busy machine renders a frame slowly: that is not a failure yet
                    png = page.screenshot(timeout=left_ms)
                except PlaywrightTimeout:
                    break
                counts = colour_pixels(png, colours)
                if min(counts) >= min_pixels or time.monotonic() > deadline:
                    break
                page.wait_for_timeout(1000)  # the wasm viewer renders in its own time
            if hold_s and min(counts) >= min_pixels:
                page.wait_for_timeout(hold_s * 1000)
                png = page.screenshot(timeout=timeout_s * 1000)
                counts = colour_pixels(png, colours)
        finally:
            browser.close()
    if png:
        path.write_bytes(png)
    return counts
