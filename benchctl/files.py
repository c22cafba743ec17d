"""Writing output files without ever overwriting one by accident, and naming damaged inputs.

Every command that writes a file checks its destination before the work (``check_new``),
refuses an existing file unless the user said ``--force``, and writes through a unique
temporary name in the destination's folder, renamed into place once complete
(``atomic_output``): a crash or a full disk never leaves a half file under the real name, two
runs writing one path never share a temporary file, and without ``force`` the final step is
a hard link, which fails if another process created the destination meanwhile (no
check-then-overwrite race).

``damaged`` is the one wording of "this input file is damaged" for calibrations, checkpoints
and recordings: the file, the problem, what to do.
"""

from __future__ import annotations

import errno
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


class OutputExistsError(FileExistsError):
    """The destination exists and ``--force`` was not given."""


def damaged(path: str | os.PathLike[str], problem: str, fix: str) -> str:
    """``"<path>: <problem>; <fix>"`` on one line, whatever newlines ``problem`` holds."""
    return f"{os.fspath(path)}: {' '.join(str(problem).split())}; {fix}"


def not_a_file(path: str | os.PathLike[str], what: str) -> str | None:
    """Why ``path`` cannot be read as ``what`` (a missing file, a folder, a device, ...), or None."""
    path = Path(path)
    if not path.exists():
        return f"{path}: no such {what}"
    if path.is_dir():
        return f"{path}: is a folder, not a {what}; give the file inside it"
    if not path.is_file():
        return f"{path}: is not a regular file (a device or a pipe), not a {what}"
    return None


def check_new(path: str | os.PathLike[str], force: bool = False, what: str = "file") -> Path:
    """Check that ``path`` can be written: its folder can be made and written, and it is not
    an existing file (unless ``force``) nor a folder. Call it before the work. Raises
    ``OutputExistsError`` or ``OSError`` with one line naming the path and the fix."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(
            f"{path}: is a folder; give a {what} name inside it, e.g. {path / ('out' + (path.suffix or ''))}"
        )
    if path.exists() or path.is_symlink():
        if not force:
            raise OutputExistsError(f"{path}: exists; choose another name, or pass --force to replace it")
        if not path.is_file():
            raise OSError(f"{path}: exists and is not a regular file; it is not replaced even with --force")
    folder = path.parent
    for ancestor in (folder, *folder.parents):  # the nearest existing folder must be writable
        if ancestor.exists():
            if not ancestor.is_dir():
                raise NotADirectoryError(f"{path}: {ancestor} is a file, not a folder")
            if not os.access(ancestor, os.W_OK | os.X_OK):
                raise PermissionError(f"{path}: cannot write in {ancestor} (permission denied)")
            break
    return path


@contextmanager
def atomic_output(path: str | os.PathLike[str], force: bool = False, suffix: str = "") -> Iterator[Path]:
    """Yield a unique temporary path beside ``path``; when the block ends without an
    exception, move it to ``path`` atomically (refusing an existing ``path`` unless
    ``force``); on an exception, remove it. ``suffix`` ends the temporary name (e.g. ``.npz``
    for writers that add or need an extension)."""
    path = check_new(path, force)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".partial{suffix}", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes it 0600; the result gets the usual mode
    finally:
        os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    publish(tmp, path, force)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def publish(tmp: Path, path: Path, force: bool) -> None:
    """Move the finished ``tmp`` to ``path``: ``os.replace`` with ``force``, else a hard link
    that fails if ``path`` appeared meanwhile (then ``tmp`` is kept and named in the error)."""
    if force:
        os.replace(tmp, path)
        return
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise OutputExistsError(
            f"{path}: was created by another process while this one was writing; the result is kept as {tmp}"
        ) from None
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK):
            raise
        # A file system without hard links (FAT, some network mounts): check, then rename.
        if path.exists():
            raise OutputExistsError(
                f"{path}: was created by another process while this one was writing; the result is kept as {tmp}"
            ) from None
        os.replace(tmp, path)
        return
    tmp.unlink()
