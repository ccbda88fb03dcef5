"""Liveness and readiness, for the launcher, compose and whoever else probes the panel.

A 503 from ``/readyz`` keeps the readiness fields a probe reads (``missing``...) and, like every
error answer of the panel, says why in ``detail``."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from handover.services.panel.deps import OutboxDep, StoreDep
from handover.services.panel.models import Health, Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="The panel process answers")
def healthz() -> Health:
    return Health()


@router.get("/readyz", response_model=Readiness,
            summary="Bus up and every required service alive (503 otherwise)",
            responses={503: {"model": Readiness, "description": "not ready: the bus is down or a required service is not alive"}})
def readyz(store: StoreDep, outbox: OutboxDep):
    r = store.readiness(outbox.up())
    if r.ready:
        return r
    return JSONResponse(r.model_copy(update={"detail": not_ready(r)}).model_dump(mode="json"), status_code=503)


def not_ready(r: Readiness) -> str:
    """The 503's ``detail``: what keeps the panel from being ready, in words."""
    why = [] if r.bus else ["the bus session is not up"]
    if r.missing:
        why.append(f"not alive: {', '.join(r.missing)}")
    return "not ready: " + "; ".join(why or ["unknown"])
