from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.config import Config, load_config
from companion.estimator import ekf, kernels, reference
from companion.estimator.derivative import centred_slope, slope_variance_factor
from companion.estimator.driver import WindowDriver
from companion.estimator.ekf import EkfEstimator
from companion.ingest.build import build_driver, filter_settings
from companion.sim.sensors import simulate
from companion.sim.truth import make_truth
from tests.conftest import ROOT


def short_run(cfg: Config, fs: float, seconds: float, seed: int, real_gyro: bool = False
              ) -> tuple[WindowDriver, np.ndarray, np.ndarray, np.ndarray]:
    """A paper-profile run; the truth gyro has the config's scale and cross-axis errors only when
    `real_gyro` (else it is ideal, whatever priors the config gives the filter)."""
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, sample_rate_hz=fs))
    rng = np.random.default_rng(seed)
    truth = make_truth("paper", seconds, fs, rng)
    gyro_model = cfg.sensors.gyro if real_gyro else dataclasses.replace(cfg.sensors.gyro, scale_factor_sigma=0.0,
                                                                        misalignment_sigma_rad=0.0)
    meas = simulate(truth, cfg.array.positions_b_m, cfg.array.axes_b, gyro_model, cfg.sensors.accel, rng)
    return build_driver(cfg, truth.q_nb[0]), meas.gyro_rad_s, meas.accel_m_s2, truth.q_nb


def ekf_of(drv: WindowDriver) -> EkfEstimator:
    assert isinstance(drv.estimator, EkfEstimator)
    return drv.estimator


@pytest.mark.parametrize(("layout", "gyro_errors"), [("default.yaml", False), ("layouts/misaligned.yaml", False),
                                                   ("default.yaml", True), ("layouts/misaligned.yaml", True)])
def test_batched_update_agrees_with_per_sample_ekf(layout: str, gyro_errors: bool) -> None:
    """Same data, same model: window-batched information vs one Joseph update per sample.

    With the gyro error states the batched filter takes their regressor at its window mean and
    linearises once per window: while the 0.5 deg/s turn-on bias is still being learned (the
    first ~100 windows) the two differ by up to half a σ, after it by a few hundredths."""
    cfg = load_config(ROOT / "config" / layout)
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, gyro_error_states=gyro_errors))
    fs = 1000.0
    flt, gyro, accel, _ = short_run(cfg, fs, 12.0, seed=3, real_gyro=gyro_errors)
    est = ekf_of(flt)
    state0 = est.state
    win = flt.push(gyro, accel)
    s = filter_settings(dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, sample_rate_hz=fs)))
    K = flt.lag_samples
    n = flt.samples_filtered
    wdot = None
    if K:
        padded = np.vstack((np.repeat(gyro[:1], K, axis=0), gyro[:n + K]))
        wdot = centred_slope(padded, K, 1 / fs)
    ref = reference.run_per_sample(
        est.model, state0, gyro[:n], accel[:n], wdot, sample_rate_hz=fs, gyro_density=s.gyro.density_rad_s_rthz,
        gyro_markov_sigma=s.gyro.markov_sigma_rad_s, gyro_tau_s=s.gyro.markov_tau_s,
        accel_density=s.accel.density_m_s2_rthz, accel_markov_sigma=s.accel.markov_sigma_m_s2,
        accel_tau_s=s.accel.markov_tau_s,
        omega_dot_var=s.gyro.density_rad_s_rthz**2 * fs * slope_variance_factor(K, 1 / fs) if K else 0.0,
        samples_per_window=s.samples_per_window)
    idx = win.end_sample - 1
    z = (win.gyro_bias_rad_s - ref.gyro_bias_rad_s[idx]) / ref.gyro_bias_std_rad_s[idx]
    assert (est.gyro_errors is not None) == gyro_errors
    if gyro_errors:
        assert np.max(np.abs(z)) < 0.6
        assert np.max(np.abs(z[len(z) // 2:])) < 0.1
        np.testing.assert_allclose(win.gyro_bias_std_rad_s, ref.gyro_bias_std_rad_s[idx], rtol=0.06)
        np.testing.assert_allclose(win.gyro_bias_std_rad_s[len(z) // 2:], ref.gyro_bias_std_rad_s[idx][len(z) // 2:],
                                   rtol=0.01)
    else:
        assert np.max(np.abs(z)) < 0.1
        np.testing.assert_allclose(win.gyro_bias_std_rad_s, ref.gyro_bias_std_rad_s[idx], rtol=0.01)
    # the bias really was learned (not a vacuous agreement)
    assert np.all(win.gyro_bias_std_rad_s[-1] < 0.2 * s.gyro.bias_sigma_rad_s)


@pytest.mark.parametrize("gyro_errors", [False, True])
def test_accumulate_equals_per_sample_sums(default_cfg: Config, gyro_errors: bool) -> None:
    cfg = dataclasses.replace(default_cfg, filter=dataclasses.replace(default_cfg.filter,
                                                                      gyro_error_states=gyro_errors))
    flt, gyro, accel, _ = short_run(cfg, 1000.0, 0.2, seed=5)
    p = ekf_of(flt).params
    M, k = p.samples_per_window, p.model.rows
    E = np.array([[0.01, 0.002, -0.001], [-0.003, -0.008, 0.0015], [0.002, 0.001, 0.005]])
    z0 = np.r_[0.01, -0.02, 0.005, 0.03, -0.01, 0.02, E.ravel() if gyro_errors else []]
    y = accel @ p.model.P.T
    nw = gyro.shape[0] // M
    info = ekf.accumulate(p, z0, gyro[:nw * M], y[:nw * M], None)
    corr = np.eye(3) - E if gyro_errors else np.eye(3)
    omega = gyro[:nw * M] @ corr.T - z0[:3]  # ω̂ = (I − E) ω_g − ε
    line = ekf.jacobian_rates(omega, M)
    for w in (0, nw - 1):
        sl = slice(w * M, (w + 1) * M)
        om = omega[sl]
        J = p.model.jacobian(line[sl])  # at the window's line through ω̂, not at each sample
        r = y[sl] - p.model.predict(om) + p.noise_square_mean - z0[3:3 + k]
        R = p.accel_var * np.eye(k) + p.gyro_var * np.mean(J @ J.transpose(0, 2, 1), axis=0)
        W = np.linalg.inv(R)
        H = np.concatenate((-J, np.broadcast_to(np.eye(k), (M, k, k))), axis=2)
        if gyro_errors:
            # ∂h/∂E_ab = −J_a ω_g,b with ω_g on the line (ω_g = (I − E)⁻¹ (ω̃ + ε)), at its window mean
            g_line = np.linalg.solve(corr, (line[sl] + z0[:3]).T).T
            G = -(J[:, :, :, None] * g_line[:, None, None, :]).reshape(M, k, 9)
            G_mean = G.mean(axis=0)
            np.testing.assert_allclose(info.G_mean[w], G_mean, rtol=1e-9, atol=1e-15)
            H = np.concatenate((H, np.broadcast_to(G_mean, (M, k, 9))), axis=2)
        np.testing.assert_allclose(info.Lam[w], sum(h.T @ W @ h for h in H), rtol=1e-9)
        np.testing.assert_allclose(info.eta[w], sum(h.T @ W @ ri for h, ri in zip(H, r, strict=True)),
                                   rtol=1e-9, atol=1e-12)
        assert info.rho[w] == pytest.approx(sum(ri @ W @ ri for ri in r), rel=1e-9)


def test_gyro_noise_in_the_jacobian_does_not_bias_the_update(default_cfg: Config) -> None:
    """Errors in variables (docs/design.md §4.3): at low rates with loud gyro noise, the bias the
    window information points to, Λ⁻¹η at the true bias (accelerometer bias known), must be 0
    within its σ.  With J taken at each noisy sample it is off by about σ_g² ω / (ω² + σ_g²):
    here some 34 σ on x and y."""
    from companion.estimator.geometry import array_model

    model = array_model(default_cfg.array.positions_b_m, default_cfg.array.axes_b)
    fs, M, density = 1000.0, 200, 1e-3  # σ_g = 0.032 rad/s per sample against rates of 0.05 rad/s
    p = ekf.make_params(model, sample_rate_hz=fs, samples_per_window=M, gyro_density=density,
                        gyro_markov_sigma=1e-4, gyro_tau_s=100.0, accel_density=1e-5, accel_markov_sigma=1e-4,
                        accel_tau_s=300.0, omega_dot_var_factor=0.0, nis_gate_probability=0.999999,
                        use_omega_dot=False)
    rng = np.random.default_rng(4)
    n = 40 * M
    t = np.arange(n) / fs
    omega = 0.05 * np.column_stack((np.sin(0.3 * t + 1), np.cos(0.2 * t), np.sin(0.25 * t + 2)))
    gyro = omega + density * np.sqrt(fs) * rng.standard_normal((n, 3))
    y = model.predict(omega) + 1e-5 * np.sqrt(fs) * rng.standard_normal((n, model.rows))
    info = ekf.accumulate(p, np.zeros(3 + model.rows), gyro, y, None)
    lam = info.Lam[:, :3, :3].sum(axis=0)
    offset = np.linalg.solve(lam, info.eta[:, :3].sum(axis=0))
    z = offset / np.sqrt(np.diag(np.linalg.inv(lam)))
    # The spread is a little above 1: R leaves out the gyro noise's second-order term
    # 2 σ_g⁴ tr(S S), negligible at real noise levels but not at this exaggerated one.
    assert np.max(np.abs(z)) < 5.0, z


def test_static_vehicle_does_not_invent_a_bias(default_cfg: Config) -> None:
    """At rest J → 0: the array says almost nothing; the bias must stay within 3σ of truth."""
    fs = 1000.0
    cfg = dataclasses.replace(default_cfg, filter=dataclasses.replace(default_cfg.filter, sample_rate_hz=fs))
    rng = np.random.default_rng(8)
    truth = make_truth("static", 120.0, fs, rng)
    meas = simulate(truth, cfg.array.positions_b_m, cfg.array.axes_b, cfg.sensors.gyro, cfg.sensors.accel, rng)
    flt = build_driver(cfg, truth.q_nb[0])
    win = flt.push(meas.gyro_rad_s, meas.accel_m_s2)
    true_b = meas.sensor_truth.gyro_bias_rad_s[win.end_sample - 1]
    z = (win.gyro_bias_rad_s - true_b) / win.gyro_bias_std_rad_s
    assert np.max(np.abs(z)) < 3.0
    # and it knows it has learned little: σ stays near its prior
    assert np.all(win.gyro_bias_std_rad_s[-1] > 0.3 * cfg.sensors.gyro.bias_sigma_rad_s)


def test_pushing_in_pieces_equals_one_push(default_cfg: Config) -> None:
    cfg = load_config(ROOT / "config" / "layouts" / "misaligned.yaml")
    a, gyro, accel, q = short_run(cfg, 1000.0, 3.0, seed=2)
    whole = a.push(gyro, accel)
    b = build_driver(dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, sample_rate_hz=1000.0)), q[0])
    parts = [b.push(gyro[i:i + 37], accel[i:i + 37]) for i in range(0, gyro.shape[0], 37)]
    bias = np.concatenate([p.gyro_bias_rad_s for p in parts])
    q = np.concatenate([p.q_nb for p in parts])
    # Linearisation chunks count windows from the start, whatever the pushes: the same estimate
    # (to rounding: sums over differently sized blocks add in a different order).
    assert bias.shape == whole.gyro_bias_rad_s.shape
    assert np.max(np.abs(bias - whole.gyro_bias_rad_s) / whole.gyro_bias_std_rad_s) < 1e-9
    np.testing.assert_allclose(q, whole.q_nb, rtol=0, atol=1e-12)


def test_resume_restarts_the_attitude_rows_of_the_covariance(default_cfg: Config) -> None:
    """A saved state's attitude error and its cross-covariance belong to the saved run's attitude:
    import keeps every other block and gives the attitude this start's prior."""
    flt, gyro, accel, q = short_run(default_cfg, 1000.0, 3.0, seed=4)
    flt.push(gyro, accel)
    saved = ekf_of(flt).export_state()
    a = ekf_of(flt).params.layout.ATT
    assert np.any(saved["P"][a, 3:] != 0.0)  # the running filter has the cross-covariance
    fresh = build_driver(dataclasses.replace(default_cfg, filter=dataclasses.replace(default_cfg.filter,
                                                                                     sample_rate_hz=1000.0)), q[0])
    est = ekf_of(fresh)
    prior_att = est.state.P[a, a].copy()
    est.import_state(saved, fresh_attitude=True)
    P = est.state.P
    np.testing.assert_array_equal(P[a, 3:], 0.0)
    np.testing.assert_array_equal(P[3:, a], 0.0)
    np.testing.assert_array_equal(P[a, a], prior_att)
    np.testing.assert_array_equal(P[3:, 3:], saved["P"][3:, 3:])
    np.testing.assert_array_equal(est.state.x[3:], saved["x"][3:])


def test_a_coherent_bias_error_is_gated_although_the_window_nis_lets_it_through(default_cfg: Config) -> None:
    """A converged filter meets a window whose gyro reads 0.03 rad/s off (a step its prior says
    is impossible): over the window's M·k = 750 dof the NIS barely moves, but the compressed
    innovation (≤ d dof) is far outside its gate, and the window is rejected."""
    cfg = dataclasses.replace(default_cfg, filter=dataclasses.replace(default_cfg.filter, gyro_error_states=False))
    flt, gyro, accel, _ = short_run(cfg, 1000.0, 8.0, seed=6)
    flt.push(gyro[:6000], accel[:6000])
    est = ekf_of(flt)
    p = est.params
    M = p.samples_per_window
    sl = slice(6000, 6000 + M)
    for offset, expect_accepted in ((0.0, True), (0.03, False)):
        g = gyro[sl] + np.array([offset, 0.0, 0.0])
        z0 = p.T @ est.state.x
        info = ekf.accumulate(p, z0, g, accel[sl] @ p.model.P.T, None)
        inc = ekf.att.window_increments(g, p.dt_s, M)
        _, out = ekf.run_windows(p, est.state, info, inc)
        assert bool(out.accepted[0]) is expect_accepted
        if offset:
            assert out.nis[0] * M * p.model.rows < p.nis_gate  # the window NIS alone would pass it


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize(("layout", "self_calibration"), [("default.yaml", False), ("layouts/misaligned.yaml", False),
                                                         ("layouts/misaligned.yaml", True)])
def test_batched_compressed_information_matches_the_eigendecomposition_of_each_window(layout: str,
                                                                                      self_calibration: bool,
                                                                                      compiled: bool) -> None:
    """The loop's compressed NIS, s − 2 η·δz + δzᵀΛδz from the chunk's Schur-complement form
    (compressed_information), against ηᵀΛ⁺η of each moved window by the full eigendecomposition,
    in motion and at rest (where the bias and E blocks of Λ lose rank)."""
    if compiled and not kernels.built():
        pytest.skip("the compiled kernels were not built here")
    cfg = load_config(ROOT / "config" / layout)
    if self_calibration:
        cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, self_calibration=True),
                                  sensors=dataclasses.replace(cfg.sensors, accel=dataclasses.replace(
                                      cfg.sensors.accel, misalignment_sigma_rad=1e-3, scale_factor_sigma=1e-3)))
    flt, gyro, accel, _ = short_run(cfg, 1000.0, 4.0, seed=2, real_gyro=True)
    est = ekf_of(flt)
    p = est.params
    M = p.samples_per_window
    rng = np.random.default_rng(4)
    still = np.tile(gyro[:1] * 0.0 + 0.004, (4 * M, 1)) + 1e-3 * rng.standard_normal((4 * M, 3))
    checked = ambiguous = 0
    for g, a in ((gyro[:16 * M], accel[:16 * M]), (still, np.tile(accel[:1], (4 * M, 1)))):
        z0 = p.T @ est.state.x
        wdot = None if not est.needs_omega_dot else centred_slope(
            np.vstack((np.repeat(g[:1], 8, axis=0), g, np.repeat(g[-1:], 8, axis=0))), 8, 1e-3)
        info = ekf.accumulate(p, z0, g, a @ p.model.P.T, wdot, a if self_calibration else None)
        s, dof = ekf.compressed_information(info.Lam, info.eta, info.R, M, p.z_accel, compiled=compiled)
        s_other, dof_other = ekf.compressed_information(info.Lam, info.eta, info.R, M, p.z_accel,
                                                        compiled=not compiled)
        # The two forms: the same ranks; the same s but for the rounding of a solve with S + δI,
        # whose condition reaches 1e12 at rest (where S loses rank).
        assert np.array_equal(dof, dof_other)
        assert s == pytest.approx(s_other, rel=1e-6, abs=1e-6)
        assert np.all(dof < info.Lam.shape[1])  # one window never sees E apart from ε: Λ is singular
        for i in range(info.eta.shape[0]):
            Lam = info.Lam[i]
            dz = 1e-4 * rng.standard_normal(Lam.shape[0])
            eta = info.eta[i] - Lam @ dz
            w, V = np.linalg.eigh(Lam)
            delta = 1e-12 * np.max(np.diag(Lam))
            if np.any((w > 0.1 * delta) & (w < 10.0 * delta)):
                ambiguous += 1  # an eigenvalue at the threshold: the rank is a matter of rounding
                continue
            keep = w > delta
            e = V[:, keep].T @ eta
            want = float(e @ (e / w[keep]))
            got = float(s[i] - 2.0 * info.eta[i] @ dz + dz @ Lam @ dz)
            # To 1e-4 of itself: the weakest direction kept can be 1e-11 of Λ's largest, where the
            # eigendecomposition is itself good to ~1e-5 (both agree to 1e-6 elsewhere).
            assert got == pytest.approx(want, rel=1e-4, abs=1e-6)
            assert dof[i] == np.count_nonzero(keep)
            gate = p.compressed_gate
            assert ekf.compressed_innovation_ok(Lam, eta, 0.0, gate) == (got <= gate[dof[i]])
            checked += 1
    assert checked >= 18 and ambiguous <= 2


def test_alignment_at_rest_seeds_the_accelerometer_bias(default_cfg: Config) -> None:
    """At rest ω = 0 and P cancels f, so the force-free rows are the accelerometer bias: the
    alignment's mean rows seed it, to the mean's own σ, where the prior knew 5 mg."""
    from companion.ingest.build import align_at_rest_cfg, start_driver

    cfg = dataclasses.replace(default_cfg, filter=dataclasses.replace(default_cfg.filter, sample_rate_hz=1000.0))
    rng = np.random.default_rng(9)
    n = 2000
    axes = np.asarray(cfg.array.axes_b, dtype=float)
    f = np.array([0.3, -0.2, -9.79])
    bias = 0.05 * rng.standard_normal(axes.shape[0])
    sd = cfg.sensors.accel.noise_density_m_s2_rthz * np.sqrt(1000.0)
    accel = axes @ f + bias + sd * rng.standard_normal((n, axes.shape[0]))
    gyro = 8.7e-5 * np.sqrt(1000.0) * rng.standard_normal((n, 3)) + 0.004
    alignment = align_at_rest_cfg(cfg, gyro, np.tile(f, (n, 1)), accel_m_s2=accel)
    assert alignment.accel_rows_seed is not None
    est = ekf_of(start_driver(cfg, alignment))
    L = est.params.layout
    P_rows = est.model.P
    sigma = np.sqrt(np.diag(est.state.P[L.ACCEL_BIAS_CONST, L.ACCEL_BIAS_CONST]
                            + 2 * est.state.P[L.ACCEL_BIAS_CONST, L.ACCEL_BIAS_MARKOV]
                            + est.state.P[L.ACCEL_BIAS_MARKOV, L.ACCEL_BIAS_MARKOV]))
    err = est.accel_bias_m_s2 - P_rows @ bias
    assert np.all(np.abs(err) < 4 * sigma)
    assert np.all(sigma < 0.05 * cfg.sensors.accel.bias_sigma_m_s2)  # from 5 mg to the mean's own σ


def test_the_calibration_check_sees_whole_blocks_however_the_windows_are_pushed() -> None:
    """The check's inputs wait until they complete one of its blocks: pushed one window at a time
    (the live loop) or in pieces of any size (a replay), it is fed the same blocks and so tests
    the same sums at the same windows."""
    cfg = load_config(ROOT / "config" / "default.yaml")
    drv0, gyro, accel, _ = short_run(cfg, 1000.0, 60.0, seed=5, real_gyro=True)
    M = ekf_of(drv0).params.samples_per_window
    checks = []
    for pieces in ([gyro.shape[0]], [M] * (gyro.shape[0] // M), [7 * M, 3 * M, 31 * M, M, 50 * M] * 40):
        drv, _, _, _ = short_run(cfg, 1000.0, 1.0, seed=5, real_gyro=True)  # a fresh driver, same start
        est = ekf_of(drv)
        fed = []
        i = 0
        for n in pieces:
            if i >= gyro.shape[0]:
                break
            drv.push(gyro[i:i + n], accel[i:i + n])
            i += n
            fed.append(est.calibration_check.windows % est.calibration_check.settings.block_windows)
        assert set(fed) == {0}  # the check is always at a block boundary
        check = est.calibration_check
        assert check.last is not None
        checks.append((check.tests, check.windows, check.last.window, check.last.chi2, check.last.dof))
    assert len({c[:3] + c[4:] for c in checks}) == 1
    assert [c[3] for c in checks] == pytest.approx([checks[0][3]] * 3, rel=1e-9)


@pytest.mark.parametrize("nw", [0, 1, 7])
def test_compiled_offset_and_cov_equals_the_numpy_form_and_the_jacobian_definition(nw: int) -> None:
    """_kernels.offset_and_cov against the numpy form, and both against A (T P Tᵀ) Aᵀ with the
    full Jacobian [I, B] of o = (I − E)⁻¹ ε built from error_jacobian, on random states."""
    if not kernels.built():
        pytest.skip("the compiled kernels were not built here")
    rng = np.random.default_rng(7 + nw)
    b = 1e-3 * rng.standard_normal((nw, 3))
    E = 2e-2 * rng.standard_normal((nw, 9))
    root = rng.standard_normal((nw, 12, 12)) * 1e-3
    P = root @ root.transpose(0, 2, 1) + 1e-8 * np.eye(12)
    args = (b, E, P[:, :3, :3], P[:, :3, 3:], P[:, 3:, 3:])
    o_c, cov_c = ekf.offset_and_cov(*args, compiled=True)
    o_n, cov_n = ekf.offset_and_cov(*args, compiled=False)
    assert o_c.shape == (nw, 3) and cov_c.shape == (nw, 3, 3)
    np.testing.assert_allclose(o_c, o_n, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(cov_c, cov_n, rtol=1e-10, atol=1e-20)
    for w in range(nw):
        A = np.linalg.inv(np.eye(3) - E[w].reshape(3, 3))
        o = A @ b[w]
        J = A @ np.hstack((np.eye(3), ekf.error_jacobian(o)))  # ∂o/∂(ε, E)
        np.testing.assert_allclose(o_c[w], o, rtol=1e-12)
        np.testing.assert_allclose(cov_c[w], J @ P[w] @ J.T, rtol=1e-9, atol=1e-20)


@pytest.mark.skipif(not kernels.built(), reason="the compiled kernels were not built")
@pytest.mark.parametrize(("layout", "gyro_errors"), [("default.yaml", False), ("layouts/misaligned.yaml", False),
                                                   ("default.yaml", True), ("layouts/misaligned.yaml", True)])
def test_compiled_window_information_equals_the_numpy_form(layout: str, gyro_errors: bool) -> None:
    """_kernels.window_information against accumulate's numpy form: every output to ~1e-12 (the same
    sums in another order), ω̇ where the layout leaks it, the gyro error states on and off."""
    cfg = load_config(ROOT / "config" / layout)
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, gyro_error_states=gyro_errors))
    flt, gyro, accel, _ = short_run(cfg, 1000.0, 1.0, seed=9)
    p = ekf_of(flt).params
    M, k = p.samples_per_window, p.model.rows
    E = np.array([[0.01, 0.002, -0.001], [-0.003, -0.008, 0.0015], [0.002, 0.001, 0.005]])
    z0 = np.r_[0.01, -0.02, 0.005, 0.03 * np.ones(k), E.ravel() if gyro_errors else []]
    nw = gyro.shape[0] // M
    g, y = gyro[:nw * M], (accel @ p.model.P.T)[:nw * M]
    leaks = p.model.omega_dot_leak > 1e-9  # ω̇ enters (any rate history does for this comparison)
    wdot = 0.5 * np.random.default_rng(1).standard_normal(g.shape) if leaks else None
    assert (wdot is not None) == (layout != "default.yaml")
    fast = ekf.accumulate(p, z0, g, y, wdot, compiled=True)
    with kernels.numpy_forms():
        ref = ekf.accumulate(p, z0, g, y, wdot)
    for name in ("Lam", "eta", "rho", "R", "G_mean", "ww_sum", "r_sum", "w_sum", "wt_sum", "rt_sum"):
        a, b = getattr(fast, name), getattr(ref, name)
        assert a.shape == b.shape, name
        scale = float(np.max(np.abs(b))) if b.size else 0.0
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13 * scale, err_msg=name)
