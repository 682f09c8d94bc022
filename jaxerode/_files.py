"""Atomic file writes, shared by the outputs of runs, meshes and fits."""

from __future__ import annotations

import os
import tempfile

# The process's umask, read once (os.umask can only be read by setting it): mkstemp creates files
# 0600, and a finished output should get the permissions an ordinary open() would give it.
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def atomic_write(path: str, write, make_dirs: bool = False) -> None:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then rename it over ``path``:
    a reader, or a run resumed after a crash, sees the old file or the new one, never half of one.

    The temporary file has ``path``'s extension (writers pick the format by it). With ``make_dirs``
    the folder is created; otherwise a missing folder is a ``ValueError`` naming it.
    """
    folder = os.path.dirname(os.path.abspath(path))
    if make_dirs:
        os.makedirs(folder, exist_ok=True)
    elif not os.path.isdir(folder):
        raise ValueError(f"cannot write {path!r}: folder {folder!r} does not exist")
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.splitext(path)[1])
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except OSError as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        # Name the file the caller asked for, not its temporary twin.
        if e.filename == tmp or e.filename is None:
            raise OSError(e.errno, e.strerror or str(e), path) from e
        raise
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
