"""Where the bridge keeps its state (per-node calibrations) when the config does not say.

The default is the user's state directory by the platform's convention (XDG_STATE_HOME on Linux
and other POSIX systems, ~/Library/Application Support on macOS, %LOCALAPPDATA% on Windows),
never a path beside the config file: the example config ships inside the installed package, so
a default beside it put the demo's calibrations into site-packages, where a later `run` found
them. Versions before 0.3 did put it there (`.accelbridge-state` beside the config file);
`settle` moves what it finds in that place to the new one, so an upgrade keeps its calibrations.
The demo keeps its simulated boards' calibrations apart (`demo_state_dir`).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import shutil
import sys
from collections.abc import Callable, Mapping
from typing import Any, Final, Protocol, TypeVar

APP: Final = "accelbridge"


class _Stateful(Protocol):
    """bridge.config.Config as far as this module reads it (config.py imports this module)."""

    @property
    def state_dir(self) -> pathlib.Path: ...
    @property
    def legacy_state_dir(self) -> pathlib.Path | None: ...


C = TypeVar("C", bound=_Stateful)


def _replace(cfg: C, state_dir: pathlib.Path) -> C:
    changed: Any = dataclasses.replace(cfg, state_dir=state_dir)  # type: ignore[type-var]
    return changed  # type: ignore[no-any-return]


def user_state_dir(env: Mapping[str, str] | None = None, platform: str | None = None) -> pathlib.Path:
    """The user's state directory for accelbridge, by the platform's convention."""
    env = os.environ if env is None else env
    platform = sys.platform if platform is None else platform
    home = pathlib.Path(env.get("HOME") or pathlib.Path.home())
    if platform == "win32":
        base = env.get("LOCALAPPDATA")
        return pathlib.Path(base) / APP / "state" if base else home / "AppData" / "Local" / APP / "state"
    if platform == "darwin":
        return home / "Library" / "Application Support" / APP
    xdg = env.get("XDG_STATE_HOME", "")
    # the XDG spec: a relative value is invalid and must be ignored
    return pathlib.Path(xdg) / APP if os.path.isabs(xdg) else home / ".local" / "state" / APP


def demo_state_dir(cfg: C) -> C:
    """The demo's config: its simulated boards' calibrations in a `demo` folder of the default
    state directory, so that a `run` with the same node ids never picks them up. A config that
    sets `bridge.state_dir` keeps it."""
    if cfg.legacy_state_dir is None:
        return cfg
    return _replace(cfg, cfg.state_dir / "demo")


def _holds_state(directory: pathlib.Path) -> bool:
    try:
        return directory.is_dir() and any(directory.iterdir())
    except OSError:
        return False


def settle(cfg: C, say: Callable[[str], None], *, move: bool = True) -> C:
    """The config with the state directory the bridge will use, after moving a pre-0.3 one.

    A non-empty `.accelbridge-state` beside the config file (the old default) is moved to the
    new default when that holds nothing yet; when the new one holds state too, the old one is a
    link, or the move fails, the old one is used where it is. Either way `say` gets one line. With move=False
    (`run --check`) nothing is moved and the line says what `run` would do."""
    legacy = cfg.legacy_state_dir
    if legacy is None or legacy == cfg.state_dir or not _holds_state(legacy):
        return cfg
    hint = "set bridge.state_dir to choose"
    if _holds_state(cfg.state_dir):
        say(f"state: using {legacy} (the default before 0.3) as it is: {cfg.state_dir} holds state too; {hint}")
        return _replace(cfg, legacy)
    if legacy.is_symlink():  # the user's own link: moved, a relative one would name nothing
        say(f"state: using {legacy} (the default before 0.3) as it is: it is a link; {hint}")
        return _replace(cfg, legacy)
    if not move:
        say(f"state: run will move {legacy} (the default before 0.3) to {cfg.state_dir}")
        return cfg
    try:
        cfg.state_dir.parent.mkdir(parents=True, exist_ok=True)
        if cfg.state_dir.is_dir():
            cfg.state_dir.rmdir()  # empty (checked above); shutil.move would nest the old one inside
        shutil.move(legacy, cfg.state_dir)
    except OSError as exc:
        say(f"state: using {legacy} (the default before 0.3) as it is: cannot move it to {cfg.state_dir}: "
            f"{exc.strerror or exc}; {hint}")  # fmt: skip
        return _replace(cfg, legacy)
    say(f"state: moved {legacy} (the default before 0.3) to {cfg.state_dir}")
    return cfg
