"""Units in every CSV header: metric fields are renamed with their unit for files."""

from __future__ import annotations

from dataclasses import fields

from needle_opt.app.units import missing_units, with_units
from needle_opt.loop.simulate import TrialMetrics


def _sample(names):
    return {n: 1.5 for n in names}


def test_every_trial_metric_gets_a_unit_or_is_a_declared_count():
    examples = {"float": 1.5, "int": 3, "bool": True, "str": "reached target"}
    row = {f.name: examples[str(f.type)] for f in fields(TrialMetrics)}
    assert missing_units(row) == []
    renamed = with_units(row)
    assert renamed["final_error_mm"] == 1.5 and renamed["controller_time_s"] == 1.5 and "final_error" not in renamed


def test_study_rows_have_units():
    table1 = _sample(["row", "trials", "success_rate_pct", "avg_tree_nodes", "avg_samples", "avg_cpu_time_s", "median_time_s", "p95_time_s", "seconds"])
    smoothing = _sample([f"{k}_{w}" for k in ("length_mm", "max_curvature_per_mm", "min_clearance_mm", "curvature_variation_per_mm", "reorientations") for w in ("rrt", "smoothed")])
    smoothing |= _sample(["rrt_seconds", "smoothing_seconds", "seed_straight_seconds"])
    for row in (table1, smoothing):
        assert missing_units(row) == []
    assert with_units({"rrt_seconds": 1})["rrt_time_s"] == 1


def test_a_new_numeric_field_without_a_unit_is_caught():
    assert missing_units({"wobble": 0.3, "controller": "MPC", "reached": True}) == ["wobble"]
