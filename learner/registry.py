"""The model registry: every model version kept on disk, one of them active.

    root/models/<version>/   a model directory (learner/model.py), written atomically
    root/ACTIVE              the active version's name, replaced atomically (os.replace)

Versions are never modified or deleted, so a rollback is `activate(older_version)`.
Directories still being written (".tmp-*") are ignored.
"""
import json
import shutil
import threading
import time
from pathlib import Path

from learner.atomic import TEMP_PREFIX, publish_dir, staging_dir, write_text
from learner.defaults import DEFAULT_MODELS, shipped_methods
from learner.model import load_model

ACTIVE_FILE = "ACTIVE"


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
        """Every registered version, oldest first: version, created, method, metrics, ..."""
        out = []
        for path in self.models.iterdir():
            if not self._is_version(path):
                continue
            info = json.loads((path / "model.json").read_text())
            out.append({"version": path.name, "created": info.get("created"), "method": info.get("method"),
                        "metrics": info.get("metrics", {}), "parent": info.get("parent"),
                        "origin": info.get("origin")})
        return sorted(out, key=lambda v: (v["created"] or "", v["version"]))

    def active_version(self):
        try:
            version = (self.root / ACTIVE_FILE).read_text().strip()
        except FileNotFoundError:
            return None
        return version if version and self._is_version(self.path(version)) else None

    def load(self, version=None):
        """The model of `version` (None: the active one), or None if there is none."""
        version = version or self.active_version()
        if version is None:
            return None
        if not self._is_version(self.path(version)):
            raise KeyError(version)
        if version not in self._cache:
            self._cache[version] = load_model(self.path(version))
        return self._cache[version]

    def load_for_method(self, method):
        """The active model if it learned from `method`, else the newest version that did
        (None if there is none): each scene gets a model of its own method."""
        active = self.active_version()
        if active is not None and self.load(active).method == method:
            return self.load(active)
        versions = [v["version"] for v in self.versions() if v["method"] == method]
        return self.load(versions[-1]) if versions else None

    def activate(self, version):
        if not self._is_version(self.path(version)):
            raise KeyError(version)
        with self._lock:
            write_text(self.root / ACTIVE_FILE, version + "\n")

    def _next_version(self, method):
        taken = [p.name for p in self.models.iterdir() if not p.name.startswith(TEMP_PREFIX)]
        numbers = [int(name[1:5]) for name in taken if name[:1] == "v" and name[1:5].isdigit()]
        return f"v{max(numbers, default=0) + 1:04d}-{method}"

    def register(self, model, version=None):
        """Write a model as a new version (atomically); returns its name. Does not activate."""
        with self._lock:
            version = version or self._next_version(model.method)
            if self.path(version).exists():
                raise FileExistsError(f"version {version} exists")
            model.info["version"] = version
            model.info["created"] = _now()
            with staging_dir(self.models) as tmp:
                model.write_files(tmp)
                publish_dir(tmp, self.path(version))
        return version

    def ensure_default(self):
        """On an empty registry, install the shipped default model(s); activate box2d-lite's."""
        with self._lock:
            if any(self._is_version(p) for p in self.models.iterdir()):
                return self.active_version()
            installed = {}
            for method in shipped_methods():
                version = f"v0000-{method}-default"
                with staging_dir(self.models) as tmp:
                    for item in (DEFAULT_MODELS / method).iterdir():
                        shutil.copy2(item, tmp / item.name)
                    info = json.loads((tmp / "model.json").read_text())
                    info["version"] = version
                    info["origin"] = "shipped default"
                    info["created"] = _now()
                    (tmp / "model.json").write_text(json.dumps(info, indent=1, sort_keys=True))
                    publish_dir(tmp, self.path(version))
                installed[method] = version
        if "box2d-lite" in installed:
            self.activate(installed["box2d-lite"])
        return self.active_version()

    def clean_staging(self):
        """Remove directories left by a write that crashed before its rename."""
        for path in self.models.iterdir():
            if path.name.startswith(TEMP_PREFIX):
                shutil.rmtree(path, ignore_errors=True)
