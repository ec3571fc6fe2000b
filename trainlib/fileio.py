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

Reading: :func:`require_file` says what a path is when it is not a regular file (a FIFO, a device, a
symbolic link loop, ...), and :func:`resolve_inside` keeps the files a folder names inside it.
"""
from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
import tempfile
import warnings
from pathlib import Path

__all__ = ["atomic_writer", "atomic_write_bytes", "atomic_write_text", "atomic_copy", "fsync_folder", "file_kind",
           "require_file", "resolve_inside", "MAX_MODEL_BYTES", "sha256_file", "load_torch"]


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


# ---------------------------------------------------------------------------------------------
# reading: say what a path is when it is not a regular file


def file_kind(path) -> str:
    """What ``path`` is, in words: ``'file'`` (a regular file, symbolic links followed), ``'folder'``, or why
    it cannot be read as one: ``'a symbolic link loop'``, ``'a broken symbolic link'``, ``'a named pipe
    (FIFO)'``, ``'a socket'``, ``'a device'``, ``'no such file or folder'``, ``'not accessible (...)'``."""
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return "a symbolic link loop"
        if exc.errno == errno.ENOENT:
            return "a broken symbolic link" if os.path.islink(path) else "no such file or folder"
        if exc.errno == errno.ENOTDIR:
            return "no such file or folder (a part of the path is a file)"
        if exc.errno == errno.ENAMETOOLONG:
            return "a file name too long"
        return f"not accessible ({exc.strerror or type(exc).__name__})"
    if stat.S_ISREG(mode):
        return "file"
    if stat.S_ISDIR(mode):
        return "folder"
    if stat.S_ISFIFO(mode):
        return "a named pipe (FIFO)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def require_file(path, what: str = "", missing: str = "no such file") -> Path:
    """``path`` if it is a regular file; else a one-line ``ValueError`` saying what it is instead (a
    FIFO or device is never opened: reading one could block or never end).  ``what`` goes before the path
    (e.g. ``'--policy'``); ``missing`` is the words for a path that does not exist."""
    kind = file_kind(path)
    if kind != "file":
        lead = f"{what} {path}" if what else f"{path}"
        raise ValueError(f"{lead}: {missing if kind == 'no such file or folder' else kind + ', not a file'}")
    return Path(path)


def resolve_inside(folder, name: str, where: str) -> Path:
    """``folder / name`` if it resolves (symbolic links followed) to a path inside ``folder``; otherwise a
    one-line ``ValueError`` naming ``where`` (e.g. ``"route.json: field 'points'"``), never the content of
    what it points at."""
    root = Path(folder).resolve()
    p = Path(folder) / name
    try:
        real = p.resolve()
    except (OSError, RuntimeError):          # a symbolic link loop (RuntimeError before Python 3.13)
        raise ValueError(f"{where}: {name!r} is {file_kind(p)}") from None
    if Path(name).is_absolute() or not real.is_relative_to(root) or real == root:
        raise ValueError(f"{where}: {name!r} lies outside the folder {folder} (the files a folder names must "
                         f"be inside it)")
    return p


MAX_MODEL_BYTES = 256 * 2 ** 20
"""Largest model file trainlib reads (policy.pt, model.pt, the files a run's summary.json hashes): 256 MiB.
The networks trainlib builds are far smaller (the shipped route-general policy is 0.7 MB, a DQN run's
model.pt a few hundred kB; a network at that bound would have 64 million float32 weights), so a larger
file is not one of them, and is refused before it is read (a link to an endless or huge file)."""


def sha256_file(path, max_bytes: int = MAX_MODEL_BYTES, what: str = "file") -> str:
    """The hex sha256 of a regular file, read in 1 MiB chunks; a ``ValueError`` for anything that is not a
    regular file (:func:`require_file`) or is larger than ``max_bytes`` (checked before and while reading)."""
    import hashlib

    path = require_file(path)
    size = os.stat(path).st_size
    if size > max_bytes:
        raise ValueError(f"{path}: {size / 2 ** 20:.1f} MiB is larger than any {what} trainlib writes "
                         f"({max_bytes / 2 ** 20:g} MiB at most); not read")
    h = hashlib.sha256()
    read = 0
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            read += len(block)
            if read > max_bytes:              # the file grew while it was read
                raise ValueError(f"{path}: larger than any {what} trainlib writes ({max_bytes / 2 ** 20:g} MiB "
                                 f"at most); not read")
            h.update(block)
    return h.hexdigest()


def load_torch(path, what: str = "model", max_bytes: int = MAX_MODEL_BYTES):
    """``torch.load(path, weights_only=True)`` of a file trainlib wrote, with one-line ``ValueError``s: not a
    regular file, too large, truncated or damaged, or a pickle holding more than tensors and plain
    containers ("not a ... written by trainlib": such a file is never loaded)."""
    import pickle

    import torch

    path = require_file(path)
    size = os.stat(path).st_size
    if size > max_bytes:
        raise ValueError(f"{path}: {size / 2 ** 20:.1f} MiB is larger than any {what} trainlib writes "
                         f"({max_bytes / 2 ** 20:g} MiB at most); not read")
    try:
        with warnings.catch_warnings():              # torch's note on a foreign pickle's protocol: not ours to print
            warnings.simplefilter("ignore", UserWarning)
            return torch.load(path, weights_only=True)
    except pickle.UnpicklingError:
        raise ValueError(f"{path}: not a {what} written by trainlib (it holds Python objects other than tensors "
                         f"and plain containers); refused") from None
    except (EOFError, RuntimeError, OSError, ValueError, TypeError, KeyError, AttributeError) as exc:
        detail = " ".join(str(exc).split())[:120]
        raise ValueError(f"{path}: unreadable {what} file, truncated or damaged ({type(exc).__name__}"
                         f"{': ' + detail if detail else ''})") from None
