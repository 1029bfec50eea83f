"""A robot kind added as CONTRIBUTING.md says (one module, one entry of the role table) is
known everywhere the table is read: the drifter buoy (robots/drifter.py) is that kind."""

from __future__ import annotations

import re

from swarm.app import access, certs, soak
from swarm.app import scenario as sc
from swarm.app.bench_swarm_analysis import KEY_CLASSES, parse_line
from swarm.app.commands import commands
from swarm.wire import roles

SCENARIO = {
    "scenario": {"name": "buoys", "router": "tcp/127.0.0.1:7999"},
    "world": {"flow": "double_gyre", "particles": 50, "dt": 0.1, "rate": 10.0, "steps": 5},
    "estimator": {"n_sets": 3},
    "process": [
        {"name": "buoy-1", "swarm": "drifter", "args": ["--id", "d1", "--flow", "double_gyre",
                                                       "--start", "0.5", "0.5"]},
    ],
}  # fmt: skip


def test_its_command_is_listed_with_its_module():
    assert commands()["drifter"] == ("robots.drifter", roles.role("drifter").summary)


def test_a_scenario_runs_it_as_a_process_of_its_role():
    scenario = sc.from_dict(SCENARIO)
    (buoy,) = scenario.processes
    assert buoy.role == "drifter"  # from its command, not given
    plan = next(p for p in sc.plan(scenario) if p.name == "buoy-1")
    assert plan.argv[3:6] == ("drifter", "--id", "d1")
    secure = sc.from_dict(
        {**SCENARIO, "scenario": {**SCENARIO["scenario"], "router": "tls/localhost:7999"},
         "security": {"certs": "c"}}
    )  # fmt: skip
    assert certs.Identity("drifter", "d1") in sc.identities(secure)


def test_its_certificate_may_write_its_own_keys_and_no_other():
    acl = access.access_control([certs.Identity("drifter", "d1")])
    rules = {rule["id"]: rule for rule in acl["rules"]}
    own = rules["drifter/d1: own keys"]
    assert own["key_exprs"] == ["fleet/drifter/d1/**"] and own["permission"] == "allow"
    assert not any(r.startswith("drifter/d1: service") for r in rules)


def test_the_fusion_the_key_table_and_the_benchmarks_know_it():
    assert "drifter" in roles.source_roles()
    table = roles.key_table_markdown()
    assert "`fleet/drifter/<id>/fix`" in table and "`fleet/drifter/<id>/history`" in table
    assert "drifter" in soak.VICTIM_ROLES
    assert KEY_CLASSES["drifter"] == "drifter fixes"
    line = (
        "drifter d1 stopped: 12 fixes published, 20 truths received (0 superseded), "
        "rejected {}; 3 dropped by the uplink"
    )
    kind, fields = parse_line(line)
    assert kind == "sensor_stopped" and fields["role"] == "drifter" and fields["published"] == 12
    assert re.search(r"fleet/drifter/\*/fix", roles.role("drifter").source.channel.wildcard())
