"""Whether the bridge can create files in a directory: one probe for `run --check`, the recorder
and the calibration store.

Tried, not guessed: root passes permission bits, a read-only mount does not. Nothing is left
behind: a missing directory is tested by making and removing a directory in its nearest
existing ancestor.
"""

from __future__ import annotations

import errno
import os
import pathlib
import tempfile
from typing import Final

#: errors that may pass (space freed, quota raised): counted and retried at run time, never a
#: reason to refuse to start
TRANSIENT_ERRNOS: Final = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO})


def write_problem(directory: pathlib.Path) -> OSError | None:
    """The error creating a file in `directory` would raise, or None."""
    probe = directory
    while not os.path.lexists(probe) and probe != probe.parent:  # a link to nothing exists: mkdir fails on it
        probe = probe.parent
    if not probe.is_dir():  # (a dangling link or a loop is no directory either)
        what = "a link to no directory" if probe.is_symlink() else "not a directory"
        return NotADirectoryError(errno.ENOTDIR, f"{probe} is {what}")
    try:
        if probe == directory:
            fd, tmp = tempfile.mkstemp(prefix=".accelbridge-check.", dir=probe)
            os.close(fd)
            os.unlink(tmp)
        else:
            os.rmdir(tempfile.mkdtemp(prefix=".accelbridge-check.", dir=probe))
    except OSError as exc:
        return exc
    return None


def describe(exc: OSError) -> str:
    return exc.strerror or str(exc)
