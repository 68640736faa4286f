"""scripts/tree_ab.py: the A/B of two built source trees, one child process per tree and round (README, Speed)."""

import os

import pytest

from conftest import assert_script_refuses, load_script

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_the_same_tree_twice_gives_both_figures_and_their_ratios(capsys):
    ab = load_script("tree_ab")
    assert ab.main([ROOT, ROOT, "--dim", "2", "--grid", "16", "--rounds", "2", "--steps", "2"]) == 0
    out = capsys.readouterr().out
    for key in ("stress ns float32", "stress ns float64", "f+b ms float32", "f+b ms float64"):
        line = next(l for l in out.splitlines() if key in l)
        assert "new / base" in line and "(rounds " in line, line
    assert "float64 / float32 forward+backward, base" in out and "float64 / float32 forward+backward, new" in out


def test_a_folder_that_is_not_a_tree_and_bad_counts_are_refused_with_a_sentence(tmp_path, capsys):
    ab = load_script("tree_ab")
    assert_script_refuses(ab.main, [str(tmp_path), ROOT], capsys, "is not a source tree of mpmtorch")
    assert_script_refuses(ab.main, [ROOT, ROOT, "--rounds", "0"], capsys, "--rounds and --steps must be >= 1")


def test_a_tree_whose_package_does_not_import_is_reported(tmp_path):
    ab = load_script("tree_ab")
    (tmp_path / "mpmtorch").mkdir()
    (tmp_path / "mpmtorch" / "__init__.py").write_text("raise ImportError('not built')\n")
    with pytest.raises(RuntimeError, match="the child for .* failed"):
        ab.run_child(str(tmp_path), 2, 16, 2)
