"""Frame rate of the studio's playground as the browser sees it.

    python3 scripts/bench_studio.py                 # starts a studio on a free port, measures 10 s, stops it
    python3 scripts/bench_studio.py --url http://127.0.0.1:8080 --seconds 20
    python3 scripts/bench_studio.py --screenshots docs/studio   # also: screenshots of both tabs for the README

Opens the Playground tab in headless Chromium (Debian's /usr/bin/chromium through Playwright), lets it warm up,
then counts the frames the page draws (``mpmStudio.frames``, incremented once per canvas redraw) over the window,
first with the bodies falling freely, then with the pointer held down (gravity well on). Prints frames/s, the
particle count, the substeps per frame and the server's own time per frame.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import time
import urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(outputs: str):
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen([sys.executable, "-m", "mpmtorch.studio", "--port", str(port), "--outputs", outputs],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    for _ in range(200):
        try:
            urllib.request.urlopen(url + "/", timeout=2)
            return proc, url
        except OSError:
            time.sleep(0.3)
    proc.kill()
    raise SystemExit("bench_studio: the studio did not start")


def measure(page, seconds: float) -> float:
    f0, t0 = page.evaluate("mpmStudio.frames"), time.perf_counter()
    page.wait_for_timeout(int(seconds * 1000))
    return (page.evaluate("mpmStudio.frames") - f0) / (time.perf_counter() - t0)


def _pick(page, test_id: str, option: str) -> None:
    """Choose ``option`` of a select and wait for its menu to go (two open menus confuse the next pick)."""
    page.get_by_test_id(test_id).click()
    page.get_by_role("option", name=option, exact=True).click()
    page.wait_for_function("() => !document.querySelector('.q-menu')", timeout=10000)


def _draft_morph(page, name: str, target: str) -> None:
    """A draft disk -> ``target`` morph started from the page, waited for."""
    page.locator('input[data-testid="run-name"]').fill(name)
    _pick(page, "sel-target", target)
    page.get_by_test_id("preset-draft").click()
    page.wait_for_timeout(1500)
    page.get_by_test_id("start").click()
    # First this run's own status (the previous run's "finished" may still be on the page), then its end.
    page.wait_for_function("() => document.querySelector('[data-testid=status]').innerText.startsWith('running')",
                           timeout=60000)
    page.wait_for_function("() => document.querySelector('[data-testid=status]').innerText.startsWith('finished')",
                           timeout=300000)
    page.wait_for_timeout(2500)


def morph_screenshots(page, folder: str) -> None:
    """Draft disk -> ring and disk -> star morphs started from the page: the finished star run in mass and in
    F-ellipse rendering, then the two runs compared side by side halfway through."""
    os.makedirs(folder, exist_ok=True)
    page.get_by_test_id("preview").wait_for(timeout=30000)
    _draft_morph(page, "disk_to_ring", "ring")
    _draft_morph(page, "disk_to_star", "star")
    page.get_by_test_id("scrub").scroll_into_view_if_needed()
    page.screenshot(path=os.path.join(folder, "morph.png"))
    page.get_by_test_id("mode").get_by_text("ellipses").click()
    page.wait_for_timeout(1500)
    page.get_by_test_id("frame").screenshot(path=os.path.join(folder, "morph_ellipses.png"))
    page.get_by_test_id("mode").get_by_text("mass").click()
    for side, run in (("a", "disk_to_ring"), ("b", "disk_to_star")):
        _pick(page, f"compare-{side}", run)
    page.get_by_test_id("compare").click()
    page.wait_for_function("() => document.querySelector('img[data-testid=compare-frame-b]')?.naturalWidth > 0",
                           timeout=60000)
    page.get_by_test_id("compare-scrub").scroll_into_view_if_needed()
    box = page.get_by_test_id("compare-scrub").bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.wait_for_timeout(2000)
    page.get_by_test_id("compare-table").scroll_into_view_if_needed()
    page.screenshot(path=os.path.join(folder, "compare.png"), full_page=False)


def playground_draw_screenshot(page, folder: str) -> None:
    """A snow blob painted along the top of the box and a fluid star dropped beside it, a moment after."""
    box = page.get_by_test_id("playground").bounding_box()
    at = lambda x, y: (box["x"] + x * box["width"], box["y"] + (1 - y) * box["height"])  # noqa: E731
    page.get_by_test_id("pg-tool").get_by_text("draw").click()
    _pick(page, "pg-new-material", "snow")
    page.mouse.move(*at(0.15, 0.88))
    page.mouse.down()
    for i in range(1, 26):
        page.mouse.move(*at(0.15 + 0.016 * i, 0.88 - 0.004 * i), steps=2)
    page.mouse.up()
    page.get_by_test_id("pg-tool").get_by_text("drop").click()
    _pick(page, "pg-drop-shape", "star")
    _pick(page, "pg-new-material", "fluid")
    page.mouse.click(*at(0.75, 0.85))
    page.wait_for_timeout(600)
    page.screenshot(path=os.path.join(folder, "playground_draw.png"))
    page.get_by_test_id("reset").click()
    page.get_by_test_id("pg-tool").get_by_text("pull").click()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default=None, help="a running studio (default: start one)")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    ap.add_argument("--screenshots", default=None, help="folder for screenshots of both tabs (README's docs/studio)")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    import tempfile

    proc = None
    url = args.url
    if url is None:
        proc, url = _start_server(tempfile.mkdtemp(prefix="bench_studio_"))
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=args.chromium, args=["--no-sandbox", "--disable-gpu"])
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(url + "/")
            if args.screenshots:
                morph_screenshots(page, args.screenshots)
            page.get_by_role("tab", name="Playground").click()
            page.wait_for_function("() => window.mpmStudio && mpmStudio.frames > 0", timeout=30000)
            page.wait_for_timeout(int(args.warmup * 1000))
            free = measure(page, args.seconds)
            box = page.get_by_test_id("playground").bounding_box()
            page.mouse.move(box["x"] + 0.3 * box["width"], box["y"] + 0.3 * box["height"])
            page.mouse.down()
            well = measure(page, args.seconds)
            if args.screenshots:
                page.screenshot(path=os.path.join(args.screenshots, "playground.png"))
            page.mouse.up()
            stats = page.get_by_test_id("pg-stats").inner_text()
            if args.screenshots:
                playground_draw_screenshot(page, args.screenshots)
            browser.close()
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(10)
    print(f"playground, {stats}")
    print(f"browser frame rate: {free:.1f} frames/s falling freely, {well:.1f} frames/s with the gravity well held "
          f"({args.seconds:g} s each after {args.warmup:g} s warm-up; {os.cpu_count()} CPUs)")


if __name__ == "__main__":
    main()
