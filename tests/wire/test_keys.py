import pytest
import zenoh
from support import REPO_ROOT

from swarm.wire import keys
from swarm.wire.keys import KeyExprError


def test_fixed_keys():
    assert keys.WORLD_TRUTH_KEY == "fleet/world/truth"
    assert keys.FUSION_SETS_KEY == "fleet/fusion/sets"
    assert keys.FUSION_QUERY_KEY == "fleet/fusion/query"


@pytest.mark.parametrize(
    ("build", "expected"),
    [
        (lambda: keys.observations_key("o1"), "fleet/observer/o1/observations"),
        (lambda: keys.glider_fix_key("g-2"), "fleet/glider/g-2/fix"),
        (lambda: keys.boat_mavlink_in_key("b_3"), "fleet/boat/b_3/mavlink/in"),
        (lambda: keys.boat_mavlink_out_key("b_3"), "fleet/boat/b_3/mavlink/out"),
        (lambda: keys.presence_key("fusion", "main"), "fleet/presence/fusion/main"),
    ],
    ids=["observations", "glider", "boat-in", "boat-out", "presence"],
)
def test_concrete_keys(build, expected):
    key = build()
    assert key == expected
    zenoh.KeyExpr(key)  # zenoh accepts it


@pytest.mark.parametrize(
    ("wildcard", "expected"),
    [
        (keys.ALL_OBSERVATIONS, "fleet/observer/*/observations"),
        (keys.ALL_GLIDER_FIXES, "fleet/glider/*/fix"),
        (keys.ALL_BOATS_OUT, "fleet/boat/*/mavlink/out"),
        (keys.presence_wildcard(), "fleet/presence/**"),
        (keys.presence_wildcard("observer"), "fleet/presence/observer/*"),
    ],
    ids=["observations", "gliders", "boats-out", "presence", "presence-role"],
)
def test_wildcards(wildcard, expected):
    assert wildcard == expected
    zenoh.KeyExpr(wildcard)


def test_wildcards_include_their_concrete_keys_and_nothing_else():
    observations = zenoh.KeyExpr(keys.ALL_OBSERVATIONS)
    assert observations.includes(zenoh.KeyExpr(keys.observations_key("o1")))
    assert not observations.includes(zenoh.KeyExpr(keys.glider_fix_key("o1")))
    presence = zenoh.KeyExpr(keys.presence_wildcard("observer"))
    assert presence.includes(zenoh.KeyExpr(keys.presence_key("observer", "o1")))
    assert not presence.includes(zenoh.KeyExpr(keys.presence_key("glider", "o1")))


@pytest.mark.parametrize(
    "bad",
    ["", "a/b", "a*", "*", "**", "a?b", "a#b", "a$b", "@admin", "with space", "tab\t", "x" * 65, 7],
    ids=lambda b: repr(b)[:12],
)
def test_invalid_ids_are_refused(bad):
    with pytest.raises(KeyExprError):
        keys.validate_id(bad)
    with pytest.raises(KeyExprError):
        keys.observations_key(bad)


def test_error_names_the_id_and_the_problem():
    with pytest.raises(KeyExprError, match=r"observations id 'a/b' holds forbidden"):
        keys.observations_key("a/b")
    with pytest.raises(KeyExprError, match="must not be empty"):
        keys.presence_key("", "x")


@pytest.mark.parametrize("good", ["o1", "observer-north_03", "a.b", "x" * 64, "ünï", "a@b"])
def test_valid_ids(good):
    assert keys.validate_id(good) == good
    zenoh.KeyExpr(keys.observations_key(good))


def test_parse_ids_back_from_keys():
    assert keys.observer_from_key("fleet/observer/o1/observations") == "o1"
    assert keys.observer_from_key(zenoh.KeyExpr("fleet/observer/o1/observations")) == "o1"
    assert keys.glider_from_key(keys.glider_fix_key("g7")) == "g7"
    assert keys.boat_from_key(keys.boat_mavlink_in_key("b1")) == "b1"
    assert keys.boat_from_key(keys.boat_mavlink_out_key("b2")) == "b2"
    assert keys.presence_from_key("fleet/presence/router/r1") == ("router", "r1")


@pytest.mark.parametrize(
    ("parse", "key"),
    [
        (keys.observer_from_key, "fleet/glider/o1/fix"),
        (keys.observer_from_key, "fleet/observer/o1/observations/extra"),
        (keys.observer_from_key, "fleet/observer/*/observations"),
        (keys.observer_from_key, "fleet/observer//observations"),
        (keys.glider_from_key, "other/glider/g1/fix"),
        (keys.boat_from_key, "fleet/boat/b1/mavlink/sideways"),
        (keys.presence_from_key, "fleet/presence/router"),
        (keys.presence_from_key, "fleet/presence/router/@x"),
    ],
    ids=["other-kind", "too-long", "wildcard", "empty-id", "other-root", "boat", "short", "at"],
)
def test_parse_refuses_other_keys(parse, key):
    with pytest.raises(KeyExprError):
        parse(key)


def test_channel_key_needs_exactly_its_ids():
    with pytest.raises(KeyExprError, match="needs ids"):
        keys.OBSERVATIONS.key()
    with pytest.raises(KeyExprError, match="needs ids"):
        keys.OBSERVATIONS.key(id="o1", role="x")
    with pytest.raises(KeyExprError, match="has no ids"):
        keys.OBSERVATIONS.wildcard(role="x")


def test_every_channel_is_a_valid_zenoh_key_and_in_the_readme_table():
    from swarm.wire import roles

    table = roles.key_table_markdown()
    assert table in (REPO_ROOT / "README.md").read_text(), "README's key table is stale"
    lines = table.strip().splitlines()
    assert lines[0].startswith("| Key | What | Published by | Subscribed by | Schema |")
    assert len(lines) == 2 + len(roles.channels()) >= 2 + len(keys.CHANNELS)
    for channel in roles.channels():
        zenoh.KeyExpr(channel.wildcard())
        assert f"`{channel.pattern.replace('{', '<').replace('}', '>')}`" in table
