/* The receive path's two per-datagram steps, compiled (used by companion/mavlink/link.py and
 * companion/mavlink/messages.py, each with its Python form beside it).
 *
 * recv_batch: every datagram waiting on a UDP socket, up to a bound, in one recvmmsg(2) call,
 * each with its sender's address and its kernel receive stamp (SO_TIMESTAMPNS, CLOCK_REALTIME
 * ns).  It replaces one socket.recvmsg per datagram: at 1,500 datagrams a second that call and
 * its ancillary-data parsing were about a tenth of the service's CPU (1.03 of 9.65 s, thread
 * time measured around them in a 40 s live run).
 *
 * decode_frame: messages.decode_frame_py (the two high-rate streams, HIGHRES_IMU and
 * ACCEL_ARRAY, straight from an unsigned MAVLink 2 frame) in C: the same checks, the same values,
 * the same objects (the frozen dataclasses of companion.mavlink.messages, given to configure()).
 * route_frames: the link's loop over the datagrams a batch queued, decoding each hot frame and
 * handing its sample straight to the router (no Arrived tuple, no list, no Python step between).
 *
 * The wire layouts are those of our dialect; messages.py checks them against the generated code
 * before it uses this, and tests/test_frames.py compares both decoders frame by frame.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <netinet/in.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#define MAX_BATCH 64
#define MAX_DATAGRAM 65535

/* One buffer per datagram of a batch: the kernel writes only what arrives (a MAVLink datagram
 * is a few hundred bytes), so the 4 MiB are address space, not memory. */
static unsigned char rx_buffers[MAX_BATCH][MAX_DATAGRAM];
static union {
    char bytes[CMSG_SPACE(sizeof(struct timespec))];
    struct cmsghdr align;
} rx_control[MAX_BATCH];

/* ------------------------------------------------------------------------------------------ */
/* recv_batch */

static PyObject *address_of(const struct sockaddr_storage *sa, socklen_t len) {
    char host[INET6_ADDRSTRLEN];
    if (len >= (socklen_t)sizeof(struct sockaddr_in) && sa->ss_family == AF_INET) {
        const struct sockaddr_in *a = (const struct sockaddr_in *)sa;
        if (!inet_ntop(AF_INET, &a->sin_addr, host, sizeof host)) return PyErr_SetFromErrno(PyExc_OSError);
        return Py_BuildValue("(si)", host, (int)ntohs(a->sin_port));
    }
    if (len >= (socklen_t)sizeof(struct sockaddr_in6) && sa->ss_family == AF_INET6) {
        const struct sockaddr_in6 *a = (const struct sockaddr_in6 *)sa;
        if (!inet_ntop(AF_INET6, &a->sin6_addr, host, sizeof host)) return PyErr_SetFromErrno(PyExc_OSError);
        return Py_BuildValue("(siIk)", host, (int)ntohs(a->sin6_port), (unsigned int)ntohl(a->sin6_flowinfo),
                             (unsigned long)a->sin6_scope_id);
    }
    Py_RETURN_NONE;
}

static PyObject *recv_batch(PyObject *self, PyObject *args) {
    int fd, max_count;
    if (!PyArg_ParseTuple(args, "ii", &fd, &max_count)) return NULL;
    if (max_count < 1) {
        PyErr_Format(PyExc_ValueError, "max_count must be >= 1, got %d", max_count);
        return NULL;
    }
    unsigned int vlen = max_count < MAX_BATCH ? (unsigned int)max_count : MAX_BATCH;
    struct mmsghdr msgs[MAX_BATCH];
    struct iovec iov[MAX_BATCH];
    struct sockaddr_storage addrs[MAX_BATCH];
    memset(msgs, 0, sizeof(struct mmsghdr) * vlen);
    for (unsigned int i = 0; i < vlen; i++) {
        iov[i].iov_base = rx_buffers[i];
        iov[i].iov_len = MAX_DATAGRAM;
        msgs[i].msg_hdr.msg_iov = &iov[i];
        msgs[i].msg_hdr.msg_iovlen = 1;
        msgs[i].msg_hdr.msg_name = &addrs[i];
        msgs[i].msg_hdr.msg_namelen = sizeof addrs[i];
        msgs[i].msg_hdr.msg_control = rx_control[i].bytes;
        msgs[i].msg_hdr.msg_controllen = sizeof rx_control[i].bytes;
    }
    int n = recvmmsg(fd, msgs, vlen, MSG_DONTWAIT, NULL);
    if (n < 0) {
        /* Nothing waiting, or the ICMP "port unreachable" of an earlier send (socket.recvmsg
         * raises ConnectionRefusedError for it; the link treats both as no datagram). */
        if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR || errno == ECONNREFUSED)
            return PyList_New(0);
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    PyObject *out = PyList_New(n);
    if (!out) return NULL;
    PyObject *last_addr = NULL;  /* consecutive datagrams from one sender share the tuple */
    struct sockaddr_storage last_sa;
    socklen_t last_len = 0;
    for (int i = 0; i < n; i++) {
        struct msghdr *h = &msgs[i].msg_hdr;
        long long stamp_ns = -1;
        for (struct cmsghdr *c = CMSG_FIRSTHDR(h); c != NULL; c = CMSG_NXTHDR(h, c)) {
            if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SO_TIMESTAMPNS
                    && c->cmsg_len >= CMSG_LEN(sizeof(struct timespec))) {
                struct timespec ts;
                memcpy(&ts, CMSG_DATA(c), sizeof ts);
                stamp_ns = (long long)ts.tv_sec * 1000000000LL + (long long)ts.tv_nsec;
            }
        }
        PyObject *addr;
        if (last_addr != NULL && h->msg_namelen == last_len && memcmp(&addrs[i], &last_sa, last_len) == 0) {
            addr = last_addr;
            Py_INCREF(addr);
        } else {
            addr = address_of(&addrs[i], h->msg_namelen);
            if (!addr) goto fail;
            Py_XDECREF(last_addr);
            last_addr = addr;
            Py_INCREF(last_addr);
            memcpy(&last_sa, &addrs[i], h->msg_namelen < sizeof last_sa ? h->msg_namelen : sizeof last_sa);
            last_len = h->msg_namelen;
        }
        size_t len = msgs[i].msg_len < MAX_DATAGRAM ? msgs[i].msg_len : MAX_DATAGRAM;
        PyObject *item = Py_BuildValue("(y#NL)", (const char *)rx_buffers[i], (Py_ssize_t)len, addr, stamp_ns);
        if (!item) goto fail;
        PyList_SET_ITEM(out, i, item);
    }
    Py_XDECREF(last_addr);
    return out;
fail:
    Py_XDECREF(last_addr);
    Py_DECREF(out);
    return NULL;
}

/* ------------------------------------------------------------------------------------------ */
/* decode_frame */

#define HEADER_LEN_V2 10
#define MAGIC_V2 0xFD
#define IMU_PAYLOAD 63   /* <QfffffffffffffHB */
#define ARRAY_PAYLOAD 252 /* <Q60fHBB */
#define ARRAY_CAPACITY 60

static struct {
    int ready;
    PyObject *imu_cls, *array_cls, *highres_name;
    PyObject *nan_vector; /* messages' (nan, nan, nan), math.nan itself: samples compare equal as there */
    unsigned long imu_id, array_id;
    unsigned char imu_extra, array_extra;
    unsigned long long time_limit;
    int max_channels;
    unsigned int accel_mask;
} cfg;

static PyObject *s_t_us, *s_system_id, *s_component_id, *s_imu_id, *s_omega, *s_accel, *s_message,
    *s_accel_valid, *s_interval, *s_channels, *s_count, *s_values;

static uint16_t crc_x25(const unsigned char *p, size_t n, unsigned char extra) {
    uint16_t crc = 0xFFFF;
    for (size_t i = 0; i <= n; i++) {
        uint8_t tmp = (uint8_t)((i < n ? p[i] : extra) ^ (uint8_t)(crc & 0xFF));
        tmp ^= (uint8_t)(tmp << 4);
        crc = (uint16_t)((crc >> 8) ^ ((uint16_t)tmp << 8) ^ ((uint16_t)tmp << 3) ^ (tmp >> 4));
    }
    return crc;
}

static uint64_t le_u64(const unsigned char *p) {
    uint64_t v = 0;
    for (int i = 7; i >= 0; i--) v = (v << 8) | p[i];
    return v;
}

static double le_f32(const unsigned char *p) {
    uint32_t u = (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
    float f;
    memcpy(&f, &u, sizeof f);
    return (double)f;
}

/* obj.name = value on a frozen slotted dataclass: object.__setattr__, as its own __init__ does.
 * Steals the reference to value. */
static int set_field(PyObject *obj, PyObject *name, PyObject *value) {
    if (!value) return -1;
    int rc = PyObject_GenericSetAttr(obj, name, value);
    Py_DECREF(value);
    return rc;
}

static PyObject *new_instance(PyObject *cls) {
    PyTypeObject *t = (PyTypeObject *)cls;
    return t->tp_alloc(t, 0);
}

static PyObject *vector3(double x, double y, double z) {
    return Py_BuildValue("(ddd)", x, y, z);
}

static PyObject *decode_imu(const unsigned char *frame, const unsigned char *pl) {
    uint64_t t = le_u64(pl);
    double acc[3], gyro[3];
    for (int k = 0; k < 3; k++) {
        acc[k] = le_f32(pl + 8 + 4 * k);
        gyro[k] = le_f32(pl + 20 + 4 * k);
    }
    unsigned int fields_updated = (unsigned int)pl[60] | ((unsigned int)pl[61] << 8);
    unsigned int imu_id = pl[62];
    if (t >= cfg.time_limit || !isfinite(gyro[0]) || !isfinite(gyro[1]) || !isfinite(gyro[2])) Py_RETURN_NONE;
    int valid = (fields_updated & cfg.accel_mask) == cfg.accel_mask
        && isfinite(acc[0]) && isfinite(acc[1]) && isfinite(acc[2]);
    PyObject *obj = new_instance(cfg.imu_cls);
    if (!obj) return NULL;
    Py_INCREF(cfg.highres_name);
    if (set_field(obj, s_t_us, PyLong_FromUnsignedLongLong(t))
        || set_field(obj, s_system_id, PyLong_FromLong(frame[5]))
        || set_field(obj, s_component_id, PyLong_FromLong(frame[6]))
        || set_field(obj, s_imu_id, PyLong_FromLong((long)imu_id))
        || set_field(obj, s_omega, vector3(gyro[0], gyro[1], gyro[2]))
        || set_field(obj, s_accel, valid ? vector3(acc[0], acc[1], acc[2]) : (Py_INCREF(cfg.nan_vector), cfg.nan_vector))
        || set_field(obj, s_message, cfg.highres_name)
        || set_field(obj, s_accel_valid, PyBool_FromLong(valid))) {
        Py_DECREF(obj);
        return NULL;
    }
    return obj;
}

static PyObject *decode_array(const unsigned char *frame, const unsigned char *pl) {
    uint64_t t = le_u64(pl);
    unsigned int interval = (unsigned int)pl[248] | ((unsigned int)pl[249] << 8);
    int channels = pl[250], count = pl[251];
    if (t >= cfg.time_limit || !(channels >= 1 && channels <= cfg.max_channels && count >= 1
                                 && channels * count <= ARRAY_CAPACITY))
        Py_RETURN_NONE;
    int n = channels * count;
    PyObject *values = PyList_New(n);
    if (!values) return NULL;
    for (int i = 0; i < n; i++) {
        PyObject *v = PyFloat_FromDouble(le_f32(pl + 8 + 4 * i));
        if (!v) {
            Py_DECREF(values);
            return NULL;
        }
        PyList_SET_ITEM(values, i, v);
    }
    PyObject *obj = new_instance(cfg.array_cls);
    if (!obj) {
        Py_DECREF(values);
        return NULL;
    }
    if (set_field(obj, s_t_us, PyLong_FromUnsignedLongLong(t))
        || set_field(obj, s_interval, PyLong_FromLong((long)interval))
        || set_field(obj, s_system_id, PyLong_FromLong(frame[5]))
        || set_field(obj, s_component_id, PyLong_FromLong(frame[6]))
        || set_field(obj, s_channels, PyLong_FromLong(channels))
        || set_field(obj, s_count, PyLong_FromLong(count))
        || set_field(obj, s_values, values)) {
        Py_DECREF(obj);
        return NULL;
    }
    return obj;
}

static PyObject *decode_frame(PyObject *self, PyObject *arg) {
    if (!cfg.ready) {
        PyErr_SetString(PyExc_RuntimeError, "_fastrx.configure() has not been called");
        return NULL;
    }
    Py_buffer view;
    if (PyObject_GetBuffer(arg, &view, PyBUF_SIMPLE) < 0) return NULL;
    const unsigned char *frame = view.buf;
    Py_ssize_t n = view.len;
    PyObject *result = NULL;
    if (n < HEADER_LEN_V2 + 2 || frame[0] != MAGIC_V2 || frame[2] != 0 || frame[1] + HEADER_LEN_V2 + 2 != n) {
        result = Py_None;
        Py_INCREF(result);
        goto done;
    }
    unsigned long msg_id = (unsigned long)frame[7] | ((unsigned long)frame[8] << 8) | ((unsigned long)frame[9] << 16);
    int is_imu = msg_id == cfg.imu_id, is_array = msg_id == cfg.array_id;
    if (!is_imu && !is_array) {
        result = Py_None;
        Py_INCREF(result);
        goto done;
    }
    uint16_t crc = crc_x25(frame + 1, (size_t)n - 3, is_imu ? cfg.imu_extra : cfg.array_extra);
    if (crc != (uint16_t)(frame[n - 2] | (frame[n - 1] << 8))) {
        result = Py_None;
        Py_INCREF(result);
        goto done;
    }
    /* MAVLink 2 drops a payload's trailing zeros; the receiver puts them back (a longer
     * payload than the message's is cut to it, as pymavlink does). */
    unsigned char payload[ARRAY_PAYLOAD];
    size_t size = is_imu ? IMU_PAYLOAD : ARRAY_PAYLOAD;
    size_t have = (size_t)frame[1] < size ? (size_t)frame[1] : size;
    memset(payload, 0, sizeof payload);
    memcpy(payload, frame + HEADER_LEN_V2, have);
    result = is_imu ? decode_imu(frame, payload) : decode_array(frame, payload);
done:
    PyBuffer_Release(&view);
    return result;
}

/* ------------------------------------------------------------------------------------------ */
/* route_frames: Link._take_frames's loop (link.py, its Python form beside it) */

static PyObject *route_frames(PyObject *self, PyObject *args) {
    PyObject *queue, *route, *now_s, *link_time_us;
    Py_ssize_t limit;
    long long now_us, wall_minus_link_us, link_bits, max_age_us;
    if (!PyArg_ParseTuple(args, "O!OOnLLLLO", &PyList_Type, &queue, &route, &now_s, &limit, &now_us,
                          &wall_minus_link_us, &link_bits, &max_age_us, &link_time_us))
        return NULL;
    Py_ssize_t routed = 0;
    int stopped = 0;
    while (routed < limit) {
        Py_ssize_t n = PyList_GET_SIZE(queue);
        if (n == 0) break;
        PyObject *item = PyList_GET_ITEM(queue, n - 1);
        if (!PyTuple_Check(item) || PyTuple_GET_SIZE(item) != 3) {
            PyErr_SetString(PyExc_TypeError, "route_frames: queue items must be (data, address, stamp_ns)");
            return NULL;
        }
        Py_INCREF(item);
        PyObject *sample = decode_frame(NULL, PyTuple_GET_ITEM(item, 0));
        if (sample == NULL || sample == Py_None) {
            Py_XDECREF(sample);
            Py_DECREF(item);
            if (sample == NULL) return NULL;
            stopped = 1; /* a datagram for the parser: left on the queue */
            break;
        }
        long long stamp_ns = PyLong_AsLongLong(PyTuple_GET_ITEM(item, 2));
        Py_DECREF(item);
        if ((stamp_ns == -1 && PyErr_Occurred()) || PyList_SetSlice(queue, n - 1, n, NULL) < 0) {
            Py_DECREF(sample);
            return NULL;
        }
        /* link._link_stamp: the kernel's stamp on the link's clock, when there is one to believe. */
        PyObject *rx = NULL;
        if (stamp_ns >= 0) {
            long long t = stamp_ns / 1000 - wall_minus_link_us;
            long long age = t - now_us;
            if (age <= max_age_us && -age <= max_age_us) rx = PyLong_FromLongLong(t & ~link_bits);
        }
        if (rx == NULL && !PyErr_Occurred()) rx = PyObject_CallNoArgs(link_time_us);
        PyObject *r = rx ? PyObject_CallFunctionObjArgs(route, sample, now_s, rx, NULL) : NULL;
        Py_DECREF(sample);
        Py_XDECREF(rx);
        if (r == NULL) return NULL;
        Py_DECREF(r);
        routed++;
    }
    return Py_BuildValue("(nO)", routed, stopped ? Py_True : Py_False);
}

static PyObject *configure(PyObject *self, PyObject *args) {
    PyObject *imu_cls, *array_cls, *highres_name, *nan_vector;
    unsigned long imu_id, array_id;
    unsigned char imu_extra, array_extra;
    unsigned long long time_limit;
    int max_channels;
    unsigned int accel_mask;
    if (!PyArg_ParseTuple(args, "O!O!UO!kkbbKiI", &PyType_Type, &imu_cls, &PyType_Type, &array_cls, &highres_name,
                          &PyTuple_Type, &nan_vector, &imu_id, &array_id, &imu_extra, &array_extra, &time_limit,
                          &max_channels, &accel_mask))
        return NULL;
    Py_XDECREF(cfg.imu_cls);
    Py_XDECREF(cfg.array_cls);
    Py_XDECREF(cfg.highres_name);
    Py_XDECREF(cfg.nan_vector);
    Py_INCREF(imu_cls);
    Py_INCREF(array_cls);
    Py_INCREF(highres_name);
    Py_INCREF(nan_vector);
    cfg.nan_vector = nan_vector;
    cfg.imu_cls = imu_cls;
    cfg.array_cls = array_cls;
    cfg.highres_name = highres_name;
    cfg.imu_id = imu_id;
    cfg.array_id = array_id;
    cfg.imu_extra = imu_extra;
    cfg.array_extra = array_extra;
    cfg.time_limit = time_limit;
    cfg.max_channels = max_channels;
    cfg.accel_mask = accel_mask;
    cfg.ready = 1;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"recv_batch", recv_batch, METH_VARARGS,
     "recv_batch(fd, max_count) -> [(data, address, stamp_ns)]: the datagrams waiting on a UDP socket "
     "(at most max_count, never blocks), stamp_ns the kernel's SO_TIMESTAMPNS stamp or -1."},
    {"decode_frame", decode_frame, METH_O,
     "decode_frame(frame) -> ImuSample | AccelArrayFlat | None: messages.decode_frame, compiled."},
    {"route_frames", route_frames, METH_VARARGS,
     "route_frames(queue, route, now_s, limit, now_us, wall_minus_link_us, link_bits, max_age_us, link_time_us) "
     "-> (routed, stopped): Link._take_frames's loop: the hot frames at the queue's end, each decoded and "
     "given to route(sample, now_s, rx_us), until `limit`, an empty queue or a datagram for the parser "
     "(stopped, left on the queue)."},
    {"configure", configure, METH_VARARGS,
     "configure(imu_cls, array_cls, 'HIGHRES_IMU', nan_vector, imu_msg_id, array_msg_id, imu_crc_extra, "
     "array_crc_extra, time_limit_us, max_channels, accel_updated_mask)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fastrx", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__fastrx(void) {
    PyObject **names[] = {&s_t_us, &s_system_id, &s_component_id, &s_imu_id, &s_omega, &s_accel, &s_message,
                          &s_accel_valid, &s_interval, &s_channels, &s_count, &s_values};
    const char *text[] = {"t_us", "system_id", "component_id", "imu_id", "omega_b_rad_s", "accel_b_m_s2",
                          "message", "accel_valid", "sample_interval_us", "channels", "count", "values_m_s2"};
    for (size_t i = 0; i < sizeof names / sizeof names[0]; i++) {
        *names[i] = PyUnicode_InternFromString(text[i]);
        if (!*names[i]) return NULL;
    }
    return PyModule_Create(&module);
}
