"""`swarm view` and `swarm up --view` without a network: arguments, the scenario hook, the
subscriptions, the drawer's refusals, and the rerun archetypes of every entity kind."""

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
import pytest
from support import REPO_ROOT, pick_free_port

from swarm.app import up, view
from swarm.app import view_entities as ve
from swarm.app import view_rerun as vr
from swarm.app.scenario import ScenarioError
from swarm.wire import keys, roles, schemas

SMALL = REPO_ROOT / "deploy" / "small.toml"


def parse(command_module, argv):
    parser = argparse.ArgumentParser()
    command_module.add_arguments(parser)
    return parser.parse_args(argv)


def test_defaults_listen_on_loopback_and_the_url_names_both_ports():
    args = parse(view, [])
    assert (args.bind, args.web_port, args.grpc_port) == ("127.0.0.1", 9090, 9876)
    assert vr.page_url("127.0.0.1", 9090, 9876) == (
        "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"
    )
    assert vr.page_url("::1", 1, 2).startswith("http://[::1]:1/?url=rerun%2Bhttp%3A%2F%2F%5B")
    assert vr.shown_host("0.0.0.0", None) not in ("", "0.0.0.0")
    assert vr.shown_host("0.0.0.0", "boat-laptop") == "boat-laptop"


@pytest.mark.parametrize("bad", ["0", "65536", "http"])
def test_a_bad_port_is_refused_by_the_parser(bad, capsys):
    with pytest.raises(SystemExit):
        parse(view, ["--web-port", bad])
    assert "--web-port" in capsys.readouterr().err


def test_the_same_port_twice_is_one_line_naming_both_flags(caplog):
    args = parse(view, ["--web-port", "9000", "--grpc-port", "9000"])
    assert view.run(args) == 2
    assert "--web-port and --grpc-port are both 9000" in caplog.text


def test_without_rerun_it_says_how_to_install_it(monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun raises ImportError
    with caplog.at_level(logging.ERROR):
        assert view.run(parse(view, [])) == 2
    assert caplog.messages == [view.INSTALL_HINT]
    assert "pip install 'flowswarm[view]'" in view.INSTALL_HINT


def test_up_view_adds_the_view_as_a_supervised_client_that_keeps_the_run_open():
    scenario = up.load_scenario(SMALL, "tcp/127.0.0.1:17999")
    with_view = view.scenario_with_view(scenario, "--web-port 9191 --bind 0.0.0.0")
    assert with_view.until == "duration"
    (plan,) = [p for p in up.scenario_mod.plan(with_view) if p.name == view.VIEW_PROCESS]
    assert plan.argv[plan.argv.index("view") + 1 :] == (
        "--web-port", "9191", "--bind", "0.0.0.0", "-e", "tcp/127.0.0.1:17999",
    )  # fmt: skip
    assert plan.ready == "view ready"


def test_up_view_refuses_bad_options_and_secure_scenarios():
    scenario = up.load_scenario(SMALL)
    with pytest.raises(ScenarioError, match=r"--view.*--web-port.*options of swarm view"):
        view.scenario_with_view(scenario, "--web-port nine")
    with pytest.raises(ScenarioError, match=r"--view.*unrecognized arguments: --frobnicate"):
        view.scenario_with_view(scenario, "--frobnicate")
    secure = up.load_scenario(REPO_ROOT / "deploy" / "secure.toml")
    with pytest.raises(ScenarioError, match="security"):
        view.scenario_with_view(secure)


def test_up_view_dry_run_prints_the_view_command(capsys):
    args = parse(up, [str(SMALL), "--dry-run", "--view=--web-port 9191"])
    assert up.run(args) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("view:"))
    assert "swarm.cli view --web-port 9191 -e tcp/127.0.0.1:7451" in line


def test_the_view_subscribes_to_every_channel_it_draws_with_its_decoder():
    subs = {s.name: s for s in view.subscriptions()}
    assert subs["sets"].key == keys.FUSION_SETS_KEY
    assert subs["mission"].key == keys.ALL_MISSION_STATUS
    for role in roles.sources():
        assert subs[role.name].key == role.source.channel.wildcard()
        assert subs[role.name].message is role.source.message


def test_a_malformed_message_is_counted_and_skipped_and_the_next_one_drawn():
    frames = []
    drawer = view.Drawer(frames.append)
    sets = next(s for s in view.subscriptions() if s.name == "sets")
    assert drawer(sets, b"\xc1 not msgpack") is False
    assert drawer(sets, schemas.GliderFix(glider="g", seq=0, t=0, stamp=0, position=(0, 0),
                                          velocity=(0, 0)).to_bytes()) is False  # fmt: skip
    good = schemas.CoherentSets(
        t=0.0, step=1, ids=np.array([1]), labels=np.array([0]), eigenvalues=np.array([1.0]),
        n_sets=1, n_observed=1, stamp=3.0,
    )  # fmt: skip
    assert drawer(sets, good.to_bytes()) is True
    assert drawer.rejects.total == 2 and len(frames) == 1
    assert "sets=1" in drawer.status_line() and "skipped=2" in drawer.status_line()


def test_a_frame_the_viewer_cannot_take_is_counted_not_raised():
    def broken(frame):
        raise ValueError("viewer refused it")

    drawer = view.Drawer(broken)
    mission = next(s for s in view.subscriptions() if s.name == "mission")
    status = schemas.MissionStatus(
        boat="1", planner="unaware", state="running", t=1.0, stamp=1.0, start=(0, 0),
        goal=(1, 1), waypoints=np.array([[1.0, 1.0]]), track=np.zeros((0, 2)), time_s=1.0,
        effort=0.0, motor_s=1.0,
    )  # fmt: skip
    assert drawer(mission, status.to_bytes()) is False
    assert drawer.rejects.counts == {"mission: not drawn": 1}


def test_every_entity_kind_becomes_a_rerun_archetype():
    rr = pytest.importorskip("rerun")
    points = ve.Points("p", np.zeros((2, 2)), np.zeros((2, 3), np.uint8), labels=("a", "b"))
    lines = ve.Lines("l", (np.zeros((2, 2)),), ((1, 2, 3),))
    boxes = ve.Boxes("b", np.zeros((1, 2)), np.ones((1, 2)), (1, 2, 3), ("fov",))
    assert isinstance(vr.archetype(points), rr.Points2D)
    assert isinstance(vr.archetype(lines), rr.LineStrips2D)
    assert isinstance(vr.archetype(boxes), rr.Boxes2D)
    assert isinstance(vr.archetype(ve.Scalar("s", 1.0)), rr.Scalars)
    with pytest.raises(TypeError):
        vr.archetype(ve.Raster("r", np.zeros((1, 1, 4), np.uint8), (0.0, 0.0), 1.0))


def test_the_rerun_cli_ships_in_the_wheel():
    pytest.importorskip("rerun")
    assert Path(vr.rerun_cli()).is_file()


def test_the_mailbox_keeps_the_newest_payload_of_each_key():
    box = view.LatestByKey()
    box.put("fleet/observer/a/observations", b"a1")
    box.put("fleet/observer/b/observations", b"b1")
    box.put("fleet/observer/a/observations", b"a2")
    assert sorted(box.take_all()) == [b"a2", b"b1"]
    assert box.superseded == 1 and box.take_all() == []


def test_a_rate_must_be_positive(capsys):
    assert parse(view, ["--rate", "0.5"]).rate == 0.5
    with pytest.raises(SystemExit):
        parse(view, ["--rate", "0"])
    assert "--rate" in capsys.readouterr().err


def test_a_port_in_use_is_one_line_naming_the_flags(caplog):
    import socket

    pytest.importorskip("rerun")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        free = pick_free_port()
        args = parse(
            view, ["--web-port", str(port), "--grpc-port", str(free), "-e", "tcp/127.0.0.1:1"]
        )
        with caplog.at_level(logging.ERROR):
            assert view.run(args) == 1
    (line,) = caplog.messages
    assert "Address already in use" in line and "--web-port, --grpc-port" in line
    assert "\x1b" not in line


def test_a_frame_is_logged_to_a_rerun_recording_under_its_entity_paths():
    rr = pytest.importorskip("rerun")
    positions = np.array([[0.1, 0.1], [0.5, 0.5], [1.9, 0.9], [1.0, 0.5]])
    sets = schemas.CoherentSets(
        t=1.0, step=3, ids=np.arange(4), labels=np.array([0, 1, 2, 1]),
        eigenvalues=np.array([1.0, 0.9]), n_sets=3, n_observed=4, stamp=10.0,
        source_stamps={"observer/a": 9.9}, positions=positions,
    )  # fmt: skip
    recording = rr.RecordingStream("flowswarm-test")
    memory = recording.memory_recording()
    with recording:
        frame = ve.sets_entities(sets)
        vr.log_frame(frame)
    recording.flush()
    data = memory.drain_as_bytes()
    for path in frame.paths:  # the raster (an image and its placement) included
        assert path.encode() in data, path
