#!/usr/bin/env python3
"""Write the reference firmware's EEPROM configuration (firmware/avr/config.c) as a raw image
for simavr or as Intel HEX for avrdude:

    python3 firmware/tools/eeprom.py --node 5 --mode raw --out node5.hex
    avrdude -p c128 -c avrispmkII -P usb -U eeprom:w:node5.hex:i

Layout, 12 bytes at address 0: "AB", layout version 1, node, mode, oversample, period_us u32
LE, CRC-16/CCITT-FALSE of the first 10 bytes, LE. Standard library only.
"""

from __future__ import annotations

import argparse
import binascii
import pathlib
import struct
import sys

MODES = {"idle": 0, "raw": 1, "position": 2}


def image(node: int, mode: str, oversample: int, period_us: int) -> bytes:
    head = b"AB" + struct.pack("<BBBBI", 1, node, MODES[mode], oversample, period_us)
    return head + struct.pack("<H", binascii.crc_hqx(head, 0xFFFF))


def intel_hex(data: bytes) -> str:
    lines = []
    for at in range(0, len(data), 16):
        chunk = data[at : at + 16]
        record = bytes((len(chunk), at >> 8, at & 0xFF, 0)) + chunk
        lines.append(f":{record.hex().upper()}{(-sum(record)) & 0xFF:02X}")
    return "\n".join([*lines, ":00000001FF", ""])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--node", type=int, default=1, help="1..127 (default 1)")
    p.add_argument("--mode", choices=MODES, default="raw")
    p.add_argument("--oversample", type=int, default=64, help="1..64 (default 64)")
    p.add_argument("--period-us", type=int, default=53920, help="sample period (default the seed's 53920)")
    p.add_argument("--out", type=pathlib.Path, required=True, help=".hex (Intel HEX) or .bin (raw)")
    args = p.parse_args(argv)
    if not 1 <= args.node <= 127:
        p.error(f"--node must be 1..127 (got {args.node})")
    if not 1 <= args.oversample <= 64:
        p.error(f"--oversample must be 1..64 (got {args.oversample})")
    if not 1 <= args.period_us <= 0xFFFFFFFF:
        p.error(f"--period-us must be at least 1 (got {args.period_us})")
    data = image(args.node, args.mode, args.oversample, args.period_us)
    try:
        if args.out.suffix.lower() == ".hex":
            args.out.write_text(intel_hex(data))
        else:
            args.out.write_bytes(data)
    except OSError as exc:
        print(f"eeprom.py: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
