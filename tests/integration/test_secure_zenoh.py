"""A secure zenoh deployment on a real router: mutual TLS and access control.

One `swarm router` on ``tls/localhost:<free port>`` holds certificates made by
swarm.app.certs and the access rules made for its identities by swarm.app.access; raw zenoh
clients then try to connect and to publish. A denied message is simply not forwarded, so
every "cannot publish" check puts the forbidden messages first and then one the same
session may send (a marker): the router forwards one session's messages in order, so
once the marker has arrived, anything allowed before it would have arrived too. The last
test runs deploy/secure.toml end to end with `swarm up`.
"""

import contextlib
import json
import shutil
import threading
import time
from pathlib import Path

import pytest
import zenoh
from support import REPO_ROOT, RunningProcess, pick_free_port, swarm_command

from swarm.app import access, certs, certs_cli
from swarm.app import router as router_mod
from swarm.wire import keys
from swarm.wire.config import TlsFiles, make_config

pytestmark = pytest.mark.integration

I = certs.Identity
SOUTH, NORTH = I("observer", "south"), I("observer", "north")
FUSION, PLANNER, BOAT = I("fusion", "fusion"), I("planner", "planner"), I("boat", "1")
IDENTITIES = [I("router", "test-router"), certs.MONITOR, FUSION, SOUTH, NORTH, PLANNER, BOAT]
WAIT = 10.0  # generous: passing tests never wait this long


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """(good, rogue): this deployment's certificate directory and another CA's."""
    good = tmp_path_factory.mktemp("certs")
    certs.ensure_certificates(good, IDENTITIES)
    (good / certs_cli.ACL_FILE).write_text(access.access_control_json5(IDENTITIES))
    rogue = tmp_path_factory.mktemp("rogue")
    certs.ensure_certificates(rogue, [SOUTH, certs.MONITOR])  # same names, another CA
    return good, rogue


@pytest.fixture(scope="module")
def secure_router(pki):
    """A `swarm router` on TLS only with the module's rules; must exit 0 at the end."""
    good, _ = pki
    port = pick_free_port()
    endpoint = f"tls/localhost:{port}"
    own = certs.paths(good, I("router", "test-router"))
    process = RunningProcess(
        swarm_command(
            "router", "--id", "test-router", "-l", endpoint, "--no-shm", *own.args(),
            "--acl", str(good / certs_cli.ACL_FILE),
        ),
        name=f"secure router :{port}",
    )  # fmt: skip
    try:
        process.wait_for_line(r"access control on: default deny")
        process.wait_for_line(r"router test-router ready")
    except BaseException:
        process.kill()
        raise
    yield endpoint, port
    code = process.stop()
    assert code == 0, f"router exited with {code}; output:\n{process.output}"


def tls_config(endpoint, directory: Path, identity: I | None, *, ca: Path | None = None, **extra):
    """A client config with ``directory``'s certificate of ``identity`` (None: none)."""
    p = certs.paths(directory, identity or certs.MONITOR)
    files = TlsFiles(ca or p.ca, p.cert if identity else None, p.key if identity else None)
    return make_config("client", connect=[endpoint], shared_memory=False, tls=files, extra=extra)


@pytest.fixture
def connect(pki, secure_router):
    """``connect(identity) -> zenoh.Session`` with the deployment's certificate."""
    good, _ = pki
    endpoint, _ = secure_router
    sessions = []

    def open_(identity: I) -> zenoh.Session:
        session = zenoh.open(tls_config(endpoint, good, identity))
        sessions.append(session)
        return session

    yield open_
    for session in reversed(sessions):
        session.close()


class Heard:
    """Samples a subscriber received, and a wait for one key."""

    def __init__(self):
        self.keys: list[str] = []
        self._cond = threading.Condition()

    def __call__(self, sample) -> None:
        with self._cond:
            self.keys.append(str(sample.key_expr))
            self._cond.notify_all()

    def wait_for(self, key: str, timeout: float = WAIT) -> list[str]:
        """Everything heard up to and including ``key``; fails if it does not come."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while key not in self.keys:
                left = deadline - time.monotonic()
                assert left > 0, f"{key} never arrived; heard {self.keys}"
                self._cond.wait(left)
            return self.keys[: self.keys.index(key) + 1]


@pytest.fixture
def monitor(connect):
    """A read-only client hearing everything on fleet/** (data and presence)."""
    session = connect(certs.MONITOR)
    heard, presence = Heard(), Heard()
    subscriber = session.declare_subscriber(f"{keys.ROOT}/**", heard)
    tokens = session.liveliness().declare_subscriber(keys.ALL_PRESENCE, presence)
    yield session, heard, presence
    tokens.undeclare()
    subscriber.undeclare()


# --------------------------------------------------------------------------------------
# Who may connect


REFUSED = {
    "no certificate": lambda good, rogue: {"directory": good, "identity": None},
    "no certificate, mtls on": lambda good, rogue: {
        "directory": good,
        "identity": None,
        "transport__link__tls__enable_mtls": True,
    },
    "certificate of another CA": lambda good, rogue: {
        "directory": rogue,
        "identity": SOUTH,
        "ca": good / "ca.pem",
    },
    "another CA altogether": lambda good, rogue: {"directory": rogue, "identity": SOUTH},
}


@pytest.mark.parametrize("case", list(REFUSED))
def test_clients_without_a_certificate_of_the_ca_cannot_connect(pki, secure_router, case):
    good, rogue = pki
    endpoint, _ = secure_router
    options = REFUSED[case](good, rogue)
    extra = {k.replace("__", "/"): options.pop(k) for k in list(options) if "__" in k}
    conf = tls_config(endpoint, options["directory"], options["identity"], ca=options.get("ca"))
    for key, value in extra.items():
        conf.insert_json5(key, json.dumps(value))
    started = time.monotonic()
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()
    assert time.monotonic() - started < WAIT  # refused at once, not after a timeout


def test_plain_tcp_is_not_listened_on(secure_router):
    _, port = secure_router
    conf = make_config("client", connect=[f"tcp/localhost:{port}"], shared_memory=False)
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()


def test_a_client_with_a_valid_certificate_connects(connect):
    session = connect(SOUTH)
    assert len(session.info.routers_zid()) == 1


# --------------------------------------------------------------------------------------
# What each may do


def test_a_certificate_reads_only_what_its_role_needs(connect):
    """A boat's certificate gets no observer's history and hears no observation; the
    fusion's (and the monitor's) get both; the planner's hears the sets, not the sensors."""
    south, fusion, boat, planner = connect(SOUTH), connect(FUSION), connect(BOAT), connect(PLANNER)
    history = keys.observer_history_key("south")
    queryable = south.declare_queryable(history, lambda q: q.reply(history, b"south batch"))
    heard = {name: Heard() for name in ("fusion", "boat", "planner")}
    subscribers = [
        session.declare_subscriber(keys.ALL_OBSERVATIONS, heard[name])
        for name, session in (("fusion", fusion), ("boat", boat), ("planner", planner))
    ]

    def ask(session) -> list[bytes]:
        replies = session.get(f"{history}?after=0", timeout=2.0)
        return [r.ok.payload.to_bytes() for r in replies if r.ok]

    deadline = time.monotonic() + WAIT
    while not (got := ask(fusion)):  # once the router knows the queryable
        assert time.monotonic() < deadline, "the fusion never got south's history"
    assert got == [b"south batch"]
    assert ask(boat) == [] and ask(planner) == []
    observation = keys.observations_key("south")
    publisher = south.declare_publisher(observation)
    deadline = time.monotonic() + WAIT
    while observation not in heard["fusion"].keys:
        publisher.put(b"batch")
        assert time.monotonic() < deadline, "the fusion never heard south"
        time.sleep(0.1)
    publisher.put(b"batch")
    heard["fusion"].wait_for(observation)
    time.sleep(1.0)  # the others had as long as the fusion needed, and more
    assert heard["boat"].keys == [] and heard["planner"].keys == []
    for entity in (publisher, queryable, *subscribers):
        entity.undeclare()


def test_an_observer_cannot_publish_on_another_robots_key_sets_or_boats(connect, monitor):
    _, heard, presence = monitor
    south = connect(SOUTH)
    forbidden = [
        keys.observations_key("north"),
        keys.FUSION_SETS_KEY,
        keys.boat_mavlink_in_key("1"),
        keys.WORLD_TRUTH_KEY,
        keys.ALL_OBSERVATIONS,  # a wildcard would reach every observer's subscribers
    ]
    for key in forbidden:
        south.put(key, b"spoofed")
    own = keys.observations_key("south")
    south.put(own, b"mine")
    assert heard.wait_for(own) == [own]  # nothing forbidden got through before it

    spoofed = south.liveliness().declare_token(keys.presence_key("fusion", "fusion"))
    token = south.liveliness().declare_token(keys.presence_key("observer", "south"))
    assert presence.wait_for(keys.presence_key("observer", "south")) == [
        keys.presence_key("observer", "south")
    ]
    token.undeclare()
    spoofed.undeclare()


def test_only_the_planner_sends_to_boats(connect, monitor):
    _, heard, _ = monitor
    boat, planner, south = connect(BOAT), connect(PLANNER), connect(SOUTH)
    inbound = keys.boat_mavlink_in_key("1")
    frames = Heard()
    boat_sub = boat.declare_subscriber(inbound, frames)
    # The boat's subscription is in place once its own frames reach the monitor.
    boat.put(inbound, b"boat to itself")  # denied: explicit rule
    boat.put(keys.boat_mavlink_out_key("1"), b"telemetry")
    assert heard.wait_for(keys.boat_mavlink_out_key("1")) == [keys.boat_mavlink_out_key("1")]

    south.put(inbound, b"observer to boat")  # denied
    south.put(keys.observations_key("south"), b"marker")
    assert keys.observations_key("south") in heard.wait_for(keys.observations_key("south"))

    planner.put(inbound, b"mission")  # allowed
    planner.put(keys.mission_status_key("1"), b"marker")
    assert frames.wait_for(inbound) == [inbound]  # the boat has its mission
    assert heard.wait_for(keys.mission_status_key("1")).count(inbound) == 1  # the planner's only
    boat_sub.undeclare()


def test_only_the_fusion_publishes_sets_and_answers_queries(connect, monitor):
    session, heard, _ = monitor
    south, fusion = connect(SOUTH), connect(FUSION)
    fake = south.declare_queryable(keys.FUSION_QUERY_KEY, lambda q: q.reply(q.key_expr, b"fake"))
    south.put(keys.FUSION_SETS_KEY, b"fake sets")
    south.put(keys.observations_key("south"), b"marker")
    heard.wait_for(keys.observations_key("south"))
    assert [r.ok for r in session.get(keys.FUSION_QUERY_KEY, timeout=2.0)] == []

    real = fusion.declare_queryable(keys.FUSION_QUERY_KEY, lambda q: q.reply(q.key_expr, b"real"))
    fusion.put(keys.FUSION_SETS_KEY, b"sets")
    assert heard.wait_for(keys.FUSION_SETS_KEY).count(keys.FUSION_SETS_KEY) == 1
    replies = [r.ok.payload.to_bytes() for r in session.get(keys.FUSION_QUERY_KEY, timeout=5.0)]
    assert replies == [b"real"]
    real.undeclare()
    fake.undeclare()


def test_history_replies_come_only_from_their_own_observer(connect):
    """A restarted fusion asks ``fleet/observer/*/history``: an observer may answer for
    itself, not pass off batches as another's. An error reply ("history truncated") is
    checked by zenoh against the query's key expression, so it passes for a query on the
    observer's own key, and is dropped for the wildcard query (measured: zenoh 1.10.2)."""
    south, north, fusion = connect(SOUTH), connect(NORTH), connect(FUSION)

    def south_answers(query):
        query.reply(keys.observer_history_key("south"), b"south batch")
        with contextlib.suppress(zenoh.ZError):  # zenoh itself refuses it on south's own key
            query.reply(keys.observer_history_key("north"), b"forged north batch")
        query.reply_err(b"history truncated")

    def north_answers(query):
        query.reply(keys.observer_history_key("north"), b"north batch")

    queryables = [
        south.declare_queryable(keys.observer_history_key("south"), south_answers),
        north.declare_queryable(keys.observer_history_key("north"), north_answers),
    ]

    def ask(selector):
        replies = fusion.get(
            selector,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=5.0,
        )
        return sorted(
            (str(r.ok.key_expr), r.ok.payload.to_bytes())
            if r.ok
            else ("error", r.err.payload.to_bytes())
            for r in replies
        )

    # Both queryables are known to the router once the wildcard query reaches both.
    deadline = time.monotonic() + WAIT
    while len(got := ask(f"{keys.ALL_OBSERVER_HISTORY}?after=1.0")) < 2:
        assert time.monotonic() < deadline, got
    assert got == [
        (keys.observer_history_key("north"), b"north batch"),
        (keys.observer_history_key("south"), b"south batch"),
    ]
    started = time.monotonic()
    assert ask(f"{keys.observer_history_key('south')}?after=1.0") == [
        ("error", b"history truncated"),
        (keys.observer_history_key("south"), b"south batch"),
    ]
    assert time.monotonic() - started < 4.0  # every reply came, not the 5 s timeout
    for queryable in queryables:
        queryable.undeclare()


def test_a_router_without_its_files_fails_with_a_clear_message(tmp_path, caplog):
    parser = router_mod.argparse.ArgumentParser()
    router_mod.add_arguments(parser)
    missing = tmp_path / "ca.pem"
    args = parser.parse_args(
        ["-l", f"tls/localhost:{pick_free_port()}", "--tls-ca", str(missing),
         "--tls-cert", str(missing), "--tls-key", str(missing)]
    )  # fmt: skip
    assert router_mod.run(args) == 2  # a usage error
    assert "no such file" in caplog.text and "swarm certs" in caplog.text


# --------------------------------------------------------------------------------------
# The scenario


def test_secure_scenario_runs_normally(tmp_path):
    scenario = tmp_path / "secure.toml"
    shutil.copy(REPO_ROOT / "deploy" / "secure.toml", scenario)  # certs go beside the copy
    made = RunningProcess(
        swarm_command("certs", str(tmp_path / "secure" / "certs"), "--scenario", str(scenario)),
        name="swarm certs",
    )
    assert made.wait(timeout=30.0) == 0, made.output
    summary_file = tmp_path / "secure.json"
    endpoint = f"tls/localhost:{pick_free_port()}"
    launcher = RunningProcess(
        swarm_command("up", str(scenario), "--router", endpoint, "--out", str(summary_file)),
        name="swarm up secure",
    )
    code = launcher.wait(timeout=120.0)
    output = launcher.output
    assert code == 0, output
    summary = json.loads(summary_file.read_text())
    assert summary["ended_by"] == "done", output
    processes = {p["name"]: p for p in summary["processes"]}
    assert set(processes) == {
        "router",
        "fusion",
        "observer/south",
        "observer/north",
        "observer/centre",
        "glider/g1",
        "world",
    }
    for p in processes.values():
        assert p["exit_code"] == 0 and p["ok"], p
    assert "access control on: default deny" in output
    assert "mutual TLS on" in output
    fusion = summary["fusion"]
    assert fusion["updates_published"] >= 20, fusion  # 40 steps; measured 40
    assert fusion["updates_received"] >= 20, fusion  # the monitor, as monitor/launcher
    assert fusion["ari_vs_offline_truth"] > 0.7, fusion  # measured 0.93
    stats = fusion["stats"]
    assert sum(stats["rejected"].values()) == 0, stats
    # Every observer's and the glider's messages passed the router's rules.
    assert set(stats["sources"]["seen"]) == {n for n in processes if "/" in n}, stats
