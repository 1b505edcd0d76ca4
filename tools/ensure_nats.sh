#!/usr/bin/env bash
# tests/system/test_mqtt_refusals.py starts a private nats-server (its MQTT listener speaks 3.1.1
# only): make sure the binary is installed. Under CI a missing nats-server fails those tests
# (tests/support.py `needs`), so CI must run this first; `make test` does.
set -euo pipefail
if ! command -v nats-server >/dev/null 2>&1 && [ ! -x /usr/sbin/nats-server ]; then
  echo "installing nats-server (Debian package)" >&2
  if [ "$(id -u)" = 0 ]; then apt-get -o DPkg::Lock::Timeout=600 update -qq && apt-get -o DPkg::Lock::Timeout=600 install -y -qq nats-server >/dev/null
  else sudo apt-get -o DPkg::Lock::Timeout=600 update -qq && sudo apt-get -o DPkg::Lock::Timeout=600 install -y -qq nats-server >/dev/null; fi
fi
