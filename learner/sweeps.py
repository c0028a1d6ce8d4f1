"""The built-in launch sweeps: which scenes a dataset (or an evaluation) runs, held-out launches
between the training grid's points (docs/DESIGN.md, the learned solve)."""
import math
from dataclasses import dataclass

import numpy as np

GRID_STEP = 0.05
GRID_MIN, GRID_MAX = -5.0, 5.0
FAMILIES = ("scenario1", "scenario2", "scenario3", "random_box", "random_stack")
BOMB_SCENES = {"scenario1": "bomb_box", "scenario2": "bomb_stack", "scenario3": "bomb_pyramid",
               "random_box": "bomb_box", "random_stack": "bomb_stack"}
# Scenario 3's launches are a coarser grid: each one is a 67-body scene.
PYRAMID_GRID_STEP = 0.5
# Held-out random launches draw from seed + this, never from the training stream.
HELDOUT_SEED_OFFSET = 1_000_003


@dataclass(frozen=True)
class Launch:
    family: str
    scene: str
    params: tuple  # sorted (key, value) pairs

    @property
    def label(self):
        args = ",".join(f"{k}={v:.4g}" for k, v in self.params)
        return f"{self.scene}({args})" if args else self.scene

    def build(self):
        from engine import load_scene

        return load_scene(self.scene, dict(self.params) or None)

    def to_dict(self):
        return {"family": self.family, "scene": self.scene, "params": dict(self.params)}


def _launch(family, scene, **params):
    return Launch(family, scene, tuple(sorted((k, float(v)) for k, v in params.items())))


def grid_x(step=GRID_STEP, stride=1, offset=0.0):
    n = int(round((GRID_MAX - GRID_MIN) / step)) + 1
    xs = GRID_MIN + step * np.arange(0, n, stride) + offset
    return [round(float(x), 6) for x in xs if x <= GRID_MAX + 1e-9]


def _random_launches(family, count, seed):
    rng = np.random.default_rng([seed, FAMILIES.index(family)])
    return [_launch(family, BOMB_SCENES[family], x=rng.uniform(-5.0, 5.0), rotation=rng.uniform(-math.pi, math.pi),
                    spin=rng.uniform(-4.0, 4.0), speed=rng.uniform(0.8, 2.0)) for _ in range(count)]


def training_launches(family, stride=1, count=0, seed=0):
    """The launches of one family for a dataset; `count` is for the random families."""
    if family in ("scenario1", "scenario2"):
        return [_launch(family, BOMB_SCENES[family], x=x) for x in grid_x(stride=stride)]
    if family == "scenario3":
        return [Launch(family, "pyramid_11", ())] + [
            _launch(family, "bomb_pyramid", x=x) for x in grid_x(PYRAMID_GRID_STEP, stride)]
    if family in ("random_box", "random_stack"):
        return _random_launches(family, count, seed)
    raise ValueError(f"unknown family {family!r} (known: {', '.join(FAMILIES)})")


def heldout_launches(family, count, seed=0):
    """`count` launches of a family that no training sweep contains."""
    if family in ("scenario1", "scenario2", "scenario3"):
        step = PYRAMID_GRID_STEP if family == "scenario3" else GRID_STEP
        # Halfway between grid points, spread evenly over [-5, 5].
        xs = grid_x(step, offset=step / 2.0)[:-1]
        picks = np.linspace(0, len(xs) - 1, count).round().astype(int) if count < len(xs) else range(len(xs))
        return [_launch(family, BOMB_SCENES[family], x=xs[i]) for i in picks]
    if family in ("random_box", "random_stack"):
        return _random_launches(family, count, seed + HELDOUT_SEED_OFFSET)
    raise ValueError(f"unknown family {family!r} (known: {', '.join(FAMILIES)})")
