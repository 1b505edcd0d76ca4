"""The estimate record: what the bridge publishes on MQTT and replay writes as JSON lines.

Units: metres, m/s, m/s^2, seconds (epoch); axes of the sensor frame; origin where the node
was when it was calibrated. `std` is the 1-sigma position uncertainty per axis. `timeline`
names the node's sample timeline: seq counts samples on it (mod 2^16), and a new one starts at a
reboot, a new calibration, a bridge restart, or after an outage longer than half a seq wrap
(node.py). The JSON Schema is bridge/estimate.schema.json.

Every payload carries `schema`, the version of its form (ESTIMATE_SCHEMA): a key added with a
meaning of its own keeps the number (consumers ignore keys they do not know); a key removed or
renamed, or a unit or meaning changed, raises it, with a CHANGELOG.md "Changed / breaking" entry
and docs/upgrading.md saying what a consumer must do.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import IO, Final

import orjson

#: the version of the estimate payload's form (`"schema"` in every payload and in the JSON Schema)
ESTIMATE_SCHEMA: Final = 1

Vec = tuple[float, float, float]


class EstimateKind(enum.StrEnum):
    FILTERED = "filtered"  # causal, live: the `position` topic
    SMOOTHED = "smoothed"  # RTS over a motion segment that ended in a rest: the `smoothed` topic


@dataclass(slots=True)
class Estimate:
    """A value: treat it as immutable. (Not frozen=True: a frozen dataclass's __init__ costs
    five times as much, and one is built per sample and per smoothed sample.)"""

    node: int
    t: float
    seq: int
    kind: str  # an EstimateKind value
    position: Vec
    velocity: Vec
    acceleration: Vec
    std: Vec
    stationary: bool
    #: the node's sample timeline (NodePipeline.timeline): with seq, what identifies a sample
    timeline: int = 0
    schema: int = ESTIMATE_SCHEMA

    def to_json(self) -> bytes:
        # orjson serialises a slots dataclass itself, in field order, tuples as arrays (the
        # schema is bridge/estimate.schema.json), at a third of the cost of building a dict first
        return orjson.dumps(self)


#: Estimates serialised per orjson call by to_json_lines: its output (about 0.5 MB) stays in the
#: cache; one call over a whole block's estimates costs half as much again per estimate.
JSON_LINES_BATCH: Final = 2048


def write_json_lines(out: IO[bytes], estimates: list[Estimate]) -> None:
    """Each estimate's to_json and a newline to `out`, in one orjson call per JSON_LINES_BATCH:
    the array's objects split at `},{`, which in an estimate's JSON only ever stands between two
    of them (no nested object, no string but `kind`'s two values)."""
    for i in range(0, len(estimates), JSON_LINES_BATCH):
        text = orjson.dumps(estimates[i : i + JSON_LINES_BATCH]).replace(b"},{", b"}\n{")
        out.write(memoryview(text)[1:-1])
        out.write(b"\n")
