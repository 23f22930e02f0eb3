/* The per-window loop of the batched EKF (companion.estimator.ekf.run_windows), compiled.
 *
 * The same arithmetic as the numpy loop in ekf._run_windows_numpy, window after window:
 * attitude propagation over the window (one exponential, mid-window and end attitudes), the
 * attitude rows of Φ and Q_d rotated by the mid-window C_nb, P ← Φ P Φᵀ + Q_d, the reduction
 * z = T x, the information update (correct_information: one LU solve of I + Λ Pzz), the NIS gate
 * and the attitude reset.  Only the window's matrices are touched, so there is nothing numpy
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
 * Plain CPython extension over the buffer protocol (no numpy headers): every array is a
 * C-contiguous float64 buffer whose size is checked against the dimensions passed.  The GIL is
 * released while the loop runs.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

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

/* Solve A X = B in place by Gaussian elimination with partial pivoting (what LAPACK's gesv does,
 * unblocked): A (d×d) is destroyed, B (d×m, row stride m) becomes X.  A zero pivot gives
 * non-finite values, which fail the NIS gate downstream (A = I + Λ Pzz has eigenvalues ≥ 1). */
static void solve_in_place(double *A, double *B, int d, int m) {
    for (int c = 0; c < d; c++) {
        int piv = c;
        double best = fabs(A[c * d + c]);
        for (int r = c + 1; r < d; r++) {
            double v = fabs(A[r * d + c]);
            if (v > best) {
                best = v;
                piv = r;
            }
        }
        if (piv != c) {
            for (int j = 0; j < d; j++) {
                double t = A[c * d + j];
                A[c * d + j] = A[piv * d + j];
                A[piv * d + j] = t;
            }
            for (int j = 0; j < m; j++) {
                double t = B[c * m + j];
                B[c * m + j] = B[piv * m + j];
                B[piv * m + j] = t;
            }
        }
        double inv = 1.0 / A[c * d + c];
        for (int r = c + 1; r < d; r++) {
            double f = A[r * d + c] * inv;
            if (f == 0.0) continue;
            for (int j = c + 1; j < d; j++) A[r * d + j] -= f * A[c * d + j];
            for (int j = 0; j < m; j++) B[r * m + j] -= f * B[c * m + j];
        }
    }
    for (int c = d - 1; c >= 0; c--) {
        double inv = 1.0 / A[c * d + c];
        for (int j = 0; j < m; j++) {
            double s = B[c * m + j];
            for (int l = c + 1; l < d; l++) s -= A[c * d + l] * B[l * m + j];
            B[c * m + j] = s * inv;
        }
    }
}

typedef struct {
    Py_buffer view;
    int held;
} Buf;

static int take(PyObject *obj, Buf *b, Py_ssize_t count, int writable, const char *name) {
    b->held = 0;
    if (PyObject_GetBuffer(obj, &b->view, PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0)) < 0) {
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous%s buffer is needed", name, writable ? " writable" : "");
        return -1;
    }
    b->held = 1;
    Py_ssize_t item = strcmp(name, "out_ok") == 0 ? 1 : (Py_ssize_t)sizeof(double);
    if (b->view.len != count * item) {
        PyErr_Format(PyExc_ValueError, "%s: %zd bytes, expected %zd", name, b->view.len, count * item);
        return -1;
    }
    return 0;
}

enum {
    B_X, B_P, B_Q, B_DECAY, B_PHI_ROWS, B_QD0, B_T, B_Z0, B_ROT_A, B_ROT_B, B_EARTH, B_LAM, B_ETA, B_RHO,
    B_LIMIT, B_OUT_Q, B_OUT_X, B_OUT_P, B_OUT_DZ, B_OUT_PZZ, B_OUT_NIS, B_OUT_OK, B_COUNT
};

static const char *NAMES[B_COUNT] = {
    "x", "P", "q", "decay", "phi_rows", "Qd0", "T", "z0", "rot_a", "rot_B", "earth", "Lam", "eta", "rho",
    "nis_limit", "out_q", "out_x", "out_P", "out_dz", "out_pzz", "out_nis", "out_ok"};

static const int WRITABLE[B_COUNT] = {1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1};

static PyObject *run_windows(PyObject *self, PyObject *args) {
    (void)self;
    int n, d, nw, eb, er, ge, phi_per_window, has_earth;
    PyObject *obj[B_COUNT];
    if (!PyArg_ParseTuple(args, "iiiiiiiiOOOOOOOOOOOOOOOOOOOOOO", &n, &d, &nw, &eb, &er, &ge, &phi_per_window,
                          &has_earth, &obj[B_X], &obj[B_P], &obj[B_Q], &obj[B_DECAY], &obj[B_PHI_ROWS],
                          &obj[B_QD0], &obj[B_T], &obj[B_Z0], &obj[B_ROT_A], &obj[B_ROT_B], &obj[B_EARTH],
                          &obj[B_LAM], &obj[B_ETA], &obj[B_RHO], &obj[B_LIMIT], &obj[B_OUT_Q], &obj[B_OUT_X],
                          &obj[B_OUT_P], &obj[B_OUT_DZ], &obj[B_OUT_PZZ], &obj[B_OUT_NIS], &obj[B_OUT_OK]))
        return NULL;
    if (n < 4 || d < 1 || nw < 0 || eb < 3 || eb + 3 > n || er < 3 || er + 3 > n || ge + 9 > n ||
        (ge >= 0 && ge < 3)) {
        PyErr_SetString(PyExc_ValueError, "run_windows: inconsistent dimensions or state slices");
        return NULL;
    }
    const int r = n - 3;
    const Py_ssize_t counts[B_COUNT] = {
        n, (Py_ssize_t)n * n, 4, n, (Py_ssize_t)(phi_per_window ? nw : 1) * 3 * r, (Py_ssize_t)n * n,
        (Py_ssize_t)d * n, d, (Py_ssize_t)nw * 3, (Py_ssize_t)nw * 9, 3, (Py_ssize_t)nw * d * d,
        (Py_ssize_t)nw * d, nw, nw, (Py_ssize_t)nw * 4, (Py_ssize_t)nw * n, (Py_ssize_t)nw * n * n,
        (Py_ssize_t)nw * d, (Py_ssize_t)nw * d * d, nw, nw};
    Buf b[B_COUNT];
    int ok = 1;
    for (int i = 0; i < B_COUNT; i++) b[i].held = 0;
    for (int i = 0; i < B_COUNT && ok; i++)
        if (take(obj[i], &b[i], counts[i], WRITABLE[i], NAMES[i]) < 0) ok = 0;
    /* Scratch: A, QA, G (3×r each), a propagated P and the updated P (n×n), PT and K (n×d), Pzz and
     * the solve's matrix (d×d), its right-hand side [Λ, η] (d×(d+1)), the symmetrised N (d×d),
     * and vectors. */
    size_t scratch = (size_t)9 * r + (size_t)2 * n * n + (size_t)2 * n * d + (size_t)3 * d * d +
                     (size_t)d * (d + 1) + (size_t)2 * n + (size_t)4 * d;
    double *work = ok ? (double *)PyMem_RawMalloc(scratch * sizeof(double)) : NULL;
    int *t_col = ok ? (int *)PyMem_RawMalloc((size_t)d * n * sizeof(int) + sizeof(int)) : NULL;
    double *t_val = ok ? (double *)PyMem_RawMalloc((size_t)d * n * sizeof(double) + sizeof(double)) : NULL;
    int *t_start = ok ? (int *)PyMem_RawMalloc((size_t)(d + 1) * sizeof(int)) : NULL;
    if (ok && (!work || !t_col || !t_val || !t_start)) {
        PyErr_NoMemory();
        ok = 0;
    }
    if (ok) {
        double *x = (double *)b[B_X].view.buf, *P = (double *)b[B_P].view.buf, *q = (double *)b[B_Q].view.buf;
        const double *decay = (const double *)b[B_DECAY].view.buf;
        const double *phi_rows = (const double *)b[B_PHI_ROWS].view.buf;
        const double *Qd0 = (const double *)b[B_QD0].view.buf, *T = (const double *)b[B_T].view.buf;
        const double *z0 = (const double *)b[B_Z0].view.buf;
        const double *rot_a = (const double *)b[B_ROT_A].view.buf, *rot_B = (const double *)b[B_ROT_B].view.buf;
        const double *earth = (const double *)b[B_EARTH].view.buf;
        const double *Lam_all = (const double *)b[B_LAM].view.buf, *eta_all = (const double *)b[B_ETA].view.buf;
        const double *rho_all = (const double *)b[B_RHO].view.buf, *limit = (const double *)b[B_LIMIT].view.buf;
        double *out_q = (double *)b[B_OUT_Q].view.buf, *out_x = (double *)b[B_OUT_X].view.buf;
        double *out_P = (double *)b[B_OUT_P].view.buf, *out_dz = (double *)b[B_OUT_DZ].view.buf;
        double *out_pzz = (double *)b[B_OUT_PZZ].view.buf, *out_nis = (double *)b[B_OUT_NIS].view.buf;
        unsigned char *out_ok = (unsigned char *)b[B_OUT_OK].view.buf;

        double *A = work, *QA = A + 3 * r, *G = QA + 3 * r, *Pp = G + 3 * r, *Pn = Pp + (size_t)n * n;
        double *PT = Pn + (size_t)n * n, *K = PT + (size_t)n * d, *Pzz = K + (size_t)n * d;
        double *Am = Pzz + (size_t)d * d, *Ns = Am + (size_t)d * d, *rhs = Ns + (size_t)d * d;
        double *xn = rhs + (size_t)d * (d + 1), *tmp_n = xn + n, *dz = tmp_n + n, *eta = dz + d;
        double *Ldz = eta + d, *Pe = Ldz + d;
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
                double e1[3], v[3], ph[3];
                for (int a = 0; a < 3; a++) e1[a] = E[3 * a] * bias[0] + E[3 * a + 1] * bias[1] + E[3 * a + 2] * bias[2];
                for (int a = 0; a < 3; a++)
                    v[a] = bias[a] + e1[a] + (E[3 * a] * e1[0] + E[3 * a + 1] * e1[1] + E[3 * a + 2] * e1[2]);
                for (int a = 0; a < 3; a++) ph[a] = ra[a] + (rB[3 * a] * v[0] + rB[3 * a + 1] * v[1] + rB[3 * a + 2] * v[2]);
                for (int a = 0; a < 3; a++)
                    phi[a] = ph[a] - (E[3 * a] * ph[0] + E[3 * a + 1] * ph[1] + E[3 * a + 2] * ph[2]);
            } else {
                for (int a = 0; a < 3; a++)
                    phi[a] = ra[a] + (rB[3 * a] * bias[0] + rB[3 * a + 1] * bias[1] + rB[3 * a + 2] * bias[2]);
            }
            quat_propagate_half(q, phi, q_mid);
            if (has_earth) quat_correct(q, earth[0], earth[1], earth[2]);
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
            for (int a = 0; a < 3; a++)
                for (int j = 0; j < r; j++) {
                    double s = P[(size_t)a * n + 3 + j];
                    for (int l = 0; l < r; l++) s += A[a * r + l] * P[(size_t)(3 + l) * n + 3 + j];
                    G[a * r + j] = s;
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
                for (int c = 0; c < 3; c++) {
                    double s = Pi[c];
                    for (int l = 0; l < r; l++) s += Pi[3 + l] * A[c * r + l];
                    Pp[(size_t)(3 + i) * n + c] = di * s + QA[c * r + i];
                }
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
            for (int i = 0; i < n; i++)
                for (int j = 0; j < d; j++) {
                    double s = 0.0;
                    for (int e = t_start[j]; e < t_start[j + 1]; e++) s += t_val[e] * P[(size_t)i * n + t_col[e]];
                    PT[(size_t)i * d + j] = s;
                }
            for (int j = 0; j < d; j++)
                for (int l = 0; l < d; l++) {
                    double s = 0.0;
                    for (int e = t_start[j]; e < t_start[j + 1]; e++) s += t_val[e] * PT[(size_t)t_col[e] * d + l];
                    Pzz[(size_t)j * d + l] = s;
                }
            memcpy(out_dz + (size_t)w * d, dz, (size_t)d * sizeof(double));
            memcpy(out_pzz + (size_t)w * d * d, Pzz, (size_t)d * d * sizeof(double));
            const double *Lam = Lam_all + (size_t)w * d * d, *eta_i = eta_all + (size_t)w * d;
            double rho = rho_all[w];
            for (int j = 0; j < d; j++) {
                double s = 0.0;
                for (int l = 0; l < d; l++) s += Lam[(size_t)j * d + l] * dz[l];
                Ldz[j] = s;
                eta[j] = eta_i[j] - s;
            }
            for (int j = 0; j < d; j++) rho -= dz[j] * (eta_i[j] + eta[j]);
            /* correct_information: A = I + Λ Pzz, X = A⁻¹ [Λ, η] = [N, u]. */
            for (int j = 0; j < d; j++)
                for (int l = 0; l < d; l++) {
                    double s = 0.0;
                    for (int c = 0; c < d; c++) s += Lam[(size_t)j * d + c] * Pzz[(size_t)c * d + l];
                    Am[(size_t)j * d + l] = s + (j == l ? 1.0 : 0.0);
                }
            for (int j = 0; j < d; j++) {
                memcpy(rhs + (size_t)j * (d + 1), Lam + (size_t)j * d, (size_t)d * sizeof(double));
                rhs[(size_t)j * (d + 1) + d] = eta[j];
            }
            solve_in_place(Am, rhs, d, d + 1);
            for (int j = 0; j < d; j++)
                for (int l = 0; l < d; l++)
                    Ns[(size_t)j * d + l] = 0.5 * (rhs[(size_t)j * (d + 1) + l] + rhs[(size_t)l * (d + 1) + j]);
            double prior = 0.0;
            for (int j = 0; j < d; j++) {
                double s = 0.0;
                for (int l = 0; l < d; l++) s += Pzz[(size_t)j * d + l] * eta[l];
                Pe[j] = s;
                prior += s * rhs[(size_t)j * (d + 1) + d];
            }
            double nis = rho - prior;
            int accepted = nis <= limit[w]; /* NaN: rejected */
            if (accepted) {
                for (int i = 0; i < n; i++) {
                    double s = 0.0;
                    for (int l = 0; l < d; l++) s += PT[(size_t)i * d + l] * rhs[(size_t)l * (d + 1) + d];
                    xn[i] = x[i] + s;
                    for (int l = 0; l < d; l++) {
                        double t = 0.0;
                        for (int c = 0; c < d; c++) t += PT[(size_t)i * d + c] * Ns[(size_t)c * d + l];
                        K[(size_t)i * d + l] = t;
                    }
                }
                for (int i = 0; i < n; i++)
                    for (int j = 0; j < n; j++) {
                        double s = 0.0;
                        for (int l = 0; l < d; l++) s += K[(size_t)i * d + l] * PT[(size_t)j * d + l];
                        P[(size_t)i * n + j] -= s;
                    }
                memcpy(x, xn, (size_t)n * sizeof(double));
                /* Reset: fold δθ into the nominal attitude (q_true = exp(δθ_n) ⊗ q̂). */
                quat_correct(q, x[0], x[1], x[2]);
                x[0] = x[1] = x[2] = 0.0;
            }
            memcpy(out_q + (size_t)w * 4, q, 4 * sizeof(double));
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

static PyMethodDef METHODS[] = {
    {"run_windows", run_windows, METH_VARARGS,
     "run_windows(n, d, nw, eb, er, ge, phi_per_window, has_earth, x, P, q, decay, phi_rows, Qd0, T, z0, "
     "rot_a, rot_B, earth, Lam, eta, rho, nis_limit, out_q, out_x, out_P, out_dz, out_pzz, out_nis, out_ok)\n"
     "The per-window loop of ekf.run_windows; x, P, q and the out_* buffers are written in place."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef MODULE = {PyModuleDef_HEAD_INIT, "_window_loop",
                                    "The EKF's per-window loop, compiled (companion.estimator.ekf).", -1, METHODS};

PyMODINIT_FUNC PyInit__window_loop(void) { return PyModule_Create(&MODULE); }
