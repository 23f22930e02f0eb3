"""The fixed_wing, fixed_wing_cruise and calibration_poses profiles, and Earth rate in the truth."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion import EARTH_RATE_RAD_S
from companion.errors import ConfigError
from companion.sim.scenario import parse_scenario
from companion.sim.truth import PROFILES, _draw_profile, _Grid, make_truth
from tests.test_sim_truth import c_nb, central_4, gravity_only_f_b


def test_fixed_wing_velocity_is_along_x_at_the_airspeed_and_f_carries_omega_cross_v() -> None:
    fs, seed = 200.0, 4
    for airspeed in (15.0, 30.0):
        tr = make_truth("fixed_wing", 120.0, fs, np.random.default_rng(seed), airspeed_m_s=airspeed)
        drawn = _draw_profile("fixed_wing", 120.0, np.random.default_rng(seed), airspeed)
        _, velocity = drawn.evaluate(_Grid(0.0, 1.0 / fs, tr.t_s.shape[0]))
        assert not velocity[1].x.any() and not velocity[2].x.any()
        assert abs(float(np.mean(velocity[0].x)) - airspeed) < 1.0
        # f + g_b − v̇ = ω × (V, 0, 0) = (0, ω_z V, −ω_y V): pitch rate shows as normal load.
        g_b = -gravity_only_f_b(tr.q_nb)
        rest = tr.f_b_m_s2 + g_b
        rest[:, 0] -= velocity[0].dx
        v = velocity[0].x
        np.testing.assert_allclose(rest, np.stack([0 * v, tr.omega_b_rad_s[:, 2] * v,
                                                   -tr.omega_b_rad_s[:, 1] * v], axis=1), atol=1e-9)


def test_fixed_wing_manoeuvres_like_aggressive_and_the_rates_load_the_specific_force() -> None:
    for seed in range(3):
        tr = make_truth("fixed_wing", 120.0, 100.0, np.random.default_rng(seed))
        rms = np.sqrt(np.mean(tr.omega_b_rad_s**2, axis=0))
        assert np.all(rms > 0.3) and np.abs(tr.omega_b_rad_s).max() < 3.0
        # ω × v at 15 m/s: the lateral and normal specific force swing by several m/s²
        assert np.std(tr.f_b_m_s2[:, 1]) > 3.0 and np.std(tr.f_b_m_s2[:, 2]) > 3.0


def test_fixed_wing_cruise_turns_are_coordinated_and_the_legs_gentle() -> None:
    fs, airspeed = 100.0, 15.0
    for seed in range(3):
        tr = make_truth("fixed_wing_cruise", 300.0, fs, np.random.default_rng(seed), airspeed_m_s=airspeed)
        drawn = _draw_profile("fixed_wing_cruise", 300.0, np.random.default_rng(seed), airspeed)
        euler, velocity = drawn.evaluate(_Grid(0.0, 1.0 / fs, tr.t_s.shape[0]))
        assert not velocity[1].x.any() and not velocity[2].x.any()  # along x_b: no sideslip
        assert len(drawn.turns) >= 5
        for turn in drawn.turns:
            assert math.radians(20.0) <= abs(turn.bank_rad) <= math.radians(45.0)
            assert turn.yaw_rate_rad_s == pytest.approx(9.80665 * math.tan(turn.bank_rad) / airspeed)
            # At full bank the specific force is the load factor along −z_b and no side force:
            # f_y = ψ̇ V cos φ cos θ − g sin φ cos θ = 0, f_z = −g cos θ / cos φ, up to the
            # turbulence and the slow climbs (their pitch rate, ±0.04 rad/s, gives ∓q V ≈ 0.6 m/s²).
            i0 = round((turn.start_s + turn.transition_s + 1.0) * fs)
            i1 = round((turn.start_s + turn.transition_s + turn.hold_s - 1.0) * fs)
            if i1 <= i0 or i1 >= tr.t_s.shape[0]:
                continue
            bank = euler[0].x[i0:i1]
            assert np.median(np.abs(tr.f_b_m_s2[i0:i1, 1])) < 0.5
            pitch = euler[1].x[i0:i1]
            np.testing.assert_allclose(np.median(tr.f_b_m_s2[i0:i1, 2] * np.cos(bank) / np.cos(pitch)),
                                       -9.80665, atol=0.7)
        # the straight legs are gentle: most of the time |ω| stays under a few tenths of rad/s, and
        # there is no aerobatics anywhere
        assert np.abs(tr.omega_b_rad_s).max() < 1.0
        assert np.abs(tr.f_b_m_s2[:, 1]).max() < 3.0


def test_calibration_poses_hold_still_in_every_face() -> None:
    fs = 100.0
    tr = make_truth("calibration_poses", 65.0, fs, np.random.default_rng(7))
    still = ~np.any(tr.omega_b_rad_s != 0.0, axis=1)
    edges = np.diff(np.concatenate(([0], still.astype(int), [0])))
    lengths = (np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)) / fs
    assert np.sum(lengths >= 2.5) >= 12
    up = -tr.f_b_m_s2[still] / np.linalg.norm(tr.f_b_m_s2[still], axis=1, keepdims=True)  # g direction
    for axis in np.vstack((np.eye(3), -np.eye(3))):
        assert np.max(up @ axis) > math.cos(math.radians(12.0)), axis
    # at rest the specific force is gravity alone (hand turns about O: no translation)
    np.testing.assert_allclose(tr.f_b_m_s2[still], gravity_only_f_b(tr.q_nb[still]), atol=1e-12)


@pytest.mark.parametrize("profile", PROFILES)
def test_earth_rate_leaves_the_motion_and_adds_inertial_rate(profile: str) -> None:
    fs, lat = 500.0, 47.4
    plain = make_truth(profile, 20.0, fs, np.random.default_rng(3), rest_s=1.0)
    earth = make_truth(profile, 20.0, fs, np.random.default_rng(3), rest_s=1.0, latitude_deg=lat)
    assert plain.earth_rate_b_rad_s is None
    assert np.shares_memory(plain.inertial_rate(), plain.omega_b_rad_s)  # a view, no copy
    np.testing.assert_array_equal(plain.q_nb, earth.q_nb)
    np.testing.assert_array_equal(plain.omega_b_rad_s, earth.omega_b_rad_s)
    assert earth.earth_rate_b_rad_s is not None
    # Ω^b rotated back to NED is Ω_E (cos φ, 0, −sin φ) at every sample
    omega_n = np.einsum("kij,kj->ki", c_nb(earth.q_nb), earth.earth_rate_b_rad_s)
    phi = math.radians(lat)
    np.testing.assert_allclose(omega_n, np.broadcast_to(EARTH_RATE_RAD_S * np.array(
        [math.cos(phi), 0.0, -math.sin(phi)]), omega_n.shape), rtol=0, atol=1e-15)
    np.testing.assert_allclose(earth.inertial_rate(), earth.omega_b_rad_s + earth.earth_rate_b_rad_s, atol=0)
    # ω̇_ib − ω̇_nb is the derivative of Ω^b, which turns with the body: −ω_nb × Ω^b
    turning = earth.inertial_rate_dot() - earth.omega_dot_b_rad_s2
    np.testing.assert_allclose(turning, -np.cross(earth.omega_b_rad_s, earth.earth_rate_b_rad_s),
                               rtol=0, atol=1e-15)
    np.testing.assert_allclose(central_4(earth.earth_rate_b_rad_s, 1.0 / fs), turning[2:-2], rtol=0, atol=1e-9)
    # Coriolis: the specific force gains 2 Ω^b × v_b (zero for the still profiles)
    drawn = _draw_profile(profile, 19.0, np.random.default_rng(3))
    delta = earth.f_b_m_s2 - plain.f_b_m_s2
    assert np.abs(delta).max() <= 2.0 * EARTH_RATE_RAD_S * 40.0
    if profile in ("static", "calibration_poses"):
        assert not delta.any()
    else:
        assert drawn.velocity[0].offset > 0 and np.abs(delta).max() > 0


def test_scenario_keys_airspeed_and_latitude() -> None:
    here = Path(".")
    sc = parse_scenario({"profile": "fixed_wing", "airspeed_m_s": 22, "latitude_deg": -33.9}, "x", here)
    assert sc.airspeed_m_s == 22.0 and sc.latitude_deg == -33.9
    assert parse_scenario({"profile": "paper"}, "p", here).latitude_deg is None
    with pytest.raises(ConfigError, match="airspeed_m_s: only the fixed_wing"):
        parse_scenario({"profile": "paper", "airspeed_m_s": 15}, "p", here)
    with pytest.raises(ConfigError, match="latitude_deg"):
        parse_scenario({"profile": "paper", "latitude_deg": 91}, "p", here)
    with pytest.raises(ValueError, match="airspeed_m_s"):
        make_truth("fixed_wing", 10.0, 100.0, np.random.default_rng(0), airspeed_m_s=0.0)
