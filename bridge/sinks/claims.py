"""Which bridge publishes a node when several hear it: claims on retained `<base>/<node>/owner`.

Bridges that share a bus (or boards heard on two links) and a base topic each claim the nodes
they hear, with a retained JSON claim `{"bridge", "instance", "since", "state_topic"}` on
`<base>/<node>/owner`. Every bridge reads every claim (`<base>/+/owner`) and every bridge state
(`<base>/bridge/+/state`), and applies one rule, so that all reach the same answer from the same
messages: among the valid claims the earliest `since` wins, ties going to the lower bridge id
(then instance). A claim is valid while the bridge state it names does not say `offline`: MQTT
gives a connection one last will, and that will is the bridge's own state
(`<base>/bridge/<id>/state`), so every claim of a bridge that dies lapses with that one message.
A bridge that comes back finds its claims valid again and, being earlier, wins them back.

No publishing before a claim is settled: a node's estimates (and its state) wait, dropped and
counted in `claim_waiting`, until this bridge's own claim has come back from the broker and
CLAIM_SETTLE_S has passed with no earlier claim seen. A retained message is no lock: two
bridges that claim at the same instant both publish only if the earlier claim reaches the other
bridge more than CLAIM_SETTLE_S after the later one's came back to it; they then both publish
until it does, and the loser counts what it published after the winner's `since` in
`claim_duplicates`. The winner republishes its claim when it sees a later one (the retained copy,
which a bridge started later reads, is then the winner's); the loser forgets its own.

A claim from this bridge's id but another instance is a second process started with the same
`bridge.id`: counted in `bridge_id_reused` and logged once (the broker also hands the session
from one to the other, since the id makes the client id).

This module does no I/O: the sink feeds it the messages and gives it `retain(topic, payload)`
and `forget(topic)` (a retained topic kept for reconnects, or no longer).
"""

from __future__ import annotations

import bisect
import collections
import enum
import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final

import orjson

log = logging.getLogger("accelbridge.mqtt")

CLAIM_SETTLE_S: Final = 0.5  # after its own claim comes back, a bridge waits this long for an earlier one
PUBLISHED_KEPT: Final = 8192  # publish times kept per node to count duplicates (then only the newest)
OWNER_MAX: Final = 512  # bytes: a longer owner payload is not a claim
ONLINE: Final = b"online"
OFFLINE: Final = b"offline"


class Held(enum.Enum):
    WAITING = "waiting"  # claimed, not settled
    OWNED = "owned"
    LOST = "lost"  # another bridge's claim is earlier


@dataclass(frozen=True, slots=True, order=True)
class Claim:
    since: float
    bridge: str
    instance: str
    state_topic: str

    @property
    def key(self) -> tuple[str, str]:
        return (self.bridge, self.instance)

    def payload(self) -> bytes:
        return orjson.dumps({"bridge": self.bridge, "instance": self.instance, "since": self.since,
                             "state_topic": self.state_topic})  # fmt: skip


def parse_claim(payload: bytes) -> Claim | None:
    """A claim as published, or None (not JSON, fields missing or of the wrong type)."""
    if not payload or len(payload) > OWNER_MAX:
        return None
    try:
        d = orjson.loads(payload)
    except orjson.JSONDecodeError:
        return None
    if not isinstance(d, dict):
        return None
    since, bridge, instance, topic = d.get("since"), d.get("bridge"), d.get("instance", ""), d.get("state_topic")
    if not isinstance(since, int | float) or isinstance(since, bool) or since != since:
        return None
    if not (isinstance(bridge, str) and isinstance(instance, str) and isinstance(topic, str)):
        return None
    return Claim(float(since), bridge, instance, topic)


@dataclass(slots=True)
class _Mine:
    claim: Claim
    held: Held
    back_at: float | None = None  # monotonic: our claim came back from the broker


class Claims:
    def __init__(self, *, base: str, bridge_id: str, instance: str, state_topic: str,
                 retain: Callable[[str, bytes], None], forget: Callable[[str], None],
                 on_owned: Callable[[int], None], on_lost: Callable[[int], None] | None = None,
                 settle_s: float = CLAIM_SETTLE_S,
                 clock: Callable[[], float] = time.time, monotonic: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        self.base, self.bridge_id, self.instance, self.state_topic = base, bridge_id, instance, state_topic
        self.retain, self.forget, self.on_owned, self.on_lost = retain, forget, on_owned, on_lost
        self.settle_s = settle_s
        self.clock, self.monotonic = clock, monotonic
        self.counters: Counter[str] = Counter()
        self.mine: dict[int, _Mine] = {}
        self.others: dict[int, dict[tuple[str, str], Claim]] = {}  # node -> claims by other bridges
        self.bridge_states: dict[str, bool] = {}  # state topic -> online
        self.last_owner: dict[int, tuple[str, str]] = {}  # node -> whose claim the topic last carried
        self._published: dict[int, collections.deque[float]] = {}
        self._reuse_logged = False
        self.stopping = False  # the bridge says offline itself now: its own offline is no one else's

    @property
    def filters(self) -> list[tuple[str, int]]:
        """QoS 0: a session lost is a resubscription anyway, and NATS's MQTT gateway makes each
        QoS 1 subscription a JetStream consumer, which it refuses while a peer's death is elected
        over (claims that never come back would hold every node)."""
        return [(f"{self.base}/+/owner", 0), (f"{self.base}/bridge/+/state", 0)]

    def owner_topic(self, node: int) -> str:
        return f"{self.base}/{node}/owner"

    # --- the sink's fast path ---------------------------------------------------------------------

    def allows(self, node: int) -> bool:
        """May this bridge publish node's estimate now? (claims the node when nobody else has)"""
        mine = self.mine.get(node)
        if mine is not None and mine.held is Held.OWNED:
            published = self._published.get(node)
            if published is None:
                published = self._published[node] = collections.deque(maxlen=PUBLISHED_KEPT)
            published.append(self.clock())
            return True
        if mine is None:
            if self._winner(node) is not None:
                self._lose(node, None)
                self.counters["not_ours"] += 1
                return False
            mine = self._claim(node)
        if mine.held is Held.WAITING:
            if mine.back_at is not None and self.monotonic() - mine.back_at >= self.settle_s:
                mine.held = Held.OWNED
                log.info("mqtt: node %d: claimed by this bridge (%s)", node, self.bridge_id)
                self.on_owned(node)
                return self.allows(node)
            self.counters["claim_waiting"] += 1
            return False
        self.counters["not_ours"] += 1
        return False

    def owned(self, node: int) -> bool:
        mine = self.mine.get(node)
        return mine is not None and mine.held is Held.OWNED

    # --- what the broker says -----------------------------------------------------------------------

    def on_owner(self, node: int, payload: bytes) -> None:
        """A message on `<base>/<node>/owner` (retained or live)."""
        claim = parse_claim(payload)
        if claim is None:
            if payload:
                self.counters["claims_malformed"] += 1
            self.last_owner.pop(node, None)
            return
        self.last_owner[node] = claim.key
        mine = self.mine.get(node)
        if claim.bridge == self.bridge_id and claim.instance == self.instance:
            if mine is not None and mine.claim == claim and mine.back_at is None:
                mine.back_at = self.monotonic()
            return
        if claim.bridge == self.bridge_id:
            self.counters["bridge_id_reused"] += 1
            if not self._reuse_logged:
                self._reuse_logged = True
                log.error("mqtt: another process claims nodes as bridge %s (instance %s; this one is %s): give "
                          "each bridge its own bridge.id (counted in mqtt.claims.bridge_id_reused)",
                          self.bridge_id, ascii(claim.instance[:16])[1:-1], self.instance)  # fmt: skip
        others = self.others.setdefault(node, {})
        others[claim.key] = claim
        self._settle(node)

    def on_bridge_state(self, topic: str, payload: bytes) -> None:
        """A message on `<base>/bridge/<id>/state`: claims naming it are valid unless it says offline."""
        online = payload != OFFLINE
        if self.bridge_states.get(topic) == online:
            return
        self.bridge_states[topic] = online
        if topic == self.state_topic and not online and not self.stopping:
            # (a second process with this id died, and its will spoke for us): said again
            self.counters["own_state_restored"] += 1
            self.retain(self.state_topic, ONLINE)
            return
        for node in [n for n, claims in self.others.items() if any(c.state_topic == topic for c in claims.values())]:
            self._settle(node)

    def on_connect(self) -> None:
        """A new session: every waiting claim must come back again from this broker."""
        for mine in self.mine.values():
            if mine.held is Held.WAITING:
                mine.back_at = None

    # --- the rule ----------------------------------------------------------------------------------

    def _valid(self, claim: Claim) -> bool:
        return self.bridge_states.get(claim.state_topic, True)

    def _winner(self, node: int) -> Claim | None:
        """The earliest valid claim of another bridge, or None."""
        valid = [c for c in self.others.get(node, {}).values() if self._valid(c)]
        return min(valid, key=_order) if valid else None

    def _claim(self, node: int) -> _Mine:
        claim = Claim(round(self.clock(), 6), self.bridge_id, self.instance, self.state_topic)
        mine = self.mine[node] = _Mine(claim, Held.WAITING)
        self.counters["claims_made"] += 1
        self.retain(self.owner_topic(node), claim.payload())
        return mine

    def _settle(self, node: int) -> None:
        mine = self.mine.get(node)
        winner = self._winner(node)
        if mine is None:
            return
        if mine.held is Held.LOST:
            if winner is None:  # the owner's claim lapsed: the next estimate claims it afresh
                del self.mine[node]
                log.info("mqtt: node %d: its owner's claim lapsed; this bridge claims it", node)
            return
        if winner is not None and _order(winner) < _order(mine.claim):
            self._lose(node, winner)
        elif self.last_owner.get(node) != mine.claim.key:
            self.counters["claims_republished"] += 1
            if winner is not None:
                log.warning("mqtt: node %d: bridge %s claims it too, later (%.3f s): this bridge keeps it",
                            node, winner.bridge, winner.since - mine.claim.since)  # fmt: skip
            self.retain(self.owner_topic(node), mine.claim.payload())

    def _lose(self, node: int, winner: Claim | None) -> None:
        mine = self.mine.get(node)
        was_owned = mine is not None and mine.held is Held.OWNED
        winner = winner or self._winner(node)
        assert winner is not None
        if mine is not None:
            self.forget(self.owner_topic(node))
            self.counters["claims_lost"] += 1
        published = self._published.pop(node, None)
        duplicates = 0
        if was_owned and published:
            duplicates = len(published) - bisect.bisect_left(published, winner.since)
            self.counters["claim_duplicates"] += duplicates
        self.mine[node] = _Mine(mine.claim if mine is not None else winner, Held.LOST)
        if was_owned and self.on_lost is not None:
            self.on_lost(node)
        log.warning("mqtt: node %d: bridge %s claimed it first (%s): not published by this bridge%s", node,
                    winner.bridge, f"since {winner.since:.3f}",
                    f" ({duplicates} estimates published by both, counted in mqtt.claims.claim_duplicates)"
                    if was_owned else "")  # fmt: skip

    def stats(self) -> dict[str, Any]:
        held = Counter(m.held.value for m in self.mine.values())
        return {"bridge": self.bridge_id, **dict(held), **self.counters}


def _order(claim: Claim) -> tuple[float, str, str]:
    return (claim.since, claim.bridge, claim.instance)
