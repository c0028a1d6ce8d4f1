"""GET /: the browser viewer, one static page that talks to this service's own API."""
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

PAGE = Path(__file__).resolve().parent.parent / "static" / "index.html"

router = APIRouter(tags=["viewer"])


@router.get("/", include_in_schema=False)
async def viewer():
    return FileResponse(PAGE, media_type="text/html")
