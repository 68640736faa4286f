"""A run directory owned by one process at a time, and written only once every check of a run has passed.

Ownership is an OS-level lock: ``fcntl.flock`` on ``.mpmtorch.lock`` in the run directory, with the owner (pid, host,
start time, command) written in it. A second process that wants the directory while the first holds it is refused
with a message naming the owner. The kernel releases a flock when its process dies, however it dies (kill -9
included), so a lock file left by a killed run is stale by construction: the next run takes it over and says whose
it was. The lock file is never removed (removing it would let a waiting process lock an unlinked file while a third
locks a new one); on a clean release it is emptied, so content found by the next owner means its writer was killed.

The app's order (``run_morph``, ``run_simulate``): lock, check everything (the directory's state, the config,
checkpoints), then :func:`commit` -- remove the temporary files a killed writer left, write Hydra's
``.hydra/{config,overrides,hydra}.yaml`` (the primary configs set ``hydra.output_subdir: null`` so Hydra itself
writes nothing into a run it then refuses) -- and only then the run's own files.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from typing import Optional

from omegaconf import DictConfig, OmegaConf

from ..shapes.pointcloud_io import atomic_writer
from .outputs import RunDirectoryError

LOCK_NAME = ".mpmtorch.lock"
HYDRA_SUBDIR = ".hydra"
# A second process may open the lock file between the owner's flock and its writing the owner line: wait this long
# for the line before reporting an owner that has not said who it is.
OWNER_WAIT_S = 2.0


class RunDirectoryLockedError(RunDirectoryError):
    """Another live process owns the run directory."""


def _describe(owner: dict) -> str:
    return (f"pid {owner.get('pid', '?')} on host {owner.get('host', '?')}, started {owner.get('started', '?')}"
            + (f", command: {owner['command']}" if owner.get("command") else ""))


def _read_owner(fd: int) -> Optional[dict]:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, 65536).decode("utf-8", errors="replace").strip()
    except OSError:
        return None
    if not text:
        return None
    try:
        owner = json.loads(text)
    except ValueError:
        return {"pid": "?", "host": "?", "started": "?", "command": f"(unreadable lock file: {text[:80]!r})"}
    return owner if isinstance(owner, dict) else None


class RunDirLock:
    """The flock of a run directory (created if missing); a context manager. ``stale_owner`` is the owner a killed
    run left in the lock file (None if the previous owner released it cleanly, or there was none)."""

    def __init__(self, out_dir: str):
        self.out_dir = out_dir
        self.path = os.path.join(out_dir, LOCK_NAME)
        self.fd: Optional[int] = None
        self.stale_owner: Optional[dict] = None

    def acquire(self) -> "RunDirLock":
        os.makedirs(self.out_dir, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            deadline = time.monotonic() + OWNER_WAIT_S
            owner = _read_owner(fd)
            while owner is None and time.monotonic() < deadline:
                time.sleep(0.05)
                owner = _read_owner(fd)
            os.close(fd)
            who = _describe(owner) if owner else "a process that has not yet written its name"
            raise RunDirectoryLockedError(
                f"run directory {self.out_dir} is in use by another mpmtorch run ({who}); its lock is "
                f"{self.path}. Wait for it to finish, or choose another run_name=...") from None
        self.stale_owner = _read_owner(fd)
        owner = {"pid": os.getpid(), "host": socket.gethostname(),
                 "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "command": " ".join(sys.argv)}
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(owner) + "\n").encode())
        os.fsync(fd)
        self.fd = fd
        if self.stale_owner is not None:
            print(f"mpmtorch: run directory {self.out_dir}: taking over the lock left by a run that is gone "
                  f"({_describe(self.stale_owner)})", file=sys.stderr)
        return self

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            os.ftruncate(self.fd, 0)
        finally:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None

    def __enter__(self) -> "RunDirLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def owner_of(out_dir: str) -> Optional[dict]:
    """The owner written in a run directory's lock file (None if there is none or it was released)."""
    path = os.path.join(out_dir, LOCK_NAME)
    if not os.path.exists(path):
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        return _read_owner(fd)
    finally:
        os.close(fd)


def is_temporary(name: str) -> bool:
    """A file our atomic writers create before renaming it into place: ``.tmp-*`` (torch files, JSON) and
    ``.<name>.*.tmp`` (point clouds, pictures)."""
    return name.startswith(".tmp-") or (name.startswith(".") and name.endswith(".tmp"))


def remove_temporaries(out_dir: str) -> list[str]:
    """Remove the temporary files a killed writer left in ``out_dir`` (call it holding the lock); their names."""
    removed = []
    for name in sorted(os.listdir(out_dir)) if os.path.isdir(out_dir) else []:
        path = os.path.join(out_dir, name)
        if is_temporary(name) and os.path.isfile(path):
            os.remove(path)
            removed.append(name)
    return removed


def write_hydra_files(out_dir: str, cfg: DictConfig) -> None:
    """Write what Hydra writes when ``hydra.output_subdir`` is set (``.hydra/config.yaml``, ``hydra.yaml``,
    ``overrides.yaml``), if this process was started by Hydra; nothing otherwise."""
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return
    hydra_cfg = OmegaConf.create({"hydra": OmegaConf.to_container(HydraConfig.get(), resolve=False)})
    folder = os.path.join(out_dir, HYDRA_SUBDIR)
    for name, node in (("config.yaml", cfg), ("hydra.yaml", hydra_cfg),
                       ("overrides.yaml", HydraConfig.get().overrides.task)):
        with atomic_writer(os.path.join(folder, name), "w") as f:
            f.write(OmegaConf.to_yaml(node))


def commit(out_dir: str, cfg: DictConfig) -> list[str]:
    """Every check has passed: clear a killed writer's temporary files and write Hydra's record of the run."""
    removed = remove_temporaries(out_dir)
    write_hydra_files(out_dir, cfg)
    return removed
