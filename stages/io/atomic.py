"""Atomic, durable file writes: write a temp file beside the target, fsync, rename, fsync the folder.
A reader (or a resumed run) never sees a half-written file."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

from schemas.errors import PipelineError


def fsync_dir(path: Path) -> None:
    """Make a rename inside `path` durable (best effort: not every platform opens a directory)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# read once at import: os.umask is process-wide, toggling it later could race with other threads
_UMASK = _read_umask()


def atomic_write(path: Path, write) -> None:
    """Call write(tmp_path), fsync it, then rename it onto `path`; no partial file is ever left."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual file mode
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise PipelineError(f"cannot write: {exc.strerror or exc}", where=path) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
