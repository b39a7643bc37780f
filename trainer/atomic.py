"""Writes that a killed process cannot leave half done: write a temporary sibling, fsync it, rename it
over the target, fsync the directory (so the rename itself survives a power cut). One helper each for a
file and for a directory; checkpoints, generated datasets and episode bags all go through here."""
from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def publish(tmp: Path, final: Path) -> Path:
    """Rename a finished, fsynced `tmp` to `final` (same directory) and make the rename durable."""
    os.replace(tmp, final)
    fsync_dir(Path(final).parent)
    return Path(final)


@contextmanager
def atomic_file(path: Path) -> Iterator:
    """`with atomic_file(p) as f: f.write(...)`: `p` is the old content or all of the new, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        publish(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextmanager
def atomic_dir(target: Path) -> Iterator[Path]:
    """`with atomic_dir(d) as tmp:` fill `tmp` (each file fsynced: `fsync_file`); on success `tmp` replaces
    `d` as a whole (the old one renamed aside first, then removed), else `d` is untouched."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        yield tmp
        old = target.with_name(target.name + ".old")
        if target.exists():
            shutil.rmtree(old, ignore_errors=True)
            os.replace(target, old)
        publish(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
