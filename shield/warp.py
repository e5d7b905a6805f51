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

Speed (the shield warps a batch of up to 20 grids per horizon step): the batches are small, so
the cost is the number of numpy calls, not arithmetic. The inverse map comes in closed form
(Heckbert's square -> quad homography and its adjugate, entries-first ``(3, 3, B)`` so each
entry is one vectorised operation) rather than a batched 8x8 solve; the cell scaling and the
padding shift are one constant 3x3 matrix; all source coordinates come from one 2-D matrix
product and are divided, clamped and floored as one ``(B, 2, HW)`` array; the four neighbours
are four 1-D ``take`` s of contiguous ``(B, HW)`` index arrays (one gather of ``(B, HW, 4)`` and a
strided blend measured 3x slower). Coordinates stay float64 (float32 saved nothing measurable
and would end the bit-identity with the previous implementation); values are float32.
"""

from __future__ import annotations

import numpy as np

PADDING_MODES = ("fill", "border")
_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])



def corners(height: int, width: int) -> np.ndarray:
    """The four reference corners ``(4, 2)`` in (x, y) order."""
    return np.array(
        [[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], dtype=np.float64
    )


def _square_to_quad(quads: np.ndarray) -> np.ndarray:
    """Homographies mapping the unit square (0,0),(1,0),(1,1),(0,1) onto ``quads`` ``(B, 4, 2)``,
    as ``(3, 3, B)`` (entries first: small batches cost numpy calls, not arithmetic).

    Heckbert's closed form (Fundamentals of Texture Mapping, 1989), with the x and y halves of
    each step computed together: ``d1 = q1 - q2``, ``d2 = q3 - q2``, ``d3 = q0 - q1 + q2 - q3``,
    ``g = (d3 x d2) / (d1 x d2)``, ``h = (d1 x d3) / (d1 x d2)`` (2-D cross products); columns
    ``q1 (1 + g) - q0``, ``q3 (1 + h) - q0``, ``q0``; bottom row ``(g, h, 1)``. Degenerate
    quads give non-finite entries.
    """
    q = quads.transpose(2, 1, 0)  # (xy, corner, B)
    q0, q1, q2, q3 = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    d1, d2 = q1 - q2, q3 - q2
    d3 = q0 - q1 - d2
    den = d1[0] * d2[1] - d1[1] * d2[0]
    g = (d3[0] * d2[1] - d3[1] * d2[0]) / den
    h = (d1[0] * d3[1] - d1[1] * d3[0]) / den
    m = np.empty((3, 3, quads.shape[0]))
    np.subtract(q1 * (1.0 + g), q0, out=m[:2, 0])
    np.subtract(q3 * (1.0 + h), q0, out=m[:2, 1])
    m[:2, 2] = q0
    m[2, 0], m[2, 1], m[2, 2] = g, h, 1.0
    return m


def _adjugate(m: np.ndarray) -> np.ndarray:
    """Adjugate of ``(3, 3, B)`` matrices (the inverse up to scale, enough for a homography):
    its columns are the cross products of the rows ``r1 x r2``, ``r2 x r0``, ``r0 x r1``."""
    u, v = m.take(_NEXT, axis=0), m.take(_PREV, axis=0)
    rows = u.take(_NEXT, axis=1) * v.take(_PREV, axis=1)
    rows -= u.take(_PREV, axis=1) * v.take(_NEXT, axis=1)
    return rows.transpose(1, 0, 2)


def homographies_from_offsets(offsets: np.ndarray, height: int, width: int) -> np.ndarray:
    """Forward homographies ``H`` (corners -> corners + offsets), ``(B, 8)`` -> ``(B, 3, 3)``,
    normalised to ``H[2, 2] = 1`` like ``cv2.getPerspectiveTransform``."""
    off = np.asarray(offsets, dtype=np.float64).reshape(-1, 4, 2)
    m = _square_to_quad(corners(height, width) + off).transpose(2, 0, 1)
    fwd = m @ np.diag([1.0 / (width - 1), 1.0 / (height - 1), 1.0])
    return fwd / fwd[:, 2:, 2:]


def inverse_homographies_from_offsets(offsets: np.ndarray, height: int, width: int) -> np.ndarray:
    """``H^-1`` up to scale (moved corners -> corners), ``(B, 8)`` -> ``(B, 3, 3)``."""
    off = np.asarray(offsets, dtype=np.float64).reshape(-1, 4, 2)
    adj = _adjugate(_square_to_quad(corners(height, width) + off)).transpose(2, 0, 1)
    return np.diag([width - 1.0, height - 1.0, 1.0]) @ adj


class GridWarper:
    """Warps batches of ``height x width`` grids; the pixel grid, the scaling/shift matrix and
    the neighbour offsets are computed once. Holds no per-call state (safe to share)."""

    def __init__(
        self, height: int = 16, width: int = 16, padding: str = "fill", fill_value: float = 0.5
    ) -> None:
        if padding not in PADDING_MODES:
            raise ValueError(f"padding must be one of {PADDING_MODES}, got {padding!r}")
        self.height, self.width = height, width
        self.padding, self.fill_value = padding, float(fill_value)
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
        self._dst = np.stack([xs.ravel(), ys.ravel(), np.ones(height * width)])  # (3, HW)
        pad = 1 if padding == "fill" else 0  # fill: sample the grid padded by one ring
        self._rows, self._cols = height + 2 * pad, width + 2 * pad
        # unit square -> cells, then the padding shift: source = left @ adj(m) @ (x, y, 1)
        self._left = np.array([[width - 1.0, 0.0, 0.0], [0.0, height - 1.0, 0.0], [0.0, 0.0, 1.0]])
        self._left[:2, :] += pad * self._left[2:, :]
        self._high = np.array([[self._cols - 1.0], [self._rows - 1.0]])  # clamp (x, y)
        self._high_cell = np.array([[self._cols - 2], [self._rows - 2]], dtype=np.intp)
        self._corners = corners(height, width)[None]  # (1, 4, 2)
        self._bases: dict[int, np.ndarray] = {}

    def __call__(self, grids: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Warp ``grids`` ``(B, H*W)`` (or ``(B, H, W)``) by ``offsets`` ``(B, 8)``.

        Returns float32 of the input's shape.
        """
        g = np.asarray(grids, dtype=np.float32)
        shape = g.shape
        b = shape[0]
        g = g.reshape(b, self.height, self.width)
        off = np.asarray(offsets, dtype=np.float64).reshape(b, 4, 2)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            adj = _adjugate(_square_to_quad(self._corners + off))  # (3, 3, B)
            inv = np.matmul(self._left, adj.transpose(2, 0, 1))  # (B, 3, 3)
            # (B*3, 3) @ (3, HW): one 2-D product for all source coordinates
            p = (inv.reshape(-1, 3) @ self._dst).reshape(b, 3, -1)
            sxy = p[:, :2] / p[:, 2:]  # (B, 2, HW), in (padded) grid cells
            total = float(sxy.sum())
            bad = None
            if total - total != 0.0:  # degenerate corners: those cells read the fill value
                bad = ~np.isfinite(sxy).all(axis=1)  # (B, HW)
                sxy[np.repeat(bad[:, None], 2, axis=1)] = 0.0
        if self.padding == "fill":
            src = np.full((b, self._rows, self._cols), self.fill_value, np.float32)
            src[:, 1:-1, 1:-1] = g
        else:
            src = g
        np.clip(sxy, 0.0, self._high, out=sxy)
        # sxy >= 0 here, so truncation is floor; the last row/column uses the cell before it
        cell = sxy.astype(np.intp)
        np.minimum(cell, self._high_cell, out=cell)
        frac = np.empty(sxy.shape, np.float32)
        np.subtract(sxy, cell, out=frac, casting="unsafe")
        fx, fy = frac[:, 0], frac[:, 1]
        i00 = cell[:, 1] * self._cols
        i00 += cell[:, 0]
        i00 += self._batch_base(b)
        flat = src.reshape(-1)
        v00, v01 = flat.take(i00), flat.take(i00 + 1)
        i00 += self._cols
        v10, v11 = flat.take(i00), flat.take(i00 + 1)
        top = v00 + (v01 - v00) * fx
        bottom = v10 + (v11 - v10) * fx
        out = top + (bottom - top) * fy
        if bad is not None and self.padding == "fill":
            out[bad] = self.fill_value
        return out.reshape(shape)

    def _batch_base(self, b: int) -> np.ndarray:
        """``(b, 1)`` flat offset of each grid in the stacked source."""
        base = self._bases.get(b)
        if base is None:
            base = (np.arange(b, dtype=np.intp) * (self._rows * self._cols))[:, None]
            self._bases[b] = base
        return base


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
