"""Bad input, fuzzed: every input boundary gives a clear error (naming the field) or drops and counts, and
never raises anything else. Missions (the parser and the daemon's mission.upload), configs, the daemon's
real control-socket handler, MAVLink bytes and hostile-but-valid MAVLink frames into the link, and camera
frames of any shape and type into the vision pipeline."""

from __future__ import annotations

import asyncio
import json
import math
import string
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from daemon_harness import replies
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import Config, decode, load_config
from companion.daemon.app import Daemon, plan_mission_text
from companion.errors import ConfigError, MissionError
from companion.link.codec import MavlinkCodec, dialect
from companion.link.mavlink_link import MavlinkLink
from companion.missions import decode_mission, plan_mission
from companion.vision.camera import Frame
from companion.vision.pipeline import VisionPipeline

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

# Anything YAML or JSON can hold, nested a few levels, with the awkward numbers in it.
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
)
structures = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=5),
        st.dictionaries(st.text(string.ascii_lowercase + "_.", max_size=12), inner, max_size=5),
    ),
    max_leaves=30,
)

numbers = st.one_of(
    st.floats(min_value=-1e6, max_value=1e6, allow_nan=False),
    st.integers(-10, 10),
    st.sampled_from([0, 1e-12]),
)
points = st.lists(st.lists(numbers, min_size=0, max_size=3), max_size=8)
near_missions = st.fixed_dictionaries(
    {"version": st.sampled_from([1, 1, 1, 2, "1"]), "name": st.text(max_size=10)},
    optional={
        "altitude_m": numbers,
        "speed_m_s": numbers,
        "max_normal_g": numbers,
        "max_normal_jerk_m_s3": numbers,
        "accel_m_s2": numbers,
        "hold_before_s": numbers,
        "hold_after_s": numbers,
        "yaw": st.sampled_from(["fixed", "along_path", "spin"]),
        "yaw_deg": numbers,
        "frame": st.sampled_from(["enu", "ned", "ecef"]),
        "points": points,
        "geofence": st.dictionaries(
            st.sampled_from([f"{m}_{a}_m" for m in ("min", "max") for a in "xyz"]), numbers, max_size=6
        ),
        "extra_key": scalars,
    },
)


@FUZZ
@given(st.one_of(structures, near_missions))
def test_that_any_mission_structure_is_a_mission_or_a_mission_error(data: Any) -> None:
    try:
        mission = decode_mission(data, "fuzz")
    except MissionError as exc:
        assert str(exc).startswith("fuzz")
        return
    try:
        route = plan_mission(mission, Path())
    except MissionError:
        return
    assert math.isfinite(route.duration_s) and route.duration_s >= 0.0


@FUZZ
@given(st.one_of(st.text(max_size=400), near_missions.map(yaml.safe_dump), st.binary(max_size=200).map(repr)))
def test_that_any_uploaded_mission_text_plans_or_is_refused_with_a_mission_error(text: str) -> None:
    try:
        plan_mission_text(text, Path(), "upload")
    except MissionError as exc:
        assert str(exc).startswith("upload")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a: &a [1, 2]\nb: *a\n", "aliases"),
        ("[" * 100 + "]" * 100, "nested deeper than 32"),
        ("x: !!timestamp 2001", "invalid YAML"),
        ("x: 2001-13-45", "invalid YAML"),
        ("- !!int nope", "invalid YAML"),
        ("\x00", "invalid YAML"),
        ("version: 1\npoints: " + "[[0, 0]] " * 50_000, "larger than 262144 bytes"),
    ],
)
def test_that_hostile_mission_yaml_is_refused_before_it_can_hurt(text: str, message: str) -> None:
    with pytest.raises(MissionError, match=message):
        plan_mission_text(text, Path(), "upload")


def _key_path_named(message: str) -> bool:
    """Return whether a ConfigError message names where the problem is ("source: key.path: ...")."""
    parts = message.split(": ")
    return len(parts) >= 3 and bool(parts[1])


@FUZZ
@given(structures)
def test_that_any_config_structure_is_a_config_or_a_config_error_naming_the_key(data: Any) -> None:
    try:
        decode(data, Config, source="fuzz")
    except ConfigError as exc:
        assert _key_path_named(str(exc)), str(exc)


section_names = st.sampled_from(
    ["vehicle", "camera", "vision", "estimator", "control", "executive", "link", "daemon"]
)


@FUZZ
@given(st.dictionaries(section_names, structures, min_size=1, max_size=3))
def test_that_any_values_in_real_sections_give_a_config_error_naming_the_key(data: dict[str, Any]) -> None:
    try:
        decode(data, Config, source="fuzz")
    except ConfigError as exc:
        assert _key_path_named(str(exc)), str(exc)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.one_of(st.text(max_size=300), structures.map(lambda d: yaml.safe_dump(d, allow_unicode=True))))
def test_that_any_config_file_loads_or_is_a_config_error(tmp_path: Path, text: str) -> None:
    path = tmp_path / "fuzz.yaml"
    path.write_text(text, encoding="utf-8", errors="replace")
    try:
        load_config(path)
    except ConfigError as exc:
        assert str(exc).startswith(str(path)), str(exc)


@pytest.mark.parametrize(
    "text",
    ["a: !!timestamp 2001", "[" * 3000, "control: {rate_hz: 2001-13-45}", "a: &a [1]\nb: [*a, *a]", "\t- x"],
)
def test_that_awkward_config_files_are_config_errors_not_tracebacks(tmp_path: Path, text: str) -> None:
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError):
        load_config(path)


# --- the daemon's own control-socket handler --------------------------------------------------------------


def _daemon(tmp: Path) -> Daemon:
    return Daemon(
        load_config(
            overrides=[
                f"daemon.control_socket={tmp / 'run' / 'c.sock'}",
                f"daemon.state_dir={tmp / 'state'}",
                f"daemon.log_dir={tmp / 'logs'}",
                "link.connection=udpin:127.0.0.1:0",
            ]
        )
    )


requests = st.one_of(
    structures,
    st.fixed_dictionaries(
        {"cmd": st.sampled_from(["status", "start", "abort", "land", "mission.upload", "mission.show", "x"])},
        optional={
            "text": st.one_of(scalars, st.text(max_size=200), near_missions.map(yaml.safe_dump)),
            "name": scalars,
        },
    ),
)


def test_that_the_running_daemons_socket_answers_every_fuzzed_request_and_keeps_answering_status(
    tmp_path: Path,
) -> None:
    daemon = _daemon(tmp_path)
    path = daemon._server.path

    seen: list[dict[str, Any]] = []

    def one_line(data: bytes) -> bytes:
        return data.replace(b"\n", b"")

    @settings(max_examples=150, deadline=None)
    @given(st.one_of(requests.map(lambda r: json.dumps(r).encode()), st.binary(max_size=300).map(one_line)))
    def fuzz(payload: bytes) -> None:
        answers = replies(path, payload + b"\n")
        assert len(answers) == 1 and isinstance(answers[0].get("ok"), bool), answers
        if not answers[0]["ok"]:
            assert isinstance(answers[0].get("error"), str) and answers[0]["error"]
        seen.append(answers[0])
        status = replies(path, b'{"cmd": "status"}\n')[0]
        assert status["ok"] is True and status["state"] == "wait_link"

    async def main() -> None:
        await daemon._server.start()
        try:
            await asyncio.to_thread(fuzz)
        finally:
            await daemon._server.close()

    asyncio.run(main())
    assert daemon._server.stats.internal_errors == 0
    assert sum(1 for r in seen if not r["ok"]) > 50


# --- MAVLink into the link ----------------------------------------------------------------------------------

#: Messages whose fields reach the estimator, the executive or the command tracker.
_HOSTILE = [
    "HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "EXTENDED_SYS_STATE", "COMMAND_ACK",
    "SYS_STATUS", "LOCAL_POSITION_NED", "TIMESYNC",
]  # fmt: skip


def _field_values(msg_class: Any, draw: Any) -> list[Any]:
    values = []
    for name, kind, length in zip(
        msg_class.fieldnames, msg_class.fieldtypes, msg_class.array_lengths, strict=True
    ):
        del name
        if kind in ("float", "double"):
            s = st.floats(allow_nan=True, allow_infinity=True, width=32 if kind == "float" else 64)
        elif kind == "char":
            s = st.text(string.printable, max_size=max(length, 1))
        else:
            bits = int("".join(c for c in kind if c.isdigit()) or 8)
            lo, hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if kind.startswith("int") else (0, 2**bits - 1)
            s = st.integers(lo, hi)
        if length and kind != "char":
            values.append([draw(s) for _ in range(length)])
        else:
            values.append(draw(s))
    return values


@st.composite
def hostile_frames(draw: Any) -> bytes:
    name = draw(st.sampled_from(_HOSTILE))
    cls = getattr(dialect, f"MAVLink_{name.lower()}_message")
    codec = MavlinkCodec(1, 1)
    return codec.pack(cls(*_field_values(cls, draw)))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(hostile_frames(), st.binary(max_size=300)), min_size=1, max_size=20))
def test_that_hostile_but_well_formed_mavlink_never_raises_and_never_reaches_the_estimator_non_finite(
    packets: list[bytes],
) -> None:
    link = MavlinkLink(load_config().link)
    for data in packets:
        link._on_bytes(data)  # the transport's callback: everything the autopilot could send
        att = link.attitude.take()
        if att is not None:
            assert np.all(np.isfinite(att.euler_rad)) and np.all(np.isfinite(att.body_rates_rad_s))
            assert math.isfinite(att.t_s)
        imu = link.imu.take()
        if imu is not None:
            assert np.all(np.isfinite(imu.specific_force_flu_m_s2))
        link.vehicle_status()
    counters = link.counters()
    assert counters["parse_bytes_in"] == sum(len(p) for p in packets)


# --- camera frames into the pipeline ----------------------------------------------------------------------

_PIPELINE: list[VisionPipeline] = []


def _pipeline() -> VisionPipeline:
    if not _PIPELINE:
        _PIPELINE.append(VisionPipeline.from_config(load_config()))
    return _PIPELINE[0]


dtypes = st.sampled_from(
    [np.uint8, np.int8, np.uint16, np.float32, np.float64, np.bool_, np.complex64, object]
)
shapes = st.one_of(
    st.sampled_from(
        [(480, 640), (480, 640, 1), (480, 640, 3), (480, 640, 4), (480, 640, 2), (640, 480), (0, 640)]
    ),
    st.lists(st.integers(0, 12), min_size=0, max_size=4).map(tuple),
)


@st.composite
def frames(draw: Any) -> Any:
    kind = draw(st.integers(0, 9))
    if kind == 0:
        return draw(st.sampled_from([None, 3, "frame", b"\x00" * 10, [[1, 2]]]))
    shape = draw(shapes)
    dtype = draw(dtypes)
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    if dtype is object:
        image: Any = np.empty(shape, dtype=object)
    else:
        image = (rng.random(shape) * 255).astype(dtype)
    if kind == 1 and image.ndim >= 2:
        image = image[::-1, ::2]  # a non-contiguous view
    t_s = draw(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(1.0), st.none()))
    seq = draw(st.one_of(st.integers(-5, 5), st.just(None), st.floats()))
    return Frame(t_s=t_s, seq=seq, image=image)  # type: ignore[arg-type]


@settings(max_examples=200, deadline=None)
@given(
    frames(),
    st.one_of(st.none(), st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=5)),
)
def test_that_any_camera_frame_gives_a_fix_or_a_counted_refusal_never_an_exception(
    frame: Any, predicted: Any
) -> None:
    pipeline = _pipeline()
    before = pipeline.counters
    try:
        fix = pipeline.process(frame, predicted)
    except Exception as exc:  # pragma: no cover - the failure message
        pytest.fail(f"process raised {type(exc).__name__}: {exc}")
    after = pipeline.counters
    assert after.frames == before.frames + 1
    refused = sum(
        getattr(after, k) - getattr(before, k)
        for k in (
            "bad_frame", "wrong_size", "no_marker", "unknown_id", "at_border", "pose_failed", "cv_error",
            "frozen", "duplicate_id",
        )
    )  # fmt: skip
    assert refused + (after.fixes - before.fixes) == 1
    if fix is not None:
        assert np.all(np.isfinite(fix.position_m)) and math.isfinite(fix.t_s)
