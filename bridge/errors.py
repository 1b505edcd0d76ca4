"""Exceptions of the bridge package.

BridgeError
 +-- UsageError      bad arguments or configuration: the CLI prints one line and exits 2
 |    +-- ConfigError   a config key or value is invalid; the message names the key path
 +-- SourceError     a source (bus, port, file) failed; the service reopens it with backoff
 +-- CommandRefused  (bridge/core/commands.py) a remote command or fix was not taken: counted, logged
 +-- ServiceError    a task of the running service failed: it shut down; the CLI prints one line, exits 1
 +-- MqttError       (bridge/sinks/mqtt_client.py) the broker connection failed or was lost: the
      |                 sink reconnects; `status` turns it into a UsageError
      +-- ConnectRefused   the broker refused CONNECT
           +-- ProtocolRefused   ...because of the protocol version (names mqtt.protocol)

Protocol and simulator errors (protocol.errors, device_sim.errors) are their own packages'.
Private control-flow exceptions (the service's _Stop) are not errors and stay outside.
"""


class BridgeError(Exception):
    """Base of every exception raised by `bridge`."""


class UsageError(BridgeError):
    """A user mistake in arguments, files named on the command line, or configuration."""


class ConfigError(UsageError):
    """An invalid configuration key or value; str() starts with the key path."""


class SourceError(BridgeError):
    """A frame source could not be opened or failed while running."""


class ServiceError(BridgeError):
    """A task of the running service failed; the service has shut down (states offline)."""
