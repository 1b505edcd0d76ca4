"""Prometheus metrics (`[bridge] metrics_port`), read from the service's counters at scrape time.

Nothing is counted twice and nothing costs anything per frame: the collector turns the same
counters `bridge/stats` publishes into metric families when Prometheus asks. Served on
127.0.0.1 only.
"""

from __future__ import annotations

import socketserver
import threading
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any, Final
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import CollectorRegistry, make_wsgi_app
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric

if TYPE_CHECKING:
    from .service import Service

PREFIX = "accelbridge_"
#: connections the kernel holds for the server before it accepts them. prometheus_client's
#: start_http_server listens with socketserver's default of 5: of 300 concurrent loopback scrapes
#: 115 were still unanswered after 20 s (tests/bridge/test_metrics_server.py with 5 here).
#: The kernel caps it at net.core.somaxconn (4096 on this machine).
LISTEN_BACKLOG: Final = 1024


class ServiceCollector:
    def __init__(self, service: Service) -> None:
        self.service = service

    def collect(self) -> Iterator[Metric]:
        svc = self.service
        frames = CounterMetricFamily(PREFIX + "frames", "Frames received, by type and node", labels=["type", "node"])
        for (kind, node), n in sorted(svc.dispatcher.node_frames.items()):
            frames.add_metric([kind, str(node)], n)
        yield frames
        errors = CounterMetricFamily(PREFIX + "frame_errors", "Frames refused by the decoder, by kind", labels=["kind"])
        for kind, n in sorted(svc.dispatcher.errors.items()):
            errors.add_metric([kind], n)
        yield errors
        node_counters: dict[str, CounterMetricFamily] = {}
        online = GaugeMetricFamily(PREFIX + "node_online", "1 while the node is heard from", labels=["node"])
        for node, pipe in sorted(svc.dispatcher.pipelines.items()):
            online.add_metric([str(node)], 1.0 if svc.node_online.get(node) else 0.0)
            for name, value in pipe.describe()["counters"].items():
                fam = node_counters.setdefault(name, CounterMetricFamily(
                    PREFIX + "node_" + name, f"Per-node pipeline counter {name}", labels=["node"]))  # fmt: skip
                fam.add_metric([str(node)], value)
        yield online
        yield from node_counters.values()
        src_up = GaugeMetricFamily(PREFIX + "source_connected", "1 while the source's link is open", labels=["source"])
        src_counts = CounterMetricFamily(PREFIX + "source_events", "Source counters", labels=["source", "counter"])
        for source in svc.sources:
            src_up.add_metric([source.name], 1.0 if source.connected else 0.0)
            for name, value in sorted(source.counters.items()):
                src_counts.add_metric([source.name, name], value)
        yield src_up
        yield src_counts
        yield _gauge("input_queue_depth", "Decoded frames waiting for the pipelines", len(svc.input))
        yield _counter("input_dropped", "Frames dropped from the full input queue", svc.input.dropped)
        yield from _mqtt(svc)


def _gauge(name: str, text: str, value: float) -> GaugeMetricFamily:
    return GaugeMetricFamily(PREFIX + name, text, value=value)


def _counter(name: str, text: str, value: float) -> CounterMetricFamily:
    return CounterMetricFamily(PREFIX + name, text, value=value)


def _mqtt(svc: Any) -> Iterator[Metric]:
    sink = svc.mqtt
    if sink is None:
        return
    yield _gauge("mqtt_connected", "1 while connected to the broker", 1.0 if sink.connected else 0.0)
    yield _gauge("mqtt_queue_depth", "Messages waiting for the broker", len(sink.queue))
    yield _counter("mqtt_dropped", "Messages dropped from the full outage buffer (oldest first)", sink.queue.dropped)
    yield _counter("mqtt_published", "Messages the broker accepted", sink.counters["published"])
    yield _counter("mqtt_connects", "Connections made to the broker", sink.counters["connects"])
    yield _counter("mqtt_decimated", "Estimates not published (above publish_rate_hz)", sink.counters["decimated"])
    hist = sink.latency
    fam = HistogramMetricFamily(PREFIX + "publish_latency_seconds", "Queued to acknowledged by the broker")
    fam.add_metric([], hist.cumulative(), sum_value=hist.sum)
    yield fam
    hist = sink.sample_delay
    fam = HistogramMetricFamily(PREFIX + "sample_delay_seconds", "A filtered estimate's sample time to queued for MQTT")
    fam.add_metric([], hist.cumulative(), sum_value=hist.sum)
    yield fam


class _Server(socketserver.ThreadingMixIn, WSGIServer):
    """prometheus_client's ThreadingWSGIServer, with a listen backlog for many scrapers."""

    daemon_threads = True  # a hung scraper never holds up the bridge's exit
    request_queue_size = LISTEN_BACKLOG


class _Quiet(WSGIRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:  # the base class names it `format`
        """One line per scrape on stderr is noise; the bridge logs its own way."""


def serve(service: Service, port: int) -> WSGIServer:
    """Serve /metrics on 127.0.0.1:`port` from a daemon thread; the caller may `shutdown()` it."""
    registry = CollectorRegistry()
    registry.register(ServiceCollector(service))
    server = make_server("127.0.0.1", port, make_wsgi_app(registry), _Server, handler_class=_Quiet)
    threading.Thread(target=server.serve_forever, name="metrics", daemon=True).start()
    return server
