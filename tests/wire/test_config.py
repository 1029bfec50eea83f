import argparse
import json

import pytest

from swarm.wire.config import (
    DEFAULT_ROUTER_ENDPOINT,
    ConfigError,
    add_zenoh_arguments,
    describe_config,
    make_config,
    parse_cfg_item,
    zenoh_config,
)


def get(conf, key):
    return json.loads(conf.get_json(key))


def parse(argv, **kwargs):
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser, **kwargs)
    return parser.parse_args(argv)


def test_make_config_defaults_to_client_without_multicast_scouting():
    conf = make_config()
    assert get(conf, "mode") == "client"
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "scouting/delay") == 0
    assert get(conf, "connect/endpoints") == []


def test_make_config_sets_endpoints_shm_and_extra():
    conf = make_config(
        "peer",
        connect=["tcp/127.0.0.1:7000", "tcp/127.0.0.1:7001"],
        listen=["tcp/127.0.0.1:7002"],
        shared_memory=False,
        extra={"transport/link/tx/lease": 2000, "timestamping/enabled": {"peer": True}},
    )
    assert get(conf, "mode") == "peer"
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7000", "tcp/127.0.0.1:7001"]
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7002"]
    assert get(conf, "transport/shared_memory/enabled") is False
    assert get(conf, "transport/link/tx/lease") == 2000


def test_make_config_multicast_scouting_only_when_asked():
    assert get(make_config(multicast_scouting=True), "scouting/multicast/enabled") is True


def test_cfg_pairs_are_json5_and_applied_last():
    conf = make_config(cfg=[("scouting/multicast/enabled", "true"), ("mode", "'peer'")])
    assert get(conf, "scouting/multicast/enabled") is True
    assert get(conf, "mode") == "peer"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"mode": "server"}, "mode must be one of"),
        ({"extra": {"no/such/key": 1}}, "no/such/key"),
        ({"cfg": [("mode", "{{{")]}, "mode"),
        ({"file": "/nonexistent/zenoh.json5"}, "cannot read zenoh config file"),
    ],
    ids=["bad-mode", "unknown-key", "bad-json5", "missing-file"],
)
def test_make_config_errors_name_the_setting(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        make_config(**kwargs)


def test_config_file_is_read_but_cannot_turn_on_multicast(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text(
        "{ mode: 'peer', // JSON5\n"
        "  connect: { endpoints: ['tcp/127.0.0.1:7010'] },\n"
        "  scouting: { multicast: { enabled: true } } }\n"
    )
    conf = zenoh_config(parse(["-c", str(path)]))
    assert get(conf, "mode") == "peer"
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7010"]  # not our default
    assert get(conf, "scouting/multicast/enabled") is False
    conf = zenoh_config(parse(["-c", str(path), "-m", "client", "-e", "tcp/127.0.0.1:7011"]))
    assert get(conf, "mode") == "client"
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7011"]


def test_flags_default_to_a_client_of_the_local_router():
    conf = zenoh_config(parse([]))
    assert get(conf, "mode") == "client"
    assert get(conf, "connect/endpoints") == [DEFAULT_ROUTER_ENDPOINT]
    assert get(conf, "scouting/multicast/enabled") is False


def test_given_endpoints_replace_the_defaults():
    args = parse(["-e", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2", "-l", "tcp/0.0.0.0:3"])
    conf = zenoh_config(args)
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert get(conf, "listen/endpoints") == ["tcp/0.0.0.0:3"]


def test_all_flags():
    args = parse(
        [
            "-m",
            "peer",
            "--multicast-scouting",
            "--no-shm",
            "--cfg",
            "transport/link/tx/lease:2000",
            "--cfg",
            'connect/endpoints:["tcp/127.0.0.1:9"]',
        ]
    )
    conf = zenoh_config(args)
    assert get(conf, "mode") == "peer"
    assert get(conf, "scouting/multicast/enabled") is True
    assert get(conf, "transport/shared_memory/enabled") is False
    assert get(conf, "transport/link/tx/lease") == 2000
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:9"]


def test_no_multicast_scouting_is_accepted_and_exclusive(capsys):
    assert zenoh_config(parse(["--no-multicast-scouting"]))
    with pytest.raises(SystemExit):
        parse(["--no-multicast-scouting", "--multicast-scouting"])


def test_fixed_mode_programs_have_no_mode_flag_and_keep_their_mode(tmp_path):
    kwargs = dict(default_mode="router", default_connect=(), default_listen=("tcp/127.0.0.1:5",))
    with pytest.raises(SystemExit):
        parse(["-m", "peer"], mode_flag=False, **kwargs)
    conf = zenoh_config(parse([], mode_flag=False, **kwargs))
    assert get(conf, "mode") == "router"
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:5"]
    path = tmp_path / "z.json5"
    path.write_text("{mode: 'peer'}")
    assert (
        get(zenoh_config(parse(["-c", str(path)], mode_flag=False, **kwargs)), "mode") == "router"
    )


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("mode:'peer'", ("mode", "'peer'")),
        ('connect/endpoints:["tcp/1.2.3.4:5"]', ("connect/endpoints", '["tcp/1.2.3.4:5"]')),
        ("/transport/link/tx/lease/:2000", ("transport/link/tx/lease", "2000")),
    ],
)
def test_parse_cfg_item(text, expected):
    assert parse_cfg_item(text) == expected


@pytest.mark.parametrize("text", ["mode", ":1", "mode:"])
def test_parse_cfg_item_refuses(text):
    with pytest.raises(argparse.ArgumentTypeError, match="KEY:VALUE"):
        parse_cfg_item(text)


def test_describe_config():
    text = describe_config(make_config("client", connect=["tcp/127.0.0.1:7447"]))
    assert text == "mode=client connect=['tcp/127.0.0.1:7447'] listen=[]"
    assert "listen=['tcp/[::]:7447']" in describe_config(make_config("router"))


def test_every_process_gets_the_liveness_settings_unless_its_file_says_otherwise(tmp_path):
    """A hung process is noticed only when ITS lease expires, so every config needs it."""
    from swarm.wire.presence import LEASE_MS

    assert json.loads(make_config("client").get_json("transport/link/tx/lease")) == LEASE_MS
    overridden = make_config("client", extra={"transport/link/tx/lease": 5000})
    assert json.loads(overridden.get_json("transport/link/tx/lease")) == 5000
    own = tmp_path / "zenoh.json5"
    own.write_text('{ mode: "client", transport: { link: { tx: { lease: 7000 } } } }')
    from_file = make_config(file=own)
    assert json.loads(from_file.get_json("transport/link/tx/lease")) == 7000
