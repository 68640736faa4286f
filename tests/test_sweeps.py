"""Sweeps on distributed engines and their summary.

- The Hydra Ray launcher (``hydra/launcher=ray_cluster``) against a real Ray cluster: a head node started here, on
  loopback only, and stopped at the end.
- The submitit launcher's local executor (``hydra/launcher=submitit_local``): each job its own process, as on Slurm.
- ``mpmtorch-sweep-summary`` on what those sweeps write, and on hand-made run folders for its error paths.

Each sweep is 4 real ``mpmtorch-morph`` optimizations at the smallest size that still optimizes (16 cells, 20 steps,
2 control times, 1 or 3 iterations). The launcher tests skip where their plugin is missing, and fail instead where
MPMTORCH_REQUIRE_SWEEP_LAUNCHERS=1 (set by .ci/run, which installs them: scripts/install.sh --with-sweeps).
"""

from __future__ import annotations

import csv
import glob
import importlib.util
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

import pytest

from mpmtorch.app import sweep_summary
from mpmtorch.app.sweep_summary import SweepSummaryError, SweepSummaryWarning, collect, pareto_front

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REQUIRE_LAUNCHERS = os.environ.get("MPMTORCH_REQUIRE_SWEEP_LAUNCHERS") == "1"
# 2 control modes x 2 iteration budgets of Algorithm 1, whose runs differ in both time and loss. (Adam is left out:
# its first iteration alone costs ~5 s here, 10x an Algorithm 1 iteration at this size.)
SWEEP = ["quality=draft", "sim.n_cells=16", "sim.steps=20", "control.stride=10", "logging=quiet",
         "logging.render_px=32", "sim.threads=1", "control=add,multiply", "optim.max_iterations=1,3"]
SWEEP_TIMEOUT_S = 400
RAY_START_TIMEOUT_S = 180


def _need(module: str, extra: str) -> None:
    if importlib.util.find_spec(module.split(".")[0]) is not None and importlib.util.find_spec(module) is not None:
        return
    why = f"{module} is not installed (pip install 'mpmtorch[{extra}]', or scripts/install.sh --with-sweeps)"
    if REQUIRE_LAUNCHERS:
        pytest.fail(why + "; MPMTORCH_REQUIRE_SWEEP_LAUNCHERS=1 asks for it")
    pytest.skip(why)


def _job_env(**extra: str) -> dict[str, str]:
    """The environment of the sweep and of every job it starts: this checkout's mpmtorch first on the path."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([REPO] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env.pop("RAY_ADDRESS", None)
    env.update(extra)
    return env


def _run_sweep(args: list[str], env: dict[str, str]) -> tuple[subprocess.CompletedProcess, float]:
    cmd = [sys.executable, "-m", "mpmtorch.app.morph", "-m", *args, *SWEEP]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=SWEEP_TIMEOUT_S)
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, f"{' '.join(cmd)}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc, wall


def _check_sweep(sweep_dir: str) -> None:
    """4 finished run directories that optimized, then the summary of them."""
    metrics_files = sorted(glob.glob(os.path.join(sweep_dir, "*", "metrics.json")))
    assert len(metrics_files) == 4, metrics_files
    for path in metrics_files:
        run = os.path.dirname(path)
        for f in ("controls.pt", "config_resolved.yaml", "final.npz", os.path.join(".hydra", "overrides.yaml")):
            assert os.path.exists(os.path.join(run, f)), (run, f)
        m = json.load(open(path))
        assert 1 <= m["iterations"] <= 3
        assert m["loss"] < m["initial_loss"], (run, m["loss"], m["initial_loss"])
    sweep_summary.main([sweep_dir])
    with open(os.path.join(sweep_dir, sweep_summary.DEFAULT_CSV)) as f:
        rows = list(csv.DictReader(f))
    assert {(r["control"], r["optim.max_iterations"]) for r in rows} == {
        ("add", "1"), ("add", "3"), ("multiply", "1"), ("multiply", "3")}
    assert any(r["pareto"] == "True" for r in rows)
    assert os.path.getsize(os.path.join(sweep_dir, sweep_summary.DEFAULT_PLOT)) > 0


# ------------------------------------------------------------------------------------------------ Ray


def _free_ports(n: int) -> list[int]:
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@pytest.fixture
def ray_head():
    """A one-node Ray cluster on 127.0.0.1: ``ray start --head --block`` in its own process group, stopped (SIGTERM
    to that process, which takes its raylet, GCS and workers down) at the end. Yields (address, env)."""
    _need("ray", "ray")
    _need("hydra_plugins.hydra_ray_launcher", "ray")
    # Short: Ray's socket paths under the temp dir must fit in 107 bytes, which pytest's tmp_path may not.
    tmp = tempfile.mkdtemp(prefix="mpmray-")
    token_path = os.path.join(tmp, "auth_token")
    # Token authentication, which Ray 2.61 turns on by default (and 2.60 does not: RAY_AUTH_MODE=token makes both
    # agree); this token lives only as long as the test.
    fd = os.open(token_path, os.O_WRONLY | os.O_CREAT, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32))
    # RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 is Ray's single-machine mode: without it Ray swaps 127.0.0.1 for the
    # machine's outward address; with it every Ray process binds and talks on loopback only.
    env = _job_env(RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=token_path,
                   RAY_USAGE_STATS_ENABLED="0")
    gcs, node_manager, object_manager, client, agent, agent_grpc, metrics, runtime_env = _free_ports(8)
    cmd = [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", "--block",
           "--node-ip-address=127.0.0.1", f"--port={gcs}", "--include-dashboard=false", "--num-cpus=2",
           f"--temp-dir={tmp}", "--disable-usage-stats", f"--node-manager-port={node_manager}",
           f"--object-manager-port={object_manager}", f"--ray-client-server-port={client}",
           f"--dashboard-agent-listen-port={agent}", f"--dashboard-agent-grpc-port={agent_grpc}",
           f"--metrics-export-port={metrics}", f"--runtime-env-agent-port={runtime_env}"]
    log_path = os.path.join(tmp, "head.log")
    log = open(log_path, "w")
    head = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        t0 = time.perf_counter()
        while "Ray runtime started" not in open(log_path).read():
            if head.poll() is not None or time.perf_counter() - t0 > RAY_START_TIMEOUT_S:
                pytest.fail(f"the Ray head did not start (exit {head.poll()}):\n{open(log_path).read()[-3000:]}")
            time.sleep(0.5)
        yield f"127.0.0.1:{gcs}", env
    finally:
        head.send_signal(signal.SIGTERM)
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)  # the group this fixture started, nothing else
            head.wait(timeout=30)
        log.close()
        shutil.rmtree(tmp, ignore_errors=True)


def test_ray_launcher_sweep_on_a_local_ray_cluster(ray_head, tmp_path):
    address, env = ray_head
    proc, wall = _run_sweep(["hydra/launcher=ray_cluster", f"hydra.launcher.ray.init.address={address}",
                             f"output_root={tmp_path}"], env)
    out = proc.stdout + proc.stderr
    # The launcher joined the head started above (rather than starting a Ray of its own) and ran 4 Ray tasks.
    assert f"Connecting to existing Ray cluster at address: {address}" in out, out[-3000:]
    assert "Ray Launcher is launching 4 jobs" in out
    assert "_run_job pid=" in out
    _check_sweep(str(tmp_path / "multirun" / "morph"))
    print(f"ray sweep of 4 jobs: {wall:.1f} s (head start not included)")


# ------------------------------------------------------------------------------------------------ submitit


def test_submitit_local_sweep(tmp_path):
    _need("hydra_plugins.hydra_submitit_launcher", "slurm")
    proc, wall = _run_sweep(["hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10",
                             f"output_root={tmp_path}"], _job_env())
    sweep_dir = str(tmp_path / "multirun" / "morph")
    assert "Submitit 'local' sweep output dir" in proc.stdout + proc.stderr
    # submitit ran each job in a process of its own, with its logs and pickled result in .submitit/<job id>/.
    assert len(glob.glob(os.path.join(sweep_dir, ".submitit", "*", "*_result.pkl"))) == 4
    _check_sweep(sweep_dir)
    print(f"submitit_local sweep of 4 jobs: {wall:.1f} s")


# ------------------------------------------------------------------------------------------------ README


def _readme_cluster_commands() -> list[list[str]]:
    """The `mpmtorch-morph -m` commands of the README's Clusters section, as argument lists."""
    import shlex

    text = open(os.path.join(REPO, "README.md")).read()
    section = text[text.index("### Clusters"):]
    section = section[:section.index("\n## ")]
    joined = section.replace("\\\n", " ")
    return [shlex.split(line.replace("$SWEEP", "").replace("$USER", "user"))[2:]
            for line in joined.splitlines() if line.startswith("mpmtorch-morph -m ")]


def test_readme_sweep_is_the_tested_one():
    import re
    import shlex

    text = open(os.path.join(REPO, "README.md")).read()
    m = re.search(r'^SWEEP="([^"]*)"', text, flags=re.M)
    assert m and shlex.split(m.group(1)) == SWEEP


@pytest.mark.parametrize("launcher,target", [
    ("submitit_slurm", "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"),
    ("ray_cluster", "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher")])
def test_readme_cluster_commands_compose(launcher, target):
    """The Slurm and multi-node Ray commands cannot run here; their launcher options must at least compose."""
    _need("hydra_plugins.hydra_submitit_launcher" if launcher.startswith("submitit") else
          "hydra_plugins.hydra_ray_launcher", "slurm" if launcher.startswith("submitit") else "ray")
    from hydra import compose, initialize_config_dir

    from mpmtorch.app.config import register_configs

    commands = [c for c in _readme_cluster_commands() if f"hydra/launcher={launcher}" in c]
    assert commands, f"README's Clusters section has no hydra/launcher={launcher} command"
    register_configs()
    with initialize_config_dir(config_dir=os.path.join(REPO, "mpmtorch", "configs"), version_base="1.3"):
        for args in commands:
            cfg = compose(config_name="morph", overrides=args, return_hydra_config=True)
            assert cfg.hydra.launcher._target_ == target
            if launcher == "ray_cluster":
                address = next(a for a in args if a.startswith("hydra.launcher.ray.init.address=")).split("=", 1)[1]
                assert cfg.hydra.launcher.ray.init.address == address
                assert cfg.hydra.launcher.ray.init.object_store_memory is None
            else:
                assert cfg.hydra.launcher.cpus_per_task == cfg.sim.threads == 4
                assert list(cfg.hydra.launcher.setup) == ["source ~/venvs/mpmtorch/bin/activate"]
    if launcher == "ray_cluster":  # the multi-node command and the loopback one tested above
        assert len(commands) == 2


# ------------------------------------------------------------------------------------------------ summary


def _fake_run(d, metrics=None, overrides=None, resolved=None, raw_metrics=None):
    os.makedirs(d, exist_ok=True)
    if overrides is not None:
        os.makedirs(os.path.join(d, ".hydra"), exist_ok=True)
        with open(os.path.join(d, ".hydra", "overrides.yaml"), "w") as f:
            f.write("".join(f"- {o}\n" for o in overrides))
    if resolved is not None:
        import yaml

        with open(os.path.join(d, "config_resolved.yaml"), "w") as f:
            yaml.safe_dump(resolved, f)
    if raw_metrics is not None:
        with open(os.path.join(d, "metrics.json"), "w") as f:
            f.write(raw_metrics)
    elif metrics is not None:
        with open(os.path.join(d, "metrics.json"), "w") as f:
            json.dump(metrics, f)


def _metrics(wall, loss, **more):
    return {"wall_time_s": wall, "loss": loss, "initial_loss": 1.0, "iterations": 3, "converged": False,
            "loss_terms": {"grid_mass": loss}, "stages": [{"loss": loss}], **more}


def test_pareto_front():
    pts = [(1.0, 0.5), (2.0, 0.4), (3.0, 0.45), (0.5, 0.9), (2.0, 0.4), (float("nan"), 0.1)]
    # (3, .45) is beaten by (2, .4); the two equal points do not dominate each other; NaN is never on the front.
    assert pareto_front(pts) == [True, True, False, True, True, False]


def test_summary_table_and_plot(tmp_path, capsys):
    root = tmp_path / "sweep"
    common = ["output_root=/x", "quality=draft"]
    _fake_run(root / "0", _metrics(1.0, 0.5), common + ["optim=algorithm1", "material.E=50"])
    _fake_run(root / "1", _metrics(2.0, 0.3), common + ["optim=adam", "material.E=50"])
    _fake_run(root / "2", _metrics(3.0, 0.4), common + ["optim=adam", "+material.E=100"])
    _fake_run(root / "10", _metrics(0.5, None), common + ["optim=lbfgs", "material.E=100"])  # non-finite loss
    sweep_summary.main([str(root)])
    assert "4 runs (2 on the Pareto front), varying: optim, material.E" in capsys.readouterr().out
    with open(root / "sweep_summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["run"] for r in rows] == ["0", "1", "2", "10"]  # job numbers sort as numbers
    header = list(rows[0])
    assert header[:4] == ["run", "optim", "material.E", "pareto"]
    assert header[4:6] == ["wall_time_s", "loss"] and "loss_terms.grid_mass" in header and "stages" not in header
    assert [r["pareto"] for r in rows] == ["True", "True", "False", "False"]
    assert rows[2]["material.E"] == "100" and rows[3]["loss"] == ""
    assert rows[0]["overrides"] == "output_root=/x quality=draft optim=algorithm1 material.E=50"
    with open(root / "sweep_pareto.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_summary_falls_back_to_the_resolved_config(tmp_path):
    root = tmp_path / "sweep"
    base = {"sim": {"n_cells": 16, "steps": 20}, "optim": {"algorithm": "adam", "lr": 0.1}}
    _fake_run(root / "a", _metrics(1.0, 0.5), resolved=base)
    _fake_run(root / "b", _metrics(1.0, 0.4), resolved={**base, "sim": {"n_cells": 32, "steps": 20}})
    s = collect(str(root))
    assert s.keys == ["sim.n_cells"]
    assert [r.params["sim.n_cells"] for r in s.runs] == ["16", "32"]
    assert {r.params_from for r in s.runs} == {"config_resolved"}


def test_corrupt_metrics_is_skipped_with_a_warning_naming_the_file(tmp_path, capsys):
    root = tmp_path / "sweep"
    _fake_run(root / "0", _metrics(1.0, 0.5), ["optim=adam"])
    _fake_run(root / "1", raw_metrics='{"wall_time_s": 1.0, "lo', overrides=["optim=lbfgs"])  # killed mid-write
    _fake_run(root / "2", raw_metrics="[1, 2]", overrides=["optim=algorithm1"])
    _fake_run(root / "3", overrides=["optim=sgd"], resolved={"optim": {"algorithm": "sgd"}})  # no metrics: unfinished
    with pytest.warns(SweepSummaryWarning) as record:
        s = collect(str(root))
    messages = [str(w.message) for w in record]
    assert any(str(root / "1" / "metrics.json") in m and "not valid JSON" in m for m in messages), messages
    assert any(str(root / "2" / "metrics.json") in m and "not an object" in m for m in messages), messages
    assert [os.path.basename(r.path) for r in s.runs] == ["0"]
    assert [os.path.basename(d) for d in s.unfinished] == ["3"]
    sweep_summary.main([str(root), "--no-plot"])
    captured = capsys.readouterr()
    assert f"warning: skipping {root / '1' / 'metrics.json'}: not valid JSON" in captured.err
    assert "1 runs" in captured.out and "skipped 2 unreadable metrics.json" in captured.out
    assert "hold no metrics.json (running, failed or killed): 3" in captured.out


def test_no_runs_is_a_clear_error(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SystemExit, match=r"no runs under .*empty: no metrics\.json found"):
        sweep_summary.main([str(empty)])
    with pytest.raises(SystemExit, match="no such folder"):
        sweep_summary.main([str(tmp_path / "missing")])
    _fake_run(tmp_path / "failed" / "0", resolved={"seed": 0})
    with pytest.raises(SweepSummaryError, match=r"1 run directory there \(.*0\) holds no metrics\.json yet"):
        collect(str(tmp_path / "failed"))
    _fake_run(tmp_path / "broken" / "0", raw_metrics="")
    with pytest.raises(SystemExit, match=r"no readable run under .*broken: all 1 metrics\.json files were skipped"):
        sweep_summary.main([str(tmp_path / "broken")])
    assert "warning: skipping" in capsys.readouterr().err


def test_console_script_is_declared():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    with open(os.path.join(REPO, "pyproject.toml"), "rb") as f:
        scripts = tomllib.load(f)["project"]["scripts"]
    assert scripts["mpmtorch-sweep-summary"] == "mpmtorch.app.sweep_summary:main"
