"""MAVLink 2 signing (swarm.wire.signing), through real MAVLink bytes: pymavlink ``MAVLink``
objects sign frames (as MAVProxy's do, or with ``sign_outgoing``), the ``Verifier`` and
the vehicle (robots.mavlink_vehicle) judge them. Unsigned, wrong-key, replayed, tampered
and stale frames are refused and counted by reason; a forged far-future timestamp does
not lock the genuine sender out (it does lock pymavlink's own check out)."""

from __future__ import annotations

import hashlib
import logging
import os
import stat

import pytest

from robots.mavlink_vehicle import MavlinkVehicle, VehicleConfig
from swarm.wire import signing
from swarm.wire.links import Codec
from swarm.wire.mavlink import MissionItem, mavlink
from swarm.wire.signing import SigningKey, SigningKeyError, Verifier

NOW = 1_800_000_000.0  # a fixed wall clock (2027), seconds since 1970
KEY = SigningKey.from_passphrase("boat-1-secret-passphrase")
OTHER_KEY = SigningKey.from_passphrase("some-other-passphrase")
GCS = (255, 190)


def clock() -> float:
    return NOW


class Sink:
    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


class Sender:
    """A pymavlink MAVLink object that signs the way MAVProxy sets it up (plain pymavlink
    signing state: a link id and a starting timestamp, +1 per frame)."""

    def __init__(
        self,
        key: SigningKey | None,
        ids: tuple[int, int] = GCS,
        *,
        link_id: int = 0,
        timestamp: int | None = None,
    ):
        self.sink = Sink()
        self.mav = mavlink.MAVLink(self.sink, srcSystem=ids[0], srcComponent=ids[1])
        if key is not None:
            self.mav.signing.secret_key = key.secret
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = (
                signing.timestamp_now(clock) if timestamp is None else timestamp
            )

    def frame(self, msg) -> bytes:
        self.mav.send(msg)
        return self.sink.frames[-1]


def heartbeat():
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
    )


def count(n: int):
    return mavlink.MAVLink_mission_count_message(1, 1, n, 0)


def fix_crc(frame: bytearray) -> bytes:
    """Recompute a MAVLink 2 frame's CRC after an edit, as a deliberate forger would."""
    length = frame[1]
    message_id = frame[7] | frame[8] << 8 | frame[9] << 16
    crc = mavlink.x25crc(bytes(frame[1 : 10 + length]))
    crc.accumulate(bytes([mavlink.mavlink_map[message_id].crc_extra]))
    frame[10 + length : 12 + length] = crc.crc.to_bytes(2, "little")
    return bytes(frame)


def tampered(frame: bytes, fix: bool = True) -> bytes:
    """The frame with one payload bit flipped."""
    edited = bytearray(frame)
    edited[10] ^= 0x01
    return fix_crc(edited) if fix else bytes(edited)


# --------------------------------------------------------------------------------------
# Key files


def test_a_passphrase_gives_the_key_mavproxy_derives(tmp_path):
    path = tmp_path / "boat1.key"
    path.write_text("# boat 1\n\npassphrase: boat-1-secret-passphrase\n")
    key = signing.load_key(path)
    assert key.secret == hashlib.sha256(b"boat-1-secret-passphrase").digest()
    assert key == KEY and key.source == str(path)
    mavproxy_signing = pytest.importorskip("MAVProxy.modules.mavproxy_signing")
    derived = mavproxy_signing.SigningModule.passphrase_to_key(None, "boat-1-secret-passphrase")
    assert derived == key.secret
    assert "secret" not in repr(key) and key.fingerprint in repr(key)
    assert len(key.fingerprint) == 8 and key.fingerprint != OTHER_KEY.fingerprint


def test_a_hex_key(tmp_path):
    path = tmp_path / "hex.key"
    path.write_text(f"key: {'ab' * 32}\n")
    assert signing.load_key(path).secret == bytes.fromhex("ab" * 32)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "no key in the file"),
        ("# only a comment\n", "no key in the file"),
        ("passphrase: aaaaaaaaaa\nkey: " + "ab" * 32 + "\n", "one key per file, found 2"),
        ("passphrase: short\n", ":1: the passphrase has 5 characters; use at least 8"),
        ("passphrase: has a space\n", "only printable ASCII without spaces"),
        ("key: abcd\n", ":1: the key must be 64 hex digits, got 4 characters"),
        ("key: " + "zz" * 32 + "\n", "the key must be 64 hex digits"),
        ("key: " + "00" * 32 + "\n", "all-zero signing key means 'signing off'"),
        ("secret = x\n", ":1: expected 'passphrase: TEXT' or 'key: 64 HEX DIGITS'"),
    ],
    ids=[
        "empty", "comment-only", "two-keys", "short-passphrase", "space", "short-hex",
        "not-hex", "all-zero", "unknown-line",
    ],
)  # fmt: skip
def test_bad_key_files_say_what_is_wrong(tmp_path, text, message):
    path = tmp_path / "bad.key"
    path.write_text(text)
    with pytest.raises(SigningKeyError, match=message) as info:
        signing.load_key(path)
    assert str(path) in str(info.value)


def test_unreadable_and_non_text_key_files(tmp_path):
    with pytest.raises(SigningKeyError, match=r"cannot read signing key file .*missing\.key"):
        signing.load_key(tmp_path / "missing.key")
    binary = tmp_path / "binary.key"
    binary.write_bytes(os.urandom(8) + b"\xff")
    with pytest.raises(SigningKeyError, match="not a text key file"):
        signing.load_key(binary)


def test_new_key_files_are_private_random_and_never_overwritten(tmp_path, caplog):
    first, second = tmp_path / "a.key", tmp_path / "b.key"
    key_a, key_b = signing.write_key_file(first), signing.write_key_file(second)
    assert key_a != key_b
    assert stat.S_IMODE(first.stat().st_mode) == 0o600
    assert signing.load_key(first) == key_a
    with pytest.raises(SigningKeyError, match="exists already"):
        signing.write_key_file(first)
    assert signing.load_key(first) == key_a
    assert signing.write_key_file(first, "chosen-passphrase", overwrite=True) == (
        SigningKey.from_passphrase("chosen-passphrase")
    )
    assert "can be read by others" not in caplog.text
    first.chmod(0o644)
    with caplog.at_level(logging.WARNING, logger="swarm.wire.signing"):
        signing.load_key(first)
    assert "can be read by others (mode 644)" in caplog.text


def test_a_directory_of_per_boat_keys(tmp_path):
    signing.write_key_file(tmp_path / "1.key", "boat-one-passphrase")
    signing.write_key_file(tmp_path / "2.key", "boat-two-passphrase")
    (tmp_path / "notes.txt").write_text("not a key")
    keys = signing.load_key_directory(tmp_path)
    assert sorted(keys) == ["1", "2"] and keys["1"] != keys["2"]
    with pytest.raises(SigningKeyError, match="not a directory"):
        signing.load_key_directory(tmp_path / "1.key")


def test_the_cli_makes_and_checks_key_files(tmp_path, caplog):
    import argparse

    from swarm.app import signing_keys
    from swarm.app.commands import COMMANDS

    assert COMMANDS["signing"][0] == "swarm.app.signing_keys"
    parser = argparse.ArgumentParser()
    signing_keys.add_arguments(parser)

    def swarm_signing(*argv: str) -> int:
        return signing_keys.run(parser.parse_args(argv))

    path = tmp_path / "k.key"
    with caplog.at_level(logging.INFO, logger="swarm.app.signing_keys"):
        assert swarm_signing("new", str(path)) == 0
        assert swarm_signing("show", str(path)) == 0
        fingerprint = signing.load_key(path).fingerprint
        assert swarm_signing("new", str(path)) == 2  # exists already
        path.write_text("passphrase: x\n")
        assert swarm_signing("show", str(path)) == 2
    assert f"wrote {path} (key {fingerprint})" in caplog.text
    assert f"{path}: key {fingerprint}" in caplog.text
    assert "the passphrase has 1 characters" in caplog.text


# --------------------------------------------------------------------------------------
# The verifier


def test_genuine_frames_pass_and_every_bad_kind_is_refused_and_counted():
    verifier = Verifier(KEY, clock=clock)
    genuine = Sender(KEY)
    first = genuine.frame(heartbeat())
    assert verifier.check(first) is None
    cases = {
        "unsigned": Sender(None).frame(heartbeat()),
        "wrong key": Sender(OTHER_KEY).frame(heartbeat()),
        "replayed": first,  # the same frame again: same stream, same timestamp
        "tampered": tampered(genuine.frame(count(3))),  # CRC fixed: the parser passes it
        "timestamp edited": fix_crc(bytearray(first[:-12]) + b"\xff" * 6 + first[-6:]),
    }
    reasons = {name: verifier.check(frame) for name, frame in cases.items()}
    assert reasons == {
        "unsigned": signing.UNSIGNED,
        "wrong key": signing.BAD_SIGNATURE,
        "replayed": signing.REPLAYED,
        "tampered": signing.BAD_SIGNATURE,
        "timestamp edited": signing.BAD_SIGNATURE,
    }
    assert verifier.rejected == {"unsigned": 1, "bad signature": 3, "replayed": 1}
    assert verifier.accepted == 1
    assert verifier.check(genuine.frame(heartbeat())) is None  # the sender goes on
    assert verifier.accepted == 2


def test_a_tampered_frame_whose_crc_was_not_fixed_never_reaches_the_verifier():
    receiver = Codec(1, 1)
    assert receiver.decode(tampered(Sender(KEY).frame(count(3)), fix=False)) == []
    assert receiver.bad_frames == 1


def test_a_forged_far_future_timestamp_does_not_lock_the_genuine_sender_out():
    verifier = Verifier(KEY, clock=clock)
    genuine = Sender(KEY)
    first = genuine.frame(heartbeat())
    assert verifier.check(first) is None
    # The same stream (link 0, system 255, component 190), the last possible timestamp,
    # signed with a guessed key.
    forger = Sender(OTHER_KEY, link_id=0, timestamp=2**48 - 2)
    assert verifier.check(forger.frame(heartbeat())) == signing.BAD_SIGNATURE
    assert verifier.streams[(0, *GCS)] == signing.signature_fields(first)[1]  # unmoved
    for _ in range(5):
        assert verifier.check(genuine.frame(count(2))) is None
    assert verifier.accepted == 6 and verifier.rejected == {"bad signature": 1}


def test_pymavlink_alone_is_locked_out_by_that_forgery():
    """Why swarm.wire.signing verifies by itself (shared/notes/mavlink.md, Signing): pymavlink
    records the forged timestamp before checking the signature. If this test starts
    failing, pymavlink has fixed it."""
    receiver = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    receiver.robust_parsing = True
    receiver.signing.secret_key = KEY.secret
    receiver.signing.timestamp = signing.timestamp_now(clock)
    genuine = Sender(KEY)
    forger = Sender(OTHER_KEY, link_id=0, timestamp=2**48 - 2)

    def kinds(frame: bytes) -> list[str]:
        return [m.get_type() for m in receiver.parse_buffer(frame) or []]

    assert kinds(genuine.frame(heartbeat())) == ["HEARTBEAT"]
    assert kinds(forger.frame(heartbeat())) == ["BAD_DATA"]
    assert kinds(genuine.frame(heartbeat())) == ["BAD_DATA"]  # locked out


def test_late_frames_within_the_window_pass_once():
    verifier = Verifier(KEY, clock=clock, window=4)
    genuine = Sender(KEY)
    frames = [genuine.frame(heartbeat()) for _ in range(8)]
    order = [0, 2, 1, 3, 5, 4]  # reordered on the way
    assert [verifier.check(frames[i]) for i in order] == [None] * 6
    assert verifier.check(frames[4]) == signing.REPLAYED  # seen
    assert verifier.check(frames[7]) is None
    assert verifier.check(frames[6]) is None  # late, never seen, inside the window
    assert verifier.check(frames[1]) == signing.REPLAYED  # older than the window


def test_streams_are_per_link_system_and_component():
    verifier = Verifier(KEY, clock=clock)
    start = signing.timestamp_now(clock)
    a = Sender(KEY, link_id=0, timestamp=start + 1000)
    b = Sender(KEY, link_id=1, timestamp=start)  # behind a, on its own link
    c = Sender(KEY, (254, 190), link_id=0, timestamp=start)  # another system
    frames = [a.frame(heartbeat()), b.frame(heartbeat()), c.frame(heartbeat())]
    assert [verifier.check(f) for f in frames] == [None, None, None]
    assert len(verifier.streams) == 3
    assert [verifier.check(f) for f in frames] == [signing.REPLAYED] * 3


def test_a_new_stream_must_not_be_older_than_max_age():
    verifier = Verifier(KEY, clock=clock, max_age=60.0)
    now = signing.timestamp_now(clock)
    recorded = Sender(KEY, timestamp=now - 61 * signing.TICKS_PER_SECOND)
    assert verifier.check(recorded.frame(heartbeat())) == signing.STALE
    recent = Sender(KEY, link_id=3, timestamp=now - 59 * signing.TICKS_PER_SECOND)
    assert verifier.check(recent.frame(heartbeat())) is None
    assert verifier.rejected == {"stale timestamp": 1}


def test_streams_are_bounded():
    verifier = Verifier(KEY, clock=clock, max_streams=4)
    for link in range(10):
        assert verifier.check(Sender(KEY, link_id=link).frame(heartbeat())) is None
    assert sorted(link for link, _, _ in verifier.streams) == [6, 7, 8, 9]


def test_mavlink1_malformed_and_allowed_unsigned_frames():
    verifier = Verifier(KEY, clock=clock, allow_unsigned=[mavlink.MAVLINK_MSG_ID_RADIO_STATUS])
    v1 = Sender(None)
    v1_frame = heartbeat().pack(v1.mav, force_mavlink1=True)
    assert v1_frame[0] == mavlink.PROTOCOL_MARKER_V1
    assert verifier.check(v1_frame) == signing.UNSIGNED
    signed = Sender(KEY).frame(heartbeat())
    assert verifier.check(signed[:15]) == signing.MALFORMED  # signed flag, no room for it
    radio = mavlink.MAVLink_radio_status_message(200, 190, 50, 40, 10, 0, 0)
    assert verifier.check(Sender(None).frame(radio)) is None
    assert verifier.check(b"") == signing.UNSIGNED


def test_rejections_are_logged_without_flooding(caplog):
    verifier = Verifier(KEY, clock=clock, logger=logging.getLogger("test.signing"))
    unsigned = Sender(None)
    with caplog.at_level(logging.WARNING, logger="test.signing"):
        for _ in range(120):
            verifier.check(unsigned.frame(heartbeat()))
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1  # the first; the rest within the same 5 s (swarm.wire.rejects)
    assert lines[0] == "rejected MAVLink frame (unsigned, 1 so far): HEARTBEAT from 255/190"
    assert verifier.rejected == {"unsigned": 120}


# --------------------------------------------------------------------------------------
# Signing what we send


def test_sign_outgoing_frames_pass_pymavlink_and_keep_up_with_the_clock():
    now = [NOW]
    codec = Codec(*GCS, signing_key=KEY)
    signing.sign_outgoing(codec.mav, KEY, link_id=7, clock=lambda: now[0])
    stamps = []
    for _ in range(3):
        link_id, stamp, *_ = signing.signature_fields(codec.encode(heartbeat()))
        stamps.append(stamp)
    assert link_id == 7
    assert stamps[0] >= signing.timestamp_now(lambda: NOW) and stamps == sorted(set(stamps))
    now[0] += 3600.0  # an hour on: pymavlink alone would still be near the start
    _, later, *_ = signing.signature_fields(codec.encode(heartbeat()))
    assert later >= signing.timestamp_now(lambda: now[0])
    # A receiver using pymavlink's own check (as MAVProxy does) accepts them.
    receiver = mavlink.MAVLink(None)
    receiver.signing.secret_key = KEY.secret
    receiver.signing.timestamp = signing.timestamp_now(lambda: now[0])
    (msg,) = receiver.parse_buffer(codec.encode(heartbeat()))
    assert msg.get_type() == "HEARTBEAT" and msg.get_signed()


def test_a_signing_end_passes_everything_up_for_the_verifier_to_judge(caplog):
    codec = Codec(1, 1, signing_key=KEY)  # signs what it sends; decodes whatever comes
    forged = Sender(OTHER_KEY, link_id=0, timestamp=2**48 - 2).frame(heartbeat())
    unsigned = Sender(None).frame(heartbeat())
    genuine = Sender(KEY).frame(heartbeat())
    with caplog.at_level(logging.DEBUG, logger="pymavlink"):
        decoded = codec.decode(forged + unsigned + genuine)
    assert [m.get_type() for m in decoded] == ["HEARTBEAT"] * 3
    assert not any(m.get_signed() for m in decoded)  # pymavlink vouches for none of them
    assert codec.mav.signing.stream_timestamps == {}  # nothing for a forgery to poison
    assert caplog.records == []  # and no log line per frame
    verifier = Verifier(KEY, clock=clock)
    assert [verifier.check(m) for m in decoded] == [signing.BAD_SIGNATURE, signing.UNSIGNED, None]


# --------------------------------------------------------------------------------------
# The vehicle with a key


class SignedGcs:
    """A ground station's frames to a vehicle, and the vehicle's replies, as bytes."""

    def __init__(self, vehicle: MavlinkVehicle, key: SigningKey | None, **sender):
        self.vehicle = vehicle
        self.sender = Sender(key, **sender)
        self.decoder = Codec(*GCS)
        self.replies = Codec(1, 1)

    def send_frame(self, frame: bytes) -> list:
        out = []
        for msg in self.decoder.decode(frame):
            for reply in self.vehicle.handle(msg, 0.0, "radio"):
                out.extend(self.replies.decode(self.replies.encode(reply.message)))
        return out

    def send(self, msg) -> list:
        return self.send_frame(self.sender.frame(msg))


def items(n: int) -> list[MissionItem]:
    return [MissionItem(i, 1, 16, (0, 0, 0, 0), 0.5 + 0.2 * i, 1.0, 0) for i in range(n)]


def signed_vehicle() -> MavlinkVehicle:
    vehicle = MavlinkVehicle(VehicleConfig(signing_key=KEY))
    vehicle.verifier.clock = clock
    return vehicle


def test_a_signed_vehicle_obeys_only_its_key():
    vehicle = signed_vehicle()
    genuine = SignedGcs(vehicle, KEY)
    assert SignedGcs(vehicle, None).send(count(2)) == []
    assert SignedGcs(vehicle, OTHER_KEY).send(count(2)) == []
    assert not vehicle.uploading
    (request,) = genuine.send(count(2))
    assert request.get_type() == "MISSION_REQUEST_INT"
    item0 = genuine.sender.frame(items(2)[0].to_message_int(1, 1))
    assert genuine.send_frame(item0)[0].seq == 1
    assert genuine.send_frame(item0) == []  # replayed: not even a "repeated item"
    last = genuine.sender.frame(items(2)[1].to_message_int(1, 1))
    assert genuine.send_frame(tampered(last)) == []
    assert vehicle.mission == ()  # the tampered last item was not taken
    (ack,) = genuine.send(items(2)[1].to_message_int(1, 1))
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED and len(vehicle.mission) == 2
    assert vehicle.rejections.counts == {"unsigned": 1, "bad signature": 2, "replayed": 1}


def test_a_forged_far_future_frame_does_not_stop_the_genuine_planner():
    vehicle = signed_vehicle()
    genuine = SignedGcs(vehicle, KEY)
    genuine.send(heartbeat())
    forger = SignedGcs(vehicle, OTHER_KEY, link_id=0, timestamp=2**48 - 2)
    assert forger.send(mavlink.MAVLink_mission_clear_all_message(1, 1, 0)) == []
    # The genuine planner's upload goes through, frame after frame.
    replies = genuine.send(count(3))
    for item in items(3):
        assert replies[-1].get_type() == "MISSION_REQUEST_INT"
        replies = genuine.send(item.to_message_int(1, 1))
    assert replies[-1].type == mavlink.MAV_MISSION_ACCEPTED and len(vehicle.mission) == 3
    assert vehicle.rejections.counts == {"bad signature": 1}


def test_without_a_key_the_vehicle_takes_signed_and_unsigned_frames():
    vehicle = MavlinkVehicle(VehicleConfig())
    assert vehicle.verifier is None
    (request,) = SignedGcs(vehicle, KEY).send(count(1))
    assert request.get_type() == "MISSION_REQUEST_INT"
    (request,) = SignedGcs(vehicle, None).send(count(1))
    assert request.get_type() == "MISSION_REQUEST_INT"
    with pytest.raises(TypeError, match="signing_key must be a SigningKey"):
        VehicleConfig(signing_key=b"\x01" * 32)
