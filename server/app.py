"""FastAPI app over the shared :class:`cade.runtime.state.RuntimeState`.

``/healthz`` (the process is alive), ``/readyz`` (503 until models are loaded and a fresh frame
has been processed), ``/status`` (JSON), ``/metrics`` (Prometheus text), the dashboard at ``/``
with its image endpoints (``cade.server.dashboard``), and the operator endpoints ``POST
/control/{hold,land,resume}`` behind a bearer token (``cade.server.control``; disabled without a
token). A live runtime also serves the fleet page ``/fleet`` (``cade.server.fleet``).
:func:`start_server` runs uvicorn in a background thread, bound to 127.0.0.1 by
default; port 0 picks a free port.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

import uvicorn
from fastapi import FastAPI, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from cade.runtime.state import RuntimeState
from cade.server.control import control_router
from cade.server.dashboard import WorldMap, install_dashboard
from cade.server.fleet import fleet_router

if TYPE_CHECKING:  # zenoh is imported only where a fleet is watched
    from cade.runtime.fleet import FleetMonitor

log = logging.getLogger("cade.server")
DEFAULT_HOST = "127.0.0.1"


def create_app(state: RuntimeState, control_token: str | None = None,
               world_map: WorldMap | None = None, fleet: FleetMonitor | None = None) -> FastAPI:
    """The app; ``control_token`` enables ``/control/*`` (see ``control.resolve_token``),
    ``world_map`` draws the dashboard map on that world, ``fleet`` adds the fleet page."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.runtime = state
        log.info("cade server up")
        yield
        log.info("cade server down")

    # no /docs, /redoc or /openapi.json: the interactive docs load their scripts from a CDN,
    # and a vehicle's status server serves nothing it does not need
    app = FastAPI(title="cade runtime", lifespan=lifespan, docs_url=None, redoc_url=None,
                  openapi_url=None)

    @app.api_route("/healthz", methods=["GET", "HEAD"])
    def healthz() -> dict[str, object]:
        return {"alive": True, "uptime_s": time.time() - state.started}

    @app.api_route("/readyz", methods=["GET", "HEAD"])
    def readyz() -> JSONResponse:
        ok, checks = state.ready()
        return JSONResponse({"ready": ok, "checks": checks}, status_code=200 if ok else 503)

    @app.get("/status")
    def status() -> dict[str, object]:
        return state.status()

    @app.get("/metrics")
    def metrics() -> Response:
        return Response(generate_latest(state.registry), media_type=CONTENT_TYPE_LATEST)

    app.include_router(control_router(state, control_token))
    install_dashboard(app, state, world_map)
    if fleet is not None:
        app.include_router(fleet_router(fleet))
    return app


def parse_bind(text: str) -> tuple[str, int]:
    """``"127.0.0.1:8080"`` -> ``("127.0.0.1", 8080)``; ``":0"`` binds the default host."""
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--http needs HOST:PORT (e.g. 127.0.0.1:8080), got {text!r}")
    return host or DEFAULT_HOST, int(port)


@dataclass
class ServerHandle:
    server: uvicorn.Server
    thread: threading.Thread
    host: str
    port: int

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=5.0)


def start_server(state: RuntimeState, host: str = DEFAULT_HOST, port: int = 0,
                 timeout_s: float = 10.0, control_token: str | None = None,
                 world_map: WorldMap | None = None,
                 fleet: FleetMonitor | None = None) -> ServerHandle:
    """Serve ``create_app(state, control_token, world_map, fleet)`` from a daemon thread;
    returns once the socket is bound. The socket is bound here first, so a port in use is one
    ``OSError`` line (``address already in use``) and uvicorn logs nothing of its own."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    try:
        sock = socket.create_server((host, port), family=family)
    except OSError as e:
        reason = os.strerror(e.errno) if e.errno else str(e)
        raise OSError(f"cannot listen on {host}:{port}: {reason.lower()}") from None
    app = create_app(state, control_token, world_map, fleet)
    config = uvicorn.Config(app, host=host, port=port, log_level="warning",
                            access_log=False, lifespan="on")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="http",
                              daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            raise RuntimeError(f"HTTP server could not bind {host}:{port}")
        time.sleep(0.01)
    bound = server.servers[0].sockets[0].getsockname()[1]
    return ServerHandle(server, thread, host, int(bound))
