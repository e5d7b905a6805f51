"""The numpy SDM warp matches OpenCV's perspective warp and hand-computed cases."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cade.shield.warp import GridWarper, homographies_from_offsets, warp_grids

CORNERS = np.array([[0, 0], [15, 0], [15, 15], [0, 15]], np.float32)


@pytest.fixture(scope="module")
def case() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    grids = rng.random((64, 16, 16)).astype(np.float32)
    offsets = rng.normal(0.0, 2.0, (64, 8))
    return grids, offsets


def test_homography_equals_get_perspective_transform(case) -> None:
    _, offsets = case
    h = homographies_from_offsets(offsets, 16, 16)
    for i, off in enumerate(offsets):
        ref = cv2.getPerspectiveTransform(CORNERS, (CORNERS + off.reshape(4, 2)).astype(np.float32))
        np.testing.assert_allclose(h[i], ref, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(("padding", "border"), [("fill", cv2.BORDER_CONSTANT),
                                                 ("border", cv2.BORDER_REPLICATE)])
def test_matches_cv2_warp_perspective(case, padding: str, border: int) -> None:
    grids, offsets = case
    out = warp_grids(grids, offsets, padding=padding)
    h = homographies_from_offsets(offsets, 16, 16)
    for i in range(len(grids)):
        ref = cv2.warpPerspective(grids[i], h[i], (16, 16), flags=cv2.INTER_LINEAR,
                                  borderMode=border, borderValue=0.5)
        np.testing.assert_allclose(out[i], ref, atol=1e-4)


def test_zero_offsets_are_identity(case) -> None:
    grids, _ = case
    np.testing.assert_allclose(warp_grids(grids, np.zeros((64, 8))), grids, atol=1e-6)


def test_integer_shift_moves_grid_and_fills_vacated_cells() -> None:
    g = np.arange(256, dtype=np.float32).reshape(1, 16, 16) / 255.0
    off = np.zeros((1, 8))
    off[0, 0::2] = 2.0  # every corner two cells right
    off[0, 1::2] = -1.0  # and one cell up
    out = warp_grids(g, off)[0]
    np.testing.assert_allclose(out[:15, 2:], g[0, 1:, :14], atol=1e-6)
    assert np.all(out[:, :2] == 0.5)
    assert np.all(out[15, :] == 0.5)
    border = warp_grids(g, off, padding="border")[0]
    np.testing.assert_allclose(border[:, 0], border[:, 2], atol=1e-6)  # clamped, not filled


def test_half_cell_shift_blends_edge_with_fill() -> None:
    g = np.ones((1, 16, 16), np.float32)
    off = np.zeros((1, 8))
    off[0, 0::2] = 0.5
    out = warp_grids(g, off)[0]
    np.testing.assert_allclose(out[:, 0], 0.75, atol=1e-6)  # half fill 0.5, half cell 1.0
    np.testing.assert_allclose(out[:, 1:], 1.0, atol=1e-6)


def test_flat_and_square_inputs_agree(case) -> None:
    grids, offsets = case
    flat = GridWarper()(grids.reshape(64, 256), offsets)
    assert flat.shape == (64, 256) and flat.dtype == np.float32
    np.testing.assert_array_equal(flat.reshape(64, 16, 16), warp_grids(grids, offsets))


def test_degenerate_corners_read_fill() -> None:
    off = np.zeros((1, 8))
    off[0, 2:4] = [-15.0, 0.0]  # corner 1 collapses onto corner 0
    out = warp_grids(np.ones((1, 16, 16), np.float32), off)
    assert np.all(np.isfinite(out))


def test_bad_padding_rejected() -> None:
    with pytest.raises(ValueError, match="padding must be one of"):
        GridWarper(padding="reflect")
