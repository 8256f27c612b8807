"""Prometheus metrics at /metrics: the official prometheus_client, on a registry of our own.

Counters the daemon already keeps (samples, faults by kind, output counts) are not re-counted here:
a custom collector reads them at scrape time from the newest `GatewayStatus` (the daemon's own
counters are the one source of truth, so /metrics, `gatewayd status` and the status registers agree).
Only what the web output itself observes lives in prometheus_client objects: the sample-to-output
age histogram and the page's own counters. Names follow the Prometheus conventions: a ``gatewayd_``
prefix, base units in the name (``_seconds``, ``_degrees``, ``_celsius``), ``_total`` on counters.

Modbus request and CAN frame counters come from the outputs' own counters (`OutputHealth.counters`,
collected into the status counters as ``modbus.requests`` and ``can.<output>``): present while
those outputs run.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, InfoMetricFamily, Metric
from prometheus_client.exposition import CONTENT_TYPE_LATEST

QUALITY_LEVEL = {"UNKNOWN": 0, "POOR": 1, "OK": 2, "GOOD": 3}
ALARM_LEVEL = {"OK": 0, "WARN": 1, "TRIP": 2}
# sample-to-output age: from the daemon's hand-over to this output's publish (ms to a stalled loop)
AGE_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
ANGLES = (("pitch", "pitch_deg"), ("roll", "roll_deg"), ("inclination", "inclination_deg"),
          ("theta", "theta_deg"), ("psi", "psi_deg"), ("slope_longitudinal", "slope_long_deg"),
          ("slope_lateral", "slope_lat_deg"))


def output_state(health_text: str, name: str) -> str:
    """``"modbus ok, 3 dropped"`` -> ``"ok"`` (the daemon's health text: name, state, extras)."""
    rest = health_text[len(name):].strip() if health_text.startswith(name) else health_text
    return rest.split(",")[0].strip().split(" ")[0] or "unknown"


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


class _StatusCollector:
    """Yields the daemon's counters and the newest result's values as metric families at scrape time."""

    def __init__(self, status: Callable[[], Any]) -> None:
        self._status = status  # () -> GatewayStatus | None

    def describe(self) -> list[Metric]:
        return []  # families depend on the outputs running: no fixed description

    def collect(self) -> Iterator[Metric]:
        st = self._status()
        if st is None:
            return
        c: Mapping[str, Any] = st.counters or {}
        info = InfoMetricFamily("gatewayd_build", "Gateway identity and firmware.")
        info.add_metric([], {"gateway_id": str(st.gateway_id), "sensor_id": str(st.sensor_id),
                             "chip": str(st.chip), "version": str(st.firmware_version)})
        yield info
        yield GaugeMetricFamily("gatewayd_uptime_seconds", "Seconds since the daemon started.",
                                value=float(st.uptime_s))
        yield GaugeMetricFamily("gatewayd_ready", "1 once the first batch went through.", value=int(st.ready))
        yield GaugeMetricFamily("gatewayd_sensor_fault", "1 while a sensor fault episode is open.",
                                value=int(st.fault is not None))
        yield CounterMetricFamily("gatewayd_samples_total", "Samples through the pipeline since start.",
                                  value=int(c.get("samples", st.samples)))
        yield CounterMetricFamily("gatewayd_dropped_samples_total", "Samples lost in the chip (FIFO "
                                  "overrun, timestamp gaps) before reaching the daemon.",
                                  value=int(c.get("dropped_samples", 0)))
        faults = CounterMetricFamily("gatewayd_faults_total", "Fault episodes by kind (a sensor "
                                     "episode that changes kind counts each kind once).", labels=["kind"])
        for kind, n in (c.get("faults_by_kind") or {}).items():
            faults.add_metric([str(kind)], int(n))
        yield faults
        yield CounterMetricFamily("gatewayd_fault_episodes_total", "Fault episodes since start.",
                                  value=int(c.get("faults", st.faults)))
        yield CounterMetricFamily("gatewayd_recoveries_total", "Fault episodes recovered from.",
                                  value=int(c.get("recoveries", 0)))
        yield from self._outputs(st, c)
        lat = c.get("loop_latency_ms") or {}
        for stat in ("last", "max", "mean"):
            if _finite(lat.get(stat)):
                yield GaugeMetricFamily(f"gatewayd_loop_latency_{stat}_seconds" if stat != "last"
                                        else "gatewayd_loop_latency_seconds",
                                        f"Sensor loop: bus read + pipeline + hand-over ({stat}).",
                                        value=float(lat[stat]) / 1e3)
        yield from self._calibration(st.calibration or {})
        yield from self._result(st.last_result)
        yield from _protocol_counters(c)

    @staticmethod
    def _outputs(st: Any, c: Mapping[str, Any]) -> Iterator[Metric]:
        up = GaugeMetricFamily("gatewayd_output_up", "1 when the output started and its last "
                               "publish worked.", labels=["output"])
        state = GaugeMetricFamily("gatewayd_output_state", "The output's state (1 for the current one).",
                                  labels=["output", "state"])
        for name, text in (st.outputs or {}).items():
            s = output_state(str(text), name)
            up.add_metric([name], int(s == "ok"))
            state.add_metric([name, s], 1)
        yield up
        yield state
        for key, metric, doc in (("output_published", "gatewayd_output_published_total",
                                  "Results an output delivered."),
                                 ("output_errors", "gatewayd_output_errors_total", "Output errors."),
                                 ("output_dropped", "gatewayd_output_dropped_total",
                                  "Results superseded in an output's mailbox before it took them.")):
            fam = CounterMetricFamily(metric, doc, labels=["output"])
            for name, n in (c.get(key) or {}).items():
                fam.add_metric([name], int(n))
            yield fam

    @staticmethod
    def _calibration(cal: Mapping[str, Any]) -> Iterator[Metric]:
        yield GaugeMetricFamily("gatewayd_calibration_quality", "Calibration quality: 0 UNKNOWN, 1 POOR, "
                                "2 OK, 3 GOOD.", value=QUALITY_LEVEL.get(str(cal.get("quality")), 0))
        yield GaugeMetricFamily("gatewayd_calibration_valid", "1 when the calibration in use passed its "
                                "checks.", value=int(bool(cal.get("valid"))))
        state = GaugeMetricFamily("gatewayd_calibration_state", "Calibration state (1 for the current one).",
                                  labels=["state"])
        state.add_metric([str(cal.get("state", "unknown"))], 1)
        yield state

    @staticmethod
    def _result(r: Any) -> Iterator[Metric]:
        if r is None:
            return
        yield GaugeMetricFamily("gatewayd_result_valid", "1 when the newest result is valid.",
                                value=int(bool(r.valid)))
        yield GaugeMetricFamily("gatewayd_result_flags", "ResultFlag bits of the newest result.",
                                value=int(r.flags))
        angles = GaugeMetricFamily("gatewayd_angle_degrees", "Angles of the newest result (NaN when "
                                   "invalid).", labels=["angle"])
        for label, attr in ANGLES:
            angles.add_metric([label], float(getattr(r, attr)))
        yield angles
        yield GaugeMetricFamily("gatewayd_angle_error_degrees", "Estimated 1-sigma angle error.",
                                value=float(r.error_deg))
        yield GaugeMetricFamily("gatewayd_temperature_celsius", "Sensor die temperature.",
                                value=float(r.temperature_c))
        prof = r.profile
        if prof is not None and getattr(prof, "alarms", None):
            levels = GaugeMetricFamily("gatewayd_alarm_level", "Alarm level: 0 OK, 1 WARN, 2 TRIP.",
                                       labels=["alarm"])
            for name, a in prof.alarms:
                levels.add_metric([name], ALARM_LEVEL.get(a.level.name, 0))
            yield levels


def _protocol_counters(c: Mapping[str, Any]) -> Iterator[Metric]:
    """Modbus requests and CAN frames, when the outputs put them in the status counters."""
    modbus = c.get("modbus")
    if isinstance(modbus, Mapping):
        req = CounterMetricFamily("gatewayd_modbus_requests_total", "Modbus requests by function code "
                                  "and exception code (\"none\" = answered normally).",
                                  labels=["function", "exception"])
        for (fc, exc), n in _pairs(modbus.get("requests") or {}):
            req.add_metric([fc, exc], int(n))
        yield req
    can = c.get("can")
    if isinstance(can, Mapping):
        frames = CounterMetricFamily("gatewayd_can_frames_sent_total", "CAN frames sent.", labels=["output"])
        errors = CounterMetricFamily("gatewayd_can_errors_total", "CAN send errors.", labels=["output"])
        for name, d in can.items():
            frames.add_metric([str(name)], int(d.get("frames_sent", 0)))
            errors.add_metric([str(name)], int(d.get("errors", 0)))
        yield frames
        yield errors


def _pairs(requests: Mapping[str, Any]) -> Iterator[tuple[tuple[str, str], Any]]:
    """``{"3": {"ok": 10, "02": 1}}`` -> (("3", "none"), 10), (("3", "02"), 1)."""
    for fc, by_exc in requests.items():
        if isinstance(by_exc, Mapping):
            for exc, n in by_exc.items():
                yield (str(fc), "none" if exc == "ok" else str(exc)), n
        else:
            yield (str(fc), "none"), by_exc


class WebMetrics:
    """The registry /metrics serves: the status collector plus what the web output observes itself."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self, status: Callable[[], Any]) -> None:
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(_StatusCollector(status))  # type: ignore[arg-type]
        self.age = Histogram("gatewayd_sample_age_seconds", "Age of a result when an output takes it: from "
                             "the daemon's hand-over to the output's publish.", ["output"],
                             buckets=AGE_BUCKETS_S, registry=self.registry)
        self.clients = Gauge("gatewayd_web_clients", "Browsers connected to the live event stream.",
                             registry=self.registry)
        self.events = Counter("gatewayd_web_events", "Live events sent to browsers.", registry=self.registry)
        self.disconnects = Counter("gatewayd_web_slow_clients", "Browsers disconnected because they did not "
                                   "take an event within send_timeout_s.", registry=self.registry)
        self.refused = Counter("gatewayd_web_refused_streams", "Event streams refused by the client caps.",
                               registry=self.registry)
        self.writes = Counter("gatewayd_web_writes", "Write requests by result.", ["result"],
                              registry=self.registry)
        self._age_web = self.age.labels(output="web")

    def observe_age(self, seconds: float) -> None:
        if math.isfinite(seconds) and seconds >= 0:
            self._age_web.observe(seconds)

    def render(self) -> bytes:
        return generate_latest(self.registry)
