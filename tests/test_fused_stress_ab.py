"""scripts/fused_stress_ab.py: the in-process A/B of the fused 3D step against the two ops (README, Speed)."""

import importlib.util
import os
import sys

import pytest

SCRIPT = os.path.join(os.path.dirname(__file__), os.pardir, "scripts", "fused_stress_ab.py")


def load_script():
    spec = importlib.util.spec_from_file_location("fused_stress_ab", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["fused_stress_ab"] = module
    spec.loader.exec_module(module)
    return module


def test_it_times_both_paths_in_alternated_rounds_and_prints_their_ratio(capsys):
    ab = load_script()
    times = ab.measure(grid=16, rounds=2, threads=1, dtype="float64", steps=3)
    assert set(times) == {False, True} and all(len(v) == 2 and min(v) > 0 for v in times.values())
    assert ab.main(["--grid", "16", "--rounds", "1", "--steps", "2"]) == 0
    assert "16³ float32, 1 thread(s), forward+backward: fused" in capsys.readouterr().out


def test_bad_arguments_are_refused_with_a_sentence(capsys):
    ab = load_script()
    with pytest.raises(SystemExit) as exit_info:
        ab.main(["--rounds", "0"])
    assert exit_info.value.code == 2
    assert "--rounds, --threads and --steps >= 1" in capsys.readouterr().err
