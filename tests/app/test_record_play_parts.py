"""The zenoh-free parts of recording and replay, read back with the real `mcap` reader:
one channel per key with its schema, chunks closed by size and by age (what a crash can
lose), a file cut short read up to its last whole chunk, playback timing and key
selection, and the lines `swarm echo` prints."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
from mcap.reader import make_reader
from support.wire_examples import sets_example

from swarm.app import echo, play
from swarm.app.record import RecordingWriter, Sample, _Inbox
from swarm.wire import recording, schemas

NS = 1_000_000_000
T0 = 1_800_000_000 * NS


def _fix(seq: int) -> bytes:
    return schemas.GliderFix(
        glider="g1", seq=seq, t=0.1 * seq, stamp=1.0, position=(0.5, 0.5), velocity=(0.0, 0.0)
    ).to_bytes()


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _write(path: Path, n: int = 20, **options) -> RecordingWriter:
    writer = RecordingWriter(path, **options)
    writer.add(Sample("fleet/presence/glider/g1", recording.presence_payload(True), T0, T0, True))
    for i in range(n):
        writer.add(Sample("fleet/glider/g1/fix", _fix(i), T0 + (i + 1) * NS // 10, T0 + i))
    writer.add(Sample("fleet/fusion/sets", sets_example().to_bytes(), T0 + 3 * NS, T0 + 3 * NS))
    writer.add(
        Sample("fleet/boat/1/mavlink/out", b"\xfd\x09", T0 + 4 * NS, T0, False, "zenoh/bytes")
    )
    return writer


def test_a_recording_has_a_channel_and_schema_per_key(tmp_path):
    path = tmp_path / "r.mcap"
    _write(path).close()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {
            "fleet/presence/glider/g1", "fleet/glider/g1/fix", "fleet/fusion/sets",
            "fleet/boat/1/mavlink/out",
        }  # fmt: skip
        fix = channels["fleet/glider/g1/fix"]
        assert fix.message_encoding == "msgpack"
        schema = summary.schemas[fix.schema_id]
        assert (schema.name, schema.encoding) == ("flowswarm.GliderFix", "jsonschema")
        assert "position" in json.loads(schema.data)["properties"]
        assert channels["fleet/boat/1/mavlink/out"].schema_id == 0
        assert channels["fleet/presence/glider/g1"].metadata["zenoh"] == "liveliness"
        messages = list(reader.iter_messages(topics=["fleet/glider/g1/fix"]))
    assert [m.publish_time for _, _, m in messages] == [T0 + i for i in range(20)]
    decoded = [schemas.GliderFix.from_bytes(m.data).seq for _, _, m in messages]
    assert decoded == list(range(20))  # the payloads are the bytes that were sent


def test_log_times_never_go_back(tmp_path):
    path = tmp_path / "r.mcap"
    writer = RecordingWriter(path)
    for log_ns in (T0 + 5, T0 + 3, T0 + 9):  # stamped on two callback threads
        writer.add(Sample("fleet/glider/g1/fix", _fix(0), log_ns, log_ns))
    writer.close()
    times = [i.log_ns for i in play.read_recording(path, play.ReadReport())]
    assert times == [T0 + 5, T0 + 5, T0 + 9]


def test_chunks_close_by_age_so_a_crash_loses_at_most_the_open_one(tmp_path):
    """What is on disk before close() is what a SIGKILL would leave."""
    path, clock = tmp_path / "r.mcap", FakeClock()
    writer = RecordingWriter(path, chunk_bytes=10**9, chunk_seconds=1.0, clock=clock)
    writer.add(Sample("fleet/glider/g1/fix", _fix(0), T0, T0))
    writer.add(Sample("fleet/glider/g1/fix", _fix(1), T0 + 1, T0 + 1))
    on_disk = lambda: list(play.read_recording(path, play.ReadReport()))  # noqa: E731
    assert on_disk() == []  # the open chunk is in memory only
    clock.now = 0.99
    writer.tick()
    assert on_disk() == []
    clock.now = 1.0
    writer.tick()
    assert len(on_disk()) == 2 and writer.chunks == 1
    writer.add(Sample("fleet/glider/g1/fix", _fix(2), T0 + 2, T0 + 2))
    report = play.ReadReport()
    assert len(list(play.read_recording(path, report))) == 2  # the third is the open chunk's
    assert report.truncated  # no footer yet
    writer.close()
    report = play.ReadReport()
    assert len(list(play.read_recording(path, report))) == 3 and report.truncated is None


def test_chunks_close_by_size(tmp_path):
    size = len(_fix(0))
    writer = RecordingWriter(tmp_path / "r.mcap", chunk_bytes=5 * size)
    for i in range(52):
        writer.add(Sample("fleet/glider/g1/fix", _fix(i), T0 + i, T0 + i))
    assert writer.chunks == 10  # every fifth message ends one; two wait in the open chunk
    writer.close()
    assert writer.chunks == 11


@pytest.mark.parametrize("cut", [0.2, 0.4, 0.6])
def test_a_file_cut_short_is_read_up_to_its_last_whole_chunk(tmp_path, cut):
    path = tmp_path / "r.mcap"
    _write(path, n=200, chunk_bytes=1000).close()
    whole = list(play.read_recording(path, play.ReadReport()))
    data = path.read_bytes()
    short = tmp_path / "short.mcap"
    short.write_bytes(data[: int(len(data) * cut)])
    report = play.ReadReport()
    got = list(play.read_recording(short, report))
    assert report.truncated is not None
    assert 0 < len(got) < len(whole) and got == whole[: len(got)]


def test_a_file_that_is_not_mcap_is_refused_by_name(tmp_path):
    path = tmp_path / "notes.mcap"
    path.write_text("not a recording")
    with pytest.raises(play.RecordingError, match=r"notes\.mcap is not an MCAP file"):
        list(play.read_recording(path, play.ReadReport()))


def _recorded(key: str, at: float, presence: bool = False) -> play.Recorded:
    return play.Recorded(key, presence, b"x", T0 + round(at * NS), schemas.ENCODING)


class FakeTime:
    """A clock that a wait moves forward, and an event that is never set."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def wait(self, timeout: float | None = None) -> bool:
        self.now += timeout or 0.0
        return False

    def is_set(self) -> bool:
        return False


@pytest.mark.parametrize("speed", [1.0, 4.0, 0.5])
def test_play_keeps_order_and_recorded_time_scaled_by_speed(speed):
    clock = FakeTime()
    items = [_recorded("a", 0.0), _recorded("b", 0.5), _recorded("a", 0.5), _recorded("b", 2.0)]
    sent: list[tuple[str, float]] = []
    stats = play.play(
        iter(items), lambda i: sent.append((i.key, clock.now - 100.0)), speed=speed,
        stop=clock, clock=clock,
    )  # fmt: skip
    assert [k for k, _ in sent] == ["a", "b", "a", "b"]
    assert [t for _, t in sent] == pytest.approx([0.0, 0.5 / speed, 0.5 / speed, 2.0 / speed])
    assert stats.published == 4 and stats.behind_s == 0.0


def test_play_sends_a_late_message_at_once_and_stops_on_the_event():
    clock = FakeTime()
    sent: list[str] = []

    def slow(item: play.Recorded) -> None:
        sent.append(item.key)
        clock.now += 3.0  # a publication that took 3 s

    items = [_recorded("a", 0.0), _recorded("b", 1.0), _recorded("c", 5.0)]
    stats = play.play(iter(items), slow, stop=clock, clock=clock)
    assert sent == ["a", "b", "c"] and stats.behind_s == pytest.approx(2.0)
    stop = threading.Event()
    stop.set()
    assert play.play(iter(items), slow, stop=stop).published == 0
    with pytest.raises(ValueError, match="--speed"):
        play.play(iter(items), slow, speed=0.0)


def test_keys_select_a_process_presence_with_its_keys():
    token = _recorded("fleet/presence/observer/o1", 0.0, presence=True)
    other = _recorded("fleet/presence/fusion/fusion", 0.0, presence=True)
    data = _recorded("fleet/observer/o1/observations", 0.0)
    assert play.selected(token, ["fleet/observer/**"])
    assert play.selected(token, ["fleet/observer/o1/observations"])
    assert not play.selected(other, ["fleet/observer/**"])
    assert play.selected(other, ["fleet/presence/**"])
    assert play.selected(data, ["**"]) and not play.selected(data, ["fleet/glider/**"])


def test_echo_lines():
    line, obj = echo.render("fleet/fusion/sets", sets_example().to_bytes())
    assert line.startswith("fleet/fusion/sets: coherent_sets t=12.5 step=40 ")
    assert "labels=[0 0 1 1]" in line and obj["message"]["eigenvalues"] == [1.0, 0.93]
    long = sets_example(ids=list(range(10)), labels=[0] * 10, positions=None, n_observed=3)
    assert "ids=[0 1 2 3 4 5 ... (10)]" in echo.render("fleet/fusion/sets", long.to_bytes())[0]
    line, obj = echo.render(
        "fleet/presence/glider/g1", recording.presence_payload(False), presence=True
    )
    assert line == "fleet/presence/glider/g1: gone" and obj["alive"] is False
    assert (
        echo.render("fleet/boat/1/mavlink/out", b"\xfd\x01")[0]
        == "fleet/boat/1/mavlink/out: 2 bytes fd01"
    )
    line, obj = echo.render("fleet/fusion/sets", b"\x00junk")
    assert "not a valid CoherentSets" in line and "error" in obj


def test_echo_refuses_a_key_outside_the_table():
    assert echo.check_key("fleet/fusion/sets") == "fleet/fusion/sets"
    assert echo.check_key("fleet/**") == "fleet/**"
    with pytest.raises(ValueError, match=r"fleet/fusion/set matches no key of the swarm"):
        echo.check_key("fleet/fusion/set")
    with pytest.raises(ValueError, match="not a key expression"):
        echo.check_key("fleet//sets")


def test_the_writer_queue_is_bounded_in_bytes_and_counts_what_it_drops():
    inbox = _Inbox(limit=10)
    for payload in (b"12345", b"123456", b"12345"):
        inbox.put(Sample("fleet/x", payload, 0, 0))
    assert inbox.dropped == 1 and inbox.used == 10
    assert inbox.get(0.1).payload == b"12345"
    inbox.put(Sample("fleet/x", b"1234", 0, 0))  # room again
    assert inbox.dropped == 1 and inbox.used == 9
    inbox.close()
    assert inbox.get(0.1).payload == b"12345" and inbox.get(0.1).payload == b"1234"
    assert inbox.get(0.1) is None
