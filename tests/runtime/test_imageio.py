"""Bounded decoding: sizes from the header before decoding, limits on pixels, aspect, bytes;
the decompression bomb of issue 12 (finding 5) and fuzzed headers."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cade.runtime.imageio import (
    ImageError,
    ImageLimits,
    decode_image_bytes,
    read_header,
    read_image_file,
)
from cade.runtime.sources import ImageFolderSource, MaskFolderSource, SourceError, VideoSource
from tests.runtime.bombs import jpeg, jpeg_with_size, png_bomb
from tests.runtime.media import write_images, write_video

FUZZ = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])
"""Fuzz budget: a few hundred cases, ~1-2 s per test."""


@pytest.mark.parametrize("ext,fmt", [(".jpg", "jpeg"), (".png", "png"), (".bmp", "bmp")])
def test_header_of_every_format_matches_the_decoded_size(ext: str, fmt: str) -> None:
    img = np.random.default_rng(0).integers(0, 255, (37, 53, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(ext, img)
    assert ok
    h = read_header(buf.tobytes())
    assert (h.format, h.width, h.height) == (fmt, 53, 37)
    out = decode_image_bytes(buf.tobytes(), ImageLimits())
    assert out.shape[:2] == (37, 53)


def test_grey_png_and_progressive_jpeg_headers() -> None:
    ok, buf = cv2.imencode(".png", np.zeros((9, 11), np.uint8))
    assert ok and read_header(buf.tobytes()).channels == 1
    ok, buf = cv2.imencode(".jpg", np.zeros((20, 30, 3), np.uint8),
                           [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert ok
    h = read_header(buf.tobytes())
    assert (h.width, h.height, h.channels) == (30, 20, 3)


@pytest.mark.parametrize("data,message", [
    (b"", "not a JPEG, PNG or BMP"),
    (b"GIF89a\x01\x00\x01\x00", "not a JPEG, PNG or BMP"),
    (b"\xff\xd8\xff\xe0\x00\x10JFIF", "without a frame header"),
    (b"\xff\xd8\xff\xda\x00\x08", "before its scan data"),
    (b"\x89PNG\r\n\x1a\n\x00\x00", "truncated"),
    (b"BM" + b"\x00" * 10, "truncated"),
])
def test_bad_headers_are_refused(data: bytes, message: str) -> None:
    with pytest.raises(ImageError, match=message):
        read_header(data)


def test_limits_refuse_before_decoding() -> None:
    lim = ImageLimits(max_pixels=100 * 100, max_aspect=4, max_bytes=10_000)
    with pytest.raises(ImageError, match="over the limit of 10000 pixels"):
        decode_image_bytes(jpeg_with_size(12000, 12000), lim)
    with pytest.raises(ImageError, match="aspect ratio over 4:1"):
        decode_image_bytes(png_bomb(50, 5), lim)
    with pytest.raises(ImageError, match="over the limit of 10000 bytes"):
        decode_image_bytes(b"\xff\xd8\xff" + b"\x00" * 10_000, lim)
    with pytest.raises(ImageError, match="is a PNG, expected JPEG"):
        decode_image_bytes(png_bomb(8, 8), lim, expect_format="jpeg")
    with pytest.raises(ImageError, match="JPEG of 16x16, expected 8x8"):
        decode_image_bytes(jpeg(16, 16), lim, expect_size=(8, 8))
    # the decoder allocates what the header says, never more: a JPEG claiming 40x40 whose
    # data is for 16x16 decodes (padded) to 40x40
    assert decode_image_bytes(jpeg_with_size(40, 40), lim).shape == (40, 40, 3)
    for bad in (dict(max_pixels=0), dict(max_aspect=0.5), dict(max_bytes=True),
                dict(max_aspect=float("nan"))):
        with pytest.raises(ValueError):
            ImageLimits(**bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("width,height", [(20000, 1), (1, 20000)])
def test_decompression_bomb_in_an_image_folder_is_refused(tmp_path: Path, width: int,
                                                          height: int) -> None:
    """Issue 12 finding 5: a 1x20000 PNG of a few hundred bytes drove an open-loop run to
    15 GB (every picture of it at a fixed panel height is millions of pixels wide). The source
    now refuses it from the header, with a one-line error naming the file."""
    folder = tmp_path / "imgs"
    folder.mkdir()
    (folder / "a.png").write_bytes(png_bomb(width, height))
    assert (folder / "a.png").stat().st_size < 400
    with pytest.raises(SourceError, match=r"a\.png: image of .* aspect ratio over 16:1"):
        list(ImageFolderSource(folder))


def test_pixel_bomb_refused_in_folders_and_by_the_file_reader(tmp_path: Path) -> None:
    folder = tmp_path / "imgs"
    folder.mkdir()
    (folder / "big.png").write_bytes(png_bomb(30000, 30000, rows=1))  # 2.7 GB if decoded
    with pytest.raises(SourceError, match="900000000 pixels is over the limit"):
        list(MaskFolderSource(folder))
    with pytest.raises(ImageError, match="big.png: image of 30000x30000"):
        read_image_file(folder / "big.png", ImageLimits())
    with pytest.raises(ImageError, match="over the limit of 100 bytes"):
        read_image_file(folder / "big.png", ImageLimits(max_bytes=100))


def test_configurable_pixel_limit_for_folders_and_videos(tmp_path: Path) -> None:
    imgs = write_images(tmp_path / "imgs", frames=2, width=96, height=64)
    assert len(list(ImageFolderSource(imgs, limits=ImageLimits(max_pixels=96 * 64)))) == 2
    with pytest.raises(SourceError, match="6144 pixels is over the limit of 6143"):
        list(ImageFolderSource(imgs, limits=ImageLimits(max_pixels=96 * 64 - 1)))
    video = write_video(tmp_path / "v.avi", frames=2, fourcc="MJPG")
    with pytest.raises(SourceError, match="video frame of 160x120 = 19200 pixels"):
        VideoSource(video, limits=ImageLimits(max_pixels=10_000))
    assert VideoSource(video, limits=ImageLimits(max_pixels=19_200)).width == 160


def test_non_image_with_an_image_suffix_is_refused(tmp_path: Path) -> None:
    folder = tmp_path / "imgs"
    folder.mkdir()
    ok, buf = cv2.imencode(".tiff", np.zeros((8, 8, 3), np.uint8))
    assert ok
    (folder / "x.png").write_bytes(buf.tobytes())  # OpenCV would decode it; we do not
    with pytest.raises(SourceError, match="x.png: not a JPEG, PNG or BMP"):
        list(ImageFolderSource(folder))


# --- fuzzing: any bytes give a header within reason or ImageError, never anything else -------

_LIMITS = ImageLimits(max_pixels=64 * 64, max_aspect=16, max_bytes=64 * 1024)
_SEED_IMAGES = [jpeg(24, 16), cv2.imencode(".png", np.zeros((16, 24, 3), np.uint8))[1].tobytes(),
                cv2.imencode(".bmp", np.zeros((16, 24, 3), np.uint8))[1].tobytes()]


def _check_decode(data: bytes) -> None:
    try:
        img = decode_image_bytes(data, _LIMITS)
    except ImageError:
        return
    h, w = img.shape[:2]
    assert h * w <= _LIMITS.max_pixels and max(h, w) <= 16 * min(h, w)


@FUZZ
@given(st.binary(max_size=512))
def test_fuzz_random_bytes(data: bytes) -> None:
    _check_decode(data)


@FUZZ
@given(st.sampled_from(_SEED_IMAGES), st.lists(
    st.tuples(st.integers(0, 4095), st.integers(0, 255)), min_size=1, max_size=8),
    st.integers(0, 4096))
def test_fuzz_mutated_images(seed: bytes, edits: list[tuple[int, int]], cut: int) -> None:
    """Real JPEG/PNG/BMP files with bytes overwritten (headers included) and truncated."""
    data = bytearray(seed)
    for pos, value in edits:
        data[pos % len(data)] = value
    _check_decode(bytes(data[:max(1, len(data) - cut)]))


@FUZZ
@given(st.integers(0, 65535), st.integers(0, 65535), st.sampled_from(["jpeg", "png"]))
def test_fuzz_claimed_sizes(width: int, height: int, fmt: str) -> None:
    """Any size a header can claim is checked before decoding (no allocation of it)."""
    data = jpeg_with_size(width, height) if fmt == "jpeg" else png_bomb(max(width, 1),
                                                                        max(height, 1), rows=0)
    _check_decode(data)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.runtime.bundle_factory import make_bundle

    return make_bundle(tmp_path_factory.mktemp("b") / "bundle")


@pytest.mark.parametrize("good_frames", [0, 3])
def test_open_loop_run_on_a_bomb_is_one_line_exit_2_and_lists_only_written_outputs(
        tmp_path: Path, capsys, bundle: Path, good_frames: int) -> None:
    """Finding 5 end to end (real ``cade-runtime`` entry point): the bomb stops the run with
    exit 2 and one line naming the file; ``summary.json`` lists only outputs that exist."""
    from cade.cli.runtime import main
    from cade.exit_codes import ExitCode

    folder = write_images(tmp_path / "imgs", frames=good_frames) if good_frames else \
        tmp_path / "imgs"
    folder.mkdir(exist_ok=True)
    (folder / "z_bomb.png").write_bytes(png_bomb(20000, 1))
    out = tmp_path / "out"
    code = main(["--images", str(folder), "--bundle", str(bundle),
                 "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == ExitCode.USAGE
    assert err == ["cade-runtime: error: " + str(folder / "z_bomb.png") + ": image of 20000x1 "
                   "pixels has an aspect ratio over 16:1"]
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == good_frames
    for key, name in (("annotated_video", "annotated.mp4"),
                      ("contact_sheet", "contact_sheet.png")):
        listed = s["outputs"][key]
        assert (listed is not None) == (out / name).exists() == (good_frames > 0), key
