"""DropOldest and Lanes: the bounded buffers between the stages (bridge/buffer.py)."""

from __future__ import annotations

import asyncio

import pytest

from bridge.buffer import DropOldest, Lanes


def test_full_buffer_drops_the_oldest_and_counts_each() -> None:
    q: DropOldest[int] = DropOldest(3)
    q.put_many(range(5))  # 0 and 1 cannot fit
    assert len(q) == 3 and q.dropped == 2 and q.high_water == 3
    q.put(5)
    assert q.dropped == 3
    assert q.take(10) == [3, 4, 5]  # the newest kept, in order
    assert len(q) == 0 and q.high_water == 3


def test_nothing_is_lost_that_is_not_counted() -> None:
    q: DropOldest[int] = DropOldest(7)
    taken: list[int] = []
    for start in range(0, 1000, 13):  # bursts larger and smaller than the buffer, drained unevenly
        q.put_many(range(start, start + 13))
        taken += q.take(start % 11)
    taken += q.take(100)
    total = len(range(0, 1000, 13)) * 13
    assert len(taken) + q.dropped == total
    assert taken == sorted(taken)  # dropping the oldest never reorders


def test_push_front_keeps_returned_items_ahead_and_still_caps() -> None:
    q: DropOldest[int] = DropOldest(4)
    q.put_many([10, 11])
    q.push_front([8, 9])  # taken earlier, not delivered: they go first
    assert q.take(10) == [8, 9, 10, 11] and q.dropped == 0
    q.put_many([20, 21, 22])
    q.push_front([17, 18, 19])  # 3 + 3 > 4: the two oldest returned ones go, counted
    assert q.dropped == 2 and q.take(10) == [19, 20, 21, 22]


def test_size_must_be_positive() -> None:
    with pytest.raises(ValueError):
        DropOldest(0)


async def test_get_batch_waits_for_an_item_and_takes_at_most_the_batch() -> None:
    q: DropOldest[int] = DropOldest(10)
    waiter = asyncio.create_task(q.get_batch(2))
    await asyncio.sleep(0)
    assert not waiter.done()  # empty: it waits
    q.put_many([1, 2, 3])
    assert await asyncio.wait_for(waiter, 5) == [1, 2]
    assert await asyncio.wait_for(q.get_batch(2), 5) == [3]
    waiter = asyncio.create_task(q.get_batch(2))
    await asyncio.sleep(0.01)
    assert not waiter.done()  # drained: waits again rather than returning empty
    waiter.cancel()


def _lanes(maxlen: int = 100, chunk: int = 4) -> Lanes[tuple[str, int]]:
    return Lanes(maxlen, key=lambda item: item[0], chunk=chunk)


def test_lanes_are_read_a_chunk_each_in_turn_and_drop_from_their_own() -> None:
    q = _lanes(maxlen=50)
    q.lane("flood").put_many(("flood", i) for i in range(80))  # 30 too many: dropped from its own lane
    q.lane("quiet").put_many(("quiet", i) for i in range(3))
    assert q.lane("flood").dropped == 30 and q.lane("quiet").dropped == 0 and q.dropped == 30
    batch = q.take(20)
    assert sum(1 for name, _ in batch if name == "quiet") == 3  # within one chunk of the flood
    assert batch.index(("quiet", 0)) <= 4


def test_lanes_take_back_what_was_not_handled_in_order_whatever_the_split() -> None:
    for handled in range(0, 23):
        q = _lanes()
        for name in ("a", "b", "c"):
            q.lane(name).put_many((name, i) for i in range(10 if name != "b" else 3))
        batch = q.take(23)
        q.push_front(batch[handled:])  # a time slice ended after `handled` of them
        rest = batch[:handled] + q.take(100)
        for name in ("a", "b", "c"):  # each lane's items once each, in their order
            assert [i for n, i in rest if n == name] == list(range(10 if name != "b" else 3)), handled
    q = _lanes()
    q.push_front([("x", 1), ("y", 2), ("x", 2)])  # not from a take: by key
    assert q.lane("x").take(5) == [("x", 1), ("x", 2)] and len(q) == 1


async def test_lanes_wake_a_reader_for_any_lane() -> None:
    q = _lanes()
    reader = asyncio.create_task(q.get_batch(10))
    await asyncio.sleep(0)
    assert not reader.done()
    q.lane("late").put(("late", 1))
    assert await asyncio.wait_for(reader, 10) == [("late", 1)]
