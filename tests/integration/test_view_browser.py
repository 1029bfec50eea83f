"""The live view in a real browser: `swarm up deploy/small.toml --view` on free ports, and
Debian's chromium (headless, driven by playwright) loading the page with every request off
this machine refused (the view must work with no internet).

The page is a wasm app drawn into one canvas, so the test reads pixels: the screenshot must
show the fused particles in the set palette's colours (a blank page or rerun's loading
splash has none of them) and enough distinct colours to be more than a splash. The wait is
on that condition, with a generous deadline (the viewer takes ~20-25 s on 2 cores).
``VIEW_SCREENSHOT=docs/view.png`` keeps the screenshot (how docs/view.png was made).
"""

import os
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from support import REPO_ROOT, RunningProcess, pick_free_ports, swarm_command, tcp_endpoint

from swarm.wire import colours

pytestmark = [pytest.mark.integration, pytest.mark.slow]

CHROMIUM = next(
    (p for p in (shutil.which("chromium"), "/usr/bin/chromium") if p and Path(p).exists()), None
)
# No GPU here: the software rasterizer, which the viewer accepts with these flags.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
]
VIEWPORT = {"width": 1280, "height": 800}
PAGE_DEADLINE = 150.0  # s: the wasm viewer alone needs 20-25 s on a loaded 2-core machine
SET_PIXELS = 20  # pixels of each of the first three set colours that must be drawn
TOLERANCE = 12  # per channel: anti-aliasing at a point's edge
MIN_COLOURS = 200  # distinct colours: the loading splash has a handful


def set_colour_pixels(image: np.ndarray, n_sets: int = 3) -> list[int]:
    """How many pixels of ``image`` (h, w, 3) are each of the first sets' colours."""
    counts = []
    for hex_colour in colours.SET_COLOURS[:n_sets]:
        rgb = np.array(colours._rgb(hex_colour))
        counts.append(int((np.abs(image.astype(int) - rgb).max(axis=-1) <= TOLERANCE).sum()))
    return counts


def distinct_colours(image: np.ndarray) -> int:
    flat = image.reshape(-1, 3).astype(np.int64)
    return int(np.unique(flat[:, 0] << 16 | flat[:, 1] << 8 | flat[:, 2]).size)


def decode_png(data: bytes) -> np.ndarray:
    import io

    import matplotlib.image

    return (matplotlib.image.imread(io.BytesIO(data), format="png")[..., :3] * 255).round()


def test_the_pixel_checks_fail_on_a_blank_or_single_colour_page():
    blank = np.zeros((800, 1280, 3))
    assert max(set_colour_pixels(blank)) == 0 and distinct_colours(blank) == 1
    one_set = np.zeros((10, 10, 3)) + colours._rgb(colours.SET_COLOURS[0])
    assert set_colour_pixels(one_set) == [100, 0, 0]


@pytest.mark.skipif(
    CHROMIUM is None, reason="no chromium on this machine (apt-get install chromium)"
)
def test_a_browser_shows_the_live_view_of_small_toml(tmp_path):
    from playwright.sync_api import sync_playwright

    router, web, grpc = pick_free_ports(3)
    up = RunningProcess(
        swarm_command(
            "up", "deploy/small.toml", "--router", tcp_endpoint(router), "--duration", "600",
            f"--view=--web-port {web} --grpc-port {grpc}",
        ),
        name="swarm up --view",
    )  # fmt: skip
    try:
        url = up.wait_for_line(r"view ready: open (\S+)", timeout=120).group(1)
        assert url.startswith(f"http://127.0.0.1:{web}/?url=") and str(grpc) in url
        up.wait_for_line(r"view .*status: drawn .*sets=[1-9]", timeout=120)
        started = time.monotonic()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport=VIEWPORT)
                console: list[str] = []
                page.on("console", lambda m: console.append(m.text))
                refused: list[str] = []

                def loopback_only(route):
                    if route.request.url.startswith(("http://127.0.0.1", "ws://127.0.0.1")):
                        route.continue_()
                    else:
                        refused.append(route.request.url)
                        route.abort()

                page.route("**/*", loopback_only)
                page.goto(url)
                counts, variety, shot = [0, 0, 0], 0, b""
                seen: list[tuple[int, int, int]] = []  # (s, fewest set pixels, colours)
                while time.monotonic() - started < PAGE_DEADLINE:
                    page.wait_for_timeout(2000)  # the wasm app draws in its own time
                    shot = page.screenshot()
                    image = decode_png(shot)
                    counts, variety = set_colour_pixels(image), distinct_colours(image)
                    seen.append((round(time.monotonic() - started), min(counts), variety))
                    if min(counts) >= SET_PIXELS and variety >= MIN_COLOURS:
                        break
                seconds = time.monotonic() - started
            finally:
                browser.close()
        (tmp_path / "view.png").write_bytes(shot)
        if os.environ.get("VIEW_SCREENSHOT"):
            Path(REPO_ROOT, os.environ["VIEW_SCREENSHOT"]).write_bytes(shot)
        assert min(counts) >= SET_PIXELS and variety >= MIN_COLOURS, (
            f"after {seconds:.0f} s the page shows set colours {counts} (need {SET_PIXELS} "
            f"each) and {variety} colours (need {MIN_COLOURS}); screenshot "
            f"{tmp_path / 'view.png'}; over time {seen}; refused {refused[:5]}; console tail:\n"
            + "\n".join(console[-20:])
        )
        print(f"page showed the sets after {seconds:.1f} s ({seen}); refused: {refused[:5]}")
    finally:
        code = up.stop(signal.SIGINT, timeout=60)
    assert code == 0, up.output[-3000:]
