"""`swarm demo` end to end, as `make demo` runs it (the tank): summary, figures, a clean
exit, and a short end a person can read."""

import json

import pytest
from support.processes import RunningProcess, swarm_command

pytestmark = pytest.mark.integration

# The bound: what `make demo` prints once the processes have stopped.
MAX_LINES_AFTER_STOP = 40


def lines_after_stop(output: str) -> list[str]:
    """The lines after the launcher's "stopping (...)" line: the processes' goodbyes, the
    figures and the summary."""
    lines = output.splitlines()
    at = max(i for i, line in enumerate(lines) if "swarm.app.launcher INFO stopping (" in line)
    return lines[at + 1 :]


def test_tank_demo_ends_with_a_short_summary(tmp_path, free_port):
    demo = RunningProcess(
        swarm_command("demo", "--out", str(tmp_path), "--router", f"tcp/127.0.0.1:{free_port}"),
        name="swarm demo",
    )
    assert demo.wait(240) == 0, demo.output[-4000:]
    tail = lines_after_stop(demo.output)
    assert len(tail) <= MAX_LINES_AFTER_STOP, "\n".join(tail)
    assert not any(line.lstrip().startswith(("{", '"')) for line in tail), "JSON in the output"
    summary = json.loads((tmp_path / "demo_tank_summary.json").read_text())
    assert all(p["exit_code"] == 0 for p in summary["processes"])
    assert summary["fusion"]["ari_vs_offline_truth"] > 0.7
    text = "\n".join(tail)
    assert "all 8 processes exited cleanly" in text
    for boat in summary["boats"]:
        assert any(line.startswith(f"boat {boat} (") and " m^2/s" in line for line in tail)
    assert "latency p50" in text and "ARI" in text
    for name in ("demo_tank_summary.json", "demo_tank.png", "demo_tank_sets.png"):
        assert str(tmp_path / name) in text
    for name in ("demo_tank.png", "demo_tank_sets.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
