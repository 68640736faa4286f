"""Run the reliability cases (issue #16) and write docs/reliability.md: bad inputs and how each is answered, faults
injected (real processes killed with SIGKILL at their write points) and what survived.

    PYTHONPATH=. python3 scripts/reliability_table.py        # writes docs/reliability.md (minutes on 2 cores)
    PYTHONPATH=. python3 scripts/reliability_table.py --out FILE

From the repository root, with this checkout's mpmtorch importable (PYTHONPATH=. or an install of it); the
processes it starts import the same package. tests/test_reliability.py checks the same
behaviours; this script tabulates them.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zipfile

import numpy as np
import torch
from hydra import compose, initialize_config_dir

import mpmtorch
from mpmtorch.app import build
from mpmtorch.app.config import register_configs
from mpmtorch.app.morph import run_morph
from mpmtorch.app.outputs import load_controls
from mpmtorch.app.simulate import run_simulate
from mpmtorch.control.checkpoint import content_digest, load_checkpoint
from mpmtorch.control.losses import GridMassLoss
from mpmtorch.physics.grid import Grid
from mpmtorch.physics.particles import Particles
from mpmtorch.physics.simulator import Simulator
from mpmtorch.physics.stability import cfl_dt
from mpmtorch.shapes import primitives as shp
from mpmtorch.shapes.pointcloud_io import load_particles, save_particles

CONFIG_DIR = os.path.abspath(os.path.join(os.path.dirname(build.__file__), "..", "configs"))
ROOT = os.path.abspath(os.path.join(os.path.dirname(mpmtorch.__file__), ".."))
sys.path.insert(0, os.path.join(ROOT, "tests"))
from reliability_probes import HOLD_LOCK, KILL_AT_WRITE, TINY  # noqa: E402  (the tests' very faults)
# Exceptions that are answers (a refusal with a message); anything else is a crash.
ANSWERS = (ValueError, FileNotFoundError)


def _compose(overrides, name="morph"):
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose(config_name=name, overrides=overrides)


def _tiny(over):
    keys = {o.lstrip("+").split("=")[0] for o in over}
    return [t for t in TINY if t.split("=")[0] not in keys] + list(over)


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env["OMP_NUM_THREADS"] = "1"
    return env


def _answer(fn):
    """(kind, text): 'refused' with the message, 'ran' with a summary, or 'crash' with the exception."""
    from hydra.errors import ConfigCompositionException, InstantiationException

    try:
        result = fn()
    except (ConfigCompositionException, InstantiationException) as exc:
        # Hydra's message spans lines (the override, then the cause): shown as one.
        cause = f" ({exc.__cause__})" if exc.__cause__ is not None else ""
        return "refused", " / ".join(line.strip() for line in f"{exc}{cause}".splitlines() if line.strip())
    except ANSWERS as exc:
        return "refused", str(exc)
    except Exception as exc:  # a crash: not an answer
        return "crash", f"{type(exc).__name__}: {exc}"
    return "ran", result if isinstance(result, str) else "ran, exit 0"


def _clear(kind: str, text: str) -> bool:
    digits = any(len(w) > 20 and w.strip("0123456789,.") == "" for w in text.split())
    return kind != "crash" and "\n" not in text.strip() and not digits and "Traceback" not in text


def _morph_result(over):
    def run():
        out = tempfile.mkdtemp(prefix="rel-")
        try:
            m = run_morph(_compose(_tiny(over)), os.path.join(out, "run"))
            return f"loss {m['initial_loss']:.3g} -> {m['loss']:.3g}, converged {m['converged']}, exit 0"
        finally:
            shutil.rmtree(out, ignore_errors=True)
    return run


# ------------------------------------------------------------------------------------------------------- cases

CONFIG_CASES = [
    "material.E=0", "material.E=-1", "material.E=1e-300", "material.E=1e300", "material.nu=0.5", "material.nu=-1",
    "scene.density=1e-300", "scene.density=0", "scene.velocity=[1e300,0]", "scene.ppc=1e-300", "scene.jitter=2",
    "sim.n_cells=3", "sim.n_cells=" + "1" * 40, "sim.steps=0", "sim.steps=" + "1" * 40, "sim.steps=many",
    "sim.dt=-1", "sim.dt=1.0", "sim.cfl=0", "sim.cfl=1e-300", "sim.order=4", "sim.backend=gpu", "sim.threads=0",
    "sim.walls=rubber", "sim.out_of_domain=wrap", "+optim.lrr=1", "+sim.stepz=5", "optim.lrr=1", "optim.step_size=-1",
    "optim.max_trials=0", "optim.max_iterations=-1", "optim=adam optim.lr=0", "control.stride=0", "control.mode=twist",
    "scene=image", "chain=2 chain_targets=[{inner_ratioo:0.3}]", "chain=0", "target.region.center=[0.97,0.5]",
    "target.region.size=[1e9,1e9]", "target.region.size=[1e-9,1e-9]", "loss.grid_mass.weight=0",
    "init_from=/nonexistent", "resume=true overwrite=true",
]


def config_rows():
    rows = []
    for case in CONFIG_CASES:
        kind, text = _answer(_morph_result(case.split()))
        rows.append(("config", f"`{case}`", kind, text))
    return rows


def _particles(n, E=100.0):
    x = torch.rand(n, 2, dtype=torch.float64) * 0.4 + 0.3
    return Particles.uniform(x, density=1.0, vol_per_particle=1e-3, E=E, nu=0.3)


def library_rows():
    sim = Simulator(Grid.square(16), dt=1e-3)
    tiny = torch.full((4,), 1e-300, dtype=torch.float64)
    cases = [
        ("Simulator.rollout with E = 0 (a stress-free body)", lambda: sim.rollout(_particles(10, 0.0), 1) and
         "a stress-free body, as documented"),
        ("Simulator.rollout with E = -1", lambda: sim.rollout(_particles(10, -1.0), 1)),
        ("Simulator.rollout with E = nan", lambda: sim.rollout(_particles(10, float("nan")), 1)),
        ("Simulator.rollout with N = 0", lambda: sim.rollout(_particles(0), 1)),
        ("Simulator.stable_dt with N = 0", lambda: sim.stable_dt(_particles(0))),
        ("mpmtorch.cfl_dt of empty tensors", lambda: cfl_dt(torch.zeros(0), torch.zeros(0), torch.zeros(0), 0.1)),
        ("GridMassLoss with masses of 1e-300", lambda: GridMassLoss(torch.full((4, 2), 0.5, dtype=torch.float64),
                                                                   tiny, Grid.square(16), tiny)),
    ]
    return [("library", name, *_answer(fn)) for name, fn in cases]


def _npz_claiming_rows(path, rows):
    arrays = {"mpmtorch_format": np.array("particles"), "version": np.array(1, dtype=np.int64)}
    n = 5
    for k, shape in {"x": (n, 2), "v": (n, 2), "F": (n, 2, 2), "C": (n, 2, 2), "mass": (n,), "vol": (n,), "E": (n,),
                     "nu": (n,)}.items():
        arrays[k] = np.ones(shape)
    arrays["material"] = np.zeros(n, np.int64)
    with zipfile.ZipFile(path, "w") as z:
        for k, a in arrays.items():
            buf = io.BytesIO()
            if k == "x":
                np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False,
                                                           "shape": (rows, 2)})
                buf.write(a.tobytes())
            else:
                np.lib.format.write_array(buf, a)
            z.writestr(k + ".npy", buf.getvalue())


def file_rows(work, reference):
    rows = []
    ck = os.path.join(reference, "checkpoint_stage1.pt")
    original = torch.load(ck, weights_only=True)
    fp = original["fingerprint"]
    raw = open(ck, "rb").read()

    def with_bytes(data: bytes):
        path = os.path.join(work, "ck.pt")
        open(path, "wb").write(data)
        return lambda: load_checkpoint(path, fp) and "loaded"

    xored = bytearray(raw)
    for i in range(len(raw) // 2, len(raw) // 2 + 200):
        xored[i] ^= 0xA5
    rows.append(("checkpoint", "200 XOR-ed bytes", *_answer(with_bytes(bytes(xored)))))
    refused = same = wrong = 0
    positions = range(0, len(raw), max(1, len(raw) // 200))
    for i in positions:
        flipped = bytearray(raw)
        flipped[i] ^= 0x01
        path = os.path.join(work, "flip.pt")
        open(path, "wb").write(bytes(flipped))
        try:
            data = load_checkpoint(path, fp)
        except ValueError:
            refused += 1
            continue
        if content_digest(data) == original["sha256"]:
            same += 1
        else:
            wrong += 1
    rows.append(("checkpoint", f"one flipped byte, at {len(positions)} positions", "refused" if not wrong else "crash",
                 f"{refused} refused (checksum or unreadable), {same} loaded the same content (a byte no field "
                 f"depends on), {wrong} loaded other content"))
    rows.append(("checkpoint", "truncated to 50 bytes", *_answer(with_bytes(raw[:50]))))
    rows.append(("checkpoint", "random bytes", *_answer(with_bytes(os.urandom(4000)))))

    def crafted(edit, digest=True):
        data = torch.load(ck, weights_only=True)
        edit(data)
        if digest:
            data["sha256"] = content_digest(data)
        path = os.path.join(work, "crafted.pt")
        torch.save(data, path)
        return lambda: load_checkpoint(path, fp) and "loaded"

    edits = [
        ("solver.iteration = -5 (checksum recomputed)", lambda d: d["solver"].update(iteration=-5), True),
        ("solver.iteration = 'x'", lambda d: d["solver"].update(iteration="x"), True),
        ("solver.history = [{'bogus': 1}]", lambda d: d["solver"].update(history=[{"bogus": 1}]), True),
        ("a control step key 'abc'", lambda d: d["controls"]["controls"]["F"]["controls"].update(
            abc=torch.zeros(3, 2, 2)), True),
        ("controls = [1, 2, 3]", lambda d: d.update(controls=[1, 2, 3]), True),
        ("a control of NaN", lambda d: d["controls"]["controls"]["F"]["controls"][0].fill_(float("nan")), True),
        ("format version 7", lambda d: d.update(version=7), True),
        ("solver.iteration edited, checksum not", lambda d: d["solver"].update(iteration=1), False),
    ]
    for name, edit, digest in edits:
        rows.append(("checkpoint", name, *_answer(crafted(edit, digest))))

    def controls_file(payload, digest=True):
        path = os.path.join(work, "controls.pt")
        if digest:
            payload["sha256"] = content_digest(payload)
        torch.save(payload, path)
        return lambda: load_controls(path) and "loaded"

    ctl = [
        ("controls = [1, 2, 3]", {"format": "mpmtorch-controls", "version": 3, "controls": [1, 2, 3]}),
        ("a control step key 'abc'", {"format": "mpmtorch-controls", "version": 3, "controls": {
            "kind": "F", "mode": "add", "controls": {"abc": torch.zeros(2, 2, 2)}}}),
        ("an unversioned file with controls = [1, 2, 3]", {"mode": "add", "controls": [1, 2, 3]}),
        ("a control of inf", {"format": "mpmtorch-controls", "version": 3, "controls": {
            "kind": "F", "mode": "add", "controls": {0: torch.full((2, 2, 2), float("inf"))}}}),
    ]
    for name, payload in ctl:
        rows.append(("controls.pt", name, *_answer(controls_file(payload, "format" in payload))))
    raw_ctl = open(os.path.join(reference, "controls.pt"), "rb").read()
    flip_ctl = bytearray(raw_ctl)
    flip_ctl[len(raw_ctl) - 300] ^= 0x01
    path = os.path.join(work, "flipped_controls.pt")
    open(path, "wb").write(bytes(flip_ctl))
    rows.append(("controls.pt", "one flipped byte in the tensor data", *_answer(lambda: load_controls(path) and
                                                                             "loaded")))

    huge = os.path.join(work, "huge.npz")
    _npz_claiming_rows(huge, 10**12)
    rows.append(("particle npz", "x.npy header claiming 1e12 rows", *_answer(lambda: load_particles(huge))))
    body = shp.sample_particles(shp.disk((0.5, 0.5), 0.3), 1 / 16, ppc=2)
    empty = os.path.join(work, "empty.npz")
    save_particles(empty, Particles(x=body.x[:0], mass=body.mass[:0], vol=body.vol[:0], E=body.E[:0],
                                    nu=body.nu[:0], material=body.material[:0]))
    body.v = torch.zeros(body.n, 2, dtype=body.x.dtype)
    body.v[3, 0] = float("inf")
    fast = os.path.join(work, "fast.npz")
    save_particles(fast, body)
    truncated = os.path.join(work, "truncated.npz")
    open(truncated, "wb").write(open(fast, "rb").read()[:300])
    outside = os.path.join(work, "outside.npz")
    body.v = None
    body.x[0, 0] = 1.5
    save_particles(outside, body)
    for name, path in (("a body of N = 0 (scene=file)", empty), ("a body with v = inf (scene=file)", fast),
                       ("a truncated npz (scene=file)", truncated), ("a body outside the domain (scene=file)", outside),
                       ("a body file that does not exist (scene=file)", os.path.join(work, "none.npz"))):
        rows.append(("particle npz", name, *_answer(_morph_result(["scene=file", f"scene.body.path={path}",
                                                                   "target=disk"]))))
    return rows


def _snapshot(d):
    out = {}
    for base, _, files in os.walk(d):
        for f in files:
            if f != ".mpmtorch.lock":
                p = os.path.join(base, f)
                out[os.path.relpath(p, d)] = open(p, "rb").read()
    return out


def rundir_rows(work, reference):
    rows = []

    def copy(name):
        out = os.path.join(work, name)
        shutil.copytree(reference, out)
        return out

    def unchanged(out, fn):
        before = _snapshot(out)
        kind, text = _answer(fn)
        same = _snapshot(out) == before
        return kind, text + ("" if same else " [BUT THE RUN DIRECTORY CHANGED]")

    out = copy("plain")
    rows.append(("run directory", "a plain run into a finished run", *unchanged(
        out, lambda: run_morph(_compose(TINY), out))))
    out = copy("changed")
    rows.append(("run directory", "resume=true with material.E=50 optim.step_size=0.25", *unchanged(
        out, lambda: run_morph(_compose(TINY + ["resume=true", "material.E=50", "optim.step_size=0.25"]), out))))
    out = copy("neutral")
    rows.append(("run directory", "resume=true with only sim.threads, logging.* and run_name changed", *_answer(
        lambda: run_morph(_compose(TINY + ["resume=true", "sim.threads=2", "logging.progress=true",
                                           "run_name=x"]), out) and "resumed (accepted), exit 0")))
    sim_dir = os.path.join(work, "simulate")
    run_simulate(_compose(["sim.n_cells=16", "sim.steps=5", "logging=quiet"], name="simulate"), sim_dir)
    rows.append(("run directory", "resume=true on an mpmtorch-simulate run", *unchanged(
        sim_dir, lambda: run_morph(_compose(TINY + ["resume=true"]), sim_dir))))
    rows.append(("run directory", "resume=true on an empty directory", *_answer(
        lambda: run_morph(_compose(TINY + ["resume=true"]), os.path.join(work, "nothing")))))
    out = copy("corrupt")
    ck = os.path.join(out, "checkpoint_stage1.pt")
    raw = bytearray(open(ck, "rb").read())
    raw[len(raw) // 2] ^= 0xFF
    open(ck, "wb").write(bytes(raw))
    rows.append(("run directory", "resume=true with a corrupt checkpoint", *unchanged(
        out, lambda: run_morph(_compose(TINY + ["resume=true"]), out))))
    locked = os.path.join(work, "locked")
    holder = subprocess.Popen([sys.executable, "-c", HOLD_LOCK, locked], cwd=ROOT, env=_env(),
                              stdout=subprocess.PIPE, text=True)
    try:
        holder.stdout.readline()
        rows.append(("run directory", "a run into a directory another live process owns", *_answer(
            lambda: run_morph(_compose(TINY), locked))))
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    rows.append(("run directory", "the same, after that process was killed with SIGKILL", *_answer(
        lambda: run_morph(_compose(TINY), locked) and "stale lock recognised and taken over, exit 0")))
    return rows


def cli_rows(work):
    """Real processes: two runs with one run_name at the same moment; a failed run's exit status."""
    rows = []

    def start(args):
        return subprocess.Popen([sys.executable, "-m", "mpmtorch.app.morph", f"output_root={work}", *TINY, *args],
                                cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    procs = [start(["run_name=same", f"seed={s}"]) for s in (1, 2)]
    outs = [p.communicate() for p in procs]
    codes = [p.returncode for p in procs]
    loser = outs[codes.index(max(codes))][1].strip().splitlines()[-1] if max(codes) else "both exited 0"
    winner = codes.index(0) + 1 if 0 in codes else None
    resolved = open(os.path.join(work, "same", "config_resolved.yaml")).read()
    mixed = winner is None or f"seed: {winner}" not in resolved
    rows.append(("processes", "two mpmtorch-morph runs started together with one run_name",
                 "crash" if mixed or sorted(codes)[0] != 0 or sorted(codes)[1] == 0 else "refused",
                 f"exit codes {codes}; the other: {loser}; the files are seed {winner}'s alone"))
    hydra_before = _snapshot(os.path.join(work, "same", ".hydra"))
    p = start(["run_name=same", "seed=3"])
    _, err = p.communicate()
    same = _snapshot(os.path.join(work, "same", ".hydra")) == hydra_before
    rows.append(("processes", "a refused plain run: Hydra's .hydra/ files", "refused" if same else "crash",
                 f"exit {p.returncode}: {err.strip().splitlines()[-1]}; .hydra/ {'unchanged' if same else 'CHANGED'}"))
    p = start(["run_name=dt1", "sim.dt=1.0", "optim.max_iterations=1"])
    _, err = p.communicate()
    rows.append(("processes", "`sim.dt=1.0` through the console script", "refused" if p.returncode else "crash",
                 f"exit {p.returncode}: {err.strip().splitlines()[-1]}"))
    return rows


# ------------------------------------------------------------------------------------------------------- faults

KILL_POINTS = [("checkpoint_stage1.pt", 1), ("checkpoint_stage1.pt", 2), ("checkpoint_stage1.pt", 3),
               ("initial.npz", 1), ("controls.pt", 1), ("final.npz", 1), ("metrics.json", 1),
               ("metrics_stage1.json", 1), ("animation.gif", 1)]


def fault_rows(work, reference):
    ref_m = json.load(open(os.path.join(reference, "metrics.json")))
    ref_c = load_controls(os.path.join(reference, "controls.pt"))
    rows = []
    procs = {}
    for i, (name, nth) in enumerate(KILL_POINTS):
        procs[i] = subprocess.Popen([sys.executable, "-c", KILL_AT_WRITE, name, str(nth),
                                     f"output_root={work}", f"run_name=kill{i}", *TINY], cwd=ROOT, env=_env(),
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if len(procs) % 3 == 0:  # a few at a time on a small machine
            for p in list(procs.values())[-3:]:
                p.communicate()
    for p in procs.values():
        p.communicate()
    for i, (name, nth) in enumerate(KILL_POINTS):
        out = os.path.join(work, f"kill{i}")
        killed = procs[i].returncode == -signal.SIGKILL
        temps = [f for f in os.listdir(out) if f.startswith(".tmp-") or (f.startswith(".") and f.endswith(".tmp"))]
        how = "resume=true"
        try:
            run_morph(_compose(TINY + ["resume=true"]), out)
        except ValueError as exc:
            if "nothing to resume" not in str(exc):
                rows.append((f"SIGKILL at write {nth} of {name}", "crash", f"resume refused: {exc}"))
                continue
            how = "resume refused (nothing to resume), a plain run"
            run_morph(_compose(TINY), out)
        m = json.load(open(os.path.join(out, "metrics.json")))
        c = load_controls(os.path.join(out, "controls.pt"))
        identical = c.steps == ref_c.steps and all(torch.equal(u, w) for u, w in zip(c.parameters(),
                                                                                    ref_c.parameters()))
        same_metrics = all(m[k] == ref_m[k] for k in ("loss", "iterations", "initial_loss", "converged"))
        left = [f for f in os.listdir(out) if f.startswith(".tmp-") or (f.startswith(".") and f.endswith(".tmp"))]
        ok = killed and identical and same_metrics and not left
        rows.append((f"SIGKILL at write {nth} of {name}", "survived" if ok else "crash",
                     f"{'killed' if killed else 'NOT killed'} (left {len(temps)} temporary file(s)); {how}: controls "
                     f"{'bit-identical' if identical else 'DIFFER'}, loss/iterations/initial_loss "
                     f"{'identical' if same_metrics else 'DIFFER'}, temporaries {'removed' if not left else left}"))
    return rows


# ------------------------------------------------------------------------------------------------------- table


def _cell(text: str, limit: int = 330) -> str:
    text = " ".join(str(text).split())
    text = text if len(text) <= limit else text[:limit - 3] + "..."
    return text.replace("|", "\\|")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "reliability.md"))
    args = ap.parse_args()
    register_configs()
    torch.manual_seed(0)
    t0 = time.time()
    work = tempfile.mkdtemp(prefix="mpmtorch-reliability-")
    try:
        reference = os.path.join(work, "reference")
        run_morph(_compose(TINY), reference)
        inputs = config_rows() + library_rows() + file_rows(work, reference) + rundir_rows(work, reference) + \
            cli_rows(work)
        faults = fault_rows(work, reference)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    clear = sum(_clear(k, t) for _, _, k, t in inputs)
    ran = sum(k == "ran" for _, _, k, _ in inputs)
    survived = sum(k == "survived" for _, k, _ in faults)
    lines = [
        "# Reliability: bad inputs and injected faults",
        "",
        "Written by `PYTHONPATH=. python3 scripts/reliability_table.py` (it runs every case below; tests/test_reliability.py "
        "checks the same behaviours). Tiny problem: 16 cells, 20 steps, 2 control steps, 2 iterations, 1 thread; "
        f"torch {torch.__version__}, {time.strftime('%Y-%m-%d', time.gmtime())}, {time.time() - t0:.0f} s.",
        "",
        f"**Bad inputs: {len(inputs)} tried; {clear} answered clearly (a one-line refusal naming the key, file or "
        f"field, or a run that is valid at that extreme: {ran}); {len(inputs) - clear} not.** "
        f"**Faults: {len(faults)} real processes killed with SIGKILL at a write point; {survived} resumed to the "
        f"uninterrupted run's result bit for bit.**",
        "",
        "A refusal writes nothing into an existing run directory (the app checks everything before its first "
        "write; Hydra's own `.hydra/` output is off and the app writes it after the checks). A run directory is "
        "owned by one process (`fcntl.flock` on `.mpmtorch.lock`, owner pid, host, start time and command written "
        "in it); the kernel releases the lock of a killed process, and the next run says whose it took over.",
        "",
        "## Bad inputs",
        "",
        "| # | where | input | answer | clear |",
        "|---|---|---|---|---|",
    ]
    for i, (where, what, kind, text) in enumerate(inputs, 1):
        lines.append(f"| {i} | {where} | {_cell(what, 80)} | {kind}: {_cell(text)} | "
                     f"{'yes' if _clear(kind, text) else '**no**'} |")
    lines += ["", "## Faults injected", "",
              "Each run is a real `mpmtorch-morph` process that kills itself with SIGKILL at the n-th rename onto the "
              "named file: the temporary file is written and flushed, the rename never happens. Then the same "
              "command with resume=true (in this process); the reference is the same run uninterrupted.", "",
              "| # | fault | outcome | detail |", "|---|---|---|---|"]
    for i, (what, kind, text) in enumerate(faults, 1):
        lines.append(f"| {i} | {_cell(what, 80)} | {kind} | {_cell(text)} |")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"{args.out}: {len(inputs)} inputs ({clear} clear), {len(faults)} faults ({survived} survived)")


if __name__ == "__main__":
    main()
