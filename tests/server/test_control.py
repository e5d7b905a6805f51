"""``POST /control/{hold,land,resume}``: bearer token, disabled without one, queued requests."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from cade.cli.runtime import main as cli_main
from cade.runtime.state import RuntimeState
from cade.server import control
from cade.server.app import create_app
from cade.server.control import TOKEN_ENV, resolve_token

TOKEN = "s3cret-token-0123456789"


def _auth(token: str = TOKEN) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def test_no_token_configured_disables_control() -> None:
    state = RuntimeState()
    state.accept_control(True)
    with TestClient(create_app(state)) as c:
        for command in ("hold", "land", "resume"):
            r = c.post(f"/control/{command}", headers=_auth())
            assert r.status_code == 403
            assert "control is disabled" in r.json()["detail"]
            assert "--control-token-file" in r.json()["detail"]
        assert c.get("/control").json()["enabled"] is False
    assert state.take_control_requests() == []


@pytest.mark.parametrize("headers", [
    {}, {"Authorization": "Bearer"}, {"Authorization": "Bearer wrong-token-0123456789"},
    {"Authorization": f"Basic {TOKEN}"}, {"Authorization": TOKEN},
    {"Authorization": f"Bearer {TOKEN}x"},
])
def test_missing_or_wrong_token_is_401(headers: dict[str, str]) -> None:
    state = RuntimeState()
    state.accept_control(True)
    with TestClient(create_app(state, control_token=TOKEN)) as c:
        r = c.post("/control/land", headers=headers)
    assert r.status_code == 401
    assert r.headers["www-authenticate"] == "Bearer"
    assert "bearer token" in r.json()["detail"]
    assert state.take_control_requests() == []


def test_valid_token_without_a_vehicle_is_409() -> None:
    state = RuntimeState()
    state.set_source({"kind": "video"}, "open-loop")
    with TestClient(create_app(state, control_token=TOKEN)) as c:
        r = c.post("/control/hold", headers=_auth())
    assert r.status_code == 409
    assert "no vehicle under control" in r.json()["detail"] and "open-loop" in r.json()["detail"]


def test_requests_are_queued_in_order_for_the_live_loop() -> None:
    state = RuntimeState()
    state.accept_control(True)
    with TestClient(create_app(state, control_token=TOKEN)) as c:
        r1 = c.post("/control/hold", headers=_auth())
        r2 = c.post("/control/land", headers={"authorization": f"bearer {TOKEN}"})
        assert r1.status_code == 202 and r2.status_code == 202
        assert r1.json()["command"] == "hold" and r1.json()["status"] == "pending"
        assert r2.json()["id"] == r1.json()["id"] + 1
        info = c.get("/control").json()
        assert info["enabled"] and info["accepting"] and info["pending"] == 2
        taken = state.take_control_requests()
        assert [t["command"] for t in taken] == ["hold", "land"]
        assert state.take_control_requests() == []
        s = c.get("/status").json()["control"]
        assert s["pending"] == 0 and [q["status"] for q in s["requests"]] == ["taken", "taken"]
        assert c.post("/control/resume", headers=_auth()).status_code == 202
        assert [t["command"] for t in state.take_control_requests()] == ["resume"]


def test_only_post_and_known_commands() -> None:
    state = RuntimeState()
    state.accept_control(True)
    with TestClient(create_app(state, control_token=TOKEN)) as c:
        assert c.get("/control/hold").status_code == 405
        assert c.post("/control/takeoff", headers=_auth()).status_code == 404
    with pytest.raises(ValueError, match="unknown control command"):
        state.request_control("takeoff")


def test_token_is_compared_in_constant_time(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[bytes, bytes]] = []
    real = control.hmac.compare_digest

    def spy(a: bytes, b: bytes) -> bool:
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(control.hmac, "compare_digest", spy)
    state = RuntimeState()
    state.accept_control(True)
    with TestClient(create_app(state, control_token=TOKEN)) as c:
        c.post("/control/hold", headers=_auth("nope-nope-nope-nope"))
    assert calls == [(b"nope-nope-nope-nope", TOKEN.encode())]


def test_resolve_token_file_env_and_errors(tmp_path: Path) -> None:
    f = tmp_path / "token"
    f.write_text(f"  {TOKEN}  \nsecond line ignored\n")
    assert resolve_token(f, environ={}) == TOKEN
    assert resolve_token(None, environ={TOKEN_ENV: f" {TOKEN}\n"}) == TOKEN
    assert resolve_token(f, environ={TOKEN_ENV: "other-token-0123456789"}) == TOKEN  # file wins
    assert resolve_token(None, environ={}) is None
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ValueError, match="empty"):
        resolve_token(tmp_path / "empty", environ={})
    (tmp_path / "short").write_text("abc")
    with pytest.raises(ValueError, match="shorter than 16"):
        resolve_token(tmp_path / "short", environ={})
    with pytest.raises(ValueError, match="cannot read"):
        resolve_token(tmp_path / "missing", environ={})
    with pytest.raises(ValueError, match=TOKEN_ENV):
        resolve_token(None, environ={TOKEN_ENV: ""})


def test_cli_rejects_a_bad_token_file_in_one_line(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "short").write_text("abc")
    code = cli_main(["--masks", str(tmp_path), "--http", "127.0.0.1:0",
                     "--control-token-file", str(tmp_path / "short")])
    err = capsys.readouterr().err
    assert code == 2 and "shorter than 16" in err and len(err.strip().splitlines()) == 1


def test_outcome_of_a_taken_request_is_shown_with_who_and_when() -> None:
    state = RuntimeState()
    state.accept_control(True)
    with TestClient(create_app(state, control_token=TOKEN)) as c:
        r = c.post("/control/resume", headers=_auth())
        assert r.json()["who"] == "operator"
        (taken,) = state.take_control_requests()
        state.resolve_control(taken["id"], "refused", "watchdog fault active: frame_stale")
        (req,) = c.get("/control").json()["requests"]
        assert (req["who"], req["command"], req["status"]) == ("operator", "resume", "refused")
        assert req["detail"] == "watchdog fault active: frame_stale"
        assert req["t_wall"] <= req["t_done"]
        assert c.get("/status").json()["control"]["requests"] == [req]
