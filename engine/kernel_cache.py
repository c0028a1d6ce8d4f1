"""Stale numba caches are dropped before any kernel loads from them.

numba keys each cached kernel by its own source file's stamp only, so a kernel cached against an
older version of a kernel it calls in another module stays as it was compiled, and such a cache
has been seen to fail inside numba's boxing (docs/notes/2026-12-17-session-12.md). Each package
that compiles kernels records a hash of the sources its kernels depend on beside its caches, and
deletes its cache files when the hash differs (after an edit, a pull or an upgrade). Only the
caches beside the sources (numba's default) are handled; a NUMBA_CACHE_DIR, as the Docker image
sets, holds caches made from sources that do not change after the build.
"""
import hashlib
import os
from pathlib import Path

STAMP = "kernel-sources.sha256"


def sources_hash(source_dirs):
    """SHA-256 over the relative paths and contents of every .py file under source_dirs."""
    digest = hashlib.sha256()
    for root in source_dirs:
        root = Path(root)
        for path in sorted(root.rglob("*.py")):
            digest.update(f"{root.name}/{path.relative_to(root).as_posix()}\0".encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def drop_stale_caches(package_dir, source_dirs):
    """Delete package_dir's numba cache files (*.nbi, *.nbc in its __pycache__ folders) unless
    the stamp beside them says they were made from the sources as they are now; then write the
    stamp. Returns how many files were deleted. A read-only tree is left alone."""
    package_dir = Path(package_dir)
    stamp = package_dir / "__pycache__" / STAMP
    current = sources_hash(source_dirs)
    try:
        if stamp.read_text() == current:
            return 0
    except OSError:
        pass
    deleted = 0
    try:
        for pattern in ("*.nbi", "*.nbc"):
            for path in package_dir.rglob(f"__pycache__/{pattern}"):
                path.unlink(missing_ok=True)
                deleted += 1
        stamp.parent.mkdir(exist_ok=True)
        # Written whole and renamed into place, so a process starting beside this one reads
        # either the old stamp or the new one.
        partial = stamp.with_name(f"{STAMP}.{os.getpid()}")
        partial.write_text(current)
        os.replace(partial, stamp)
    except OSError:
        pass
    return deleted
