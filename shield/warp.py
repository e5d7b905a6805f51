"""Batched numpy homography warp of the patch grid from the SDM's four corner offsets.

This is the runtime twin of the training code's kornia warp
(``get_perspective_transform`` + ``warp_perspective(..., align_corners=True,
padding_mode="fill", fill_value=0.5)``):

* corners in (x=col, y=row) order ``[[0,0],[W-1,0],[W-1,H-1],[0,H-1]]``; ``offsets[B,8] =
  (dx0,dy0,...,dx3,dy3)`` in cells are added to them; ``H`` maps corners -> moved corners
  (``cv2.getPerspectiveTransform`` semantics);
* ``out(x, y)`` = bilinear sample of the input at ``H^-1 (x, y)``, pixel centres at integer
  coordinates (align-corners);
* ``"fill"``: every neighbour outside the grid reads ``fill_value``. This is what kornia's fill
  mode computes (zero-padded sample + fill x (1 - zero-padded sample of ones)) and what
  ``cv2.warpPerspective(..., BORDER_CONSTANT, borderValue=fill)`` does, so a sample point half a
  cell outside blends the edge cell with the fill. Implemented by padding the grid with one ring
  of ``fill_value`` and clamping sample coordinates into the padded grid.
* ``"border"``: coordinates are clamped into the grid (edge cells repeat; the public code's mode).

The inverse map comes in closed form (square -> quad homography and its adjugate), not from a
batched 8x8 solve: same transform, about half the time for the shield's batches of 20.
"""

from __future__ import annotations

import numpy as np

PADDING_MODES = ("fill", "border")


def corners(height: int, width: int) -> np.ndarray:
    """The four reference corners ``(4, 2)`` in (x, y) order."""
    return np.array(
        [[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], dtype=np.float64
    )


def _square_to_quad(quads: np.ndarray) -> np.ndarray:
    """Homographies mapping the unit square (0,0),(1,0),(1,1),(0,1) onto ``quads`` ``(B, 4, 2)``.

    Heckbert's closed form (Fundamentals of Texture Mapping, 1989): no linear solve, so a batch
    costs a few dozen vectorised operations instead of a batched 8x8 solve.
    """
    x0, x1, x2, x3 = (quads[:, i, 0] for i in range(4))
    y0, y1, y2, y3 = (quads[:, i, 1] for i in range(4))
    dx1, dx2, dx3 = x1 - x2, x3 - x2, x0 - x1 + x2 - x3
    dy1, dy2, dy3 = y1 - y2, y3 - y2, y0 - y1 + y2 - y3
    with np.errstate(divide="ignore", invalid="ignore"):
        den = dx1 * dy2 - dx2 * dy1
        g = (dx3 * dy2 - dx2 * dy3) / den
        h = (dx1 * dy3 - dx3 * dy1) / den
    m = np.empty((quads.shape[0], 3, 3))
    m[:, 0, 0], m[:, 0, 1], m[:, 0, 2] = x1 - x0 + g * x1, x3 - x0 + h * x3, x0
    m[:, 1, 0], m[:, 1, 1], m[:, 1, 2] = y1 - y0 + g * y1, y3 - y0 + h * y3, y0
    m[:, 2, 0], m[:, 2, 1], m[:, 2, 2] = g, h, 1.0
    return m


def _adjugate(m: np.ndarray) -> np.ndarray:
    """Adjugate of ``(B, 3, 3)`` matrices: the inverse up to scale (enough for a homography)."""
    a, b, c = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    d, e, f = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    g, h, i = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    adj = np.empty_like(m)
    adj[:, 0, 0], adj[:, 0, 1], adj[:, 0, 2] = e * i - f * h, c * h - b * i, b * f - c * e
    adj[:, 1, 0], adj[:, 1, 1], adj[:, 1, 2] = f * g - d * i, a * i - c * g, c * d - a * f
    adj[:, 2, 0], adj[:, 2, 1], adj[:, 2, 2] = d * h - e * g, b * g - a * h, a * e - b * d
    return adj


def homographies_from_offsets(offsets: np.ndarray, height: int, width: int) -> np.ndarray:
    """Forward homographies ``H`` (corners -> corners + offsets), ``(B, 8)`` -> ``(B, 3, 3)``,
    normalised to ``H[2, 2] = 1`` like ``cv2.getPerspectiveTransform``."""
    off = np.asarray(offsets, dtype=np.float64).reshape(-1, 4, 2)
    m = _square_to_quad(corners(height, width) + off)
    fwd = m @ np.diag([1.0 / (width - 1), 1.0 / (height - 1), 1.0])
    return fwd / fwd[:, 2:, 2:]


def inverse_homographies_from_offsets(offsets: np.ndarray, height: int, width: int) -> np.ndarray:
    """``H^-1`` up to scale (moved corners -> corners), ``(B, 8)`` -> ``(B, 3, 3)``."""
    off = np.asarray(offsets, dtype=np.float64).reshape(-1, 4, 2)
    adj = _adjugate(_square_to_quad(corners(height, width) + off))
    return np.diag([width - 1.0, height - 1.0, 1.0]) @ adj


class GridWarper:
    """Warps batches of ``height x width`` grids; precomputes the pixel grid once."""

    def __init__(
        self, height: int = 16, width: int = 16, padding: str = "fill", fill_value: float = 0.5
    ) -> None:
        if padding not in PADDING_MODES:
            raise ValueError(f"padding must be one of {PADDING_MODES}, got {padding!r}")
        self.height, self.width = height, width
        self.padding, self.fill_value = padding, float(fill_value)
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
        self._dst = np.stack([xs.ravel(), ys.ravel(), np.ones(height * width)])  # (3, HW)

    def __call__(self, grids: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Warp ``grids`` ``(B, H*W)`` (or ``(B, H, W)``) by ``offsets`` ``(B, 8)``.

        Returns float32 of the input's shape.
        """
        g = np.asarray(grids, dtype=np.float32)
        shape = g.shape
        b = shape[0]
        g = g.reshape(b, self.height, self.width)
        inv = inverse_homographies_from_offsets(offsets, self.height, self.width)
        p = inv @ self._dst  # (B, 3, HW): source coordinates of every destination cell
        with np.errstate(divide="ignore", invalid="ignore"):
            sx, sy = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
        bad = ~(np.isfinite(sx) & np.isfinite(sy))
        any_bad = bool(bad.any())  # degenerate corners: those cells read the fill value
        if any_bad:
            sx, sy = np.where(bad, 0.0, sx), np.where(bad, 0.0, sy)
        if self.padding == "fill":
            src = np.full((b, self.height + 2, self.width + 2), self.fill_value, np.float32)
            src[:, 1:-1, 1:-1] = g
            sx = np.clip(sx + 1.0, 0.0, self.width + 1.0)
            sy = np.clip(sy + 1.0, 0.0, self.height + 1.0)
        else:
            src = g
            sx = np.clip(sx, 0.0, self.width - 1.0)
            sy = np.clip(sy, 0.0, self.height - 1.0)
        rows, cols = src.shape[1:]
        # sx, sy >= 0 here, so truncation is floor; the last row/column uses the cell before it
        x0 = np.minimum(sx.astype(np.intp), cols - 2)
        y0 = np.minimum(sy.astype(np.intp), rows - 2)
        fx, fy = (sx - x0).astype(np.float32), (sy - y0).astype(np.float32)
        i00 = y0 * cols + x0 + (np.arange(b) * (rows * cols))[:, None]
        flat = src.ravel()
        v00, v01 = flat[i00], flat[i00 + 1]
        v10, v11 = flat[i00 + cols], flat[i00 + cols + 1]
        top = v00 + (v01 - v00) * fx
        bottom = v10 + (v11 - v10) * fx
        out = top + (bottom - top) * fy
        if any_bad and self.padding == "fill":
            out[bad] = self.fill_value
        return out.astype(np.float32).reshape(shape)


def warp_grids(
    grids: np.ndarray, offsets: np.ndarray, padding: str = "fill", fill_value: float = 0.5
) -> np.ndarray:
    """One-shot :class:`GridWarper` call for square or rectangular ``(B, H, W)`` grids."""
    g = np.asarray(grids)
    if g.ndim == 2:
        side = int(round(np.sqrt(g.shape[1])))
        if side * side != g.shape[1]:
            raise ValueError(f"flat grids must be square, got {g.shape[1]} cells")
        h = w = side
    elif g.ndim == 3:
        h, w = g.shape[1:]
    else:
        raise ValueError(f"grids must be (B, H*W) or (B, H, W), got shape {g.shape}")
    return GridWarper(h, w, padding, fill_value)(g, offsets)
