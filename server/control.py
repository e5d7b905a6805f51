"""Operator control endpoints: ``POST /control/hold``, ``/control/land``, ``/control/resume``.

Anything that changes the flight needs ``Authorization: Bearer <token>``:

* no token configured -> the endpoints are disabled: 403 with the reason;
* a missing, malformed or wrong token -> 401 (``WWW-Authenticate: Bearer``); the comparison is
  constant-time (:func:`hmac.compare_digest`);
* a valid token while no live loop accepts requests (an open-loop video run, or after landing)
  -> 409 with the reason;
* otherwise the request is queued on the runtime state (:meth:`RuntimeState.request_control`)
  and answered 202 with its id: the live loop takes it on its next tick and acts on it (hold at
  the current position, land, or resume the policy after a hold). ``GET /control`` (no token)
  says whether control is enabled and lists the recent requests.

The token comes from ``--control-token-file FILE`` (first line, whitespace stripped) or, when
no file is given, the ``CADE_CONTROL_TOKEN`` environment variable (:func:`resolve_token`).
Tokens shorter than :data:`MIN_TOKEN_CHARS` are refused: a guessable token is no protection.
"""

from __future__ import annotations

import hmac
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from cade.runtime.state import CONTROL_COMMANDS, RuntimeState

TOKEN_ENV = "CADE_CONTROL_TOKEN"
"""Environment variable holding the control token."""
MIN_TOKEN_CHARS = 16
"""Shortest accepted token."""


def load_token_file(path: Path) -> str:
    """The token in ``path`` (first line, stripped); ``ValueError`` naming the problem."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ValueError(f"--control-token-file {path}: cannot read: {e.strerror or e}") from None
    lines = text.strip().splitlines()
    return check_token(lines[0].strip() if lines else "", f"--control-token-file {path}")


def check_token(token: str, where: str) -> str:
    if not token:
        raise ValueError(f"{where}: the control token is empty")
    if len(token) < MIN_TOKEN_CHARS:
        raise ValueError(f"{where}: the control token is shorter than {MIN_TOKEN_CHARS} "
                         "characters")
    return token


def resolve_token(token_file: Path | None = None,
                  environ: Mapping[str, str] | None = None) -> str | None:
    """The configured token: the file when given, else ``$CADE_CONTROL_TOKEN``, else None
    (control disabled)."""
    if token_file is not None:
        return load_token_file(token_file)
    env = os.environ if environ is None else environ
    value = env.get(TOKEN_ENV)
    return None if value is None else check_token(value.strip(), f"${TOKEN_ENV}")


def _error(status: int, reason: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"detail": reason}, status_code=status, headers=headers)


def _authorised(request: Request, token: str) -> bool:
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not given:
        return False
    return hmac.compare_digest(given.strip().encode("utf-8"), token.encode("utf-8"))


def control_router(state: RuntimeState, token: str | None) -> APIRouter:
    router = APIRouter(prefix="/control", tags=["control"])

    @router.get("")
    def control_info() -> dict[str, Any]:
        return {"enabled": token is not None, "commands": list(CONTROL_COMMANDS),
                **state.control_status()}

    def handle(command: str, request: Request) -> JSONResponse:
        if token is None:
            return _error(403, f"control is disabled: no token configured (start the runtime "
                          f"with --control-token-file FILE or ${TOKEN_ENV})")
        if not _authorised(request, token):
            return _error(401, "missing or wrong bearer token (Authorization: Bearer <token>)",
                          {"WWW-Authenticate": "Bearer"})
        try:
            req = state.request_control(command, origin=request.client.host
                                        if request.client else "http")
        except RuntimeError as e:
            return _error(409, str(e))
        return JSONResponse(req, status_code=202)

    def endpoint_for(command: str) -> Any:
        def endpoint(request: Request) -> JSONResponse:
            return handle(command, request)

        return endpoint

    for command in CONTROL_COMMANDS:
        router.add_api_route(f"/{command}", endpoint_for(command), methods=["POST"],
                             name=f"control_{command}",
                             summary=f"Request {command} (bearer token)")
    return router
