/* The MAVLink frame scan of firmware_bridge.framing, compiled.
 *
 * The same algorithm as framing.scan_python (the reference, which the tests hold this equal
 * to on fuzzed, truncated and captured input): locate start markers, reject a candidate frame
 * from its header alone when it cannot be one, check its CRC against the message's CRC extra,
 * count garbage runs once each, treat a consistently framed frame of an unknown id as spoken
 * for, and cap the checksum work at work_factor * len + MAX_FRAME bytes. See framing.py's
 * module docstring for why each rule is there; only the per-byte work moved here.
 *
 * On PX4's onboard link (about 30 kinds of message, 8 datagrams per 50 Hz tick) the Python
 * scan was about half of the receive path's cost per datagram.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>

#include <stdint.h>
#include <string.h>

#define V1 0xFE
#define V2 0xFD
#define IFLAG_SIGNED 0x01
#define SIGNATURE_LEN 13
#define MAX_FRAME (10 + 255 + 2 + 13)
/* A run of start markers longer than a header: no frame starts inside it (framing.py). */
#define MARKER_RUN 11

typedef struct {
    PyObject_HEAD
    Py_ssize_t n_ids;       /* ids 0 .. n_ids - 1 are in the tables */
    uint8_t *crc_extra;     /* per id */
    uint8_t *max_len;       /* per id; 0: unknown id */
    PyTypeObject *frame_type; /* framing.Frame (a NamedTuple) */
    /* Work done since construction, for the tests of the work caps: bytes checksummed, and
     * candidate headers decoded. */
    Py_ssize_t crc_bytes;
    Py_ssize_t candidates;
} Scanner;

static int is_marker(uint8_t b) { return b == V1 || b == V2; }

/* CRC-16/MCRF4XX (MAVLink's X.25) over buf[0..n), then the CRC extra byte. */
static uint16_t crc_x25(const uint8_t *buf, Py_ssize_t n, uint8_t extra) {
    uint16_t crc = 0xFFFF;
    for (Py_ssize_t k = 0; k <= n; k++) {
        uint8_t tmp = (uint8_t)((k < n ? buf[k] : extra) ^ (uint8_t)(crc & 0xFF));
        tmp = (uint8_t)(tmp ^ (uint8_t)(tmp << 4));
        crc = (uint16_t)((crc >> 8) ^ ((uint16_t)tmp << 8) ^ ((uint16_t)tmp << 3) ^ (tmp >> 4));
    }
    return crc;
}

/* The frame at buf[i .. i + length) as a framing.Frame, appended to frames; -1 on error. */
static int append_frame(Scanner *self, PyObject *frames, const uint8_t *buf, Py_ssize_t i,
                        Py_ssize_t length, long mid, int v2, int iflags) {
    const uint8_t *f = buf + i;
    int seq = v2 ? f[4] : f[2], sys = v2 ? f[5] : f[3], comp = v2 ? f[6] : f[4];
    PyObject *fields = Py_BuildValue("(y#liiiO)", (const char *)f, length, mid, seq, sys, comp,
                                     (iflags & IFLAG_SIGNED) ? Py_True : Py_False);
    if (fields == NULL) return -1;
    /* tuple.__new__ on the NamedTuple type: its fields in order, without its Python __new__. */
    PyObject *args = PyTuple_Pack(1, fields);
    Py_DECREF(fields);
    if (args == NULL) return -1;
    PyObject *frame = PyTuple_Type.tp_new(self->frame_type, args, NULL);
    Py_DECREF(args);
    if (frame == NULL) return -1;
    int rc = PyList_Append(frames, frame);
    Py_DECREF(frame);
    return rc;
}

/* Count one garbage run (not every byte of it); returns the new in_garbage (1). */
static int reject(long *bad, int in_garbage) {
    if (!in_garbage) (*bad)++;
    return 1;
}

static PyObject *scanner_scan(Scanner *self, PyObject *args) {
    Py_buffer view;
    int final;
    Py_ssize_t work_factor;
    if (!PyArg_ParseTuple(args, "y*pn", &view, &final, &work_factor)) return NULL;
    const uint8_t *buf = (const uint8_t *)view.buf;
    const Py_ssize_t n = view.len;
    PyObject *frames = PyList_New(0);
    if (frames == NULL) {
        PyBuffer_Release(&view);
        return NULL;
    }
    long bad = 0, incompat = 0, unknown = 0;
    int capped = 0, in_garbage = 0;
    Py_ssize_t budget = work_factor * n + MAX_FRAME;
    Py_ssize_t i = 0, unknown_at = -1, unknown_until = -1;
    while (i < n) {
        const uint8_t *m = memchr(buf + i, V2, (size_t)(n - i));
        const uint8_t *m1 = memchr(buf + i, V1, (size_t)((m ? m - buf : n) - i));
        if (m1 != NULL) m = m1;
        Py_ssize_t start = m == NULL ? n : m - buf;
        if (unknown_until >= 0 && start >= unknown_until) {
            /* Past an unknown frame's bytes: garbage only if something lies between. */
            if (i < unknown_until) i = unknown_until;
            unknown_at = unknown_until = -1;
            in_garbage = 0;
        }
        if (start > i && !in_garbage) {
            bad++;
            in_garbage = 1;
        }
        if (m == NULL) {
            i = n;
            break;
        }
        i = start;
        Py_ssize_t run = 0;
        while (i + run < n && is_marker(buf[i + run])) run++;
        if (run >= MARKER_RUN) {
            in_garbage = reject(&bad, in_garbage);
            i += run - 10;
            continue;
        }
        const int v2 = buf[i] == V2;
        const Py_ssize_t header_len = v2 ? 10 : 6;
        self->candidates++;
        if (n - i < header_len) { /* an incomplete header */
            if (!final) break;
            reject(&bad, in_garbage);
            i = n;
            break;
        }
        const Py_ssize_t plen = buf[i + 1];
        const int iflags = v2 ? buf[i + 2] : 0;
        const long mid = v2 ? (long)buf[i + 7] | (long)buf[i + 8] << 8 | (long)buf[i + 9] << 16
                            : (long)buf[i + 5];
        const Py_ssize_t length =
            v2 ? 12 + plen + ((iflags & IFLAG_SIGNED) ? SIGNATURE_LEN : 0) : 8 + plen;
        const int known = mid < self->n_ids && self->max_len[mid] != 0;
        if (known && plen > self->max_len[mid] && !v2) {
            /* Longer than its message: not a MAVLink 1 frame (a MAVLink 2 frame may be). */
            in_garbage = reject(&bad, in_garbage);
            i += 1;
            continue;
        }
        if (i + length > n) {
            if (!final) break; /* wait for the rest of the frame */
            in_garbage = reject(&bad, in_garbage);
            i += 1;
            continue;
        }
        if (!known) {
            const Py_ssize_t end = i + length;
            if (end > unknown_until && !(iflags & ~IFLAG_SIGNED) &&
                (end == n || is_marker(buf[end]))) {
                /* Consistent framing, an id unknown here: counted once, its bytes spoken for. */
                unknown++;
                unknown_at = i;
                unknown_until = end;
                in_garbage = 1;
            } else {
                in_garbage = reject(&bad, in_garbage);
            }
            i += 1;
            continue;
        }
        budget -= header_len + plen;
        if (budget < 0) {
            capped = 1;
            bad++;
            i = n;
            break;
        }
        const Py_ssize_t end = i + header_len + plen;
        self->crc_bytes += header_len + plen;
        const uint16_t crc = crc_x25(buf + i + 1, header_len - 1 + plen, self->crc_extra[mid]);
        if (crc != (uint16_t)(buf[end] | buf[end + 1] << 8)) {
            in_garbage = reject(&bad, in_garbage);
            i += 1;
            continue;
        }
        in_garbage = 0;
        if (unknown_at < i && i < unknown_until) {
            unknown--; /* the "unknown frame" around this valid one was garbage */
            bad++;
            unknown_until = -1;
        }
        if (iflags & ~IFLAG_SIGNED) {
            incompat++; /* a real frame with flags this side does not understand: dropped */
        } else if (append_frame(self, frames, buf, i, length, mid, v2, iflags) < 0) {
            Py_DECREF(frames);
            PyBuffer_Release(&view);
            return NULL;
        }
        i += length;
    }
    PyBuffer_Release(&view);
    return Py_BuildValue("(NnlllN)", frames, i < n ? i : n, bad, incompat, unknown,
                         PyBool_FromLong(capped));
}

static int scanner_init(Scanner *self, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {"crc_extra", "max_len", "frame_type", NULL};
    Py_buffer extra, lens;
    PyObject *frame_type;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "y*y*O!", kwlist, &extra, &lens, &PyType_Type,
                                     &frame_type))
        return -1;
    int rc = -1;
    if (extra.len != lens.len) {
        PyErr_SetString(PyExc_ValueError, "crc_extra and max_len differ in length");
    } else if (!PyType_IsSubtype((PyTypeObject *)frame_type, &PyTuple_Type)) {
        PyErr_SetString(PyExc_TypeError, "frame_type must be a tuple subclass (a NamedTuple)");
    } else {
        uint8_t *tables = PyMem_Malloc((size_t)(2 * extra.len + 1));
        if (tables == NULL) {
            PyErr_NoMemory();
        } else {
            PyMem_Free(self->crc_extra);
            memcpy(tables, extra.buf, (size_t)extra.len);
            memcpy(tables + extra.len, lens.buf, (size_t)lens.len);
            self->crc_extra = tables;
            self->max_len = tables + extra.len;
            self->n_ids = extra.len;
            Py_INCREF(frame_type);
            Py_XSETREF(self->frame_type, (PyTypeObject *)frame_type);
            rc = 0;
        }
    }
    PyBuffer_Release(&extra);
    PyBuffer_Release(&lens);
    return rc;
}

static void scanner_dealloc(Scanner *self) {
    PyMem_Free(self->crc_extra);
    Py_XDECREF(self->frame_type);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyMethodDef scanner_methods[] = {
    {"scan", (PyCFunction)scanner_scan, METH_VARARGS,
     "scan(buf, final, work_factor) -> (frames, used, bad, incompat, unknown, capped)"},
    {NULL, NULL, 0, NULL},
};

static PyMemberDef scanner_members[] = {
    {"crc_bytes", T_PYSSIZET, offsetof(Scanner, crc_bytes), READONLY,
     "bytes checksummed so far (each with its CRC extra)"},
    {"candidates", T_PYSSIZET, offsetof(Scanner, candidates), READONLY,
     "candidate headers decoded so far"},
    {NULL, 0, 0, 0, NULL},
};

static PyTypeObject ScannerType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "firmware_bridge._framing_native.Scanner",
    .tp_basicsize = sizeof(Scanner),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Scanner(crc_extra, max_len, frame_type): framing.scan_python, compiled. "
              "crc_extra[id] and max_len[id] (0: unknown id) for ids below their length.",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)scanner_init,
    .tp_dealloc = (destructor)scanner_dealloc,
    .tp_methods = scanner_methods,
    .tp_members = scanner_members,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_framing_native", "The MAVLink frame scan, compiled.", -1, NULL,
};

PyMODINIT_FUNC PyInit__framing_native(void) {
    if (PyType_Ready(&ScannerType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    Py_INCREF(&ScannerType);
    if (PyModule_AddObject(m, "Scanner", (PyObject *)&ScannerType) < 0) {
        Py_DECREF(&ScannerType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
