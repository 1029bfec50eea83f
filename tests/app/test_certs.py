"""Certificates, access rules, TLS flags and secure scenarios, without a router.

The access rules are checked here by a small evaluator of zenoh's semantics (explicit
deny > explicit allow > default; a rule applies when its key expression includes the
message's); tests/integration/test_secure_zenoh.py checks the same rules on a real
router.
"""

import argparse
import datetime
import ipaddress
import json
import shutil
import stat
import sys
from pathlib import Path

import pytest
import zenoh

from swarm.app import access, certs, certs_cli
from swarm.app import scenario as sc
from swarm.wire import keys
from swarm.wire.config import ConfigError, TlsFiles, add_zenoh_arguments, make_config, zenoh_config

# The checks read certificates with the cryptography package (a dependency of the project).
cryptography = pytest.importorskip("cryptography")
x509 = pytest.importorskip("cryptography.x509")
ExtendedKeyUsageOID = x509.oid.ExtendedKeyUsageOID
NameOID = x509.oid.NameOID

REPO_ROOT = Path(__file__).resolve().parents[2]
SECURE = REPO_ROOT / "deploy" / "secure.toml"
I = certs.Identity
BACKENDS = [
    "cryptography",
    pytest.param(
        "openssl",
        marks=pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl program"),
    ),
]


def load_cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def common_name(cert: x509.Certificate) -> str:
    return cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value


def sans(cert: x509.Certificate) -> set[str]:
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return {str(n.value) for n in names}


# --------------------------------------------------------------------------------------
# Identities


def test_identity_names_and_files():
    south = I("observer", "south")
    assert (south.common_name, south.stem, str(south)) == (
        "observer/south",
        "observer.south",
        "observer/south",
    )
    assert certs.parse_identity("boat/1") == I("boat", "1")
    p = certs.paths("/d", south)
    assert (p.ca, p.cert, p.key) == (
        Path("/d/ca.pem"),
        Path("/d/observer.south.pem"),
        Path("/d/observer.south.key"),
    )
    assert p.args() == (
        "--tls-ca",
        "/d/ca.pem",
        "--tls-cert",
        "/d/observer.south.pem",
        "--tls-key",
        "/d/observer.south.key",
    )


@pytest.mark.parametrize(
    "text", ["observer", "observer/", "/south", "observer/a/b", "observer/*", "presence/x"]
)
def test_bad_identities_are_refused(text):
    with pytest.raises(keys.KeyExprError):
        certs.parse_identity(text)


def test_identities_that_would_share_files_are_refused():
    assert certs.unique_identities([I("a", "b"), I("a", "b")]) == (I("a", "b"),)
    with pytest.raises(certs.CertError, match="share the file names"):
        certs.unique_identities([I("a.b", "c"), I("a", "b.c")])


# --------------------------------------------------------------------------------------
# Certificates


@pytest.mark.parametrize("backend", BACKENDS)
def test_certificates_are_signed_by_the_ca_for_localhost(tmp_path, backend):
    odd = I("process", "a+b,c=d")  # characters openssl's -subj would parse
    ids = [I("router", "router"), I("observer", "south"), odd]
    report = certs.ensure_certificates(
        tmp_path, ids, hosts=["router.example", "10.1.2.3"], backend=backend
    )
    assert report.ca_created and report.created == ids and report.kept == []
    assert report.backend == backend
    ca = load_cert(tmp_path / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for identity in ids:
        p = certs.paths(tmp_path, identity)
        cert = load_cert(p.cert)
        cert.verify_directly_issued_by(ca)  # raises if not signed by the CA
        assert common_name(cert) == identity.common_name
        assert sans(cert) >= {"localhost", "127.0.0.1", "router.example", "10.1.2.3"}
        assert ipaddress.ip_address("127.0.0.1") in cert.extensions.get_extension_for_class(
            x509.SubjectAlternativeName
        ).value.get_values_for_type(x509.IPAddress)
        usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(usage)
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        left = cert.not_valid_after_utc - datetime.datetime.now(datetime.UTC)
        assert datetime.timedelta(days=360) < left <= datetime.timedelta(days=366)
        assert stat.S_IMODE(p.key.stat().st_mode) == 0o600
    assert stat.S_IMODE((tmp_path / "ca.key").stat().st_mode) == 0o600
    hosts = ["router.example", "10.1.2.3"]
    assert certs.ensure_certificates(tmp_path, ids, hosts=hosts, backend=backend).kept == ids


@pytest.mark.parametrize("backend", BACKENDS)
def test_valid_certificates_are_kept_and_bad_ones_issued_again(tmp_path, backend):
    south, north, fusion = I("observer", "south"), I("observer", "north"), I("fusion", "fusion")
    certs.ensure_certificates(tmp_path, [south, north, fusion], backend=backend)
    before = {i: certs.paths(tmp_path, i).cert.read_bytes() for i in (south, north, fusion)}
    ca_before = (tmp_path / "ca.pem").read_bytes()

    # north's key is lost; fusion's certificate is one of another CA.
    certs.paths(tmp_path, north).key.unlink()
    rogue = tmp_path / "rogue"
    certs.ensure_certificates(rogue, [fusion], backend=backend)
    shutil.copy(certs.paths(rogue, fusion).cert, certs.paths(tmp_path, fusion).cert)
    shutil.copy(certs.paths(rogue, fusion).key, certs.paths(tmp_path, fusion).key)

    report = certs.ensure_certificates(tmp_path, [south, north, fusion], backend=backend)
    assert not report.ca_created and (tmp_path / "ca.pem").read_bytes() == ca_before
    assert report.kept == [south] and report.created == [north, fusion]
    assert certs.paths(tmp_path, south).cert.read_bytes() == before[south]
    ca = load_cert(tmp_path / "ca.pem")
    for identity in (north, fusion):
        load_cert(certs.paths(tmp_path, identity).cert).verify_directly_issued_by(ca)

    # A new host name, --renew, and a new CA each issue again.
    assert certs.ensure_certificates(tmp_path, [south], hosts=["h1"]).created == [south]
    assert certs.ensure_certificates(tmp_path, [south], hosts=["h1"], renew=True).created == [south]
    (tmp_path / "ca.key").unlink()
    report = certs.ensure_certificates(tmp_path, [south, north], backend=backend)
    assert report.ca_created and report.created == [south, north]


def test_backends_read_each_others_certificates(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("no openssl program")
    south = I("observer", "south")
    certs.ensure_certificates(tmp_path / "a", [south], backend="openssl")
    assert certs.ensure_certificates(tmp_path / "a", [south], backend="cryptography").kept == [
        south
    ]
    certs.ensure_certificates(tmp_path / "b", [south], backend="cryptography")
    assert certs.ensure_certificates(tmp_path / "b", [south], backend="openssl").kept == [south]


def test_openssl_makes_them_when_the_package_is_missing(tmp_path, monkeypatch):
    if shutil.which("openssl") is None:
        pytest.skip("no openssl program")
    monkeypatch.setitem(sys.modules, "cryptography", None)  # import now raises ImportError
    report = certs.ensure_certificates(tmp_path, [I("observer", "south")])
    assert report.backend == "openssl" and report.created == [I("observer", "south")]
    with pytest.raises(certs.CertError, match="not installed"):
        certs.ensure_certificates(tmp_path, [], backend="cryptography")


@pytest.mark.parametrize("host", ["", "bad host", "-x.example", "a..b", "x" * 64])
def test_bad_hosts_are_refused(tmp_path, host):
    with pytest.raises(certs.CertError, match="host"):
        certs.ensure_certificates(tmp_path, [I("router", "router")], hosts=[host])


def test_bad_days_and_backend_are_refused(tmp_path):
    with pytest.raises(certs.CertError, match="days"):
        certs.ensure_certificates(tmp_path, [], days=0)
    with pytest.raises(certs.CertError, match="backend"):
        certs.ensure_certificates(tmp_path, [], backend="gnutls")


# --------------------------------------------------------------------------------------
# Access control, by an evaluator of zenoh's rules


def allowed(acl, name: str | None, message: str, key: str, flow: str = "ingress") -> bool:
    """What zenoh decides for ``message`` on ``key`` from the certificate ``name``."""
    subjects = {"anyone"} | {
        s["id"] for s in acl["subjects"] if name in s.get("cert_common_names", [name])
    }
    rules = {r["id"]: r for r in acl["rules"]}
    applying = [
        rules[r] for p in acl["policies"] if set(p["subjects"]) & subjects for r in p["rules"]
    ]
    target = zenoh.KeyExpr(key)
    hits = [
        r["permission"]
        for r in applying
        if message in r["messages"]
        and flow in r["flows"]
        and any(zenoh.KeyExpr(k).includes(target) for k in r["key_exprs"])
    ]
    if "deny" in hits:
        return False
    return "allow" in hits or acl["default_permission"] == "allow"


IDS = [
    I("router", "router"),
    certs.MONITOR,
    I("fusion", "fusion"),
    I("observer", "south"),
    I("observer", "north"),
    I("glider", "g1"),
    I("world", "world"),
    I("planner", "planner"),
    I("boat", "1"),
    I("boat", "2"),
]


@pytest.fixture(scope="module")
def acl():
    return access.access_control(IDS)


def test_acl_is_well_formed(acl):
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rule_ids = [r["id"] for r in acl["rules"]]
    subject_ids = [s["id"] for s in acl["subjects"]]
    assert len(set(rule_ids)) == len(rule_ids) and len(set(subject_ids)) == len(subject_ids)
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= set(rule_ids)
        assert set(policy["subjects"]) <= set(subject_ids)
    for rule in acl["rules"]:
        assert set(rule["messages"]) <= set(access.MESSAGES)
        for expr in rule["key_exprs"]:
            zenoh.KeyExpr(expr)  # valid key expressions
    assert {s["id"] for s in acl["subjects"]} == {"anyone"} | {i.common_name for i in IDS}
    text = access.access_control_json5(IDS)
    assert json.loads(text.split("\n", 1)[1]) == acl


def test_each_robot_publishes_only_on_its_own_keys(acl):
    south = "observer/south"
    assert allowed(acl, south, "put", keys.observations_key("south"))
    assert allowed(acl, south, "declare_queryable", keys.observer_history_key("south"))
    assert allowed(acl, south, "reply", keys.observer_history_key("south"))
    assert allowed(acl, south, "liveliness_token", keys.presence_key("observer", "south"))
    for key in (
        keys.observations_key("north"),
        keys.ALL_OBSERVATIONS,  # a wildcard put would reach every observer's key
        keys.glider_fix_key("g1"),
        keys.WORLD_TRUTH_KEY,
        keys.FUSION_SETS_KEY,
        keys.boat_mavlink_in_key("1"),
        keys.boat_mavlink_out_key("1"),
        keys.mission_status_key("1"),
    ):
        assert not allowed(acl, south, "put", key), key
        assert not allowed(acl, south, "delete", key), key
    assert not allowed(acl, south, "liveliness_token", keys.presence_key("fusion", "fusion"))
    assert not allowed(acl, south, "declare_queryable", keys.FUSION_QUERY_KEY)
    assert allowed(acl, "glider/g1", "put", keys.glider_fix_key("g1"))
    assert not allowed(acl, "glider/g1", "put", keys.glider_fix_key("g2"))
    assert allowed(acl, "world", "put", keys.WORLD_TRUTH_KEY) is False  # CN is world/world
    assert allowed(acl, "world/world", "put", keys.WORLD_TRUTH_KEY)


def test_only_the_fusion_publishes_sets_and_serves_queries(acl):
    for name in (i.common_name for i in IDS):
        can = name in ("fusion/fusion", "router/router")
        assert allowed(acl, name, "put", keys.FUSION_SETS_KEY) is can, name
        assert allowed(acl, name, "declare_queryable", keys.FUSION_QUERY_KEY) is can, name
        assert allowed(acl, name, "reply", keys.FUSION_QUERY_KEY) is can, name
    for name in ("planner/planner", "monitor/launcher"):  # those whose role asks it
        assert allowed(acl, name, "query", keys.FUSION_QUERY_KEY), name
    assert not allowed(acl, "boat/1", "query", keys.FUSION_QUERY_KEY)


def test_only_the_planner_sends_to_boats(acl):
    for name in (i.common_name for i in IDS):
        can = name in ("planner/planner", "router/router")
        assert allowed(acl, name, "put", keys.boat_mavlink_in_key("1")) is can, name
    assert allowed(acl, "planner/planner", "put", keys.mission_status_key("1"))
    assert allowed(acl, "boat/1", "put", keys.boat_mavlink_out_key("1"))
    assert not allowed(acl, "boat/1", "put", keys.boat_mavlink_in_key("1"))  # explicit deny
    assert not allowed(acl, "boat/1", "put", keys.boat_mavlink_out_key("2"))
    assert not allowed(acl, "planner/planner", "put", keys.boat_mavlink_out_key("1"))


def test_anyone_of_the_ca_may_watch_presence_and_receive(acl):
    for name in ("monitor/launcher", "observer/south", "boat/1", "someone/else"):
        for message in ("declare_liveliness_subscriber", "liveliness_query"):
            assert allowed(acl, name, message, keys.ALL_PRESENCE), (name, message)
        for message in access.MESSAGES:
            assert allowed(acl, name, message, keys.FUSION_SETS_KEY, flow="egress")
    for message in ("put", "liveliness_token", "declare_queryable"):
        assert not allowed(acl, "monitor/launcher", message, keys.FUSION_SETS_KEY)
        assert not allowed(acl, "someone/else", message, keys.presence_key("someone", "else"))


READS = {  # certificate -> (keys it must read, keys it must not)
    "boat/1": (
        [keys.boat_mavlink_in_key("1")],
        [keys.observer_history_key("south"), keys.ALL_OBSERVATIONS, keys.WORLD_TRUTH_KEY,
         keys.FUSION_SETS_KEY, keys.boat_mavlink_out_key("2"), "fleet/**"],
    ),
    "observer/south": (  # an adaptive observer reads the sets, the claims and the goals
        [keys.WORLD_TRUTH_KEY, keys.FUSION_SETS_KEY, keys.observer_claim_key("north"),
         keys.ALL_MISSION_STATUS],
        [keys.observer_history_key("north"), keys.ALL_OBSERVATIONS, keys.FUSION_QUERY_KEY],
    ),
    "glider/g1": ([keys.WORLD_TRUTH_KEY], [keys.observer_history_key("south")]),
    "fusion/fusion": (
        [keys.ALL_OBSERVATIONS, keys.ALL_OBSERVER_HISTORY, keys.observer_history_key("south"),
         keys.ALL_GLIDER_FIXES, keys.ALL_GLIDER_HISTORY],
        [keys.WORLD_TRUTH_KEY, keys.ALL_BOATS_OUT, "fleet/**"],
    ),
    "planner/planner": (
        [keys.FUSION_SETS_KEY, keys.FUSION_QUERY_KEY, keys.ALL_BOATS_OUT],
        [keys.ALL_OBSERVER_HISTORY, keys.ALL_OBSERVATIONS, keys.WORLD_TRUTH_KEY],
    ),
    "world/world": ([], [keys.ALL_OBSERVATIONS, keys.FUSION_SETS_KEY]),
    "monitor/launcher": (["fleet/**", keys.ALL_OBSERVER_HISTORY], []),
    "router/router": (["fleet/**"], []),
    "someone/else": ([], [keys.FUSION_SETS_KEY, keys.ALL_OBSERVATIONS]),
}  # fmt: skip


@pytest.mark.parametrize("name", list(READS))
def test_a_certificate_reads_only_what_its_role_subscribes_to(acl, name):
    must, must_not = READS[name]
    for message in ("declare_subscriber", "query"):
        for key in must:
            assert allowed(acl, name, message, key), (message, key)
        for key in must_not:
            assert not allowed(acl, name, message, key), (message, key)


# --------------------------------------------------------------------------------------
# TLS flags (swarm/wire/config.py)


def get(conf, key):
    return json.loads(conf.get_json(key))


@pytest.fixture(scope="module")
def cert_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    certs.ensure_certificates(d, [I("observer", "south")])
    return d


def test_tls_flags_set_mutual_tls(cert_dir):
    p = certs.paths(cert_dir, I("observer", "south"))
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    conf = zenoh_config(parser.parse_args(["-e", "tls/localhost:7999", *p.args()]))
    tls = "transport/link/tls"
    assert get(conf, "connect/endpoints") == ["tls/localhost:7999"]
    assert get(conf, f"{tls}/root_ca_certificate") == str(p.ca)
    assert get(conf, f"{tls}/connect_certificate") == str(p.cert)
    assert get(conf, f"{tls}/connect_private_key") == str(p.key)
    assert get(conf, f"{tls}/listen_certificate") == str(p.cert)
    assert get(conf, f"{tls}/enable_mtls") is True
    plain = zenoh_config(parser.parse_args([]))
    assert get(plain, f"{tls}/enable_mtls") is not True
    assert get(plain, f"{tls}/root_ca_certificate") is None


def test_tls_files_are_checked(cert_dir, tmp_path):
    p = certs.paths(cert_dir, I("observer", "south"))
    assert len(TlsFiles(ca=p.ca).settings()) == 1  # a client that only checks the router
    with pytest.raises(ConfigError, match="go together"):
        make_config(tls=TlsFiles(p.ca, p.cert, None))
    with pytest.raises(ConfigError, match="needs --tls-ca"):
        make_config(tls=TlsFiles(None, p.cert, p.key))
    with pytest.raises(ConfigError, match="no such file"):
        make_config(tls=TlsFiles(tmp_path / "missing.pem", p.cert, p.key))


# --------------------------------------------------------------------------------------
# Secure scenarios (swarm/app/scenario)

SECURE_BASE = {
    "scenario": {"name": "s", "router": "tls/localhost:7999", "zenoh_args": ["--no-shm"]},
    "security": {"certs": "c", "extra": ["planner/planner"]},
    "world": {"flow": "double_gyre", "particles": 50, "dt": 0.1, "rate": 10.0, "steps": 5},
    "estimator": {"n_sets": 3},
    "observer": [{"id": "o1", "fov": [0.0, 1.0, 0.0, 1.0]}],
    "process": [
        {"name": "boat-1", "role": "boat", "swarm": "boat", "args": ["--id", "1"]},
        {"name": "tool", "exec": ["{python}", "-c", "pass", "{certs}/ca.pem"]},
    ],
}


def test_secure_scenario_gives_each_process_its_certificate(tmp_path):
    s = sc.from_dict(SECURE_BASE, base=tmp_path)
    assert s.security == sc.SecuritySpec(tmp_path / "c", (I("planner", "planner"),))
    assert sc.identities(s) == (
        I("router", "router"),
        certs.MONITOR,
        I("fusion", "fusion"),
        I("observer", "o1"),
        I("boat", "1"),
        I("process", "tool"),
        I("world", "world"),
        I("planner", "planner"),
    )
    monitor = certs.paths(tmp_path / "c", certs.MONITOR).args()
    assert s.zenoh_args == ("--no-shm", *monitor)  # the launcher's monitor connects so
    plans = {p.name: p for p in sc.plan(s, python="PY")}
    for name, identity in (
        ("fusion", I("fusion", "fusion")),
        ("observer/o1", I("observer", "o1")),
        ("boat-1", I("boat", "1")),
        ("world", I("world", "world")),
    ):
        own = certs.paths(tmp_path / "c", identity).args()
        argv = plans[name].argv
        assert argv[-len(own) - 2 :] == ("tls/localhost:7999", "--no-shm", *own), name
        assert str(certs.paths(tmp_path / "c", certs.MONITOR).cert) not in argv
    assert plans["tool"].argv[-1] == f"{tmp_path / 'c'}/ca.pem"
    router = plans["router"].argv
    assert router[router.index("--tls-cert") + 1] == str(tmp_path / "c" / "router.router.pem")
    acl_arg = router[router.index("--cfg") + 1]
    key, _, value = acl_arg.partition(":")
    assert key == "access_control"
    assert json.loads(value) == access.access_control(sc.identities(s))


def test_secure_scenario_moves_to_another_certificate_directory(tmp_path):
    s = sc.from_dict(SECURE_BASE, base=tmp_path).with_certs(tmp_path / "elsewhere")
    assert s.security.certs == tmp_path / "elsewhere"
    assert s.zenoh_args == ("--no-shm", *certs.paths(tmp_path / "elsewhere", certs.MONITOR).args())
    for p in sc.plan(s):
        if p.role != "process":
            assert all("/c/" not in a for a in p.argv), p.name
    with pytest.raises(sc.ScenarioError, match="no \\[security\\]"):
        sc.from_dict(
            {k: v for k, v in SECURE_BASE.items() if k != "security"}
            | {"scenario": {"name": "s", "router": "tcp/127.0.0.1:7999"}}
        ).with_certs(tmp_path)


def test_adding_an_observer_grants_it_its_keys(tmp_path):
    data = json.loads(json.dumps(SECURE_BASE))
    data["observer"].append({"id": "o9", "fov": [1.0, 2.0, 0.0, 1.0]})
    s = sc.from_dict(data, base=tmp_path)
    router = next(p for p in sc.plan(s) if p.role == "router").argv
    acl = json.loads(router[router.index("--cfg") + 1].partition(":")[2])
    assert allowed(acl, "observer/o9", "put", keys.observations_key("o9"))
    assert not allowed(acl, "observer/o9", "put", keys.observations_key("o1"))
    assert not allowed(acl, "observer/o1", "put", keys.observations_key("o9"))


@pytest.mark.parametrize(
    ("change", "field", "problem"),
    [
        ({"scenario": {"name": "s", "router": "tcp/127.0.0.1:7999"}}, "scenario.router",
         "TLS endpoints"),
        ({"router": {"listen": ["tls/localhost:7999", "tcp/127.0.0.1:7998"]}}, "router.listen[1]",
         "TLS endpoints"),
        ({"security": {"certs": "c", "extra": ["planner"]}}, "security.extra[0]", "ROLE/ID"),
        ({"security": {"certs": "c", "hosts": ["no such host"]}}, "security.hosts[0]", "host"),
        ({"security": {"certs": "c", "keys": "x"}}, "security.keys", "unknown"),
        ({"security": {"certs": ""}}, "security.certs", "empty"),
        ({"security": {"extra": []}}, "security.certs", "missing"),
        ({"security": {"certs": "c", "extra": ["observer/o1.x", "observer.o1/x"]}}, "security",
         "share the file names"),
    ],
    ids=["tcp router", "tcp listen", "bad extra", "bad host", "unknown key", "empty certs",
         "no certs", "clash"],
)  # fmt: skip
def test_bad_security_tables_name_their_field(tmp_path, change, field, problem):
    data = {**SECURE_BASE, **change}
    with pytest.raises(sc.ScenarioError) as caught:
        sc.from_dict(data, base=tmp_path)
    assert caught.value.field == field
    assert problem in caught.value.problem


def test_secure_scenario_cannot_move_to_a_tcp_router(tmp_path):
    s = sc.from_dict(SECURE_BASE, base=tmp_path)
    assert s.with_router("tls/localhost:8000").router.listen == ("tls/localhost:8000",)
    with pytest.raises(sc.ScenarioError, match="TLS endpoints"):
        s.with_router("tcp/127.0.0.1:8000")


def test_deploy_secure_is_small_on_tls_localhost():
    s = sc.load(SECURE)
    assert s.router_endpoint.startswith("tls/localhost:")
    assert s.router.listen == (s.router_endpoint,)  # TLS only
    assert s.security.certs == SECURE.parent / "secure" / "certs"
    assert s.world.n_particles <= 500 and s.world.steps <= 60
    assert "--no-shm" in s.zenoh_args
    names = {i.common_name for i in sc.identities(s)}
    assert {"planner/planner", "boat/1", "fusion/fusion", "monitor/launcher"} <= names
    assert {f"observer/{o.id}" for o in s.observers} <= names
    assert sc.router_hosts(s) == ("localhost",)


# --------------------------------------------------------------------------------------
# `swarm certs`


def test_cli_writes_the_rules_of_named_identities_when_asked(tmp_path):
    """The several-hosts form (deploy/multihost.md): every host's processes by name."""
    names = ["router/router-a", "router/router-b", "fusion/fusion", "observer/sw"]
    assert run_certs(tmp_path, "--names", *names, "--host", "10.0.0.1", "--acl") == 0
    text = (tmp_path / certs_cli.ACL_FILE).read_text()
    identities = [certs.parse_identity(n) for n in names]
    assert json.loads(text.split("\n", 1)[1]) == access.access_control(identities)
    assert "10.0.0.1" in sans(load_cert(certs.paths(tmp_path, identities[0]).cert))


def run_certs(*argv):
    parser = argparse.ArgumentParser()
    certs_cli.add_arguments(parser)
    return certs_cli.run(parser.parse_args([str(a) for a in argv]))


def test_cli_makes_a_scenarios_certificates_and_rules(tmp_path):
    out = tmp_path / "certs"
    assert run_certs(out, "--scenario", SECURE, "--names", "observer/extra") == 0
    s = sc.load(SECURE)
    for identity in (*sc.identities(s), I("observer", "extra")):
        p = certs.paths(out, identity)
        assert common_name(load_cert(p.cert)) == identity.common_name
        assert p.key.is_file()
    text = (out / certs_cli.ACL_FILE).read_text()
    assert json.loads(text.split("\n", 1)[1]) == access.access_control(
        [*sc.identities(s), I("observer", "extra")]
    )
    before = (out / "ca.pem").read_bytes()
    assert run_certs(out, "--names", "boat/7") == 0  # the same CA issues more
    assert (out / certs_cli.ACL_FILE).read_text() == text  # and the rules stay
    assert (out / "ca.pem").read_bytes() == before
    load_cert(certs.paths(out, I("boat", "7")).cert).verify_directly_issued_by(
        load_cert(out / "ca.pem")
    )


def test_cli_refuses_bad_names_and_scenarios(tmp_path):
    assert run_certs(tmp_path, "--names", "observer") == 2
    assert run_certs(tmp_path, "--names", "a/b", "--host", "bad host") == 2
    assert run_certs(tmp_path, "--scenario", tmp_path / "missing.toml") == 1


def test_ensure_for_scenario_fills_the_scenarios_directory(tmp_path):
    path = tmp_path / "secure.toml"
    shutil.copy(SECURE, path)
    s = sc.load(path)
    report = certs_cli.ensure_for_scenario(s)
    assert report.directory == tmp_path / "secure" / "certs"
    assert report.ca_created and report.created == list(sc.identities(s))
    text = (report.directory / certs_cli.ACL_FILE).read_text()
    assert json.loads(text.split("\n", 1)[1]) == access.access_control(sc.identities(s))
    again = certs_cli.ensure_for_scenario(s)
    assert not again.ca_created and again.created == [] and again.kept == report.created
    with pytest.raises(certs.CertError, match="no \\[security\\]"):
        certs_cli.ensure_for_scenario(sc.load(REPO_ROOT / "deploy" / "small.toml"))


def test_swarm_certs_defaults_to_the_secure_scenario_and_swarm_up_takes_the_directory(
    tmp_path, capsys
):
    from swarm.app.certs_cli import DEFAULT_SCENARIO
    from swarm.cli import main

    assert main(["certs", str(tmp_path)]) == 0
    names = {p.name for p in tmp_path.glob("*.pem")}
    assert {"ca.pem", "router.router.pem", "observer.south.pem", "fusion.fusion.pem"} <= names
    capsys.readouterr()
    assert main(["up", str(DEFAULT_SCENARIO), "--certs", str(tmp_path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert str(tmp_path / "ca.pem") in out and "secure/certs" not in out
