"""Marker detection + pose speed at 640x480 on one thread, render cost, and the accuracy table.

Frames come from the synthetic camera (noise 2 grey levels, blur 0.8 px unless said), a 0.10 m marker
1-3 m below a camera looking down, random tilt up to 15 deg and yaw; ``clutter`` is a background of 150
random shapes (the detector must reject their contours). Per-frame times are medians over 3 passes of
60 frames; fps = 1 / median. Accuracy: |fix - truth| of the centre of mass over 30 poses per range.
"""

from __future__ import annotations

import statistics
import time

import cv2
import numpy as np

from companion.config import Config, load_config
from companion.sim.camera import SyntheticCamera
from companion.vision.camera import Frame
from companion.vision.pipeline import VisionPipeline
from companion.vision.refine import refine_corners_by_edges
from tests.vision_fixtures import external_config, pose_at_range

RANGES_M = (1.0, 1.5, 2.0, 2.5, 3.0)


def _frames(config: Config, n: int, seed: int) -> list[tuple[Frame, np.ndarray]]:
    camera = SyntheticCamera.from_config(config)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        position, q = pose_at_range(rng, float(rng.uniform(1.0, 3.0)))
        out.append((camera.render(0.0, position, q), q))
    return out


def _median_ms(fn: object, items: list[tuple[Frame, np.ndarray]], passes: int = 3) -> float:
    samples = []
    for _ in range(passes):
        for frame, q in items:
            t0 = time.perf_counter()
            fn(frame, q)  # type: ignore[operator]
            samples.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(samples)


def _speed(out: dict[str, float]) -> None:
    for background, clutter in (("plain", 0), ("clutter", 150)):
        frames = _frames(
            external_config(f"camera.synthetic.clutter={clutter}", noise=2.0, blur=0.8), 60, seed=1
        )
        for refinement in ("edge", "subpix", "none"):
            config = external_config(f"vision.refinement={refinement}")
            pipeline = VisionPipeline.from_config(config)
            ms = _median_ms(pipeline.process, frames)
            assert pipeline.counters.fixes > 0.9 * pipeline.counters.frames, pipeline.counters
            out[f"{refinement}_{background}_process_ms"] = ms
            out[f"{refinement}_{background}_fps"] = 1e3 / ms
        if background == "clutter":
            detector = VisionPipeline.from_config(external_config()).detector.cv_detector
            out["clutter_detect_only_ms"] = _median_ms(
                lambda f, q, d=detector: d.detectMarkers(f.image), frames
            )
            corners = []
            for f, _ in frames:
                c, ids, _ = detector.detectMarkers(f.image)
                if ids is not None:
                    corners.append((f.image, np.asarray(c[0], dtype=np.float64).reshape(4, 2)))
            samples = []
            for _ in range(3):
                for image, c in corners:
                    t0 = time.perf_counter()
                    refine_corners_by_edges(image, c, 6)
                    samples.append(time.perf_counter() - t0)
            out["edge_refinement_per_marker_us"] = 1e6 * statistics.median(samples)


def _render(out: dict[str, float]) -> None:
    for background, clutter in (("plain", 0), ("clutter", 150)):
        camera = SyntheticCamera.from_config(
            external_config(f"camera.synthetic.clutter={clutter}", noise=2.0, blur=0.8)
        )
        rng = np.random.default_rng(2)
        poses = [pose_at_range(rng, float(rng.uniform(1.0, 3.0))) for _ in range(40)]
        samples = []
        for position, q in poses:
            t0 = time.perf_counter()
            camera.render(0.0, position, q)
            samples.append(time.perf_counter() - t0)
        out[f"render_{background}_ms"] = 1e3 * statistics.median(samples)


def _accuracy(out: dict[str, float]) -> None:
    cases = {
        "edge_clean": ((), 0.0, 0.0),
        "edge_noise_only": ((), 2.0, 0.0),
        "edge_noisy": ((), 2.0, 0.8),
        "subpix_clean": (("vision.refinement=subpix",), 0.0, 0.0),
        "none_clean": (("vision.refinement=none",), 0.0, 0.0),
    }
    for name, (overrides, noise, blur) in cases.items():
        config = external_config(*overrides, noise=noise, blur=blur)
        camera = SyntheticCamera.from_config(config)
        pipeline = VisionPipeline.from_config(config)
        for r in RANGES_M:
            rng = np.random.default_rng(int(100 * r))
            errors = []
            for _ in range(30):
                position, q = pose_at_range(rng, r)
                fix = pipeline.process(camera.render(0.0, position, q), q)
                if fix is not None:
                    errors.append(1e3 * float(np.linalg.norm(fix.position_m - position)))
            e = np.array(errors)
            key = f"{name}_{r:.1f}m"
            out[f"{key}_mean_mm"] = float(e.mean())
            if name.startswith("edge"):
                out[f"{key}_p95_mm"] = float(np.percentile(e, 95))
                out[f"{key}_max_mm"] = float(e.max())
                out[f"{key}_detected_pct"] = 100.0 * len(e) / 30


def run() -> dict[str, float]:
    """Return vision speed (fps, ms), render cost (ms) and accuracy (mm) figures."""
    cv2.setNumThreads(1)
    load_config()  # fail early on a broken default config
    out: dict[str, float] = {}
    _speed(out)
    _render(out)
    _accuracy(out)
    return out
