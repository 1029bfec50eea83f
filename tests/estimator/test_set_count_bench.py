"""`swarm bench set-count` on its two cheapest flows: the JSON and the figure, and a verdict
that can say "not recovered"."""

from __future__ import annotations

import argparse
import dataclasses
import json

import pytest

from estimator import set_count_bench as bench

pytestmark = pytest.mark.slow


def test_the_bench_writes_the_counts_and_the_figure(tmp_path):
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    out, fig = tmp_path / "count.json", tmp_path / "count.png"
    args = parser.parse_args(
        ["--out", str(out), "--figure", str(fig), "--cases", "cells_2", "cells_3"]
    )
    assert bench.run(args) == 0
    results = json.loads(out.read_text())
    assert sorted(results["cases"]) == ["cells_2", "cells_3"]
    for name, truth in (("cells_2", 2), ("cells_3", 3)):
        case = results["cases"][name]
        assert case["truth"] == truth and case["final"] == truth and case["recovered"]
        assert len(case["n_sets"]) == len(case["times"]) == 40
        assert case["settled_at"] <= 10.0
    assert sorted(results["recovered"]) == ["cells_2", "cells_3"] and results["not_recovered"] == []
    assert fig.stat().st_size > 10_000


def test_a_wrong_truth_is_reported_as_not_recovered():
    case = next(c for c in bench.CASES if c.name == "cells_2")
    result = bench.run_case(
        dataclasses.replace(case, truth=3, particles="uniform:800"), max_sets=6, patience=5,
        seed=0,
    )  # fmt: skip
    assert not result["recovered"] and result["settled_at"] is None
