"""Atomic file writes: a reader, or a crash half-way, never sees a truncated file.

Every file visplan writes goes through here (scenarios, trajectories, films, exports, tables,
the report), figures and marker images aside.
The content is written to a temporary file next to the destination (same folder, so the same
file system), flushed to the disk (``fsync``) and renamed over the destination (``os.replace``,
atomic on POSIX and Windows); the folder is synced too, so that the rename itself survives a
power cut. On any failure the temporary file is removed and the previous file is left as it
was. Only a process killed outright (SIGKILL) can leave a temporary file behind; its name
starts with a dot and holds ``.tmp``, next to the file it was meant to replace.

The temporary file is created with the permissions an ordinary ``open(path, "w")`` would give
(``0o666`` less the umask), not the ``0o600`` of :mod:`tempfile`, so that replacing a file does
not hide it from the other users who could read it before.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path

from visplan.errors import VisplanError


class WriteError(VisplanError, OSError):
    """A file that could not be written; ``str(err)`` is one line naming the file and the reason
    (``strerror``). An ``OSError`` too, for the callers that clean up after any failed write."""

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        super().__init__(f"cannot write {os.fspath(path)}: {reason}", None, path)
        self.strerror = reason

    def __reduce__(self) -> tuple[type[WriteError], tuple[str, str | None]]:
        return type(self), (str(self.path), self.strerror)


def _reason(err: OSError) -> str:
    return err.strerror or str(err) or type(err).__name__


def _create_temp(path: Path) -> Path:
    """A new empty file next to ``path``, named so that it keeps ``path``'s suffix (OpenCV and
    Pillow choose the container by the name's suffix)."""
    while True:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp{path.suffix}")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp


def _sync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sync_folder(folder: Path) -> None:
    if os.name != "posix":  # a folder cannot be opened for fsync on Windows
        return
    _sync(folder)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path to write ``path``'s new content to; renamed over ``path`` on a clean exit.

    For writers that want a file name (OpenCV, Pillow, matplotlib)::

        with atomic_path(out) as tmp:
            image.save(tmp)

    An exception inside the block removes the temporary file and propagates, an ``OSError``
    (the writer's own: a full disk, a name too long) as :class:`WriteError` naming ``path``; a
    failure to create, sync or rename raises :class:`WriteError` too. ``path`` is left as it was.
    """
    path = Path(path)
    try:
        tmp = _create_temp(path)
    except OSError as err:
        raise WriteError(path, _reason(err)) from None
    try:
        try:
            yield tmp
        except WriteError:
            raise
        except OSError as err:
            raise WriteError(path, _reason(err)) from None
        try:
            _sync(tmp)
            os.replace(tmp, path)
        except OSError as err:
            raise WriteError(path, _reason(err)) from None
    finally:
        tmp.unlink(missing_ok=True)
    try:
        _sync_folder(path.parent)
    except OSError as err:
        raise WriteError(path, f"written, but the folder could not be synced: {_reason(err)}") from None


def write_atomic(path: str | os.PathLike[str], data: str | bytes) -> Path:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically; returns the path.

    Raises :class:`WriteError` naming the file and the reason (a full disk, a missing folder,
    a name too long, no permission).
    """
    path = Path(path)
    payload = data.encode("utf-8") if isinstance(data, str) else data
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(payload)
    return path


def save_figure(fig, path: str | os.PathLike[str], dpi: int = 110) -> Path:
    """A matplotlib figure written atomically to ``path`` (its format from the suffix)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".") or None)
    return path
