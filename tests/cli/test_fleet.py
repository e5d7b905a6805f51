"""cade-fleet: one-line errors and exit code 2 for bad input; the router and the status page
as processes."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import httpx
import pytest

from cade.cli.fleet import main
from cade.runtime import zenoh_io as z


@pytest.mark.parametrize(("argv", "message"), [
    (["router"], "at least one listen endpoint"),
    (["router", "--listen", "127.0.0.1:7447"], "must look like tcp/127.0.0.1:7447"),
    (["status", "--zenoh-mode", "client"], "client mode needs a router"),
    (["status", "--connect", "tcp/127.0.0.1:1", "--http", "nope"], "--http needs HOST:PORT"),
])
def test_bad_input_is_one_line_and_exit_2(argv: list[str], message: str,
                                          capsys: pytest.CaptureFixture) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cade-fleet: error:") and message in err and "\n" not in err


def test_bad_flag_exits_2(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as e:
        main(["status", "--watch", "0"])
    assert e.value.code == 2


def _wait_http(url: str, proc: subprocess.Popen, timeout_s: float = 30.0) -> httpx.Response:
    deadline = time.monotonic() + timeout_s
    while True:
        assert proc.poll() is None, proc.communicate()[1]
        try:
            return httpx.get(url, timeout=2)
        except httpx.TransportError:
            assert time.monotonic() < deadline, f"{url} never answered"
            time.sleep(0.2)


def test_router_and_status_page_processes_stop_on_sigint() -> None:
    """`cade-fleet router` and `cade-fleet status --http` as processes: the page answers with
    the vehicle a runtime declares through the router; both exit 130 on SIGINT."""
    ep = f"tcp/127.0.0.1:{z.free_tcp_port()}"
    port = z.free_tcp_port()
    cmd = [sys.executable, "-m", "cade.cli.fleet"]
    router = subprocess.Popen([*cmd, "router", "--listen", ep], stderr=subprocess.PIPE, text=True)
    page = None
    settings = z.ZenohSettings(mode="client", connect=(ep,), vehicle="uav7")
    session = None
    try:
        deadline = time.monotonic() + 30
        while session is None:
            try:
                session = z.open_session(settings)
            except ValueError:  # the router is still starting
                assert time.monotonic() < deadline and router.poll() is None
                time.sleep(0.2)
        pub = z.DecisionPublisher(session, settings)
        # (a client refuses to start without its router: exit 2, one line)
        page = subprocess.Popen([*cmd, "status", "--zenoh-mode", "client", "--connect", ep,
                                 "--http", f"127.0.0.1:{port}", "--wait", "0.1"],
                                stderr=subprocess.PIPE, text=True)
        url = f"http://127.0.0.1:{port}/fleet.json"
        _wait_http(url, page)
        deadline = time.monotonic() + 10
        while [r["vehicle"] for r in httpx.get(url, timeout=2).json()["vehicles"]] != ["uav7"]:
            assert time.monotonic() < deadline, httpx.get(url, timeout=2).json()
            time.sleep(0.1)
        pub.close()
    finally:
        if session is not None:
            session.close()
        for proc in (page, router):
            if proc is not None:
                proc.send_signal(signal.SIGINT)
    assert page is not None and page.wait(timeout=20) == 130
    assert router.wait(timeout=20) == 130
    assert "listening on " + ep in router.communicate()[1]
