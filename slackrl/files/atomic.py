"""Writing a file so that readers see either its old content or its new one, never half of it, and never through
a link someone planted in a shared folder; reading the project's own small files the same careful way.

Torch-free: the single writer (which writes the policies that arrive inside records), the trainer (which writes
checkpoints), the report and the export all use it.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import BinaryIO, Callable

from slackrl.errors import SlackrlError
from slackrl.files.artifacts import temporary_path

_CREATE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
_READ = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)


def own_folder(folder: Path, named: bool = False) -> Path:
    """Create ``folder`` (and its parents) if needed; SlackrlError when it is a symbolic link, unless the user
    ``named`` it: a link planted in a shared results folder must not send slackrl's files elsewhere."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if not named and folder.is_symlink():
        raise SlackrlError(f"folder {folder} is a symbolic link (to {os.readlink(folder)}): slackrl writes its own"
                           " files only into real folders; remove the link, or name the folder it points to")
    return folder


def create_new(path: Path) -> int:
    """A file descriptor of ``path`` created now for writing: fails if anything (a file, a link, a FIFO) is there."""
    return os.open(path, _CREATE, 0o644)


class _Recorder:
    """A file wrapper that remembers the first OSError a write raised (torch.save reports a failed write, a full
    disk, as a RuntimeError about positions that names neither the cause nor the file)."""

    def __init__(self, fh: BinaryIO) -> None:
        self.fh = fh
        self.error: OSError | None = None

    def write(self, data: bytes) -> int:
        try:
            return self.fh.write(data)
        except OSError as exc:
            self.error = self.error or exc
            raise

    def flush(self) -> None:
        self.fh.flush()


def write_atomic(path: Path, content: bytes | Callable[[BinaryIO], object], folder_named: bool = False) -> None:
    """Write ``content`` (bytes, or a function that writes to an open file) to a new temporary file beside ``path``
    (created exclusively, never through a link), fsync it, then rename it over ``path`` (which replaces a link
    there, not its target). The folder must not be a symbolic link unless ``folder_named`` (see :func:`own_folder`).
    A failed write leaves no temporary file behind and raises OSError naming ``path``."""
    path = Path(path)
    own_folder(path.parent, folder_named)
    tmp = temporary_path(path)
    if os.path.lexists(tmp):  # a dead process's leftover with this pid, or something planted: only the entry goes
        tmp.unlink()
    try:
        with os.fdopen(create_new(tmp), "wb") as fh:
            recorder = _Recorder(fh)
            try:
                if isinstance(content, bytes):
                    fh.write(content)
                else:
                    content(recorder)  # type: ignore[arg-type]
                fh.flush()
            except OSError:
                raise
            except Exception:
                if recorder.error is not None:
                    raise recorder.error from None
                raise
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_small(path: Path, limit: int = 4096) -> bytes:
    """The bytes of one of the project's own small files: OSError unless it is a regular file (not a link, FIFO or
    device, which could hang or never end) of at most ``limit`` bytes."""
    fd = os.open(path, _READ)
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise OSError(errno.EINVAL, "not a regular file", str(path))
        if info.st_size > limit:
            raise OSError(errno.EFBIG, f"larger than {limit} bytes", str(path))
        return os.read(fd, limit)
    finally:
        os.close(fd)
