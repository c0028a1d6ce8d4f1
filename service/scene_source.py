"""Where a world's scene comes from: a catalog name (with params) or an inline spec, nothing else.

A name is only ever looked up in the engine's catalog, never opened as a file, so no request
can make the service read from its disk. Oversized scenes are refused before they are built.
"""
from engine.catalog import is_builtin, scene_dict
from engine.scene import SceneError, scene_from_dict
from service.errors import ApiError


def builtin_scene_dict(name, params=None, *, field="scene", max_bodies):
    """The impulse-scene/1 mapping of a catalog scene: 404 outside the catalog, 422 for bad params."""
    if not is_builtin(name):
        raise ApiError(404, f"no built-in scene {name!r} (GET /v1/scenes lists them)", field=field)
    try:
        data = scene_dict(name, params)
    except SceneError as exc:
        raise ApiError(422, exc.message, field=field if exc.field == "scene" else exc.field,
                       code="invalid_scene") from None
    check_body_count(data, max_bodies, field)
    return data


def check_body_count(data, max_bodies, field):
    bodies = data.get("bodies")
    if isinstance(bodies, list) and len(bodies) > max_bodies:
        raise ApiError(422, f"{len(bodies)} bodies; this server allows at most {max_bodies} per world",
                       field=field, code="too_many_bodies")


def scene_for_request(scene=None, params=None, spec=None, *, max_bodies):
    """(Scene, label) for a world-creation request; ApiError naming the field otherwise."""
    if scene is not None:
        data, prefix = builtin_scene_dict(scene, params, max_bodies=max_bodies), ""
    else:
        check_body_count(spec, max_bodies, "spec.bodies")
        data, prefix = spec, "spec."
    try:
        built = scene_from_dict(data)
    except SceneError as exc:
        raise ApiError(422, exc.message, field=prefix + exc.field if exc.field else prefix.rstrip("."),
                       code="invalid_scene") from None
    return built, scene if scene is not None else f"inline:{built.name}"
