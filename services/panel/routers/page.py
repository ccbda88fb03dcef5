"""The operator's web page: ``/`` and its assets under ``/static``, outside the OpenAPI document.

The icon is ``static/favicon.svg``, linked from the page; ``/favicon.ico`` answers the same file,
because browsers and other clients ask for that path whether or not a page names an icon, and a
404 there on every visit is noise in the logs and in the browser's console."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

STATIC = Path(__file__).parents[1] / "static"
FAVICON = STATIC / "favicon.svg"

router = APIRouter(tags=["page"])


@router.get("/", include_in_schema=False)
def index():
    return FileResponse(STATIC / "index.html", media_type="text/html")


@router.get("/favicon.ico", include_in_schema=False)
def favicon():
    return FileResponse(FAVICON, media_type="image/svg+xml")


def mount_static(app: FastAPI) -> None:
    """Serve the page's assets (on the app itself: include_router copies routes, not mounts)."""
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
