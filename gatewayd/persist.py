"""Atomic file writes: a power cut leaves either the old file or the new one, never half of either.

Also where the state directory is when the configured one cannot be used (`user_state_dir`), and
the clean-up of temp files a kill -9 left between write and rename (`remove_orphans`).
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
import time
from pathlib import Path

# ".<target name>.<random>.tmp", as atomic_write_bytes names its temp files (and nothing else does)
_TEMP_NAME = re.compile(r"^\..+\.[A-Za-z0-9_]{6,}\.tmp$")
ORPHAN_AGE_S = 5.0  # younger temp files may belong to a CLI writing right now


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, mode: int = 0o644) -> None:
    """Write to a temp file in the same directory, fsync it, rename over ``path``, fsync the directory."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    dir_fd = os.open(target.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def atomic_write_text(path: str | os.PathLike[str], text: str, mode: int = 0o644) -> None:
    atomic_write_bytes(path, text.encode("utf-8"), mode)


def remove_orphans(directory: str | os.PathLike[str], min_age_s: float = ORPHAN_AGE_S) -> list[Path]:
    """Delete the temp files of writes that never reached their rename (kill -9, power cut); returns
    what was removed. Only our own naming pattern, only regular files, only older than ``min_age_s``."""
    removed: list[Path] = []
    now = time.time()
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return removed
    for entry in entries:
        if not _TEMP_NAME.match(entry.name):
            continue
        try:
            st = entry.stat(follow_symlinks=False)
            if not entry.is_file(follow_symlinks=False) or now - st.st_mtime < min_age_s:
                continue
            os.unlink(entry.path)
        except OSError:
            continue
        removed.append(Path(entry.path))
    return removed


def user_state_dir(env: dict[str, str] | None = None) -> Path:
    """The per-user state directory: $XDG_STATE_HOME/gatewayd, else ~/.local/state/gatewayd."""
    env = dict(os.environ) if env is None else env
    home = env.get("HOME") or os.path.expanduser("~")
    base = env.get("XDG_STATE_HOME") or os.path.join(home, ".local", "state")
    return Path(base) / "gatewayd"


def usable_dir(path: str | os.PathLike[str]) -> str | None:
    """None if ``path`` is (or can be made) a writable directory, else why not."""
    p = Path(path)
    try:
        p.mkdir(mode=0o750, parents=True, exist_ok=True)
    except FileExistsError:
        return "is not a directory"
    except OSError as exc:
        return f"cannot be created ({exc.strerror or exc})"
    if not p.is_dir():
        return "is not a directory"
    if not os.access(p, os.W_OK | os.X_OK):
        return "is not writable by this user"
    return None
