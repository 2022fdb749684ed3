"""Sub-pixel marker corners from straight-line fits to the four edges of the black square.

cv2.aruco's corners sit 0.3-0.6 px inside the true edge (DESIGN.md section 5), which makes the pose's range
biased (a 10 cm marker at 3 m reads ~0.1 m too far). Refining each corner locally (``CORNER_REFINE_SUBPIX``)
helps only partly. Here, as in AprilTag's edge refinement, each of the four edges is located along many
short profiles across it and a line is fitted through the edge points; the corners are the intersections
of adjacent lines. Every profile uses the whole edge, so noise averages out, and no corner-shaped window
is needed.

The edge position on a profile is found from the *area* under it, not from a threshold crossing: for a
step from the dark level ``I_d`` (inside) to the bright level ``I_b`` (outside) smoothed by any PSF, or by
the pixel's own area integration, ``s_edge = s_in + ∫ (I_b - I(s)) / (I_b - I_d) ds`` exactly. (A
threshold crossing on bilinearly interpolated pixels is biased by up to 0.1 px with the pixel phase,
which at 20 px per side is a 1 % range error.) The levels are medians over all profiles of the edge, so
they do not carry one profile's noise.

With lens distortion the edge points are undistorted before the line fit (edges are straight only in the
pinhole image), and the returned corners are ideal (undistorted) pixel coordinates.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
UInt8Array = npt.NDArray[np.uint8]

#: Maps (N, 2) distorted pixel coordinates to (N, 2) ideal (undistorted) pixel coordinates.
Undistort = Callable[[FloatArray], FloatArray]

#: Spacing of the samples on a profile across an edge, px.
_PROFILE_STEP_PX = 0.5
#: The refined corners may move at most this far from the detector's (px, or this fraction of a cell).
_MAX_SHIFT_PX = 2.5
_MAX_SHIFT_CELLS = 0.35
#: Two passes: the second re-centres each profile on the edge point found by the first.
_PASSES = 2


def bilinear(image: UInt8Array, xy: FloatArray) -> FloatArray:
    """Return the image sampled at (..., 2) pixel coordinates (x, y) by bilinear interpolation.

    Coordinates are clamped to the image; pixel centres are at integer coordinates (OpenCV's convention).
    """
    h, w = image.shape
    x = np.clip(xy[..., 0], 0.0, w - 1.000001)
    y = np.clip(xy[..., 1], 0.0, h - 1.000001)
    x0 = np.floor(x).astype(np.intp)
    y0 = np.floor(y).astype(np.intp)
    fx = x - x0
    fy = y - y0
    flat = image.ravel()
    i00 = y0 * w + x0
    v00 = flat[i00]
    v01 = flat[i00 + 1]
    v10 = flat[i00 + w]
    v11 = flat[i00 + w + 1]
    top = v00 + fx * (v01.astype(np.float64) - v00)
    bottom = v10 + fx * (v11.astype(np.float64) - v10)
    return np.asarray(top + fy * (bottom - top))


def _fit_lines(points: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Return (centroid (E, 2), unit direction (E, 2)) of total-least-squares lines through (E, S, 2) points.

    A second fit drops points further than 3 robust sigmas from the first (a speck of dirt or a bit of a
    neighbouring marker must not bend the edge). Closed-form principal axis of each edge's 2x2 scatter.
    """
    weights = np.ones(points.shape[:2])
    centre = direction = np.zeros((points.shape[0], 2))
    for iteration in range(2):
        wsum = weights.sum(axis=1, keepdims=True)
        centre = (weights[..., None] * points).sum(axis=1) / wsum
        dev = points - centre[:, None, :]
        sxx = (weights * dev[..., 0] ** 2).sum(axis=1)
        syy = (weights * dev[..., 1] ** 2).sum(axis=1)
        sxy = (weights * dev[..., 0] * dev[..., 1]).sum(axis=1)
        theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
        direction = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
        if iteration == 1:
            break
        # The line passes through the centroid, so the residuals' median is ~0: MAD = median |r|.
        residual = dev[..., 0] * -direction[:, 1:2] + dev[..., 1] * direction[:, 0:1]
        mad = np.median(np.abs(residual), axis=1, keepdims=True)
        weights = (np.abs(residual) <= np.maximum(3.0 * 1.4826 * mad, 0.05)).astype(np.float64)
        if np.any(weights.sum(axis=1) < 3):
            break  # too few inliers left on an edge: keep the plain fit
    return centre, direction


def _intersect(p1: FloatArray, d1: FloatArray, p2: FloatArray, d2: FloatArray) -> FloatArray | None:
    """Return the (E, 2) intersections of lines (p1, d1) and (p2, d2), or None when any pair is parallel."""
    det = d1[:, 0] * (-d2[:, 1]) - (-d2[:, 0]) * d1[:, 1]
    if np.any(np.abs(det) < 1e-6):
        return None
    b = p2 - p1
    s = (b[:, 0] * (-d2[:, 1]) - (-d2[:, 0]) * b[:, 1]) / det
    return np.asarray(p1 + s[:, None] * d1)


def refine_corners_by_edges(
    image: UInt8Array,
    corners_px: FloatArray,
    cells_per_side: int,
    undistort: Undistort | None = None,
) -> FloatArray | None:
    """Return the 4 corners (4, 2), px, from line fits to the marker's edges; None when the fit fails.

    ``corners_px`` are the detector's corners (cv2.aruco order: clockwise in the image from the marker's
    top-left), ``cells_per_side`` the marker's bits plus its two border cells (6 for 4x4). The inside of
    each edge must be the marker's black border and the outside its white quiet zone. The result is in
    ideal pixel coordinates when ``undistort`` is given, else in the image's own coordinates.
    """
    c = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    a = c
    b = np.roll(c, -1, axis=0)  # edge k runs from corner k to corner k+1
    edge = b - a
    length = np.linalg.norm(edge, axis=1)
    if np.any(length < 4.0):
        return None
    d = edge / length[:, None]
    n = np.stack([-d[:, 1], d[:, 0]], axis=-1)
    outward = np.einsum("ek,ek->e", n, 0.5 * (a + b) - c.mean(axis=0))
    n = np.where(outward[:, None] < 0.0, -n, n)  # from the black border towards the white quiet zone
    cell_px = float(length.mean()) / cells_per_side
    # Profiles reach half a cell to each side: inside stays in the black border, outside in the quiet zone.
    half_width = float(np.clip(0.5 * cell_px, 1.0, 4.0))
    n_steps = round(half_width / _PROFILE_STEP_PX)
    offsets = np.linspace(-n_steps * _PROFILE_STEP_PX, n_steps * _PROFILE_STEP_PX, 2 * n_steps + 1)
    span = offsets[-1] - offsets[0]
    trapezoid = np.full(offsets.size, _PROFILE_STEP_PX)
    trapezoid[[0, -1]] *= 0.5
    # Stay clear of the corners, where the neighbouring edge's blur reaches in.
    margin = np.minimum(0.45, (half_width + 1.5) / length)  # (E,)
    # Dense (every 0.5 px) so that the samples cover all pixel phases: sparse ones alias on slanted edges.
    n_samples = int(np.clip(length.min() / 0.5, 8, 64))
    t = margin[:, None] + (1.0 - 2.0 * margin[:, None]) * np.linspace(0.0, 1.0, n_samples)[None, :]  # (E, S)
    base = a[:, None, :] + (t * length[:, None])[..., None] * d[:, None, :]  # (E, S, 2)
    shift = np.zeros(t.shape)
    for _ in range(_PASSES):
        centres = base + shift[..., None] * n[:, None, :]
        xy = centres[:, :, None, :] + offsets[None, None, :, None] * n[:, None, None, :]  # (E, S, P, 2)
        profile = bilinear(image, xy)
        levels = np.median(profile[:, :, [0, -1]], axis=1)  # (E, 2): inner (dark) and outer (bright) ends
        dark, bright = levels[:, 0], levels[:, 1]
        contrast = bright - dark
        if np.any(contrast < 10.0):
            return None
        # Area under the normalised step = distance from the profile's inner end to the edge.
        inside_len = ((bright[:, None, None] - profile) / contrast[:, None, None]) @ trapezoid  # (E, S)
        shift = shift + offsets[0] + np.clip(inside_len, 0.0, span)
    points = base + shift[..., None] * n[:, None, :]
    if undistort is not None:
        points = undistort(points.reshape(-1, 2)).reshape(points.shape)
    centre, direction = _fit_lines(points)
    # Corner k joins edge k-1 (from corner k-1) and edge k (to corner k+1).
    prev = np.roll(np.arange(4), 1)
    refined = _intersect(centre[prev], direction[prev], centre, direction)
    if refined is None:
        return None
    reference = c if undistort is None else undistort(c)
    max_shift = max(_MAX_SHIFT_PX, _MAX_SHIFT_CELLS * cell_px)
    if np.max(np.linalg.norm(refined - reference, axis=1)) > max_shift:
        return None
    return refined
