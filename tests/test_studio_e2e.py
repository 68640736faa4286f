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
    yield {"url": url, "outputs": str(outputs), "proc": proc, "log": log.name}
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
    page.evaluate("window.mpmTestLoaded = true")  # gone if the page reloads (_wait_frames says so)
    return page, errors


def _wait_frames(page, server, more: int, timeout_ms: int = 30000) -> None:
    """Wait until the page's playground has drawn ``more`` frames beyond those it has now (``more`` counted from zero
    when it has no playground script yet). A wait that runs out fails with what the page and the server said: a frame
    loop that stopped, a page that reloaded (its count back at zero) or a server that died read differently."""
    start = page.evaluate("window.mpmStudio ? mpmStudio.frames : 0")
    try:
        page.wait_for_function(f"() => window.mpmStudio && mpmStudio.frames > {start + more}", timeout=timeout_ms)
    except sync_api.TimeoutError:
        state = page.evaluate("""() => ({reloaded: !window.mpmTestLoaded,
            frames: window.mpmStudio ? mpmStudio.frames : null,
            fps: window.mpmStudio ? mpmStudio.fps : null, visibility: document.visibilityState,
            message: document.querySelector('[data-testid=pg-message]')?.innerText,
            stats: document.querySelector('[data-testid=pg-stats]')?.innerText})""")
        with open(server["log"], errors="replace") as f:
            log = f.read()[-3000:]
        raise AssertionError(f"the playground drew no {more} frames in {timeout_ms / 1000:.0f} s after frame {start}: "
                             f"page {state}, server {'alive' if server['proc'].poll() is None else 'exited'}; the "
                             f"server's log ends:\n{log}") from None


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


def _shown(page, test_id, ok, tries=120):
    """The colours an element shows once ``ok(colours)`` holds, polled from screenshots (a picture arrives over the
    websocket and decodes in its own time: no fixed wait); the last colours seen if it never does."""
    colors = None
    for _ in range(tries):
        colors = _colors(page.get_by_test_id(test_id).screenshot())
        if ok(colors):
            break
        page.wait_for_timeout(250)
    return colors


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
    _wait_frames(page, server, 5, 20000)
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
    assert not _only_mass_colors(_shown(page, "frame", lambda c: not _only_mass_colors(c)))
    assert errors == [], errors


def test_playground_drag_pulls_the_bodies_toward_the_pointer(browser, server, pages):
    page, errors = _open(browser, server, pages)
    page.get_by_role("tab", name="Playground").click()
    _wait_frames(page, server, 10, 20000)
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
        _wait_frames(p, server, 3)
    # A body dropped in one tab's playground is not in the other's.
    na, nb = a.evaluate("mpmStudio.n"), b.evaluate("mpmStudio.n")
    a.get_by_test_id("pg-tool").get_by_text("drop").click()
    a.mouse.click(*_canvas_point(a, 0.5, 0.9))
    a.wait_for_function(f"() => mpmStudio.n > {na}", timeout=20000)
    _wait_frames(b, server, 3)
    assert b.evaluate("mpmStudio.n") == nb
    # Pausing one tab stops its frames only: b draws on (however slowly the machine runs) while a draws none.
    a.get_by_test_id("pause").click()
    a.wait_for_function("() => document.querySelector('[data-testid=pause]').innerText.toLowerCase() === 'run'",
                        timeout=10000)
    a.wait_for_timeout(300)  # a frame already on its way when the pause arrived
    fa = a.evaluate("mpmStudio.frames")
    _wait_frames(b, server, 10)
    assert a.evaluate("mpmStudio.frames") - fa <= 1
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


# ---------------------------------------------------------------------------------------------- compare, downloads


@pytest.fixture(scope="module")
def two_runs(server):
    """Two tiny finished runs in the server's outputs folder (disk -> ring, disk -> star), run by the CLI side by side."""
    from mpmtorch.studio import runs

    procs = []
    for name, target, steps in (("cmp_ring", "ring", "20"), ("cmp_star", "star", "30")):
        ov = runs.build_overrides({"run_name": name, "quality": "draft", "scene": "disk", "target": target,
                                   "logging": "quiet", "sim.n_cells": "16", "sim.steps": steps,
                                   "control.stride": "10", "optim.max_iterations": "2", "overwrite": True},
                                  server["outputs"])
        procs.append(runs.start(ov))
    for p in procs:
        p.proc.wait(300)
        assert p.returncode == 0, p.log_tail()
    return [p.directory for p in procs]


def _pick(page, test_id, option):
    """Choose ``option`` of a select; returns once its menu has gone (two menus at once confuse the next pick)."""
    page.get_by_test_id(test_id).click()
    page.get_by_role("option", name=option, exact=True).click()
    page.wait_for_function("() => !document.querySelector('.q-menu')", timeout=10000)


def _img_src(page, test_id):
    return page.evaluate(f"() => document.querySelector('img[data-testid={test_id}]')?.src || ''")


def test_compare_two_runs_side_by_side(browser, server, pages, two_runs):
    import json

    page, errors = _open(browser, server, pages)
    _pick(page, "compare-a", "cmp_ring")
    _pick(page, "compare-b", "cmp_star")
    page.get_by_test_id("compare").click()
    for side in ("a", "b"):
        page.wait_for_function(f"() => document.querySelector('img[data-testid=compare-frame-{side}]')?.naturalWidth"
                               f" > 0", timeout=30000)
    # The metrics table: one row per run, the numbers from each run's metrics.json.
    table = page.get_by_test_id("compare-table").inner_text()
    for d in two_runs:
        with open(os.path.join(d, "metrics.json")) as f:
            m = json.load(f)
        assert os.path.basename(d) in table and f"{m['loss']:.4g}" in table and f"{m['iou']:.3f}" in table
    for heading in ("loss", "IoU", "ejected mass", "iterations", "wall time (s)"):
        assert heading in table
    # Both frames at the end (the slider starts at the longer run's end), in the mass colours, and different runs.
    end = [_img_src(page, f"compare-frame-{s}") for s in ("a", "b")]
    assert end[0] != end[1]
    for s in ("a", "b"):
        assert _only_mass_colors(_colors(page.get_by_test_id(f"compare-frame-{s}").screenshot()))
    labels = page.locator("text=/run [AB], cmp_/").all_inner_texts()
    assert any("step 20 of 20" in t for t in labels) and any("step 30 of 30" in t for t in labels), labels
    _shot(page, "compare.png")
    # One scrub moves both to the start: the same simulated time.
    page.get_by_test_id("compare-scrub").scroll_into_view_if_needed()
    box = page.get_by_test_id("compare-scrub").bounding_box()
    page.mouse.click(box["x"] + 2, box["y"] + box["height"] / 2)
    page.wait_for_function("() => [...document.querySelectorAll('div')].filter(e => /^run [AB], cmp_.*: step 0 of/"
                           ".test(e.innerText)).length >= 2", timeout=15000)
    # One rendering mode for both.
    page.get_by_test_id("mode").get_by_text("points").click()
    for s in ("a", "b"):
        shown = _shown(page, f"compare-frame-{s}", lambda c: not _only_mass_colors(c))
        assert not _only_mass_colors(shown), f"run {s} still shows the mass rendering after switching to points"
    assert errors == [], errors


def _download(page, test_id, dest):
    with page.expect_download(timeout=120000) as info:
        page.get_by_test_id(test_id).click()
    d = info.value
    path = os.path.join(dest, d.suggested_filename)
    d.save_as(path)
    return path


def _check_downloaded(folder, paths, n_frames, n_particles):
    """Each downloaded file read back with the library that reads it: pillow, imageio-ffmpeg, zipfile, mpmtorch."""
    import zipfile

    import imageio_ffmpeg

    from mpmtorch.shapes.pointcloud_io import load_particles

    assert Image.open(paths["gif"]).n_frames == n_frames
    reader = imageio_ffmpeg.read_frames(paths["mp4"])
    meta = next(reader)
    frames = [np.frombuffer(b, np.uint8).reshape(meta["size"][1], meta["size"][0], 3) for b in reader]
    assert len(frames) == n_frames and meta["size"][0] > 100
    assert (frames[-1] < 100).any() and (frames[-1] > 200).any()  # a picture, not a blank
    png = np.asarray(Image.open(paths["png"]).convert("RGB"))
    assert png.shape[0] > 100
    with zipfile.ZipFile(paths["frames"]) as z:
        assert len([n for n in z.namelist() if n.endswith(".png")]) == n_frames
    with zipfile.ZipFile(paths["points"]) as z:
        z.extractall(os.path.join(folder, "points"))
    final = load_particles(os.path.join(folder, "points", "final.npz"))
    assert final.particles.n == n_particles


def _download_all(page, folder):
    os.makedirs(folder, exist_ok=True)
    return {k: _download(page, f"dl-{k}", folder) for k in ("gif", "mp4", "png", "frames", "points")}


def test_mp4_and_every_download_of_a_finished_run(browser, server, pages, two_runs, tmp_path):
    from mpmtorch.studio import views

    page, errors = _open(browser, server, pages)
    _pick(page, "runs", "cmp_ring")
    page.get_by_test_id("open-run").click()
    page.wait_for_function("() => /step 20 of 20 \\(controls.pt\\)/.test(document.body.innerText)", timeout=30000)
    rp = views.replay(two_runs[0])
    paths = _download_all(page, str(tmp_path))
    assert os.path.basename(paths["mp4"]) == "cmp_ring_mass.mp4"
    _check_downloaded(str(tmp_path), paths, len(rp), rp.scene.particles.n)
    assert errors == [], errors


def test_every_download_of_a_run_in_progress_and_of_a_stopped_run(browser, server, pages, tmp_path):
    page, errors = _open(browser, server, pages)
    _input(page, "run-name").fill("e2e_going")
    page.get_by_test_id("preset-draft").click()
    for key, value in (("sim.n_cells", "16"), ("sim.steps", "20"), ("control.stride", "10"),
                       ("optim.max_iterations", "3000"), ("optim.tol", "0")):
        _input(page, f"num-{key}").fill(value)
    page.wait_for_function("() => document.querySelector('[data-testid=command]').innerText.includes('tol=0')",
                           timeout=10000)
    page.get_by_test_id("start").click()
    # In progress: the frames are the newest checkpoint's.
    page.wait_for_function("() => /iteration [1-9]/.test(document.querySelector('[data-testid=status]').innerText)"
                           " && /\\(checkpoint_stage1.pt\\)/.test(document.body.innerText)", timeout=120000)
    n_frames = int(page.evaluate("() => document.body.innerText.match(/step (\\d+) of (\\d+) \\(checkpoint/)[2]"))
    going = _download_all(page, str(tmp_path / "going"))
    status = page.get_by_test_id("status").inner_text()
    assert status.startswith("running"), f"the run ended before its downloads were checked: {status}"
    assert not os.path.exists(os.path.join(server["outputs"], "e2e_going", "animation.gif"))
    page.get_by_test_id("stop").click()
    page.wait_for_function("() => document.querySelector('[data-testid=status]').innerText.startsWith('stopped')",
                           timeout=30000)
    stopped = _download_all(page, str(tmp_path / "stopped"))
    from mpmtorch.studio import views

    rp = views.replay(os.path.join(server["outputs"], "e2e_going"))
    assert rp.steps[-1] == n_frames == 20
    for folder, paths in (("going", going), ("stopped", stopped)):
        _check_downloaded(str(tmp_path / folder), paths, len(rp), rp.scene.particles.n)
    assert errors == [], errors


# ---------------------------------------------------------------------------------------------- new bodies


def _canvas_point(page, x, y):
    box = page.get_by_test_id("playground").bounding_box()
    return box["x"] + x * box["width"], box["y"] + (1 - y) * box["height"]


def _wait_for_message(page, text: str, timeout_ms: int = 20000):
    """Wait until the playground's message line contains ``text``; the wait's error names what it showed instead."""
    try:
        page.wait_for_function("t => document.querySelector('[data-testid=pg-message]').innerText.includes(t)",
                               arg=text, timeout=timeout_ms)
    except Exception as exc:
        shown = page.get_by_test_id("pg-message").inner_text()
        raise AssertionError(f"the playground message never said {text!r}; it says {shown!r}") from exc


def test_drawing_a_body_adds_particles_that_move(browser, server, pages):
    page, errors = _open(browser, server, pages)
    page.get_by_role("tab", name="Playground").click()
    _wait_frames(page, server, 5, 20000)
    n0 = page.evaluate("mpmStudio.n")
    page.get_by_test_id("pg-tool").get_by_text("draw").click()
    _pick(page, "pg-new-material", "snow")
    # Paint along the top of the box, above the default bodies, and release.
    page.mouse.move(*_canvas_point(page, 0.2, 0.9))
    page.mouse.down()
    for i in range(1, 21):
        page.mouse.move(*_canvas_point(page, 0.2 + 0.02 * i, 0.9), steps=2)
    page.mouse.up()
    page.wait_for_function(f"() => mpmStudio.n > {n0}", timeout=20000)
    n1 = page.evaluate("mpmStudio.n")
    # The frame loop may draw the new particles before the message's update reaches the page (they travel as two
    # websocket messages from two tasks), so wait for the message rather than read it at once.
    _wait_for_message(page, "added a drawn blob of snow")
    k = n1 - n0
    c1 = page.evaluate(f"mpmStudio.tailCom({k})")
    assert abs(c1[1] - 0.9) < 0.05 and 0.2 < c1[0] < 0.65, c1
    _shot(page, "playground_draw.png")
    # The new particles fall: their centre drops, frame after frame (no time limit but the wait's).
    page.wait_for_function(f"() => mpmStudio.tailCom({k})[1] < {c1[1] - 0.05}", timeout=30000)
    # Drop a disk of fluid at a click, then a click in the wall band is refused on the page; the loop goes on.
    page.get_by_test_id("pg-tool").get_by_text("drop").click()
    _pick(page, "pg-new-material", "fluid")
    page.mouse.click(*_canvas_point(page, 0.5, 0.85))
    page.wait_for_function(f"() => mpmStudio.n > {n1}", timeout=20000)
    n2 = page.evaluate("mpmStudio.n")
    _wait_for_message(page, "of fluid")
    page.mouse.click(*_canvas_point(page, 0.5, 0.003))
    page.wait_for_function("() => document.querySelector('[data-testid=pg-message]').innerText.includes('refused')",
                           timeout=20000)
    assert "outside the box" in page.get_by_test_id("pg-message").inner_text()
    _wait_frames(page, server, 5, 20000)
    assert page.evaluate("mpmStudio.n") == n2
    # Reset: the default scene again.
    page.get_by_test_id("reset").click()
    page.wait_for_function(f"() => mpmStudio.n === {n0}", timeout=20000)
    assert errors == [], errors


def test_a_non_utf8_file_name_posted_to_the_upload_is_refused_and_the_server_keeps_running(browser, server, pages):
    """Browsers send UTF-8 names; a hand-made request need not. Post raw bytes as the file name to the page's upload
    route, once with a non-image and once with a good PNG."""
    import http.client
    from urllib.parse import urlparse

    page, errors = _open(browser, server, pages)
    client_id = page.evaluate("window.clientId")
    element = page.evaluate("() => document.querySelector('[data-testid=upload-scene]').id").lstrip("c")
    good = io.BytesIO()
    yy, xx = np.mgrid[0:64, 0:64]
    Image.fromarray(np.where((xx - 32) ** 2 + (yy - 32) ** 2 < 400, 0, 255).astype(np.uint8)).save(good, "PNG")
    u = urlparse(server["url"])
    for data, expect in ((b"not a picture", "refused"), (good.getvalue(), "accepted")):
        boundary = b"mpmtorchboundary"
        body = (b"--" + boundary + b"\r\nContent-Disposition: form-data; name=\"file\"; filename=\"\xff\xfe\xc3(bad.png\""
                b"\r\nContent-Type: image/png\r\n\r\n" + data + b"\r\n--" + boundary + b"--\r\n")
        conn = http.client.HTTPConnection(u.hostname, u.port, timeout=20)
        conn.request("POST", f"/_nicegui/client/{client_id}/upload/{element}", body=body,
                     headers={"Content-Type": "multipart/form-data; boundary=" + boundary.decode()})
        status = conn.getresponse().status
        conn.close()
        assert status < 500, status
        if expect == "refused":
            page.wait_for_function("() => document.querySelector('[data-testid=message]').innerText.includes("
                                   "'refused')", timeout=15000)
            text = page.get_by_test_id("message").inner_text()
            assert "not an image" in text and "bad.png" in text, text
        else:
            page.wait_for_function("() => document.querySelector('[data-testid=command]').innerText.includes("
                                   "'scene=image')", timeout=15000)
    assert urllib.request.urlopen(server["url"] + "/", timeout=5).status == 200 and server["proc"].poll() is None
    assert errors == [], errors


def test_uploaded_files_are_served_only_from_the_upload_folder(server):
    import urllib.error

    for path in ("../secret.txt", "%2e%2e/%2e%2e/secret.txt", "..%2f..%2fsecret.txt", "/etc/passwd",
                 "%2e%2e%2f%2e%2e%2f%2e%2e%2fetc%2fpasswd"):
        try:
            with urllib.request.urlopen(server["url"] + "/studio/uploads/" + path, timeout=5) as r:
                body = r.read()
            assert b"secret" not in body and b"root:" not in body, path
        except urllib.error.HTTPError as e:
            assert e.code == 404, (path, e.code)


def _server_steps(page) -> int:
    """The playground's step count as the server last reported it on the page (the stats line, every 0.5 s)."""
    import re

    return int(re.search(r"step (\d+),", page.get_by_test_id("pg-stats").inner_text()).group(1))


def test_a_tab_that_loses_its_connection_for_seconds_keeps_its_playground(browser, server, pages):
    """Offline 6 s (the browser's network cut: its websocket drops and cannot reconnect) and back: the tab is not
    reloaded, the body dropped before is still there, frames go on; while it was away the server computed no frames.
    (NiceGUI's default 3 s reconnect timeout would have deleted the tab's client: a reloaded page.)"""
    page, errors = _open(browser, server, pages)
    page.get_by_role("tab", name="Playground").click()
    _wait_frames(page, server, 3)
    n0 = page.evaluate("mpmStudio.n")
    page.get_by_test_id("pg-tool").get_by_text("drop").click()
    page.mouse.click(*_canvas_point(page, 0.5, 0.9))
    page.wait_for_function(f"() => mpmStudio.n > {n0}", timeout=20000)
    n1 = page.evaluate("mpmStudio.n")
    # The server's rate of steps while connected, on this machine now.
    s0, t0 = _server_steps(page), time.time()
    page.wait_for_timeout(2000)
    s1, t1 = _server_steps(page), time.time()
    rate = (s1 - s0) / (t1 - t0)
    assert rate > 0, "the playground made no steps while connected"
    page.context.set_offline(True)
    page.wait_for_timeout(6000)
    page.context.set_offline(False)
    page.wait_for_function("() => window.mpmTestLoaded === true", timeout=5000)
    _wait_frames(page, server, 3)
    assert page.evaluate("mpmStudio.n") == n1, "the dropped body is gone: the page came back as a new one"
    page.wait_for_timeout(1000)  # a stats line sent after the reconnect
    gone = time.time() - t1
    steps = _server_steps(page) - s1
    # Connected again for about 1-3 s of the `gone` seconds; had the loop run while offline, it would have made
    # about rate * gone steps.
    assert steps < 0.7 * rate * gone, (steps, rate, gone)
    assert all("ERR_INTERNET_DISCONNECTED" in e for e in errors), errors
