"""Datasets of teacher-forced arbiter solves, and their split by launch.

A dataset is a directory: `arrays.npz` (row-aligned arrays, below) and `manifest.json` (how
it was made: the recipe, the launches, the feature spec, the teacher method, row counts).
Rows of one launch are never split between train, validation and test.

Arrays: features (N, F), pk (N, 4) impulses after the K cheap iterations, p_ref (N, 4) the
teacher's accumulated impulses, warm (N, 4) the warm start, scale, m_eff, friction (N,),
count (N,), launch (N,) index into manifest["launches"], step (N,), g_dt (N,).
"""
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from learner.atomic import publish_dir, staging_dir

ARRAYS = ("features", "pk", "p_ref", "warm", "scale", "m_eff", "friction", "count", "launch", "step", "g_dt")
SPLITS = ("train", "val", "test")
# Fractions of each family's launches held out for early stopping/calibration and for testing.
VAL_FRACTION = 0.15
TEST_FRACTION = 0.15


class Dataset:
    def __init__(self, arrays, manifest):
        self.arrays = arrays
        self.manifest = manifest

    def __len__(self):
        return self.arrays["features"].shape[0]

    def __getitem__(self, name):
        return self.arrays[name]

    def launch_split(self, seed=0):
        """(launches,) array of 0 train / 1 val / 2 test.

        A launch's split depends only on its own description and the seed (a hash), so it is
        the same in every dataset that contains it: a model's held-out launches stay held out
        when a retrain regenerates (part of) its data.
        """
        launches = self.manifest["launches"]
        u = np.array([_unit_hash(seed, l) for l in launches])
        split = np.where(u < VAL_FRACTION, 1, np.where(u < VAL_FRACTION + TEST_FRACTION, 2, 0))
        for part in (1, 2):
            # Tiny datasets: make sure validation and test are not empty.
            if len(launches) >= 3 and not (split == part).any():
                candidates = np.flatnonzero(split == 0)
                split[candidates[np.argmin(u[candidates])]] = part
        return split

    def rows(self, split_name, seed=0):
        """Row indices of one split."""
        split = self.launch_split(seed)[self.arrays["launch"]]
        return np.flatnonzero(split == SPLITS.index(split_name))

    def families(self):
        """(N,) family name of every row."""
        names = np.array([l["family"] for l in self.manifest["launches"]], dtype=object)
        return names[self.arrays["launch"]] if len(names) else np.array([], dtype=object)

    def save(self, path):
        path = Path(path)
        with staging_dir(path.parent) as tmp:
            np.savez_compressed(tmp / "arrays.npz", **self.arrays)
            (tmp / "manifest.json").write_text(json.dumps(self.manifest, indent=1))
            if path.exists():
                raise FileExistsError(f"{path} exists; choose another --out or remove it")
            publish_dir(tmp, path)
        return path


def load_dataset(path):
    path = Path(path)
    manifest = json.loads((path / "manifest.json").read_text())
    with np.load(path / "arrays.npz") as data:
        arrays = {name: data[name] for name in data.files}
    return Dataset(arrays, manifest)


def assemble(parts, recipe, launch_fraction, spec, world, launches, started):
    """A Dataset of recorded launches (row dicts) and its manifest: how they were made, from
    `started` (time.time()) on."""
    manifest = {
        "format": "hybrid-impulse-dataset/1",
        "recipe": recipe, "launch_fraction": launch_fraction,
        "features": spec.to_dict(), "feature_names": spec.names, "method": world["method"],
        "world": world,
        "launches": launches,
        "rows": int(sum(p["features"].shape[0] for p in parts)),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "seconds": round(time.time() - started, 1),
    }
    return Dataset({name: np.concatenate([p[name] for p in parts]) for name in ARRAYS}, manifest)


def _unit_hash(seed, launch):
    text = json.dumps([seed, launch["family"], launch["scene"], sorted(launch["params"].items())])
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big") / 2.0 ** 64
