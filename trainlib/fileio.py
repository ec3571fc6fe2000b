"""One way to write a file: atomically, so a failure never leaves half a file or loses the old one.

Every file a trainlib command writes goes through :func:`atomic_writer` (or its two one-call forms
:func:`atomic_write_bytes` and :func:`atomic_write_text`):

1. the content goes to a new temporary file in the target's own folder (``.NAME.XXXX.tmp``; the
   same file system, so the rename below is atomic);
2. it is flushed and ``os.fsync``-ed: the bytes are on the disk before the name points at them;
3. ``os.replace`` puts it in place of the target in one step (POSIX ``rename(2)``);
4. the folder is ``fsync``-ed, so the new name itself survives a power cut.

If anything raises before step 3 (a full disk, an error in the code that streams the content, a
``KeyboardInterrupt``) the temporary file is removed and the target is untouched: either the old
file byte for byte, or no file.  A new file gets the permissions ``open()`` would give it (0666
less the umask); a replaced file keeps its own.
"""
from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
import tempfile
from pathlib import Path

__all__ = ["atomic_writer", "atomic_write_bytes", "atomic_write_text", "atomic_copy", "fsync_folder"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def fsync_folder(folder) -> None:
    """``fsync`` a folder (its entries: a rename in it is durable). A file system that cannot (EINVAL) is skipped."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def _check_target(path: Path) -> None:
    """An ``OSError`` that says what is wrong with the place ``path`` would be written to."""
    parent = path.parent
    if not parent.exists():
        raise FileNotFoundError(errno.ENOENT, f"cannot write it: the folder {parent} does not exist", str(path))
    if not parent.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, f"cannot write it: {parent} is not a folder", str(path))
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a file", str(path))


@contextlib.contextmanager
def atomic_writer(path, mode: str = "w", encoding: str = "utf-8", newline: str | None = None):
    """A file object (text for ``mode='w'``, bytes for ``'wb'``) whose content replaces ``path`` atomically
    when the ``with`` block ends without an exception (see the module's steps 1-4).

    For code that streams: ``with atomic_writer(p, newline="") as fh: frame.to_csv(fh)``,
    ``with atomic_writer(p, "wb") as fh: fig.savefig(fh, format="png")`` or ``torch.save(obj, fh)``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_writer: mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    _check_target(path)
    try:
        perm = stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        perm = 0o666 & ~_umask()
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        kw = {} if mode == "wb" else {"encoding": encoding, "newline": newline}
        with os.fdopen(fd, mode, **kw) as fh:
            yield fh
            fh.flush()
            os.fchmod(fh.fileno(), perm)
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.errno is not None and exc.filename in (None, tmp):
            raise type(exc)(exc.errno, exc.strerror, str(path)) from exc      # name the file, not the temporary
        raise
    fsync_folder(path.parent)


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_writer`); return the path."""
    with atomic_writer(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def atomic_write_text(path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically, encoded (newlines as given); return the path."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_copy(src, dst) -> Path:
    """Copy the file ``src`` to ``dst`` atomically (the content only, as ``shutil.copyfile``)."""
    with open(src, "rb") as fin, atomic_writer(dst, "wb") as fout:
        shutil.copyfileobj(fin, fout, 1 << 20)
    return Path(dst)
