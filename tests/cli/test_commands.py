"""``cade-runtime`` sub-commands, their short forms, flags from options dataclasses, logging."""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from cade.cli.common import ArgParser, ServerOptions
from cade.cli.options import add_options, field_docs, opt, parse
from cade.cli.runtime import COMMANDS, VideoOptions, implied_command, main, video_parser
from cade.runtime.record import read_records


@dataclass
class Example:
    """An options type."""

    target: Path = field(default=Path("."), metadata=opt(positional=True))
    """where to go"""
    speed: Literal["slow", "fast"] = "slow"
    """how fast"""
    count: int | None = field(default=None, metadata=opt(metavar="N"))
    """how many times,
    at most"""
    verbose: bool = False
    """say more"""
    tag: list[str] = field(default_factory=list)
    """labels (repeatable)"""


def test_flags_come_from_the_dataclass_and_its_docstrings(capsys) -> None:
    assert field_docs(Example) == {"target": "where to go", "speed": "how fast",
                                   "count": "how many times, at most", "verbose": "say more",
                                   "tag": "labels (repeatable)"}
    p = ArgParser(prog="x")
    add_options(p, Example)
    o = parse(Example, p, ["there", "--speed", "fast", "--count", "3", "--verbose",
                           "--tag", "a", "--tag", "b"])
    assert o == Example(Path("there"), "fast", 3, True, ["a", "b"])
    assert parse(Example, p, ["here"]) == Example(Path("here"))
    with pytest.raises(SystemExit) as e:
        parse(Example, p, ["here", "--speed", "warp"])
    assert e.value.code == 2
    p.print_help()
    text = " ".join(capsys.readouterr().out.split())
    assert "--count N how many times, at most" in text and "--speed {slow,fast}" in text


def test_every_video_flag_has_help() -> None:
    p = video_parser()
    missing = [a.dest for a in p._actions if a.dest != "help" and not a.help]
    assert not missing


def test_server_options_parse_the_token_file(tmp_path: Path) -> None:
    p = argparse.ArgumentParser()
    add_options(p, ServerOptions)
    ns = p.parse_args(["--control-token-file", str(tmp_path / "t"), "--http", ":0"])
    assert ns.control_token_file == tmp_path / "t" and ns.http == ":0"


@pytest.mark.parametrize(("argv", "command"), [
    (["--video", "x.mp4"], "video"), (["--masks", "d", "--fps", "2"], "video"), ([], "video"),
    (["--zenoh", "--mavsdk", "udpin://127.0.0.1:1"], "live"),
    (["--bundle", "b", "--mavsdk", "udpin://127.0.0.1:1"], "live"),
    (["--zenoh", "cfg.json5", "--rate", "10"], "live"),
])
def test_short_forms_imply_their_command(argv: list[str], command: str) -> None:
    assert implied_command(argv) == command


def test_sub_command_and_short_form_give_the_same_run(small_bundle: Path, clip: Path,
                                                      tmp_path: Path) -> None:
    for name, argv in (("short", []), ("sub", ["video"])):
        assert main([*argv, "--video", str(clip), "--bundle", str(small_bundle), "--out",
                     str(tmp_path / name), "--quiet", "--no-video-out"]) == 0
    keep = ("frame", "obs", "action", "policy", "shield", "waypoint")
    a, b = ([{k: r[k] for k in keep} for r in read_records(tmp_path / n / "decisions.jsonl")]
            for n in ("short", "sub"))
    assert a == b and len(a) == 12


def test_usage_lists_the_commands(capsys) -> None:
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in ("video", "live", "check", "replay", "report"):
        assert name in COMMANDS and f"  {name}" in out


def test_log_level_info_prints_one_line_per_event(small_bundle: Path, clip: Path, tmp_path: Path,
                                                  capsys) -> None:
    base = ["--video", str(clip), "--bundle", str(small_bundle), "--out", str(tmp_path / "o"),
            "--quiet", "--no-video-out"]
    assert main([*base, "--log-level", "info", "--log-json"]) == 0
    err = capsys.readouterr().err
    events = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    assert any(e["logger"] == "cade.runtime" and "decisions" in e["msg"] for e in events)
    assert all(e["level"] == "info" for e in events)
    assert main([*base, "--log-level", "info"]) == 0
    lines = [x for x in capsys.readouterr().err.splitlines() if " cade.runtime: " in x]
    assert len(lines) == 2 and all(" INFO " in x for x in lines)
    assert main(base) == 0
    assert "cade.runtime" not in capsys.readouterr().err  # default level: warning


def test_video_options_default_is_the_parser_default() -> None:
    o = parse(VideoOptions, video_parser(), ["--video", "x.mp4"])
    assert o == VideoOptions(video=Path("x.mp4"))
