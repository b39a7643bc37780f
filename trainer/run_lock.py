"""One trainer per run directory.

`preflow train --out DIR` holds an exclusive lock on `DIR/.train.lock` while it runs, so a second start on the
same directory (a sweep started twice, a second lane of a sweep beside the first, a hand-started `--resume`) fails
at once and names the holder, instead of two processes writing one checkpoint. The kernel drops the lock when its
holder exits, killed or not, so a lock left behind never blocks a later `--resume`.
"""
from __future__ import annotations

import fcntl
import json
import os
import socket
from datetime import datetime, timezone
from pathlib import Path
from typing import IO

from trainer.errors import ConfigError

LOCK_NAME = ".train.lock"


class RunBusyError(ConfigError):
    pass


def hold(run_dir: Path) -> IO:
    """Take `run_dir`'s lock (the directory exists); it is held until the returned file is closed."""
    f = open(run_dir / LOCK_NAME, "a+")
    if not _try_lock(f):
        f.seek(0)
        who = f.read().strip() or "unknown"
        f.close()
        raise RunBusyError(f"{run_dir} is being trained by another process ({who}): wait for it to end, or stop it "
                           "(its last checkpoint is kept) and start again with --resume")
    f.truncate(0)
    f.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                        "since": datetime.now(timezone.utc).isoformat(timespec="seconds")}))
    f.flush()
    return f


def busy(run_dir: Path) -> bool:
    """Whether another live process trains `run_dir` now."""
    if not (run_dir / LOCK_NAME).exists():
        return False
    with open(run_dir / LOCK_NAME) as f:
        if _try_lock(f):
            fcntl.flock(f, fcntl.LOCK_UN)
            return False
        return True


def _try_lock(f: IO) -> bool:
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False
