"""Cell locks: ``OUT/<cell>.lock`` is held while a process trains the cell, so two processes (workers,
cluster jobs, two users' commands) never train one cell at once; a lock whose process is gone is
taken over."""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from typing import Optional

from ampo_jax import executors

LOCK_SUFFIX = ".lock"  # OUT/<cell>.lock: held while a process trains the cell


def lock_path(out_dir: str, name: str) -> str:
    return os.path.join(out_dir, name + LOCK_SUFFIX)


def read_lock(path: str) -> Optional[dict]:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {"host": "?", "pid": -1, "started": "?"}  # unreadable: treated as held


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # alive, another user's
    return True


def stale(holder: dict) -> bool:
    """A lock of this host whose process is gone (another host's lock cannot be checked: held), or
    one taken by an earlier attempt of this very engine job (``$AMPO_JAX_CELL_JOB``, which the
    submitit and Ray executors set: a requeued SLURM job or a retried Ray task keeps its id, and an
    engine runs one attempt of a job at a time, so the holder is gone, on whatever host it ran)."""
    job = os.environ.get(executors.CELL_JOB_ENV, "")
    if job and holder.get("job") == job and (holder.get("host"), holder.get("pid")) != (
            socket.gethostname(), os.getpid()):
        return True
    return holder.get("host") == socket.gethostname() and isinstance(holder.get("pid"), int) \
        and holder["pid"] > 0 and not _pid_alive(holder["pid"])


def take_lock(path: str) -> Optional[dict]:
    """Take a cell's lock file: None once taken, else the record (host, pid, started) of the live
    process holding it. The record is written to a private file first and hard-linked into place,
    which fails if the lock exists: of two processes exactly one gets it, and no reader ever sees half
    a record. A stale lock (its process on this host is gone) is renamed aside, which only one of two
    processes taking it over can do, and taken (``stale``)."""
    me = dict(host=socket.gethostname(), pid=os.getpid(), started=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    if os.environ.get(executors.CELL_JOB_ENV):
        me["job"] = os.environ[executors.CELL_JOB_ENV]
    mine = f"{path}.{me['host']}.{me['pid']}.{threading.get_ident()}"
    with open(mine, "w") as f:
        json.dump(me, f)
    try:
        for _ in range(5):
            try:
                os.link(mine, path)
                return None
            except FileExistsError:
                pass
            holder = read_lock(path)
            if holder is None:
                continue  # released meanwhile
            if not stale(holder):
                return holder
            aside = f"{mine}.stale"
            try:
                os.rename(path, aside)
            except FileNotFoundError:
                continue  # another process took it over first
            if read_lock(aside) != holder:  # a fresh lock was moved: put it back
                try:
                    os.link(aside, path)
                except FileExistsError:
                    pass
            os.remove(aside)
        return read_lock(path) or {"host": "?", "pid": -1, "started": "?"}
    finally:
        os.remove(mine)


def release_lock(path: str) -> None:
    """Remove the lock if this process holds it."""
    holder = read_lock(path)
    if holder and holder.get("host") == socket.gethostname() and holder.get("pid") == os.getpid():
        os.remove(path)


def lock_free(out_dir: str, name: str) -> bool:
    holder = read_lock(lock_path(out_dir, name))
    return holder is None or stale(holder)
