"""Truth trajectories: exact kinematics, profile ranges, rest handling, determinism.

The helpers here (quaternion product, C_bn, Euler angles) are written independently of the code
under test so that the checks are not circular.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.sim.truth import (
    ATTITUDE_RAMP_S,
    GRAVITY_M_S2,
    PROFILES,
    SPEED_RAMP_S,
    Truth,
    _draw_profile,
    _Grid,
    make_truth,
)


def qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of (n, 4) scalar-first quaternions."""
    pw, px, py, pz = p.T
    qw, qx, qy, qz = q.T
    return np.stack([pw * qw - px * qx - py * qy - pz * qz,
                     pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw], axis=1)


def c_nb(q: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotation body → NED from q_nb (v_n = q ⊗ v_b ⊗ q*)."""
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)


def euler_zyx(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, unwrapped heading) in rad from q_nb."""
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    heading = np.unwrap(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    return roll, pitch, heading


def central_4(x: np.ndarray, h: float) -> np.ndarray:
    """Fourth-order central difference along axis 0 (drops two samples at each end)."""
    out: np.ndarray = (-x[4:] + 8 * x[3:-1] - 8 * x[1:-3] + x[:-4]) / (12 * h)
    return out


def gravity_only_f_b(q: np.ndarray) -> np.ndarray:
    """−C_bn g_n: the specific force of a vehicle at rest."""
    g_n = np.array([0.0, 0.0, GRAVITY_M_S2])
    out: np.ndarray = -np.einsum("kji,j->ki", c_nb(q), g_n)
    return out


def truth(profile: str, seed: int = 3, duration_s: float = 60.0, fs: float = 1000.0,
          rest_s: float = 0.0) -> Truth:
    return make_truth(profile, duration_s, fs, np.random.default_rng(seed), rest_s=rest_s)


# --------------------------------------------------------------------------------------------
# Arguments and grid


def test_unknown_profile_names_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="paper, level, static, aggressive"):
        make_truth("loop", 10.0, 100.0, np.random.default_rng(0))


@pytest.mark.parametrize(("duration_s", "fs", "rest_s"), [
    (0.0, 100.0, 0.0), (-1.0, 100.0, 0.0), (float("nan"), 100.0, 0.0), (10.0, 0.0, 0.0),
    (10.0, float("inf"), 0.0), (10.0, 100.0, -1.0), (0.01, 100.0, 0.0)])
def test_bad_arguments_raise(duration_s: float, fs: float, rest_s: float) -> None:
    with pytest.raises(ValueError):
        make_truth("paper", duration_s, fs, np.random.default_rng(0), rest_s=rest_s)


@pytest.mark.parametrize("profile", PROFILES)
def test_grid_shapes_and_unit_quaternion(profile: str) -> None:
    tr = truth(profile, duration_s=10.0, fs=250.0)
    n = 2500
    assert tr.sample_rate_hz == 250.0
    np.testing.assert_array_equal(tr.t_s, np.arange(n) / 250.0)
    assert tr.omega_b_rad_s.shape == tr.omega_dot_b_rad_s2.shape == tr.f_b_m_s2.shape == (n, 3)
    assert tr.q_nb.shape == (n, 4)
    for a in (tr.t_s, tr.omega_b_rad_s, tr.omega_dot_b_rad_s2, tr.q_nb, tr.f_b_m_s2):
        assert a.dtype == np.float64 and a.flags.c_contiguous
    np.testing.assert_allclose(np.linalg.norm(tr.q_nb, axis=1), 1.0, atol=1e-14)


# --------------------------------------------------------------------------------------------
# Exact kinematics


CASES = [(p, r) for p in PROFILES for r in (0.0, 3.0)]


@pytest.mark.parametrize(("profile", "rest_s"), CASES)
def test_omega_is_the_derivative_of_the_quaternion(profile: str, rest_s: float) -> None:
    tr = truth(profile, rest_s=rest_s)
    h = 1.0 / tr.sample_rate_hz
    q = tr.q_nb[2:-2]
    omega_num = 2.0 * qmul(q * np.array([1.0, -1.0, -1.0, -1.0]), central_4(tr.q_nb, h))[:, 1:]
    # Stencil error is O(h⁴) on smooth stretches and O(h²·jump of the 3rd derivative) at the C²
    # window edges: a few 1e-8 rad/s at 1 kHz.
    np.testing.assert_allclose(omega_num, tr.omega_b_rad_s[2:-2], rtol=0, atol=5e-7)


@pytest.mark.parametrize(("profile", "rest_s"), CASES)
def test_omega_dot_integrates_to_omega(profile: str, rest_s: float) -> None:
    # Simpson over each pair of steps: ω(t+2h) − ω(t) = h/3·(ω̇(t) + 4ω̇(t+h) + ω̇(t+2h)) + O(h⁵),
    # about 1e-14 here on smooth stretches.  The C² window edges put a kink in ω̇ (a jump J in
    # ω̈ of at most ~8 rad/s³) where one interval is off by up to J·h²/6 ≈ 1.3e-8 rad/s at
    # 10 kHz; the tolerance still resolves an error of 1.5e-4 rad/s² in ω̇.
    tr = truth(profile, fs=10_000.0, rest_s=rest_s)
    h = 1.0 / tr.sample_rate_hz
    w, wd = tr.omega_b_rad_s, tr.omega_dot_b_rad_s2
    simpson = h / 3.0 * (wd[:-2] + 4.0 * wd[1:-1] + wd[2:])
    np.testing.assert_allclose(w[2:] - w[:-2], simpson, rtol=0, atol=3e-8)


def test_omega_dot_matches_finite_difference_on_a_smooth_profile() -> None:
    tr = truth("aggressive")
    fd = central_4(tr.omega_b_rad_s, 1.0 / tr.sample_rate_hz)
    np.testing.assert_allclose(fd, tr.omega_dot_b_rad_s2[2:-2], rtol=0, atol=1e-8)


@pytest.mark.parametrize(("profile", "rest_s"), CASES)
def test_specific_force_is_acceleration_minus_gravity(profile: str, rest_s: float) -> None:
    # Rebuild v_b from the same draw, take v_n = C_nb v_b and check a_n = v̇_n = C_nb f_b + g_n.
    seed, fs, duration_s = 5, 1000.0, 40.0 + rest_s
    tr = truth(profile, seed=seed, duration_s=duration_s, fs=fs, rest_s=rest_s)
    drawn = _draw_profile(profile, duration_s - rest_s, np.random.default_rng(seed))
    n = tr.t_s.shape[0]
    _, velocity = drawn.evaluate(_Grid(-rest_s, 1.0 / fs, n))
    v_b = np.stack([v.x for v in velocity], axis=1)
    if rest_s > 0:  # the same speed ramp as make_truth: zero before τ = 0, full after SPEED_RAMP_S
        u = np.clip((tr.t_s - rest_s) / SPEED_RAMP_S, 0.0, 1.0)
        v_b *= (u**3 * (6 * u**2 - 15 * u + 10))[:, None]
    rot = c_nb(tr.q_nb)
    v_n = np.einsum("kij,kj->ki", rot, v_b)
    a_n = np.einsum("kij,kj->ki", rot, tr.f_b_m_s2) + np.array([0.0, 0.0, GRAVITY_M_S2])
    np.testing.assert_allclose(central_4(v_n, 1.0 / fs), a_n[2:-2], rtol=0, atol=1e-6)


def test_static_is_at_rest_with_small_tilt() -> None:
    for seed in range(5):
        tr = truth("static", seed=seed, duration_s=5.0, fs=100.0)
        assert not tr.omega_b_rad_s.any() and not tr.omega_dot_b_rad_s2.any()
        np.testing.assert_array_equal(tr.q_nb, np.broadcast_to(tr.q_nb[0], tr.q_nb.shape))
        np.testing.assert_allclose(tr.f_b_m_s2, gravity_only_f_b(tr.q_nb), rtol=0, atol=1e-12)
        roll, pitch, _ = euler_zyx(tr.q_nb[:1])
        assert abs(roll[0]) <= np.radians(5) and abs(pitch[0]) <= np.radians(5)
    headings = [euler_zyx(truth("static", seed=s, duration_s=1.0, fs=10.0).q_nb[:1])[2][0]
                for s in range(20)]
    assert np.ptp(headings) > np.pi  # random heading, not a fixed one


# --------------------------------------------------------------------------------------------
# Profile ranges (600 s at 50 Hz, several seeds)


def _stats(profile: str, seed: int) -> tuple[Truth, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    tr = truth(profile, seed=seed, duration_s=600.0, fs=50.0)
    rms = np.sqrt(np.mean(tr.omega_b_rad_s**2, axis=0))
    roll, pitch, heading = euler_zyx(tr.q_nb)
    return tr, rms, roll, pitch, heading


@pytest.mark.parametrize("seed", range(4))
def test_paper_profile_manoeuvres_on_every_axis(seed: int) -> None:
    tr, rms, roll, pitch, heading = _stats("paper", seed)
    # "a few tenths of a rad/s on every axis" (rms 0.3–0.7, peaks below 1.6 rad/s)
    assert np.all((rms > 0.3) & (rms < 0.75)), rms
    peak = np.abs(tr.omega_b_rad_s).max(axis=0)
    assert np.all((peak > 0.6) & (peak < 1.6)), peak
    assert np.radians(30) < np.abs(roll).max() < np.radians(55)
    assert np.radians(17) < np.abs(pitch).max() < np.radians(36)
    assert np.ptp(heading) > np.radians(180)  # heading keeps turning through large angles
    # continuous manoeuvring from t = 0: already turning within the first ten seconds
    assert np.abs(tr.omega_b_rad_s[:500]).max() > 0.05


@pytest.mark.parametrize("seed", range(4))
def test_level_profile_is_straight_with_coordinated_turns(seed: int) -> None:
    tr, _, roll, pitch, _ = _stats("level", seed)
    straight = np.abs(roll) < np.radians(3)
    assert straight.mean() > 0.5  # mostly straight flight
    turbulence = np.sqrt(np.mean(tr.omega_b_rad_s[straight] ** 2, axis=0))
    assert np.all((turbulence > 0.005) & (turbulence < 0.04)), turbulence
    assert np.radians(18) < np.abs(roll).max() < np.radians(32)
    assert np.abs(pitch).max() < np.radians(8)
    # about one turn a minute: count entries into a bank beyond 15 deg
    banked = np.abs(roll) > np.radians(15)
    turns = np.count_nonzero(banked[1:] & ~banked[:-1]) + int(banked[0])
    assert 7 <= turns <= 12, turns
    # coordinated: in a steady turn the lateral specific force is only turbulence and sway
    # (an uncoordinated 20–30 deg bank would leave g·sin(bank) = 3.4–4.9 m/s²)
    steady = np.abs(roll) > np.radians(19)
    assert abs(tr.f_b_m_s2[steady, 1].mean()) < 0.3
    assert np.abs(tr.f_b_m_s2[steady, 1]).max() < 2.0


@pytest.mark.parametrize("seed", range(4))
def test_aggressive_profile_rates_and_pitch_bound(seed: int) -> None:
    tr, rms, _, pitch, _ = _stats("aggressive", seed)
    assert np.all((rms > 0.4) & (rms < 1.5)), rms
    assert np.abs(tr.omega_b_rad_s).max() < 3.0
    assert np.abs(pitch).max() < np.radians(60)


# --------------------------------------------------------------------------------------------
# Rest at the start


@pytest.mark.parametrize("profile", PROFILES)
def test_rest_is_exactly_still_then_continuous(profile: str) -> None:
    fs, rest_s = 200.0, 5.0
    tr = truth(profile, duration_s=30.0, fs=fs, rest_s=rest_s)
    still = tr.t_s <= rest_s
    assert not tr.omega_b_rad_s[still].any() and not tr.omega_dot_b_rad_s2[still].any()
    np.testing.assert_array_equal(tr.q_nb[still], np.broadcast_to(tr.q_nb[0], tr.q_nb[still].shape))
    np.testing.assert_allclose(tr.f_b_m_s2[still], gravity_only_f_b(tr.q_nb[still]), rtol=0, atol=1e-12)
    # continuity: no sample-to-sample step larger than max|ω̇|·h (resp. max|ω̈|·h) around the end
    h = 1.0 / fs
    k = int(rest_s * fs)
    w = tr.omega_b_rad_s[k - 20:k + 400]
    wd = tr.omega_dot_b_rad_s2[k - 20:k + 400]
    assert np.abs(np.diff(w, axis=0)).max() <= np.abs(wd).max() * h * 1.01 + 1e-15
    assert np.abs(tr.omega_b_rad_s[k + 1]).max() < 1e-6  # starts from rest, not at full rate


@pytest.mark.parametrize("profile", ["paper", "level", "aggressive"])
def test_rest_then_the_same_profile_shifted(profile: str) -> None:
    # The rest holds the attitude of the start of motion; once the ramps are over, the motion
    # is the un-rested profile shifted by rest_s (same seed, same motion length).
    fs, rest_s, motion_s = 100.0, 4.0, 30.0
    moving = truth(profile, seed=9, duration_s=motion_s, fs=fs)
    rested = truth(profile, seed=9, duration_s=motion_s + rest_s, fs=fs, rest_s=rest_s)
    k = int(rest_s * fs)
    np.testing.assert_allclose(rested.q_nb[:k + 1], np.broadcast_to(moving.q_nb[0], (k + 1, 4)),
                               rtol=0, atol=1e-12)
    j = int(ATTITUDE_RAMP_S * fs)
    np.testing.assert_allclose(rested.q_nb[k + j:], moving.q_nb[j:], rtol=0, atol=1e-9)
    np.testing.assert_allclose(rested.omega_b_rad_s[k + j:], moving.omega_b_rad_s[j:], rtol=0, atol=1e-9)
    j = int(SPEED_RAMP_S * fs)
    np.testing.assert_allclose(rested.f_b_m_s2[k + j:], moving.f_b_m_s2[j:], rtol=0, atol=1e-9)


def test_rest_longer_than_duration_is_all_rest() -> None:
    tr = truth("aggressive", duration_s=3.0, fs=100.0, rest_s=10.0)
    assert not tr.omega_b_rad_s.any()
    np.testing.assert_allclose(tr.f_b_m_s2, gravity_only_f_b(tr.q_nb), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------------
# Determinism


@pytest.mark.parametrize("profile", PROFILES)
def test_same_seed_same_truth_different_seed_different(profile: str) -> None:
    a, b, c = (truth(profile, seed=s, duration_s=20.0, fs=100.0, rest_s=1.0) for s in (1, 1, 2))
    for name in ("t_s", "omega_b_rad_s", "omega_dot_b_rad_s2", "q_nb", "f_b_m_s2"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.q_nb, c.q_nb)
    assert not np.array_equal(a.f_b_m_s2, c.f_b_m_s2)
