import threading
import time

from swarm.wire.deferred import Deferred


def test_calls_run_once_each_in_the_order_due_on_one_thread():
    deferred = Deferred("test")
    ran: list[tuple[str, str]] = []
    done = threading.Event()

    def note(name: str):
        def call() -> None:
            ran.append((name, threading.current_thread().name))
            if len(ran) == 3:
                done.set()

        return call

    deferred.call_later(0.2, note("late"))
    deferred.call_later(0.05, note("early"))
    deferred.call_later(0.05, note("early, asked second"))
    assert done.wait(5.0)
    assert [name for name, _ in ran] == ["early", "early, asked second", "late"]
    assert {thread for _, thread in ran} == {"test"}
    deferred.close()


def test_a_failing_call_is_logged_and_the_next_still_runs(caplog):
    deferred = Deferred("test")
    done = threading.Event()
    deferred.call_later(0.0, lambda: 1 / 0)
    deferred.call_later(0.01, done.set)
    assert done.wait(5.0)
    assert "a deferred call failed" in caplog.text
    deferred.close()


def test_close_drops_what_is_not_due():
    deferred = Deferred("test")
    ran = threading.Event()
    deferred.call_later(0.3, ran.set)
    deferred.close()
    time.sleep(0.4)
    assert not ran.is_set()
