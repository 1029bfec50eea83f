"""The human summary of a run: short, with units, and whatever the run left out."""

from swarm.app.summary_text import MAX_FAILED_LISTED, summary_lines


def _summary(**extra):
    return {
        "scenario": "tank",
        "ended_by": "done",
        "run_s": 38.89,
        "processes": [{"name": "router", "ok": True, "exit_code": 0, "failure": None}],
        "fusion": {
            "updates_published": 150,
            "ari_vs_offline_truth": 0.99506,
            "latency_ms": {"p50": 41.7, "p95": 122.2, "max": 158.0},
            "stats": {"a": 1},
        },
        "boats": {
            "1": {
                "planner": "coherent",
                "outcome": "reached",
                "detail": "within 0.2 m of the goal",
                "time_s": 59.7,
                "effort": 0.0175,
                "motor_on_s": 1.6,
                "track": [[0.0, 0.0]] * 500,
            }
        },
        "written": {"summary (JSON)": "out/s.json", "figure": "out/f.png"},
        **extra,
    }


def test_a_run_in_a_few_lines_with_units():
    lines = summary_lines(_summary())
    assert (
        lines[0]
        == "scenario tank: ended (done) after 38.9 s of run; all 1 processes exited cleanly"
    )
    assert lines[1] == (
        "boat 1 (coherent): reached in 59.7 s, energy 0.0175 m^2/s, motors on 1.6 s"
        " (within 0.2 m of the goal)"
    )
    assert lines[2] == (
        "fusion: 150 updates; ARI 0.995 against the offline truth; latency p50 42 ms, p95 122 ms"
    )
    assert lines[3:] == ["wrote:", "  summary (JSON)  out/s.json", "  figure          out/f.png"]


def test_failed_processes_are_named_and_the_list_is_bounded():
    many = [
        {"name": f"p{i}", "ok": False, "exit_code": 1, "failure": "died at start"} for i in range(9)
    ]
    lines = summary_lines(_summary(processes=many))
    assert "9 of 9 processes failed" in lines[0]
    assert lines[1] == "  p0: died at start"
    assert lines[MAX_FAILED_LISTED + 1] == "  ... and 4 more (see the JSON summary)"
    assert len(lines) <= 20


def test_missing_parts_are_left_out_not_raised():
    bare = {"scenario": "s", "ended_by": "signal", "run_s": None, "processes": []}
    assert summary_lines(bare) == ["scenario s: ended (signal); all 0 processes exited cleanly"]
    no_ari = _summary(
        fusion={"updates_published": 0, "ari_vs_offline_truth": None,
                "evaluation": {"why_no_ari": "no sets"}, "latency_ms": {}},
    )  # fmt: skip
    assert "fusion: 0 updates; no ARI (no sets)" in summary_lines(no_ari)
