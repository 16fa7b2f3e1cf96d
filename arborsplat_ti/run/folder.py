"""A run folder owned by one run at a time, and the identity of what a run was made from.

`RunFolder(path)` as a context manager creates the folder, takes RUN_DIR/.lock (the owner's PID,
created exclusively, so two runs cannot both take it), removes temporary files an interrupted
run left (every output is written through `.<name>.*.tmp` and a rename), and releases the lock
on exit. A lock whose PID no longer runs is stale (the owner was killed) and is taken over.

`sequence_fingerprint(root)` identifies a sequence by its files' relative paths and sizes (a
hash; reading every file would take minutes on a real recording), so a checkpoint written for
another sequence, or the same folder with files added, removed or rewritten to another size, is
refused on resume.
"""
from __future__ import annotations

import errno
import hashlib
import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)

LOCK_NAME = ".lock"


class RunFolderBusy(RuntimeError):
    """Another live run owns the folder."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:      # exists, owned by someone else
        return True
    return True


class RunFolder:
    def __init__(self, path: Path | str):
        self.path = Path(path)
        self.lock = self.path / LOCK_NAME

    def __enter__(self) -> "RunFolder":
        if self.path.exists() and not self.path.is_dir():
            raise RunFolderBusy(f"{self.path}: --out names a file, not a folder")
        self.path.mkdir(parents=True, exist_ok=True)
        self._take_lock()
        for tmp in self.path.rglob(".*.tmp"):    # left by a run that was killed while writing
            tmp.unlink(missing_ok=True)
        return self

    def __exit__(self, *exc) -> None:
        self.lock.unlink(missing_ok=True)

    def _take_lock(self) -> None:
        for _ in range(2):
            try:
                fd = os.open(self.lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = self._owner()
                if owner is not None and owner != os.getpid() and _alive(owner):
                    raise RunFolderBusy(f"{self.path} is in use by another run (pid {owner}); wait for it or "
                                        "choose another --out") from None
                log.warning("%s: taking over the lock of a run that is gone (pid %s)", self.path, owner)
                self.lock.unlink(missing_ok=True)
                continue
            except OSError as exc:
                if exc.errno in (errno.EACCES, errno.EROFS):
                    raise RunFolderBusy(f"{self.path}: cannot write here ({exc.strerror})") from None
                raise
            with os.fdopen(fd, "w") as f:
                f.write(f"{os.getpid()}\n")
            return
        raise RunFolderBusy(f"{self.lock}: could not take the lock")

    def _owner(self) -> int | None:
        try:
            return int(self.lock.read_text().strip() or "0") or None
        except (OSError, ValueError):
            return None


def sequence_fingerprint(root: Path | str) -> str:
    """sha256 of the sorted (relative path, size) of every file under the sequence folder."""
    root = Path(root)
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in sorted(filenames):
            p = Path(dirpath) / name
            h.update(f"{p.relative_to(root).as_posix()}\0{p.stat().st_size}\n".encode())
    return h.hexdigest()
