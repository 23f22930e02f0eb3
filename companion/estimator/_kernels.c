/* The per-window loop of the batched EKF (companion.estimator.ekf.run_windows), compiled.
 *
 * The same arithmetic as the numpy loop in ekf._run_windows_numpy, window after window:
 * attitude propagation over the window (one exponential, mid-window and end attitudes), the
 * attitude rows of Φ and Q_d rotated by the mid-window C_nb, P ← Φ P Φᵀ + Q_d, the reduction
 * z = T x, the information update, the NIS gate and the attitude reset.  Only the window's matrices are touched, so there is nothing numpy
 * gains over plain loops at these sizes (n ≤ ~50 states); what the numpy loop pays is ~45 calls
 * of a few µs each per window.
 *
 * Φ has the structure the error-state model gives it (checked by the caller, which falls back
 * to numpy otherwise): the attitude block is I, the rows below it are zero in the attitude
 * columns and diagonal (the Gauss–Markov decays) elsewhere, so
 *
 *     Φ = [[I, A], [0, D]],  A = C_nb · (attitude rows of Φ at C = I),  D diagonal
 *     Φ P Φᵀ = [[Paa + A Pra + G Aᵀ, G D], [D (Pra + Prr Aᵀ), D Prr D]],  G = Par + A Prr
 *
 * which is ~3·r² multiply-adds (r = n − 3) instead of 2·n³ for the dense product.
 *
 * The update takes the window's information as a factor (ekf.information_factor, formed here
 * from the window's moments): Λ = UᵀU,
 * η = Uᵀv with U of q = 2k rows, however many states z has.  The window is then a q-dimensional
 * measurement of z with unit noise, and correct_information's d × d solve of I + Λ Pzz becomes a
 * q × q Cholesky factorisation (push-through: (I + UᵀU Pzz)⁻¹ Uᵀ = Uᵀ (I + U Pzz Uᵀ)⁻¹):
 *
 *     S = I + U Pzz Uᵀ = L Lᵀ,  Y = U (P Tᵀ)ᵀ,  Z = L⁻¹ Y,  w = L⁻¹ v
 *     x⁺ = x + Zᵀ w,  P⁺ = P − Zᵀ Z,  NIS = ρ − (|v|² − |w|²)
 *
 * with v, ρ moved to the chunk's current state first (v − U δz, ρ − 2 η·δz + δzᵀΛδz).
 *
 * Plain CPython extension over the buffer protocol (no numpy headers): every array is a
 * C-contiguous float64 buffer whose size is checked against the dimensions passed.  The GIL is
 * released while the loop runs.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <limits.h>
#include <math.h>
#include <string.h>
#include <stdlib.h>

#define SMALL_ANGLE_RAD 1e-6 /* companion.estimator.quaternion.SMALL_ANGLE_RAD */

/* exp of a rotation vector as a unit quaternion (quaternion._exp_tuple). */
static void quat_exp(double x, double y, double z, double e[4]) {
    double angle = sqrt(x * x + y * y + z * z);
    double k = angle < SMALL_ANGLE_RAD ? 0.5 - angle * angle / 48.0 : sin(0.5 * angle) / angle;
    e[0] = cos(0.5 * angle);
    e[1] = k * x;
    e[2] = k * y;
    e[3] = k * z;
}

/* out = p ⊗ q (quaternion._mul_tuple); out may not alias p or q. */
static void quat_mul(const double p[4], const double q[4], double out[4]) {
    out[0] = p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3];
    out[1] = p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2];
    out[2] = p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1];
    out[3] = p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0];
}

/* Renormalise with a non-negative scalar part (quaternion._unit_tuple). */
static void quat_unit(const double q[4], double out[4]) {
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (q[0] < 0.0) n = -n;
    for (int a = 0; a < 4; a++) out[a] = q[a] / n;
}

/* q ← exp(v) ⊗ q for a NED rotation vector v (quaternion.correct_tuple). */
static void quat_correct(double q[4], double x, double y, double z) {
    double e[4], t[4];
    quat_exp(x, y, z, e);
    quat_mul(e, q, t);
    quat_unit(t, q);
}

/* q_mid = q ⊗ exp(φ/2), q ← q_mid ⊗ exp(φ/2), each renormalised (quaternion.propagate_half_tuple). */
static void quat_propagate_half(double q[4], const double phi[3], double q_mid[4]) {
    double h[4], t[4];
    quat_exp(0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2], h);
    quat_mul(q, h, t);
    quat_unit(t, q_mid);
    quat_mul(q_mid, h, t);
    quat_unit(t, q);
}

/* C_nb (row-major 3×3) of a unit quaternion (quaternion.dcm_tuple). */
static void quat_dcm(const double q[4], double C[9]) {
    double w = q[0], x = q[1], y = q[2], z = q[3];
    C[0] = 1 - 2 * (y * y + z * z);
    C[1] = 2 * (x * y - w * z);
    C[2] = 2 * (x * z + w * y);
    C[3] = 2 * (x * y + w * z);
    C[4] = 1 - 2 * (x * x + z * z);
    C[5] = 2 * (y * z - w * x);
    C[6] = 2 * (x * z - w * y);
    C[7] = 2 * (y * z + w * x);
    C[8] = 1 - 2 * (x * x + y * y);
}

/* L (n×n, lower triangle) with L Lᵀ = A, from A's lower triangle; 0 when A is not positive
 * definite (a non-finite input among them). */
static int cholesky_lower(const double *A, double *L, int n) {
    for (int a = 0; a < n; a++)
        for (int c = 0; c <= a; c++) {
            double s = A[a * n + c];
            for (int e = 0; e < c; e++) s -= L[a * n + e] * L[c * n + e];
            if (a == c) {
                if (!(s > 0.0)) return 0;
                L[a * n + a] = sqrt(s);
            } else {
                L[a * n + c] = s / L[c * n + c];
            }
        }
    return 1;
}

typedef struct {
    Py_buffer view;
    int held;
} Buf;

/* `obj`'s buffer into `b`: C-contiguous, `count` items of `item` bytes (float64: sizeof(double)). */
static int take(PyObject *obj, Buf *b, Py_ssize_t count, Py_ssize_t item, int writable, const char *name) {
    b->held = 0;
    if (PyObject_GetBuffer(obj, &b->view, PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0)) < 0) {
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous%s buffer is needed", name, writable ? " writable" : "");
        return -1;
    }
    b->held = 1;
    if (b->view.len != count * item) {
        PyErr_Format(PyExc_ValueError, "%s: %zd bytes, expected %zd", name, b->view.len, count * item);
        return -1;
    }
    return 0;
}

enum {
    B_X, B_P, B_Q, B_DECAY, B_PHI_ROWS, B_QD0, B_T, B_Z0, B_ROT_A, B_ROT_B, B_EARTH, B_R, B_WSUM, B_WTSUM, B_GMEAN, B_RSUM, B_RTSUM, B_SFLAT, B_RHO,
    B_LIMIT, B_OUT_Q, B_OUT_X, B_OUT_P, B_OUT_DZ, B_OUT_PZZ, B_OUT_NIS, B_OUT_OK, B_COUNT
};

static const char *NAMES[B_COUNT] = {
    "x", "P", "q", "decay", "phi_rows", "Qd0", "T", "z0", "rot_a", "rot_B", "earth", "R", "w_sum", "wt_sum", "G_mean", "r_sum", "rt_sum", "S_flat", "rho",
    "nis_limit", "out_q", "out_x", "out_P", "out_dz", "out_pzz", "out_nis", "out_ok"};

static const int WRITABLE[B_COUNT] = {1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1};

static PyObject *run_windows(PyObject *self, PyObject *args) {
    (void)self;
    int n, d, nw, k, M, eb, er, ge, phi_per_window, has_earth;
    PyObject *obj[B_COUNT];
    if (!PyArg_ParseTuple(args, "iiiiiiiiiiOOOOOOOOOOOOOOOOOOOOOOOOOOO", &n, &d, &nw, &k, &M, &eb, &er, &ge,
                          &phi_per_window, &has_earth, &obj[B_X], &obj[B_P], &obj[B_Q], &obj[B_DECAY],
                          &obj[B_PHI_ROWS], &obj[B_QD0], &obj[B_T], &obj[B_Z0], &obj[B_ROT_A], &obj[B_ROT_B],
                          &obj[B_EARTH], &obj[B_R], &obj[B_WSUM], &obj[B_WTSUM], &obj[B_GMEAN], &obj[B_RSUM],
                          &obj[B_RTSUM], &obj[B_SFLAT], &obj[B_RHO], &obj[B_LIMIT], &obj[B_OUT_Q], &obj[B_OUT_X],
                          &obj[B_OUT_P], &obj[B_OUT_DZ], &obj[B_OUT_PZZ], &obj[B_OUT_NIS], &obj[B_OUT_OK]))
        return NULL;
    if (n < 4 || k < 1 || k > 32 || M < 1 || d < 3 + k || nw < 0 || eb < 3 || eb + 3 > n || er < 3 || er + 3 > n || ge + 9 > n ||
        (ge >= 0 && ge < 3)) {
        PyErr_SetString(PyExc_ValueError, "run_windows: inconsistent dimensions or state slices");
        return NULL;
    }
    const int r = n - 3;
    const Py_ssize_t counts[B_COUNT] = {
        n, (Py_ssize_t)n * n, 4, n, (Py_ssize_t)(phi_per_window ? nw : 1) * 3 * r, (Py_ssize_t)n * n,
        (Py_ssize_t)d * n, d, (Py_ssize_t)nw * 3, (Py_ssize_t)nw * 9, 3, (Py_ssize_t)nw * k * k, (Py_ssize_t)nw * 3,
        (Py_ssize_t)nw * 3, (Py_ssize_t)nw * k * (d - 3 - k), (Py_ssize_t)nw * k, (Py_ssize_t)nw * k, (Py_ssize_t)k * 9, nw, nw, (Py_ssize_t)nw * 4, (Py_ssize_t)nw * n, (Py_ssize_t)nw * n * n,
        (Py_ssize_t)nw * d, (Py_ssize_t)nw * d * d, nw, nw};
    Buf b[B_COUNT];
    int ok = 1;
    for (int i = 0; i < B_COUNT; i++) b[i].held = 0;
    for (int i = 0; i < B_COUNT && ok; i++)
        if (take(obj[i], &b[i], counts[i], i == B_OUT_OK ? 1 : (Py_ssize_t)sizeof(double), WRITABLE[i], NAMES[i]) < 0)
            ok = 0;
    /* Scratch: A, QA, G (3×r each), the propagated P (n×n), P Tᵀ (d×n, transposed), Pzz (d×d),
     * Y and Z (q×n each), U and U Pzz (q×d), S and its factor L (q×q), R's factor (k×k), vectors. */
    const int q = M > 1 ? 2 * k : k, p = d - 3 - k;
    size_t scratch = (size_t)9 * r + (size_t)n * n + (size_t)n * d + (size_t)d * d + (size_t)2 * q * n +
                     (size_t)2 * q * d + (size_t)2 * q * q + (size_t)k * k + (size_t)d + (size_t)4 * q;
    double *work = ok ? (double *)PyMem_RawMalloc(scratch * sizeof(double)) : NULL;
    int *t_col = ok ? (int *)PyMem_RawMalloc((size_t)d * n * sizeof(int) + sizeof(int)) : NULL;
    double *t_val = ok ? (double *)PyMem_RawMalloc((size_t)d * n * sizeof(double) + sizeof(double)) : NULL;
    int *t_start = ok ? (int *)PyMem_RawMalloc((size_t)(d + 1) * sizeof(int)) : NULL;
    if (ok && (!work || !t_col || !t_val || !t_start)) {
        PyErr_NoMemory();
        ok = 0;
    }
    if (ok) {
        double *x = (double *)b[B_X].view.buf, *P = (double *)b[B_P].view.buf, *q_nb = (double *)b[B_Q].view.buf;
        const double *decay = (const double *)b[B_DECAY].view.buf;
        const double *phi_rows = (const double *)b[B_PHI_ROWS].view.buf;
        const double *Qd0 = (const double *)b[B_QD0].view.buf, *T = (const double *)b[B_T].view.buf;
        const double *z0 = (const double *)b[B_Z0].view.buf;
        const double *rot_a = (const double *)b[B_ROT_A].view.buf, *rot_B = (const double *)b[B_ROT_B].view.buf;
        const double *earth = (const double *)b[B_EARTH].view.buf;
        const double *R_all = (const double *)b[B_R].view.buf, *w_sum = (const double *)b[B_WSUM].view.buf;
        const double *wt_sum = (const double *)b[B_WTSUM].view.buf, *G_mean = (const double *)b[B_GMEAN].view.buf;
        const double *r_sum = (const double *)b[B_RSUM].view.buf, *rt_sum = (const double *)b[B_RTSUM].view.buf;
        const double *S_flat = (const double *)b[B_SFLAT].view.buf;
        const double sqrt_m = sqrt((double)M), tt = M * ((double)M * M - 1) / 12.0, sqrt_tt = sqrt(tt);
        const double *rho_all = (const double *)b[B_RHO].view.buf, *limit = (const double *)b[B_LIMIT].view.buf;
        double *out_q = (double *)b[B_OUT_Q].view.buf, *out_x = (double *)b[B_OUT_X].view.buf;
        double *out_P = (double *)b[B_OUT_P].view.buf, *out_dz = (double *)b[B_OUT_DZ].view.buf;
        double *out_pzz = (double *)b[B_OUT_PZZ].view.buf, *out_nis = (double *)b[B_OUT_NIS].view.buf;
        unsigned char *out_ok = (unsigned char *)b[B_OUT_OK].view.buf;

        double *A = work, *QA = A + 3 * r, *G = QA + 3 * r, *Pp = G + 3 * r, *PTt = Pp + (size_t)n * n;
        double *Pzz = PTt + (size_t)n * d, *Y = Pzz + (size_t)d * d, *Z = Y + (size_t)q * n;
        double *UPzz = Z + (size_t)q * n, *Lc = UPzz + (size_t)q * d, *dz = Lc + (size_t)q * q;
        double *vv = dz + d, *Ud = vv + q, *wv = Ud + q, *v = wv + q, *U = v + q, *Cr = U + (size_t)q * d;
        double *Sm = Cr + (size_t)k * k;
        /* T's nonzeros by row (it selects and sums state entries). */
        int nnz = 0;
        for (int j = 0; j < d; j++) {
            t_start[j] = nnz;
            for (int c = 0; c < n; c++)
                if (T[(size_t)j * n + c] != 0.0) {
                    t_col[nnz] = c;
                    t_val[nnz] = T[(size_t)j * n + c];
                    nnz++;
                }
        }
        t_start[d] = nnz;

        Py_BEGIN_ALLOW_THREADS
        for (int w = 0; w < nw; w++) {
            const double *rows = phi_rows + (phi_per_window ? (size_t)w * 3 * r : 0);
            double bias[3], phi[3], q_mid[4], C[9];
            for (int a = 0; a < 3; a++) bias[a] = x[eb + a] + x[er + a];
            const double *ra = rot_a + 3 * w, *rB = rot_B + 9 * w;
            if (ge >= 0) {
                const double *E = x + ge;
                double e1[3], bv[3], ph[3];
                for (int a = 0; a < 3; a++) e1[a] = E[3 * a] * bias[0] + E[3 * a + 1] * bias[1] + E[3 * a + 2] * bias[2];
                for (int a = 0; a < 3; a++)
                    bv[a] = bias[a] + e1[a] + (E[3 * a] * e1[0] + E[3 * a + 1] * e1[1] + E[3 * a + 2] * e1[2]);
                for (int a = 0; a < 3; a++) ph[a] = ra[a] + (rB[3 * a] * bv[0] + rB[3 * a + 1] * bv[1] + rB[3 * a + 2] * bv[2]);
                for (int a = 0; a < 3; a++)
                    phi[a] = ph[a] - (E[3 * a] * ph[0] + E[3 * a + 1] * ph[1] + E[3 * a + 2] * ph[2]);
            } else {
                for (int a = 0; a < 3; a++)
                    phi[a] = ra[a] + (rB[3 * a] * bias[0] + rB[3 * a + 1] * bias[1] + rB[3 * a + 2] * bias[2]);
            }
            quat_propagate_half(q_nb, phi, q_mid);
            if (has_earth) quat_correct(q_nb, earth[0], earth[1], earth[2]);
            quat_dcm(q_mid, C);
            /* Attitude rows of Φ and of Q_d over the other states, rotated by C. */
            for (int a = 0; a < 3; a++)
                for (int j = 0; j < r; j++) {
                    A[a * r + j] = C[3 * a] * rows[j] + C[3 * a + 1] * rows[r + j] + C[3 * a + 2] * rows[2 * r + j];
                    QA[a * r + j] = C[3 * a] * Qd0[3 + j] + C[3 * a + 1] * Qd0[n + 3 + j] +
                                    C[3 * a + 2] * Qd0[2 * n + 3 + j];
                }
            for (int j = 0; j < n; j++) x[j] *= decay[j];
            /* P ← Φ P Φᵀ + Q_d on the blocks (see the header). */
            for (int a = 0; a < 3; a++) {
                double *Ga = G + a * r;
                memcpy(Ga, P + (size_t)a * n + 3, (size_t)r * sizeof(double));
                for (int l = 0; l < r; l++) {
                    const double al = A[a * r + l], *Pl = P + (size_t)(3 + l) * n + 3;
                    for (int j = 0; j < r; j++) Ga[j] += al * Pl[j];
                }
            }
            for (int a = 0; a < 3; a++)
                for (int c = 0; c < 3; c++) {
                    double s = P[(size_t)a * n + c];
                    for (int l = 0; l < r; l++)
                        s += A[a * r + l] * P[(size_t)(3 + l) * n + c] + G[a * r + l] * A[c * r + l];
                    Pp[(size_t)a * n + c] = s + Qd0[(size_t)a * n + c];
                }
            for (int a = 0; a < 3; a++)
                for (int j = 0; j < r; j++) Pp[(size_t)a * n + 3 + j] = G[a * r + j] * decay[3 + j] + QA[a * r + j];
            for (int i = 0; i < r; i++) {
                const double *Pi = P + (size_t)(3 + i) * n;
                double di = decay[3 + i];
                double s0 = Pi[0], s1 = Pi[1], s2 = Pi[2];
                for (int l = 0; l < r; l++) {
                    double pl = Pi[3 + l];
                    s0 += pl * A[l];
                    s1 += pl * A[r + l];
                    s2 += pl * A[2 * r + l];
                }
                Pp[(size_t)(3 + i) * n] = di * s0 + QA[i];
                Pp[(size_t)(3 + i) * n + 1] = di * s1 + QA[r + i];
                Pp[(size_t)(3 + i) * n + 2] = di * s2 + QA[2 * r + i];
                double *row = Pp + (size_t)(3 + i) * n + 3;
                const double *q_row = Qd0 + (size_t)(3 + i) * n + 3;
                for (int j = 0; j < r; j++) row[j] = di * Pi[3 + j] * decay[3 + j] + q_row[j];
            }
            memcpy(P, Pp, (size_t)n * n * sizeof(double));
            /* z = T x: δz, P Tᵀ, T P Tᵀ. */
            for (int j = 0; j < d; j++) {
                double s = 0.0;
                for (int e = t_start[j]; e < t_start[j + 1]; e++) s += t_val[e] * x[t_col[e]];
                dz[j] = s - z0[j];
            }
            /* (P Tᵀ)ᵀ = T Pᵀ row by row: sums of P's columns, read along P's rows. */
            for (int j = 0; j < d; j++) {
                double *row = PTt + (size_t)j * n;
                for (int i = 0; i < n; i++) {
                    double s = 0.0;
                    for (int e = t_start[j]; e < t_start[j + 1]; e++) s += t_val[e] * P[(size_t)i * n + t_col[e]];
                    row[i] = s;
                }
            }
            for (int j = 0; j < d; j++)
                for (int l = 0; l < d; l++) {
                    double s = 0.0;
                    for (int e = t_start[j]; e < t_start[j + 1]; e++) s += t_val[e] * PTt[(size_t)l * n + t_col[e]];
                    Pzz[(size_t)j * d + l] = s;
                }
            memcpy(out_dz + (size_t)w * d, dz, (size_t)d * sizeof(double));
            memcpy(out_pzz + (size_t)w * d * d, Pzz, (size_t)d * d * sizeof(double));
            /* The window's information as a factor (ekf.information_factor): with R = C Cᵀ,
             * U = [√M C⁻¹H₀; √Σt² C⁻¹H₁], v = [C⁻¹Σr / √M; C⁻¹Σtr / √Σt²], H₀ = [−J̄, I, Ḡ] and
             * H₁ = [−2 S ṡ, 0, 0] (J̄ = 2 S ω̄ at the window's mean rate, ṡ its slope). */
            const int chol_ok = cholesky_lower(R_all + (size_t)w * k * k, Cr, k);
            {
                const double *ws = w_sum + 3 * (size_t)w, *wts = wt_sum + 3 * (size_t)w;
                const double *Gw = G_mean + (size_t)w * k * p, *rs = r_sum + (size_t)w * k, *rts = rt_sum + (size_t)w * k;
                for (int j = 0; j < k; j++) {
                    double *U0 = U + (size_t)j * d, *U1 = U + (size_t)(k + j) * d;
                    const double *Sj = S_flat + 9 * j;
                    for (int a = 0; a < 3; a++) {
                        U0[a] = (-2.0 / M) * (Sj[3 * a] * ws[0] + Sj[3 * a + 1] * ws[1] + Sj[3 * a + 2] * ws[2]);
                        if (M > 1)
                            U1[a] = (-2.0 / tt) * (Sj[3 * a] * wts[0] + Sj[3 * a + 1] * wts[1] + Sj[3 * a + 2] * wts[2]);
                    }
                    for (int l = 0; l < k; l++) U0[3 + l] = j == l ? 1.0 : 0.0;
                    for (int l = 0; l < p; l++) U0[3 + k + l] = Gw[(size_t)j * p + l];
                    if (M > 1)
                        for (int l = 3; l < d; l++) U1[l] = 0.0;
                    v[j] = rs[j];
                    if (M > 1) v[k + j] = rts[j];
                }
                /* Forward substitution by C, row by row, then the scale factors. */
                for (int j = 0; j < k && chol_ok; j++) {
                    double *U0 = U + (size_t)j * d, *U1 = U + (size_t)(k + j) * d;
                    for (int e = 0; e < j; e++) {
                        const double c = Cr[j * k + e], *E0 = U + (size_t)e * d, *E1 = U + (size_t)(k + e) * d;
                        for (int l = 0; l < d; l++) U0[l] -= c * E0[l];
                        v[j] -= c * v[e];
                        if (M > 1) {
                            for (int l = 0; l < 3; l++) U1[l] -= c * E1[l];
                            v[k + j] -= c * v[k + e];
                        }
                    }
                    const double inv = 1.0 / Cr[j * k + j];
                    for (int l = 0; l < d; l++) U0[l] *= inv;
                    v[j] *= inv;
                    if (M > 1) {
                        for (int l = 0; l < 3; l++) U1[l] *= inv;
                        v[k + j] *= inv;
                    }
                }
                for (int j = 0; j < k; j++) {
                    double *U0 = U + (size_t)j * d, *U1 = U + (size_t)(k + j) * d;
                    for (int l = 0; l < d; l++) U0[l] *= sqrt_m;
                    v[j] /= sqrt_m;
                    if (M > 1) {
                        for (int l = 0; l < 3; l++) U1[l] *= sqrt_tt;
                        v[k + j] /= sqrt_tt;
                    }
                }
            }
            /* The window's residuals at the current state: v − U δz, ρ − 2 η·δz + δzᵀΛδz. */
            double rho = rho_all[w], vsq = 0.0;
            for (int a = 0; a < q; a++) {
                double s = 0.0;
                for (int j = 0; j < d; j++) s += U[(size_t)a * d + j] * dz[j];
                Ud[a] = s;
                vv[a] = v[a] - s;
                rho -= 2.0 * v[a] * s - s * s;
                vsq += vv[a] * vv[a];
            }
            /* Y = U (P Tᵀ)ᵀ (q×n), U Pzz (q×d), S = I + U Pzz Uᵀ = L Lᵀ. */
            for (int a = 0; a < q; a++) {
                double *Ya = Y + (size_t)a * n, *Ma = UPzz + (size_t)a * d;
                const double *Ua = U + (size_t)a * d;
                for (int i = 0; i < n; i++) Ya[i] = 0.0;
                for (int l = 0; l < d; l++) Ma[l] = 0.0;
                for (int j = 0; j < d; j++) {
                    const double u = Ua[j], *Pj = PTt + (size_t)j * n, *Zj = Pzz + (size_t)j * d;
                    if (u == 0.0) continue;
                    for (int i = 0; i < n; i++) Ya[i] += u * Pj[i];
                    for (int l = 0; l < d; l++) Ma[l] += u * Zj[l];
                }
            }
            for (int a = 0; a < q; a++)
                for (int c = 0; c <= a; c++) {
                    double s = a == c ? 1.0 : 0.0;
                    const double *Ma = UPzz + (size_t)a * d, *Uc = U + (size_t)c * d;
                    for (int l = 0; l < d; l++) s += Ma[l] * Uc[l];
                    Sm[a * q + c] = s;
                }
            /* Not positive definite (a non-finite input): NIS NaN, the window rejected. */
            const int pd = chol_ok && cholesky_lower(Sm, Lc, q);
            double nis = NAN;
            if (pd) {
                /* Z = L⁻¹ Y, w = L⁻¹ v (forward substitution, row by row). */
                double wsq = 0.0;
                for (int a = 0; a < q; a++) {
                    double *Za = Z + (size_t)a * n;
                    memcpy(Za, Y + (size_t)a * n, (size_t)n * sizeof(double));
                    double s = vv[a];
                    for (int e = 0; e < a; e++) {
                        const double l = Lc[a * q + e], *Ze = Z + (size_t)e * n;
                        for (int i = 0; i < n; i++) Za[i] -= l * Ze[i];
                        s -= l * wv[e];
                    }
                    const double inv = 1.0 / Lc[a * q + a];
                    for (int i = 0; i < n; i++) Za[i] *= inv;
                    wv[a] = s * inv;
                    wsq += wv[a] * wv[a];
                }
                nis = rho - (vsq - wsq);
            }
            int accepted = nis <= limit[w]; /* NaN: rejected */
            if (accepted) {
                /* x += Zᵀ w, P −= Zᵀ Z (the lower triangle, mirrored). */
                for (int a = 0; a < q; a++) {
                    const double wa = wv[a], *Za = Z + (size_t)a * n;
                    for (int i = 0; i < n; i++) x[i] += wa * Za[i];
                }
                for (int i = 0; i < n; i++) {
                    double *Pi = P + (size_t)i * n;
                    for (int a = 0; a < q; a++) {
                        const double zi = Z[(size_t)a * n + i], *Za = Z + (size_t)a * n;
                        for (int j = 0; j <= i; j++) Pi[j] -= zi * Za[j];
                    }
                    for (int j = 0; j < i; j++) P[(size_t)j * n + i] = Pi[j];
                }
                /* Reset: fold δθ into the nominal attitude (q_true = exp(δθ_n) ⊗ q̂). */
                quat_correct(q_nb, x[0], x[1], x[2]);
                x[0] = x[1] = x[2] = 0.0;
            }
            memcpy(out_q + (size_t)w * 4, q_nb, 4 * sizeof(double));
            memcpy(out_x + (size_t)w * n, x, (size_t)n * sizeof(double));
            memcpy(out_P + (size_t)w * n * n, P, (size_t)n * n * sizeof(double));
            out_nis[w] = nis;
            out_ok[w] = (unsigned char)accepted;
        }
        Py_END_ALLOW_THREADS
    }
    PyMem_RawFree(work);
    PyMem_RawFree(t_col);
    PyMem_RawFree(t_val);
    PyMem_RawFree(t_start);
    for (int i = 0; i < B_COUNT; i++)
        if (b[i].held) PyBuffer_Release(&b[i].view);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

/* window_moments(M, k, has_wdot, g, y, wdot, corr, bias, S6, offset, c, rr, m1, ts, rs, tr, wdot_sum)
 *
 * The per-sample pass of ekf.accumulate for W = n / M windows of M samples (ekf._sample_moments):
 *     ω̂ = corr ω_g − bias,  r = y − S6 [ω̂²; products] + offset − c corr ω̇_g
 * and per window Σ r rᵀ (rr, W×k×k), Σ ω̂ (m1), Σ t ω̂ (ts), Σ r (rs), Σ t r (tr), Σ ω̇_g (wdot_sum,
 * raw), t the offset from the window's middle. */
static PyObject *window_moments(PyObject *self, PyObject *args) {
    (void)self;
    int M, k, has_wdot;
    PyObject *obj[14];
    if (!PyArg_ParseTuple(args, "iiiOOOOOOOOOOOOOO", &M, &k, &has_wdot, &obj[0], &obj[1], &obj[2], &obj[3],
                          &obj[4], &obj[5], &obj[6], &obj[7], &obj[8], &obj[9], &obj[10], &obj[11], &obj[12],
                          &obj[13]))
        return NULL;
    static const char *names[14] = {"g", "y", "wdot", "corr", "bias", "S6", "offset", "c",
                                    "rr", "m1", "ts", "rs", "tr", "wdot_sum"};
    if (M < 1 || k < 1 || k > 64) {
        PyErr_SetString(PyExc_ValueError, "window_moments: M ≥ 1 and 1 ≤ k ≤ 64");
        return NULL;
    }
    Buf b[14];
    for (int i = 0; i < 14; i++) b[i].held = 0;
    int ok = 1;
    Py_ssize_t n = 0, nw = 0;
    /* g sets the sizes: n samples, W = n / M windows. */
    if (PyObject_GetBuffer(obj[0], &b[0].view, PyBUF_C_CONTIGUOUS) < 0) {
        ok = 0;
    } else {
        b[0].held = 1;
        n = b[0].view.len / (Py_ssize_t)(3 * sizeof(double));
        nw = n / M;
        if (n * 3 * (Py_ssize_t)sizeof(double) != b[0].view.len || nw * M != n) {
            PyErr_SetString(PyExc_ValueError, "window_moments: g must be (W·M, 3)");
            ok = 0;
        }
    }
    const Py_ssize_t counts[14] = {n * 3, n * k, has_wdot ? n * 3 : 0, 9, 3, (Py_ssize_t)k * 6, k,
                                   (Py_ssize_t)k * 3, nw * k * k, nw * 3, nw * 3, nw * k, nw * k, nw * 3};
    for (int i = 1; i < 14 && ok; i++)
        if (take(obj[i], &b[i], counts[i], (Py_ssize_t)sizeof(double), i >= 8, names[i]) < 0) ok = 0;
    if (ok) {
        const double *g = (const double *)b[0].view.buf, *y = (const double *)b[1].view.buf;
        const double *wd = (const double *)b[2].view.buf, *C = (const double *)b[3].view.buf;
        const double *bias = (const double *)b[4].view.buf, *S6 = (const double *)b[5].view.buf;
        const double *off = (const double *)b[6].view.buf, *c = (const double *)b[7].view.buf;
        double *rr = (double *)b[8].view.buf, *m1 = (double *)b[9].view.buf, *ts = (double *)b[10].view.buf;
        double *rs = (double *)b[11].view.buf, *tr = (double *)b[12].view.buf, *wsum = (double *)b[13].view.buf;
        Py_BEGIN_ALLOW_THREADS
        double r[64];
        const double mid = 0.5 * (M - 1);
        for (Py_ssize_t w = 0; w < nw; w++) {
            double *rrw = rr + w * k * k, *rsw = rs + w * k, *trw = tr + w * k;
            double s1[3] = {0, 0, 0}, st[3] = {0, 0, 0}, sd[3] = {0, 0, 0};
            for (int j = 0; j < k * k; j++) rrw[j] = 0.0;
            for (int j = 0; j < k; j++) rsw[j] = trw[j] = 0.0;
            for (int i = 0; i < M; i++) {
                const Py_ssize_t at = w * M + i;
                const double *gi = g + 3 * at, *yi = y + k * at;
                const double t = i - mid;
                double o[3], q6[6];
                for (int a = 0; a < 3; a++) o[a] = C[3 * a] * gi[0] + C[3 * a + 1] * gi[1] + C[3 * a + 2] * gi[2] - bias[a];
                q6[0] = o[0] * o[0];
                q6[1] = o[1] * o[1];
                q6[2] = o[2] * o[2];
                q6[3] = o[0] * o[1];
                q6[4] = o[0] * o[2];
                q6[5] = o[1] * o[2];
                for (int j = 0; j < k; j++) {
                    const double *Sj = S6 + 6 * j;
                    r[j] = yi[j] - (Sj[0] * q6[0] + Sj[1] * q6[1] + Sj[2] * q6[2] + Sj[3] * q6[3] + Sj[4] * q6[4] +
                                    Sj[5] * q6[5]) + off[j];
                }
                if (has_wdot) {
                    const double *di = wd + 3 * at;
                    double e[3];
                    for (int a = 0; a < 3; a++) {
                        e[a] = C[3 * a] * di[0] + C[3 * a + 1] * di[1] + C[3 * a + 2] * di[2];
                        sd[a] += di[a];
                    }
                    for (int j = 0; j < k; j++) r[j] -= c[3 * j] * e[0] + c[3 * j + 1] * e[1] + c[3 * j + 2] * e[2];
                }
                for (int a = 0; a < 3; a++) {
                    s1[a] += o[a];
                    st[a] += t * o[a];
                }
                for (int j = 0; j < k; j++) {
                    const double rj = r[j];
                    rsw[j] += rj;
                    trw[j] += t * rj;
                    for (int l = 0; l <= j; l++) rrw[j * k + l] += rj * r[l];
                }
            }
            for (int j = 0; j < k; j++)
                for (int l = 0; l < j; l++) rrw[l * k + j] = rrw[j * k + l];
            for (int a = 0; a < 3; a++) {
                m1[3 * w + a] = s1[a];
                ts[3 * w + a] = st[a];
                wsum[3 * w + a] = sd[a];
            }
        }
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < 14; i++)
        if (b[i].held) PyBuffer_Release(&b[i].view);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

/* centred_slope(K, dt, x, out): the slope of the centred least-squares line over ±K samples at
 * samples K … n−K−1 of x (n×d) into out ((n−2K)×d) (derivative.centred_slope).
 *
 * D_k = Σ_{j=1..K} j (x_{k+j} − x_{k−j}) is taken exactly at the start of each block of
 * SLOPE_BLOCK outputs and carried along it by the recurrence
 *     D_k = D_{k−1} + K x_{k+K} + (K + 1) x_{k−K−1} − Σ_{j=−K..K} x_{k−1+j},
 * on x less the block's first sample (Σ j = 0, so D is unchanged), which keeps the terms at the
 * size of the signal's change over the block and the rounding near 1e-13 of the slope's scale. */
#define SLOPE_BLOCK 64
static PyObject *centred_slope(PyObject *self, PyObject *args) {
    (void)self;
    int K;
    double dt;
    Py_ssize_t d;
    PyObject *ox, *oout;
    if (!PyArg_ParseTuple(args, "idnOO", &K, &dt, &d, &ox, &oout)) return NULL;
    if (K < 1 || d < 1) {
        PyErr_SetString(PyExc_ValueError, "centred_slope: K ≥ 1 and d ≥ 1");
        return NULL;
    }
    Buf bx, bo;
    bx.held = bo.held = 0;
    if (PyObject_GetBuffer(ox, &bx.view, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    bx.held = 1;
    const Py_ssize_t n = bx.view.len / (Py_ssize_t)(d * sizeof(double)), m = n - 2 * (Py_ssize_t)K;
    int ok = n * d * (Py_ssize_t)sizeof(double) == bx.view.len && m >= 0;
    if (!ok) PyErr_SetString(PyExc_ValueError, "centred_slope: x must be (n, d) with n ≥ 2K");
    if (ok && take(oout, &bo, m * d, (Py_ssize_t)sizeof(double), 1, "out") < 0) ok = 0;
    if (ok) {
        const double *x = (const double *)bx.view.buf;
        double *out = (double *)bo.view.buf;
        double jj = 0.0;
        for (int j = 1; j <= K; j++) jj += 2.0 * j * j;
        const double inv = 1.0 / (dt * jj);
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t col = 0; col < d; col++)
            for (Py_ssize_t start = 0; start < m; start += SLOPE_BLOCK) {
                const Py_ssize_t stop = start + SLOPE_BLOCK < m ? start + SLOPE_BLOCK : m;
                const double x0 = x[start * d + col];
                /* output i is centred on sample k = i + K */
                const Py_ssize_t k0 = start + K;
                double D = 0.0, S = 0.0;
                for (int j = 1; j <= K; j++) D += j * (x[(k0 + j) * d + col] - x[(k0 - j) * d + col]);
                for (int j = -K; j <= K; j++) S += x[(k0 + j) * d + col] - x0;
                out[start * d + col] = D * inv;
                for (Py_ssize_t i = start + 1; i < stop; i++) {
                    const Py_ssize_t k = i + K; /* D at k from D at k − 1 */
                    const double lo = x[(k - 1 - K) * d + col] - x0, hi = x[(k + K) * d + col] - x0;
                    D += K * hi + (K + 1) * lo - S; /* S: Σ over [k − 1 − K, k − 1 + K] */
                    S += hi - lo;
                    out[i * d + col] = D * inv;
                }
            }
        Py_END_ALLOW_THREADS
    }
    if (bx.held) PyBuffer_Release(&bx.view);
    if (bo.held) PyBuffer_Release(&bo.view);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

/* The sums of one window of M rates o (M×3): with a_k = ω_k dt, pre = Σ a_k, x = Σ_{j<k} a_j × a_k,
 * u = Σ (2k − M + 1) a_k, y = Σ a_{k−1} × a_k (window_increments and head_attitude). */
static void window_sums(const double *o, int M, double dt, double pre[3], double x[3], double u[3], double y[3]) {
    double prev[3] = {0, 0, 0};
    for (int i = 0; i < 3; i++) pre[i] = x[i] = u[i] = y[i] = 0.0;
    for (int kk = 0; kk < M; kk++) {
        const double a0 = o[3 * kk] * dt, a1 = o[3 * kk + 1] * dt, a2 = o[3 * kk + 2] * dt;
        const double c = 2.0 * kk - M + 1.0;
        x[0] += pre[1] * a2 - pre[2] * a1;
        x[1] += pre[2] * a0 - pre[0] * a2;
        x[2] += pre[0] * a1 - pre[1] * a0;
        if (kk > 0) {
            y[0] += prev[1] * a2 - prev[2] * a1;
            y[1] += prev[2] * a0 - prev[0] * a2;
            y[2] += prev[0] * a1 - prev[1] * a0;
        }
        u[0] += c * a0;
        u[1] += c * a1;
        u[2] += c * a2;
        pre[0] += a0;
        pre[1] += a1;
        pre[2] += a2;
        prev[0] = a0;
        prev[1] = a1;
        prev[2] = a2;
    }
}

/* window_increments(M, dt, omega, s, X, u, Y, v): attitude.window_increments in one pass.
 * With a_k = ω_k dt over each window's M samples: s = Σ a_k, X = Σ_{j<k} a_j × a_k,
 * u = Σ (2k − M + 1) a_k, Y = Σ a_{k−1} × a_k, v = a_{M−1} − a_0, (W, 3) each. */
static PyObject *window_increments(PyObject *self, PyObject *args) {
    (void)self;
    int M;
    double dt;
    PyObject *obj[6];
    if (!PyArg_ParseTuple(args, "idOOOOOO", &M, &dt, &obj[0], &obj[1], &obj[2], &obj[3], &obj[4], &obj[5]))
        return NULL;
    if (M < 1) {
        PyErr_SetString(PyExc_ValueError, "window_increments: M ≥ 1");
        return NULL;
    }
    Buf b[6];
    for (int i = 0; i < 6; i++) b[i].held = 0;
    if (PyObject_GetBuffer(obj[0], &b[0].view, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    b[0].held = 1;
    const Py_ssize_t n = b[0].view.len / (Py_ssize_t)(3 * sizeof(double)), nw = n / M;
    int ok = n * 3 * (Py_ssize_t)sizeof(double) == b[0].view.len && nw * M == n;
    if (!ok) PyErr_SetString(PyExc_ValueError, "window_increments: omega must be (W·M, 3)");
    static const char *names[6] = {"omega", "s", "X", "u", "Y", "v"};
    for (int i = 1; i < 6 && ok; i++)
        if (take(obj[i], &b[i], nw * 3, (Py_ssize_t)sizeof(double), 1, names[i]) < 0) ok = 0;
    if (ok) {
        const double *om = (const double *)b[0].view.buf;
        double *S = (double *)b[1].view.buf, *X = (double *)b[2].view.buf, *U = (double *)b[3].view.buf;
        double *Y = (double *)b[4].view.buf, *V = (double *)b[5].view.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t w = 0; w < nw; w++) {
            const double *o = om + 3 * w * M;
            double pre[3], x[3], u[3], y[3];
            window_sums(o, M, dt, pre, x, u, y);
            for (int i = 0; i < 3; i++) {
                S[3 * w + i] = pre[i];
                X[3 * w + i] = x[i];
                U[3 * w + i] = u[i];
                Y[3 * w + i] = y[i];
                V[3 * w + i] = o[3 * (M - 1) + i] * dt - o[i] * dt;
            }
        }
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < 6; i++)
        if (b[i].held) PyBuffer_Release(&b[i].view);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

/* head_attitude(dt, q, omega, bias, rate_matrix, out): WindowDriver.head_attitude's arithmetic in
 * one call, the service's per-output path: the n pending samples of omega (n×3) as one window
 * (window_increments with M = n), that window's rotation vector with the rates corrected by the
 * bias (attitude.window_rotation, its terms in the same order), mapped by the rate matrix
 * (row-major 3×3), and q ⊗ exp(φ) renormalised (attitude.propagate), into out (4). */
static PyObject *head_attitude(PyObject *self, PyObject *args) {
    (void)self;
    double dt;
    PyObject *obj[5];
    if (!PyArg_ParseTuple(args, "dOOOOO", &dt, &obj[0], &obj[1], &obj[2], &obj[3], &obj[4])) return NULL;
    Buf b[5];
    for (int i = 0; i < 5; i++) b[i].held = 0;
    int ok = 1;
    if (PyObject_GetBuffer(obj[1], &b[1].view, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    b[1].held = 1;
    const Py_ssize_t n = b[1].view.len / (Py_ssize_t)(3 * sizeof(double));
    if (n < 1 || n * 3 * (Py_ssize_t)sizeof(double) != b[1].view.len || n > INT_MAX) {
        PyErr_SetString(PyExc_ValueError, "head_attitude: omega must be (n, 3) with n ≥ 1");
        ok = 0;
    }
    static const char *names[5] = {"q", "omega", "bias", "rate_matrix", "out"};
    static const Py_ssize_t counts[5] = {4, 0, 3, 9, 4};
    for (int i = 0; i < 5 && ok; i++)
        if (i != 1 && take(obj[i], &b[i], counts[i], (Py_ssize_t)sizeof(double), i == 4, names[i]) < 0) ok = 0;
    if (ok) {
        const double *om = (const double *)b[1].view.buf, *q = (const double *)b[0].view.buf;
        const double *bias = (const double *)b[2].view.buf, *R = (const double *)b[3].view.buf;
        double *out = (double *)b[4].view.buf;
        const int M = (int)n;
        double pre[3], X[3], u[3], Y[3];
        window_sums(om, M, dt, pre, X, u, Y); /* window_increments', one window */
        double v[3];
        for (int i = 0; i < 3; i++) v[i] = om[3 * (M - 1) + i] * dt - om[i] * dt;
        const double bx = bias[0] * dt, by = bias[1] * dt, bz = bias[2] * dt;
        const double cu[3] = {u[1] * bz - u[2] * by, u[2] * bx - u[0] * bz, u[0] * by - u[1] * bx};
        const double cv[3] = {v[1] * bz - v[2] * by, v[2] * bx - v[0] * bz, v[0] * by - v[1] * bx};
        const double beta[3] = {bx, by, bz};
        double phi[3], rot[3];
        for (int i = 0; i < 3; i++)
            phi[i] = pre[i] - (double)M * beta[i] + 0.5 * (X[i] + cu[i]) + (Y[i] + cv[i]) / 12.0;
        for (int i = 0; i < 3; i++) rot[i] = R[3 * i] * phi[0] + R[3 * i + 1] * phi[1] + R[3 * i + 2] * phi[2];
        double e[4], t[4];
        quat_exp(rot[0], rot[1], rot[2], e);
        quat_mul(q, e, t);
        quat_unit(t, out);
    }
    for (int i = 0; i < 5; i++)
        if (b[i].held) PyBuffer_Release(&b[i].view);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

/* Solve the 3×3 system A X = B (B 3×m, row-major, m ≤ 4) by Gaussian elimination with partial
 * pivoting (LAPACK's dgesv on 3×3: the same pivots, its rounding to a few ulps). */
static void solve3(const double A_in[9], double *B, int m) {
    double A[9];
    memcpy(A, A_in, sizeof A);
    for (int c = 0; c < 3; c++) {
        int piv = c;
        for (int r = c + 1; r < 3; r++)
            if (fabs(A[3 * r + c]) > fabs(A[3 * piv + c])) piv = r;
        if (piv != c) {
            for (int j = 0; j < 3; j++) {
                double t = A[3 * c + j];
                A[3 * c + j] = A[3 * piv + j];
                A[3 * piv + j] = t;
            }
            for (int j = 0; j < m; j++) {
                double t = B[m * c + j];
                B[m * c + j] = B[m * piv + j];
                B[m * piv + j] = t;
            }
        }
        for (int r = c + 1; r < 3; r++) {
            const double f = A[3 * r + c] / A[3 * c + c];
            for (int j = c; j < 3; j++) A[3 * r + j] -= f * A[3 * c + j];
            for (int j = 0; j < m; j++) B[m * r + j] -= f * B[m * c + j];
        }
    }
    for (int c = 2; c >= 0; c--) {
        for (int j = 0; j < m; j++) {
            double v = B[m * c + j];
            for (int i = c + 1; i < 3; i++) v -= A[3 * c + i] * B[m * i + j];
            B[m * c + j] = v / A[3 * c + c];
        }
    }
}

/* compressed_information(nw, D, k, a0, M, Lam, eta, R, out_s, out_rank): ekf.compressed_information
 * window by window.  Lam (W, D, D), eta (W, D), R (W, k, k); the accelerometer states are
 * z[a0 : a0 + k], the gyro bias z[0:3].  out_s (W,) float64, out_rank (W,) int64. */
static PyObject *compressed_information(PyObject *self, PyObject *args) {
    (void)self;
    int nw, D, k, a0, M;
    PyObject *obj[5];
    if (!PyArg_ParseTuple(args, "iiiiiOOOOO", &nw, &D, &k, &a0, &M, &obj[0], &obj[1], &obj[2], &obj[3], &obj[4]))
        return NULL;
    if (nw < 0 || k < 1 || k > 64 || M < 1 || a0 < 3 || a0 + k > D) {
        PyErr_SetString(PyExc_ValueError, "compressed_information: bad dimensions");
        return NULL;
    }
    static const char *names[5] = {"Lam", "eta", "R", "out_s", "out_rank"};
    const Py_ssize_t counts[5] = {(Py_ssize_t)nw * D * D, (Py_ssize_t)nw * D, (Py_ssize_t)nw * k * k, nw, nw};
    Buf b[5];
    int ok = 1;
    for (int i = 0; i < 5; i++) b[i].held = 0;
    for (int i = 0; i < 5 && ok; i++)
        if (take(obj[i], &b[i], counts[i], i == 4 ? (Py_ssize_t)sizeof(long long) : (Py_ssize_t)sizeof(double),
                 i >= 3, names[i]) < 0)
            ok = 0;
    if (ok) {
        const double *LamA = (const double *)b[0].view.buf, *etaA = (const double *)b[1].view.buf;
        const double *RA = (const double *)b[2].view.buf;
        double *out_s = (double *)b[3].view.buf;
        long long *out_rank = (long long *)b[4].view.buf;
        const double Mf = (double)M;
        Py_BEGIN_ALLOW_THREADS
        double Ci[64 * 64], BC[3 * 64];
        for (int w = 0; w < nw; w++) {
            const double *L = LamA + (size_t)w * D * D, *e = etaA + (size_t)w * D, *R = RA + (size_t)w * k * k;
            for (int i = 0; i < k * k; i++) Ci[i] = R[i] / Mf;
            /* BC = B Ci, B = Λ[0:3, a0:a0+k] */
            for (int q = 0; q < 3; q++)
                for (int j = 0; j < k; j++) {
                    double v = 0.0;
                    for (int l = 0; l < k; l++) v += L[D * q + a0 + l] * Ci[k * l + j];
                    BC[k * q + j] = v;
                }
            double S[9], g[3];
            for (int q = 0; q < 3; q++) {
                for (int r = 0; r < 3; r++) {
                    double v = 0.0;
                    for (int j = 0; j < k; j++) v += BC[k * q + j] * L[D * r + a0 + j];
                    S[3 * q + r] = L[D * q + r] - v;
                }
                double v = 0.0;
                for (int j = 0; j < k; j++) v += BC[k * q + j] * e[a0 + j];
                g[q] = e[q] - v;
            }
            double s = 0.0;
            for (int j = 0; j < k; j++) {
                double v = 0.0;
                for (int l = 0; l < k; l++) v += Ci[k * j + l] * e[a0 + l];
                s += v * e[a0 + j];
            }
            /* δ = 1e-12 of Λ's largest diagonal element (NaN propagates, as np.max does). */
            double scale = L[0];
            for (int i = 1; i < D && !isnan(scale); i++) {
                const double v = L[(D + 1) * i];
                if (isnan(v) || v > scale) scale = v;
            }
            const double delta = scale > 0.0 ? 1e-12 * scale : 1.0;
            double Sd[9], X[12];
            memcpy(Sd, S, sizeof Sd);
            for (int i = 0; i < 3; i++) Sd[4 * i] += delta;
            for (int q = 0; q < 3; q++) {
                for (int r = 0; r < 3; r++) X[4 * q + r] = S[3 * q + r];
                X[4 * q + 3] = g[q];
            }
            solve3(Sd, X, 4);
            s += g[0] * X[3] + g[1] * X[7] + g[2] * X[11];
            const double tr = X[0] + X[5] + X[10];
            /* A non-finite window counts no rank (np.nan_to_num, then clip to 0..3). */
            double rank = isnan(tr) ? 0.0 : rint(tr);
            rank = rank < 0.0 ? 0.0 : (rank > 3.0 ? 3.0 : rank);
            out_s[w] = s;
            out_rank[w] = (long long)k + (long long)rank;
        }
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < 5; i++)
        if (b[i].held) PyBuffer_Release(&b[i].view);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

/* offset_and_cov(nw, b, E, Pbb, Pbe, Pee, out_o, out_cov): ekf.offset_and_cov window by window.
 * b (W, 3), E (W, 9), Pbb (W, 3, 3), Pbe (W, 3, 9), Pee (W, 9, 9); out_o (W, 3), out_cov (W, 3, 3).
 * A = (I − E)⁻¹ by Gaussian elimination with partial pivoting (solve3 on I), o = A b,
 * cov = A (Pbb + Pbe·o + (Pbe·o)ᵀ + (Pee·o)·o) Aᵀ with E's index e = 3c + d contracted with o_d.
 * The service reads it once per new state, at its output rates, and run_windows once per chunk:
 * its numpy einsums and inverse cost ~37 µs a call at one window, this ~3 µs. */
static PyObject *offset_and_cov(PyObject *self, PyObject *args) {
    (void)self;
    int nw;
    PyObject *obj[7];
    if (!PyArg_ParseTuple(args, "iOOOOOOO", &nw, &obj[0], &obj[1], &obj[2], &obj[3], &obj[4], &obj[5], &obj[6]))
        return NULL;
    if (nw < 0) {
        PyErr_SetString(PyExc_ValueError, "offset_and_cov: nw ≥ 0");
        return NULL;
    }
    static const char *names[7] = {"b", "E", "Pbb", "Pbe", "Pee", "out_o", "out_cov"};
    const Py_ssize_t per[7] = {3, 9, 9, 27, 81, 3, 9};
    Buf bf[7];
    int ok = 1;
    for (int i = 0; i < 7; i++) bf[i].held = 0;
    for (int i = 0; i < 7 && ok; i++)
        if (take(obj[i], &bf[i], (Py_ssize_t)nw * per[i], (Py_ssize_t)sizeof(double), i >= 5, names[i]) < 0) ok = 0;
    if (ok) {
        const double *bA = (const double *)bf[0].view.buf, *EA = (const double *)bf[1].view.buf;
        const double *PbbA = (const double *)bf[2].view.buf, *PbeA = (const double *)bf[3].view.buf;
        const double *PeeA = (const double *)bf[4].view.buf;
        double *oA = (double *)bf[5].view.buf, *covA = (double *)bf[6].view.buf;
        Py_BEGIN_ALLOW_THREADS
        for (int w = 0; w < nw; w++) {
            const double *b = bA + 3 * (size_t)w, *E = EA + 9 * (size_t)w, *Pbb = PbbA + 9 * (size_t)w;
            const double *Pbe = PbeA + 27 * (size_t)w, *Pee = PeeA + 81 * (size_t)w;
            double *o = oA + 3 * (size_t)w, *cov = covA + 9 * (size_t)w;
            double IE[9], A[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
            for (int i = 0; i < 9; i++) IE[i] = (i % 4 == 0 ? 1.0 : 0.0) - E[i];
            solve3(IE, A, 3);
            for (int a = 0; a < 3; a++) o[a] = A[3 * a] * b[0] + A[3 * a + 1] * b[1] + A[3 * a + 2] * b[2];
            double pbe[9], inner[9], AI[9];
            for (int a = 0; a < 3; a++)
                for (int c = 0; c < 3; c++) {
                    const double *row = Pbe + 9 * a + 3 * c;
                    pbe[3 * a + c] = row[0] * o[0] + row[1] * o[1] + row[2] * o[2];
                }
            for (int a = 0; a < 3; a++)
                for (int c = 0; c < 3; c++) {
                    double v = 0.0;
                    for (int bb = 0; bb < 3; bb++) {
                        const double *row = Pee + 9 * (3 * a + bb) + 3 * c;
                        v += (row[0] * o[0] + row[1] * o[1] + row[2] * o[2]) * o[bb];
                    }
                    inner[3 * a + c] = Pbb[3 * a + c] + pbe[3 * a + c] + pbe[3 * c + a] + v;
                }
            for (int a = 0; a < 3; a++)
                for (int c = 0; c < 3; c++)
                    AI[3 * a + c] = A[3 * a] * inner[c] + A[3 * a + 1] * inner[3 + c] + A[3 * a + 2] * inner[6 + c];
            for (int a = 0; a < 3; a++)
                for (int c = 0; c < 3; c++)
                    cov[3 * a + c] = AI[3 * a] * A[3 * c] + AI[3 * a + 1] * A[3 * c + 1] + AI[3 * a + 2] * A[3 * c + 2];
        }
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < 7; i++)
        if (bf[i].held) PyBuffer_Release(&bf[i].view);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

/* window_information(nw, k, M, p, has_wdot, gyro_var, m1, ts, rs, tr, rr, wdot_sum, S_flat, SS_flat,
 *                    R_const, corr, bias0, c, out_m2, out_R, out_Lam, out_eta, out_rho, out_G) -> bool:
 * ekf.accumulate after the sample moments, window by window (without the self-calibration
 * states): the window's line moments m2 = Σ ω̃ ω̃ᵀ and cr = Σ ω̃ rᵀ, R = σ² mean(J Jᵀ) + R_const
 * and its inverse W (Cholesky), then Λ, η, ρ and Ḡ of H = [−J, I, Ḡ] as the numpy form forms them
 * (the same sums; BLAS orders them otherwise: equal to ~1e-15 of each, tests/test_ekf.py).
 * m1, ts (W, 3); rs, tr (W, k); rr (W, k, k); wdot_sum (W, 3) or empty; S_flat (k, 9);
 * SS_flat (9, k·k); R_const (k, k); corr = I − E (3, 3); bias0 = z0[:3]; c (k, 3);
 * out: m2 (W, 3, 3), R (W, k, k), Lam (W, D, D), eta (W, D), rho (W,), G (W, k, p), D = 3 + k + p,
 * p 0 or 9 (the gyro error states).  False: an R that is not positive definite (the caller then
 * takes the numpy form, whose inverse says what is wrong). */
static PyObject *window_information(PyObject *self, PyObject *args) {
    (void)self;
    int nw, k, M, p, has_wdot;
    double gyro_var;
    PyObject *obj[18];
    if (!PyArg_ParseTuple(args, "iiiiidOOOOOOOOOOOOOOOOOO", &nw, &k, &M, &p, &has_wdot, &gyro_var, &obj[0], &obj[1],
                          &obj[2], &obj[3], &obj[4], &obj[5], &obj[6], &obj[7], &obj[8], &obj[9], &obj[10], &obj[11],
                          &obj[12], &obj[13], &obj[14], &obj[15], &obj[16], &obj[17]))
        return NULL;
    if (nw < 0 || k < 1 || k > 32 || M < 1 || (p != 0 && p != 9)) {
        PyErr_SetString(PyExc_ValueError, "window_information: nw ≥ 0, 1 ≤ k ≤ 32, M ≥ 1, p 0 or 9");
        return NULL;
    }
    const int D = 3 + k + p;
    static const char *names[18] = {"m1", "ts", "rs", "tr", "rr", "wdot_sum", "S_flat", "SS_flat", "R_const", "corr",
                                    "bias0", "c", "out_m2", "out_R", "out_Lam", "out_eta", "out_rho", "out_G"};
    const Py_ssize_t W = nw;
    const Py_ssize_t count[18] = {W * 3, W * 3, W * k, W * k, W * k * k, has_wdot ? W * 3 : 0, (Py_ssize_t)k * 9,
                                  (Py_ssize_t)9 * k * k, (Py_ssize_t)k * k, 9, 3, (Py_ssize_t)k * 3, W * 9,
                                  W * k * k, W * D * D, W * D, W, W * k * p};
    Buf bf[18];
    int ok = 1, pd = 1;
    for (int i = 0; i < 18; i++) bf[i].held = 0;
    for (int i = 0; i < 18 && ok; i++)
        if (take(obj[i], &bf[i], count[i], (Py_ssize_t)sizeof(double), i >= 12, names[i]) < 0) ok = 0;
    if (ok) {
        const double *m1A = bf[0].view.buf, *tsA = bf[1].view.buf, *rsA = bf[2].view.buf, *trA = bf[3].view.buf;
        const double *rrA = bf[4].view.buf, *wdA = bf[5].view.buf, *S = bf[6].view.buf, *SS = bf[7].view.buf;
        const double *Rc = bf[8].view.buf, *corr = bf[9].view.buf, *b0 = bf[10].view.buf, *cc = bf[11].view.buf;
        double *m2A = bf[12].view.buf, *RA = bf[13].view.buf, *LamA = bf[14].view.buf, *etaA = bf[15].view.buf;
        double *rhoA = bf[16].view.buf, *GA = bf[17].view.buf;
        /* A = (I − E)⁻¹ and A b0: ω_g = A ω̂ + A b0 on the window's line (the same for every window). */
        double A[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1}, Ab[3];
        if (p) solve3(corr, A, 3);
        for (int a = 0; a < 3; a++) Ab[a] = A[3 * a] * b0[0] + A[3 * a + 1] * b0[1] + A[3 * a + 2] * b0[2];
        const double tt = M > 1 ? (double)((long long)M * ((long long)M * M - 1)) / 12.0 : 0.0;
        double *scratch = malloc(sizeof(double) * (size_t)(3 * k + 3 * k * k + 9 * k + 81 + 3 * k + k + 2 * 9 * k));
        if (scratch == NULL) {
            ok = 0;
            PyErr_NoMemory();
        }
        if (ok) {
            Py_BEGIN_ALLOW_THREADS
            double *cr = scratch, *L = cr + 3 * k, *Wm = L + k * k, *SW = Wm + k * k, *Y = SW + 9 * k;
            double *JtW = Y + 81, *Wr = JtW + 3 * k, *Gs = Wr + k, *WG = Gs + 9 * k, *Li = WG + 9 * k;
            for (int w = 0; w < nw && pd; w++) {
                const double *m1 = m1A + 3 * (size_t)w, *ts = tsA + 3 * (size_t)w, *rs = rsA + (size_t)k * w;
                const double *tr = trA + (size_t)k * w, *rr = rrA + (size_t)k * k * w;
                double *m2 = m2A + 9 * (size_t)w, *R = RA + (size_t)k * k * w, *Lam = LamA + (size_t)D * D * w;
                double *eta = etaA + (size_t)D * w, *G = GA + (size_t)k * p * w;
                for (int a = 0; a < 3; a++) {
                    for (int b = 0; b < 3; b++) m2[3 * a + b] = m1[a] * (m1[b] / M);
                    for (int l = 0; l < k; l++) cr[k * a + l] = m1[a] * (rs[l] / M);
                }
                if (M > 1)
                    for (int a = 0; a < 3; a++) {
                        for (int b = 0; b < 3; b++) m2[3 * a + b] += ts[a] * (ts[b] / tt);
                        for (int l = 0; l < k; l++) cr[k * a + l] += ts[a] * (tr[l] / tt);
                    }
                const double f = 4.0 * gyro_var / M;
                for (int jl = 0; jl < k * k; jl++) {
                    double v = 0.0;
                    for (int bc = 0; bc < 9; bc++) v += m2[bc] * SS[(size_t)k * k * bc + jl];
                    R[jl] = f * v + Rc[jl];
                }
                /* W = R⁻¹ = L⁻ᵀ L⁻¹: columns of L⁻¹ by forward substitution, then the product. */
                if (!cholesky_lower(R, L, k)) {
                    pd = 0;
                    break;
                }
                /* Li = L⁻¹ (k × k, lower) */
                for (int c = 0; c < k; c++)
                    for (int r = 0; r < k; r++) {
                        double v = r == c ? 1.0 : 0.0;
                        for (int e = 0; e < r; e++) v -= L[k * r + e] * Li[k * e + c];
                        Li[k * r + c] = r < c ? 0.0 : v / L[k * r + r];
                    }
                for (int j = 0; j < k; j++)
                    for (int l = 0; l <= j; l++) {
                        double v = 0.0;
                        for (int e = j; e < k; e++) v += Li[k * e + j] * Li[k * e + l];
                        Wm[k * j + l] = Wm[k * l + j] = v;
                    }
                /* SW[ab, l] = Σ_j S[j, ab] W[j, l];  Y[ab, dc] = Σ_l SW[ab, l] S[l, dc] */
                for (int ab = 0; ab < 9; ab++)
                    for (int l = 0; l < k; l++) {
                        double v = 0.0;
                        for (int j = 0; j < k; j++) v += S[9 * j + ab] * Wm[k * j + l];
                        SW[k * ab + l] = v;
                    }
                for (int ab = 0; ab < 9; ab++)
                    for (int dc = 0; dc < 9; dc++) {
                        double v = 0.0;
                        for (int l = 0; l < k; l++) v += SW[k * ab + l] * S[9 * l + dc];
                        Y[9 * ab + dc] = v;
                    }
                for (int i = 0; i < D * D; i++) Lam[i] = 0.0;
                for (int a = 0; a < 3; a++)
                    for (int d = 0; d < 3; d++) {
                        double v = 0.0;
                        for (int b = 0; b < 3; b++)
                            for (int c = 0; c < 3; c++) v += m2[3 * b + c] * Y[9 * (3 * a + b) + 3 * d + c];
                        Lam[D * a + d] = 4.0 * v;
                    }
                for (int a = 0; a < 3; a++)
                    for (int l = 0; l < k; l++) {
                        double v = 0.0;
                        for (int b = 0; b < 3; b++) v += m1[b] * SW[k * (3 * a + b) + l];
                        JtW[k * a + l] = 2.0 * v;
                        Lam[D * a + 3 + l] = Lam[D * (3 + l) + a] = -JtW[k * a + l];
                    }
                for (int j = 0; j < k; j++)
                    for (int l = 0; l < k; l++) Lam[D * (3 + j) + 3 + l] = M * Wm[k * j + l];
                for (int a = 0; a < 3; a++) {
                    double v = 0.0;
                    for (int b = 0; b < 3; b++)
                        for (int l = 0; l < k; l++) v += SW[k * (3 * a + b) + l] * cr[k * b + l];
                    eta[a] = -2.0 * v;
                }
                double rho = 0.0;
                for (int j = 0; j < k; j++) {
                    double v = 0.0;
                    for (int l = 0; l < k; l++) {
                        v += Wm[k * j + l] * rs[l];
                        rho += Wm[k * j + l] * rr[k * j + l];
                    }
                    Wr[j] = eta[3 + j] = v;
                }
                rhoA[w] = rho;
                if (p) {
                    /* Q = m2 Aᵀ + m1 (A b0)ᵀ;  Gs[j, ab] = −2 Σ_c S[j, ac] Q[c, b] (− c[j, a] ω̇_sum,b) */
                    double Q[9];
                    for (int c = 0; c < 3; c++)
                        for (int b = 0; b < 3; b++)
                            Q[3 * c + b] = m2[3 * c] * A[3 * b] + m2[3 * c + 1] * A[3 * b + 1] + m2[3 * c + 2] * A[3 * b + 2]
                                           + m1[c] * Ab[b];
                    for (int j = 0; j < k; j++)
                        for (int a = 0; a < 3; a++)
                            for (int b = 0; b < 3; b++) {
                                const double *Sj = S + 9 * j + 3 * a;
                                double v = -2.0 * (Sj[0] * Q[b] + Sj[1] * Q[3 + b] + Sj[2] * Q[6 + b]);
                                if (has_wdot) v -= cc[3 * j + a] * wdA[3 * (size_t)w + b];
                                Gs[9 * j + 3 * a + b] = v;
                            }
                    const int zp = 3 + k;
                    for (int j = 0; j < k; j++)
                        for (int q = 0; q < 9; q++) {
                            double v = 0.0;
                            for (int l = 0; l < k; l++) v += Wm[k * j + l] * Gs[9 * l + q];
                            WG[9 * j + q] = v;
                            Lam[D * (3 + j) + zp + q] = Lam[D * (zp + q) + 3 + j] = v;
                        }
                    for (int a = 0; a < 3; a++)
                        for (int q = 0; q < 9; q++) {
                            double v = 0.0;
                            for (int l = 0; l < k; l++) v += -JtW[k * a + l] * Gs[9 * l + q];
                            Lam[D * a + zp + q] = Lam[D * (zp + q) + a] = v / M;
                        }
                    for (int q = 0; q < 9; q++) {
                        for (int r = 0; r < 9; r++) {
                            double v = 0.0;
                            for (int j = 0; j < k; j++) v += Gs[9 * j + q] * WG[9 * j + r];
                            Lam[D * (zp + q) + zp + r] = v / M;
                        }
                        double v = 0.0;
                        for (int j = 0; j < k; j++) v += Gs[9 * j + q] * Wr[j];
                        eta[zp + q] = v / M;
                    }
                    for (int i = 0; i < 9 * k; i++) G[i] = Gs[i] / M;
                }
            }
            Py_END_ALLOW_THREADS
            free(scratch);
        }
    }
    for (int i = 0; i < 18; i++)
        if (bf[i].held) PyBuffer_Release(&bf[i].view);
    if (!ok) return NULL;
    return PyBool_FromLong(pd);
}

/* delay_accumulate(nb, ns, k, M, leaks, dt, decay, w, y, starts, shifts, S_flat, c, wts,
 *                  A_bb, A_bc, rhs_b, rhs_c, rr): DelayTracker._accumulate's sums over the boxes
 * starting at `starts` (buffer-relative) for every shift, added to the forgotten ones in place.
 * w (n, 3) and y (n, k) the buffered gyro and force-free rows; their box means from prefix sums
 * (the numpy form's cumsum, in the same order: the same box means to the bit); per shift s and
 * box b: W = gyro box mean at start − shift, r_j = y_j − Wᵀ S_j W (− c_j·ω̇, ω̇ the centred
 * difference of the neighbouring boxes), G_j = −2 S_j W; then with weights wts_b
 * A_bb += Σ wts G_jᵀ G_j, A_bc[a, j] += Σ wts G_j,a, rhs_b += Σ wts G_jᵀ r_j, rhs_c += Σ wts r,
 * rr += Σ wts |r|² (each first times `decay`). */
static PyObject *delay_accumulate(PyObject *self, PyObject *args) {
    (void)self;
    int nb, ns, k, M, leaks;
    double dt, decay;
    PyObject *obj[12];
    if (!PyArg_ParseTuple(args, "iiiiiddOOOOOOOOOOOO", &nb, &ns, &k, &M, &leaks, &dt, &decay, &obj[0], &obj[1],
                          &obj[2], &obj[3], &obj[4], &obj[5], &obj[6], &obj[7], &obj[8], &obj[9], &obj[10], &obj[11]))
        return NULL;
    if (nb < 0 || ns < 1 || k < 1 || k > 32 || M < 1) {
        PyErr_SetString(PyExc_ValueError, "delay_accumulate: nb ≥ 0, ns ≥ 1, 1 ≤ k ≤ 32, M ≥ 1");
        return NULL;
    }
    static const char *names[12] = {"w", "y", "starts", "shifts", "S_flat", "c", "wts", "A_bb", "A_bc", "rhs_b",
                                    "rhs_c", "rr"};
    Buf bf[12];
    int ok = 1;
    for (int i = 0; i < 12; i++) bf[i].held = 0;
    /* w and y: any row count n (the same), taken as given */
    for (int i = 0; i < 2 && ok; i++) {
        if (PyObject_GetBuffer(obj[i], &bf[i].view, PyBUF_C_CONTIGUOUS) < 0) ok = 0;
        else bf[i].held = 1;
    }
    Py_ssize_t n = ok ? bf[0].view.len / (Py_ssize_t)(3 * sizeof(double)) : 0;
    if (ok && (bf[0].view.len != n * 3 * (Py_ssize_t)sizeof(double) || bf[1].view.len != n * k * (Py_ssize_t)sizeof(double))) {
        PyErr_SetString(PyExc_ValueError, "delay_accumulate: w (n, 3) and y (n, k)");
        ok = 0;
    }
    const Py_ssize_t count[12] = {0, 0, nb, ns, (Py_ssize_t)k * 9, (Py_ssize_t)k * 3, nb, (Py_ssize_t)ns * 9,
                                  (Py_ssize_t)ns * 3 * k, (Py_ssize_t)ns * 3, (Py_ssize_t)ns * k, ns};
    for (int i = 2; i < 12 && ok; i++)
        if (take(obj[i], &bf[i], count[i], 8, i >= 7, names[i]) < 0) ok = 0;
    double *cs = NULL, *cy = NULL;
    if (ok) {
        const long long *starts = bf[2].view.buf, *shifts = bf[3].view.buf;
        for (int b = 0; b < nb && ok; b++)
            for (int si = 0; si < ns && ok; si++) {
                const long long g0 = starts[b] - shifts[si];
                const long long lo = leaks ? g0 - M : g0, hi = leaks ? g0 + 2 * M : g0 + M;
                if (starts[b] < 0 || starts[b] + M > n || lo < 0 || hi > n) {
                    PyErr_SetString(PyExc_ValueError, "delay_accumulate: a box outside the buffers");
                    ok = 0;
                }
            }
    }
    if (ok) {
        cs = malloc(sizeof(double) * 3 * (size_t)(n + 1));
        cy = malloc(sizeof(double) * (size_t)k * (size_t)(n + 1));
        if (cs == NULL || cy == NULL) {
            PyErr_NoMemory();
            ok = 0;
        }
    }
    if (ok) {
        const double *w = bf[0].view.buf, *y = bf[1].view.buf, *S = bf[4].view.buf, *cc = bf[5].view.buf;
        const double *wts = bf[6].view.buf;
        const long long *starts = bf[2].view.buf, *shifts = bf[3].view.buf;
        double *Abb = bf[7].view.buf, *Abc = bf[8].view.buf, *rb = bf[9].view.buf, *rc = bf[10].view.buf;
        double *rr = bf[11].view.buf;
        Py_BEGIN_ALLOW_THREADS
        for (int a = 0; a < 3; a++) cs[a] = 0.0;
        for (int j = 0; j < k; j++) cy[j] = 0.0;
        for (Py_ssize_t t = 0; t < n; t++) {
            for (int a = 0; a < 3; a++) cs[3 * (t + 1) + a] = cs[3 * t + a] + w[3 * t + a];
            for (int j = 0; j < k; j++) cy[(size_t)k * (t + 1) + j] = cy[(size_t)k * t + j] + y[(size_t)k * t + j];
        }
        for (int i = 0; i < ns * 9; i++) Abb[i] *= decay;
        for (int i = 0; i < ns * 3 * k; i++) Abc[i] *= decay;
        for (int i = 0; i < ns * 3; i++) rb[i] *= decay;
        for (int i = 0; i < ns * k; i++) rc[i] *= decay;
        for (int i = 0; i < ns; i++) rr[i] *= decay;
        double yb[32], r[32], G[32 * 3];
        for (int si = 0; si < ns; si++) {
            double *abb = Abb + 9 * si, *abc = Abc + 3 * k * si, *rbs = rb + 3 * si, *rcs = rc + k * si;
            for (int b = 0; b < nb; b++) {
                const long long st = starts[b], g0 = st - shifts[si];
                for (int j = 0; j < k; j++) yb[j] = (cy[(size_t)k * (st + M) + j] - cy[(size_t)k * st + j]) / M;
                double W[3], wd[3];
                for (int a = 0; a < 3; a++) W[a] = (cs[3 * (g0 + M) + a] - cs[3 * g0 + a]) / M;
                if (leaks)
                    for (int a = 0; a < 3; a++) {
                        const double hi = (cs[3 * (g0 + 2 * M) + a] - cs[3 * (g0 + M) + a]) / M;
                        const double lo = (cs[3 * g0 + a] - cs[3 * (g0 - M) + a]) / M;
                        wd[a] = (hi - lo) / (2.0 * M * dt);
                    }
                const double wt = wts[b];
                double rsq = 0.0;
                for (int j = 0; j < k; j++) {
                    const double *Sj = S + 9 * j;
                    double q = 0.0;
                    for (int a = 0; a < 3; a++) {
                        const double swa = Sj[3 * a] * W[0] + Sj[3 * a + 1] * W[1] + Sj[3 * a + 2] * W[2];
                        G[3 * j + a] = -2.0 * swa;
                        q += W[a] * swa;
                    }
                    double rj = yb[j] - q;
                    if (leaks) rj -= wd[0] * cc[3 * j] + wd[1] * cc[3 * j + 1] + wd[2] * cc[3 * j + 2];
                    r[j] = rj;
                    rsq += rj * rj;
                }
                for (int a = 0; a < 3; a++) {
                    for (int c2 = 0; c2 < 3; c2++) {
                        double v = 0.0;
                        for (int j = 0; j < k; j++) v += G[3 * j + a] * G[3 * j + c2];
                        abb[3 * a + c2] += wt * v;
                    }
                    double v = 0.0;
                    for (int j = 0; j < k; j++) {
                        abc[k * a + j] += wt * G[3 * j + a];
                        v += G[3 * j + a] * r[j];
                    }
                    rbs[a] += wt * v;
                }
                for (int j = 0; j < k; j++) rcs[j] += wt * r[j];
                rr[si] += wt * rsq;
            }
        }
        Py_END_ALLOW_THREADS
    }
    free(cs);
    free(cy);
    for (int i = 0; i < 12; i++)
        if (bf[i].held) PyBuffer_Release(&bf[i].view);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

/* leak_sums(nw, k, nseg, x, S_inv, u, bounds, out_A, out_b): leak_check.LeakCheck.update's sums of
 * the windows' A_w = (x_w x_wᵀ) ⊗ S_w⁻¹ and b_w = x_w ⊗ u_w over consecutive segments, segment j
 * the windows bounds[j] ≤ w < bounds[j + 1] (int64, increasing from 0 to nw), added window after
 * window in order (the numpy form's broadcast products and reduceat order the additions otherwise:
 * equal to ~1e-15 of each, tests/test_leak_check.py).  Each term is (x_a x_b) S_jl, as the
 * numpy form rounds it.  x (W, 4), S_inv (W, k, k), u (W, k); out_A (nseg, 4k, 4k) and out_b
 * (nseg, 4k) are overwritten.  The per-window terms the numpy form builds (W·16k² floats, ~50 MB
 * for a 10-minute replay) are never stored. */
static PyObject *leak_sums(PyObject *self, PyObject *args) {
    (void)self;
    int nw, k, nseg;
    PyObject *obj[6];
    if (!PyArg_ParseTuple(args, "iiiOOOOOO", &nw, &k, &nseg, &obj[0], &obj[1], &obj[2], &obj[3], &obj[4], &obj[5]))
        return NULL;
    if (nw < 0 || k < 1 || k > 64 || nseg < 0) {
        PyErr_SetString(PyExc_ValueError, "leak_sums: nw ≥ 0, 1 ≤ k ≤ 64, nseg ≥ 0");
        return NULL;
    }
    static const char *names[6] = {"x", "S_inv", "u", "bounds", "out_A", "out_b"};
    const Py_ssize_t n = 4 * (Py_ssize_t)k;
    const Py_ssize_t counts[6] = {4 * (Py_ssize_t)nw, (Py_ssize_t)nw * k * k, (Py_ssize_t)nw * k, (Py_ssize_t)nseg + 1,
                                  (Py_ssize_t)nseg * n * n, (Py_ssize_t)nseg * n};
    const Py_ssize_t items[6] = {sizeof(double), sizeof(double), sizeof(double), sizeof(long long), sizeof(double),
                                 sizeof(double)};
    Buf bf[6];
    int ok = 1;
    for (int i = 0; i < 6; i++) bf[i].held = 0;
    for (int i = 0; i < 6 && ok; i++)
        if (take(obj[i], &bf[i], counts[i], items[i], i >= 4, names[i]) < 0) ok = 0;
    if (ok) {
        const long long *bounds = (const long long *)bf[3].view.buf;
        if (bounds[0] != 0 || bounds[nseg] != nw) ok = 0;
        for (int j = 0; j < nseg && ok; j++)
            if (bounds[j + 1] < bounds[j]) ok = 0;
        if (!ok) PyErr_SetString(PyExc_ValueError, "leak_sums: bounds must increase from 0 to nw");
    }
    if (ok) {
        const double *X = (const double *)bf[0].view.buf, *S = (const double *)bf[1].view.buf;
        const double *U = (const double *)bf[2].view.buf;
        const long long *bounds = (const long long *)bf[3].view.buf;
        double *outA = (double *)bf[4].view.buf, *outb = (double *)bf[5].view.buf;
        Py_BEGIN_ALLOW_THREADS
        memset(outA, 0, sizeof(double) * (size_t)nseg * (size_t)(n * n));
        memset(outb, 0, sizeof(double) * (size_t)nseg * (size_t)n);
        for (int j = 0; j < nseg; j++) {
            double *A = outA + (size_t)j * (size_t)(n * n), *b = outb + (size_t)j * (size_t)n;
            for (long long w = bounds[j]; w < bounds[j + 1]; w++) {
                const double *x = X + 4 * (size_t)w, *Sw = S + (size_t)w * (size_t)(k * k), *u = U + (size_t)w * (size_t)k;
                for (int a = 0; a < 4; a++) {
                    for (int jj = 0; jj < k; jj++) {
                        double *row = A + (size_t)(a * k + jj) * (size_t)n;
                        const double *Srow = Sw + (size_t)jj * (size_t)k;
                        for (int c = 0; c < 4; c++) {
                            double xx = x[a] * x[c];
                            double *dst = row + c * k;
                            for (int l = 0; l < k; l++) dst[l] += xx * Srow[l];
                        }
                        b[a * k + jj] += x[a] * u[jj];
                    }
                }
            }
        }
        Py_END_ALLOW_THREADS
    }
    for (int i = 0; i < 6; i++)
        if (bf[i].held) PyBuffer_Release(&bf[i].view);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

/* Eigen-decomposition of the symmetric m×m matrix in V (row-major; overwritten by the eigenvectors,
 * as columns), the eigenvalues into d, e scratch (m): Householder reduction to tridiagonal form and
 * the QL algorithm with implicit shifts (EISPACK's tred2 and tql2, as JAMA writes them).  1 when
 * every eigenvalue converged (within 60 iterations each), 0 otherwise. */
static int symmetric_eigen(double *V, double *d, double *e, int n) {
#define VV(i, j) V[(i) * n + (j)]
    for (int j = 0; j < n; j++) d[j] = VV(n - 1, j);
    for (int i = n - 1; i > 0; i--) {
        double scale = 0.0, h = 0.0;
        for (int k = 0; k < i; k++) scale += fabs(d[k]);
        if (scale == 0.0) {
            e[i] = d[i - 1];
            for (int j = 0; j < i; j++) {
                d[j] = VV(i - 1, j);
                VV(i, j) = 0.0;
                VV(j, i) = 0.0;
            }
        } else {
            for (int k = 0; k < i; k++) {
                d[k] /= scale;
                h += d[k] * d[k];
            }
            double f = d[i - 1], g = sqrt(h);
            if (f > 0) g = -g;
            e[i] = scale * g;
            h -= f * g;
            d[i - 1] = f - g;
            for (int j = 0; j < i; j++) e[j] = 0.0;
            for (int j = 0; j < i; j++) {
                f = d[j];
                VV(j, i) = f;
                g = e[j] + VV(j, j) * f;
                for (int k = j + 1; k <= i - 1; k++) {
                    g += VV(k, j) * d[k];
                    e[k] += VV(k, j) * f;
                }
                e[j] = g;
            }
            f = 0.0;
            for (int j = 0; j < i; j++) {
                e[j] /= h;
                f += e[j] * d[j];
            }
            double hh = f / (h + h);
            for (int j = 0; j < i; j++) e[j] -= hh * d[j];
            for (int j = 0; j < i; j++) {
                f = d[j];
                g = e[j];
                for (int k = j; k <= i - 1; k++) VV(k, j) -= (f * e[k] + g * d[k]);
                d[j] = VV(i - 1, j);
                VV(i, j) = 0.0;
            }
        }
        d[i] = h;
    }
    for (int i = 0; i < n - 1; i++) { /* accumulate the transformations */
        VV(n - 1, i) = VV(i, i);
        VV(i, i) = 1.0;
        double h = d[i + 1];
        if (h != 0.0) {
            for (int k = 0; k <= i; k++) d[k] = VV(k, i + 1) / h;
            for (int j = 0; j <= i; j++) {
                double g = 0.0;
                for (int k = 0; k <= i; k++) g += VV(k, i + 1) * VV(k, j);
                for (int k = 0; k <= i; k++) VV(k, j) -= g * d[k];
            }
        }
        for (int k = 0; k <= i; k++) VV(k, i + 1) = 0.0;
    }
    for (int j = 0; j < n; j++) {
        d[j] = VV(n - 1, j);
        VV(n - 1, j) = 0.0;
    }
    VV(n - 1, n - 1) = 1.0;
    e[0] = 0.0;
    /* tql2 */
    for (int i = 1; i < n; i++) e[i - 1] = e[i];
    e[n - 1] = 0.0;
    double f = 0.0, tst1 = 0.0;
    const double eps = 2.220446049250313e-16;
    for (int l = 0; l < n; l++) {
        tst1 = fmax(tst1, fabs(d[l]) + fabs(e[l]));
        int m = l;
        while (m < n - 1 && !(fabs(e[m]) <= eps * tst1)) m++;
        if (m > l) {
            int iter = 0;
            do {
                if (++iter > 60) return 0;
                double g = d[l];
                double p = (d[l + 1] - g) / (2.0 * e[l]);
                double r = hypot(p, 1.0);
                if (p < 0) r = -r;
                d[l] = e[l] / (p + r);
                d[l + 1] = e[l] * (p + r);
                double dl1 = d[l + 1], h = g - d[l];
                for (int i = l + 2; i < n; i++) d[i] -= h;
                f += h;
                p = d[m];
                double c = 1.0, c2 = c, c3 = c, el1 = e[l + 1], s = 0.0, s2 = 0.0;
                for (int i = m - 1; i >= l; i--) {
                    c3 = c2;
                    c2 = c;
                    s2 = s;
                    g = c * e[i];
                    h = c * p;
                    r = hypot(p, e[i]);
                    e[i + 1] = s * r;
                    s = e[i] / r;
                    c = p / r;
                    p = c * d[i] - s * g;
                    d[i + 1] = h + s * (c * g + s * d[i]);
                    for (int k = 0; k < n; k++) {
                        h = VV(k, i + 1);
                        VV(k, i + 1) = s * VV(k, i) + c * h;
                        VV(k, i) = c * VV(k, i) - s * h;
                    }
                }
                p = -s * s2 * c3 * el1 * e[l] / dl1;
                e[l] = s * p;
                d[l] = c * p;
            } while (fabs(e[l]) > eps * tst1);
        }
        d[l] += f;
        e[l] = 0.0;
    }
    return 1;
#undef VV
}

/* leak_statistic(n, kk, floor, A0, A1, b0, b1) -> (chi2, dof) | None | False: LeakCheck._evaluate's
 * score test on the span A = A1 − A0, b = b1 − b0 (n × n and n, n = kk + k): the c block
 * eliminated (Cholesky of A_cc, which is Σ S⁻¹ over the accepted windows), Ã's eigen-decomposition
 * (Householder and QL, EISPACK's tred2/tql2; numpy's eigh orders its rounding otherwise: equal to ~1e-10 of χ²), the directions
 * above `floor` times the largest eigenvalue kept.  None: nothing to test (A not finite, no
 * accepted window, no excited direction); False: A_cc not positive definite or no convergence
 * (the numpy form then decides). */
static PyObject *leak_statistic(PyObject *self, PyObject *args) {
    (void)self;
    int n, kk;
    double floor_frac;
    PyObject *obj[4];
    if (!PyArg_ParseTuple(args, "iidOOOO", &n, &kk, &floor_frac, &obj[0], &obj[1], &obj[2], &obj[3])) return NULL;
    if (kk < 1 || n <= kk || n > 256) {
        PyErr_SetString(PyExc_ValueError, "leak_statistic: 1 ≤ kk < n ≤ 256");
        return NULL;
    }
    static const char *names[4] = {"A0", "A1", "b0", "b1"};
    const Py_ssize_t counts[4] = {(Py_ssize_t)n * n, (Py_ssize_t)n * n, n, n};
    Buf bf[4];
    int ok = 1;
    for (int i = 0; i < 4; i++) bf[i].held = 0;
    for (int i = 0; i < 4 && ok; i++)
        if (take(obj[i], &bf[i], counts[i], (Py_ssize_t)sizeof(double), 0, names[i]) < 0) ok = 0;
    int k = n - kk;
    double *work = ok ? malloc(sizeof(double) * ((size_t)n * n + (size_t)n + (size_t)k * k + (size_t)k * (kk + 1) +
                                                2 * (size_t)kk * kk + 3 * (size_t)kk))
                      : NULL;
    if (ok && work == NULL) {
        PyErr_NoMemory();
        ok = 0;
    }
    int verdict = 0; /* 1 tested, 2 nothing to test, 3 the numpy form decides */
    double chi2 = 0.0;
    int dof = 0;
    if (ok) {
        double *A = work, *b = A + (size_t)n * n, *L = b + n, *G = L + (size_t)k * k, *At = G + (size_t)k * (kk + 1);
        double *V = At + (size_t)kk * kk, *bt = V + (size_t)kk * kk;
        const double *A0 = bf[0].view.buf, *A1 = bf[1].view.buf, *b0 = bf[2].view.buf, *b1 = bf[3].view.buf;
        Py_BEGIN_ALLOW_THREADS
        int finite = 1;
        for (int i = 0; i < n * n; i++) {
            A[i] = A1[i] - A0[i];
            if (!isfinite(A[i])) finite = 0;
        }
        for (int i = 0; i < n; i++) b[i] = b1[i] - b0[i];
        double trace = 0.0;
        for (int i = kk; i < n; i++) trace += A[i * n + i];
        if (!(finite && trace > 0.0)) {
            verdict = 2;
        } else {
            /* A_cc (k × k, the rows and columns from kk) = L Lᵀ; G = A_cc⁻¹ [A_cL, b_c] (k × (kk + 1)). */
            double *Acc = At; /* scratch: At is free until Ã is formed */
            for (int a = 0; a < k; a++)
                for (int c = 0; c < k; c++) Acc[a * k + c] = A[(kk + a) * n + kk + c];
            if (!cholesky_lower(Acc, L, k)) {
                verdict = 3;
            } else {
                for (int col = 0; col <= kk; col++) {
                    double y[256];
                    for (int a = 0; a < k; a++) { /* L y = rhs */
                        double v = col < kk ? A[(kk + a) * n + col] : b[kk + a];
                        for (int e = 0; e < a; e++) v -= L[a * k + e] * y[e];
                        y[a] = v / L[a * k + a];
                    }
                    for (int a = k - 1; a >= 0; a--) { /* Lᵀ g = y */
                        double v = y[a];
                        for (int e = a + 1; e < k; e++) v -= L[e * k + a] * G[e * (kk + 1) + col];
                        G[a * (kk + 1) + col] = v / L[a * k + a];
                    }
                }
                /* Ã = A_LL − A_Lc G_L (symmetrised), b̃ = b_L − A_Lc G_b. */
                for (int a = 0; a < kk; a++) {
                    for (int c = 0; c < kk; c++) {
                        double v = A[a * n + c];
                        for (int e = 0; e < k; e++) v -= A[a * n + kk + e] * G[e * (kk + 1) + c];
                        At[a * kk + c] = v;
                    }
                    double v = b[a];
                    for (int e = 0; e < k; e++) v -= A[a * n + kk + e] * G[e * (kk + 1) + kk];
                    bt[a] = v;
                }
                for (int a = 0; a < kk; a++)
                    for (int c = a + 1; c < kk; c++) {
                        double m = 0.5 * (At[a * kk + c] + At[c * kk + a]);
                        At[a * kk + c] = At[c * kk + a] = m;
                    }
                double *vals = bt + kk, *off = vals + kk;
                for (int i = 0; i < kk * kk; i++) V[i] = At[i];
                if (!isfinite(bt[0]) || !symmetric_eigen(V, vals, off, kk)) {
                    verdict = 3;
                } else {
                    double top = -INFINITY;
                    for (int a = 0; a < kk; a++)
                        if (vals[a] > top) top = vals[a];
                    double limit = floor_frac * (top > 0.0 ? top : 0.0);
                    for (int a = 0; a < kk; a++) {
                        double val = vals[a];
                        if (!(val > limit)) continue;
                        double proj = 0.0;
                        for (int r = 0; r < kk; r++) proj += V[r * kk + a] * bt[r];
                        chi2 += proj * proj / val;
                        dof++;
                    }
                    verdict = dof > 0 ? 1 : 2;
                }
            }
        }
        Py_END_ALLOW_THREADS
    }
    free(work);
    for (int i = 0; i < 4; i++)
        if (bf[i].held) PyBuffer_Release(&bf[i].view);
    if (!ok) return NULL;
    if (verdict == 2) Py_RETURN_NONE;
    if (verdict == 3) Py_RETURN_FALSE;
    return Py_BuildValue("(di)", chi2, dof);
}

static PyMethodDef METHODS[] = {
    {"run_windows", run_windows, METH_VARARGS,
     "run_windows(n, d, nw, k, M, eb, er, ge, phi_per_window, has_earth, x, P, q_nb, decay, phi_rows, Qd0, T, "
     "z0, rot_a, rot_B, earth, R, w_sum, wt_sum, G_mean, r_sum, rt_sum, S_flat, rho, nis_limit, out_q, out_x, out_P, out_dz, out_pzz, out_nis, out_ok)\n"
     "The per-window loop of ekf.run_windows; x, P, q and the out_* buffers are written in place."},
    {"window_moments", window_moments, METH_VARARGS,
     "window_moments(M, k, has_wdot, g, y, wdot, corr, bias, S6, offset, c, rr, m1, ts, rs, tr, wdot_sum)\n"
     "The per-sample pass of ekf.accumulate; the last six buffers are written."},
    {"centred_slope", centred_slope, METH_VARARGS,
     "centred_slope(K, dt, d, x, out): slope of the centred ±K least-squares line, into out."},
    {"window_increments", window_increments, METH_VARARGS,
     "window_increments(M, dt, omega, s, X, u, Y, v): attitude.window_increments, into the five (W, 3) buffers."},
    {"head_attitude", head_attitude, METH_VARARGS,
     "head_attitude(dt, q, omega, bias, rate_matrix, out): WindowDriver.head_attitude (the pending samples "
     "as one window, bias-corrected, through the rate matrix, onto q), into out (4)."},
    {"compressed_information", compressed_information, METH_VARARGS,
     "compressed_information(nw, D, k, a0, M, Lam, eta, R, out_s, out_rank): ekf.compressed_information, "
     "into out_s (W,) and out_rank (W,) int64."},
    {"window_information", window_information, METH_VARARGS,
     "window_information(nw, k, M, p, has_wdot, gyro_var, m1, ts, rs, tr, rr, wdot_sum, S_flat, SS_flat, R_const, "
     "corr, bias0, c, out_m2, out_R, out_Lam, out_eta, out_rho, out_G) -> bool: ekf.accumulate's information."},
    {"delay_accumulate", delay_accumulate, METH_VARARGS,
     "delay_accumulate(nb, ns, k, M, leaks, dt, decay, w, y, starts, shifts, S_flat, c, wts, A_bb, A_bc, rhs_b, "
     "rhs_c, rr): DelayTracker._accumulate's sums, added in place."},
    {"offset_and_cov", offset_and_cov, METH_VARARGS,
     "offset_and_cov(nw, b, E, Pbb, Pbe, Pee, out_o, out_cov): ekf.offset_and_cov, into out_o (W, 3) and "
     "out_cov (W, 3, 3)."},
    {"leak_sums", leak_sums, METH_VARARGS,
     "leak_sums(nw, k, nseg, x, S_inv, u, bounds, out_A, out_b): LeakCheck.update's segment sums of "
     "(x xᵀ) ⊗ S⁻¹ and x ⊗ u, into out_A (nseg, 4k, 4k) and out_b (nseg, 4k)."},
    {"leak_statistic", leak_statistic, METH_VARARGS,
     "leak_statistic(n, kk, floor, A0, A1, b0, b1) -> (chi2, dof) | None | False: LeakCheck._evaluate's "
     "test on the span's sums (None: nothing to test; False: the numpy form decides)."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef MODULE = {PyModuleDef_HEAD_INIT, "_kernels",
                                    "The estimator's hot path, compiled (companion.estimator.kernels).", -1, METHODS,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&MODULE); }
