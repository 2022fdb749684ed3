"""Synthetic camera: renders the markers at the vehicle's true pose into real grayscale images.

The images go through the same detector as a real camera's, so the simulator exercises the whole vision
chain. The renderer is independent of MAVLink: it takes a true pose (vehicle position ENU, m; attitude
wxyz, FLU in ENU) and the camera geometry + intrinsics of the same config the detector uses.

Corners are geometrically exact: every textured plane (a marker with its white quiet zone, or a ChArUco
board) is drawn by ``cv2.warpPerspective`` into a region 4-16 times finer than the image, then
box-filtered down (``cv2.INTER_AREA``), so each pixel holds the area average of the scene over it, with
OpenCV's pixel-centre convention (pixel (0, 0) covers [-0.5, 0.5]^2). Lens distortion, when configured, is
applied by remapping the pinhole image. Then lighting (gain and a horizontal gradient), a Gaussian blur
and Gaussian noise (seeded), and rounding to uint8.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from companion.config import Config, SyntheticCameraConfig
from companion.vision.calibration import CameraCalibration, calibration_from_config, undistort_points
from companion.vision.frame import Clock, Frame
from companion.vision.geometry import CameraGeometry, MarkerSpec, Pose
from companion.vision.markers import aruco_dictionary, geometry_from_config

FloatArray = npt.NDArray[np.float64]
Float32Array = npt.NDArray[np.float32]
UInt8Array = npt.NDArray[np.uint8]

#: Texture pixels per marker cell; the quiet zone around a marker is one cell wide.
_CELL_TEXELS = 24
_QUIET_ZONE_CELLS = 1
#: Supersampling grows up to this for small planes, keeping the fine region within _FINE_ROI_PX a side.
_MAX_SUPERSAMPLE = 16
_FINE_ROI_PX = 256
#: Planes closer to the camera than this are not drawn, m.
_NEAR_M = 0.01
#: Noisy static-scene frames rendered once; each frame's background is one of them.
_BACKGROUND_BANK = 16


@dataclass(frozen=True)
class TexturedPlane:
    """A flat printed object: reflectance texture (0 black .. 1 white) and where it lies.

    ``texture_to_plane`` maps homogeneous texture pixel coordinates (u right, v down, texel centres at
    integers) to plane coordinates (x, y) in m; ``T_OP`` places the plane (z = 0) in the object frame;
    ``face_normal_p`` is the printed face's normal in the plane frame (drawn only when seen from that side).
    """

    texture: Float32Array
    texture_to_plane: FloatArray
    T_OP: Pose
    face_normal_p: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))

    def outline_p(self) -> FloatArray:
        """Return the texture's outer corners in the plane frame, shape (4, 3), m."""
        h, w = self.texture.shape
        uv = np.array(
            [[-0.5, -0.5, 1.0], [w - 0.5, -0.5, 1.0], [w - 0.5, h - 0.5, 1.0], [-0.5, h - 0.5, 1.0]]
        )
        xy = uv @ self.texture_to_plane.T
        return np.column_stack([xy[:, 0], xy[:, 1], np.zeros(4)])

    @functools.cached_property
    def texture_with_alpha(self) -> Float32Array:
        """Return the texture as (H, W, 2) float32: reflectance and coverage 1 (what the warp draws)."""
        return np.asarray(cv2.merge([self.texture, np.ones_like(self.texture)]), dtype=np.float32)


def marker_plane(spec: MarkerSpec, dictionary_name: str) -> TexturedPlane:
    """Return the textured plane of a marker (black square of side ``spec.size_m`` plus its quiet zone)."""
    dictionary = aruco_dictionary(dictionary_name)
    cells = dictionary.markerSize + 2
    side_texels = cells * _CELL_TEXELS
    marker = cv2.aruco.generateImageMarker(dictionary, spec.marker_id, side_texels, borderBits=1)
    pad = _QUIET_ZONE_CELLS * _CELL_TEXELS
    texture = cv2.copyMakeBorder(marker, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    n = texture.shape[0]
    extent_m = spec.size_m * (cells + 2 * _QUIET_ZONE_CELLS) / cells
    scale = extent_m / n
    # Texel edge -0.5 is the plane's left (x = -extent/2) and top (y = +extent/2) edge; y points up.
    A = np.array(
        [
            [scale, 0.0, scale * 0.5 - 0.5 * extent_m],
            [0.0, -scale, 0.5 * extent_m - scale * 0.5],
            [0.0, 0.0, 1.0],
        ]
    )
    return TexturedPlane((texture.astype(np.float32) / 255.0), A, spec.T_OM)


def charuco_plane(board: object, size_m: tuple[float, float], texels_per_m: float = 6000.0) -> TexturedPlane:
    """Return the textured plane of a cv2.aruco.CharucoBoard in its own frame (origin top-left, y down).

    The printed face looks towards -z of the board frame (x right, y down), so it is drawn from there.
    """
    w_px = round(size_m[0] * texels_per_m)
    h_px = round(size_m[1] * texels_per_m)
    image = board.generateImage((w_px, h_px), marginSize=0, borderBits=1)  # type: ignore[attr-defined]
    pad = round(0.02 * texels_per_m)  # a white margin around the board, as printed
    texture = cv2.copyMakeBorder(image, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    sx = size_m[0] / w_px
    sy = size_m[1] / h_px
    A = np.array([[sx, 0.0, sx * (0.5 - pad)], [0.0, sy, sy * (0.5 - pad)], [0.0, 0.0, 1.0]])
    return TexturedPlane(
        texture.astype(np.float32) / 255.0, A, Pose.identity(), face_normal_p=np.array([0.0, 0.0, -1.0])
    )


@dataclass(frozen=True)
class RenderSettings:
    """Photometry of the synthetic camera (levels as fractions of full scale, noise in grey levels)."""

    noise_sigma: float = 1.0
    blur_sigma_px: float = 0.0
    background: float = 0.45
    black: float = 0.06
    white: float = 0.85
    illumination_gradient: float = 0.0
    clutter: int = 0
    supersample: int = 4
    seed: int = 0

    @classmethod
    def from_config(cls, c: SyntheticCameraConfig) -> RenderSettings:
        """Return the settings of the config's ``camera.synthetic`` section."""
        return cls(
            noise_sigma=c.noise_sigma,
            blur_sigma_px=c.blur_sigma_px,
            background=c.background,
            black=c.black,
            white=c.white,
            illumination_gradient=c.illumination_gradient,
            clutter=c.clutter,
            supersample=c.supersample,
            seed=c.seed,
        )


class PlaneRenderer:
    """Renders textured planes at given poses T_CO into images of one camera.

    Without lens distortion only the pixels the planes can change are computed per frame: the planes'
    bounding box grown by the blur radius. The rest of the image is one of ``_BACKGROUND_BANK`` frames of
    the static scene, blurred and with their own noise, rendered once (never the same one twice in a row,
    so a frame is never pixel-identical to the previous one, as no real sensor's is). The result equals
    the full-frame pipeline's except for which noise sample each background pixel carries.
    """

    def __init__(self, calibration: CameraCalibration, settings: RenderSettings) -> None:
        self.calibration = calibration
        self.settings = settings
        self._rng = np.random.default_rng(settings.seed)
        w, h = calibration.image_size
        gain = 1.0 + settings.illumination_gradient * (np.arange(w, dtype=np.float32) / (w - 1) - 0.5)
        self._illumination: Float32Array = np.broadcast_to(255.0 * gain.astype(np.float32), (h, w))
        self._background = _background(calibration.image_size, settings, self._rng)
        self._distortion_maps: tuple[Float32Array, Float32Array] | None = None
        if calibration.has_distortion:
            self._distortion_maps = _distortion_maps(calibration)
        # Covers OpenCV's Gaussian kernel for float images (size round(8 sigma + 1) | 1).
        self._blur_radius_px = (
            math.ceil(4.0 * settings.blur_sigma_px) + 1 if settings.blur_sigma_px > 0 else 0
        )
        self._bank: list[UInt8Array] = []
        self._last_bank_index = -1

    def render(self, planes: Sequence[TexturedPlane], T_CO: Pose) -> UInt8Array:
        """Return the uint8 grayscale image (H, W) of the planes, object frame at T_CO in the camera."""
        if self._distortion_maps is not None:
            return self._render_full_frame(planes, T_CO)
        K = self.calibration.camera_matrix
        w, h = self.calibration.image_size
        image = self._background_frame()
        drawn = []
        for plane in planes:
            T_CP = T_CO.compose(plane.T_OP)
            box = _footprint(plane, T_CP, K, (w, h))
            if box is not None:
                drawn.append((plane, T_CP, box))
        if not drawn:
            return image
        r = self._blur_radius_px
        x0 = min(box[0] for _, _, box in drawn)
        y0 = min(box[1] for _, _, box in drawn)
        x1 = max(box[2] for _, _, box in drawn)
        y1 = max(box[3] for _, _, box in drawn)
        # The blur spreads the planes r px beyond their box; its values there need the scene r px further.
        ox0, oy0, ox1, oy1 = max(x0 - r, 0), max(y0 - r, 0), min(x1 + r, w), min(y1 + r, h)
        ix0, iy0, ix1, iy1 = max(x0 - 2 * r, 0), max(y0 - 2 * r, 0), min(x1 + 2 * r, w), min(y1 + 2 * r, h)
        reflectance = self._background[iy0:iy1, ix0:ix1].copy()
        for plane, T_CP, box in drawn:
            _draw_plane(reflectance, (ix0, iy0), plane, box, T_CP, K, self.settings)
        region = self._expose(reflectance, self._illumination[iy0:iy1, ix0:ix1])
        region = region[oy0 - iy0 : oy1 - iy0, ox0 - ix0 : ox1 - ix0]
        image[oy0:oy1, ox0:ox1] = self._quantise(region)
        return image

    def _expose(self, reflectance: Float32Array, illumination: Float32Array) -> Float32Array:
        """Return grey levels (float) of a reflectance image under the lighting, blurred by the lens."""
        image = reflectance * illumination
        if self.settings.blur_sigma_px > 0.0:
            image = np.asarray(cv2.GaussianBlur(image, (0, 0), self.settings.blur_sigma_px), dtype=np.float32)
        return image

    def _quantise(self, grey: Float32Array) -> UInt8Array:
        """Return the uint8 pixels of float grey levels with the sensor's noise (fresh samples) added."""
        if self.settings.noise_sigma > 0.0:
            grey = grey + self.settings.noise_sigma * self._rng.standard_normal(grey.shape, dtype=np.float32)
        return np.asarray(np.clip(np.rint(grey), 0, 255).astype(np.uint8))

    def _background_frame(self) -> UInt8Array:
        """Return a copy of a noisy static-scene frame from the bank, never the previous one."""
        if not self._bank:
            static = self._expose(self._background, self._illumination)
            self._bank = [self._quantise(static) for _ in range(_BACKGROUND_BANK)]
        i = int(self._rng.integers(len(self._bank) - 1))
        if i >= self._last_bank_index >= 0:
            i += 1
        self._last_bank_index = i
        return self._bank[i].copy()

    def _render_full_frame(self, planes: Sequence[TexturedPlane], T_CO: Pose) -> UInt8Array:
        """Return the image drawn over the whole frame (needed when lens distortion remaps every pixel)."""
        K = self.calibration.camera_matrix
        w, h = self.calibration.image_size
        reflectance = self._background.copy()
        for plane in planes:
            T_CP = T_CO.compose(plane.T_OP)
            box = _footprint(plane, T_CP, K, (w, h))
            if box is not None:
                _draw_plane(reflectance, (0, 0), plane, box, T_CP, K, self.settings)
        if self._distortion_maps is not None:
            reflectance = np.asarray(
                cv2.remap(
                    reflectance, *self._distortion_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
                ),
                dtype=np.float32,
            )
        return self._quantise(self._expose(reflectance, self._illumination))


def _background(size: tuple[int, int], s: RenderSettings, rng: np.random.Generator) -> Float32Array:
    """Return the scene behind the planes: a uniform level with ``s.clutter`` random shapes (seeded).

    The shapes (rectangles, ellipses, lines of random grey) give the detector's thresholding real
    contours to reject, as a floor or a lab would; they are fixed in the image.
    """
    w, h = size
    image = np.full((h, w), s.background, dtype=np.float32)
    for _ in range(s.clutter):
        grey = float(rng.uniform(0.05, 0.95))
        cx, cy = float(rng.uniform(0, w)), float(rng.uniform(0, h))
        a, b = float(rng.uniform(4, 60)), float(rng.uniform(4, 60))
        angle = float(rng.uniform(0, 180))
        kind = int(rng.integers(3))
        if kind == 0:
            box = cv2.boxPoints(((cx, cy), (2 * a, 2 * b), angle))
            cv2.fillConvexPoly(image, np.rint(box).astype(np.int32), grey, cv2.LINE_AA)
        elif kind == 1:
            cv2.ellipse(image, ((cx, cy), (2 * a, 2 * b), angle), grey, -1, cv2.LINE_AA)
        else:
            end = (round(cx + a * math.cos(angle)), round(cy + a * math.sin(angle)))
            cv2.line(image, (round(cx), round(cy)), end, grey, int(rng.integers(1, 6)), cv2.LINE_AA)
    return image


def _footprint(
    plane: TexturedPlane, T_CP: Pose, K: FloatArray, size: tuple[int, int]
) -> tuple[int, int, int, int] | None:
    """Return the pixel box (x0, y0, x1, y1), end exclusive, of a plane at T_CP; None if it is unseen."""
    normal_c = T_CP.R @ plane.face_normal_p
    if float(normal_c @ T_CP.t_m) >= 0.0:
        return None  # seen from behind (or edge-on)
    outline_c = T_CP.apply(plane.outline_p())
    if np.any(outline_c[:, 2] <= _NEAR_M):
        return None
    uv = outline_c[:, :2] / outline_c[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    w, h = size
    x0 = max(math.floor(uv[:, 0].min()) - 1, 0)
    y0 = max(math.floor(uv[:, 1].min()) - 1, 0)
    x1 = min(math.ceil(uv[:, 0].max()) + 2, w)
    y1 = min(math.ceil(uv[:, 1].max()) + 2, h)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def _draw_plane(
    reflectance: Float32Array,
    origin_px: tuple[int, int],
    plane: TexturedPlane,
    box: tuple[int, int, int, int],
    T_CP: Pose,
    K: FloatArray,
    s: RenderSettings,
) -> None:
    """Composite one plane into a reflectance image whose pixel (0, 0) is image pixel ``origin_px``."""
    x0, y0, x1, y1 = box
    # Finer for small planes (their edges matter most; the cost stays ~65 kpx): edge positions come out
    # within ~0.03 px / (S / 4) for axis-aligned edges, the worst case.
    S = max(s.supersample, min(_MAX_SUPERSAMPLE, _FINE_ROI_PX // max(x1 - x0, y1 - y0)))
    # Plane (x, y, 1) -> image pixel: K [r1 r2 t]; texture -> plane: texture_to_plane; image -> fine ROI:
    # fine X = S (x - x0) + (S - 1) / 2 puts fine pixel centres at the centres of the S x S sub-pixels.
    H_plane = K @ np.column_stack([T_CP.R[:, 0], T_CP.R[:, 1], T_CP.t_m])
    to_roi = np.array([[S, 0.0, (S - 1) / 2 - S * x0], [0.0, S, (S - 1) / 2 - S * y0], [0.0, 0.0, 1.0]])
    H = to_roi @ H_plane @ plane.texture_to_plane
    size = ((x1 - x0) * S, (y1 - y0) * S)
    fine = cv2.warpPerspective(
        plane.texture_with_alpha,
        H,
        size,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0.0, 0.0),
    )
    coarse = cv2.resize(fine, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    value, alpha = coarse[..., 0], coarse[..., 1]
    # The texture's 0..1 maps to the configured black..white print; alpha = coverage of the pixel.
    printed = s.black * alpha + (s.white - s.black) * value
    ox, oy = origin_px
    roi = reflectance[y0 - oy : y1 - oy, x0 - ox : x1 - ox]
    roi *= 1.0 - alpha
    roi += printed


def _distortion_maps(calibration: CameraCalibration) -> tuple[Float32Array, Float32Array]:
    """Return remap maps taking each distorted output pixel to its pinhole-image coordinates."""
    w, h = calibration.image_size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=-1).reshape(-1, 1, 2)
    ideal = undistort_points(pts, calibration).reshape(h, w, 2)
    return ideal[..., 0].astype(np.float32), ideal[..., 1].astype(np.float32)


class SyntheticCamera:
    """The simulator's camera: ``render(t_s, position_m, q_wxyz)`` gives the frame a real camera would."""

    def __init__(
        self,
        geometry: CameraGeometry,
        calibration: CameraCalibration,
        dictionary_name: str,
        settings: RenderSettings = RenderSettings(),
    ) -> None:
        self.geometry = geometry
        self.calibration = calibration
        self._renderer = PlaneRenderer(calibration, settings)
        self._planes = tuple(marker_plane(m, dictionary_name) for m in geometry.markers)
        self._seq = 0

    @classmethod
    def from_config(cls, config: Config) -> SyntheticCamera:
        """Return the synthetic camera of a config: its geometry, intrinsics, dictionary and photometry."""
        return cls(
            geometry_from_config(config.vision),
            calibration_from_config(config.camera),
            config.vision.dictionary,
            RenderSettings.from_config(config.camera.synthetic),
        )

    def render_image(self, position_m: npt.ArrayLike, q_wxyz: npt.ArrayLike) -> UInt8Array:
        """Return the grayscale image (H, W) uint8 of the markers for a vehicle at this true pose."""
        return self._renderer.render(self._planes, self.geometry.object_in_camera(position_m, q_wxyz))

    def marker_centres_px(self, position_m: npt.ArrayLike, q_wxyz: npt.ArrayLike) -> FloatArray:
        """Return where the markers' centres appear (pinhole pixels, shape (N, 2)) for this true pose."""
        T_CO = self.geometry.object_in_camera(position_m, q_wxyz)
        centres_c = T_CO.apply(np.array([m.T_OM.t_m for m in self.geometry.markers]))
        K = self.calibration.camera_matrix
        return np.asarray(centres_c[:, :2] / centres_c[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2])

    def render(self, t_s: float, position_m: npt.ArrayLike, q_wxyz: npt.ArrayLike) -> Frame:
        """Return the next frame, captured at ``t_s``, of the vehicle at ``position_m`` (ENU) / ``q_wxyz``."""
        image = self.render_image(position_m, q_wxyz)
        frame = Frame(t_s=float(t_s), seq=self._seq, image=image)
        self._seq += 1
        return frame


@dataclass(frozen=True)
class TruePose:
    """The vehicle's true pose at a time: position ENU (m) and attitude wxyz (FLU in ENU)."""

    t_s: float
    position_m: FloatArray
    q_wxyz: FloatArray


class SyntheticSource:
    """A FrameSource: at ``fps`` on the injected clock, renders the latest truth that ``truth()`` returns.

    ``truth()`` returns None while no truth has arrived yet (no frame is produced then). The frame's
    ``t_s`` is the clock's time at rendering (the truth is as fresh as its source makes it). ``sleep`` is
    injectable so a simulated clock can drive it; ``max_frames`` ends the stream (None: never).
    """

    def __init__(
        self,
        camera: SyntheticCamera,
        truth: Callable[[], TruePose | None],
        clock: Clock,
        fps: float,
        *,
        sleep: Callable[[float], None] = time.sleep,
        max_frames: int | None = None,
    ) -> None:
        self._camera = camera
        self._truth = truth
        self._clock = clock
        self._period_s = 1.0 / fps
        self._sleep = sleep
        self._next_s: float | None = None
        self._remaining = max_frames
        self._closed = False
        #: The true pose of the last rendered frame (None before the first).
        self.last_pose: TruePose | None = None

    def read(self) -> Frame | None:
        """Return the next rendered frame (blocking until its time), or None when the stream has ended."""
        while not self._closed and (self._remaining is None or self._remaining > 0):
            now = self._clock()
            if self._next_s is None:
                self._next_s = now
            if now < self._next_s:
                self._sleep(self._next_s - now)
                continue
            self._next_s = max(self._next_s + self._period_s, now - self._period_s)
            pose = self._truth()
            if pose is None:
                continue
            if self._remaining is not None:
                self._remaining -= 1
            self.last_pose = pose
            return self._camera.render(self._clock(), pose.position_m, pose.q_wxyz)
        return None

    def marker_centre_px(self) -> tuple[float, float] | None:
        """Return where the first marker's centre is in the last rendered frame, px (None before one)."""
        pose = self.last_pose
        if pose is None:
            return None
        u, v = self._camera.marker_centres_px(pose.position_m, pose.q_wxyz)[0]
        return float(u), float(v)

    def close(self) -> None:
        """Stop producing frames."""
        self._closed = True
