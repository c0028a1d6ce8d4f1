"""A faithful NumPy/numba port of Box2D-Lite with a replaceable contact solver.

    from engine import load_scene, World
    world = World(load_scene("pyramid_11"))
    world.step(60)
    world.state()["position"]
"""
from pathlib import Path

from engine.kernel_cache import drop_stale_caches

# Before any kernel loads from its cache: the engine's kernels depend on the engine's sources.
drop_stale_caches(Path(__file__).parent, [Path(__file__).parent])

from engine.catalog import build_scene, is_builtin  # noqa: E402
from engine.scene import Scene, SceneError, load_scene_file, scene_from_dict  # noqa: E402
from engine.world import World  # noqa: E402


def load_scene(name_or_path, params=None):
    """A built-in scene by name (with optional params), a scene file, or a scene mapping."""
    if isinstance(name_or_path, Scene):
        return name_or_path
    if isinstance(name_or_path, dict):
        return scene_from_dict(name_or_path)
    if is_builtin(str(name_or_path)):
        return build_scene(str(name_or_path), params)
    path = Path(name_or_path)
    if path.is_file():
        if params:
            raise SceneError("params", "only built-in scenes take parameters")
        return load_scene_file(path)
    raise SceneError("scene", f"{name_or_path!r} is neither a built-in scene nor a scene file")


__all__ = ["load_scene", "World", "Scene", "SceneError", "scene_from_dict"]
