"""The examples in examples/ run as written (their fast mode) and do what their README says."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"

pytestmark = pytest.mark.usefixtures("one_thread")


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"mpmtorch_example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_learn_stress_fast_mode_learns_the_material(capsys):
    """A user's MLP stress, trained through the simulator on positions only, moves toward the known neo-Hookean
    material: the trajectory loss falls, and so do the stress error on held-out F samples and the error of a
    held-out trajectory."""
    r = load("learn_stress").main(["--fast", "--json"])
    assert '"stress_error"' in capsys.readouterr().out
    assert r["loss_last"] < 0.3 * r["loss_first"], r
    assert r["stress_error"] < 0.75 * r["stress_error_before"], r
    assert r["held_out_trajectory_error"] < 0.6 * r["held_out_trajectory_error_before"], r


def test_examples_readme_names_every_example_and_its_command():
    text = (EXAMPLES / "README.md").read_text()
    for path in EXAMPLES.glob("*.py"):
        assert f"python examples/{path.name}" in text, path.name
    assert re.search(r"stress error .* held-out", text, re.S)
