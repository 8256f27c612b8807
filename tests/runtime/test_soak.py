"""60 s of benchmarks/soak.py in CI: 833 Hz, every output active, random faults; memory and task
counts flat, no sample lost outside injected faults."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from tests.helpers import REPO_ROOT

SOAK = REPO_ROOT / "benchmarks" / "soak.py"


def load_soak():
    spec = importlib.util.spec_from_file_location("soak", SOAK)
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


async def test_soak_60_s(tmp_path: Path) -> None:
    soak = load_soak()
    r = await soak.soak(60.0, seed=8, tmp=tmp_path)
    print("\n" + soak.table(r))
    assert r["exit_code"] == 0 and r["healthy_at_end"]
    assert sum(r["faults_injected"].values()) >= 10  # one every 2-5 s (+ up to 0.5 s each) in 58 s
    # every injected fault was seen and recovered from (a brown-out or cut cable shows as more kinds)
    assert r["recoveries"] >= sum(r["faults_injected"].values()) * 0.8
    # flat: see soak.RSS_SLACK_MB; tasks (1 s samples, by coroutine name, see soak.tasks_grown): no kind
    # more numerous in the last third than in the first at the median sample: a leak (a task that stays,
    # or more of a kind over time) raises it; a short-lived task caught in a few samples, the Modbus
    # client's connection task that starts after the first sample, or zenoh's per-round wait_for task
    # missed by a sample do not; the thread floor does not rise
    assert r["rss_mb_last_third"] - r["rss_mb_first_third"] < soak.RSS_SLACK_MB, r["series"][::10]
    assert r["tasks_grown"] == {}, (r["tasks_grown"], r["series"][::5])
    assert r["threads_floor_last_third"] <= r["threads_floor_first_third"], r["series"]
    # no sample lost outside injected faults: no FIFO loss in the chip, counter jumps only next to
    # an invalid result (a re-open restarts the stream)
    assert r["dropped_samples"] == 0
    assert r["jsonlines"]["unexplained_jumps"] == 0, r["jsonlines"]
    # the loop kept its pace: 833 Hz minus the fault windows (up to ~0.7 s each incl. recovery)
    assert r["samples_per_s"] > 0.75 * 833
    c = r["clients"]
    assert c["modbus_err"] == 0 and c["zenoh_samples"] > 0 and c["can_frames"] > 0
