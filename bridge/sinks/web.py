"""The live page (`[web]`): an aiohttp server in the service's TaskGroup, a page and a WebSocket feed.

Theory of operation. The service hands every estimate to `WebSink.on_estimate`, which only keeps
the newest filtered one per node (a dict store: nothing the browser does can slow the pipelines).
A tick task, TICK_HZ times a second, turns what changed since the last tick into one JSON frame,
encoded once, and puts it in every client's queue; so no node reaches a client more than TICK_HZ
times a second, and the newest wins. Each client's queue holds CLIENT_QUEUE frames and drops the
oldest (counted, `web_updates_dropped`); its own sender task writes them, each write within
SEND_DEADLINE_S, and a client that does not keep up with that, or does not answer the WebSocket
pings within HEARTBEAT_S, is cut off (`web_clients_dropped_slow`). Node states (calibration,
link, counters) go out every STATES_S and on connection.

Every request's Host header must name this server (the bound address, localhost on loopback, or
`web.allowed_hosts`): a page on another site that a DNS rebinding points at 127.0.0.1 arrives
with its own name and is refused (`web_refused_host`). A WebSocket upgrade that carries an
Origin must come from this server's own origin (`web_refused_origin`); browsers always send one,
so no other site's page can read the feed. At most `web.max_clients` feeds at once
(`web_refused_full`).

Every connection must deliver its request's head (the request line and headers) within
`head_deadline_s` of connecting, whatever it sends meanwhile (a client sending a byte a minute
gains nothing), and each later request's head within twice that of the last answer (aiohttp's
keep-alive timer); else it is cut (`web_heads_timed_out`). At most MAX_PENDING_HEADS connections
wait for their head at once: past that the oldest is cut (`web_heads_evicted`) once it has waited
EVICT_AFTER_S, so half-sent requests cannot hold every file descriptor. aiohttp has no such deadline on a connection's first
request in every version this package allows, hence ours, at the transport.

Messages from the page are small JSON objects (MESSAGE_MAX bytes); anything else is counted
(`web_bad_messages`) and the connection closed.

The page is read-only. With `commands.enabled` the bridge makes a token at start and logs the
page's URL with it; a command from the page must carry it (`web_commands_refused_token`) and
then goes through the same gate as an MQTT command (Service.admit_command and on_command).

aiohttp is the `[web]` extra: it is imported where the server starts, so that a service without
it never loads it (tests/test_dependencies.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import pathlib
import secrets
import socket
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any, Final

import orjson

from ..config import WebConfig
from ..errors import UsageError
from ..pipeline.estimate import Estimate, EstimateKind

log = logging.getLogger("accelbridge.web")

TICK_HZ: Final = 30.0  # frames a second at most, so at most this many updates per node per client
STATES_S: Final = 1.0  # node states (calibration, link, counters) this often
CLIENT_QUEUE: Final = 8  # frames waiting per client; the oldest go first (counted)
SEND_DEADLINE_S: Final = 5.0  # one frame's write; a client slower than this is cut off
HEARTBEAT_S: Final = 5.0  # WebSocket ping period; no pong within half of it: cut off
MESSAGE_MAX: Final = 4096  # bytes of one message from the page
#: a connection's request head must arrive within this of connecting (or of the last answer)
HEAD_DEADLINE_S: Final = 10.0
#: connections waiting for their request head at once; past this the oldest is cut, if it has
#: waited EVICT_AFTER_S (a burst of real clients, whose heads are on their way, is not cut)
MAX_PENDING_HEADS: Final = 1024
EVICT_AFTER_S: Final = 1.0
LISTEN_BACKLOG: Final = 1024
#: the socket's send buffer for a feed: what a client that stops reading can hold up in the kernel
#: before its writes block (and then its deadline runs)
SEND_BUFFER: Final = 65536
PAGE_DIR: Final = pathlib.Path(__file__).resolve().parent / "web_page"
ASSETS: Final = {"/": ("index.html", "text/html"), "/app.js": ("app.js", "text/javascript"),
                 "/style.css": ("style.css", "text/css")}  # fmt: skip
#: every response: nothing from elsewhere, no framing by another site (the command buttons)
HEADERS: Final = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'; base-uri 'none'",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}
LOOPBACK: Final = frozenset({"127.0.0.1", "localhost", "::1"})

Truth = Callable[[int, int], "tuple[float, float, float] | None"]
States = Callable[[], dict[int, dict[str, Any]]]
CommandHook = Callable[[str, str, bytes, bool], Any]


def allowed_hosts(config: WebConfig, port: int) -> frozenset[str]:
    """The Host header values (lower case, with the port) this server answers to."""
    names = {config.host, *config.allowed_hosts}
    if config.host in LOOPBACK or config.host in ("0.0.0.0", "::"):
        names |= LOOPBACK
    out: set[str] = set()
    for name in names:
        name = name.lower()
        out.add(f"[{name}]:{port}" if ":" in name else f"{name}:{port}")
    return frozenset(out)


def _vec(v: Any) -> list[float]:
    return [round(float(x), 6) for x in v]


class _Client:
    """One feed: its frames waiting (the newest CLIENT_QUEUE) and the event its sender waits on."""

    __slots__ = ("frames", "ready")

    def __init__(self) -> None:
        self.frames: deque[str] = deque(maxlen=CLIENT_QUEUE)
        self.ready = asyncio.Event()


class WebSink:
    """The page and its feed; `start()` binds (UsageError when it cannot), `run()` ticks until
    cancelled, `close()` stops serving. `counters` is the service's own Counter (its stats)."""

    def __init__(self, config: WebConfig, *, counters: Counter[str], states: States, commands_enabled: bool,
                 admit: CommandHook | None = None, on_command: CommandHook | None = None,
                 head_deadline_s: float = HEAD_DEADLINE_S) -> None:  # fmt: skip
        if not head_deadline_s > 0:
            raise ValueError(f"head_deadline_s must be positive, not {head_deadline_s!r}")
        self.config = config
        self.head_deadline_s = head_deadline_s
        self.counters = counters
        self.states = states
        self.truth: Truth | None = None  # the demo's simulator truth, by (node, seq)
        self.commands_enabled = commands_enabled and admit is not None and on_command is not None
        self.token = secrets.token_urlsafe(16) if self.commands_enabled else None
        self._admit, self._on_command = admit, on_command
        self._latest: dict[int, Estimate] = {}
        self._dirty: set[int] = set()
        self._clients: set[_Client] = set()
        self._runner: Any = None
        self._server: asyncio.Server | None = None
        #: connections still without their first request's head, oldest first, with their deadline
        self._pending: dict[Any, tuple[float, asyncio.TimerHandle]] = {}
        self._evicted: set[Any] = set()  # cut at the loop's next turn unless their head comes first
        self.port = config.port
        self._hosts: frozenset[str] = frozenset()
        self._assets: dict[str, tuple[bytes, str]] = {}
        self.stats_json: Callable[[], dict[str, Any]] | None = None  # Service.stats, for /stats.json

    @property
    def url(self) -> str:
        host = f"[{self.config.host}]" if ":" in self.config.host else self.config.host
        host = "127.0.0.1" if host in ("0.0.0.0", "[::]") else host
        return f"http://{host}:{self.port}/"

    # --- what the service calls -----------------------------------------------------------------

    def on_estimate(self, est: Estimate) -> None:
        if est.kind == EstimateKind.FILTERED:
            self._latest[est.node] = est
            self._dirty.add(est.node)

    async def start(self) -> None:
        try:
            from aiohttp import web
        except ImportError:
            raise UsageError(
                "web.enabled needs aiohttp, which is not installed: pip install 'accelbridge[web]'"
            ) from None
        for path, (name, kind) in ASSETS.items():
            self._assets[path] = ((PAGE_DIR / name).read_bytes(), kind)
        app = web.Application(middlewares=[self._host_check(web)], client_max_size=MESSAGE_MAX)
        app.router.add_get("/", self._asset)
        app.router.add_get("/app.js", self._asset)
        app.router.add_get("/style.css", self._asset)
        app.router.add_get("/feed", self._feed)
        app.router.add_get("/stats.json", self._stats)
        # keepalive_timeout: a kept-alive connection's next request head within twice the deadline
        # of the last answer (aiohttp's keep-alive timer; newer aiohttp also starts it at connect:
        # twice, so that ours, counted, cuts a first head first)
        runner = web.AppRunner(app, access_log=None, handle_signals=False, keepalive_timeout=2 * self.head_deadline_s)
        await runner.setup()
        self._runner = runner
        try:  # our own listener (not web.TCPSite): each connection's head deadline starts at connect
            self._server = await asyncio.get_running_loop().create_server(
                self._protocol, self.config.host, self.config.port, backlog=LISTEN_BACKLOG, reuse_address=True
            )
        except OSError as exc:
            await self.close()
            raise UsageError(f"web.port {self.config.port} on {self.config.host}: {exc.strerror or exc}") from None
        if self._server.sockets:  # the bound port (port 0: one the kernel chose)
            self.port = int(self._server.sockets[0].getsockname()[1])
        self._hosts = allowed_hosts(self.config, self.port)
        log.info("web page on %s", self.url)
        if self.token is not None:
            log.warning("web: commands from the page are on; open %s#token=%s", self.url, self.token)

    async def run(self) -> None:
        period = 1.0 / TICK_HZ
        next_states = 0.0
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(period)
            now = loop.time()
            states = None
            if now >= next_states:
                next_states = now + STATES_S
                states = self._states_payload()
            if not self._clients:
                self._dirty.clear()
                continue
            frame = self._frame(states)
            if frame is not None:
                self._broadcast(frame)

    async def close(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.close()  # no new connections; runner.cleanup() closes those there are
        for _, handle in self._pending.values():
            handle.cancel()
        self._pending.clear()
        self._evicted.clear()
        if self._runner is not None:
            runner, self._runner = self._runner, None
            with contextlib.suppress(Exception):
                await asyncio.wait_for(runner.cleanup(), 5.0)

    # --- connections ------------------------------------------------------------------------------

    def _protocol(self) -> Any:
        """aiohttp's protocol for a new connection, with its head deadline (and room for it)."""
        proto = self._runner.server()
        loop = asyncio.get_running_loop()
        now = loop.time()
        while len(self._pending) >= MAX_PENDING_HEADS:
            oldest, (since, handle) = next(iter(self._pending.items()))
            if now - since < EVICT_AFTER_S:
                break
            del self._pending[oldest]
            handle.cancel()
            self._evicted.add(oldest)
            # call_soon: one accepted in this same turn of the loop gets its transport first
            loop.call_soon(self._evict, oldest)
        self._pending[proto] = (now, loop.call_later(self.head_deadline_s, self._cut, proto, "web_heads_timed_out"))
        return proto

    def _cut(self, proto: Any, counter: str) -> None:
        self._pending.pop(proto, None)
        transport = proto.transport  # None: closed already (aiohttp's BaseProtocol clears it)
        if transport is not None:
            transport.abort()
            self.counters[counter] += 1

    def _evict(self, proto: Any) -> None:
        if proto in self._evicted:
            self._evicted.discard(proto)
            self._cut(proto, "web_heads_evicted")

    def _head_arrived(self, request: Any) -> None:
        self._evicted.discard(request.protocol)
        pending = self._pending.pop(request.protocol, None)
        if pending is not None:
            pending[1].cancel()

    # --- frames -----------------------------------------------------------------------------------

    def _frame(self, states: dict[str, Any] | None) -> str | None:
        if not self._dirty and states is None:
            return None
        updates = []
        for node in sorted(self._dirty):
            est = self._latest[node]
            item: dict[str, Any] = {"node": node, "seq": est.seq, "t": est.t, "kind": est.kind,
                                    "p": _vec(est.position), "v": _vec(est.velocity), "std": _vec(est.std),
                                    "rest": est.stationary}  # fmt: skip
            if self.truth is not None:
                truth = self.truth(node, est.seq)
                if truth is not None:
                    item["truth"] = _vec(truth)
            updates.append(item)
        self._dirty.clear()
        out: dict[str, Any] = {"type": "update", "estimates": updates}
        if states is not None:
            out["states"] = states
        return orjson.dumps(out).decode()

    def _states_payload(self) -> dict[str, Any]:
        nodes = {str(n): s for n, s in sorted(self.states().items())}
        web = {k: v for k, v in self.counters.items() if k.startswith("web_")}
        return {"nodes": nodes, "web": web, "clients": len(self._clients), "time": time.time()}

    def _broadcast(self, frame: str) -> None:
        for client in self._clients:
            if len(client.frames) == CLIENT_QUEUE:
                self.counters["web_updates_dropped"] += 1
            client.frames.append(frame)
            client.ready.set()

    # --- HTTP -------------------------------------------------------------------------------------

    def _host_check(self, web: Any) -> Any:
        @web.middleware  # type: ignore[untyped-decorator]
        async def check(request: Any, handler: Any) -> Any:
            self._head_arrived(request)
            host = (request.headers.get("Host") or "").lower()
            if host not in self._hosts:
                self.counters["web_refused_host"] += 1
                return web.Response(status=421, text="unknown Host\n", headers=HEADERS)
            response = await handler(request)
            if not isinstance(response, web.WebSocketResponse):
                response.headers.update(HEADERS)
            return response

        return check

    async def _asset(self, request: Any) -> Any:
        from aiohttp import web

        body, kind = self._assets[request.path]
        return web.Response(body=body, content_type=kind, charset="utf-8")

    async def _stats(self, request: Any) -> Any:
        from aiohttp import web

        stats = self.stats_json() if self.stats_json is not None else {}
        return web.Response(body=orjson.dumps(stats), content_type="application/json")

    async def _feed(self, request: Any) -> Any:
        from aiohttp import WSMsgType, web

        origin = request.headers.get("Origin")
        if origin is not None and not self._same_origin(origin):
            self.counters["web_refused_origin"] += 1
            return web.Response(status=403, text="cross-origin WebSocket refused\n", headers=HEADERS)
        if len(self._clients) >= self.config.max_clients:
            self.counters["web_refused_full"] += 1
            return web.Response(status=503, text="too many clients\n", headers=HEADERS)
        ws = web.WebSocketResponse(heartbeat=HEARTBEAT_S, max_msg_size=MESSAGE_MAX, compress=False,
                                   timeout=1.0)  # fmt: skip
        if not ws.can_prepare(request).ok:
            self.counters["web_bad_requests"] += 1
            return web.Response(status=400, text="a WebSocket upgrade is expected here\n", headers=HEADERS)
        client = _Client()
        self._clients.add(client)  # its slot, taken before the handshake's await: no race past max_clients
        try:
            await ws.prepare(request)
        except BaseException:
            self._clients.discard(client)
            raise
        sock = request.transport.get_extra_info("socket") if request.transport is not None else None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        client.frames.appendleft(orjson.dumps({"type": "hello", "commands": self.commands_enabled,
                                               "demo": self.truth is not None, "tick_hz": TICK_HZ,
                                               "states": self._states_payload()}).decode())  # fmt: skip
        client.ready.set()
        self.counters["web_clients_connected"] += 1
        sender = asyncio.create_task(self._send(ws, client, request), name="web:send")
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    if not await self._message(ws, msg.data):
                        break
                elif msg.type == WSMsgType.ERROR:
                    break
                else:  # binary: the page never sends any
                    self.counters["web_bad_messages"] += 1
                    break
            exc = ws.exception()
            if exc is not None:
                if isinstance(exc, asyncio.TimeoutError | TimeoutError) or "timeout" in type(exc).__name__.lower():
                    self.counters["web_clients_dropped_slow"] += 1  # no pong: not reading
                else:
                    self.counters["web_bad_frames"] += 1  # a protocol error (aiohttp closes with 1002/1009)
        finally:
            self._clients.discard(client)
            sender.cancel()
            with contextlib.suppress(BaseException):
                await sender
            if not ws.closed:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(ws.close(), 1.0)
        return ws

    def _same_origin(self, origin: str) -> bool:
        scheme, _, rest = origin.lower().partition("://")
        return scheme == "http" and rest in self._hosts

    async def _send(self, ws: Any, client: _Client, request: Any) -> None:
        while True:
            await client.ready.wait()
            while client.frames:
                frame = client.frames.popleft()
                try:
                    async with asyncio.timeout(SEND_DEADLINE_S):
                        await ws.send_str(frame)
                except TimeoutError:
                    self.counters["web_clients_dropped_slow"] += 1
                    if request.transport is not None:
                        request.transport.abort()
                    return
                except (ConnectionError, RuntimeError):
                    return
                self.counters["web_frames_sent"] += 1
            client.ready.clear()

    async def _message(self, ws: Any, text: str) -> bool:
        """A message from the page: only `command`; False closes the connection (counted)."""
        try:
            msg = orjson.loads(text)
        except orjson.JSONDecodeError:
            msg = None
        if not isinstance(msg, dict) or msg.get("type") != "command":
            self.counters["web_bad_messages"] += 1
            return False
        node, name, arg, token = msg.get("node"), msg.get("name"), msg.get("arg", "0"), msg.get("token")
        if not (isinstance(node, int) and isinstance(name, str) and isinstance(arg, str)):
            self.counters["web_bad_messages"] += 1
            return False
        if not self.commands_enabled or self._admit is None or self._on_command is None:
            self.counters["web_commands_refused_disabled"] += 1
            await ws.send_str(orjson.dumps({"type": "refused", "why": "commands are disabled"}).decode())
            return True
        if not isinstance(token, str) or self.token is None or not hmac.compare_digest(token, self.token):
            self.counters["web_commands_refused_token"] += 1
            await ws.send_str(orjson.dumps({"type": "refused", "why": "wrong token"}).decode())
            return True
        payload = arg.encode("utf-8", "replace")
        if self._admit(str(node), name, payload, False):  # the MQTT gate: enabled, allowlist, rate
            self._on_command(str(node), name, payload, False)
            self.counters["web_commands"] += 1
            await ws.send_str(orjson.dumps({"type": "accepted", "node": node, "name": name}).decode())
        else:
            await ws.send_str(orjson.dumps({"type": "refused", "why": "refused by the command gate"}).decode())
        return True
