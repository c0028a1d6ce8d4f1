"""The built-in scene catalog: names with a line each, and each one's impulse-scene/1 spec."""
from typing import Any

from fastapi import APIRouter, Path

from engine.catalog import describe
from service.errors import StrictJSONRoute
from service.scene_source import builtin_scene
from service.schemas import ERROR_RESPONSES, SCENE_NAME, ErrorResponse, SceneList
from service.state import Service

router = APIRouter(prefix="/v1/scenes", route_class=StrictJSONRoute, responses=ERROR_RESPONSES,
                   tags=["scenes"])


@router.get("", response_model=SceneList, summary="the built-in scenes")
async def list_scenes():
    return {"scenes": [{"name": name, "description": text} for name, text in describe()]}


@router.get("/{name}", response_model=dict[str, Any], summary="a built-in scene as impulse-scene/1",
            responses={404: {"model": ErrorResponse}, 422: {"model": ErrorResponse}})
async def get_scene(svc: Service, name: str = Path(max_length=64, pattern=SCENE_NAME, examples=["pyramid_11"])):
    return await svc.in_cheap_worker(lambda: builtin_scene(name, field="name", max_bodies=svc.settings.max_bodies)[0])
