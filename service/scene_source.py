"""Where a world's scene comes from: a catalog name (with params) or an inline spec, nothing else.

A name is only ever looked up in the engine's catalog, never opened as a file, so no request
can make the service read from its disk. Oversized scenes are refused before they are built.
"""
from engine.catalog import implied_params, is_builtin, scene_dict
from engine.scene import SceneError, scene_from_dict
from service.errors import ApiError


def builtin_scene(name, params=None, *, field="scene", max_bodies):
    """(impulse-scene/1 mapping, Scene) of a catalog scene: 404 outside the catalog, 422 for bad
    params, including params each in range that together build an invalid body."""
    if not is_builtin(name):
        raise ApiError(404, f"no built-in scene {name!r} (GET /v1/scenes lists them)", field=field)
    try:
        data = scene_dict(name, params)
    except SceneError as exc:
        raise ApiError(422, exc.message, field=field if exc.field == "scene" else exc.field,
                       code="invalid_scene") from None
    check_body_count(data, max_bodies, field)
    try:
        built = scene_from_dict(data)
    except SceneError as exc:
        # The body it names is not in the request: name what the request gave instead.
        raise ApiError(422, f"builds an invalid scene ({exc.field}: {exc.message})",
                       field=_given_field(name, params, field), code="invalid_scene") from None
    return data, built


def _given_field(name, params, field):
    """The request's field a built-in scene's fault comes from: the one parameter given (the
    catalog's defaults alone are valid), else `params` (or the name, if only its suffix set one)."""
    given = [field] * len(implied_params(name)) + [f"params.{key}" for key in params or {}]
    if len(given) == 1:
        return given[0]
    return "params" if params else field


def check_body_count(data, max_bodies, field):
    bodies = data.get("bodies")
    if isinstance(bodies, list) and len(bodies) > max_bodies:
        raise ApiError(422, f"{len(bodies)} bodies; this server allows at most {max_bodies} per world",
                       field=field, code="too_many_bodies")


def scene_for_request(scene=None, params=None, spec=None, *, max_bodies):
    """(Scene, label) for a world-creation request; ApiError naming the field otherwise."""
    if scene is not None:
        return builtin_scene(scene, params, max_bodies=max_bodies)[1], scene
    check_body_count(spec, max_bodies, "spec.bodies")
    try:
        built = scene_from_dict(spec)
    except SceneError as exc:
        raise ApiError(422, exc.message, field=f"spec.{exc.field}" if exc.field else "spec",
                       code="invalid_scene") from None
    return built, f"inline:{built.name}"
