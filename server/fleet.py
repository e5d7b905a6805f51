"""The fleet page: every vehicle of a fleet (from the runtimes' liveliness tokens) and its status.

``GET /fleet`` serves ``static/fleet.html``, which polls ``GET /fleet.json`` every 250 ms
(:meth:`cade.runtime.fleet.FleetMonitor.snapshot`: one row per vehicle, state ``live``,
``stale`` or ``gone``), so a runtime that goes away shows as gone within a second.
:func:`fleet_router` adds both to an app (``create_app(..., fleet=monitor)`` puts them on the
runtime's dashboard); :func:`create_fleet_app` is the stand-alone page of ``cade-fleet status
--http``.
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

if TYPE_CHECKING:
    from cade.runtime.fleet import FleetMonitor

STATIC_DIR = Path(__file__).parent / "static"


def fleet_router(monitor: FleetMonitor) -> APIRouter:
    """``/fleet`` (the page) and ``/fleet.json`` (the rows) over ``monitor``."""
    router = APIRouter(tags=["fleet"])

    @router.get("/fleet", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC_DIR / "fleet.html", media_type="text/html",
                            headers={"Cache-Control": "no-store"})

    @router.get("/fleet.json", summary="Every vehicle of the fleet and its newest status")
    def fleet_json() -> dict[str, Any]:
        rows = monitor.snapshot()
        return {"t_wall": time.time(), "stale_after_s": monitor.stale_after_s,
                "live": sum(r["state"] == "live" for r in rows), "vehicles": rows}

    return router


def create_fleet_app(monitor: FleetMonitor) -> FastAPI:
    """The stand-alone fleet page (``/`` redirects to ``/fleet``)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.fleet = monitor
        yield

    app = FastAPI(title="cade fleet", lifespan=lifespan)

    @app.get("/", include_in_schema=False)
    def index() -> RedirectResponse:
        return RedirectResponse("/fleet")

    app.include_router(fleet_router(monitor))
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
