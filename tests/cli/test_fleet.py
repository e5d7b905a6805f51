"""cade-fleet: one-line errors and exit code 2 for bad input."""

from __future__ import annotations

import pytest

from cade.cli.fleet import main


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
