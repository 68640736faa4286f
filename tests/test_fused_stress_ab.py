"""scripts/fused_stress_ab.py: the in-process A/B of the fused 3D step against the two ops (README, Speed)."""

from conftest import assert_script_refuses, load_script


def test_it_times_both_paths_in_alternated_rounds_and_prints_their_ratio(capsys):
    ab = load_script("fused_stress_ab")
    times = ab.measure(grid=16, rounds=2, threads=1, dtype="float64", steps=3)
    assert set(times) == {False, True} and all(len(v) == 2 and min(v) > 0 for v in times.values())
    assert ab.main(["--grid", "16", "--rounds", "1", "--steps", "2"]) == 0
    assert "16³ float32, 1 thread(s), forward+backward: fused" in capsys.readouterr().out


def test_bad_arguments_are_refused_with_a_sentence(capsys):
    ab = load_script("fused_stress_ab")
    assert_script_refuses(ab.main, ["--rounds", "0"], capsys, "--rounds, --threads and --steps >= 1")
