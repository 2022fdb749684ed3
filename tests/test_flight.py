"""The daemon's per-tick flight core, flown whole in lockstep against the PX4-like vehicle (no sockets).

The take-off test flies many take-offs with seeds and pipeline timings varied: one in three failing
("estimator unhealthy (10 fixes in a row refused by the gate)") was invisible to a suite that took off a few
times per run.
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.config import control_law, flight_params, load_config
from companion.executive import FlightState, LoadPlan, Start
from companion.flight import AutopilotStatus, FlightCore, SetpointKind, TickInput
from companion.messages import AttitudeSample, PositionFix
from companion.missions import load_and_plan, mission_plan
from companion.sim.flight import FlightSimResult, PipelineTiming, fly

ROOT = Path(__file__).resolve().parents[1]
SHORT_HOP = ROOT / "configs" / "missions" / "short-hop.yaml"
SITL_CONFIG = ROOT / "configs" / "sitl.yaml"
N_TAKEOFFS = 30


def _timing(seed: int) -> PipelineTiming:
    """Return the pipeline timing of take-off ``seed``: camera latency, tick lateness and stalls varied."""
    rng = np.random.default_rng(1000 + seed)
    lo = float(rng.uniform(0.05, 0.10))
    return PipelineTiming(
        fix_latency_s=(lo, lo + float(rng.uniform(0.05, 0.10))),
        tick_lateness_s=float(rng.uniform(0.0005, 0.004)),
        late_fraction=float(rng.uniform(0.02, 0.2)),
        late_s=float(rng.uniform(0.005, 0.02)),
        stall_probability=float(rng.uniform(0.0, 0.006)),
        stall_s=float(rng.uniform(0.03, 0.1)),
    )


def _take_off(seed: int) -> FlightSimResult:
    # The PX4-like vehicle too (1 kg, 50 ms delay, EKF2's tilt error), with the config users fly it with.
    sih = seed % 3 == 2
    return fly(
        "sih-quad" if sih else "paper-fig4",
        SHORT_HOP,
        seed=seed,
        config_path=SITL_CONFIG if sih else None,
        timing=_timing(seed),
        stop_at_route=True,
        timeout_s=40.0,
    )


def test_that_on_the_px4_like_vehicle_the_tilt_bias_takes_out_most_of_ekf2s_tilt_error() -> None:
    # sih-quad flies EKF2's tilt error: PX4 holds its estimate at our setpoint, ~0.9 deg (std) off the truth
    # for seconds at a time (real PX4 on SIH: roll mean -0.95 deg, std 0.56-1.19). The camera's marker
    # attitude shows it; what the core estimates of it must leave well under the error itself.
    r = fly("sih-quad", SHORT_HOP, seed=0, config_path=SITL_CONFIG)
    assert r.completed, r.outcome
    tr = r.trace
    air = np.asarray(tr["airborne"])
    err, bias = np.asarray(tr["tilt_error"])[air], np.asarray(tr["tilt_bias"])[air]
    spread = float(np.linalg.norm(np.std(err, axis=0)))
    left = float(np.linalg.norm(np.std(err - bias, axis=0)))
    assert spread > math.radians(0.5), "the vehicle must fly a tilt error for this test to mean anything"
    assert left < 0.65 * spread, f"tilt error {math.degrees(spread):.2f} deg, left {math.degrees(left):.2f}"
    assert float(np.max(np.abs(np.mean(err - bias, axis=0)))) < math.radians(0.2)
    off = fly(
        "sih-quad",
        SHORT_HOP,
        seed=0,
        config_path=SITL_CONFIG,
        overrides=["estimator.tilt_bias.enabled=false"],
    )
    assert np.all(np.asarray(off.trace["tilt_bias"])[np.asarray(off.trace["airborne"])] == 0.0)


@pytest.mark.slow
def test_that_every_one_of_thirty_take_offs_with_varied_seeds_and_timing_reaches_the_route() -> None:
    with ProcessPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(_take_off, range(N_TAKEOFFS)))
    failed = [(seed, r.outcome) for seed, r in enumerate(results) if not r.reached_route]
    assert not failed, f"{len(failed)} of {N_TAKEOFFS} take-offs never reached the route: {failed}"
    for seed, r in enumerate(results):
        tr = r.trace
        grounded = np.isin(tr["kind"], [SetpointKind.IDLE.value, SetpointKind.LIFT_OFF.value])
        assert grounded.any(), f"seed {seed}: the take-off never went through the ground phases"
        # The vehicle leaves the ground level: no tilt is commanded while it stands on it.
        assert np.all(np.abs(tr["cmd"][grounded]) == 0.0), f"seed {seed}: tilt commanded on the ground"
        # And it leaves it where it stood: the lift-off drifts no more than a few centimetres. On sih-quad
        # PX4 flies its own attitude estimate, up to ~2 deg off the truth, until the disturbance states have
        # seen the push: real PX4 lift-offs of route A drifted 58-132 mm (16 flights), hence 0.15 m there.
        route_start = int(np.argmax(tr["state"] == FlightState.ROUTE.value))
        drift = np.linalg.norm(tr["true"][:route_start, :2] - tr["true"][0, :2], axis=1)
        bound = 0.15 if seed % 3 == 2 else 0.1
        assert float(np.max(drift[tr["t"][:route_start] < r.first("at the route's start") - 2.0])) < bound


@pytest.mark.slow
def test_that_the_hover_thrust_estimate_learns_nothing_on_the_ground_and_the_truth_in_the_air() -> None:
    # The configured hover thrust (0.45) is wrong: the vehicle hovers at 0.5. On the ground the legs carry
    # what the thrust does not, which must not be learnt; in the air the estimate must find the truth.
    r = fly("paper-fig4", SHORT_HOP, seed=7, overrides=["vehicle.hover_thrust=0.45"], timeout_s=60.0)
    assert r.completed, r.outcome
    tr = r.trace
    first_air = int(np.argmax(tr["airborne"]))
    assert np.all(tr["hover"][:first_air] == 0.45)
    assert abs(float(tr["hover"][-200]) - 0.5) < 0.02  # learnt on the route


@pytest.mark.slow
def test_that_the_hover_thrust_estimate_learns_nothing_from_stale_imu_samples() -> None:
    # Real PX4 with the daemon starved of CPU: IMU samples 100-340 ms old, paired with the thrust of a
    # climb's ramp, taught the estimator 0.62 for a true 0.49; the vehicle climbed out of the camera's view.
    # Telemetry 120-250 ms late all the way: whatever it learns must not come from those samples.
    late = PipelineTiming(downlink_delay_s=(0.12, 0.25))
    r = fly("sih-quad", SHORT_HOP, seed=1, config_path=SITL_CONFIG, timing=late, stop_at_route=True)
    assert r.reached_route, r.outcome
    assert np.all(r.trace["hover"] == 0.49)  # the configured value, untouched
    # With fresh samples it learns, and stays near the truth through the same take-off.
    r = fly("sih-quad", SHORT_HOP, seed=1, config_path=SITL_CONFIG, stop_at_route=True)
    air = r.trace["hover"][r.trace["airborne"]]
    assert np.any(air != 0.49) and float(np.max(np.abs(air - 0.49))) < 0.04


def _status(mode: str, armed: bool, landed: bool) -> AutopilotStatus:
    return AutopilotStatus(link_ok=True, mode=mode, armed=armed, landed=landed)


def test_that_engaging_streams_idle_on_the_ground_but_a_holding_command_in_the_air() -> None:
    m, route = load_and_plan(SHORT_HOP)
    for landed, expected in ((True, SetpointKind.IDLE), (False, SetpointKind.TRACK)):
        config = load_config(overrides=["executive.engage=pilot"])
        core = FlightCore(flight_params(config), control_law(config))
        z = 0.0 if landed else 1.0
        kinds, commands = [], []
        for k in range(200):
            t = k * 0.01
            fixes = ()
            if k % 5 == 0:
                fixes = (PositionFix(t, np.array([0.0, 0.0, z]), np.eye(3) * 1e-4),)
            att = AttitudeSample(t, np.zeros(3), np.zeros(3)) if k % 2 == 0 else None
            cmds: tuple[LoadPlan | Start, ...] = ()
            if k == 1:
                cmds = (LoadPlan(mission_plan(m, route)),)
            if k == 100:
                cmds = (Start(),)
            out = core.tick(TickInput(t, _status("POSCTL", True, landed), att, fixes, None, cmds))
            if out.decision.stream:
                kinds.append(out.kind)
                commands.append(out.command)
        assert kinds and set(kinds) == {expected}
        if expected is SetpointKind.IDLE:
            # Level, minimum thrust: what PX4 flies on the ground if it enters OFFBOARD before we know it.
            assert all(c is not None and c.roll_rad == 0.0 and c.pitch_rad == 0.0 for c in commands)
            assert all(c is not None and c.thrust_n == core.params.thrust.min_thrust_n for c in commands)
        else:
            # In the air (the pilot flew it up): a hold around the estimate, with hover thrust.
            hover_n = core.params.ekf.model.mass_kg * core.params.ekf.model.gravity_m_s2
            assert all(c is not None and abs(c.thrust_n - hover_n) < 0.2 * hover_n for c in commands)


def test_that_the_velocity_is_held_at_zero_while_landed_and_not_taking_off() -> None:
    config = load_config()
    rng = np.random.default_rng(2)
    peaks = {}
    for sigma in (0.0, 0.05):
        params = replace(flight_params(config), zero_velocity_sigma_m_s=sigma)
        core = FlightCore(params, control_law(config))
        speeds = []
        for k in range(400):
            t = k * 0.01
            fixes = ()
            if k % 5 == 0:  # 4 m below the camera: 1 cm lateral, 4 cm range noise
                noise = rng.standard_normal(3) * [0.01, 0.01, 0.04]
                fixes = (PositionFix(t - 0.1, noise, np.diag([0.01, 0.01, 0.04]) ** 2),)
            att = AttitudeSample(t, np.zeros(3), np.zeros(3)) if k % 2 == 0 else None
            out = core.tick(TickInput(t, _status("AUTO.LOITER", False, True), att, fixes))
            if out.state is not None and k > 100:
                speeds.append(float(np.linalg.norm(out.state.velocity_m_s)))
        peaks[sigma] = max(speeds)
    assert peaks[0.05] < 0.05 < peaks[0.0], peaks  # without it the fixes' noise reads as motion
    assert math.isfinite(peaks[0.0])


#: Moments of route A (26.4 s long) for the 2 s camera dropout, s after its start: straights and turns.
DROPOUT_MOMENTS_S = (4.0, 8.0, 12.0, 16.0, 20.0)


def _dropout(args: tuple[float, float]) -> tuple[float, float]:
    """Return (estimate drift, tracking error) maxima, m, over a 2 s camera dropout at ``start_s`` into route
    A on sih-quad, flown with configs/sitl.yaml and the coasting rule after ``coast_after_s`` (0: off)."""
    start_s, coast_after_s = args
    r = fly(
        "sih-quad",
        ROOT / "configs" / "missions" / "route-a.yaml",
        seed=1,
        config_path=SITL_CONFIG,
        overrides=[f"estimator.coast.after_s={coast_after_s}"],
        timing=replace(_timing(1), stall_probability=0.0, dropouts=((start_s, 2.0),)),
        timeout_s=19.0 + start_s,  # the route starts ~16 s in: stop 0.5 s after the gap
    )
    tr = r.trace
    t = tr["t"]
    route_start = float(t[np.argmax(tr["state"] == FlightState.ROUTE.value)])
    gap = (t >= route_start + start_s) & (t <= route_start + start_s + 2.5)
    assert gap.any() and np.all(tr["state"][gap] == FlightState.ROUTE.value), r.outcome
    drift = np.linalg.norm(tr["est"][gap] - tr["true"][gap], axis=1)
    track = np.linalg.norm(tr["true"][gap] - tr["ref"][gap], axis=1)
    return float(np.max(drift)), float(np.max(track))


@pytest.mark.slow
def test_that_a_2_s_camera_dropout_on_the_px4_like_vehicle_coasts_on_the_disturbances_recent_mean() -> None:
    # Real PX4 (EKF2's tilt error, which sih-quad flies; configs/sitl.yaml's fast disturbance states): the
    # 2 s dropout 8 s into route A cost 0.56 / 0.62 m of tracking when the prediction flew on the last
    # fix's noisy disturbance. Searched over the route's moments, the worst must stay under what the tilt
    # error's own wander allows (0.9 deg, 3 s: ~0.1-0.15 m per 2 s at one sigma).
    # 20 such dropouts (these 5 moments x seeds 1-4): drift median 382 mm, max 753 mm flown on the last
    # value; coasting on the mean of the last 1 s of fixes, median 275 mm, max 360 mm (this seed: 502 / 350).
    with ProcessPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(_dropout, [(s, 0.25) for s in DROPOUT_MOMENTS_S]))
    drifts = {s: round(d, 3) for s, (d, _) in zip(DROPOUT_MOMENTS_S, results, strict=True)}
    assert max(drifts.values()) < 0.45, f"estimate drift (m) per dropout moment (s into the route): {drifts}"
