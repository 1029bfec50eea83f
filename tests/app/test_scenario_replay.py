"""A scenario's ``[replay]``: a recording instead of a simulated world, read when the
scenario is (a bad file is refused then), found beside the scenario file."""

from __future__ import annotations

import pytest

from swarm.app import scenario as sc

CSV = "t,id,x,y\n" + "".join(f"{0.5 * k},{i},{0.1 * i},{0.01 * k}\n" for k in range(9)
                             for i in range(12))  # fmt: skip


def scenario(replay: dict, **tables) -> dict:
    return {"scenario": {"name": "rec", "router": "tcp/127.0.0.1:7998"}, "replay": replay,
            "estimator": {"n_sets": 3}, **tables}  # fmt: skip


@pytest.fixture
def recording(tmp_path):
    (tmp_path / "drifters.csv").write_text(CSV)
    return tmp_path


def test_the_recording_is_found_beside_the_scenario_and_read_for_its_clock(recording):
    s = sc.from_dict(scenario({"data": "drifters.csv", "id": "buoys", "speed": 4.0}),
                     base=recording)  # fmt: skip
    r = s.replay
    assert r is not None and r.data == (recording / "drifters.csv").resolve()
    assert (r.id, r.speed, r.dt, r.last_t) == ("buoys", 4.0, 0.5, 4.0)
    assert s.time_step == 0.5 and s.last_observed_t() == 4.0 and s.world is None


def test_the_replay_starts_last_waits_for_the_fusion_and_ends_the_run(recording):
    s = sc.from_dict(
        scenario({"data": "drifters.csv", "id": "buoys", "noise": 0.01, "seed": 3,
                  "wait_for": ["crowd/c1"]}),
        base=recording,
    )  # fmt: skip
    plans = sc.plan(s, python="python")
    replay = plans[-1]
    assert replay.name == "observer/buoys" and replay.oneshot and replay.done == "replay done"
    argv = list(replay.argv)
    assert argv[3:6] == ["replay", "--data", str(recording.resolve() / "drifters.csv")]
    assert argv[argv.index("--noise") + 1] == "0.01" and argv[argv.index("--seed") + 1] == "3"
    waits = [argv[i + 1] for i, a in enumerate(argv) if a == "--wait-for"]
    assert waits == ["fusion/fusion", "crowd/c1"]
    assert ("observer", "buoys") in {(i.role, i.id) for i in sc.identities(s)}


@pytest.mark.parametrize(
    ("replay", "tables", "match"),
    [
        ({"data": "absent.csv"}, {}, r"^replay\.data: .*absent\.csv: no such file or folder$"),
        ({"data": "bad.csv"}, {}, r"^replay\.data: .*bad\.csv, line 3, column 3: x: 'east'"),
        ({"data": "drifters.csv", "speed": 0}, {}, r"^replay\.speed: "),
        ({"data": "drifters.csv", "miss": 1.0}, {}, r"^replay\.miss: must be in \[0, 1\)"),
        ({"data": "drifters.csv", "rate": 2}, {}, r"^replay\.rate: unknown field; expected"),
        ({"data": "drifters.csv"},
         {"world": {"flow": "double_gyre", "particles": 50, "dt": 0.1, "rate": 10.0, "steps": 5}},
         r"^replay: a scenario has a \[world\] or a \[replay\], not both$"),
    ],
)  # fmt: skip
def test_a_bad_replay_table_is_refused_naming_the_field(recording, replay, tables, match):
    (recording / "bad.csv").write_text("t,id,x,y\n0,1,0,0\n0.5,1,east,0\n")
    with pytest.raises(sc.ScenarioError, match=match):
        sc.from_dict(scenario(replay, **tables), base=recording)
