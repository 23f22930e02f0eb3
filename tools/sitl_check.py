"""Check the companion beside an autopilot's SITL: SITL's heading error without and with our ODOMETRY.

    python tools/sitl_check.py --sitl udpin:0.0.0.0:14551 --companion udpout:127.0.0.1:14550
        [--autopilot ardupilot|px4] [--config cfg.yaml] [--phase-s 60] [--no-params] [--json]

It sits between SITL and the companion (``companion run --link udpin:0.0.0.0:14550``) and
forwards everything both ways, byte for byte, so the companion sees SITL's HIGHRES_IMU and SITL
sees the companion's outputs.  Meanwhile it

1. asks SITL for HIGHRES_IMU at 1 kHz, SIM_STATE at 400 Hz and ATTITUDE at 50 Hz
   (MAV_CMD_SET_MESSAGE_INTERVAL);
2. sets the integration guide's parameters on SITL with PARAM_SET and reads each one back
   (PARAM_VALUE), unless ``--no-params`` (AHRS_EKF_TYPE, VISO_TYPE and EKF2_* changes take effect
   after a reboot of SITL: set them, reboot, run again with ``--no-params``);
3. plays the accelerometer board from SIM_STATE, SITL's truth: between two SIM_STATEs the body
   rate and the specific force are interpolated onto the config's accelerometer grid
   (``filter.sample_rate_hz``), ω̇ is their finite difference, and each accelerometer reads
   a_i = n_iᵀ (f + ω̇ × r_i + ω × (ω × r_i)) plus white noise of the config's density; batches of
   10 samples go to the companion as ACCEL_ARRAY from component 158, stamped in SITL's time base
   (SIM_STATE carries no time: its arrival is mapped with the smallest arrival − time_usec lag
   seen on HIGHRES_IMU);
4. measures SITL's heading error (ATTITUDE.yaw minus SIM_STATE's true yaw) for ``--phase-s``
   seconds without forwarding the companion's ODOMETRY, then as long with it, and prints both.

The numbers say something only with a real SITL whose own heading drifts (no compass:
COMPASS_USE=0, set here, and a gyro bias, e.g. SIM_GYR1_BIAS_Z); against ``companion sim``
(which stands in for SITL in the tests, with ``--sim-state-rate`` and ``--no-accel-board``)
the flight controller's ATTITUDE is the truth, so both errors are 0 and only the plumbing is
exercised.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.config import Config, default_config_path, load_config
from companion.errors import CompanionError
from companion.estimator import quaternion as quat
from companion.mavlink import messages as mm
from companion.mavlink.link import Link, open_link

Array = NDArray[np.float64]

BOARD_SYSTEM, BOARD_COMPONENT = 1, 158  # the accelerometer board, as the companion expects it
TOOL_SYSTEM, TOOL_COMPONENT = 255, 190  # PARAM_SET / COMMAND_LONG to SITL come from a GCS id
COMPANION_COMPONENT = 191
BATCH = 10
MAX_GAP_S = 0.5  # SIM_STATEs further apart restart the board's grid

# The integration guide's settings (README, "Beside the autopilot"): name → (value, integer).
PARAMS: dict[str, dict[str, tuple[float, bool]]] = {
    "ardupilot": {
        "AHRS_EKF_TYPE": (3, True), "VISO_TYPE": (1, True), "VISO_DELAY_MS": (10, True),
        "VISO_YAW_M_NSE": (0.0873, False), "VISO_QUAL_MIN": (20, True), "EK3_SRC1_YAW": (6, True),
        "COMPASS_USE": (0, True), "COMPASS_USE2": (0, True), "COMPASS_USE3": (0, True),
    },
    "px4": {
        "EKF2_EV_CTRL": (8, True), "EKF2_MAG_TYPE": (5, True), "EKF2_EV_DELAY": (10.0, False),
        "EKF2_EVA_NOISE": (0.01, False), "EKF2_EV_QMIN": (1, True),
    },
}
STREAMS_US = {105: 1000, 108: 2500, 30: 20_000}  # HIGHRES_IMU, SIM_STATE, ATTITUDE


class AccelBoard:
    """The six (or more) accelerometers of the layout, from SIM_STATE's truth."""

    def __init__(self, cfg: Config, rng: np.random.Generator) -> None:
        self.r = cfg.array.positions_b_m
        self.n = cfg.array.axes_b
        dt_us = 1e6 / cfg.filter.sample_rate_hz
        if abs(dt_us - round(dt_us)) > 1e-9:
            raise CompanionError(f"filter.sample_rate_hz: {cfg.filter.sample_rate_hz:g} Hz is not a whole µs period")
        self.dt_us = round(dt_us)
        self.sigma = cfg.sensors.accel.noise_density_m_s2_rthz * math.sqrt(cfg.filter.sample_rate_hz)
        self.rng = rng
        self._prev: tuple[int, Array, Array] | None = None
        self._next_t_us = 0
        self._rows: list[Array] = []
        self._first_t_us = 0

    def readings(self, omega: Array, omega_dot: Array, f: Array) -> Array:
        """(k, m) accelerometer readings for k samples of ω, ω̇, f (body FRD)."""
        k = omega.shape[0]
        r = np.broadcast_to(self.r, (k, *self.r.shape))
        w = omega[:, None, :]
        a = f[:, None, :] + np.cross(omega_dot[:, None, :], r) + np.cross(w, np.cross(w, r))
        noise = self.sigma * self.rng.standard_normal((k, self.r.shape[0]))
        return np.asarray(np.einsum("kmj,mj->km", a, self.n) + noise)

    def add(self, t_us: int, omega: Array, f: Array) -> list[tuple[int, Array]]:
        """A SIM_STATE at SITL time t_us; returns the full batches (first time, (10, m)) to send."""
        prev = self._prev
        self._prev = (t_us, omega, f)
        if prev is None or not 0 < t_us - prev[0] <= MAX_GAP_S * 1e6:
            self._next_t_us, self._rows = t_us, []
            return []
        t0, w0, f0 = prev
        span = float(t_us - t0)
        grid = np.arange(self._next_t_us, t_us + 1, self.dt_us, dtype=np.int64)
        if grid.size == 0:
            return []
        self._next_t_us = int(grid[-1]) + self.dt_us
        alpha = ((grid - t0) / span)[:, None]
        w = w0 + alpha * (omega - w0)
        ff = f0 + alpha * (f - f0)
        wdot = np.broadcast_to((omega - w0) / (span * 1e-6), w.shape)
        values = self.readings(w, wdot, ff)
        out: list[tuple[int, Array]] = []
        for t, row in zip(grid, values, strict=True):
            if not self._rows:
                self._first_t_us = int(t)
            self._rows.append(row)
            if len(self._rows) == BATCH:
                out.append((self._first_t_us, np.vstack(self._rows)))
                self._rows = []
        return out


@dataclass
class Phase:
    errors_deg: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        e = np.asarray(self.errors_deg, dtype=float)
        if e.size == 0:
            return {"n": 0, "final_deg": None, "rms_deg": None, "max_abs_deg": None}
        return {"n": int(e.size), "final_deg": round(float(e[-1]), 3),
                "rms_deg": round(float(np.sqrt(np.mean(e ** 2))), 3), "max_abs_deg": round(float(np.max(np.abs(e))), 3)}


class Check:
    def __init__(self, sitl: Link, comp: Link, board: AccelBoard, autopilot: str, target: tuple[int, int]) -> None:
        self.sitl, self.comp, self.board, self.autopilot, self.target = sitl, comp, board, autopilot, target
        self.params: dict[str, float] = {}
        self.lag_us: float | None = None  # min(arrival − time_usec) of SITL's HIGHRES_IMU
        self.true_yaw: float | None = None
        self.forward_odometry = False
        self.phase: Phase | None = None
        self.counts = {"sim_state": 0, "accel_batches": 0, "odometry_forwarded": 0, "odometry_held": 0,
                       "forwarded_to_companion": 0, "forwarded_to_sitl": 0}
        self.t0 = time.monotonic()

    def _now_us(self) -> float:
        return (time.monotonic() - self.t0) * 1e6

    def pump(self, timeout_s: float) -> None:
        if not (self.sitl.wait_readable(timeout_s / 2) or self.comp.wait_readable(timeout_s / 2)):
            return
        for msg in self.sitl.recv_all(2000):
            self._from_sitl(msg)
        for msg in self.comp.recv_all(2000):
            self._from_companion(msg)

    def _from_sitl(self, msg: Any) -> None:
        name = mm.message_name(msg)
        src = mm.message_source(msg)
        now = self._now_us()
        if src == self.target:
            if name == "HIGHRES_IMU":
                lag = now - float(msg.time_usec)
                self.lag_us = lag if self.lag_us is None else min(self.lag_us, lag)
            elif name == "SIM_STATE":
                self._sim_state(msg, now)
            elif name == "ATTITUDE" and self.phase is not None and self.true_yaw is not None:
                err = math.remainder(float(msg.yaw) - self.true_yaw, 2 * math.pi)
                self.phase.errors_deg.append(math.degrees(err))
            elif name == "PARAM_VALUE":
                ctl = mm.decode_control(msg)
                if isinstance(ctl, mm.ParamValue):
                    self.params[ctl.name] = mm.param_value_number(ctl.value, ctl.param_type, self.autopilot == "px4")
        if src != (TOOL_SYSTEM, TOOL_COMPONENT):
            self.comp.forward(msg)
            self.counts["forwarded_to_companion"] += 1

    def _sim_state(self, msg: Any, now_us: float) -> None:
        s = mm.decode_sim_state(msg)
        if s is None or self.lag_us is None:
            return
        self.counts["sim_state"] += 1
        self.true_yaw = float(quat.to_euler(np.asarray(s.q_nb))[2])
        t_us = round(now_us - self.lag_us)
        for t_first, rows in self.board.add(t_us, np.asarray(s.omega_b_rad_s), np.asarray(s.specific_force_b_m_s2)):
            self.comp.send(mm.encode_accel_array(self.comp.mav, t_first, self.board.dt_us, rows.tolist()))
            self.counts["accel_batches"] += 1

    def _from_companion(self, msg: Any) -> None:
        if mm.message_name(msg) == "ODOMETRY":
            if not self.forward_odometry:
                self.counts["odometry_held"] += 1
                return
            self.counts["odometry_forwarded"] += 1
        self.sitl.forward(msg)
        self.counts["forwarded_to_sitl"] += 1

    # -----------------------------------------------------------------------------------------

    def wait_for_sitl(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for msg in self.sitl.recv_all(2000):
                self._from_sitl(msg)
                if mm.message_source(msg) == self.target:
                    return
            self.sitl.wait_readable(0.1)
        raise CompanionError(f"{self.sitl.url}: nothing heard from SITL (system {self.target[0]} component "
                             f"{self.target[1]}) within {timeout_s:g} s")

    def request_streams(self) -> None:
        for message_id, interval_us in STREAMS_US.items():
            self.sitl.send(mm.encode_set_message_interval(self.sitl.mav, *self.target, message_id, interval_us))

    def set_params(self, timeout_s: float = 2.0) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for name, (value, integer) in PARAMS[self.autopilot].items():
            self.params.pop(name, None)
            for _ in range(3):
                # PX4 carries INT32 bytewise; ArduPilot reads every value as a float.
                bytewise = integer and self.autopilot == "px4"
                self.sitl.send(mm.encode_param_set_typed(self.sitl.mav, *self.target, name, value, bytewise))
                deadline = time.monotonic() + timeout_s / 3
                while name not in self.params and time.monotonic() < deadline:
                    self.pump(0.02)
                if name in self.params:
                    break
            read = self.params.get(name)
            out[name] = {"set": value, "read": read,
                         "ok": read is not None and abs(read - value) <= 1e-4 * max(1.0, abs(value))}
        return out

    def run_phase(self, forward: bool, seconds: float) -> dict[str, Any]:
        self.forward_odometry = forward
        self.phase = Phase()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.pump(0.01)
        result = self.phase.summary()
        self.phase = None
        return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sitl", default="udpin:0.0.0.0:14551", help="pymavlink URL of SITL's MAVLink output")
    ap.add_argument("--companion", default="udpout:127.0.0.1:14550", help="pymavlink URL of the companion")
    ap.add_argument("--autopilot", choices=sorted(PARAMS), default="ardupilot")
    ap.add_argument("--config", default=str(default_config_path()), help="the companion's config (layout, rates)")
    ap.add_argument("--phase-s", type=float, default=60.0, help="seconds without, then with ODOMETRY")
    ap.add_argument("--settle-s", type=float, default=5.0, help="seconds to let the companion align first")
    ap.add_argument("--no-params", action="store_true", help="do not set SITL's parameters")
    ap.add_argument("--sitl-system", type=int, default=1)
    ap.add_argument("--sitl-component", type=int, default=1)
    ap.add_argument("--seed", type=int, default=1, help="accelerometer noise")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config)
        sitl = open_link(args.sitl, baud=cfg.link.baud, system_id=TOOL_SYSTEM, component_id=TOOL_COMPONENT)
        comp = open_link(args.companion, baud=cfg.link.baud, system_id=BOARD_SYSTEM, component_id=BOARD_COMPONENT,
                         input=False)
        try:
            check = Check(sitl, comp, AccelBoard(cfg, np.random.default_rng(args.seed)), args.autopilot,
                          (args.sitl_system, args.sitl_component))
            check.wait_for_sitl(30.0)
            check.request_streams()
            params = {} if args.no_params else check.set_params()
            check.run_phase(False, args.settle_s)
            without = check.run_phase(False, args.phase_s)
            with_odometry = check.run_phase(True, args.phase_s)
        finally:
            sitl.close()
            comp.close()
    except CompanionError as exc:
        print(f"sitl_check: error: {exc}", file=sys.stderr)
        return 2
    result = {"autopilot": args.autopilot, "params": params, "heading_error_without_odometry": without,
              "heading_error_with_odometry": with_odometry, "counts": check.counts}
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        for name, p in params.items():
            print(f"{name:16s} set {p['set']:<8g} read {p['read']!s:<10} {'ok' if p['ok'] else 'NOT SET'}")
        for label, s in (("without ODOMETRY", without), ("with ODOMETRY", with_odometry)):
            print(f"SITL heading error {label:17s}: final {s['final_deg']} deg, rms {s['rms_deg']} deg, "
                  f"max {s['max_abs_deg']} deg ({s['n']} ATTITUDE)")
        print(f"counts: {check.counts}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
