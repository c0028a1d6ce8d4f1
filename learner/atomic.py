"""Atomic files and directories: write beside the target, fsync, then rename into place.

A reader (or a process restarted after a crash) sees either the old version or the complete
new one, never a half-written one. Each staging file or directory is locked (flock) by its writer
while it is written, so that `remove_abandoned` (another process's start-up clean-up) removes only
what a dead writer left.
"""
import fcntl
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

# Prefix of directories still being written; registries ignore (and may clean up) these.
TEMP_PREFIX = ".tmp-"


def fsync_dir(path):
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(path):
    for root, _, files in os.walk(path):
        for name in files:
            with open(os.path.join(root, name), "rb") as fh:
                os.fsync(fh.fileno())
        fsync_dir(root)


def write_text(path, text):
    """Replace a small file atomically (os.replace)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=TEMP_PREFIX, dir=path.parent)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # held until closed: ours, not abandoned
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


@contextmanager
def staging_dir(parent):
    """A fresh temporary directory under `parent`; removed again if the block fails."""
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=TEMP_PREFIX, dir=parent))
    held = os.open(tmp, os.O_RDONLY)
    try:
        fcntl.flock(held, fcntl.LOCK_EX)  # held while the block writes (and publishes) it
        os.chmod(tmp, 0o755)  # mkdtemp makes it private; published models are ordinary files
        try:
            yield tmp
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    finally:
        os.close(held)


def remove_abandoned(path):
    """Remove a staging file or directory unless a live writer holds it; True if removed."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False  # its writer is still at it
        if os.path.isdir(path):
            shutil.rmtree(path, ignore_errors=True)
        else:
            Path(path).unlink(missing_ok=True)
        return True
    finally:
        os.close(fd)


def publish_dir(tmp, target):
    """Rename a finished staging directory to `target`; fails if `target` exists."""
    tmp, target = Path(tmp), Path(target)
    fsync_tree(tmp)
    if target.exists():
        raise FileExistsError(target)
    os.rename(tmp, target)
    fsync_dir(target.parent)
