"""``--altitude-envelope``: the deployment's limits over the bundle's (or off), bad values exit 2
with one line, and the flag is on both the open-loop and the live command."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from cade.cli.common import ArgParser, ShieldOptions, add_shield_arguments, shield_params
from cade.cli.live import parser as live_parser
from cade.cli.options import from_namespace
from cade.cli.runtime import main
from cade.exit_codes import ExitCode
from cade.manifest import ShieldParams
from tests.runtime.media import write_video


def _bundle(envelope: tuple[float, float] | None) -> SimpleNamespace:
    """What :func:`shield_params` reads of a bundle: its manifest's shield section."""
    shield = ShieldParams(threshold=0.3, altitude_envelope_m=envelope)
    return SimpleNamespace(manifest=SimpleNamespace(shield=shield))


def _params(argv: list[str], envelope: tuple[float, float] | None) -> ShieldParams:
    p = ArgParser(prog="x")
    add_shield_arguments(p)
    return shield_params(from_namespace(ShieldOptions, p.parse_args(argv)),
                         _bundle(envelope))  # type: ignore[arg-type]


def test_the_flag_layers_over_the_bundle() -> None:
    assert _params([], (0.5, 15.0)).altitude_envelope_m == (0.5, 15.0)  # the bundle's
    assert _params([], None).envelope is None
    assert _params(["--altitude-envelope", "off"], (0.5, 15.0)).envelope is None
    got = _params(["--altitude-envelope", "2", "30"], (0.5, 15.0))
    assert got.altitude_envelope_m == (2.0, 30.0) and got.threshold == 0.3
    assert _params(["--altitude-envelope", "-1", "4.5"], None).envelope is not None


@pytest.mark.parametrize("words", [["3", "1"], ["1", "1"], ["1"], ["1", "2", "3"],
                                   ["off", "2"]])
def test_a_bad_envelope_is_one_line(words: list[str]) -> None:
    with pytest.raises(ValueError, match="--altitude-envelope") as e:
        _params(["--altitude-envelope", *words], None)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("words", [["x", "2"], ["nan", "2"], ["1", "inf"]])
def test_a_non_number_is_refused_by_the_parser(words: list[str]) -> None:
    p = ArgParser(prog="x")
    add_shield_arguments(p)
    with pytest.raises(SystemExit) as e:
        p.parse_args(["--altitude-envelope", *words])
    assert e.value.code == ExitCode.USAGE


def test_live_flight_takes_the_flag() -> None:
    ns = live_parser().parse_args(["--zenoh", "--mavsdk", "udpin://127.0.0.1:14540",
                                   "--altitude-envelope", "1", "20"])
    assert ns.altitude_envelope == ["1", "20"]


def test_open_loop_run_with_a_bad_envelope_exits_2(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    video = write_video(tmp_path / "clip.mp4", frames=2)
    code = main(["--video", str(video), "--out", str(tmp_path / "o"), "--quiet",
                 "--altitude-envelope", "5", "1"])
    err = capsys.readouterr().err
    assert code == ExitCode.USAGE and "--altitude-envelope" in err
    assert len([x for x in err.splitlines() if x.strip()]) == 1


def test_the_water_rule_flag_layers_over_the_bundle() -> None:
    water = {"frames": 8, "camera": {"pitch_deg": 30.0, "hfov_deg": 80.0, "vfov_deg": 60.0}}
    shield = ShieldParams(threshold=0.3, water_rule=water)
    bundle = SimpleNamespace(manifest=SimpleNamespace(shield=shield))

    def params(argv: list[str], b: SimpleNamespace = bundle) -> ShieldParams:
        p = ArgParser(prog="x")
        add_shield_arguments(p)
        return shield_params(from_namespace(ShieldOptions, p.parse_args(argv)),
                             b)  # type: ignore[arg-type]

    assert params([]).water_rule == shield.water_rule  # the bundle's
    assert params(["--water-rule", "off"]).water_rule is None
    got = params(["--water-rule", "3"]).water_rule
    assert got is not None and got.frames == 3 and got.camera.pitch_deg == 30.0  # its camera
    fresh = params(["--water-rule", "4"], _bundle(None)).water_rule  # none in the bundle
    assert fresh is not None and fresh.frames == 4 and fresh.camera.pitch_deg == 20.0
    for bad in ("0", "-2", "x", "1.5"):
        p = ArgParser(prog="x")
        add_shield_arguments(p)
        with pytest.raises(SystemExit) as e:
            p.parse_args(["--water-rule", bad])
        assert e.value.code == ExitCode.USAGE
    ns = live_parser().parse_args(["--zenoh", "--mavsdk", "udpin://127.0.0.1:14540",
                                   "--water-rule", "off"])
    assert ns.water_rule == "off"
