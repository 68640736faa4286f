"""scripts/region_trace.py: the step-time summary of a traced build's region events (csrc/cpu/region_trace.h).

A traced build is a separate compile (MPMTORCH_TRACE_REGIONS=1), so these tests feed the script trace files in the
format the C++ writes (`kind thread begin_ns end_ns site`) with known timings, and check what it reports."""

import os
import subprocess
import sys

import pytest

from conftest import load_script

SCRIPT = os.path.join(os.path.dirname(__file__), os.pardir, "scripts", "region_trace.py")


def write_trace(path, stall_step=7, stall_us=5000):
    """Ten forward steps of 100 us each (one of them stalled): a 60 us scatter region (thread 0 works 55 us, thread
    1 40 us), a 30 us gather region (both 28 us) and 10 us on the calling thread alone."""
    lines = []
    t = 0
    for step in range(10):
        extra = stall_us * 1000 if step == stall_step else 0
        begin = t
        lines.append(f"0 0 {t + 5_000} {t + 65_000 + extra} build_grid<float, 2, 2>:140")
        lines.append(f"1 0 {t + 5_500} {t + 60_500 + extra} build_grid<float, 2, 2>:140")
        lines.append(f"1 1 {t + 6_000} {t + 46_000} build_grid<float, 2, 2>:140")
        lines.append(f"0 0 {t + 65_000 + extra} {t + 95_000 + extra} substep_forward:210")
        lines.append(f"1 0 {t + 66_000 + extra} {t + 94_000 + extra} substep_forward:210")
        lines.append(f"1 1 {t + 66_000 + extra} {t + 94_000 + extra} substep_forward:210")
        t += 100_000 + extra
        lines.append(f"3 0 {begin} {t} substep_forward:0")
        t += 7_000  # between steps: the op's own cost, outside the kernel
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def test_the_summary_reports_the_steps_regions_and_stalls(tmp_path):
    rt = load_script("region_trace")
    path = tmp_path / "trace.txt"
    write_trace(path)
    s = rt.summarize(rt.read_events(str(path)), kind=3, skip=0.0)
    assert s["steps"] == 10
    assert s["median_us"] == pytest.approx(100.0)
    assert s["max_us"] == pytest.approx(5100.0)
    assert s["stall_steps"] == 1
    assert s["stall_share"] == pytest.approx(5100.0 / (9 * 100.0 + 5100.0))
    assert s["outside_us"] == pytest.approx(10.0)
    assert s["threads"] == [0, 1]
    scatter = s["sites"]["build_grid<float, 2, 2>:140"]  # a site may hold spaces
    assert scatter["region"] == pytest.approx(60.0)
    assert scatter["thread 0"] == pytest.approx(55.0)
    assert scatter["thread 1"] == pytest.approx(40.0)
    assert s["sites"]["substep_forward:210"]["thread 1"] == pytest.approx(28.0)
    # --skip leaves out the first steps: without the stalled one, no stall is left.
    assert rt.summarize(rt.read_events(str(path)), kind=3, skip=0.8)["stall_steps"] == 0
    assert rt.summarize(rt.read_events(str(path)), kind=4, skip=0.0) is None


def test_the_command_prints_a_summary_and_rejects_bad_files(tmp_path):
    path = tmp_path / "trace.txt"
    write_trace(path)
    run = subprocess.run([sys.executable, SCRIPT, str(path), "--skip", "0"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "forward: 10 steps" in run.stdout and "build_grid<float, 2, 2>:140" in run.stdout

    bad = tmp_path / "bad.txt"
    bad.write_text("0 0 12 x\n")
    run = subprocess.run([sys.executable, SCRIPT, str(bad)], capture_output=True, text=True)
    assert run.returncode == 2 and "bad.txt:1" in run.stderr

    empty = tmp_path / "empty.txt"
    empty.write_text("0 0 1 2 build_grid:140\n")
    run = subprocess.run([sys.executable, SCRIPT, str(empty)], capture_output=True, text=True)
    assert run.returncode == 1 and "no substep kernel events" in run.stderr
