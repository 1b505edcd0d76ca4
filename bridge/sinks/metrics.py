"""Prometheus metrics (`[bridge] metrics_port`), translated from the service's snapshot at scrape time.

Nothing is counted twice and nothing costs anything per frame: the collector turns the snapshot
(bridge/stats.py) that `bridge/stats` also publishes into metric families when Prometheus asks.
Served on 127.0.0.1 only.
"""

from __future__ import annotations

import socketserver
import threading
from collections.abc import Callable, Iterator
from typing import Any, Final
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import CollectorRegistry, make_wsgi_app
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric

from ..stats import Snapshot

PREFIX = "accelbridge_"
#: connections the kernel holds for the server before it accepts them. prometheus_client's
#: start_http_server listens with socketserver's default of 5: of 300 concurrent loopback scrapes
#: 115 were still unanswered after 20 s (tests/bridge/test_metrics_server.py with 5 here).
#: The kernel caps it at net.core.somaxconn (4096 on this machine).
LISTEN_BACKLOG: Final = 1024


class SnapshotCollector:
    """Translates a Snapshot (bridge/stats.py) into metric families, one snapshot per scrape."""

    def __init__(self, snapshot: Callable[[], Snapshot]) -> None:
        self.snapshot = snapshot

    def collect(self) -> Iterator[Metric]:
        snap = self.snapshot()
        frames = CounterMetricFamily(PREFIX + "frames", "Frames received, by type and node", labels=["type", "node"])
        for (kind, node), n in sorted(snap.frames_by_node.items()):
            frames.add_metric([kind, str(node)], n)
        yield frames
        errors = CounterMetricFamily(PREFIX + "frame_errors", "Frames refused by the decoder, by kind", labels=["kind"])
        for kind, n in sorted(snap.errors.items()):
            errors.add_metric([kind], n)
        yield errors
        node_counters: dict[str, CounterMetricFamily] = {}
        online = GaugeMetricFamily(PREFIX + "node_online", "1 while the node is heard from", labels=["node"])
        for node, view in sorted(snap.nodes.items()):
            online.add_metric([str(node)], 1.0 if view.online else 0.0)
            for name, value in view.counters.items():
                fam = node_counters.setdefault(name, CounterMetricFamily(
                    PREFIX + "node_" + name, f"Per-node pipeline counter {name}", labels=["node"]))  # fmt: skip
                fam.add_metric([str(node)], value)
        yield online
        yield from node_counters.values()
        src_up = GaugeMetricFamily(PREFIX + "source_connected", "1 while the source's link is open", labels=["source"])
        src_counts = CounterMetricFamily(PREFIX + "source_events", "Source counters", labels=["source", "counter"])
        for name, source in snap.sources.items():
            src_up.add_metric([name], 1.0 if source.connected else 0.0)
            for counter, value in sorted(source.counters.items()):
                src_counts.add_metric([name, counter], value)
        yield src_up
        yield src_counts
        yield _gauge("input_queue_depth", "Decoded frames waiting for the pipelines", snap.input["buffered"])
        yield _counter("input_dropped", "Frames dropped from the full input queue", snap.input["dropped"])
        if snap.loop_lag is not None:
            lag = HistogramMetricFamily(PREFIX + "loop_lag_seconds", "How much later than asked the loop ran a timer")
            lag.add_metric([], list(snap.loop_lag.buckets), sum_value=snap.loop_lag.total)
            yield lag
        yield from _mqtt(snap)


def _gauge(name: str, text: str, value: float) -> GaugeMetricFamily:
    return GaugeMetricFamily(PREFIX + name, text, value=value)


def _counter(name: str, text: str, value: float) -> CounterMetricFamily:
    return CounterMetricFamily(PREFIX + name, text, value=value)


def _mqtt(snap: Snapshot) -> Iterator[Metric]:
    mqtt = snap.mqtt
    if mqtt is None:
        return
    yield _gauge("mqtt_connected", "1 while connected to the broker", 1.0 if mqtt.get("connected") else 0.0)
    yield _gauge("mqtt_queue_depth", "Messages waiting for the broker", mqtt.get("buffered", 0))
    yield _counter(
        "mqtt_dropped", "Messages dropped from the full outage buffer (oldest first)", mqtt.get("dropped", 0)
    )
    yield _counter("mqtt_published", "Messages the broker accepted", mqtt.get("published", 0))
    yield _counter("mqtt_connects", "Connections made to the broker", mqtt.get("connects", 0))
    yield _counter("mqtt_decimated", "Estimates not published (above publish_rate_hz)", mqtt.get("decimated", 0))
    for key, name, text in (("publish_latency", "publish_latency_seconds", "Queued to acknowledged by the broker"),
                            ("sample_delay", "sample_delay_seconds",
                             "A filtered estimate's sample time to queued for MQTT")):  # fmt: skip
        hist = snap.mqtt_histograms.get(key)
        if hist is not None:
            fam = HistogramMetricFamily(PREFIX + name, text)
            fam.add_metric([], list(hist.buckets), sum_value=hist.total)
            yield fam


class _Server(socketserver.ThreadingMixIn, WSGIServer):
    """prometheus_client's ThreadingWSGIServer, with a listen backlog for many scrapers."""

    daemon_threads = True  # a hung scraper never holds up the bridge's exit
    request_queue_size = LISTEN_BACKLOG


class _Quiet(WSGIRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:  # the base class names it `format`
        """One line per scrape on stderr is noise; the bridge logs its own way."""


def serve(snapshot: Callable[[], Snapshot], port: int) -> WSGIServer:
    """Serve /metrics on 127.0.0.1:`port` from a daemon thread, each scrape from a fresh
    `snapshot()` (Service.snapshot); the caller may `shutdown()` the server."""
    registry = CollectorRegistry()
    registry.register(SnapshotCollector(snapshot))
    server = make_server("127.0.0.1", port, make_wsgi_app(registry), _Server, handler_class=_Quiet)
    threading.Thread(target=server.serve_forever, name="metrics", daemon=True).start()
    return server
