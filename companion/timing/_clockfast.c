/* The per-batch arithmetic of the sample counter (companion/timing/counter.py), compiled.
 *
 * CounterCore is the base of SampleCounter: it holds the counter's state as C members (read
 * and written by name from Python, like __slots__) and does what every received batch costs:
 * the fitted stamp (stamp_us), the classification of a synchronised batch (observe_deviation)
 * and the forgetting least-squares update of an accepted one (_accept).  The rare paths (the
 * first batch, a re-synchronisation) stay in Python (SampleCounter._sync), called from here.
 *
 * counter._PyCore is the same in Python, operation for operation in the same order (so the same
 * doubles to the bit: tests/test_timing_counter.py runs both on the same streams); it runs where
 * this was not built.  Stamps are integer µs below 2**53 (messages.TIME_LIMIT_US), so they fit a
 * long long and convert to double exactly, as Python's int → float does.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>
#include <string.h>

#define RECENT 64 /* counter._RECENT: first indices of recently accepted batches */
/* counter._PRIOR_COMOMENT: 4.0 * 100.0**2 / 12.0, the same operations. */
#define PRIOR_COMOMENT (4.0 * (100.0 * 100.0) / 12.0)

static PyObject *Verdict = NULL; /* counter.Verdict (a NamedTuple: a tuple subclass) */
static PyObject *K_NEXT = NULL, *K_GAP = NULL, *K_LATE = NULL, *K_DUPLICATE = NULL, *K_RESET = NULL;
static PyObject *s_sync = NULL;

typedef struct {
    PyObject_HEAD
    double nominal_us, max_rel, memory_us, lo_us, hi_us, interval, prior_us;
    double w, mk, ms, ckk, cks, lam;
    long long max_gap_us, max_back_us, max_consecutive_late;
    long long epoch, origin_us, next, consecutive_late, last_k, lam_step;
    /* CounterStats, as members (SampleCounter.stats makes the dataclass of them). */
    long long st_batches, st_samples, st_gaps, st_missing, st_late, st_duplicates, st_resets;
    double st_max_abs_deviation_us;
    long long recent[RECENT];
    int recent_n, recent_head; /* a ring: the oldest is dropped, as deque(maxlen=RECENT) does */
} Core;

static int as_ll(PyObject *o, long long *out) {
    PyObject *i = PyNumber_Long(o); /* int(o), as the Python form does */
    if (i == NULL) return -1;
    *out = PyLong_AsLongLong(i);
    Py_DECREF(i);
    return (*out == -1 && PyErr_Occurred()) ? -1 : 0;
}

static PyObject *verdict(PyObject *kind, long long epoch, long long index, long long missing, double deviation) {
    PyObject *items = Py_BuildValue("(OLLLd)", kind, epoch, index, missing, deviation);
    if (items == NULL) return NULL;
    PyObject *args = PyTuple_Pack(1, items);
    Py_DECREF(items);
    if (args == NULL) return NULL;
    /* tuple.__new__(Verdict, items): what the NamedTuple's own __new__ ends in, without its Python frame. */
    PyObject *out = PyTuple_Type.tp_new((PyTypeObject *)Verdict, args, NULL);
    Py_DECREF(args);
    return out;
}

static double stamp_at(const Core *c, double index) {
    if (c->w == 0.0) return (double)c->origin_us + index * c->interval;
    return (double)c->origin_us + c->ms + c->interval * (index - c->mk);
}

static void recent_append(Core *c, long long index) {
    if (c->recent_n < RECENT) {
        c->recent[(c->recent_head + c->recent_n) % RECENT] = index;
        c->recent_n++;
    } else {
        c->recent[c->recent_head] = index;
        c->recent_head = (c->recent_head + 1) % RECENT;
    }
}

static int recent_has(const Core *c, long long index) {
    for (int i = 0; i < c->recent_n; i++)
        if (c->recent[(c->recent_head + i) % RECENT] == index) return 1;
    return 0;
}

static void accept(Core *c, long long index, long long stamp, long long count) {
    double k = (double)index, s = (double)(stamp - c->origin_us);
    double lam;
    if (c->w != 0.0) {
        long long step = index - c->last_k;
        if (step < 0) step = 0;
        if (step != c->lam_step) {
            c->lam_step = step;
            c->lam = exp((double)(-step) * c->nominal_us / c->memory_us);
        }
        lam = c->lam;
    } else {
        lam = 0.0;
    }
    double w = lam * c->w + 1.0;
    double dk_old = k - c->mk, ds_old = s - c->ms;
    c->mk += dk_old / w;
    c->ms += ds_old / w;
    c->ckk = lam * c->ckk + dk_old * (k - c->mk);
    c->cks = lam * c->cks + dk_old * (s - c->ms);
    c->w = w;
    c->last_k = index;
    double slope = (c->cks + c->prior_us * PRIOR_COMOMENT) / (c->ckk + PRIOR_COMOMENT);
    double lo = c->lo_us > slope ? c->lo_us : slope; /* min(max(slope, lo), hi) */
    c->interval = c->hi_us < lo ? c->hi_us : lo;
    c->next = index + count;
    recent_append(c, index);
    c->st_samples += count;
}

static PyObject *Core_stamp_us(Core *c, PyObject *arg) {
    double index = PyFloat_AsDouble(arg);
    if (index == -1.0 && PyErr_Occurred()) return NULL;
    return PyFloat_FromDouble(stamp_at(c, index));
}

static PyObject *Core_accept(Core *c, PyObject *args) {
    PyObject *oi, *os, *on;
    long long index, stamp, count;
    if (!PyArg_ParseTuple(args, "OOO", &oi, &os, &on) || as_ll(oi, &index) || as_ll(os, &stamp) || as_ll(on, &count))
        return NULL;
    accept(c, index, stamp, count);
    Py_RETURN_NONE;
}

/* self._sync(stamp, count, Kind.RESET, deviation): the Python form's re-synchronisation. */
static PyObject *resync(Core *c, long long stamp, long long count, double deviation) {
    PyObject *s = PyLong_FromLongLong(stamp), *n = PyLong_FromLongLong(count), *d = PyFloat_FromDouble(deviation);
    PyObject *out = (s && n && d) ? PyObject_CallMethodObjArgs((PyObject *)c, s_sync, s, n, K_RESET, d, NULL) : NULL;
    Py_XDECREF(s);
    Py_XDECREF(n);
    Py_XDECREF(d);
    return out;
}

/* _PyCore.observe_deviation (count >= 1 checked by the caller). */
static PyObject *observe(Core *c, long long stamp, long long count, double deviation) {
    c->st_batches += 1;
    double T = c->interval;
    if (deviation > (double)c->max_gap_us || deviation < (double)(-c->max_back_us))
        return resync(c, stamp, count, deviation);
    long long steps = (long long)floor(deviation / T + 0.5);
    if (steps < 0) {
        long long index = c->next + steps;
        c->consecutive_late += 1;
        if (c->consecutive_late > c->max_consecutive_late) return resync(c, stamp, count, deviation);
        if (recent_has(c, index)) {
            c->st_duplicates += 1;
            return verdict(K_DUPLICATE, c->epoch, index, 0, deviation);
        }
        c->st_late += 1;
        c->st_missing = c->st_missing - count > 0 ? c->st_missing - count : 0;
        return verdict(K_LATE, c->epoch, index, 0, deviation);
    }
    c->consecutive_late = 0;
    long long index = c->next + steps;
    PyObject *kind;
    if (steps == 0) {
        kind = K_NEXT;
        double a = fabs(deviation);
        if (a > c->st_max_abs_deviation_us) c->st_max_abs_deviation_us = a;
    } else {
        kind = K_GAP;
        c->st_gaps += 1;
        c->st_missing += steps;
    }
    accept(c, index, stamp, count);
    return verdict(kind, c->epoch, index, steps, deviation);
}

static PyObject *Core_observe_deviation(Core *c, PyObject *args) {
    PyObject *os, *on;
    double deviation;
    long long stamp, count;
    if (!PyArg_ParseTuple(args, "OOd", &os, &on, &deviation) || as_ll(os, &stamp) || as_ll(on, &count))
        return NULL;
    if (count < 1) return PyErr_Format(PyExc_ValueError, "count must be >= 1, got %lld", count);
    return observe(c, stamp, count, deviation);
}

static PyObject *Core_recent_clear(Core *c, PyObject *unused) {
    (void)unused;
    c->recent_n = 0;
    c->recent_head = 0;
    Py_RETURN_NONE;
}

static void Core_dealloc(Core *c) { Py_TYPE(c)->tp_free((PyObject *)c); }

#define D(name, field) {name, T_DOUBLE, offsetof(Core, field), 0, NULL}
#define L(name, field) {name, T_LONGLONG, offsetof(Core, field), 0, NULL}
static PyMemberDef Core_members[] = {
    D("nominal_us", nominal_us), D("max_rel", max_rel), D("memory_us", memory_us),
    D("_lo_us", lo_us), D("_hi_us", hi_us), D("_interval", interval), D("_prior_us", prior_us),
    D("_w", w), D("_mk", mk), D("_ms", ms), D("_ckk", ckk), D("_cks", cks), D("_lam", lam),
    L("max_gap_us", max_gap_us), L("max_back_us", max_back_us), L("max_consecutive_late", max_consecutive_late),
    L("epoch", epoch), L("_origin_us", origin_us), L("_next", next), L("_consecutive_late", consecutive_late),
    L("_last_k", last_k), L("_lam_step", lam_step),
    L("_st_batches", st_batches), L("_st_samples", st_samples), L("_st_gaps", st_gaps),
    L("_st_missing", st_missing), L("_st_late", st_late), L("_st_duplicates", st_duplicates),
    L("_st_resets", st_resets), D("_st_max_abs_deviation_us", st_max_abs_deviation_us),
    {NULL, 0, 0, 0, NULL},
};

static PyMethodDef Core_methods[] = {
    {"stamp_us", (PyCFunction)Core_stamp_us, METH_O, "Fitted stamp of sample `index` of the current epoch (µs)."},
    {"observe_deviation", (PyCFunction)Core_observe_deviation, METH_VARARGS,
     "observe_deviation(stamp_us, count, deviation_us) -> Verdict: a synchronised counter's batch."},
    {"_accept", (PyCFunction)Core_accept, METH_VARARGS, "_accept(index, stamp, count): the fit's update."},
    {"_recent_clear", (PyCFunction)Core_recent_clear, METH_NOARGS, "Forget the recent first indices."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject CoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "companion.timing._clockfast.CounterCore",
    .tp_basicsize = sizeof(Core),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE,
    .tp_doc = "The sample counter's per-batch arithmetic (the base of counter.SampleCounter).",
    .tp_new = PyType_GenericNew,
    .tp_dealloc = (destructor)Core_dealloc,
    .tp_methods = Core_methods,
    .tp_members = Core_members,
};

/* ---------------------------------------------------------------------------------------------
 * LineCore: the base of clockmap._WindowedLine, its per-observation `add` compiled (the window's
 * best observation; a window's close appends it and calls the Python `fit`).  clockmap._PyLine is
 * the same in Python.
 */

static PyObject *s_fit = NULL, *s_append = NULL;

typedef struct {
    PyObject_HEAD
    PyObject *points; /* deque of (source, local), the closed windows' best */
    PyObject *fit;    /* ClockFit | None */
    PyObject *kind;   /* clockmap.Source */
    double detrend_rate, prior_rate, window_us, origin_source, origin_local, best_key, best_s, best_loc;
    long long min_rate_windows, win;
    char envelope, dirty, has_origin, has_best;
} Line;

/* CPython's float floor division (floatobject.c float_divmod), so a window index is the same as
 * the Python form's int(s // window_us) for every s. */
static double py_floordiv(double vx, double wx) {
    double mod = fmod(vx, wx);
    double div = (vx - mod) / wx;
    if (mod) {
        if ((wx < 0) != (mod < 0)) div -= 1.0;
    }
    double floordiv;
    if (div) {
        floordiv = floor(div);
        if (div - floordiv > 0.5) floordiv += 1.0;
    } else {
        floordiv = copysign(0.0, vx / wx);
    }
    return floordiv;
}

/* _PyLine.add; 0, or -1 with an exception set. */
static int line_add(Line *l, double source_us, double local_us, double key) {
    if (!l->has_origin) {
        l->origin_source = source_us;
        l->origin_local = local_us;
        l->has_origin = 1;
    }
    double s = source_us - l->origin_source;
    double loc = local_us - l->origin_local;
    if (l->envelope) key = loc - l->detrend_rate * s;
    long long win = (long long)py_floordiv(s, l->window_us);
    if (win != l->win) {
        if (l->has_best && win > l->win) {
            PyObject *best = Py_BuildValue("(dd)", l->best_s, l->best_loc);
            if (best == NULL) return -1;
            PyObject *r = PyObject_CallMethodObjArgs(l->points, s_append, best, NULL);
            Py_DECREF(best);
            if (r == NULL) return -1;
            Py_DECREF(r);
            l->dirty = 1;
            r = PyObject_CallMethodObjArgs((PyObject *)l, s_fit, NULL); /* once per window */
            if (r == NULL) return -1;
            Py_DECREF(r);
        } else if (l->has_best && win < l->win) {
            return 0; /* an observation for a window already closed: too old to matter */
        }
        l->win = win;
        l->best_key = INFINITY;
        l->has_best = 0;
    }
    if (key < l->best_key) {
        l->best_key = key;
        l->best_s = s;
        l->best_loc = loc;
        l->has_best = 1;
        Py_ssize_t n = PyObject_Length(l->points);
        if (n < 0) return -1;
        if (n < l->min_rate_windows) l->dirty = 1;
    }
    return 0;
}

static PyObject *Line_add(Line *l, PyObject *args) {
    double source_us, local_us, key = 0.0;
    if (!PyArg_ParseTuple(args, "dd|d", &source_us, &local_us, &key)) return NULL;
    if (line_add(l, source_us, local_us, key) < 0) return NULL;
    Py_RETURN_NONE;
}

static PyObject *Line_get_origin_source(Line *l, void *unused) {
    (void)unused;
    if (!l->has_origin) Py_RETURN_NONE;
    return PyFloat_FromDouble(l->origin_source);
}

static int Line_set_origin_source(Line *l, PyObject *v, void *unused) {
    (void)unused;
    if (v == NULL || v == Py_None) {
        l->has_origin = 0;
        return 0;
    }
    double x = PyFloat_AsDouble(v);
    if (x == -1.0 && PyErr_Occurred()) return -1;
    l->origin_source = x;
    l->has_origin = 1;
    return 0;
}

static PyObject *Line_get_best(Line *l, void *unused) {
    (void)unused;
    if (!l->has_best) Py_RETURN_NONE;
    return Py_BuildValue("(dd)", l->best_s, l->best_loc);
}

static int Line_set_best(Line *l, PyObject *v, void *unused) {
    (void)unused;
    if (v == NULL || v == Py_None) {
        l->has_best = 0;
        return 0;
    }
    if (!PyArg_ParseTuple(v, "dd", &l->best_s, &l->best_loc)) return -1;
    l->has_best = 1;
    return 0;
}

static int Line_traverse(Line *l, visitproc visit, void *arg) {
    Py_VISIT(l->points);
    Py_VISIT(l->fit);
    Py_VISIT(l->kind);
    return 0;
}

static int Line_clear(Line *l) {
    Py_CLEAR(l->points);
    Py_CLEAR(l->fit);
    Py_CLEAR(l->kind);
    return 0;
}

static void Line_dealloc(Line *l) {
    PyObject_GC_UnTrack(l);
    Line_clear(l);
    Py_TYPE(l)->tp_free((PyObject *)l);
}

#define LD(name, field) {name, T_DOUBLE, offsetof(Line, field), 0, NULL}
static PyMemberDef Line_members[] = {
    {"_points", T_OBJECT, offsetof(Line, points), 0, NULL},
    {"_fit", T_OBJECT, offsetof(Line, fit), 0, NULL},
    {"kind", T_OBJECT, offsetof(Line, kind), 0, NULL},
    LD("detrend_rate", detrend_rate), LD("prior_rate", prior_rate), LD("window_us", window_us),
    LD("origin_local", origin_local), LD("_best_key", best_key),
    {"min_rate_windows", T_LONGLONG, offsetof(Line, min_rate_windows), 0, NULL},
    {"_win", T_LONGLONG, offsetof(Line, win), 0, NULL},
    {"envelope", T_BOOL, offsetof(Line, envelope), 0, NULL},
    {"_dirty", T_BOOL, offsetof(Line, dirty), 0, NULL},
    {NULL, 0, 0, 0, NULL},
};

static PyGetSetDef Line_getset[] = {
    {"origin_source", (getter)Line_get_origin_source, (setter)Line_set_origin_source, "source µs of the origin, or None", NULL},
    {"_best", (getter)Line_get_best, (setter)Line_set_best, "the open window's best (source, local), or None", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyMethodDef Line_methods[] = {
    {"add", (PyCFunction)Line_add, METH_VARARGS, "add(source_us, local_us, key=0.0): one observation."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject LineType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "companion.timing._clockfast.LineCore",
    .tp_basicsize = sizeof(Line),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "The windowed line's per-observation step (the base of clockmap._WindowedLine).",
    .tp_new = PyType_GenericNew,
    .tp_dealloc = (destructor)Line_dealloc,
    .tp_traverse = (traverseproc)Line_traverse,
    .tp_clear = (inquiry)Line_clear,
    .tp_methods = Line_methods,
    .tp_members = Line_members,
    .tp_getset = Line_getset,
};

/* ---------------------------------------------------------------------------------------------
 * SourceCore: the base of timebase.SourceClock, its `on_batch` for the batches nearly all traffic
 * is (synchronised, not ahead of its arrival, within the counter's bounds, nothing held, the
 * arrival map's line compiled); anything else goes to the Python form (SourceClock._on_batch)
 * before any state has changed.  The same operations in the same order as the Python form.
 */

static PyObject *s_on_batch = NULL, *s_timesync = NULL, *s_arrival = NULL, *s_arrivals = NULL;
static PyObject *s_local_c_us = NULL, *s_rate = NULL, *s_source_c_us = NULL;

typedef struct {
    PyObject_HEAD
    PyObject *counter, *clock, *candidate, *ahead_run;
    double max_ahead_us;
} Source;

static int fit_ahead(PyObject *f, double newest_raw, double local, double max_ahead, int *ahead) {
    PyObject *a = PyObject_GetAttr(f, s_local_c_us), *r = PyObject_GetAttr(f, s_rate), *c = PyObject_GetAttr(f, s_source_c_us);
    int ok = a && r && c;
    if (ok) {
        double lc = PyFloat_AsDouble(a), rate = PyFloat_AsDouble(r), sc = PyFloat_AsDouble(c);
        ok = !PyErr_Occurred();
        *ahead = lc + rate * (newest_raw - sc) - local > max_ahead;
    }
    Py_XDECREF(a);
    Py_XDECREF(r);
    Py_XDECREF(c);
    return ok ? 0 : -1;
}

static PyObject *slow(Source *src, PyObject *os, PyObject *on, PyObject *olocal) {
    return PyObject_CallMethodObjArgs((PyObject *)src, s_on_batch, os, on, olocal, NULL);
}

/* Source.on_batch(stamp, count, local) with its arguments as objects. */
static PyObject *source_batch(Source *src, PyObject *os, PyObject *on, PyObject *olocal) {
    long long stamp, count;
    double local = PyFloat_AsDouble(olocal);
    if (local == -1.0 && PyErr_Occurred()) return NULL;
    if (src->counter == NULL || !PyObject_TypeCheck(src->counter, &CoreType) || src->clock == NULL
        || (src->candidate != NULL && src->candidate != Py_None)
        || (src->ahead_run != NULL && src->ahead_run != Py_None)
        || !PyLong_CheckExact(os) || !PyLong_CheckExact(on))
        return slow(src, os, on, olocal);
    Core *c = (Core *)src->counter;
    if (as_ll(os, &stamp) || as_ll(on, &count)) return NULL;
    if (c->epoch < 0 || count < 1) return slow(src, os, on, olocal);
    PyObject *ts = PyObject_GetAttr(src->clock, s_timesync);
    if (ts == NULL) return NULL;
    PyObject *arr = PyObject_GetAttr(src->clock, s_arrival);
    if (arr == NULL) {
        Py_DECREF(ts);
        return NULL;
    }
    PyObject *out = NULL;
    if (!PyObject_TypeCheck(ts, &LineType) || !PyObject_TypeCheck(arr, &LineType)) {
        out = slow(src, os, on, olocal);
        goto done;
    }
    double newest_raw = (double)stamp + (double)(count - 1) * c->interval;
    /* clock.fitted(): the TIMESYNC line's fit, else the arrival line's, as last computed. */
    PyObject *f = ((Line *)ts)->fit;
    if (f == NULL || f == Py_None) f = ((Line *)arr)->fit;
    if (f != NULL && f != Py_None) {
        int ahead;
        if (fit_ahead(f, newest_raw, local, src->max_ahead_us, &ahead) < 0) goto done;
        if (ahead) {
            out = slow(src, os, on, olocal);
            goto done;
        }
    }
    double deviation = (double)stamp - stamp_at(c, (double)c->next);
    if (deviation > (double)c->max_gap_us || deviation < (double)(-c->max_back_us)) {
        out = slow(src, os, on, olocal);
        goto done;
    }
    if (floor(deviation / c->interval + 0.5) < 0 && c->consecutive_late + 1 > c->max_consecutive_late) {
        out = slow(src, os, on, olocal); /* behind once too often: a reset */
        goto done;
    }
    PyObject *v = observe(c, stamp, count, deviation);
    if (v == NULL) goto done;
    /* clock.add_arrival(counter.stamp_us(v.index + count - 1), local) */
    long long index = PyLong_AsLongLong(PyTuple_GET_ITEM(v, 2));
    if (index == -1 && PyErr_Occurred()) {
        Py_DECREF(v);
        goto done;
    }
    PyObject *n = PyObject_GetAttr(src->clock, s_arrivals);
    long long arrivals = n ? PyLong_AsLongLong(n) : -1;
    Py_XDECREF(n);
    PyObject *n1 = (arrivals == -1 && PyErr_Occurred()) || n == NULL ? NULL : PyLong_FromLongLong(arrivals + 1);
    if (n1 == NULL || PyObject_SetAttr(src->clock, s_arrivals, n1) < 0
        || line_add((Line *)arr, stamp_at(c, (double)(index + count - 1)), local, 0.0) < 0) {
        Py_XDECREF(n1);
        Py_DECREF(v);
        goto done;
    }
    Py_DECREF(n1);
    out = v;
done:
    Py_DECREF(ts);
    Py_DECREF(arr);
    return out;
}

static PyObject *Source_on_batch(Source *src, PyObject *args) {
    PyObject *os, *on, *olocal;
    if (!PyArg_ParseTuple(args, "OOO", &os, &on, &olocal)) return NULL;
    return source_batch(src, os, on, olocal);
}

static int Source_traverse(Source *s, visitproc visit, void *arg) {
    Py_VISIT(s->counter);
    Py_VISIT(s->clock);
    Py_VISIT(s->candidate);
    Py_VISIT(s->ahead_run);
    return 0;
}

static int Source_clear(Source *s) {
    Py_CLEAR(s->counter);
    Py_CLEAR(s->clock);
    Py_CLEAR(s->candidate);
    Py_CLEAR(s->ahead_run);
    return 0;
}

static void Source_dealloc(Source *s) {
    PyObject_GC_UnTrack(s);
    Source_clear(s);
    Py_TYPE(s)->tp_free((PyObject *)s);
}

static PyMemberDef Source_members[] = {
    {"counter", T_OBJECT, offsetof(Source, counter), 0, NULL},
    {"clock", T_OBJECT, offsetof(Source, clock), 0, NULL},
    {"_candidate", T_OBJECT, offsetof(Source, candidate), 0, NULL},
    {"_ahead_run", T_OBJECT, offsetof(Source, ahead_run), 0, NULL},
    {"max_ahead_us", T_DOUBLE, offsetof(Source, max_ahead_us), 0, NULL},
    {NULL, 0, 0, 0, NULL},
};

static PyMethodDef Source_methods[] = {
    {"on_batch", (PyCFunction)Source_on_batch, METH_VARARGS,
     "on_batch(stamp_us, count, local_arrival_us) -> Verdict (SourceClock._on_batch where not the usual batch)."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject SourceType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "companion.timing._clockfast.SourceCore",
    .tp_basicsize = sizeof(Source),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "A source clock's per-batch step (the base of timebase.SourceClock).",
    .tp_new = PyType_GenericNew,
    .tp_dealloc = (destructor)Source_dealloc,
    .tp_traverse = (traverseproc)Source_traverse,
    .tp_clear = (inquiry)Source_clear,
    .tp_methods = Source_methods,
    .tp_members = Source_members,
};

/* ---------------------------------------------------------------------------------------------
 * ModelCore: the base of ingest.clocks.ClockModel, its per-message entries compiled for the usual
 * message (a gyro sample once the FC's interval is learnt, its grid time with no delay switch
 * pending, an array batch that continues the current epoch); anything else goes to the Python
 * forms (ClockModel._on_gyro, _gyro_grid_us, _array_verdict).  The same operations in the same
 * order as those (TimeBase.fc_us_to_array_index, array_span_to_fc_us, ClockModel._add_piece).
 */

static PyObject *s_on_gyro = NULL, *s_gyro_grid_us = NULL, *s_array_verdict = NULL, *s_array_delay_us = NULL;
static PyObject *s_clock = NULL, *s_fit_method = NULL, *ONE = NULL;

typedef struct {
    PyObject_HEAD
    PyObject *fc, *array, *timebase, *fc_learning, *epoch, *base_us, *delay_switch, *last_gyro_grid, *newest;
    PyObject *piece_g0, *piece_fc, *piece_slope;
    long long array_interval_us, last_gyro_fc, piece_lo, piece_hi;
} Model;

typedef struct {
    double source_c_us, local_c_us, rate;
} Fit;

static int is_none(PyObject *o) { return o == NULL || o == Py_None; }

/* A line's fit as ClockMap.fit reads it: refit when dirty.  New reference (None: no fit). */
static PyObject *line_fit(PyObject *line) {
    Line *l = (Line *)line;
    if (l->dirty) return PyObject_CallMethodObjArgs(line, s_fit_method, NULL);
    PyObject *f = l->fit ? l->fit : Py_None;
    Py_INCREF(f);
    return f;
}

/* source.clock.fit() into `out`: 1, 0 (no fit yet), -1 (error). */
static int map_fit(PyObject *source, Fit *out) {
    PyObject *clock = PyObject_GetAttr(source, s_clock);
    if (clock == NULL) return -1;
    PyObject *ts = PyObject_GetAttr(clock, s_timesync), *arr = ts ? PyObject_GetAttr(clock, s_arrival) : NULL;
    PyObject *f = NULL;
    if (arr != NULL) {
        if (PyObject_TypeCheck(ts, &LineType) && PyObject_TypeCheck(arr, &LineType)) {
            f = line_fit(ts);
            if (f == Py_None) {
                Py_DECREF(f);
                f = line_fit(arr);
            }
        } else {
            f = PyObject_CallMethodObjArgs(clock, s_fit_method, NULL);
        }
    }
    Py_XDECREF(ts);
    Py_XDECREF(arr);
    Py_DECREF(clock);
    if (f == NULL) return -1;
    if (f == Py_None) {
        Py_DECREF(f);
        return 0;
    }
    PyObject *a = PyObject_GetAttr(f, s_source_c_us), *b = PyObject_GetAttr(f, s_local_c_us), *r = PyObject_GetAttr(f, s_rate);
    int ok = a && b && r;
    if (ok) {
        out->source_c_us = PyFloat_AsDouble(a);
        out->local_c_us = PyFloat_AsDouble(b);
        out->rate = PyFloat_AsDouble(r);
        ok = !PyErr_Occurred();
    }
    Py_XDECREF(a);
    Py_XDECREF(b);
    Py_XDECREF(r);
    Py_DECREF(f);
    return ok ? 1 : -1;
}

/* The array's counter (its compiled core), or NULL (then the Python forms). */
static Core *array_core(Model *m) {
    if (m->array == NULL || !PyObject_TypeCheck(m->array, &SourceType)) return NULL;
    PyObject *c = ((Source *)m->array)->counter;
    return (c != NULL && PyObject_TypeCheck(c, &CoreType)) ? (Core *)c : NULL;
}

static int delay_us(Model *m, double *out) {
    PyObject *d = PyObject_GetAttr(m->timebase, s_array_delay_us);
    if (d == NULL) return -1;
    *out = PyFloat_AsDouble(d);
    Py_DECREF(d);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static PyObject *model_on_gyro(Model *m, PyObject *ot, PyObject *olocal) {
    if (!is_none(m->fc_learning) || m->fc == NULL || !PyObject_TypeCheck(m->fc, &SourceType))
        return PyObject_CallMethodObjArgs((PyObject *)m, s_on_gyro, ot, olocal, NULL);
    return source_batch((Source *)m->fc, ot, ONE, olocal);
}

static PyObject *Model_on_gyro(Model *m, PyObject *args) {
    PyObject *ot, *olocal;
    if (!PyArg_ParseTuple(args, "OO", &ot, &olocal)) return NULL;
    return model_on_gyro(m, ot, olocal);
}

static PyObject *Model_gyro_grid_us(Model *m, PyObject *ot) {
    if (is_none(m->base_us)) Py_RETURN_NONE;
    Core *c = array_core(m);
    if (!is_none(m->delay_switch) || c == NULL || !PyLong_CheckExact(ot) || m->timebase == NULL)
        return PyObject_CallMethodObjArgs((PyObject *)m, s_gyro_grid_us, ot, NULL);
    long long t;
    if (as_ll(ot, &t)) return NULL;
    Fit fa, ff;
    int ha = map_fit(m->array, &fa);
    if (ha < 0) return NULL;
    int hf = map_fit(m->fc, &ff);
    if (hf < 0) return NULL;
    if (!ha || !hf) Py_RETURN_NONE;
    double delay;
    if (delay_us(m, &delay) < 0) return NULL;
    double local = ff.local_c_us + ff.rate * (((double)t + delay) - ff.source_c_us);
    double stamp = fa.source_c_us + (local - fa.local_c_us) / fa.rate;
    double k = (stamp - stamp_at(c, 0.0)) / c->interval;
    long long base;
    if (as_ll(m->base_us, &base)) return NULL;
    double x = (double)base + k * (double)m->array_interval_us;
    if (!isfinite(x) || fabs(x) > 9.0e15) return PyObject_CallMethodObjArgs((PyObject *)m, s_gyro_grid_us, ot, NULL);
    long long g = (long long)rint(x); /* round(): half to even, as the FPU's default mode */
    if (!is_none(m->last_gyro_grid)) {
        long long last;
        if (as_ll(m->last_gyro_grid, &last)) return NULL;
        if (g <= last && t > m->last_gyro_fc) g = last + 1;
    }
    PyObject *out = PyLong_FromLongLong(g);
    if (out == NULL) return NULL;
    Py_INCREF(out);
    Py_XSETREF(m->last_gyro_grid, out);
    m->last_gyro_fc = t;
    return out;
}

/* ClockModel._add_piece: the grid → FC map over the batch, into the piece buffers. */
static int add_piece(Model *m, Core *c, long long g0, long long index, long long count) {
    Fit fa, ff;
    int ha = map_fit(m->array, &fa);
    if (ha < 0) return -1;
    int hf = map_fit(m->fc, &ff);
    if (hf < 0) return -1;
    if (!ha || !hf) return 0;
    double delay;
    if (delay_us(m, &delay) < 0) return -1;
    double origin = stamp_at(c, 0.0), interval = c->interval;
    double stamp = origin + (double)index * interval;
    double local = fa.local_c_us + fa.rate * (stamp - fa.source_c_us);
    double first = ff.source_c_us + (local - ff.local_c_us) / ff.rate - delay;
    stamp = origin + (double)(index + count) * interval;
    local = fa.local_c_us + fa.rate * (stamp - fa.source_c_us);
    double end = ff.source_c_us + (local - ff.local_c_us) / ff.rate - delay;
    double slope = (end - first) / (double)(count * m->array_interval_us);
    Py_buffer bg, bf, bs;
    if (PyObject_GetBuffer(m->piece_g0, &bg, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) return -1;
    if (PyObject_GetBuffer(m->piece_fc, &bf, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&bg);
        return -1;
    }
    if (PyObject_GetBuffer(m->piece_slope, &bs, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&bg);
        PyBuffer_Release(&bf);
        return -1;
    }
    const long long size = (long long)(bg.len / 8), pieces = size / 2;
    int ok = bf.len == bg.len && bs.len == bg.len && size >= 2;
    if (!ok) PyErr_SetString(PyExc_ValueError, "the piece buffers differ in size");
    if (ok) {
        long long *g = bg.buf;
        double *fcv = bf.buf, *sl = bs.buf;
        long long hi = m->piece_hi;
        if (hi == size) {
            const long long keep = pieces - 1;
            memmove(g, g + hi - keep, (size_t)keep * sizeof *g);
            memmove(fcv, fcv + hi - keep, (size_t)keep * sizeof *fcv);
            memmove(sl, sl + hi - keep, (size_t)keep * sizeof *sl);
            m->piece_lo = 0;
            hi = keep;
        }
        g[hi] = g0;
        fcv[hi] = first;
        sl[hi] = slope;
        m->piece_hi = hi = hi + 1;
        if (hi - m->piece_lo > pieces) m->piece_lo = hi - pieces;
        PyObject *newest = Py_BuildValue("(Ld)", g0 + (count - 1) * m->array_interval_us,
                                         first + (double)((count - 1) * m->array_interval_us) * slope);
        if (newest == NULL) ok = 0;
        else Py_XSETREF(m->newest, newest);
    }
    PyBuffer_Release(&bg);
    PyBuffer_Release(&bf);
    PyBuffer_Release(&bs);
    return ok ? 0 : -1;
}

static PyObject *model_on_array_batch(Model *m, PyObject *os, PyObject *on, PyObject *olocal) {
    if (m->array == NULL || !PyObject_TypeCheck(m->array, &SourceType)) {
        PyErr_SetString(PyExc_TypeError, "ClockModel.array is not a SourceClock");
        return NULL;
    }
    PyObject *v = source_batch((Source *)m->array, os, on, olocal);
    if (v == NULL) return NULL;
    PyObject *kind = PyTuple_GET_ITEM(v, 0);
    Core *c = array_core(m);
    long long epoch = PyLong_AsLongLong(PyTuple_GET_ITEM(v, 1)), my_epoch = -1, count;
    if (epoch == -1 && PyErr_Occurred()) {
        Py_DECREF(v);
        return NULL;
    }
    if (!is_none(m->epoch) && as_ll(m->epoch, &my_epoch)) {
        Py_DECREF(v);
        return NULL;
    }
    if ((kind != K_NEXT && kind != K_GAP) || is_none(m->epoch) || epoch != my_epoch || is_none(m->base_us)
        || c == NULL || m->timebase == NULL || !PyLong_CheckExact(on)) {
        PyObject *out = PyObject_CallMethodObjArgs((PyObject *)m, s_array_verdict, v, on, NULL);
        Py_DECREF(v);
        return out;
    }
    long long index = PyLong_AsLongLong(PyTuple_GET_ITEM(v, 2)), base;
    Py_DECREF(v);
    if ((index == -1 && PyErr_Occurred()) || as_ll(m->base_us, &base) || as_ll(on, &count)) return NULL;
    long long g0 = base + index * m->array_interval_us;
    if (add_piece(m, c, g0, index, count) < 0) return NULL;
    return PyLong_FromLongLong(g0);
}

static PyObject *Model_on_array_batch(Model *m, PyObject *args) {
    PyObject *os, *on, *olocal;
    if (!PyArg_ParseTuple(args, "OOO", &os, &on, &olocal)) return NULL;
    return model_on_array_batch(m, os, on, olocal);
}

static int Model_traverse(Model *m, visitproc visit, void *arg) {
    Py_VISIT(m->fc);
    Py_VISIT(m->array);
    Py_VISIT(m->timebase);
    Py_VISIT(m->fc_learning);
    Py_VISIT(m->epoch);
    Py_VISIT(m->base_us);
    Py_VISIT(m->delay_switch);
    Py_VISIT(m->last_gyro_grid);
    Py_VISIT(m->newest);
    Py_VISIT(m->piece_g0);
    Py_VISIT(m->piece_fc);
    Py_VISIT(m->piece_slope);
    return 0;
}

static int Model_clear(Model *m) {
    Py_CLEAR(m->fc);
    Py_CLEAR(m->array);
    Py_CLEAR(m->timebase);
    Py_CLEAR(m->fc_learning);
    Py_CLEAR(m->epoch);
    Py_CLEAR(m->base_us);
    Py_CLEAR(m->delay_switch);
    Py_CLEAR(m->last_gyro_grid);
    Py_CLEAR(m->newest);
    Py_CLEAR(m->piece_g0);
    Py_CLEAR(m->piece_fc);
    Py_CLEAR(m->piece_slope);
    return 0;
}

static void Model_dealloc(Model *m) {
    PyObject_GC_UnTrack(m);
    Model_clear(m);
    Py_TYPE(m)->tp_free((PyObject *)m);
}

#define MO(name, field) {name, T_OBJECT, offsetof(Model, field), 0, NULL}
#define ML(name, field) {name, T_LONGLONG, offsetof(Model, field), 0, NULL}
static PyMemberDef Model_members[] = {
    MO("fc", fc), MO("array", array), MO("timebase", timebase), MO("_fc_learning", fc_learning),
    MO("_epoch", epoch), MO("_base_us", base_us), MO("_delay_switch", delay_switch),
    MO("_last_gyro_grid", last_gyro_grid), MO("_newest", newest), MO("_piece_g0", piece_g0),
    MO("_piece_fc", piece_fc), MO("_piece_slope", piece_slope), ML("array_interval_us", array_interval_us),
    ML("_last_gyro_fc", last_gyro_fc), ML("_piece_lo", piece_lo), ML("_piece_hi", piece_hi),
    {NULL, 0, 0, 0, NULL},
};

static PyMethodDef Model_methods[] = {
    {"on_gyro", (PyCFunction)Model_on_gyro, METH_VARARGS, "on_gyro(t_fc_us, local_us) -> Verdict | None"},
    {"gyro_grid_us", (PyCFunction)Model_gyro_grid_us, METH_O, "gyro_grid_us(t_fc_us) -> int | None"},
    {"on_array_batch", (PyCFunction)Model_on_array_batch, METH_VARARGS,
     "on_array_batch(stamp_us, count, local_us) -> int | None (grid µs of the batch's first sample)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject ModelType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "companion.timing._clockfast.ModelCore",
    .tp_basicsize = sizeof(Model),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "The clock model's per-message steps (the base of ingest.clocks.ClockModel).",
    .tp_new = PyType_GenericNew,
    .tp_dealloc = (destructor)Model_dealloc,
    .tp_traverse = (traverseproc)Model_traverse,
    .tp_clear = (inquiry)Model_clear,
    .tp_methods = Model_methods,
    .tp_members = Model_members,
};

/* ---------------------------------------------------------------------------------------------
 * RouterCore: the base of ingest.inputs.InputRouter, its `route` compiled for the two streams of
 * an accelerometer board of its own (the configured gyro's HIGHRES_IMU and the board's
 * ACCEL_ARRAY, with the clock model compiled); any other message, or configuration, goes to the
 * Python form (InputRouter._route), which this does the same as, step for step.
 */

static PyObject *ImuCls = NULL, *ArrayCls = NULL, *K_IMPLAUSIBLE = NULL;
static PyObject *s_route = NULL, *s_message = NULL, *s_system_id = NULL, *s_component_id = NULL, *s_imu_id = NULL;
static PyObject *s_t_us = NULL, *s_omega = NULL, *s_accel = NULL, *s_interval = NULL, *s_channels = NULL;
static PyObject *s_count = NULL, *s_values = NULL, *MINUS_ONE = NULL;

typedef struct {
    PyObject_HEAD
    PyObject *clock, *g_t, *g_grid, *g_w, *g_f, *b_t0, *b_dt, *b_n, *b_vals, *last_gyro_s, *last_accel_s;
    PyObject *gyro_message, *accel_component;
    long long gyro_system, gyro_component, gyro_imu, accel_system, channels, n_gyro, n_accel;
    double interval_us;
    char fast;
} Router;

static int attr_ll(PyObject *o, PyObject *name, long long *out) {
    PyObject *v = PyObject_GetAttr(o, name);
    if (v == NULL) return -1;
    int r = as_ll(v, out);
    Py_DECREF(v);
    return r;
}

static int extend(PyObject *list, PyObject *seq) {
    Py_ssize_t n = PyList_GET_SIZE(list);
    return PyList_SetSlice(list, n, n, seq);
}

/* 1: routed (or ignored, as the Python form would), 0: not the usual message (the Python form's),
 * -1: error. */
static int route_fast(Router *r, PyObject *item, PyObject *now_s, long long arrival) {
    Model *m = (Model *)r->clock;
    PyObject *tp = (PyObject *)Py_TYPE(item);
    if (tp == ImuCls) {
        PyObject *msg = PyObject_GetAttr(item, s_message);
        if (msg == NULL) return -1;
        int same = PyUnicode_Check(msg) && PyUnicode_Compare(msg, r->gyro_message) == 0;
        Py_DECREF(msg);
        if (PyErr_Occurred()) return -1;
        long long sys, comp, imu;
        if (attr_ll(item, s_system_id, &sys) || attr_ll(item, s_component_id, &comp) || attr_ll(item, s_imu_id, &imu))
            return -1;
        if (!same || sys != r->gyro_system || comp != r->gyro_component || imu != r->gyro_imu)
            return 1; /* not the gyro; with a board of its own nothing else takes IMU messages */
        PyObject *t = PyObject_GetAttr(item, s_t_us);
        if (t == NULL) return -1;
        PyObject *local = PyFloat_FromDouble((double)arrival);
        PyObject *v = local ? model_on_gyro(m, t, local) : NULL;
        Py_XDECREF(local);
        if (v == NULL) {
            Py_DECREF(t);
            return -1;
        }
        int refused = v != Py_None && PyTuple_Check(v) && PyTuple_GET_ITEM(v, 0) == K_IMPLAUSIBLE;
        Py_DECREF(v);
        if (refused) {
            Py_DECREF(t);
            return 1; /* a stamp the FC's clock model refuses (counted there) */
        }
        PyObject *g = Model_gyro_grid_us(m, t);
        if (g == NULL) {
            Py_DECREF(t);
            return -1;
        }
        PyObject *w = PyObject_GetAttr(item, s_omega), *f = w ? PyObject_GetAttr(item, s_accel) : NULL;
        int bad = f == NULL || PyList_Append(r->g_grid, g == Py_None ? MINUS_ONE : g) < 0
                  || PyList_Append(r->g_t, t) < 0 || extend(r->g_w, w) < 0 || extend(r->g_f, f) < 0;
        Py_DECREF(g);
        Py_DECREF(t);
        Py_XDECREF(w);
        Py_XDECREF(f);
        if (bad) return -1;
        r->n_gyro += 1;
        Py_INCREF(now_s);
        Py_XSETREF(r->last_gyro_s, now_s);
        return 1;
    }
    if (tp == ArrayCls) {
        long long sys, comp, channels;
        if (attr_ll(item, s_system_id, &sys) || attr_ll(item, s_component_id, &comp)) return -1;
        if (sys != r->accel_system) return 1;
        if (!is_none(r->accel_component)) {
            long long want;
            if (as_ll(r->accel_component, &want)) return -1;
            if (comp != want) return 1;
        }
        PyObject *oi = PyObject_GetAttr(item, s_interval);
        if (oi == NULL) return -1;
        double interval = PyFloat_AsDouble(oi);
        Py_DECREF(oi);
        if (interval == -1.0 && PyErr_Occurred()) return -1;
        if (attr_ll(item, s_channels, &channels)) return -1;
        if (channels != r->channels || fabs(interval - r->interval_us) > 0.5) return 0; /* refused: said there */
        PyObject *t = PyObject_GetAttr(item, s_t_us), *n = t ? PyObject_GetAttr(item, s_count) : NULL;
        PyObject *local = n ? PyFloat_FromDouble((double)arrival) : NULL;
        PyObject *g0 = local ? model_on_array_batch(m, t, n, local) : NULL;
        Py_XDECREF(t);
        Py_XDECREF(local);
        if (g0 == NULL) {
            Py_XDECREF(n);
            return -1;
        }
        if (g0 == Py_None) {
            Py_DECREF(g0);
            Py_DECREF(n);
            return 1; /* a duplicate, an implausible stamp, or before the clocks are mapped */
        }
        PyObject *dt = PyLong_FromLongLong(m->array_interval_us), *vals = PyObject_GetAttr(item, s_values);
        int bad = dt == NULL || vals == NULL || PyList_Append(r->b_t0, g0) < 0 || PyList_Append(r->b_dt, dt) < 0
                  || PyList_Append(r->b_n, n) < 0 || extend(r->b_vals, vals) < 0;
        Py_DECREF(g0);
        Py_DECREF(n);
        Py_XDECREF(dt);
        Py_XDECREF(vals);
        if (bad) return -1;
        r->n_accel += 1;
        Py_INCREF(now_s);
        Py_XSETREF(r->last_accel_s, now_s);
        return 1;
    }
    return 0;
}

static PyObject *Router_route(Router *r, PyObject *args, PyObject *kwargs) {
    static char *kw[] = {"item", "now_s", "arrival_us", NULL};
    PyObject *item, *now_s, *arrival = Py_None;
    if (!PyArg_ParseTupleAndKeywords(args, kwargs, "OO|O", kw, &item, &now_s, &arrival)) return NULL;
    if (r->fast && r->clock != NULL && PyObject_TypeCheck(r->clock, &ModelType) && PyLong_CheckExact(arrival)
        && PyFloat_CheckExact(now_s) && r->g_t && r->g_grid && r->g_w && r->g_f && r->b_t0 && r->b_dt && r->b_n
        && r->b_vals && PyList_CheckExact(r->g_t) && PyList_CheckExact(r->g_grid) && PyList_CheckExact(r->g_w)
        && PyList_CheckExact(r->g_f) && PyList_CheckExact(r->b_t0) && PyList_CheckExact(r->b_dt)
        && PyList_CheckExact(r->b_n) && PyList_CheckExact(r->b_vals) && r->gyro_message) {
        long long a;
        if (as_ll(arrival, &a)) return NULL;
        int done = route_fast(r, item, now_s, a);
        if (done < 0) return NULL;
        if (done) Py_RETURN_NONE;
    }
    return PyObject_CallMethodObjArgs((PyObject *)r, s_route, item, now_s, arrival, NULL);
}

/* Router_arrays: _PyRouter._arrays (ingest/inputs.py), the lists routed since the last collect as
 * arrays.  Anything but the usual content (an item not an exact int or float, a list not a whole
 * number of rows) gives None: the Python form then takes it (and raises what numpy raises). */

static PyObject *new_array(PyObject *empty, PyObject *dtype, Py_ssize_t rows, Py_ssize_t cols, Py_buffer *view) {
    PyObject *shape = cols ? Py_BuildValue("(nn)", rows, cols) : Py_BuildValue("(n)", rows);
    if (shape == NULL) return NULL;
    PyObject *arr = dtype ? PyObject_CallFunctionObjArgs(empty, shape, dtype, NULL) : PyObject_CallOneArg(empty, shape);
    Py_DECREF(shape);
    if (arr == NULL) return NULL;
    if (PyObject_GetBuffer(arr, view, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
        Py_DECREF(arr);
        return NULL;
    }
    if ((size_t)view->len != (size_t)rows * (size_t)(cols ? cols : 1) * 8) {
        PyBuffer_Release(view);
        Py_DECREF(arr);
        PyErr_SetString(PyExc_TypeError, "empty() must give 8-byte items");
        return NULL;
    }
    return arr;
}

static int all_exact(PyObject *list, int floats) {
    Py_ssize_t n = PyList_GET_SIZE(list);
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *v = PyList_GET_ITEM(list, i);
        if (floats ? !PyFloat_CheckExact(v) : !PyLong_CheckExact(v)) return 0;
    }
    return 1;
}

/* A list of exact floats (all_exact) as rows of `cols`; NULL on error. */
static PyObject *float_rows(PyObject *empty, PyObject *list, Py_ssize_t cols) {
    Py_buffer view;
    Py_ssize_t n = PyList_GET_SIZE(list);
    PyObject *arr = new_array(empty, NULL, n / cols, cols, &view);
    if (arr == NULL) return NULL;
    double *out = view.buf;
    for (Py_ssize_t i = 0; i < n; i++) out[i] = PyFloat_AS_DOUBLE(PyList_GET_ITEM(list, i));
    PyBuffer_Release(&view);
    return arr;
}

/* A list of exact ints (all_exact) as int64; NULL on error (OverflowError beyond int64, as numpy's). */
static PyObject *int_vector(PyObject *empty, PyObject *int64, PyObject *list) {
    Py_buffer view;
    Py_ssize_t n = PyList_GET_SIZE(list);
    PyObject *arr = new_array(empty, int64, n, 0, &view);
    if (arr == NULL) return NULL;
    long long *out = view.buf;
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyLong_AsLongLong(PyList_GET_ITEM(list, i));
        if (out[i] == -1 && PyErr_Occurred()) {
            PyBuffer_Release(&view);
            Py_DECREF(arr);
            return NULL;
        }
    }
    PyBuffer_Release(&view);
    return arr;
}

static PyObject *Router_arrays(Router *r, PyObject *args) {
    PyObject *empty, *int64;
    if (!PyArg_ParseTuple(args, "OO", &empty, &int64)) return NULL;
    PyObject *lists[] = {r->g_t, r->g_grid, r->g_w, r->g_f, r->b_t0, r->b_dt, r->b_n, r->b_vals};
    for (size_t i = 0; i < sizeof lists / sizeof lists[0]; i++)
        if (lists[i] == NULL || !PyList_CheckExact(lists[i])) Py_RETURN_NONE;
    Py_ssize_t m = (Py_ssize_t)r->channels, nb = PyList_GET_SIZE(r->b_n);
    if (m < 1 || PyList_GET_SIZE(r->g_w) % 3 || PyList_GET_SIZE(r->g_f) % 3 || PyList_GET_SIZE(r->b_vals) % m
        || !all_exact(r->g_t, 0) || !all_exact(r->g_grid, 0) || !all_exact(r->b_t0, 0) || !all_exact(r->b_dt, 0)
        || !all_exact(r->b_n, 0) || !all_exact(r->g_w, 1) || !all_exact(r->g_f, 1) || !all_exact(r->b_vals, 1))
        Py_RETURN_NONE;
    /* The usual case: consecutive batches of one interval (else None for the times: the Python
     * form's _batch_times). */
    long long total = 0, t0 = 0, dt = 0, prev_t = 0, prev_n = 0, prev_d = 0;
    int consecutive = 1;
    for (Py_ssize_t i = 0; i < nb; i++) {
        long long n = PyLong_AsLongLong(PyList_GET_ITEM(r->b_n, i));
        long long ti = PyLong_AsLongLong(PyList_GET_ITEM(r->b_t0, i));
        long long di = PyLong_AsLongLong(PyList_GET_ITEM(r->b_dt, i));
        if (PyErr_Occurred()) {
            PyErr_Clear();
            Py_RETURN_NONE; /* beyond int64: the Python form's */
        }
        if (i == 0) {
            t0 = ti;
            dt = di;
        } else if (prev_d != dt || ti != prev_t + prev_n * prev_d) {
            consecutive = 0; /* the Python form's test, batch i-1 against batch i */
        }
        prev_t = ti;
        prev_n = n;
        prev_d = di;
        total += n;
    }
    PyObject *g_t = int_vector(empty, int64, r->g_t);
    PyObject *grid = g_t ? int_vector(empty, int64, r->g_grid) : NULL;
    PyObject *g_w = grid ? float_rows(empty, r->g_w, 3) : NULL;
    PyObject *g_f = g_w ? float_rows(empty, r->g_f, 3) : NULL;
    PyObject *a = g_f ? float_rows(empty, r->b_vals, m) : NULL;
    PyObject *a_t = NULL;
    if (a != NULL && consecutive && nb > 0) {
        Py_buffer view;
        a_t = new_array(empty, int64, (Py_ssize_t)total, 0, &view);
        if (a_t != NULL) {
            long long *out = view.buf;
            for (long long j = 0; j < total; j++) out[j] = t0 + dt * j;
            PyBuffer_Release(&view);
        }
    } else if (a != NULL && nb == 0) {
        Py_buffer view;
        a_t = new_array(empty, int64, 0, 0, &view);
        if (a_t != NULL) PyBuffer_Release(&view);
    } else if (a != NULL) {
        Py_INCREF(Py_None);
        a_t = Py_None;
    }
    PyObject *out = a_t ? PyTuple_Pack(6, g_t, g_w, g_f, a_t, a, grid) : NULL;
    Py_XDECREF(g_t);
    Py_XDECREF(grid);
    Py_XDECREF(g_w);
    Py_XDECREF(g_f);
    Py_XDECREF(a);
    Py_XDECREF(a_t);
    return out;
}

static int Router_traverse(Router *r, visitproc visit, void *arg) {
    Py_VISIT(r->clock);
    Py_VISIT(r->g_t);
    Py_VISIT(r->g_grid);
    Py_VISIT(r->g_w);
    Py_VISIT(r->g_f);
    Py_VISIT(r->b_t0);
    Py_VISIT(r->b_dt);
    Py_VISIT(r->b_n);
    Py_VISIT(r->b_vals);
    Py_VISIT(r->last_gyro_s);
    Py_VISIT(r->last_accel_s);
    Py_VISIT(r->gyro_message);
    Py_VISIT(r->accel_component);
    return 0;
}

static int Router_clear(Router *r) {
    Py_CLEAR(r->clock);
    Py_CLEAR(r->g_t);
    Py_CLEAR(r->g_grid);
    Py_CLEAR(r->g_w);
    Py_CLEAR(r->g_f);
    Py_CLEAR(r->b_t0);
    Py_CLEAR(r->b_dt);
    Py_CLEAR(r->b_n);
    Py_CLEAR(r->b_vals);
    Py_CLEAR(r->last_gyro_s);
    Py_CLEAR(r->last_accel_s);
    Py_CLEAR(r->gyro_message);
    Py_CLEAR(r->accel_component);
    return 0;
}

static void Router_dealloc(Router *r) {
    PyObject_GC_UnTrack(r);
    Router_clear(r);
    Py_TYPE(r)->tp_free((PyObject *)r);
}

#define RO(name, field) {name, T_OBJECT, offsetof(Router, field), 0, NULL}
#define RL(name, field) {name, T_LONGLONG, offsetof(Router, field), 0, NULL}
static PyMemberDef Router_members[] = {
    RO("clock", clock), RO("_g_t", g_t), RO("_g_grid", g_grid), RO("_g_w", g_w), RO("_g_f", g_f),
    RO("_b_t0", b_t0), RO("_b_dt", b_dt), RO("_b_n", b_n), RO("_b_vals", b_vals), RO("last_gyro_s", last_gyro_s),
    RO("last_accel_s", last_accel_s), RO("_gyro_message", gyro_message), RO("_accel_component", accel_component),
    RL("_gyro_system", gyro_system), RL("_gyro_component", gyro_component), RL("_gyro_imu", gyro_imu),
    RL("_accel_system", accel_system), RL("channels", channels), RL("_n_gyro", n_gyro), RL("_n_accel", n_accel),
    {"interval_us", T_DOUBLE, offsetof(Router, interval_us), 0, NULL},
    {"_fast", T_BOOL, offsetof(Router, fast), 0, NULL},
    {NULL, 0, 0, 0, NULL},
};

static PyMethodDef Router_methods[] = {
    {"route", (PyCFunction)(void (*)(void))Router_route, METH_VARARGS | METH_KEYWORDS,
     "route(item, now_s, arrival_us=None): file one decoded message under its stream (or ignore it)."},
    {"_arrays", (PyCFunction)(void (*)(void))Router_arrays, METH_VARARGS,
     "_arrays(empty, int64) -> (gyro_t, gyro, fc_accel, accel_t | None, accel, grid_t) | None: what was routed "
     "since the last collect, as arrays made by empty(); None: the Python form's (ingest.inputs._PyRouter)."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject RouterType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "companion.timing._clockfast.RouterCore",
    .tp_basicsize = sizeof(Router),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "The input router's per-message step (the base of ingest.inputs.InputRouter).",
    .tp_new = PyType_GenericNew,
    .tp_dealloc = (destructor)Router_dealloc,
    .tp_traverse = (traverseproc)Router_traverse,
    .tp_clear = (inquiry)Router_clear,
    .tp_methods = Router_methods,
    .tp_members = Router_members,
};

static PyObject *bind_router(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *imu, *array;
    if (!PyArg_ParseTuple(args, "OO", &imu, &array)) return NULL;
    if (!PyType_Check(imu) || !PyType_Check(array)) return PyErr_Format(PyExc_TypeError, "two classes");
    Py_INCREF(imu);
    Py_XSETREF(ImuCls, imu);
    Py_INCREF(array);
    Py_XSETREF(ArrayCls, array);
    Py_RETURN_NONE;
}

static PyObject *bind(PyObject *self, PyObject *args) {
    PyObject *kind, *verdict_cls;
    if (!PyArg_ParseTuple(args, "OO", &kind, &verdict_cls)) return NULL;
    if (!PyType_Check(verdict_cls) || !PyType_IsSubtype((PyTypeObject *)verdict_cls, &PyTuple_Type))
        return PyErr_Format(PyExc_TypeError, "Verdict must be a tuple type");
    PyObject **slots[] = {&K_NEXT, &K_GAP, &K_LATE, &K_DUPLICATE, &K_RESET, &K_IMPLAUSIBLE};
    const char *names[] = {"NEXT", "GAP", "LATE", "DUPLICATE", "RESET", "IMPLAUSIBLE"};
    for (int i = 0; i < 6; i++) {
        PyObject *member = PyObject_GetAttrString(kind, names[i]);
        if (member == NULL) return NULL;
        Py_XSETREF(*slots[i], member);
    }
    Py_INCREF(verdict_cls);
    Py_XSETREF(Verdict, verdict_cls);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"bind", bind, METH_VARARGS, "bind(Kind, Verdict): the counter's verdict types."},
    {"bind_router", bind_router, METH_VARARGS, "bind_router(ImuSample, AccelArrayFlat): the routed message types."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_clockfast", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__clockfast(void) {
    PyObject **names[] = {&s_sync, &s_fit, &s_append, &s_on_batch, &s_timesync, &s_arrival, &s_arrivals,
                          &s_local_c_us, &s_rate, &s_source_c_us, &s_on_gyro, &s_gyro_grid_us, &s_array_verdict,
                          &s_array_delay_us, &s_clock, &s_fit_method, &s_route, &s_message, &s_system_id,
                          &s_component_id, &s_imu_id, &s_t_us, &s_omega, &s_accel, &s_interval, &s_channels,
                          &s_count, &s_values};
    const char *text[] = {"_sync", "fit", "append", "_on_batch", "_timesync", "_arrival", "arrivals",
                          "local_c_us", "rate", "source_c_us", "_on_gyro", "_gyro_grid_us", "_array_verdict",
                          "array_delay_us", "clock", "fit", "_route", "message", "system_id", "component_id",
                          "imu_id", "t_us", "omega_b_rad_s", "accel_b_m_s2", "sample_interval_us", "channels",
                          "count", "values_m_s2"};
    for (size_t i = 0; i < sizeof names / sizeof names[0]; i++)
        if ((*names[i] = PyUnicode_InternFromString(text[i])) == NULL) return NULL;
    if ((ONE = PyLong_FromLong(1)) == NULL || (MINUS_ONE = PyLong_FromLong(-1)) == NULL) return NULL;
    PyTypeObject *types[] = {&CoreType, &LineType, &SourceType, &ModelType, &RouterType};
    const char *type_names[] = {"CounterCore", "LineCore", "SourceCore", "ModelCore", "RouterCore"};
    for (int i = 0; i < 5; i++)
        if (PyType_Ready(types[i]) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    for (int i = 0; i < 5; i++) {
        Py_INCREF(types[i]);
        if (PyModule_AddObject(m, type_names[i], (PyObject *)types[i]) < 0) {
            Py_DECREF(types[i]);
            Py_DECREF(m);
            return NULL;
        }
    }
    return m;
}
