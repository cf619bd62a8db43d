"""File primitives every stage shares: sha256 of a file, atomic files, staging folders.

Every artifact is written under a temporary name and renamed into place (DESIGN.md
"Conventions"), so a killed run never leaves a half-written file that a later stage would read.
One naming scheme for everything unfinished, so `ls -a` tells what a stopped run left:
- `.<name>.tmp-XXXXXXXX`: a file (`AtomicFile`) or folder (`staging_dir`) being written; removed
  on failure, and stale ones of killed runs are removed by the next run;
- `.<name>.partial`: the one staging folder an interrupted run keeps on purpose so the next run
  resumes from it (`resumable_staging_dir`, training's checkpoints).
Finished files are fsynced before the rename and get the mode the umask gives (mkstemp's 0600
is not kept: artifacts are for everyone to read).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from types import TracebackType
from typing import Any


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as fh:
        while block := fh.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class AtomicFile:
    """A file that appears at `path` complete or not at all.

    `with AtomicFile(path) as tmp:` yields the temporary sibling `.<name>.tmp-XXXXXXXX<suffix>`
    to write (by path, so any library can write it); a clean exit fsyncs it, sets the umask's
    mode and renames it onto `path`, an exception removes it. Writers that outlive one block
    (streaming writers) call `commit()` or `abort()` themselves. suffix: for libraries that
    pick the format from the extension (matplotlib's `.png`).
    """

    def __init__(self, path: Path | str, suffix: str = "") -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(
            prefix=f".{self.path.name}.tmp-", suffix=suffix, dir=self.path.parent
        )
        os.close(fd)
        self.tmp = Path(tmp)

    def commit(self) -> Path:
        """fsync the written temporary file and rename it onto `path`; return `path`."""
        try:
            with self.tmp.open("rb+") as fh:
                os.fsync(fh.fileno())
            self.tmp.chmod(0o666 & ~_umask())
            self.tmp.replace(self.path)
        except BaseException:
            self.abort()
            raise
        return self.path

    def abort(self) -> None:
        """Remove the temporary file; `path` stays as it was."""
        self.tmp.unlink(missing_ok=True)

    def __enter__(self) -> Path:
        return self.tmp

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically (`AtomicFile`)."""
    with AtomicFile(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_json(path: Path, data: Any) -> None:
    """Write `data` as indented, key-sorted JSON atomically."""
    atomic_write_bytes(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())


def staging_dir(out: Path) -> Path:
    """A fresh temporary sibling folder of `out` (readable like any folder) to build `out` in.

    Staging folders left by killed runs (`.<name>.tmp-*`) are removed first.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".{out.name}.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    tmp.chmod(0o777 & ~_umask())  # mkdtemp makes 0700
    return tmp


def resumable_staging_dir(out: Path) -> Path:
    """The fixed staging folder `.<name>.partial` beside `out` (not created here).

    For runs that keep it on an interrupt so the next run resumes from what is inside (a
    training checkpoint); the caller creates it, or empties it when a run starts afresh.
    """
    out = Path(out)
    return out.parent / f".{out.name}.partial"


def replace_dir(staging: Path, out: Path) -> None:
    """Move a finished staging folder to `out`, replacing an older `out` by renames only."""
    staging, out = Path(staging), Path(out)
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
        staging.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        staging.rename(out)
