"""The tank scenario end to end (deploy/tank.toml, made smaller so CI can afford it):
router, world (a noisy model of the gyre), two observers, fusion, planner and two boats as
separate processes over zenoh. On this seeded pair along the bottom wall the known
outcome (the same as `swarm navigate` computes for it) is that the coherent-set boat
reaches the goal and the flow-unaware one does not."""

import json
import tomllib
from pathlib import Path

import pytest

from swarm.app import up

pytestmark = pytest.mark.integration

SCENARIO = Path(__file__).resolve().parents[2] / "deploy" / "tank.toml"


def _flag(args: list[str], flag: str, value: str) -> list[str]:
    out = list(args)
    out[out.index(flag) + 1] = value
    return out


def smaller_tank(tmp_path: Path) -> Path:
    """deploy/tank.toml with 1,200 particles over 60 steps, a 120 s deadline and the boats
    at 20x real time (verified offline: the same outcome as the full scenario)."""
    data = tomllib.loads(SCENARIO.read_text())
    data["world"].update(particles=1200, steps=60, rate=40.0)
    data["scenario"]["duration"] = 90.0
    for process in data["process"]:
        if process["swarm"] == "boat":
            process["args"] = _flag(process["args"], "--time-scale", "20")
        if process["swarm"] == "planner":
            process["args"] = _flag(process["args"], "--sets-time", "60")
            process["args"] = _flag(process["args"], "--deadline", "120")
    path = tmp_path / "tank.toml"
    path.write_text(_toml(data))
    return path


def _toml(data: dict) -> str:
    """Just enough TOML for a scenario: tables, arrays of tables, scalars and lists."""

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    lines = []
    for name, table in data.items():
        for entry in table if isinstance(table, list) else [table]:
            lines.append(f"[[{name}]]" if isinstance(table, list) else f"[{name}]")
            lines += [f"{k} = {value(v)}" for k, v in entry.items()]
    return "\n".join(lines) + "\n"


def test_tank_coherent_boat_arrives_and_unaware_boat_does_not(tmp_path, free_port):
    import argparse

    summary_path = tmp_path / "summary.json"
    figure = tmp_path / "tank.png"
    parser = argparse.ArgumentParser()
    up.add_arguments(parser)
    code = up.run(
        parser.parse_args(
            [
                str(smaller_tank(tmp_path)),
                "--out", str(summary_path),
                "--figure", str(figure),
                "--router", f"tcp/127.0.0.1:{free_port}",
            ]
        )
    )  # fmt: skip
    summary = json.loads(summary_path.read_text())
    assert code == 0, summary["ended_by"]
    assert summary["ended_by"] == "done"
    boats = summary["boats"]
    assert boats["1"]["planner"] == "coherent" and boats["2"]["planner"] == "unaware"
    assert boats["1"]["outcome"] == "reached", boats["1"]["detail"]
    assert boats["2"]["outcome"] == "failed", boats["2"]["detail"]
    # Drifting is the point: the coherent boat ran its motors for a small part of its trip,
    # the unaware one all the way, and spent far more.
    assert boats["1"]["motor_on_s"] < 0.25 * boats["1"]["time_s"]
    assert boats["2"]["motor_on_s"] == pytest.approx(boats["2"]["time_s"], rel=0.05)
    assert boats["1"]["effort"] < 0.1 * boats["2"]["effort"]
    assert len(boats["1"]["track"]) > 10 and len(boats["1"]["waypoints"]) == 3
    # The fusion kept up to the last step; its sets agree with the offline truth well
    # above chance (how well varies with what a loaded machine makes it skip).
    assert summary["fusion"]["final_sets"]["t"] == pytest.approx(60.0)
    assert summary["fusion"]["ari_vs_offline_truth"] > 0.5
    for png in (figure, tmp_path / "tank_sets.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
