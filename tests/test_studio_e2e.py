"""End-to-end tests of ``mpmtorch-studio`` in a real headless browser: Debian's Chromium driven by Playwright
(``executable_path=/usr/bin/chromium``; ``playwright install`` is never run). They skip, with the reason, only when
Chromium, Playwright or NiceGUI is missing; .ci/run installs all three.

The server runs as a subprocess (``python -m mpmtorch.studio``) on a free port with a temporary outputs folder."""

import io
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
from PIL import Image

from mpmtorch.pictures.render import DENSITY_COLORS

CHROMIUM = os.environ.get("MPMTORCH_CHROMIUM", "/usr/bin/chromium")
pytestmark = [
    pytest.mark.skipif(not os.path.exists(CHROMIUM) and shutil.which("chromium") is None,
                       reason=f"no Chromium at {CHROMIUM} (apt-get install -y chromium; .ci/run does)"),
]
sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright (the studio extra)")
pytest.importorskip("nicegui", reason="pip install 'nicegui==3.18.0' (the studio extra)")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Screenshots of the tabs go here when set (the README's come from scripts/bench_studio.py --screenshots).
SHOTS = os.environ.get("MPMTORCH_STUDIO_SHOTS")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    outputs = tmp_path_factory.mktemp("outputs")
    port = _free_port()
    # NiceGUI treats a process with PYTEST_* variables as its own screen test; the studio here is a plain server.
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    env["PYTHONPATH"] = ROOT + os.pathsep + os.environ.get("PYTHONPATH", "")
    log = open(outputs.parent / "studio_server.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "mpmtorch.studio", "--port", str(port), "--outputs", str(outputs)],
                            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    t0 = time.time()
    while True:
        try:
            urllib.request.urlopen(url + "/", timeout=2)
            break
        except OSError:
            if proc.poll() is not None or time.time() - t0 > 60:
                proc.kill()
                raise RuntimeError(f"the studio did not start: {open(log.name).read()[-2000:]}")
            time.sleep(0.3)
    yield {"url": url, "outputs": str(outputs), "proc": proc}
    proc.terminate()
    proc.wait(10)
    log.close()


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM if os.path.exists(CHROMIUM) else shutil.which("chromium"),
                              args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


@pytest.fixture
def pages(browser):
    """New pages, closed after the test (a closed page's client is deleted and its playground stops)."""
    opened = []
    yield opened
    for p in opened:
        p.close()


def _open(browser, server, pages):
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    pages.append(page)
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(server["url"] + "/")
    page.get_by_test_id("preview").locator("img").wait_for(timeout=20000)
    return page, errors


def _input(page, test_id):
    """The text box of a NiceGUI input: Quasar puts the test id on the <input> itself."""
    return page.locator(f'input[data-testid="{test_id}"], [data-testid="{test_id}"] input').first


def _colors(png_bytes) -> set:
    a = np.asarray(Image.open(io.BytesIO(png_bytes)).convert("RGB")).reshape(-1, 3)
    return {tuple(int(v) for v in c) for c in np.unique(a, axis=0)}


def _has_mass_colors(colors: set) -> bool:
    return all(tuple(DENSITY_COLORS[k]) in colors for k in ("low", "medium", "high"))


def _only_mass_colors(colors: set) -> bool:
    """Every pixel white, blue, green, red or the target outline's black, and some mass in it."""
    allowed = {tuple(c) for c in DENSITY_COLORS.values()} | {(0, 0, 0)}
    return colors <= allowed and tuple(DENSITY_COLORS["low"]) in colors


def _shot(page, name):
    if SHOTS:
        os.makedirs(SHOTS, exist_ok=True)
        page.screenshot(path=os.path.join(SHOTS, name))


def test_morph_tab_loads_and_previews_in_mass_colors(browser, server, pages):
    page, errors = _open(browser, server, pages)
    img = page.get_by_test_id("preview")
    page.wait_for_function("() => { const i = document.querySelector('[data-testid=preview] img');"
                           " return i && i.complete && i.naturalWidth > 0; }", timeout=20000)
    colors = _colors(img.screenshot())
    assert _has_mass_colors(colors), f"preview lacks the mass-rendering colours: {sorted(colors)[:20]}"
    assert page.get_by_test_id("command").inner_text().startswith("mpmtorch-morph output_root=")
    _shot(page, "morph_setup.png")
    page.get_by_role("tab", name="Playground").click()
    page.wait_for_function("() => window.mpmStudio && mpmStudio.frames > 5", timeout=20000)
    assert errors == [], errors


def test_optimization_from_the_page_writes_the_cli_run_directory(browser, server, pages):
    from omegaconf import OmegaConf

    from mpmtorch.studio import runs

    page, errors = _open(browser, server, pages)
    _input(page, "run-name").fill("e2e")
    page.get_by_test_id("preset-draft").click()
    for key, value in (("sim.n_cells", "16"), ("sim.steps", "20"), ("control.stride", "10"),
                       ("optim.max_iterations", "2")):
        _input(page, f"num-{key}").fill(value)
    page.wait_for_function("() => document.querySelector('[data-testid=command]').innerText.includes('max_iterations=2')",
                           timeout=10000)
    page.get_by_test_id("sel-logging").click()
    page.get_by_role("option", name="quiet").click()
    page.wait_for_function("() => document.querySelector('[data-testid=command]').innerText.includes('logging=quiet')",
                           timeout=10000)
    command = page.get_by_test_id("command").inner_text().split("content_copy")[0]
    page.get_by_test_id("start").click()
    page.wait_for_function("() => document.querySelector('[data-testid=status]').innerText.startsWith('finished')",
                           timeout=90000)
    run_dir = os.path.join(server["outputs"], "e2e")
    for name in ("config_resolved.yaml", "metrics.json", "controls.pt", "checkpoint_stage1.pt", "initial.npz",
                 "final.npz", "animation.gif", "animation_last.png", "metrics_stage1.json"):
        assert os.path.exists(os.path.join(run_dir, name)), name
    overrides = runs.build_overrides({"run_name": "e2e", "quality": "draft", "scene": "disk", "target": "ring",
                                      "material": "fixed_corotated", "sim": "small", "control": "add",
                                      "loss": "grid_mass", "optim": "algorithm1", "logging": "quiet",
                                      "sim.n_cells": "16", "sim.steps": "20", "control.stride": "10",
                                      "optim.max_iterations": "2", "overwrite": True}, server["outputs"])
    assert command.strip() == runs.command_line(overrides)
    with urllib.request.urlopen(server["url"] + "/studio/files/e2e/animation.gif", timeout=10) as r:
        assert r.read(6) in (b"GIF89a", b"GIF87a")
    assert OmegaConf.load(os.path.join(run_dir, "config_resolved.yaml")) == runs.compose(overrides)
    page.wait_for_function("() => document.querySelector('[data-testid=frame] img')?.naturalWidth > 0",
                           timeout=20000)
    frame = _colors(page.get_by_test_id("frame").screenshot())
    assert _only_mass_colors(frame), sorted(frame)[:20]
    _shot(page, "morph.png")
    page.get_by_test_id("mode").get_by_text("ellipses").click()
    page.wait_for_timeout(800)
    frame = page.get_by_test_id("frame").screenshot()
    assert not _only_mass_colors(_colors(frame))
    assert errors == [], errors


def test_playground_drag_pulls_the_bodies_toward_the_pointer(browser, server, pages):
    page, errors = _open(browser, server, pages)
    page.get_by_role("tab", name="Playground").click()
    page.wait_for_function("() => window.mpmStudio && mpmStudio.frames > 10", timeout=20000)
    box = page.get_by_test_id("playground").bounding_box()
    com0 = np.array(page.evaluate("mpmStudio.com"))
    target = np.array([0.2, 0.85])  # world units, y up
    px, py = box["x"] + target[0] * box["width"], box["y"] + (1 - target[1]) * box["height"]
    page.mouse.move(px + 40, py + 40)
    page.mouse.down()
    page.mouse.move(px, py, steps=5)
    # Pulled for as many frames as the machine draws in up to 20 s; pass as soon as the centre of mass has moved.
    d0 = float(np.linalg.norm(target - com0))
    page.wait_for_function(f"() => {{ const c = mpmStudio.com; return Math.hypot({target[0]} - c[0], {target[1]} - c[1])"
                           f" < {d0 - 0.05}; }}", timeout=20000)
    com1 = np.array(page.evaluate("mpmStudio.com"))
    _shot(page, "playground.png")
    page.mouse.up()
    assert np.linalg.norm(target - com1) < d0 - 0.05, (com0, com1)
    # No frame-rate assertion: speed is measured by scripts/bench_studio.py, never in a timed test (it failed here at
    # 0.4 frames/s while another pytest shared the two cores).
    assert errors == [], errors


def test_bad_uploads_are_refused_on_the_page_and_the_server_keeps_running(browser, server, pages, tmp_path):
    page, errors = _open(browser, server, pages)
    chooser = page.get_by_test_id("upload-target").locator("input[type=file]")
    tiny = io.BytesIO()
    Image.new("L", (1, 1), 0).save(tiny, format="PNG")
    huge = tmp_path / "huge.png"
    huge.write_bytes(b"\x89PNG" + b"\0" * (50 * 2**20))
    cases = [("notes.png", b"not a picture", "not an image"), ("empty.png", b"", "empty"),
             ("dot.png", tiny.getvalue(), "too small"), (str(huge), None, "limit")]
    for name, data, why in cases:
        chooser.set_input_files(name if data is None else
                                [{"name": name, "mimeType": "image/png", "buffer": data}])
        # The message names the file (the size limit is checked in the browser, before any byte is sent).
        key = "MB limit" if data is None else name
        page.wait_for_function(f"() => document.querySelector('[data-testid=message]').innerText.includes({key!r})",
                               timeout=15000)
        text = page.get_by_test_id("message").inner_text()
        assert "refused" in text and why in text, text
    good = io.BytesIO()
    yy, xx = np.mgrid[0:64, 0:64]
    Image.fromarray(np.where((xx - 32) ** 2 + (yy - 32) ** 2 < 400, 0, 255).astype(np.uint8)).save(good, "PNG")
    chooser.set_input_files(files=[{"name": "caf\u00e9 \u202e\ufffd.png", "mimeType": "image/png",
                                    "buffer": good.getvalue()}])
    page.wait_for_function("() => document.querySelector('[data-testid=command]').innerText.includes('target=image')",
                           timeout=15000)
    assert urllib.request.urlopen(server["url"] + "/", timeout=5).status == 200
    assert server["proc"].poll() is None


def test_files_outside_the_outputs_folder_are_never_served(server):
    import urllib.error

    secret = os.path.join(os.path.dirname(server["outputs"]), "secret.txt")
    with open(secret, "w") as f:
        f.write("secret")
    for path in ("../secret.txt", "%2e%2e/secret.txt", "..%2fsecret.txt", "%2e%2e%2f%2e%2e%2fetc%2fpasswd",
                 "/etc/passwd", "e2e/../../secret.txt"):
        req = urllib.request.Request(server["url"] + "/studio/files/" + path)
        try:
            with urllib.request.urlopen(req, timeout=5) as r:
                body = r.read()
            assert b"secret" not in body and b"root:" not in body, path
        except urllib.error.HTTPError as e:
            assert e.code == 404, (path, e.code)


def test_two_tabs_do_not_interfere(browser, server, pages):
    a, errors_a = _open(browser, server, pages)
    b, errors_b = _open(browser, server, pages)
    _input(a, "run-name").fill("only-in-a")
    a.wait_for_function("() => document.querySelector('[data-testid=command]').innerText.includes('only-in-a')",
                        timeout=10000)
    b.wait_for_timeout(500)
    assert "only-in-a" not in b.get_by_test_id("command").inner_text()
    for p in (a, b):
        p.get_by_role("tab", name="Playground").click()
        p.wait_for_function("() => window.mpmStudio && mpmStudio.frames > 3", timeout=20000)
    a.get_by_test_id("pause").click()
    a.wait_for_timeout(400)
    fa, fb = a.evaluate("mpmStudio.frames"), b.evaluate("mpmStudio.frames")
    b.wait_for_timeout(1000)
    assert a.evaluate("mpmStudio.frames") - fa <= 1 and b.evaluate("mpmStudio.frames") - fb > 3
    assert errors_a == [] and errors_b == []


@pytest.mark.skipif(not os.environ.get("MPMTORCH_STUDIO_SLOW"),
                    reason="two CLI start-ups (20-50 s on a shared 2-core machine); set MPMTORCH_STUDIO_SLOW=1. "
                           "tests/test_studio.py::test_stop_leaves_a_resumable_directory covers stop/resume always")
def test_stop_and_resume_from_the_page(browser, server, pages):
    import json

    page, errors = _open(browser, server, pages)
    _input(page, "run-name").fill("e2e_resume")
    page.get_by_test_id("preset-draft").click()
    for key, value in (("sim.n_cells", "16"), ("sim.steps", "20"), ("control.stride", "10"),
                       ("optim.max_iterations", "8"), ("optim.tol", "0")):
        _input(page, f"num-{key}").fill(value)
    page.wait_for_function("() => document.querySelector('[data-testid=command]').innerText.includes('tol=0')",
                           timeout=10000)
    page.get_by_test_id("start").click()
    page.wait_for_function("() => /iteration [1-9]/.test(document.querySelector('[data-testid=status]').innerText)",
                           timeout=60000)
    page.get_by_test_id("stop").click()
    page.wait_for_function("() => document.querySelector('[data-testid=status]').innerText.startsWith('stopped')",
                           timeout=20000)
    run_dir = os.path.join(server["outputs"], "e2e_resume")
    assert os.path.isfile(os.path.join(run_dir, "checkpoint_stage1.pt"))
    assert not os.path.exists(os.path.join(run_dir, "metrics.json"))
    page.get_by_test_id("resume").click()
    page.wait_for_function("() => document.querySelector('[data-testid=status]').innerText.startsWith('finished')",
                           timeout=90000)
    assert "resume=true" in page.get_by_test_id("command").inner_text()
    with open(os.path.join(run_dir, "metrics.json")) as f:
        assert json.load(f)["iterations"] == 8
    assert errors == [], errors
