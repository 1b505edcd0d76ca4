#!/bin/sh
# size_report.sh ELF MCU FLASH_BYTES RAM_BYTES: flash and RAM used against the chip's, with margin.
set -eu
avr-size -B "$1" | awk -v mcu="$2" -v flash="$3" -v ram="$4" 'NR == 2 {
    f = $1 + $2; r = $2 + $3
    printf "%s: flash %d of %d bytes (%.1f %%, %d free), RAM %d of %d bytes (%.1f %%, %d free; the stack uses the rest)\n",
        mcu, f, flash, 100 * f / flash, flash - f, r, ram, 100 * r / ram, ram - r
}'
