"""The realtime sender thread: it puts the control thread's state records in order, and a
sender starved behind newer records skips the old ones instead of queueing without bound."""

from __future__ import annotations

import threading
from typing import Any

from telerehab_runtime.site import _Sender


class BlockingPublisher:
    """Records every put; the first put blocks until `release` is set (a starved sender)."""

    def __init__(self) -> None:
        self.puts: list[Any] = []
        self.entered = threading.Event()
        self.release = threading.Event()

    def put(self, payload: Any, attachment: bytes | None = None) -> None:
        if not self.puts:
            self.entered.set()
            assert self.release.wait(10), "the test never released the first put"
        self.puts.append(payload)


def _message(record: Any) -> tuple[Any, None]:
    return record, None


def test_the_sender_puts_every_record_in_order_when_it_keeps_up() -> None:
    pub = BlockingPublisher()
    pub.release.set()
    sender = _Sender(pub, "test", _message, max_behind=5)
    for i in range(50):
        sender.send(i)
        if i == 0:
            assert pub.entered.wait(10)
    sender.stop()
    # 50 records queued faster than a thread hand-off may still overtake a few: only what
    # was more than 5 behind may be skipped, and what was put is in order
    assert pub.puts == sorted(pub.puts)
    assert len(pub.puts) + sender.skipped == 50
    assert pub.puts[-1] == 49


def test_a_starved_sender_skips_what_has_more_than_max_behind_newer_records_queued() -> None:
    pub = BlockingPublisher()
    sender = _Sender(pub, "test", _message, max_behind=100)
    sender.send(0)
    assert pub.entered.wait(10)  # record 0 is being put, and the put is stuck
    for i in range(1, 300):
        sender.send(i)
    stopping = threading.Thread(target=sender.stop)
    stopping.start()  # queues the end marker behind record 299, then waits for the thread
    while sender._queue.qsize() < 300:  # records 1-299 and the end marker
        stopping.join(0.001)
    pub.release.set()
    stopping.join(10)
    assert not stopping.is_alive()
    # record i has 300 - i items behind it (the newer records and the end marker): those
    # with more than 100 behind (1-199) are skipped, the newest 100 are put, in order
    assert pub.puts == [0, *range(200, 300)]
    assert sender.skipped == 199
