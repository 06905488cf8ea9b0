"""Atomic file writes with errors that say what went wrong (disk full, read-only), for every role.

A write goes to a temporary file beside the target, is flushed and fsynced, then moved into place
with ``os.replace``: readers see the old file or the new one, never a torn or empty one, and a
failed write leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ["WriteError", "atomic_write", "atomic_write_text", "check_writable"]


class WriteError(OSError):
    """A file could not be written; the message names the file and the cause in one line."""

    def __init__(self, path: Path, cause: BaseException, errno_: int | None = None) -> None:
        code = errno_ if errno_ is not None else getattr(cause, "errno", None)
        if code == errno.ENOSPC:
            text = f"disk full writing {path}"
        elif code == errno.EROFS:
            text = f"read-only file system: cannot write {path}"
        elif code in (errno.EACCES, errno.EPERM):
            text = f"permission denied writing {path}"
        else:
            text = f"cannot write {path}: {getattr(cause, 'strerror', None) or cause}"
        super().__init__(code, text)
        self.path = path
        self.text = text

    def __str__(self) -> str:
        return self.text


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None], mode: int | None = None) -> Path:
    """Call ``write(fh)`` on a temporary file, fsync it and move it to ``path``; :class:`WriteError` on failure.

    ``mode``: the file's permissions from its creation on (e.g. 0o600 for secrets), not after the fact.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
        with os.fdopen(os.open(tmp, flags, 0o666 if mode is None else mode), "wb") as fh:
            if mode is not None:
                os.fchmod(fh.fileno(), mode)  # the umask may have narrowed it; never widened
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except WriteError:
        raise
    except OSError as err:
        raise WriteError(path, err) from err
    except RuntimeError as err:
        # torch.save reports a failed write as a RuntimeError from its zip writer ("unexpected pos ...");
        # on a full disk say so instead.
        if _nearly_full(path.parent):
            raise WriteError(path, err, errno.ENOSPC) from err
        raise
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
    return path


def atomic_write_text(path: str | Path, text: str, mode: int | None = None) -> Path:
    return atomic_write(path, lambda fh: fh.write(text.encode("utf-8")), mode)


def _nearly_full(folder: Path, margin: int = 16 << 20) -> bool:
    try:
        return shutil.disk_usage(folder).free < margin
    except OSError:
        return False


def check_writable(path: str | Path) -> Path:
    """Raise :class:`WriteError` naming ``path`` now if a file cannot be written there (read-only or full disk, no
    permission, a file where a folder must be), before work whose result it is meant to hold. It creates no folder:
    the nearest existing one is probed with a temporary file, removed at once."""
    path = Path(path)
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    probe = folder / f".{path.name}.probe-{os.getpid()}"
    try:
        if path.is_dir():
            raise IsADirectoryError(errno.EISDIR, "it is a folder")
        if not folder.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, f"{folder} is not a folder")
        with open(probe, "wb") as fh:
            fh.write(b"\0")
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as err:
        raise WriteError(path, err) from err
    finally:
        with contextlib.suppress(OSError):
            probe.unlink(missing_ok=True)
    return path
