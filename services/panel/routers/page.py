"""The operator's web page: ``/`` and its assets under ``/static``, and the API reference at
``/docs``, all outside the OpenAPI document.

``/docs`` is ``static/docs.html``, which renders ``/openapi.json`` with ``static/docs.js``:
FastAPI's own Swagger UI and ReDoc pages load their code from a CDN, so they were blank on a
cell without the internet, and needed a policy that allows a CDN and inline script. Ours needs
neither: the docs get the page's own Content-Security-Policy. ``/redoc`` (FastAPI's other
address for them) sends the same reader to ``/docs``.

The icon is ``static/favicon.svg``, linked from the page; ``/favicon.ico`` answers the same file,
because browsers and other clients ask for that path whether or not a page names an icon, and a
404 there on every visit is noise in the logs and in the browser's console."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

STATIC = Path(__file__).parents[1] / "static"
FAVICON = STATIC / "favicon.svg"

router = APIRouter(tags=["page"])


@router.get("/", include_in_schema=False)
def index():
    return FileResponse(STATIC / "index.html", media_type="text/html")


@router.get("/docs", include_in_schema=False)
def docs():
    return FileResponse(STATIC / "docs.html", media_type="text/html")


@router.get("/redoc", include_in_schema=False)
def redoc():
    return RedirectResponse("/docs", status_code=308)


@router.get("/favicon.ico", include_in_schema=False)
def favicon():
    return FileResponse(FAVICON, media_type="image/svg+xml")


def mount_static(app: FastAPI) -> None:
    """Serve the page's assets (on the app itself: include_router copies routes, not mounts)."""
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
