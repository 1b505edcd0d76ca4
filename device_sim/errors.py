"""Exceptions of the simulator package (it imports `protocol` only, so it has its own).

UsageError    bad arguments to `accelbridge sim` / `python -m device_sim`: one line, exit 2
"""


class UsageError(Exception):
    """A user mistake in the simulator's arguments or the files they name."""
