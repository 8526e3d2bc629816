"""Atomic file writes: a file is always absent, the old version or complete (temp file beside
it, fsync, rename). The one writer primitive of every stage that writes files, and the reader
of its ``.npz`` files (:func:`open_npz`: a truncated file is an error naming it).

Fault testing: every write has two boundaries, its temporary complete but not yet renamed,
and renamed. With ``$DECAYSIM_FAULT_AT`` = k the process dies at its k-th boundary as under
SIGKILL (``os._exit``: no cleanup, temporaries stay), so tests can kill a run at each one.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

FAULT_ENV = "DECAYSIM_FAULT_AT"
FAULT_EXIT = 137  # the exit status of a SIGKILLed process as a shell reports it
_boundaries = 0  # write boundaries this process has passed


def _write_boundary() -> None:
    """Count one write boundary; die here if it is the one ``$DECAYSIM_FAULT_AT`` names."""
    global _boundaries
    _boundaries += 1
    if os.environ.get(FAULT_ENV) == str(_boundaries):
        os._exit(FAULT_EXIT)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, mode: str = "wb"):
    """Open a temporary file beside ``path``; on success it is flushed to disk and renamed over
    ``path`` (atomic on POSIX), so ``path`` is always absent, the old file or complete. The file
    gets the usual permissions (0666 less the umask), not mkstemp's 0600."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        _write_boundary()
        os.replace(tmp, path)
        _write_boundary()
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_savez(path: str | os.PathLike, arrays: dict, compressed: bool = True) -> None:
    """Write ``arrays`` to an ``.npz`` atomically (:func:`atomic_file`)."""
    with atomic_file(path) as fh:
        (np.savez_compressed if compressed else np.savez)(fh, **arrays)


def open_npz(path: str | os.PathLike):
    """Open an ``.npz`` that :func:`atomic_savez` wrote (an :class:`numpy.lib.npyio.NpzFile`;
    use it as a context manager); ValueError naming the file when it is truncated or not an
    npz (FileNotFoundError when it is missing)."""
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise ValueError(f"{path}: truncated or not an .npz file ({exc})") from None


def atomic_write_json(path: str | os.PathLike, data: dict) -> None:
    """Write ``data`` as indented JSON atomically (temp file + rename)."""
    with atomic_file(path, "w") as fh:
        json.dump(data, fh, indent=1, default=float)
