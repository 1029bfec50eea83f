"""The live view in a real browser: `swarm up deploy/small.toml --view` on free ports, and
Debian's chromium (headless, driven by playwright) loading the page with every request off
this machine refused (the view must work with no internet), and a malformed message on
the sets' key that the view counts and skips.

The page is a wasm app drawn into one canvas, so the test reads pixels: the screenshot must
show the fused particles in the set palette's colours (a blank page or rerun's loading
splash has none of them) and enough distinct colours to be more than a splash. The wait is
on that condition, with a generous deadline (the viewer takes ~20-25 s on 2 cores).
``VIEW_SCREENSHOT=docs/view.png`` keeps the screenshot (how docs/view.png was made).
"""

import os
import shutil
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support import (
    REPO_ROOT,
    RunningProcess,
    client_config,
    pick_free_ports,
    swarm_command,
    tcp_endpoint,
)

from swarm.wire import colours, keys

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


def listening_on(port: int) -> set[str]:
    """The IPv4 addresses with a socket listening on TCP ``port`` (Linux /proc/net/tcp)."""
    found = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, hex_port = local.split(":")
        if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
            found.add(".".join(str(b) for b in reversed(bytes.fromhex(address))))
    return found


def decode_png(data: bytes) -> np.ndarray:
    import io

    import matplotlib.image

    return (matplotlib.image.imread(io.BytesIO(data), format="png")[..., :3] * 255).round()


def test_the_pixel_checks_fail_on_a_blank_or_single_colour_page():
    blank = np.zeros((800, 1280, 3))
    assert max(set_colour_pixels(blank)) == 0 and distinct_colours(blank) == 1
    one_set = np.zeros((10, 10, 3)) + colours._rgb(colours.SET_COLOURS[0])
    assert set_colour_pixels(one_set) == [100, 0, 0]


@dataclass
class PageLook:
    """What the browser saw: the last screenshot, its set-colour pixel counts and distinct
    colours, (s, fewest set pixels, colours) over time, refused requests, console lines."""

    png: bytes = b""
    counts: list[int] = field(default_factory=lambda: [0, 0, 0])
    variety: int = 0
    seen: list[tuple[int, int, int]] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)
    console: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def drawn(self) -> bool:
        return min(self.counts) >= SET_PIXELS and self.variety >= MIN_COLOURS


def look_at(url: str, deadline: float = PAGE_DEADLINE, settle: float = 0.0) -> PageLook:
    """Open ``url`` in headless chromium, refusing every request that leaves this machine,
    and screenshot it every 2 s until the sets are drawn (then ``settle`` s more) or
    ``deadline`` s have passed."""
    from playwright.sync_api import sync_playwright

    look, started = PageLook(), time.monotonic()

    def loopback_only(route):
        if route.request.url.startswith(("http://127.0.0.1", "ws://127.0.0.1")):
            route.continue_()
        else:
            look.refused.append(route.request.url)
            route.abort()

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport=VIEWPORT)
            # Loading the wasm viewer and each screenshot wait on a busy software renderer.
            page.set_default_timeout(deadline * 1000)
            page.on("console", lambda m: look.console.append(m.text))
            page.route("**/*", loopback_only)
            page.goto(url)
            while time.monotonic() - started < deadline:
                page.wait_for_timeout(2000)  # the wasm app draws in its own time
                look.png = page.screenshot()
                image = decode_png(look.png)
                look.counts, look.variety = set_colour_pixels(image), distinct_colours(image)
                look.seen.append(
                    (round(time.monotonic() - started), min(look.counts), look.variety)
                )
                if look.drawn:
                    if settle:
                        page.wait_for_timeout(settle * 1000)
                        look.png = page.screenshot()
                    break
        finally:
            browser.close()
    look.seconds = time.monotonic() - started
    return look


@pytest.mark.skipif(
    CHROMIUM is None, reason="no chromium on this machine (apt-get install chromium)"
)
def test_a_browser_shows_the_live_view_of_small_toml(tmp_path):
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
        # Loopback only unless asked: both servers listen on 127.0.0.1 and nowhere else.
        assert listening_on(web) == {"127.0.0.1"} and listening_on(grpc) == {"127.0.0.1"}
        up.wait_for_line(r"view .*status: drawn .*sets=[1-9]", timeout=120)
        # A malformed message on a key the view draws is counted and skipped, not fatal.
        with zenoh.open(client_config(tcp_endpoint(router))) as session:
            session.put(keys.FUSION_SETS_KEY, b"\xc1 not a CoherentSets")
        up.wait_for_line(r"view .*skipped a message \(sets: payload, 1 so far\)", timeout=30)
        look = look_at(url)
        (tmp_path / "view.png").write_bytes(look.png)
        if os.environ.get("VIEW_SCREENSHOT"):
            Path(REPO_ROOT, os.environ["VIEW_SCREENSHOT"]).write_bytes(look.png)
        assert look.drawn, (
            f"after {look.seconds:.0f} s the page shows set colours {look.counts} (need "
            f"{SET_PIXELS} each) and {look.variety} colours (need {MIN_COLOURS}); screenshot "
            f"{tmp_path / 'view.png'}; over time {look.seen}; refused {look.refused[:5]}; "
            "console tail:\n" + "\n".join(look.console[-20:])
        )
        print(f"page showed the sets after {look.seconds:.1f} s ({look.seen})")
    finally:
        code = up.stop(signal.SIGINT, timeout=60)
    assert code == 0, up.output[-3000:]


if __name__ == "__main__":
    # A screenshot of a running view (docs/view_tank.png): URL OUT.png [SECONDS to settle].
    look = look_at(sys.argv[1], settle=float(sys.argv[3]) if len(sys.argv) > 3 else 0.0)
    Path(sys.argv[2]).write_bytes(look.png)
    print(f"drawn={look.drawn} after {look.seconds:.1f} s: {look.seen}")
