"""The model registry: every model version kept on disk, one of them active (docs/DESIGN.md,
retraining)."""
import fcntl
import json
import os
import shutil
import threading
import time
import zipfile
from contextlib import contextmanager
from pathlib import Path

from learner.atomic import TEMP_PREFIX, publish_dir, remove_abandoned, staging_dir, write_text
from learner.defaults import DEFAULT_MODELS, shipped_methods
from learner.model import load_model

ACTIVE_FILE = "ACTIVE"
LOCK_FILE = ".lock"
# `activate`'s default `expected`: activate whatever is active now.
ANY_VERSION = object()
# What reading a damaged model directory raises (bad JSON, a truncated npz, missing keys or arrays).
UNREADABLE = (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError, EOFError, zipfile.BadZipFile)


class UnusableModel(ValueError):
    """A registered version whose files cannot be read as a model (truncated, corrupt, foreign)."""

    def __init__(self, version, cause):
        super().__init__(f"model version {version} cannot be loaded ({type(cause).__name__}: {cause})")
        self.version = version


@contextmanager
def _registry_lock(path):
    """An exclusive lock on `path` shared with every process using the registry."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def _rejected(version):
    """A retrain challenger that was judged and not promoted (a `versions()` entry)."""
    return version["origin"] == "retrain" and (version["metrics"].get("retrain") or {}).get("promoted") is False


def _now():
    """UTC time to the microsecond: versions sort by it."""
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t * 1e6) % 1_000_000:06d}Z"


class ModelRegistry:
    def __init__(self, root):
        self.root = Path(root)
        self.models = self.root / "models"
        self.models.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._cache = {}

    def path(self, version):
        return self.models / version

    def _is_version(self, path):
        return path.is_dir() and not path.name.startswith(TEMP_PREFIX) and (path / "model.json").is_file()

    def versions(self):
        """Every registered version, oldest first: version, created, method, k_iterations (the
        analytic passes before the network), metrics, curve (its `bench k-curve` point), ..."""
        out = []
        for path in self.models.iterdir():
            if not self._is_version(path):
                continue
            try:
                info = json.loads((path / "model.json").read_text())
                entry = {"version": path.name, "created": info.get("created"), "method": info.get("method"),
                         "k_iterations": (info.get("features") or {}).get("k_iterations"),
                         "metrics": info.get("metrics", {}), "curve": info.get("curve"),
                         "parent": info.get("parent"), "origin": info.get("origin")}
            except UNREADABLE as exc:  # listed, so it can be seen, but matching no method: never chosen
                entry = {"version": path.name, "created": None, "method": None, "k_iterations": None,
                         "metrics": {}, "curve": None, "parent": None, "origin": None,
                         "error": f"model.json cannot be read ({type(exc).__name__})"}
            out.append(entry)
        return sorted(out, key=lambda v: (v["created"] or "", v["version"]))

    def active_version(self):
        try:
            version = (self.root / ACTIVE_FILE).read_text().strip()
        except (FileNotFoundError, UnicodeDecodeError):  # none, or not a name this registry wrote
            return None
        return version if version and self._is_version(self.path(version)) else None

    def load(self, version=None):
        """The model of `version` (None: the active one), or None if there is none; KeyError for
        an unknown version, UnusableModel for one whose files cannot be read."""
        version = version or self.active_version()
        if version is None:
            return None
        if not self._is_version(self.path(version)):
            raise KeyError(version)
        if version not in self._cache:
            try:
                self._cache[version] = load_model(self.path(version))
            except UNREADABLE as exc:
                raise UnusableModel(version, exc) from exc
        return self._cache[version]

    def _usable(self, versions):
        """The first of `versions` whose model loads (None: none does)."""
        for version in versions:
            try:
                self.load(version)
            except (KeyError, UnusableModel):
                continue
            return version
        return None

    def load_for_method(self, method):
        """The active model if it learned from `method`, else the newest version that did and
        was not a rejected retrain challenger (None if there is none): each scene gets a model
        of its own method. Versions that cannot be loaded are passed over."""
        listed = self.versions()
        active = self.active_version()
        first = [v["version"] for v in listed if v["version"] == active and v["method"] == method]
        version = self._usable(first + [v["version"] for v in reversed(listed)
                                        if v["method"] == method and not _rejected(v)])
        return self.load(version) if version is not None else None

    def version_for_k(self, method, k):
        """The active version if it is `method`'s with K = k, else the newest such that loads (None: none)."""
        matching = [v["version"] for v in self.versions()
                    if v["method"] == method and v["k_iterations"] == k and not _rejected(v)]
        active = self.active_version()
        return self._usable(([active] if active in matching else []) + matching[::-1])

    def activate(self, version, expected=ANY_VERSION):
        """Make `version` active; with `expected`, only if the active version is still `expected`
        (None: no active one). Returns whether it did; KeyError for an unknown version,
        UnusableModel for one that cannot be loaded (the active version stays as it was)."""
        self.load(version)
        with self._lock, _registry_lock(self.root / LOCK_FILE):
            if expected is not ANY_VERSION and self.active_version() != expected:
                return False
            write_text(self.root / ACTIVE_FILE, version + "\n")
        return True

    def _next_version(self, method):
        taken = [p.name for p in self.models.iterdir() if not p.name.startswith(TEMP_PREFIX)]
        numbers = [int(name[1:5]) for name in taken if name[:1] == "v" and name[1:5].isdigit()]
        return f"v{max(numbers, default=0) + 1:04d}-{method}"

    def register(self, model, version=None):
        """Write a model as a new version (atomically); returns its name. Does not activate.
        The name is chosen and taken under the lock every process shares: two processes
        registering at once get two versions."""
        with self._lock, _registry_lock(self.root / LOCK_FILE):
            version = version or self._next_version(model.method)
            if self.path(version).exists():
                raise FileExistsError(f"version {version} exists")
            model.info["version"] = version
            model.info["created"] = _now()
            model.save(self.models, version)
        return version

    def ensure_default(self):
        """With no active model, install the shipped default model(s) not yet installed and activate
        box2d-lite's. A process killed between publishing the defaults and activating one leaves
        them without an active model: the next start completes the job. Two processes starting
        on one registry at once install each default once."""
        with self._lock, _registry_lock(self.root / LOCK_FILE):
            if self.active_version() is not None:
                return self.active_version()
            installed = {}
            for method in shipped_methods():
                version = f"v0000-{method}-default"
                if self._is_version(self.path(version)):
                    installed[method] = version
                    continue
                with staging_dir(self.models) as tmp:
                    for item in (DEFAULT_MODELS / method).iterdir():
                        shutil.copy2(item, tmp / item.name)
                    info = json.loads((tmp / "model.json").read_text())
                    info.update(version=version, origin="shipped default", created=_now())
                    (tmp / "model.json").write_text(json.dumps(info, indent=1, sort_keys=True))
                    publish_dir(tmp, self.path(version))
                installed[method] = version
        if "box2d-lite" in installed:
            self.activate(installed["box2d-lite"], expected=None)
        return self.active_version()

    def files_of(self, version):
        """{file name: bytes} of a registered version (model.json, weights.npz): what `install` takes."""
        if not self._is_version(self.path(version)):
            raise KeyError(version)
        return {path.name: path.read_bytes() for path in self.path(version).iterdir() if path.is_file()}

    def install(self, version, files):
        """Register a version another registry made, under its own name, from `files_of`'s
        mapping, unless this registry has it already (True if it installed it); not activated."""
        if not version or "/" in version or version.startswith((".", TEMP_PREFIX)):
            raise ValueError(f"not a version name: {version!r}")
        for name in files:
            if not name or "/" in name or name.startswith("."):
                raise ValueError(f"not a model file name: {name!r}")
        with self._lock, _registry_lock(self.root / LOCK_FILE):
            if self._is_version(self.path(version)):
                return False
            with staging_dir(self.models) as tmp:
                for name, data in files.items():
                    (tmp / name).write_bytes(data)
                publish_dir(tmp, self.path(version))
        return True

    def clean_staging(self):
        """Remove directories and files left by a write that crashed before its rename (at
        start-up); another process's write in progress holds its staging and is left alone."""
        for folder in (self.models, self.root):
            for path in folder.iterdir():
                if path.name.startswith(TEMP_PREFIX):
                    remove_abandoned(path)

    def prune_rejected(self, keep):
        """Delete rejected retrain challengers (never promoted, not active) beyond the newest `keep`;
        returns the versions deleted. Each goes by one rename out of sight, then removal."""
        active = self.active_version()
        rejected = [v["version"] for v in self.versions() if _rejected(v) and v["version"] != active]
        deleted = []
        for version in rejected[:max(0, len(rejected) - keep)]:
            hidden = self.models / f"{TEMP_PREFIX}pruned-{version}"
            with self._lock, _registry_lock(self.root / LOCK_FILE):
                if self.active_version() == version:  # activated since we looked
                    continue
                os.rename(self.path(version), hidden)
            self._cache.pop(version, None)
            shutil.rmtree(hidden, ignore_errors=True)
            deleted.append(version)
        return deleted
