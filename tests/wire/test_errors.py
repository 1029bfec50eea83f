"""zenoh's and pymavlink's refusals as one line with the fix (swarm.wire.errors)."""

import pytest

from swarm.wire import errors

NO_ROUTER = (
    "Unable to connect to any of [Single(tcp/127.0.0.1:7447)]!  at "
    "/root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/zenoh/src/net/runtime/"
    "orchestrator.rs:447."
)
IN_USE = (
    "Can not create a new TCP listener bound to tcp/127.0.0.1:7456: [127.0.0.1:7456: Address "
    "already in use (os error 98) at /root/.cargo/git/x/io/zenoh-link-commons/src/tcp.rs:61.] "
    "at /root/.cargo/git/x/io/zenoh-links/zenoh-link-tcp/src/unicast.rs:338."
)
NOT_JSON5 = (
    'Json5Err(Message { msg: " --> 1:1\\n  |\\n1 | client\\n  | ^---\\n  |\\n  = expected array", '
    "location: Some(Location { line: 1, column: 1 }) }) at /x/zenoh/src/api/config.rs:86."
)


def test_rust_locations_are_dropped():
    assert (
        errors.strip_rust(NO_ROUTER) == "Unable to connect to any of [Single(tcp/127.0.0.1:7447)]!"
    )
    assert errors.without_rust_locations("a\nb at /x/y.rs:3.") == "a\nb"


def test_no_router_says_how_to_start_one():
    message = errors.zenoh_open_message(NO_ROUTER, "mode=client", ["tcp/127.0.0.1:7447"])
    assert message == (
        "no zenoh router answers at tcp/127.0.0.1:7447: start one with "
        "`swarm router -l tcp/127.0.0.1:7447`, or pass `-e ENDPOINT` of a running router"
    )


def test_port_in_use_suggests_a_free_one():
    message = errors.zenoh_open_message(IN_USE, "mode=router", [], free_port=40123)
    assert message.startswith("tcp/127.0.0.1:7456 is already in use")
    assert "`--router tcp/127.0.0.1:40123`" in message and ".rs" not in message


def test_other_zenoh_errors_keep_their_reason_without_paths():
    message = errors.zenoh_open_message("weird thing at /a/b.rs:1.", "mode=peer", [])
    assert message == "cannot open zenoh session (mode=peer): weird thing"


def test_cfg_values_are_json5_strings_need_quotes():
    message = errors.zenoh_setting_message("mode", "client", NOT_JSON5)
    assert message == (
        "--cfg mode:client: the value must be JSON5, where strings need quotes "
        "(e.g. --cfg 'mode:\"client\"')"
    )
    unknown = errors.zenoh_setting_message("foo/bar", "1", 'Str("unknown key") at /x/config.rs:86.')
    assert unknown == "--cfg foo/bar:1: zenoh has no config key 'foo/bar'"


@pytest.mark.parametrize(
    "url",
    ["udpin:0.0.0.0:14550", "udpout:127.0.0.1:14550", "udp:localhost:1", "tcp:host:5760",
     "tcpin:0.0.0.0:5760", "/dev/ttyUSB0", "/dev/ttyUSB0,57600", "COM3", "uds:/tmp/s"],
)  # fmt: skip
def test_accepted_mavlink_urls(url):
    assert errors.mavlink_url_problem(url) is None


@pytest.mark.parametrize(
    ("url", "problem"),
    [
        ("udpin:127.0.0.1:abc", "the port must be a number from 1 to 65535, got 'abc'"),
        ("udpin:127.0.0.1:70000", "the port must be a number from 1 to 65535, got '70000'"),
        ("udp:nohost", "expected HOST:PORT after the scheme"),
        ("foo:bar", "unknown scheme 'foo'"),
        ("/dev/ttyUSB0,fast", "the baud rate must be a number, got 'fast'"),
        ("14550", "not a URL or a device path"),
    ],
)
def test_bad_mavlink_urls_name_the_problem_and_the_forms(url, problem):
    assert errors.mavlink_url_problem(url) == problem
    message = errors.mavlink_url_message(url, problem)
    assert message.startswith(f"bad MAVLink URL {url!r} ({problem}): use udpin:HOST:PORT")
    assert "invalid literal" not in message
