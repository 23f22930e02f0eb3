"""Exact, smooth rigid-body truth trajectories for the simulator (docs/design.md §5).

The attitude is defined analytically as ZYX Euler angles φ(t), θ(t), ψ(t) built from sums of
sinusoids (plus, for ``level``, smooth-step turn windows; for ``calibration_poses``, smooth steps
between still poses), each with analytic first and second derivatives.  Body rate and angular
acceleration then follow exactly from the Euler kinematics, so ``omega_b`` is the true derivative
of ``q_nb`` and ``omega_dot_b`` the true derivative of ``omega_b`` (no numerical differentiation
anywhere).  Body velocity is analytic as well, and the
specific force at O is ``f_b = v̇_b + ω × v_b − C_bn g_n``.

With a latitude φ the Earth turns under the vehicle: the attitude still integrates ω_nb (rate
relative to NED, taken as fixed to the Earth at one point), but the sensors see inertial rate
ω_ib = ω_nb + C_bn Ω_ie^n with Ω_ie^n = Ω_E (cos φ, 0, −sin φ), and the specific force gains the
Coriolis term 2 Ω_ie^b × v_b (the centripetal part of the Earth's rotation is inside g).

Everything is vectorised over samples (in cache-sized chunks, so the peak memory is the output
arrays); randomness comes only from the generator passed in, and all of it is drawn up front.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion import EARTH_RATE_RAD_S, STANDARD_GRAVITY_M_S2
from companion.records import record

FloatArray = NDArray[np.float64]

GRAVITY_M_S2 = STANDARD_GRAVITY_M_S2  # magnitude of g_n = (0, 0, g) in NED
PROFILES = ("paper", "level", "static", "aggressive", "fixed_wing", "fixed_wing_cruise", "calibration_poses")
AIRSPEED_PROFILES = ("fixed_wing", "fixed_wing_cruise")  # the profiles that fly at an airspeed
DEFAULT_AIRSPEED_M_S = 15.0  # fixed_wing, fixed_wing_cruise: airspeed when the scenario gives none

# After a rest, the Euler-angle deviations are blended in over this long with a quintic
# smooth step, which is C² so ω and ω̇ stay continuous (and exact).
ATTITUDE_RAMP_S = 2.0
# The speed ramps up over a longer window so the launch acceleration stays modest:
# the quintic's peak slope is 1.875/T, i.e. 7.5 m/s² for 20 m/s over 5 s.
SPEED_RAMP_S = 5.0
_CHUNK = 1 << 15  # samples per vectorised chunk


@record
class Truth:
    """Sampled truth on the uniform grid ``t_s[k] = k / sample_rate_hz``."""

    t_s: FloatArray  # (n,) s
    omega_b_rad_s: FloatArray  # (n, 3) body rate, FRD
    omega_dot_b_rad_s2: FloatArray  # (n, 3) angular acceleration, exact derivative of omega_b
    q_nb: FloatArray  # (n, 4) attitude, Hamilton scalar first, unit norm
    f_b_m_s2: FloatArray  # (n, 3) specific force at the reference point O, body frame
    sample_rate_hz: float  # the grid's rate fs (kept exact, not re-derived from t_s)
    # (n, 3) Earth rate in body axes C_bn Ω_ie^n, or None when the Earth is taken as inertial.
    earth_rate_b_rad_s: FloatArray | None = None

    def inertial_rate(self, sl: slice = slice(None)) -> FloatArray:
        """ω_ib = ω_nb + Ω^b on a slice of the grid: what the gyro and the array sense.

        Without Earth rate this is the stored ω_nb itself (a view, no copy).
        """
        w = self.omega_b_rad_s[sl]
        return w if self.earth_rate_b_rad_s is None else w + self.earth_rate_b_rad_s[sl]

    def inertial_rate_dot(self, sl: slice = slice(None)) -> FloatArray:
        """ω̇_ib on a slice: d/dt C_bn = −[ω_nb]× C_bn, so ω̇_ib = ω̇_nb − ω_nb × Ω^b."""
        wd = self.omega_dot_b_rad_s2[sl]
        if self.earth_rate_b_rad_s is None:
            return wd
        return wd - np.cross(self.omega_b_rad_s[sl], self.earth_rate_b_rad_s[sl])


# --------------------------------------------------------------------------------------------
# Analytic signals


class _Signal(NamedTuple):
    """A scalar signal sampled on the grid with its exact first and second time derivatives."""

    x: FloatArray
    dx: FloatArray
    ddx: FloatArray


class _Band(NamedTuple):
    """One sinusoid to draw: amplitude and period ranges (period drawn log-uniformly).

    ``amp_is_rate`` means the amplitude range is that of the derivative (rad/s or m/s²), so the
    signal amplitude is amplitude / angular frequency.
    """

    amp_lo: float
    amp_hi: float
    period_lo_s: float
    period_hi_s: float
    amp_is_rate: bool = False


class _Grid(NamedTuple):
    """The uniform profile-time grid τ_k = tau0_s + k·step_s, k < n."""

    tau0_s: float
    step_s: float
    n: int

    def taus(self, i0: int = 0, i1: int | None = None) -> FloatArray:
        stop = self.n if i1 is None else i1
        return self.tau0_s + np.arange(i0, stop, dtype=np.float64) * self.step_s

    def first_at(self, tau_s: float) -> int:
        """First k with τ_k >= tau_s, clipped to [0, n] (±1 at a rounding tie, which is harmless
        because every windowed formula is exact on both sides of its edges)."""
        k = math.ceil((tau_s - self.tau0_s) / self.step_s)
        return min(max(k, 0), self.n)


def _sin_cos_on_grid(w_rad_s: float, phase_rad: float, grid: _Grid) -> tuple[FloatArray, FloatArray]:
    """sin and cos of w·τ_k + phase by angle addition over blocks of √n samples.

    One trig call per block and per in-block offset instead of two per sample (trig dominates
    the cost otherwise); the products are accurate to a few ulp.
    """
    block = max(1, math.isqrt(grid.n))
    n_blocks = -(-grid.n // block)
    outer = w_rad_s * (grid.tau0_s + np.arange(n_blocks) * (block * grid.step_s)) + phase_rad
    inner = (w_rad_s * grid.step_s) * np.arange(block)
    s_out, c_out = np.sin(outer)[:, None], np.cos(outer)[:, None]
    s_in, c_in = np.sin(inner), np.cos(inner)
    s = (s_out * c_in + c_out * s_in).reshape(-1)[: grid.n]
    c = (c_out * c_in - s_out * s_in).reshape(-1)[: grid.n]
    return s, c


@record
class _Sines:
    """offset + slope·τ + Σ_j amp_j sin(w_j τ + phase_j): drawn once, evaluated on any grid."""

    offset: float
    slope: float
    amp: tuple[float, ...]
    w_rad_s: tuple[float, ...]
    phase_rad: tuple[float, ...]

    def evaluate(self, grid: _Grid) -> _Signal:
        x = self.offset + self.slope * grid.taus() if self.slope else np.full(grid.n, self.offset)
        dx = np.full(grid.n, self.slope)
        ddx = np.zeros(grid.n)
        for amp, w, phase in zip(self.amp, self.w_rad_s, self.phase_rad, strict=True):
            s, c = _sin_cos_on_grid(w, phase, grid)
            x += amp * s
            dx += (amp * w) * c
            s *= amp * w * w
            ddx -= s
        return _Signal(x, dx, ddx)


def _constant(value: float) -> _Sines:
    return _Sines(value, 0.0, (), (), ())


def _draw_sines(bands: tuple[_Band, ...], rng: np.random.Generator, offset: float = 0.0,
                slope: float = 0.0) -> _Sines:
    amps: list[float] = []
    ws: list[float] = []
    phases: list[float] = []
    for band in bands:
        period_s = math.exp(rng.uniform(math.log(band.period_lo_s), math.log(band.period_hi_s)))
        w_rad_s = 2.0 * math.pi / period_s
        amp = float(rng.uniform(band.amp_lo, band.amp_hi))
        amps.append(amp / w_rad_s if band.amp_is_rate else amp)
        ws.append(w_rad_s)
        phases.append(float(rng.uniform(0.0, 2.0 * math.pi)))
    return _Sines(offset, slope, tuple(amps), tuple(ws), tuple(phases))


def _smoothstep(u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Quintic smooth step S(u) = 6u⁵ − 15u⁴ + 10u³ (0 before 0, 1 after 1), C² everywhere.

    Returns (∫₀ᵘ S, S, S', S'') with S' and S'' taken with respect to u.
    """
    v = np.clip(u, 0.0, 1.0)
    v2 = v * v
    one_minus = 1.0 - v
    integral = v2 * v2 * (v2 - 3.0 * v + 2.5) + np.maximum(u - 1.0, 0.0)
    s = v2 * v * (6.0 * v2 - 15.0 * v + 10.0)
    ds = 30.0 * v2 * one_minus * one_minus
    dds = 60.0 * v * one_minus * (1.0 - 2.0 * v)
    return integral, s, ds, dds


def _ramp_in(sig: _Signal, grid: _Grid, length_s: float, x0: float) -> None:
    """In place: x ← x0 + W·(x − x0) with W(τ) = S(τ/T), and its exact derivatives.

    W = 0 for τ <= 0 (x = x0 and both derivatives exactly 0) and W = 1 for τ >= T (x unchanged),
    so only the ramp itself is computed.
    """
    i0, i1 = grid.first_at(0.0), grid.first_at(length_s)
    sig.x[:i0] = x0
    sig.dx[:i0] = 0.0
    sig.ddx[:i0] = 0.0
    if i0 < i1:
        _, W, dW, ddW = _smoothstep(grid.taus(i0, i1) / length_s)
        dW /= length_s
        ddW /= length_s**2
        dev = sig.x[i0:i1] - x0
        dx = sig.dx[i0:i1].copy()
        sig.x[i0:i1] = x0 + W * dev
        sig.dx[i0:i1] = dW * dev + W * dx
        sig.ddx[i0:i1] = ddW * dev + 2.0 * dW * dx + W * sig.ddx[i0:i1]


class _Turn(NamedTuple):
    start_s: float  # profile time the roll-in begins
    hold_s: float  # time at full bank
    transition_s: float  # roll-in and roll-out each take this long
    bank_rad: float
    yaw_rate_rad_s: float  # steady turn rate at full bank


def _add_turn(roll: _Signal, yaw: _Signal, grid: _Grid, turn: _Turn) -> None:
    """Add one turn in place: bank = bank·w(τ) and ψ̇ = rate·w(τ).

    w = S((τ − t₀)/T) − S((τ − t₀ − T − hold)/T).  The rate is the steady coordinated-turn
    rate g·tan(bank)/V at the nominal speed, so only the transitions are not exactly coordinated.
    """
    T = turn.transition_s
    end_s = turn.start_s + 2.0 * T + turn.hold_s
    i0, i1 = grid.first_at(turn.start_s), grid.first_at(end_s)
    if i0 < i1:
        tau = grid.taus(i0, i1)
        up = _smoothstep((tau - turn.start_s) / T)
        down = _smoothstep((tau - (turn.start_s + T + turn.hold_s)) / T)
        w = up[1] - down[1]
        dw = (up[2] - down[2]) / T
        roll.x[i0:i1] += turn.bank_rad * w
        roll.dx[i0:i1] += turn.bank_rad * dw
        roll.ddx[i0:i1] += turn.bank_rad * (up[3] - down[3]) / T**2
        yaw.x[i0:i1] += turn.yaw_rate_rad_s * T * (up[0] - down[0])
        yaw.dx[i0:i1] += turn.yaw_rate_rad_s * w
        yaw.ddx[i0:i1] += turn.yaw_rate_rad_s * dw
    # After the turn the heading has changed by rate · (area of w) = rate · (T + hold).
    yaw.x[i1:] += turn.yaw_rate_rad_s * (T + turn.hold_s)


class _Step(NamedTuple):
    start_s: float  # profile time the move begins
    length_s: float  # the move takes this long
    delta_rad: tuple[float, float, float]  # change of (φ, θ, ψ)


def _septic_step(u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """S(u) = 35u⁴ − 84u⁵ + 70u⁶ − 20u⁷ on [0, 1], with S' and S'': C³, so a move that starts from
    rest has continuous angular jerk too (a hand turn starts gently)."""
    v = np.clip(u, 0.0, 1.0)
    w = 1.0 - v
    v2 = v * v
    s = v2 * v2 * (35.0 - 84.0 * v + 70.0 * v2 - 20.0 * v2 * v)
    ds = 140.0 * v2 * v * w * w * w
    dds = 420.0 * v2 * w * w * (1.0 - 2.0 * v)
    return s, ds, dds


def _add_step(sig: _Signal, grid: _Grid, start_s: float, length_s: float, delta: float) -> None:
    """In place: x += delta · S((τ − start)/T), with its exact derivatives (a C³ move)."""
    i0, i1 = grid.first_at(start_s), grid.first_at(start_s + length_s)
    if i0 < i1:
        S, dS, ddS = _septic_step((grid.taus(i0, i1) - start_s) / length_s)
        sig.x[i0:i1] += delta * S
        sig.dx[i0:i1] += (delta / length_s) * dS
        sig.ddx[i0:i1] += (delta / length_s**2) * ddS
    sig.x[i1:] += delta


# --------------------------------------------------------------------------------------------
# Profiles


@record
class _Spec:
    roll: tuple[_Band, ...]
    pitch: tuple[_Band, ...]
    yaw: tuple[_Band, ...]
    pitch_trim_rad: tuple[float, float]
    yaw_mean_rate_rad_s: tuple[float, float]  # magnitude range, sign drawn at random
    speed_m_s: tuple[float, float]
    surge: tuple[_Band, ...]  # m/s along x_b
    sway: tuple[_Band, ...]  # m/s along y_b
    heave: tuple[_Band, ...]  # m/s along z_b
    turns: bool = False


_DEG = math.pi / 180.0

_SPECS: dict[str, _Spec] = {
    # Manoeuvring UAV: rates of a few tenths of rad/s on every axis (rms about 0.35–0.5 rad/s):
    # roll 30–50 deg and pitch 20–30 deg in total amplitude, fast (1.5–6 s) plus slow (20–60 s)
    # components; heading keeps sweeping through large angles.
    "paper": _Spec(
        roll=(_Band(20 * _DEG, 30 * _DEG, 3.0, 6.0), _Band(10 * _DEG, 18 * _DEG, 20.0, 60.0)),
        pitch=(_Band(11 * _DEG, 15 * _DEG, 1.5, 3.0), _Band(6 * _DEG, 10 * _DEG, 3.0, 6.0),
               _Band(3 * _DEG, 5 * _DEG, 20.0, 60.0)),
        yaw=(_Band(0.3, 0.5, 10.0, 60.0, True), _Band(0.25, 0.4, 5.0, 20.0, True)),
        pitch_trim_rad=(0.0, 3 * _DEG),
        yaw_mean_rate_rad_s=(0.0, 0.05),
        speed_m_s=(18.0, 25.0),
        surge=(_Band(0.5, 2.0, 10.0, 60.0),),
        sway=(_Band(0.2, 0.8, 5.0, 30.0),),
        heave=(_Band(0.2, 0.8, 5.0, 30.0),),
    ),
    # Straight flight with ~0.02 rad/s turbulence and a coordinated turn about every 60 s.
    "level": _Spec(
        roll=tuple(_Band(0.008, 0.016, 0.5, 5.0, True) for _ in range(3)),
        pitch=tuple(_Band(0.008, 0.016, 0.5, 5.0, True) for _ in range(3)),
        yaw=tuple(_Band(0.008, 0.016, 0.5, 5.0, True) for _ in range(3)),
        pitch_trim_rad=(1 * _DEG, 4 * _DEG),
        yaw_mean_rate_rad_s=(0.0, 0.0),
        speed_m_s=(18.0, 25.0),
        surge=(_Band(0.1, 0.3, 5.0, 30.0),),
        sway=(_Band(0.05, 0.2, 2.0, 10.0),),
        heave=(_Band(0.05, 0.2, 2.0, 10.0),),
        turns=True,
    ),
    # Aerobatic: 0.5–1.5 rad/s on every axis with 1–10 s periods.  Pitch amplitudes sum to
    # at most 2·17 deg + trim 3 deg = 37 deg, so |θ| < 60 deg by construction.
    "aggressive": _Spec(
        roll=(_Band(0.5, 1.0, 1.5, 4.0, True), _Band(0.4, 0.8, 3.0, 10.0, True)),
        pitch=(_Band(10 * _DEG, 17 * _DEG, 1.0, 3.0), _Band(8 * _DEG, 17 * _DEG, 2.0, 6.0)),
        yaw=(_Band(0.4, 0.8, 2.0, 10.0, True), _Band(0.3, 0.6, 1.5, 5.0, True)),
        pitch_trim_rad=(0.0, 3 * _DEG),
        yaw_mean_rate_rad_s=(0.0, 0.1),
        speed_m_s=(10.0, 20.0),
        surge=(_Band(1.0, 3.0, 2.0, 10.0),),
        sway=(_Band(0.5, 1.5, 1.0, 5.0),),
        heave=(_Band(0.5, 1.5, 1.0, 5.0),),
    ),
}

_STATIC_TILT_RAD = 5 * _DEG  # static: roll and pitch uniform in ±5 deg
_TURN_TRANSITION_S = 3.0

# fixed_wing: a small aerobatic aeroplane: the attitude moves as in `aggressive` (0.5–1.5 rad/s
# on every axis), but the velocity stays along the body x axis at the airspeed (no sideslip, no
# angle of attack), so every rate shows in the specific force as ω × v: pitch rate q gives
# f_z = −q V, yaw rate r gives f_y = r V (tens of m/s² at 15 m/s).
_FIXED_WING = dataclasses.replace(
    _SPECS["aggressive"], speed_m_s=(0.0, 0.0),  # the airspeed comes from the scenario
    surge=(_Band(0.2, 0.6, 5.0, 30.0),), sway=(), heave=())

# fixed_wing_cruise: an aeroplane flying a survey or loiter pattern as autopilots fly it: straight
# legs in light turbulence (that of `level`), gentle climbs and descents, and coordinated turns at
# 20–45 deg of bank (ψ̇ = g tan φ / V: 0.24–0.65 rad/s at 15 m/s), rolled into and out of in
# 2–3 s.  The velocity stays along the body x axis, so in a turn the specific force is along
# −z_b at g / cos φ (no side force), as it is for a real aeroplane; ω × v carries the turbulence.
_CRUISE = dataclasses.replace(
    _SPECS["level"], pitch=(*_SPECS["level"].pitch, _Band(2 * _DEG, 5 * _DEG, 15.0, 40.0)),
    speed_m_s=(0.0, 0.0), surge=(_Band(0.2, 0.6, 5.0, 30.0),), sway=(), heave=(), turns=True)
_CRUISE_BANK_RAD = (20 * _DEG, 45 * _DEG)
_CRUISE_ROLL_IN_S = (2.0, 3.0)
_CRUISE_HOLD_S = (5.0, 25.0)  # at full bank
_CRUISE_LEG_S = (5.0, 20.0)  # straight between turns

# calibration_poses: the vehicle set down still in each of these (roll, pitch) attitudes in turn
# (deg; roll is not wrapped so each move is the short hand turn), as for an autopilot's
# accelerometer calibration: the six faces and three oblique poses, each followed by its opposite
# (gravity reversed: (φ + 180, −θ)), since the change of gravity between successive poses is what
# the calibration measures against the accelerometers' drift; (270, 60) is reached by swinging the
# nose while on the left side, so the body z axis also turns while horizontal.  Each pose is
# perturbed by up to ±8 deg and the heading changes by up to ±45 deg between poses.  The
# sequence repeats (one more roll turn each time round) for as long as the scenario lasts.
_POSES_DEG = ((0, 0), (180, 0), (90, 0), (270, 0), (270, 60), (90, -60), (90, -90), (90, 90),
              (45, 35), (225, -35), (135, 35), (315, -35))
_POSE_JITTER_RAD = 8 * _DEG
_POSE_HEADING_STEP_RAD = 45 * _DEG
POSE_HOLD_S = (2.5, 3.5)  # still this long (uniform; a scenario's poses.hold_s)
POSE_MOVE_S = (2.0, 3.0)  # the turn to the next pose takes this long (uniform; poses.move_s)


@record
class _Profile:
    """One drawn realisation of a profile, evaluable on any grid of profile times τ."""

    euler: tuple[_Sines, _Sines, _Sines]  # φ, θ, ψ in rad
    velocity: tuple[_Sines, _Sines, _Sines]  # v_b in m/s
    turns: tuple[_Turn, ...]
    steps: tuple[_Step, ...] = ()

    def evaluate(self, grid: _Grid) -> tuple[list[_Signal], list[_Signal]]:
        euler = [sines.evaluate(grid) for sines in self.euler]
        for turn in self.turns:
            _add_turn(euler[0], euler[2], grid, turn)
        for step in self.steps:
            for sig, delta in zip(euler, step.delta_rad, strict=True):
                _add_step(sig, grid, step.start_s, step.length_s, delta)
        return euler, [sines.evaluate(grid) for sines in self.velocity]


def _sign(rng: np.random.Generator) -> float:
    return 1.0 if rng.random() < 0.5 else -1.0


def _draw_fixed_wing(heading_rad: float, airspeed_m_s: float, rng: np.random.Generator) -> _Profile:
    spec = _FIXED_WING
    trim_rad = float(rng.uniform(*spec.pitch_trim_rad))
    mean_rate_rad_s = float(rng.uniform(*spec.yaw_mean_rate_rad_s)) * _sign(rng)
    euler = (_draw_sines(spec.roll, rng), _draw_sines(spec.pitch, rng, offset=trim_rad),
             _draw_sines(spec.yaw, rng, offset=heading_rad, slope=mean_rate_rad_s))
    velocity = (_draw_sines(spec.surge, rng, offset=airspeed_m_s), _constant(0.0), _constant(0.0))
    return _Profile(euler, velocity, ())


def _draw_cruise(heading_rad: float, airspeed_m_s: float, motion_s: float, rng: np.random.Generator) -> _Profile:
    spec = _CRUISE
    trim_rad = float(rng.uniform(*spec.pitch_trim_rad))
    euler = (_draw_sines(spec.roll, rng), _draw_sines(spec.pitch, rng, offset=trim_rad),
             _draw_sines(spec.yaw, rng, offset=heading_rad))
    velocity = (_draw_sines(spec.surge, rng, offset=airspeed_m_s), _constant(0.0), _constant(0.0))
    turns: list[_Turn] = []
    start_s = float(rng.uniform(*_CRUISE_LEG_S))
    while start_s < motion_s:
        bank_rad = float(rng.uniform(*_CRUISE_BANK_RAD)) * _sign(rng)
        roll_in_s = float(rng.uniform(*_CRUISE_ROLL_IN_S))
        hold_s = float(rng.uniform(*_CRUISE_HOLD_S))
        rate_rad_s = GRAVITY_M_S2 * math.tan(bank_rad) / airspeed_m_s
        turns.append(_Turn(start_s, hold_s, roll_in_s, bank_rad, rate_rad_s))
        start_s += 2.0 * roll_in_s + hold_s + float(rng.uniform(*_CRUISE_LEG_S))
    return _Profile(euler, velocity, tuple(turns))


def _draw_poses(heading_rad: float, motion_s: float, rng: np.random.Generator,
                hold_s: tuple[float, float] = POSE_HOLD_S, move_s: tuple[float, float] = POSE_MOVE_S) -> _Profile:
    def pose(i: int) -> tuple[float, float]:
        roll_deg, pitch_deg = _POSES_DEG[i % len(_POSES_DEG)]
        roll_deg += 360 * (i // len(_POSES_DEG))
        jitter = rng.uniform(-_POSE_JITTER_RAD, _POSE_JITTER_RAD, 2)
        return roll_deg * _DEG + float(jitter[0]), pitch_deg * _DEG + float(jitter[1])

    roll0, pitch0 = pose(0)
    prev = (roll0, pitch0, heading_rad)
    steps: list[_Step] = []
    t_s = float(rng.uniform(*hold_s))
    i = 1
    while t_s < motion_s:
        roll, pitch = pose(i)
        heading = prev[2] + float(rng.uniform(-_POSE_HEADING_STEP_RAD, _POSE_HEADING_STEP_RAD))
        turn_s = float(rng.uniform(*move_s))
        steps.append(_Step(t_s, turn_s, (roll - prev[0], pitch - prev[1], heading - prev[2])))
        prev = (roll, pitch, heading)
        t_s += turn_s + float(rng.uniform(*hold_s))
        i += 1
    still = (_constant(0.0), _constant(0.0), _constant(0.0))
    return _Profile((_constant(roll0), _constant(pitch0), _constant(heading_rad)), still, (), tuple(steps))


def _draw_profile(profile: str, motion_s: float, rng: np.random.Generator,
                  airspeed_m_s: float = DEFAULT_AIRSPEED_M_S, pose_hold_s: tuple[float, float] = POSE_HOLD_S,
                  pose_move_s: tuple[float, float] = POSE_MOVE_S) -> _Profile:
    """Draw a profile's random parameters; ``motion_s`` is how long it must run."""
    heading_rad = float(rng.uniform(-math.pi, math.pi))
    still = (_constant(0.0), _constant(0.0), _constant(0.0))
    if profile == "fixed_wing":
        return _draw_fixed_wing(heading_rad, airspeed_m_s, rng)
    if profile == "fixed_wing_cruise":
        return _draw_cruise(heading_rad, airspeed_m_s, motion_s, rng)
    if profile == "calibration_poses":
        return _draw_poses(heading_rad, motion_s, rng, pose_hold_s, pose_move_s)
    if profile == "static":
        roll_rad, pitch_rad = (float(a) for a in rng.uniform(-_STATIC_TILT_RAD, _STATIC_TILT_RAD, 2))
        return _Profile((_constant(roll_rad), _constant(pitch_rad), _constant(heading_rad)), still, ())
    spec = _SPECS[profile]
    trim_rad = float(rng.uniform(*spec.pitch_trim_rad))
    mean_rate_rad_s = float(rng.uniform(*spec.yaw_mean_rate_rad_s)) * _sign(rng)
    euler = (_draw_sines(spec.roll, rng), _draw_sines(spec.pitch, rng, offset=trim_rad),
             _draw_sines(spec.yaw, rng, offset=heading_rad, slope=mean_rate_rad_s))
    speed_m_s = float(rng.uniform(*spec.speed_m_s))
    velocity = (_draw_sines(spec.surge, rng, offset=speed_m_s), _draw_sines(spec.sway, rng),
                _draw_sines(spec.heave, rng))
    turns: list[_Turn] = []
    if spec.turns:
        start_s = float(rng.uniform(15.0, 45.0))
        while start_s < motion_s:
            hold_s = float(rng.uniform(10.0, 20.0))
            bank_rad = float(rng.uniform(20 * _DEG, 30 * _DEG)) * _sign(rng)
            rate_rad_s = GRAVITY_M_S2 * math.tan(bank_rad) / speed_m_s
            turns.append(_Turn(start_s, hold_s, _TURN_TRANSITION_S, bank_rad, rate_rad_s))
            start_s += float(rng.uniform(45.0, 75.0))  # start to start: > the longest turn, 26 s
    return _Profile(euler, velocity, tuple(turns))

# --------------------------------------------------------------------------------------------
# Kinematics


def _euler_zyx_kinematics(phi: _Signal, theta: _Signal, psi: _Signal
                          ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(q_nb, ω_b, ω̇_b, g_b/g) for ZYX Euler angles, C_nb = Rz(ψ) Ry(θ) Rx(φ)."""
    n = phi.x.shape[0]
    # Half-angle trig for the quaternion; full-angle values by the double-angle identities.
    sph, cph = np.sin(0.5 * phi.x), np.cos(0.5 * phi.x)
    sth, cth = np.sin(0.5 * theta.x), np.cos(0.5 * theta.x)
    sps, cps = np.sin(0.5 * psi.x), np.cos(0.5 * psi.x)
    q = np.empty((n, 4))
    q[:, 0] = cph * cth * cps + sph * sth * sps
    q[:, 1] = sph * cth * cps - cph * sth * sps
    q[:, 2] = cph * sth * cps + sph * cth * sps
    q[:, 3] = cph * cth * sps - sph * sth * cps
    s_phi, c_phi = 2.0 * sph * cph, cph * cph - sph * sph
    s_th, c_th = 2.0 * sth * cth, cth * cth - sth * sth

    dphi, dth, dpsi = phi.dx, theta.dx, psi.dx
    omega = np.empty((n, 3))
    omega[:, 0] = dphi - dpsi * s_th
    omega[:, 1] = dth * c_phi + dpsi * c_th * s_phi
    omega[:, 2] = -dth * s_phi + dpsi * c_th * c_phi
    # Time derivative of the three lines above (product and chain rule).
    omega_dot = np.empty((n, 3))
    omega_dot[:, 0] = phi.ddx - psi.ddx * s_th - dpsi * dth * c_th
    a = psi.ddx * c_th - dpsi * dth * s_th  # d/dt (ψ̇ cosθ)
    b = dpsi * c_th  # ψ̇ cosθ
    omega_dot[:, 1] = theta.ddx * c_phi - dth * dphi * s_phi + a * s_phi + b * dphi * c_phi
    omega_dot[:, 2] = -theta.ddx * s_phi - dth * dphi * c_phi + a * c_phi - b * dphi * s_phi
    # Unit gravity in body axes: C_bn (0, 0, 1) = third row of C_nb.
    g_b = np.empty((n, 3))
    g_b[:, 0] = -s_th
    g_b[:, 1] = c_th * s_phi
    g_b[:, 2] = c_th * c_phi
    return q, omega, omega_dot, g_b


def make_truth(profile: str, duration_s: float, sample_rate_hz: float, rng: np.random.Generator,
               *, rest_s: float = 0.0, airspeed_m_s: float | None = None,
               latitude_deg: float | None = None, pose_hold_s: tuple[float, float] = POSE_HOLD_S,
               pose_move_s: tuple[float, float] = POSE_MOVE_S) -> Truth:
    """Truth for a named profile over ``duration_s`` (rest included) at ``sample_rate_hz``.

    ``n = round(duration_s · fs)`` samples at ``t = k / fs``.  With ``rest_s > 0`` the vehicle
    stands still (ω = ω̇ = 0, v = 0, attitude = the profile's attitude at the start of motion)
    for ``t <= rest_s``; then the profile's Euler-angle deviations ramp in over
    ``ATTITUDE_RAMP_S`` and the speed over ``SPEED_RAMP_S`` with C² windows, so ω and ω̇ are
    continuous and still exact.  ``airspeed_m_s`` is the fixed_wing and fixed_wing_cruise profiles' airspeed
    (default 15 m/s; only they use it).  ``latitude_deg`` turns Earth rate on (module docstring).
    ``pose_hold_s`` and ``pose_move_s`` are the (low, high) bounds of the calibration_poses
    profile's still and turn durations.
    Raises ValueError for an unknown profile or a bad argument.
    """
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}: must be one of {', '.join(PROFILES)}")
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise ValueError(f"sample_rate_hz: must be a finite number > 0, got {sample_rate_hz!r}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s: must be a finite number > 0, got {duration_s!r}")
    if not (math.isfinite(rest_s) and rest_s >= 0):
        raise ValueError(f"rest_s: must be a finite number >= 0, got {rest_s!r}")
    speed = DEFAULT_AIRSPEED_M_S if airspeed_m_s is None else airspeed_m_s
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"airspeed_m_s: must be a finite number > 0, got {airspeed_m_s!r}")
    earth_n = None
    if latitude_deg is not None:
        if not (math.isfinite(latitude_deg) and abs(latitude_deg) <= 90.0):
            raise ValueError(f"latitude_deg: must be within [-90, 90], got {latitude_deg!r}")
        lat = math.radians(latitude_deg)
        earth_n = EARTH_RATE_RAD_S * np.array([math.cos(lat), 0.0, -math.sin(lat)])
    n = round(duration_s * sample_rate_hz)
    if n < 2:
        raise ValueError(f"duration_s: {duration_s:g} s at {sample_rate_hz:g} Hz is fewer than 2 samples")

    for what, bounds in (("pose_hold_s", pose_hold_s), ("pose_move_s", pose_move_s)):
        if not (len(bounds) == 2 and all(math.isfinite(b) for b in bounds) and 0 < bounds[0] <= bounds[1]):
            raise ValueError(f"{what}: must be (low, high) with 0 < low <= high, got {bounds!r}")
    drawn = _draw_profile(profile, duration_s - rest_s, rng, speed, pose_hold_s, pose_move_s)
    euler_start = [float(sig.x[0]) for sig in drawn.evaluate(_Grid(0.0, 1.0, 1))[0]]
    step_s = 1.0 / sample_rate_hz
    t_s = np.arange(n, dtype=np.float64) / sample_rate_hz
    q_nb, omega, omega_dot, f_b = np.empty((n, 4)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    earth_b = None if earth_n is None else np.empty((n, 3))
    # Every sample is independent, so work through cache-sized chunks: the temporaries stay
    # small (fast, and the peak memory is the outputs alone).
    for k0 in range(0, n, _CHUNK):
        k1 = min(k0 + _CHUNK, n)
        grid = _Grid(k0 * step_s - rest_s, step_s, k1 - k0)  # profile time τ = t − rest_s
        q_nb[k0:k1], omega[k0:k1], omega_dot[k0:k1], f_b[k0:k1], earth = _truth_on_grid(
            drawn, grid, euler_start if rest_s > 0 else None, earth_n)
        if earth_b is not None and earth is not None:
            earth_b[k0:k1] = earth
    return Truth(t_s, omega, omega_dot, q_nb, f_b, float(sample_rate_hz), earth_b)


def _ned_to_body(q: FloatArray, v_n: FloatArray) -> FloatArray:
    """(n, 3) C_bn v_n for one NED vector: C_bn = C_nbᵀ, so component j is Σ_i C_nb[i, j] v_i."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty((q.shape[0], 3))
    out[:, 0] = (1 - 2 * (y * y + z * z)) * v_n[0] + 2 * (x * y + w * z) * v_n[1] + 2 * (x * z - w * y) * v_n[2]
    out[:, 1] = 2 * (x * y - w * z) * v_n[0] + (1 - 2 * (x * x + z * z)) * v_n[1] + 2 * (y * z + w * x) * v_n[2]
    out[:, 2] = 2 * (x * z + w * y) * v_n[0] + 2 * (y * z - w * x) * v_n[1] + (1 - 2 * (x * x + y * y)) * v_n[2]
    return out


def _truth_on_grid(drawn: _Profile, grid: _Grid, euler_start: list[float] | None,
                   earth_n: FloatArray | None = None
                   ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray | None]:
    """(q_nb, ω_b, ω̇_b, f_b, Ω_ie^b or None) on one grid; ``euler_start`` (the attitude at τ = 0)
    enables the rest before τ = 0 and the ramps after it; ``earth_n`` is Ω_ie^n (None: no Earth
    rate)."""
    euler, velocity = drawn.evaluate(grid)
    if euler_start is not None:
        for sig, x0 in zip(euler, euler_start, strict=True):
            _ramp_in(sig, grid, ATTITUDE_RAMP_S, x0)
        for sig in velocity:
            _ramp_in(sig, grid, SPEED_RAMP_S, 0.0)
    q_nb, omega, omega_dot, g_b = _euler_zyx_kinematics(euler[0], euler[1], euler[2])
    # a_b = v̇_b + ω × v_b (transport theorem in the rotating body frame); f_b = a_b − C_bn g_n.
    v_b = np.stack([sig.x for sig in velocity], axis=1)
    f_b = np.cross(omega, v_b)
    for axis, sig in enumerate(velocity):
        f_b[:, axis] += sig.dx
    f_b -= GRAVITY_M_S2 * g_b
    if earth_n is None:
        return q_nb, omega, omega_dot, f_b, None
    earth_b = _ned_to_body(q_nb, earth_n)
    f_b += 2.0 * np.cross(earth_b, v_b)  # Coriolis: v_b is velocity relative to the Earth
    return q_nb, omega, omega_dot, f_b, earth_b
