"""`make fuzz`: at least 10^6 generated inputs through the UART decoder, the CAN decoder and the
MQTT command parser; reports inputs/s and findings (any exception the code did not mean to raise,
or a decoded message that does not re-encode to the same bytes).

Inputs are valid frames mutated (bit flips, truncation, insertion, splicing) plus pure random
bytes, fed in random chunk sizes as a serial port delivers them. Usage:
    python tools/fuzz.py [--inputs N] [--seed S]
"""

from __future__ import annotations

import argparse
import binascii
import random
import sys
import time
import traceback

from bridge.core.commands import CommandRefused, parse_command
from protocol import FrameError, UartDecoder, decode_can, encode_can, encode_uart
from protocol.payload import decode_payload
from protocol.vectors import CASES


def _seeds() -> list[tuple[int, bytes, object]]:
    out = []
    for _, msg in CASES:
        can_id, data = encode_can(msg)
        out.append((can_id, data, msg))
    return out


def _cobs(seg: bytes) -> bytes | None:
    """COBS decoding, written again here so the check does not trust the code under test."""
    out, i = bytearray(), 0
    while i < len(seg):
        code = seg[i]
        if code == 0 or i + code > len(seg):
            return None
        out += seg[i + 1 : i + code]
        i += code
        if code < 0xFF and i < len(seg):
            out.append(0)
    return bytes(out)


def _reference_frames(stream: bytes) -> list[object]:
    """Every frame of `stream` that is valid by SPEC.md: COBS, 10-byte head, CRC-16/CCITT-FALSE (LE)."""
    out = []
    for seg in stream.split(b"\x00"):
        body = _cobs(seg) if seg else None
        if body is None or len(body) != 12:
            continue
        head = body[:10]
        if binascii.crc_hqx(head, 0xFFFF) == int.from_bytes(body[10:], "little"):
            out.append(decode_payload(head[0], head[1], head[2:]))
    return out


def _mutate(rng: random.Random, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(5)
        if op == 0 and b:
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1 and b:
            del b[rng.randrange(len(b)) :]
        elif op == 2:
            b.insert(rng.randrange(len(b) + 1), rng.randrange(256))
        elif op == 3:
            b += rng.randbytes(rng.randint(1, 12))
        elif op == 4 and b:
            b[rng.randrange(len(b))] = 0
    return bytes(b)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    seeds = _seeds()
    frames = [encode_uart(m) for _, _, m in seeds]
    findings: list[str] = []
    collisions = 0
    counts = {"uart": 0, "can": 0, "command": 0}
    started = time.perf_counter()
    decoder = UartDecoder()
    names = ["start", "stop", "set_mode", "set_period", "set_oversample", "calibrate", "reset_integrator",
             "request_status", "recalibrate", "nuke", ""]  # fmt: skip
    n = 0
    while n < args.inputs:
        kind = n % 10
        try:
            if kind < 5:  # a UART byte stream: valid and mutated frames, random bytes, random chunking
                stream = b"".join(_mutate(rng, rng.choice(frames)) if rng.random() < 0.5 else rng.choice(frames)
                                  for _ in range(4)) + (rng.randbytes(rng.randint(0, 40)) if rng.random() < 0.2 else b"")  # fmt: skip
                i = 0
                decoder = UartDecoder() if decoder.buffered else decoder  # each stream on its own
                stream += b"\x00"
                while i < len(stream):
                    step = rng.randint(1, 64)
                    for event in decoder.feed(stream[i : i + step]):
                        if isinstance(event, FrameError) or encode_uart(event) in stream:
                            continue
                        # a corrupted frame that still passes CRC-16 is a valid frame by the spec
                        # (about 1 in 65536 random corruptions): a collision, not a decoder bug
                        if event in _reference_frames(stream):
                            collisions += 1
                        else:
                            findings.append(f"uart: decoded {event!r}, which no frame of the input encodes")
                    i += step
                counts["uart"] += 1
            elif kind < 9:  # a CAN frame: any id, 0..8 bytes, flags
                can_id, data, _ = rng.choice(seeds)
                if rng.random() < 0.5:
                    can_id = rng.randrange(1 << 11) if rng.random() < 0.9 else rng.randrange(1 << 29)
                data = _mutate(rng, data)[:8] if rng.random() < 0.7 else data
                event = decode_can(can_id, data, is_extended_id=can_id >= 1 << 11 and rng.random() < 0.5,
                                   is_remote_frame=rng.random() < 0.02, is_error_frame=rng.random() < 0.02)  # fmt: skip
                if not isinstance(event, FrameError) and encode_can(event) != (can_id, bytes(data)):
                    findings.append(f"can: {can_id:#x} {data.hex()} decoded to {event!r}, re-encodes differently")
                counts["can"] += 1
            else:  # an MQTT command
                node = rng.choice(["1", "0", "127", "128", "-1", "x", "0005", "1" * 40, ""])
                payload = rng.choice([b"", b"20000", b"raw", b"position", b"9" * 12, b"-5", b"\xff\xfe", b" 7 "])
                if rng.random() < 0.3:
                    payload = rng.randbytes(rng.randint(0, 40))
                try:
                    parse_command(node, rng.choice(names), payload)
                except CommandRefused:
                    pass
                counts["command"] += 1
        except Exception:
            findings.append(traceback.format_exc(limit=3))
        n += 1
    elapsed = time.perf_counter() - started
    print(f"fuzz: {n} inputs in {elapsed:.1f} s ({n / elapsed:,.0f} inputs/s): "
          f"uart streams {counts['uart']}, can frames {counts['can']}, commands {counts['command']}; "
          f"decoder counters {dict(decoder.counters)}")  # fmt: skip
    print(f"CRC-16 collisions (corrupted frames that pass the CRC, valid by the spec): {collisions}")
    print(f"findings: {len(findings)}")
    for f in findings[:10]:
        print("  " + f.replace("\n", "\n  "))
    return 1 if findings else 0


if __name__ == "__main__":
    sys.exit(main())
