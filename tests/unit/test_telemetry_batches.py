"""A site's telemetry batches: rows that piled up (a starved chores thread, the wind-down)
go in consecutive batches of at most TELEMETRY_MAX_ROWS rows, so that none is rejected by
the bridge (at most MAX_TELEMETRY_ROWS rows) or lost whole."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from common.protocol import MAX_TELEMETRY_ROWS, Keys, Telemetry, decode
from telerehab_runtime.site import TELEMETRY_MAX_ROWS, _Chores

COLUMNS = ("t_s", "x_m", "y_m")


class Publisher:
    """Matched by a subscriber; keeps every payload put."""

    def __init__(self) -> None:
        self.puts: list[bytes] = []
        self.matching_status = SimpleNamespace(matching=True)

    def put(self, payload: bytes) -> None:
        self.puts.append(payload)


def chores(events: list[tuple[float, str, str]]) -> tuple[_Chores, Publisher]:
    def events_since(cursor: int) -> tuple[list[tuple[float, str, str]], int]:
        return events[cursor:], len(events)

    core = SimpleNamespace(
        trace=SimpleNamespace(columns=COLUMNS), boot_ns=7, events_since=events_since
    )
    site = SimpleNamespace(
        core=core, role="master", keys=Keys("b"), opts=SimpleNamespace(status_every=10**9)
    )
    pub = Publisher()
    return _Chores(site, pub, pub), pub  # type: ignore[arg-type]


def sent(pub: Publisher) -> list[Any]:
    return [decode(p, Telemetry) for p in pub.puts]


def test_a_pile_of_rows_goes_in_batches_of_at_most_the_maximum() -> None:
    assert TELEMETRY_MAX_ROWS <= MAX_TELEMETRY_ROWS
    n = 2 * TELEMETRY_MAX_ROWS + 37
    data = np.arange(n * len(COLUMNS), dtype=np.float64).reshape(n, len(COLUMNS))
    start_ns = np.arange(n, dtype=np.int64) * 1_000_000
    c, pub = chores([(0.1, "HOLD", "WARN")])
    c._send_telemetry(500, data, {"start_ns": start_ns}, final=True)
    c._flush_backlog()
    batches = sent(pub)
    assert [b.seq for b in batches] == [0, 1, 2]
    assert [b.tick for b in batches] == [
        500,
        500 + TELEMETRY_MAX_ROWS,
        500 + 2 * TELEMETRY_MAX_ROWS,
    ]
    rows = [np.frombuffer(b.rows, "<f8").reshape(-1, len(COLUMNS)) for b in batches]
    assert [len(r) for r in rows] == [TELEMETRY_MAX_ROWS, TELEMETRY_MAX_ROWS, 37]
    np.testing.assert_array_equal(np.concatenate(rows), data)
    walls = np.concatenate([np.frombuffer(b.wall_ns, "<i8") for b in batches])
    np.testing.assert_array_equal(walls - walls[0], start_ns)
    assert [b.events for b in batches] == [((0.1, "HOLD", "WARN"),), None, None]
    assert [b.final for b in batches] == [None, None, True]


def test_a_usual_pass_is_one_batch_and_an_empty_final_one_still_goes() -> None:
    c, pub = chores([])
    c._send_telemetry(0, np.zeros((10, len(COLUMNS))), None, final=False)
    c._send_telemetry(10, np.zeros((0, len(COLUMNS))), None, final=True)
    c._send_telemetry(10, np.zeros((0, len(COLUMNS))), None, final=False)  # nothing to send
    c._flush_backlog()
    batches = sent(pub)
    assert [(b.seq, b.tick, len(b.rows) // 24, b.final) for b in batches] == [
        (0, 0, 10, None),
        (1, 10, 0, True),
    ]
