"""scripts/dtype_ab.py: the in-process float64 / float32 A/B of the peer disk (README, Speed)."""

import os

import pytest

from conftest import assert_script_refuses, load_script


@pytest.mark.parametrize("one_process", [False, True], ids=["worker-processes", "one-process"])
def test_it_times_both_dtypes_in_alternated_rounds(one_process):
    ab = load_script("dtype_ab")
    times, faults = ab.measure(grid=16, rounds=2, threads=1, steps=5, one_process=one_process)
    assert set(times) == set(faults) == {(d, m) for d in ("float32", "float64") for m in ("fwd", "fb")}
    for values in times.values():
        assert len(values) == 2 and all(v > 0 for v in values)
    for counts in faults.values():
        assert len(counts) == 2 and all(isinstance(c, int) and c >= 0 for c in counts)


def test_it_prints_the_ratio_over_all_rounds_and_over_the_fault_free_ones(capsys):
    ab = load_script("dtype_ab")
    assert ab.main(["--grid", "16", "--rounds", "2", "--steps", "5"]) == 0
    out = capsys.readouterr().out
    assert out.count("float64 / float32") == 2 and out.count("page faults: float32") == 2, out
    assert out.startswith("one worker process per dtype"), out


def test_the_3d_ball_runs_in_its_workers(capsys):
    ab = load_script("dtype_ab")
    assert ab.main(["--dim", "3", "--grid", "16", "--rounds", "1", "--steps", "2"]) == 0
    out = capsys.readouterr().out
    assert "16³, 1 thread(s), forward+backward: float64 / float32" in out, out


def test_the_workers_are_separate_processes_and_end_with_the_measure():
    """Each dtype's rollouts run in a child process of its own (not this one), and no worker outlives measure()."""
    ab = load_script("dtype_ab")
    started = []
    real_popen = ab.subprocess.Popen

    def recording_popen(*args, **kwargs):
        proc = real_popen(*args, **kwargs)
        started.append(proc)
        return proc

    ab.subprocess.Popen = recording_popen
    try:
        ab.measure(grid=16, rounds=1, threads=1, steps=3)
    finally:
        ab.subprocess.Popen = real_popen
    assert len(started) == 2 and {p.args[-1] for p in started} == {"float32", "float64"}
    assert all(p.pid != os.getpid() and p.returncode == 0 for p in started)


def test_a_worker_that_dies_is_reported_in_a_sentence():
    ab = load_script("dtype_ab")
    with pytest.raises(RuntimeError, match="the float32 worker process ended early"):
        ab.measure(grid=16, rounds=1, threads=1, steps=-1)


def test_bad_arguments_are_refused_with_a_sentence(capsys):
    ab = load_script("dtype_ab")
    assert_script_refuses(ab.main, ["--grid", "4"], capsys, "--grid must be >= 16")
