"""The log-flood helpers (issue 21: one line per refused write or bad frame from an unauthenticated
peer is a flood): the first line of a kind at once, the repeats summed up once per window."""

from __future__ import annotations

import logging

import pytest

from gatewayd.runtime.logs import FloodFilter, LogAggregator


def test_repeats_are_counted_and_summed_up_once_per_window(caplog: pytest.LogCaptureFixture) -> None:
    now = [0.0]
    agg = LogAggregator(logging.getLogger("gatewayd.test"), window_s=10.0)

    def clock() -> float:
        return now[0]

    with caplog.at_level(logging.INFO, logger="gatewayd.test"):
        for i in range(1000):  # 1000 refused writes from one peer within 1 s
            now[0] = i * 0.001
            agg.log(logging.INFO, ("refused", "10.0.0.9"), "refused write from %s", "10.0.0.9", clock=clock)
        agg.log(logging.INFO, ("refused", "10.0.0.7"), "refused write from %s", "10.0.0.7", clock=clock)
        now[0] = 10.5
        agg.flush(clock=clock)
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["refused write from 10.0.0.9", "refused write from 10.0.0.7",
                     "999 more like this in 10 s (not logged one by one): refused write from 10.0.0.9"]
    assert agg.suppressed == 999


def test_keys_invented_by_a_peer_do_not_grow_the_table() -> None:
    agg = LogAggregator(logging.getLogger("gatewayd.test"), window_s=10.0, max_keys=8)
    for i in range(10_000):
        agg.log(logging.DEBUG, ("peer", i), "x", clock=lambda: 1.0)
    assert len(agg._open) <= 9 and agg.suppressed >= 10_000 - 9


def test_flood_filter_on_a_library_logger(caplog: pytest.LogCaptureFixture) -> None:
    lib = logging.getLogger("fake_pymodbus")
    filt = FloodFilter(window_s=60.0)
    lib.addFilter(filt)
    try:
        with caplog.at_level(logging.ERROR):
            for pid in range(500):
                lib.error("Unknown protocol id %d", pid)
            lib.error("another message")
    finally:
        lib.removeFilter(filt)
    msgs = [r.getMessage() for r in caplog.records if r.name == "fake_pymodbus"]
    assert msgs == ["Unknown protocol id 0", "another message"]


def test_handler_filter_aggregates_libraries_and_leaves_gatewayd_alone() -> None:
    filt = FloodFilter(window_s=60.0, foreign_only=True)

    def record(name: str, msg: str) -> logging.LogRecord:
        return logging.LogRecord(name, logging.ERROR, __file__, 1, msg, (), None)

    lib = [filt.filter(record("pymodbus.logging", "Unknown protocol id")) for _ in range(100)]
    ours = [filt.filter(record("gatewayd.daemon", "status: %s")) for _ in range(100)]
    assert sum(lib) == 1 and all(ours)
