/* The grid resampler's per-advance checks and its interpolation (companion/ingest/grid.py), and the
 * map of its times to the flight controller's (companion/ingest/clocks.py), compiled.
 *
 * Every advance of the live loop puts a few milliseconds of samples on the grid: the gyro's and
 * the array's new samples are checked (finite, in order, after what came before) and the grid
 * times between the gyro samples are interpolated.  In numpy that is ~40 calls on arrays of a few
 * to a few hundred elements, a few µs each; here it is three calls (and one for the map).  Only the usual case is done
 * here: each function says whether it applies, and grid.py does the rest (NaN rows, reordering,
 * duplicates, gaps, restarts) as before, so the two forms give the same blocks and counters
 * (tests/test_grid_fast.py runs both on the same streams).
 *
 * Plain CPython extension over the buffer protocol (no numpy headers): every array is a
 * C-contiguous buffer of int64 or float64 whose size is checked against the length passed.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

typedef struct {
    Py_buffer view;
    int held;
} Buf;

/* A C-contiguous 1-D view of `obj` with items of format `fmt` ("q": int64, "d": float64); its length
 * into *n. */
static int take_any(PyObject *obj, Buf *b, char fmt, Py_ssize_t *n, const char *name) {
    b->held = 0;
    if (PyObject_GetBuffer(obj, &b->view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous buffer is needed", name);
        return -1;
    }
    b->held = 1;
    const char *f = b->view.format ? b->view.format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    int match = fmt == 'd' ? (f[0] == 'd' && f[1] == 0) : ((f[0] == 'q' || f[0] == 'l') && f[1] == 0);
    if (!match || b->view.itemsize != 8) {
        PyErr_Format(PyExc_ValueError, "%s: %s items are needed", name, fmt == 'd' ? "float64" : "int64");
        return -1;
    }
    *n = b->view.len / 8;
    return 0;
}

/* A C-contiguous writable view of `obj` with 8-byte items (an output array), its length into *n. */
static int take_out(PyObject *obj, Buf *b, Py_ssize_t *n, const char *name) {
    b->held = 0;
    if (PyObject_GetBuffer(obj, &b->view, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE | PyBUF_FORMAT) < 0) {
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous writable buffer is needed", name);
        return -1;
    }
    b->held = 1;
    if (b->view.itemsize != 8) {
        PyErr_Format(PyExc_ValueError, "%s: 8-byte items are needed", name);
        return -1;
    }
    *n = b->view.len / 8;
    return 0;
}

static void release(Buf *bf, int n) {
    for (int i = 0; i < n; i++)
        if (bf[i].held) PyBuffer_Release(&bf[i].view);
}

/* clean_after(t, v, width, after) -> bool: every value of v (len(t) rows of `width`) finite, t
 * strictly increasing, and t[0] > after (None: no bound).  True is grid.py's usual case: nothing
 * to drop, sort or count as late or duplicate. */
static PyObject *clean_after(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *t_obj, *v_obj, *after_obj;
    int width;
    if (!PyArg_ParseTuple(args, "OOiO", &t_obj, &v_obj, &width, &after_obj)) return NULL;
    if (width < 1) {
        PyErr_SetString(PyExc_ValueError, "clean_after: width ≥ 1");
        return NULL;
    }
    int bounded = after_obj != Py_None;
    long long after = 0;
    if (bounded) {
        after = PyLong_AsLongLong(after_obj);
        if (after == -1 && PyErr_Occurred()) return NULL;
    }
    Buf bf[2];
    bf[0].held = bf[1].held = 0;
    Py_ssize_t n, nv;
    if (take_any(t_obj, &bf[0], 'q', &n, "t") < 0 || take_any(v_obj, &bf[1], 'd', &nv, "v") < 0) {
        release(bf, 2);
        return NULL;
    }
    if (nv != n * width) {
        release(bf, 2);
        PyErr_Format(PyExc_ValueError, "v: %zd values, expected %zd", nv, n * width);
        return NULL;
    }
    const long long *t = (const long long *)bf[0].view.buf;
    const double *v = (const double *)bf[1].view.buf;
    int ok = n > 0 && (!bounded || t[0] > after);
    for (Py_ssize_t i = 1; i < n && ok; i++)
        if (!(t[i] > t[i - 1])) ok = 0;
    for (Py_ssize_t i = 0; i < n * width && ok; i++)
        if (!isfinite(v[i])) ok = 0;
    release(bf, 2);
    return PyBool_FromLong(ok);
}

/* regular(t, before, step) -> bool: every step of t, the first from `before`, is `step` (µs). */
static PyObject *regular(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *t_obj;
    long long before, step;
    if (!PyArg_ParseTuple(args, "OLL", &t_obj, &before, &step)) return NULL;
    Buf bf[1];
    Py_ssize_t n;
    if (take_any(t_obj, &bf[0], 'q', &n, "t") < 0) {
        release(bf, 1);
        return NULL;
    }
    const long long *t = (const long long *)bf[0].view.buf;
    int ok = 1;
    long long prev = before;
    for (Py_ssize_t i = 0; i < n && ok; i++) {
        if (t[i] - prev != step) ok = 0;
        prev = t[i];
    }
    release(bf, 1);
    return PyBool_FromLong(ok);
}

/* interp3(t, gt, gw, out): out[i, a] = np.interp(float(t[i]), gt, gw[:, a]) for the 3 axes, the
 * same doubles numpy computes (numpy's arr_interp: the segment j with gt[j] ≤ x < gt[j + 1], the
 * value gw[j] where x is gt[j] or the last point, else slope·(x − gt[j]) + gw[j] with slope
 * (gw[j+1] − gw[j]) / (gt[j+1] − gt[j]); the ends outside).  gt strictly increasing (the grid's
 * gyro times, float64 µs), at least 2 of them; t int64 (n,), gw (m, 3), out (n, 3) float64. */
static PyObject *interp3(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *obj[4];
    if (!PyArg_ParseTuple(args, "OOOO", &obj[0], &obj[1], &obj[2], &obj[3])) return NULL;
    Buf bf[4];
    for (int i = 0; i < 4; i++) bf[i].held = 0;
    Py_ssize_t n, m, nw, no;
    if (take_any(obj[0], &bf[0], 'q', &n, "t") < 0 || take_any(obj[1], &bf[1], 'd', &m, "gt") < 0 ||
        take_any(obj[2], &bf[2], 'd', &nw, "gw") < 0) {
        release(bf, 4);
        return NULL;
    }
    if (m < 2) {
        release(bf, 4);
        PyErr_SetString(PyExc_ValueError, "interp3: at least 2 gyro times");
        return NULL;
    }
    if (nw != 3 * m) {
        release(bf, 4);
        PyErr_Format(PyExc_ValueError, "gw: %zd values, expected %zd", nw, 3 * m);
        return NULL;
    }
    if (take_out(obj[3], &bf[3], &no, "out") < 0) {
        release(bf, 4);
        return NULL;
    }
    if (no != 3 * n) {
        release(bf, 4);
        PyErr_Format(PyExc_ValueError, "out: %zd values, expected %zd", no, 3 * n);
        return NULL;
    }
    const long long *t = (const long long *)bf[0].view.buf;
    const double *gt = (const double *)bf[1].view.buf, *gw = (const double *)bf[2].view.buf;
    double *out = (double *)bf[3].view.buf;
    Py_ssize_t j = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double x = (double)t[i];
        double *o = out + 3 * i;
        if (x < gt[0]) {
            for (int a = 0; a < 3; a++) o[a] = gw[a];
            continue;
        }
        if (x >= gt[m - 1]) { /* the last point, and beyond it (numpy's right value: the last) */
            for (int a = 0; a < 3; a++) o[a] = gw[3 * (m - 1) + a];
            continue;
        }
        /* gt[j] ≤ x < gt[j + 1]; the grid times come in order, so j only moves forward. */
        if (x < gt[j]) j = 0;
        while (gt[j + 1] <= x) j++;
        if (gt[j] == x) {
            for (int a = 0; a < 3; a++) o[a] = gw[3 * j + a];
            continue;
        }
        const double dx = gt[j + 1] - gt[j];
        for (int a = 0; a < 3; a++) {
            const double y0 = gw[3 * j + a], y1 = gw[3 * (j + 1) + a];
            const double slope = (y1 - y0) / dx;
            double r = slope * (x - gt[j]) + y0;
            if (isnan(r)) { /* numpy: from the other end, then the common value */
                r = slope * (x - gt[j + 1]) + y1;
                if (isnan(r) && y0 == y1) r = y0;
            }
            o[a] = r;
        }
    }
    release(bf, 4);
    Py_RETURN_NONE;
}

/* map_pieces(t, g0, fc, slope, out) -> float | None: clocks.ClockModel.grid_to_fc_us's map of grid
 * times t (int64) to FC µs, into out (int64): each t by the piece whose start g0[i] is the last at
 * or before it (the first piece before them all), rint(fc[i] + float(t − g0[i]) · slope[i]) as
 * numpy rounds it; returns that sum unrounded for the last t (the map's newest conversion).  None
 * when the piece starts are not in increasing order (numpy's searchsorted then decides). */
static PyObject *map_pieces(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *obj[5];
    if (!PyArg_ParseTuple(args, "OOOOO", &obj[0], &obj[1], &obj[2], &obj[3], &obj[4])) return NULL;
    Buf bf[5];
    for (int i = 0; i < 5; i++) bf[i].held = 0;
    Py_ssize_t n, p, pf, ps, no;
    if (take_any(obj[0], &bf[0], 'q', &n, "t") < 0 || take_any(obj[1], &bf[1], 'q', &p, "g0") < 0 ||
        take_any(obj[2], &bf[2], 'd', &pf, "fc") < 0 || take_any(obj[3], &bf[3], 'd', &ps, "slope") < 0) {
        release(bf, 5);
        return NULL;
    }
    if (take_out(obj[4], &bf[4], &no, "out") < 0) {
        release(bf, 5);
        return NULL;
    }
    if (p < 1 || pf != p || ps != p || no != n) {
        release(bf, 5);
        PyErr_SetString(PyExc_ValueError, "map_pieces: g0, fc, slope of one length ≥ 1; out as long as t");
        return NULL;
    }
    const long long *t = (const long long *)bf[0].view.buf, *g0 = (const long long *)bf[1].view.buf;
    const double *fc = (const double *)bf[2].view.buf, *slope = (const double *)bf[3].view.buf;
    long long *out = (long long *)bf[4].view.buf;
    for (Py_ssize_t i = 1; i < p; i++)
        if (g0[i] < g0[i - 1]) {
            release(bf, 5);
            Py_RETURN_NONE;
        }
    double last = 0.0;
    for (Py_ssize_t a = 0; a < n; a++) {
        /* the number of piece starts at or before t, less one (searchsorted side="right"), at least 0 */
        Py_ssize_t lo = 0, hi = p;
        while (lo < hi) {
            Py_ssize_t mid = lo + (hi - lo) / 2;
            if (g0[mid] <= t[a]) lo = mid + 1;
            else hi = mid;
        }
        Py_ssize_t i = lo > 0 ? lo - 1 : 0;
        double v = fc[i] + (double)(t[a] - g0[i]) * slope[i];
        last = v;
        out[a] = (long long)rint(v);
    }
    release(bf, 5);
    if (n == 0) Py_RETURN_NONE;
    return PyFloat_FromDouble(last);
}

static PyMethodDef METHODS[] = {
    {"clean_after", clean_after, METH_VARARGS,
     "clean_after(t, v, width, after) -> bool: v finite, t strictly increasing and above `after` (None: any)."},
    {"regular", regular, METH_VARARGS, "regular(t, before, step) -> bool: every step of t (from `before`) is `step`."},
    {"interp3", interp3, METH_VARARGS,
     "interp3(t, gt, gw, out): np.interp of the three gyro axes gw (m, 3) at gt to the times t, into out (n, 3)."},
    {"map_pieces", map_pieces, METH_VARARGS,
     "map_pieces(t, g0, fc, slope, out) -> float | None: grid times to FC µs by the clock map's pieces, into out."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef MODULE = {PyModuleDef_HEAD_INIT, "_gridfast",
                                    "The grid resampler's usual case, compiled (companion.ingest.grid).", -1, METHODS,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__gridfast(void) { return PyModule_Create(&MODULE); }
