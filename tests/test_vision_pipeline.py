"""The pipeline never raises: unusable frames give no fix and a counted, typed reason."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from companion.config import load_config
from companion.frames import quaternion_from_euler
from companion.sim.camera import SyntheticCamera
from companion.vision.camera import Frame
from companion.vision.pipeline import RejectReason, VisionPipeline
from tests.vision_fixtures import external_config, pose_at_range

Q_LEVEL = quaternion_from_euler([0.0, 0.0, 0.3])


def _image(shape: tuple[int, ...], dtype: Any = np.uint8) -> np.ndarray:
    return np.full(shape, 100, dtype=dtype)


@pytest.mark.parametrize(
    ("frame", "reason"),
    [
        (None, RejectReason.BAD_FRAME),
        (Frame(0.0, 0, None), RejectReason.BAD_FRAME),  # type: ignore[arg-type]
        (Frame(0.0, 0, [[1, 2], [3, 4]]), RejectReason.BAD_FRAME),  # type: ignore[arg-type]
        (np.zeros((480, 640), np.uint8), RejectReason.BAD_FRAME),  # an array, not a Frame
        (Frame(0.0, 0, _image((480, 640), np.float32)), RejectReason.BAD_FRAME),
        (Frame(0.0, 0, _image((0, 640))), RejectReason.BAD_FRAME),
        (Frame(0.0, 0, _image((480, 640, 2))), RejectReason.BAD_FRAME),
        (Frame(0.0, 0, _image((2, 480, 640, 3))), RejectReason.BAD_FRAME),
        (Frame(0.0, 0, _image((300, 640))), RejectReason.WRONG_SIZE),  # truncated buffer
        (Frame(0.0, 0, _image((480, 639))), RejectReason.WRONG_SIZE),
        (Frame(0.0, 0, _image((720, 1280, 3))), RejectReason.WRONG_SIZE),
        (Frame(0.0, 0, _image((480, 640))), RejectReason.NO_MARKER),
        (Frame(0.0, 0, _image((480, 640, 3))), RejectReason.NO_MARKER),
        (Frame(0.0, 0, _image((480, 640, 1))), RejectReason.NO_MARKER),
    ],
)
def test_that_bad_frames_give_no_fix_and_are_counted(frame: Any, reason: RejectReason) -> None:
    pipeline = VisionPipeline.from_config(load_config())
    assert pipeline.process(frame, Q_LEVEL) is None
    assert pipeline.last_reject is reason
    counters = pipeline.counters
    assert getattr(counters, reason.value) == 1
    assert (counters.frames, counters.fixes) == (1, 0)


def test_that_a_marker_of_another_id_is_counted_as_unknown() -> None:
    truth = external_config()
    camera = SyntheticCamera.from_config(external_config("vision.external.markers=[{id: 7, size_m: 0.1}]"))
    pipeline = VisionPipeline.from_config(truth)
    position, q = pose_at_range(np.random.default_rng(0), 1.5)
    assert pipeline.process(camera.render(0.0, position, q), q) is None
    assert pipeline.last_reject is RejectReason.UNKNOWN_ID
    assert pipeline.counters.unknown_id == 1


def test_that_a_marker_partly_out_of_view_gives_no_fix() -> None:
    config = external_config()
    camera = SyntheticCamera.from_config(config)
    pipeline = VisionPipeline.from_config(config)
    # 1.5 m below the camera the image spans x in +-0.8 m; the marker straddles the right edge.
    for x in np.linspace(0.76, 0.84, 5):
        position = np.array([x, 0.0, 5.0 - 1.5 - 0.05])
        assert pipeline.process(camera.render(0.0, position, Q_LEVEL), Q_LEVEL) is None
    counters = pipeline.counters
    assert counters.at_border + counters.no_marker == 5


def test_that_a_marker_near_the_border_is_refused_by_the_margin() -> None:
    config = external_config("vision.detector.border_margin_px=40")
    camera = SyntheticCamera.from_config(config)
    pipeline = VisionPipeline.from_config(config)
    position = np.array([0.7, 0.0, 5.0 - 1.5 - 0.05])  # fully in view, ~25 px from the right edge
    assert pipeline.process(camera.render(0.0, position, Q_LEVEL), Q_LEVEL) is None
    assert pipeline.last_reject is RejectReason.AT_BORDER


def test_that_a_good_frame_after_bad_ones_gives_a_fix_and_clears_the_reason() -> None:
    config = external_config()
    camera = SyntheticCamera.from_config(config)
    pipeline = VisionPipeline.from_config(config)
    pipeline.process(None)
    position, q = pose_at_range(np.random.default_rng(1), 2.0)
    fix = pipeline.process(camera.render(3.25, position, q), q)
    assert fix is not None and fix.t_s == 3.25
    assert pipeline.last_reject is None
    c = pipeline.counters
    assert (c.frames, c.fixes, c.bad_frame) == (2, 1, 1)


def test_that_a_nonsense_prediction_is_ignored_rather_than_raising() -> None:
    config = external_config()
    camera = SyntheticCamera.from_config(config)
    pipeline = VisionPipeline.from_config(config)
    position, q = pose_at_range(np.random.default_rng(1), 1.0)
    frame = camera.render(0.0, position, q)
    for bad in ([0.0, 0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0]):
        fix = pipeline.process(frame, bad)
        assert fix is not None


def test_that_random_garbage_images_never_raise() -> None:
    pipeline = VisionPipeline.from_config(load_config())
    rng = np.random.default_rng(3)
    for k in range(20):
        image = rng.integers(0, 256, (480, 640), dtype=np.uint8)
        if k % 2:
            image[rng.integers(0, 480) :, :] = 0  # a half-filled (truncated) buffer
        pipeline.process(Frame(0.0, k, image))  # must not raise
    c = pipeline.counters
    rejects = (
        c.bad_frame + c.wrong_size + c.no_marker + c.unknown_id + c.at_border + c.pose_failed + c.cv_error
    )
    assert c.frames == 20 and rejects + c.fixes == 20


def test_that_a_fixs_attitude_sigma_follows_how_well_its_marker_pins_the_tilt() -> None:
    # configs/sitl.yaml's camera looks down on route A from (1, 1, 4): a marker under it is seen face-on and
    # its tilt is poorly fixed (the two IPPE solutions close in); one near the image's edge, obliquely.
    from pathlib import Path

    from companion import frames

    config = load_config(Path(__file__).resolve().parents[1] / "configs" / "sitl.yaml")
    camera = SyntheticCamera.from_config(config)
    pipeline = VisionPipeline.from_config(config)
    rng = np.random.default_rng(7)
    found: dict[str, list[tuple[float, float]]] = {"centre": [], "edge": []}
    for k in range(60):
        where = "centre" if k % 2 else "edge"
        xy = (
            rng.uniform(0.8, 1.2, 2)
            if where == "centre"
            else rng.choice([0.15, 1.85], 2) + rng.uniform(-0.1, 0.1, 2)
        )
        euler = np.array([rng.normal(0.0, 0.05), rng.normal(0.0, 0.05), rng.uniform(-0.2, 0.2)])
        q = frames.quaternion_from_euler(euler)
        fix = pipeline.process(camera.render(0.05 * k, np.array([*xy, 1.0]), q), q)
        if fix is None or fix.attitude_wxyz is None:
            continue
        error = frames.euler_from_quaternion(fix.attitude_wxyz)[:2] - euler[:2]
        found[where].append((float(np.max(np.abs(error))), fix.attitude_sigma_rad))
    centre, edge = np.array(found["centre"]), np.array(found["edge"])
    assert len(centre) >= 20 and len(edge) >= 20
    assert np.all(np.isfinite(centre[:, 1])) and np.all(edge[:, 1] > 0.0)
    # Face-on: larger sigma, larger error; the error stays a small fraction of the (uninflated) sigma.
    assert np.median(centre[:, 1]) > 1.5 * np.median(edge[:, 1])
    assert np.sqrt(np.mean(centre[:, 0] ** 2)) > 1.5 * np.sqrt(np.mean(edge[:, 0] ** 2))
    assert (
        float(np.percentile(np.concatenate([centre, edge])[:, 0] / np.concatenate([centre, edge])[:, 1], 95))
        < 0.2
    )
