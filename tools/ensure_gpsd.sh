#!/usr/bin/env bash
# The GPS tests run a real gpsd (and gpspipe) on private loopback ports against the bridge's NMEA:
# install the Debian packages gpsd and gpsd-clients when they are missing. Quiet when present.
# If apt cannot install them the tests skip with a reason, except under CI, where this fails.
set -euo pipefail
if command -v gpsd >/dev/null 2>&1 || [ -x /usr/sbin/gpsd ]; then
  command -v gpspipe >/dev/null 2>&1 && exit 0
fi
echo "installing gpsd and gpsd-clients (Debian packages)" >&2
install() {
  if [ "$(id -u)" = 0 ]; then apt-get -o DPkg::Lock::Timeout=600 update -qq && apt-get -o DPkg::Lock::Timeout=600 install -y -qq gpsd gpsd-clients >/dev/null
  else sudo apt-get -o DPkg::Lock::Timeout=600 update -qq && sudo apt-get -o DPkg::Lock::Timeout=600 install -y -qq gpsd gpsd-clients >/dev/null; fi
}
if ! install; then
  if [ -n "${CI:-}" ]; then echo "gpsd: apt-get failed (required under CI)" >&2; exit 1; fi
  echo "gpsd: apt-get failed; the gpsd tests will skip" >&2
fi
