"""mpmtorch.bench.isa: the step benchmark per CPU kernel level and dtype, each in a fresh interpreter."""
import pytest

from mpmtorch.bench import isa


def test_levels_and_dtypes_in_turn_give_one_row_each_with_the_float64_ratio():
    level = isa.built_levels()[0]
    rows = isa.isa_benchmark([level], grids=[32], steps=3, rounds=1, dtypes=["float32", "float64"])
    assert sorted((r["level"], r["dtype"], r["grid"]) for r in rows) == [(level, "float32", 32), (level, "float64", 32)]
    f32, f64 = sorted(rows, key=lambda r: r["dtype"])
    assert "forward_vs_float32" not in f32
    assert f64["forward_backward_vs_float32"] == pytest.approx(
        f64["forward_backward_cpu_ms"] / f32["forward_backward_cpu_ms"])
    assert all(r[k] > 0 for r in rows for k in isa.KEYS)
    table = isa.format_table(rows)
    assert "f+b/f32" in table and "float64" in table


def test_a_level_that_is_not_built_is_named():
    with pytest.raises(ValueError, match="not built"):
        isa.isa_benchmark(["no_such_level"], grids=[32], steps=1, rounds=1)
