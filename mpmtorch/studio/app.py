"""``mpmtorch-studio``: the report's interactive program in the browser (NiceGUI).

    mpmtorch-studio                                  # http://127.0.0.1:8080, runs under ./outputs
    mpmtorch-studio --port 8090 --outputs runs       # --host 0.0.0.0 to serve other machines

Two tabs. Morph: set up a morph from the config groups (or uploaded PNGs), see the target over the initial body, run
the equivalent ``mpmtorch-morph`` command in a background subprocess (Start / Stop / Resume), watch its loss, scrub
through its frames in three renderings, download them (GIF, MP4, PNG frames, point clouds), open earlier runs and
compare two side by side. Playground: elastic, snow and fluid bodies in a box in real time, pulled toward the pointer
by a gravity well; new bodies drawn or dropped with the pointer.

Every browser tab is a NiceGUI client with its own state (form, process, playground); nothing is shared between
them but the outputs folder.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import os
import time
import traceback
from typing import Optional

from . import playground as pgmod
from . import compare, downloads, runs, uploads, views

STATIC_JS = os.path.join(os.path.dirname(__file__), "static", "studio.js")
POLL_S = 0.5
LIVE_REPLAY_S = 3.0
# The playground's frame loop aims at this rate and sleeps off any time left in a frame.
TARGET_FPS = 45
CANVAS_PX = 512
# How long the server keeps a tab whose connection dropped (NiceGUI's default is 3 s). NiceGUI derives the socket's
# heartbeat from it (a ping every 0.8x this, at least 4 s, answered within 0.4x, at least 2 s): at 3 s a tab whose
# answer comes 2 s late on a busy machine (a 2-core box also running a morph or a test suite) drops its connection
# and, not back within 3 s, returns as a reloaded page, its playground and form lost. (A CI run once saw a tab's
# frames stop for 20 s; this is the likeliest cause found, not one reproduced.) A closed tab's playground is kept
# this long, computing nothing (PlaygroundPanel.loop).
RECONNECT_TIMEOUT_S = 15.0


def _register_routes(app, outputs: str, upload_dir: str) -> None:
    from fastapi import HTTPException
    from fastapi.responses import FileResponse

    @app.get("/studio/files/{path:path}")
    def run_file(path: str):
        found = runs.safe_path(outputs, *path.split("/"))
        if found is None:
            raise HTTPException(status_code=404, detail="no such file in the outputs folder")
        return FileResponse(found, filename=os.path.basename(found))

    @app.get("/studio/uploads/{path:path}")
    def upload_file(path: str):
        found = runs.safe_path(upload_dir, *path.split("/"))
        if found is None:
            raise HTTPException(status_code=404, detail="no such uploaded file")
        return FileResponse(found)


def build_app(outputs: str, upload_dir: Optional[str] = None):
    """Register the studio's page and routes with NiceGUI (call once, then ``ui.run``)."""
    from nicegui import app, ui

    outputs = os.path.abspath(outputs)
    upload_dir = os.path.abspath(upload_dir or os.path.join(outputs, ".studio_uploads"))
    os.makedirs(outputs, exist_ok=True)
    os.makedirs(upload_dir, exist_ok=True)
    _register_routes(app, outputs, upload_dir)
    with open(STATIC_JS) as f:
        script = f.read()

    @ui.page("/")
    async def index(client):
        ui.add_head_html(f"<script>{script}</script><style>[data-testid=command] pre, .studio-log pre "
                         f"{{ white-space: pre-wrap; word-break: break-all; }}</style>")
        ui.page_title("mpmtorch studio")
        with ui.header().classes("items-center py-1"):
            ui.label("mpmtorch studio").classes("text-lg font-bold")
            with ui.tabs() as tabs:
                morph_tab = ui.tab("Morph")
                play_tab = ui.tab("Playground")
        with ui.tab_panels(tabs, value=morph_tab).classes("w-full"):
            with ui.tab_panel(morph_tab):
                morph = MorphPanel(outputs, upload_dir)
            with ui.tab_panel(play_tab):
                play = PlaygroundPanel()
        tabs.on_value_change(lambda e: play.set_visible(e.value == "Playground"))
        client.on_delete(play.close)
        await client.connected()
        play.start()
        morph.refresh_preview()


# ---------------------------------------------------------------------------------------------------- Morph tab


class MorphPanel:
    """One client's Morph tab: the form, the command, the process, progress and the frame viewer."""

    def __init__(self, outputs: str, upload_dir: str):
        from nicegui import ui

        self.outputs, self.upload_dir = outputs, upload_dir
        self.images: dict = {}
        self.process: Optional[runs.MorphProcess] = None
        self.viewing: Optional[str] = None  # run directory shown in the viewer
        self.replay: Optional[views.Replay] = None
        self.replay_key = None
        self.replayed_at = 0.0
        self.fields: dict = {}
        self.root = ui.row().classes("w-full no-wrap items-start gap-4")
        with self.root:
            with ui.column().classes("w-[30rem] gap-1"):
                self._form()
            with ui.column().classes("grow gap-1"):
                self._viewer()
        self.preview_dirty = False
        self.timer = ui.timer(POLL_S, self.poll)
        ui.timer(POLL_S, self._refresh_if_dirty)

    # ------------------------------------------------------------------------ form

    def _select(self, key, options, value, label=None):
        from nicegui import ui

        w = ui.select(list(options), value=value, label=label or key, on_change=lambda _: self.changed()).classes("w-40")
        w.props(f"data-testid=sel-{key}")
        self.fields[key] = w
        return w

    def _number(self, key):
        from nicegui import ui

        w = ui.input(key.split(".", 1)[-1], on_change=lambda _: self.changed()).classes("w-28").props(
            f"dense stack-label data-testid=num-{key}")
        self.fields[key] = w
        return w

    def _upload(self, group):
        from nicegui import ui

        async def handle(e):
            try:
                data = await e.file.read()
                path = uploads.accept_upload(e.file.name, data, self.upload_dir)
            except ValueError as exc:
                self.error(f"upload refused: {exc}")
                return
            self.images[group] = path
            self.fields[group].value = "image"
            ui.notify(f"{uploads.display_name(e.file.name)}: accepted as the {group}")
            self.changed()

        up = ui.upload(label=f"{group} PNG", auto_upload=True, max_file_size=uploads.MAX_UPLOAD_BYTES,
                       on_upload=handle,
                       on_rejected=lambda: self.error(f"upload refused: over the "
                                                      f"{uploads.MAX_UPLOAD_BYTES // 2**20} MB limit")).props(
            f"accept=image/* dense flat bordered data-testid=upload-{group}").classes("w-48")
        return up

    def _form(self):
        from nicegui import ui

        with ui.row().classes("items-center gap-2"):
            self.fields["run_name"] = ui.input("run name", value="studio", on_change=lambda _: self.changed()).props(
                "dense data-testid=run-name").classes("w-40")
            ui.label("quality:")
            for q in runs.QUALITIES:
                ui.button(q, on_click=lambda _, q=q: self.preset(q)).props(f"dense outline data-testid=preset-{q}")
        self.quality_label = ui.label("quality: (none)").classes("text-xs text-gray-600")
        self.quality = ""
        groups = [
            ("scene", ["scene"], "disk"), ("target", ["target"], "ring"),
            ("material", ["material", "material.E", "material.nu"], "fixed_corotated"),
            ("sim", ["sim", "sim.n_cells", "sim.steps", "sim.cfl"], "small"),
            ("control", ["control", "control.stride"], "add"), ("loss", ["loss", "loss.grid_mass.penalty"], "grid_mass"),
            ("optim", ["optim", "optim.max_iterations", "optim.tol", "optim.step_size", "optim.lr"], "algorithm1"),
            ("logging", ["logging", "seed"], "default"),
        ]
        for group, keys, default in groups:
            with ui.row().classes("items-center gap-1 no-wrap"):
                for key in keys:
                    if key in runs.GROUP_CHOICES:
                        self._select(key, runs.GROUP_CHOICES[key], default)
                    else:
                        self._number(key)
                if group in ("scene", "target"):
                    self._upload(group)
        ui.label("equivalent command").classes("text-xs text-gray-600 mt-2")
        self.command = ui.code("", language="bash").classes("w-full text-xs").props("data-testid=command")
        self.message = ui.label("").classes("text-red-700 text-sm").props("data-testid=message")
        with ui.row().classes("gap-2"):
            self.start_btn = ui.button("Start", on_click=lambda: self.start(resume=False)).props("data-testid=start")
            self.stop_btn = ui.button("Stop", on_click=self.stop, color="negative").props("data-testid=stop")
            self.resume_btn = ui.button("Resume", on_click=lambda: self.start(resume=True)).props(
                "data-testid=resume")
            self.overwrite = ui.checkbox("overwrite", value=True).props("data-testid=overwrite")
        self.status = ui.label("idle").classes("text-sm").props("data-testid=status")
        self.log = ui.code("", language="text").classes("w-full text-xs max-h-40 overflow-auto studio-log")
        with ui.row().classes("items-center gap-2 mt-2"):
            self.runs_select = ui.select(runs.list_runs(self.outputs), label="earlier runs").classes("w-56").props(
                "data-testid=runs")
            ui.button("refresh", on_click=self.refresh_runs).props("dense flat")
            ui.button("open", on_click=self.open_run).props("dense outline data-testid=open-run")

    def form(self, resume=False) -> dict:
        f = {k: w.value for k, w in self.fields.items()}
        f["quality"] = self.quality
        f["resume"] = bool(resume)
        f["overwrite"] = bool(self.overwrite.value) and not resume
        return f

    def overrides(self, resume=False) -> list:
        return runs.build_overrides(self.form(resume), self.outputs, self.images)

    def preset(self, quality: str):
        """A quality preset as a starting point: its values replace the form's explicit numbers."""
        self.quality = quality
        self.quality_label.text = f"quality: {quality}"
        for k in runs.VALUE_FIELDS:
            self.fields[k].value = ""
        self.changed()

    def error(self, text: str):
        from nicegui import ui

        self.message.text = text
        if text:
            ui.notify(text, type="negative")

    def changed(self):
        """The command follows every keystroke; the preview (compose + render) follows at most every POLL_S."""
        try:
            self.command.content = runs.command_line(self.overrides())
            self.message.text = ""
        except runs.FormError as exc:
            self.message.text = str(exc)
        self.preview_dirty = True

    def _refresh_if_dirty(self):
        if self.preview_dirty:
            self.preview_dirty = False
            self.refresh_preview()

    def refresh_preview(self):
        from omegaconf import OmegaConf

        try:
            ov = self.overrides()
            self.command.content = runs.command_line(ov)
            cfg = runs.compose(ov)
        except runs.FormError as exc:
            self.message.text = str(exc)
            return
        self.message.text = ""
        for k in runs.VALUE_FIELDS:
            self.fields[k].props(f'placeholder="{OmegaConf.select(cfg, k)}"')
        try:
            self.preview.set_source(views.data_url(views.preview(cfg, self.mode.value)))
        except (ValueError, FileNotFoundError) as exc:
            self.message.text = f"preview: {exc}"

    # ------------------------------------------------------------------------ process

    def start(self, resume: bool):
        if self.process is not None and self.process.running:
            self.error("a run is already going; stop it first")
            return
        try:
            ov = self.overrides(resume)
            runs.compose(ov)
        except runs.FormError as exc:
            self.error(str(exc))
            return
        self.error("")
        self.command.content = runs.command_line(ov)
        self.process = runs.start(ov)
        self.viewing = self.process.directory
        self.replay, self.replay_key = None, None
        self.status.text = f"running: {self.process.directory}"

    def stop(self):
        if self.process is not None and self.process.running:
            self.process.stop()
            self.status.text = f"stopped at iteration {runs.read_progress(self.process.directory)['iteration']}; " \
                               f"Resume continues from the last checkpoint"

    async def poll(self):
        names = runs.list_runs(self.outputs)
        if names != self.runs_select.options:  # a run started here or elsewhere wrote its config
            self.refresh_runs()
        d = self.viewing
        if d is None:
            return
        prog = runs.read_progress(d)
        self.chart.options["series"][0]["data"] = [[i + 1, v] for i, v in enumerate(prog["losses"])]
        self.chart.update()
        p = self.process
        if p is not None and p.directory == d:
            self.log.content = p.log_tail(1500)
            if p.running:
                self.status.text = f"running: iteration {prog['iteration']}" + (
                    f", loss {prog['losses'][-1]:.4g}" if prog["losses"] else "")
            elif not p.stopped_by_user:
                rc = p.returncode
                self.status.text = (f"finished: loss {prog['metrics']['loss']:.4g} after {prog['iteration']} "
                                    f"iterations" if rc == 0 and prog["done"] else f"failed (exit {rc}); see the log")
        elif prog["done"]:
            self.status.text = f"finished: loss {prog['metrics']['loss']:.4g} after {prog['iteration']} iterations"
        if not os.path.isfile(os.path.join(d, "config_resolved.yaml")):
            return  # a run just started: the CLI writes its config once every check has passed
        key = self._replay_key(d)
        running_here = p is not None and p.running and p.directory == d
        # While the run goes, its newest checkpoint is replayed at most every LIVE_REPLAY_S (a replay costs a
        # forward rollout); once it ends, its controls.pt at once.
        if key != self.replay_key and (not running_here or time.time() - self.replayed_at > LIVE_REPLAY_S):
            self.replayed_at = time.time()
            await self.load_frames()

    def _replay_key(self, d):
        stamps = []
        for name in ("controls.pt", "checkpoint_stage1.pt"):
            path = os.path.join(d, name)
            stamps.append(os.path.getmtime(path) if os.path.exists(path) else 0)
        return d, tuple(stamps)

    async def load_frames(self):
        from nicegui import run

        d = self.viewing
        if d is None:
            return
        key = self._replay_key(d)
        try:
            rp = await run.io_bound(views.replay, d)
        except Exception as exc:  # a run directory from elsewhere may be anything: report, keep serving
            self.error(f"cannot replay {os.path.basename(d)}: {type(exc).__name__}: {exc}")
            self.replay_key = key
            return
        self.replay, self.replay_key = rp, key
        self.slider.props(f"max={len(rp) - 1}")
        self.slider.value = len(rp) - 1
        self.show_frame()

    def show_frame(self):
        if self.replay is None:
            return
        i = int(self.slider.value or 0)
        rgb = self.replay.frame(i, self.mode.value, self.overlay.value)
        self.frame.set_source(views.data_url(rgb))
        self.frame_label.text = f"step {self.replay.steps[min(i, len(self.replay) - 1)]} of " \
                                f"{self.replay.steps[-1]} ({self.replay.source})"
        self._current_rgb = rgb

    def refresh_runs(self):
        names = runs.list_runs(self.outputs)
        for w in (self.runs_select, *self.cmp_select):
            w.options = names
            w.update()

    async def open_run(self):
        name = self.runs_select.value
        d = runs.safe_path(self.outputs, str(name or ""), "config_resolved.yaml")
        if d is None:
            self.error("pick an earlier run first")
            return
        self.viewing = os.path.dirname(d)
        self.replay_key = None
        await self.poll()

    async def download(self, kind: str):
        """One download of the run in the viewer, in the rendering and overlay shown (see downloads.py): the current
        frame as PNG, or the whole replay as GIF, MP4, a zip of PNG frames or a zip of point clouds. Works alike for
        a finished, a running and a stopped run: all three have a replay."""
        from nicegui import run, ui

        rp = self.replay
        if self.viewing is None or rp is None:
            self.error("no run to download from yet: start one or open an earlier run")
            return
        name = os.path.basename(self.viewing)
        if kind == "png":
            ui.download.content(views.png_bytes(self._current_rgb), f"{name}_frame.png", "image/png")
            return
        mode, overlay = self.mode.value, bool(self.overlay.value)
        ui.notify(f"preparing the {kind} of {name} ({len(rp)} frames, {rp.source})")
        try:
            filename, data = await run.io_bound(downloads.make, kind, rp, name, mode, overlay, rp.fps)
        except Exception as exc:  # no MP4 writer, a disk error, a run directory from elsewhere: say so, keep serving
            self.error(f"{kind} download: {type(exc).__name__}: {exc}")
            return
        with self.root:
            ui.download.content(data, filename, downloads.MEDIA_TYPES[kind])

    # ------------------------------------------------------------------------ compare

    def _compare_view(self):
        from nicegui import ui

        ui.separator().classes("my-2")
        ui.label("compare two runs: the same time, rendering and overlay").classes("text-sm font-bold")
        with ui.row().classes("items-center gap-2"):
            names = runs.list_runs(self.outputs)
            self.cmp_select = [ui.select(names, label=f"run {side}").classes("w-56").props(
                f"data-testid=compare-{side.lower()}") for side in ("A", "B")]
            ui.button("compare", on_click=self.compare).props("dense outline data-testid=compare")
        self.cmp_replays: list = []
        self.cmp_names: list = []
        self.cmp_frames, self.cmp_labels = [], []
        with ui.row().classes("gap-4 no-wrap"):
            for side in ("A", "B"):
                with ui.column().classes("items-center gap-0"):
                    self.cmp_labels.append(ui.label(f"run {side}").classes("text-xs"))
                    # A plain <img> rather than ui.image (Quasar's QImg wraps its own): the element's src is the
                    # picture shown, which the browser tests read.
                    self.cmp_frames.append(ui.element("img").classes("w-[320px] h-[320px]").style(
                        "image-rendering:pixelated").props(
                        f"data-testid=compare-frame-{side.lower()}"))
        with ui.row().classes("items-center gap-2"):
            self.cmp_slider = ui.slider(min=0, max=1, step=0.001, value=0, on_change=lambda _: self.show_compare()) \
                .classes("w-[560px]").props("data-testid=compare-scrub")
            self.cmp_time = ui.label("t = –").classes("text-xs").props("data-testid=compare-time")
        self.cmp_table = ui.table(
            columns=[{"name": "side", "label": "", "field": "side"}] +
                    [{"name": k, "label": h, "field": k} for k, h in compare.COLUMNS],
            rows=[], row_key="side").props("dense flat wrap-cells data-testid=compare-table").classes("w-[760px]")

    async def compare(self):
        from nicegui import run

        dirs = [compare.run_directory(self.outputs, w.value) for w in self.cmp_select]
        if None in dirs:
            self.error("compare: pick two earlier runs (run A and run B) from the outputs folder")
            return
        replays = []
        for d in dirs:
            try:
                replays.append(await run.io_bound(views.replay, d))
            except Exception as exc:  # a run directory from elsewhere may be anything: report, keep serving
                self.error(f"compare: cannot replay {os.path.basename(d)}: {type(exc).__name__}: {exc}")
                return
        self.error("")
        self.cmp_replays, self.cmp_names = replays, [os.path.basename(d) for d in dirs]
        T = compare.shared_duration(replays)
        self.cmp_slider.props(f"max={T if T > 0 else 1} step={T / 200 if T > 0 else 0.01}")
        self.cmp_slider.value = T
        rows = compare.table_rows([compare.summary(d) for d in dirs])
        for side, row in zip(("A", "B"), rows):
            row["side"] = side
        self.cmp_table.rows = rows
        self.cmp_table.update()
        self.show_compare()

    def show_compare(self):
        if not self.cmp_replays:
            return
        t = float(self.cmp_slider.value or 0.0)
        self.cmp_time.text = f"t = {t:.4f} s of simulated time"
        for side, name, rp, img, label in zip(("A", "B"), self.cmp_names, self.cmp_replays, self.cmp_frames,
                                              self.cmp_labels):
            i = rp.index_at(t)
            img.props["src"] = views.data_url(rp.frame(i, self.mode.value, self.overlay.value))
            img.update()
            label.text = f"run {side}, {name}: step {rp.steps[i]} of {rp.steps[-1]} ({rp.source})"

    # ------------------------------------------------------------------------ viewer

    def _viewer(self):
        from nicegui import ui

        with ui.row().classes("items-center gap-4"):
            self.mode = ui.toggle(list(views.MODES), value="mass",
                                  on_change=lambda _: (self.show_frame(), self.refresh_preview(),
                                                       self.show_compare())).props(
                "data-testid=mode")
            self.overlay = ui.checkbox("target overlay", value=True,
                                       on_change=lambda _: (self.show_frame(), self.show_compare()))
        with ui.row().classes("gap-4 no-wrap"):
            with ui.column().classes("items-center gap-0"):
                ui.label("set-up: initial body, target outline").classes("text-xs")
                self.preview = ui.image().classes("w-[320px] h-[320px]").props("data-testid=preview no-transition")
            with ui.column().classes("items-center gap-0"):
                self.frame_label = ui.label("frames of the run appear here").classes("text-xs")
                self.frame = ui.image().classes("w-[320px] h-[320px]").props("data-testid=frame no-transition")
                self.slider = ui.slider(min=0, max=1, value=0, on_change=lambda _: self.show_frame()).classes(
                    "w-[320px]").props("data-testid=scrub")
        with ui.row().classes("gap-2 items-center"):
            ui.label("download (as shown):").classes("text-xs")
            for kind, text in (("gif", "GIF"), ("mp4", "MP4"), ("png", "PNG frame"), ("frames", "PNG frames"),
                               ("points", "point clouds")):
                ui.button(text, on_click=lambda _, k=kind: self.download(k)).props(
                    f"dense outline icon=download data-testid=dl-{kind}")
        self.chart = ui.echart({
            "animation": False, "grid": {"left": 60, "right": 20, "top": 30, "bottom": 30},
            "title": {"text": "loss per iteration", "textStyle": {"fontSize": 12}},
            "xAxis": {"type": "value", "name": "iteration", "minInterval": 1},
            "yAxis": {"type": "log", "name": "loss"},
            "series": [{"type": "line", "data": [], "showSymbol": True}],
        }).classes("w-[660px] h-56").props("data-testid=loss-chart")
        self._compare_view()


# ---------------------------------------------------------------------------------------------------- Playground


class PlaygroundPanel:
    """One client's playground: a Playground simulation, a canvas the browser draws on, sliders and buttons.

    The pointer does what the tool says: "pull" holds a gravity well at it, "draw" paints a blob of the chosen
    material along a press-and-drag (added on release), "drop" puts the chosen built-in shape at a click."""

    TOOLS = ("pull", "draw", "drop")

    def __init__(self):
        from nicegui import ui

        self.pg = pgmod.Playground()
        self.paused = False
        self.visible = False
        self.alive = True
        self.energy = False
        self.task = None
        self.tool = "pull"
        self.stroke: list = []
        self.new_material = "elastic"
        self.drop_name = "disk"
        self.brush = pgmod.DEFAULT_BRUSH
        p = self.pg.params
        with ui.row().classes("no-wrap items-start gap-4"):
            with ui.column().classes("gap-1"):
                self.canvas = ui.element("canvas").props(f"width={CANVAS_PX} height={CANVAS_PX}").style(
                    f"width:{CANVAS_PX}px;height:{CANVAS_PX}px;border:1px solid #888;touch-action:none;"
                    f"cursor:crosshair")
                self.canvas.props("data-testid=playground")
                args = ["offsetX", "offsetY", "buttons"]
                self.canvas.on("pointerdown", lambda e: self.pointer(e, down=True), args)
                self.canvas.on("pointermove", lambda e: self.pointer(e, down=False), args, throttle=0.02)
                for ev in ("pointerup", "pointerleave", "pointercancel"):
                    self.canvas.on(ev, self.release, [])
                with ui.row().classes("items-center gap-2"):
                    ui.label("pointer:").classes("text-xs")
                    self.tool_toggle = ui.toggle(list(self.TOOLS), value="pull", on_change=lambda e: self.set_tool(
                        e.value)).props("dense data-testid=pg-tool")
                    ui.select(list(pgmod.MATERIALS), value="elastic", label="new body",
                              on_change=lambda e: setattr(self, "new_material", e.value)).classes("w-28").props(
                        "dense data-testid=pg-new-material")
                    ui.select(list(pgmod.DROP_SHAPES), value="disk", label="drop shape",
                              on_change=lambda e: setattr(self, "drop_name", e.value)).classes("w-28").props(
                        "dense data-testid=pg-drop-shape")
                with ui.row().classes("items-center gap-2 w-full"):
                    ui.label("brush radius").classes("text-xs")
                    ui.slider(min=pgmod.BRUSH_RADIUS[0], max=pgmod.BRUSH_RADIUS[1], step=0.005, value=self.brush,
                              on_change=lambda e: self.set_brush(e.value)).props(
                        "dense label data-testid=pg-brush").classes("w-64")
                self.pg_message = ui.label("").classes("text-sm").props("data-testid=pg-message")
            with ui.column().classes("w-80 gap-1"):
                ui.label("pull: press and hold on the box, a gravity well pulls the bodies to the pointer").classes(
                    "text-xs")
                self._slider("well", "well strength (units/s²)", 0, 300, 5, p.well)
                self._slider("E", "Young's modulus E", 50, 5000, 50, p.E)
                self._slider("nu", "Poisson ratio ν", 0.0, 0.45, 0.01, p.nu)
                self._slider("gravity", "gravity (units/s², down)", -50, 100, 1, p.gravity)
                self._slider("dt", "dt (s)", 5e-5, 1.5e-3, 5e-5, p.dt)
                self._slider("substeps", "substeps per frame", 1, 30, 1, p.substeps)
                self.dt_label = ui.label("").classes("text-xs").props("data-testid=dt-guard")
                self.body_selects = []
                for b, (kind, _) in enumerate(pgmod.BODIES):
                    self.body_selects.append(ui.select(list(pgmod.MATERIALS), value=kind, label=f"body {b + 1}",
                                                       on_change=lambda e, b=b: self.material(b, e.value)).classes(
                        "w-40").props("dense"))
                with ui.row().classes("gap-2"):
                    self.pause_btn = ui.button("pause", on_click=self.toggle_pause).props("dense data-testid=pause")
                    ui.button("step", on_click=self.step).props("dense outline data-testid=step")
                    ui.button("reset", on_click=self.reset).props("dense outline data-testid=reset")
                ui.checkbox("elastic-energy density", on_change=lambda e: setattr(self, "energy", e.value))
                self.stats = ui.label("").classes("text-xs").props("data-testid=pg-stats")
                ui.html('<div class="text-xs">browser: <span id="mpm-fps">–</span> frames/s</div>')
        ui.timer(0.5, self.update_stats)

    def _slider(self, key, label, lo, hi, step, value):
        from nicegui import ui

        ui.label(label).classes("text-xs")
        ui.slider(min=lo, max=hi, step=step, value=value, on_change=lambda e: self.param(key, e.value)).props(
            f"label-always dense data-testid=slider-{key}").classes("mt-6")

    def param(self, key, value):
        from nicegui import ui

        try:
            self.pg.set_params(**{key: value})
        except ValueError as exc:
            ui.notify(str(exc), type="negative")

    def material(self, body, kind):
        self.pg.set_material(body, kind)

    def say(self, text: str, bad: bool = False):
        from nicegui import ui

        self.pg_message.text = text
        self.pg_message.classes(replace="text-sm " + ("text-red-700" if bad else "text-green-800"))
        if bad:
            ui.notify(text, type="negative")

    def _tool_js(self):
        from nicegui import ui

        ui.run_javascript(f"mpmStudio.setTool('{self.canvas.html_id}','{self.tool}',"
                          f"{self.brush * CANVAS_PX:.2f})")

    def set_tool(self, tool):
        if tool in self.TOOLS:
            self.tool, self.stroke = tool, []
            self.pg.well = None
            self._tool_js()

    def set_brush(self, radius):
        try:
            r = float(radius)
        except (TypeError, ValueError):
            return
        if pgmod.BRUSH_RADIUS[0] <= r <= pgmod.BRUSH_RADIUS[1]:
            self.brush = r
            self._tool_js()

    @staticmethod
    def _world(a) -> Optional[tuple]:
        """The pointer in world units (y up), or None when the event's numbers are not finite numbers."""
        try:
            x, y = float(a["offsetX"]) / CANVAS_PX, 1.0 - float(a["offsetY"]) / CANVAS_PX
        except (KeyError, TypeError, ValueError):
            return None
        return (x, y) if (x == x and y == y and abs(x) < 1e6 and abs(y) < 1e6) else None

    async def pointer(self, e, down: bool):
        a = e.args if isinstance(e.args, dict) else {}
        at = self._world(a)
        pressed = bool(a.get("buttons"))
        if self.tool == "pull":
            self.pg.well = at if pressed else None
        elif self.tool == "draw":
            if at is not None and (down or (pressed and self.stroke)):
                if down:
                    self.stroke = []
                if len(self.stroke) < 10 * pgmod.MAX_STROKE_POINTS:
                    self.stroke.append(at)
        elif self.tool == "drop" and down and at is not None:
            name = self.drop_name
            await self.add(lambda kind: self.pg.drop_body(kind, name, at), f"a {name}")

    async def release(self, _=None):
        self.pg.well = None
        if self.tool == "draw" and self.stroke:
            points, self.stroke = self.stroke, []
            radius = self.brush
            await self.add(lambda kind: self.pg.add_body(kind, pgmod.stroke_shape(points, radius)), "a drawn blob")

    async def add(self, add_body, what: str):
        """``add_body(material)`` off the event loop (it waits for the frame being computed); refusals go on the
        page."""
        kind = self.new_material
        try:
            n = await asyncio.to_thread(add_body, kind)
        except ValueError as exc:
            self.say(f"refused: {exc}", bad=True)
            return
        self.say(f"added {what} of {kind}: {n:,} particles, {self.pg.n:,} of {pgmod.PARTICLE_BUDGET:,} in the "
                 f"scene")

    def toggle_pause(self):
        self.paused = not self.paused
        self.pause_btn.text = "run" if self.paused else "pause"

    def step(self):
        self.pg.advance()
        self.draw()

    def reset(self):
        """The default scene: the three bodies in their default materials; drawn and dropped bodies go."""
        self.pg.reset()
        for select, (kind, _) in zip(self.body_selects, pgmod.BODIES):
            select.value = kind
        self.say("")
        self.draw()

    def set_visible(self, v: bool):
        self.visible = v
        if v:
            self._tool_js()

    def update_stats(self):
        p = self.pg.params
        stable = self.pg.stable_dt()
        ok = p.dt <= stable
        self.dt_label.text = (f"stable dt (Simulator.stable_dt, CFL 0.5): {stable:.2e} s — dt {p.dt:.2e} is "
                              f"{'within' if ok else 'ABOVE'} it")
        self.dt_label.classes(replace="text-xs " + ("text-green-800" if ok else "text-red-700 font-bold"))
        cx, cy = self.pg.center_of_mass()
        self.stats.text = (f"{self.pg.n} particles (budget {pgmod.PARTICLE_BUDGET:,}) in {len(self.pg.body_kind)} "
                           f"bodies, {p.substeps} substeps/frame, {self.pg.step_time_s * 1e3:.1f} ms per frame on the "
                           f"server, step {self.pg.steps}, centre of mass ({cx:.3f}, {cy:.3f})")

    def draw(self):
        from nicegui import ui

        f = self.pg.frame(self.energy)
        ui.run_javascript(f"mpmStudio.draw('{self.canvas.html_id}','{base64.b64encode(f['xy']).decode()}',"
                          f"'{base64.b64encode(f['color']).decode()}')")

    def start(self):
        from nicegui import background_tasks

        self.task = background_tasks.create(self.loop(), name="playground")

    def close(self):
        self.alive = False

    async def loop(self):
        period = 1.0 / TARGET_FPS
        client = self.canvas.client
        while self.alive:
            t0 = time.perf_counter()
            # A tab whose connection dropped (closed, or waiting to reconnect) computes no frames until it is back.
            running = self.visible and client.has_socket_connection
            if running and not self.paused:
                try:
                    await asyncio.to_thread(self.pg.advance)
                except Exception as exc:  # never let the loop die: say so on the page and pause until a reset
                    if not self.alive:
                        break
                    with self.canvas:
                        self.paused = True
                        self.pause_btn.text = "run"
                        self.say(f"the simulation stopped: {type(exc).__name__}: {exc}; press reset", bad=True)
                    continue
                if not self.alive:
                    break
                try:
                    with self.canvas:
                        self.draw()
                except Exception:
                    if not self.alive or self.canvas.client.is_deleted:  # the client went away between frames
                        break
                    # Anything else must not stop this tab's frames for good: say it in the server's log, go on.
                    traceback.print_exc()
            elapsed = time.perf_counter() - t0
            await asyncio.sleep(max(0.002, period - elapsed) if running else 0.1)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="mpmtorch-studio", description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument("--outputs", default="outputs", help="folder of run directories (default ./outputs)")
    parser.add_argument("--uploads", default=None, help="folder for uploaded PNGs (default <outputs>/.studio_uploads)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the server (the playground)")
    args = parser.parse_args(argv)
    import torch
    from nicegui import ui

    torch.set_num_threads(max(1, args.threads))
    build_app(args.outputs, args.uploads)
    print(f"mpmtorch-studio: http://{args.host}:{args.port}  (outputs in {os.path.abspath(args.outputs)})",
          flush=True)
    ui.run(host=args.host, port=args.port, title="mpmtorch studio", reload=False, show=False,
           show_welcome_message=False, reconnect_timeout=RECONNECT_TIMEOUT_S)


if __name__ in {"__main__", "__mp_main__"}:
    main()
