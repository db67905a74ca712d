"""Smoke test of benchmarks/pareto.py: the sweep functions on the smallest setting."""
import importlib.util
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def pareto():
    spec = importlib.util.spec_from_file_location("bench_pareto", ROOT / "benchmarks" / "pareto.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses resolve string annotations through sys.modules
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def swept(pareto):
    # Two seeds so that the noise floor and the draw spread (se) are exercised too.
    setting = pareto.dataclasses.replace(pareto.QUICK, seeds=(0, 1))
    rows, floor = pareto.sweep(pareto.quick_configs(), setting, log=None)
    return setting, rows, floor


def test_pareto_front_hand_example(pareto):
    cost = [1.0, 2.0, 3.0, 2.0, 0.5, 4.0, math.nan]
    error = [3.0, 2.0, 1.0, 3.0, 5.0, 1.0, 0.1]
    # (2, 3) is dominated by (2, 2); (4, 1) by (3, 1); NaN rows are never on the front.
    assert pareto.pareto_front(cost, error) == [True, True, True, False, True, False, False]
    # Two identical points do not dominate each other.
    assert pareto.pareto_front([1.0, 1.0], [2.0, 2.0]) == [True, True]
    with pytest.raises(ValueError, match="same length"):
        pareto.pareto_front([1.0], [1.0, 2.0])


def test_sweep_rows_are_finite_and_complete(pareto, swept):
    _setting, rows, floor = swept
    assert [r["config"] for r in rows] == [c.name for c in pareto.quick_configs()]
    for r in rows:
        for k in ("fit", "cold", "warm", "spectrum_db", "histogram_w1", "delta_e", "error", "se", "bytes"):
            assert math.isfinite(r[k]), (r["config"], k, r[k])
        assert r["fit"] > 0 and r["cold"] > 0 and r["warm"] > 0 and r["bytes"] > 1000
        assert r["error"] == pytest.approx(r["spectrum_db"] + r["delta_e"], rel=1e-12)
        # Errors of a fitted model on this material: a few dB / Lab units, never zero.
        assert 0.1 < r["spectrum_db"] < 20 and 0 < r["delta_e"] < 20 and 0 < r["histogram_w1"] < 20
        assert r["se"] >= 0
        assert isinstance(r["front"], bool) and isinstance(r["syn_front"], bool)
    # The fronts are exactly the non-dominated rows.
    cost = [r["fit"] + r["cold"] for r in rows]
    assert [r["front"] for r in rows] == pareto.pareto_front(cost, [r["error"] for r in rows])
    assert any(r["front"] for r in rows) and any(r["syn_front"] for r in rows)
    # The lowest error is on each front: of tied rows (ms2 and ms3 can draw the same field), the cheapest.
    assert min(rows, key=lambda r: (r["error"], r["fit"] + r["cold"]))["front"]
    assert min(rows, key=lambda r: (r["error"], r["warm"]))["syn_front"]
    assert floor is not None and all(math.isfinite(floor[k]) for k in ("spectrum_db", "delta_e", "error"))
    assert 0 < floor["error"] < 20


def test_report_table_and_plot(pareto, swept, tmp_path):
    setting, rows, floor = swept
    text = pareto.report(rows, floor, setting)
    lines = text.splitlines()
    header = next(line for line in lines if line.startswith("| # "))
    assert [c.strip() for c in header.strip("|").split("|")] == pareto.COLUMNS
    body = [line for line in lines if line.startswith("| ") and not line.startswith("| # ")]
    assert len(body) == len(rows)
    for line, r in zip(body, rows):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1] == r["config"]
        assert float(cells[3]) == pytest.approx(r["fit"], abs=0.005)
        assert float(cells[9].strip("*")) == pytest.approx(r["error"], abs=5e-4)
        assert (cells[12] == "★") == r["front"]
    assert "## Defaults" in text and "floor" in text
    png = pareto.plot(rows, floor, tmp_path / "pareto.png")
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert not list(tmp_path.glob(".*tmp*"))  # written atomically: no temp file left


def test_defaults_paragraph_recommends_a_dominating_config(pareto):
    base = {"group": "g", "cold": 0.01, "warm": 0.01, "spectrum_db": 1.0, "histogram_w1": 1.0, "bytes": 1e4,
            "front": False, "syn_front": False, "se": 0.01}
    rows = [dict(base, config="default", changes=[], fit=1.0, delta_e=2.0, error=3.0),
            dict(base, config="support 6", changes=["support"], fit=0.9, delta_e=1.0, error=2.0),
            dict(base, config="levels 2", changes=["levels"], fit=0.5, delta_e=0.9, error=1.9)]
    text = pareto.defaults_paragraph(rows)
    assert text.startswith("## Defaults")
    assert "`BTFSAR(support=Support.nearest(6, planes=3, kind='half'))`" in text
    # levels and n_clusters are reported but never recommended from a small synthetic sample.
    assert "Also better on this sample: levels 2 (1.90)" in text and "BTFSAR(levels=2)" not in text
    rows[1]["error"] = rows[2]["error"] = 2.99  # within the noise (2 × √2 × 0.01 < 0.05): keep the default
    assert "support keeping the default" in pareto.defaults_paragraph(rows)
    rows[1]["error"], rows[1]["fit"] = 2.0, 2.0  # better, but twice the cost: not at a comparable cost
    assert "support keeping the default" in pareto.defaults_paragraph(rows)


def test_levels_change_needs_every_check(pareto):
    base = {"group": "g", "cold": 0.01, "warm": 0.01, "spectrum_db": 1.0, "histogram_w1": 1.0, "bytes": 1e4,
            "front": False, "syn_front": False, "se": 0.01, "fit": 1.0, "delta_e": 1.0}
    rows = [dict(base, config="default", changes=[], error=3.0),
            dict(base, config="support 10", changes=["support"], error=2.5),
            dict(base, config="levels 1 + support 10", changes=["levels", "support"], error=1.5)]
    check = [dict(r) for r in rows]
    photo = [dict(rows[0]), dict(rows[1], error=2.0), dict(rows[2], error=1.0)]
    text = pareto.defaults_paragraph(rows, check=check, textures={"a photo": photo})
    assert "`BTFSAR(support=Support.nearest(10, planes=3, kind='half'))`" in text
    assert "1.00 against 2.00 on a photo" in text
    assert "`BTFSAR(levels=1, support=Support.nearest(10, planes=3, kind='half'))`" in text
    photo[2]["error"] = 2.2  # loses to levels 3 + support 10 on the photo: levels stay
    text = pareto.defaults_paragraph(rows, check=check, textures={"a photo": photo})
    assert "levels=3 stays" in text and "BTFSAR(levels=1" not in text


def test_texture_check_numbers(pareto):
    tex = pareto.texture_check(draws=2)
    assert len(tex) == 2
    for rows in tex.values():
        assert [r["config"] for r in rows] == [c[0] for c in pareto.TEXTURE_CONFIGS]
        for r in rows:
            assert 0.05 < r["error"] < 30 and math.isfinite(r["se"]) and r["se"] >= 0
            assert r["error"] == pytest.approx(r["spectrum_db"] + r["delta_e"], rel=1e-9)
    header = pareto.texture_table(tex).splitlines()[0]
    assert all(label in header for label in tex)
