/* Overlap areas of rotated rectangles, pair by pair: the compiled half of conquer.ops.iou3d.

   The numpy path clips each rectangle's four edges against the other's four half-planes in ~160 array
   passes over [P, 4] arrays: ~1.2 us a pair in blocks that stay in the CPU's cache, most of a WOD-val
   eval's time (840k pairs at 40k frames). This loop does the same arithmetic on one pair at a time in
   registers (~0.05 us a pair). No library computes rotated-rectangle overlaps over arrays of pairs
   (shapely clips one geometry pair per GEOS call, slower than the numpy path), hence the C. Optional:
   without a compiler conquer uses the numpy path.

   Every operation is the numpy path's (iou3d._inside_parts), in the same order and double precision, and
   the build turns off FMA contraction, so both paths give the same bits (the tests compare them).

   overlap(ca, cb, out): ca, cb the pairs' corners [P, 4, 2] float64 (counter-clockwise, translated to a
   common origin), out [P] float64 <- the overlap area, clipped at 0. Buffers come through the buffer
   protocol, checked for format, C-contiguity, alignment and size. */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <string.h>

/* Sum over the edges of polygon p of cross(start, end) / 2 for the part of each edge inside polygon q;
   strict: an edge on q's boundary counts as outside (so a shared edge is counted once). */
static double inside_parts(const double *p, const double *q, int strict) {
    double part[4];
    for (int k = 0; k < 4; k++) {
        const double p0x = p[2 * k], p0y = p[2 * k + 1];
        const int k1 = (k + 1) % 4;
        const double dx = p[2 * k1] - p0x, dy = p[2 * k1 + 1] - p0y;
        double t_lo = 0.0, t_hi = 1.0;
        int empty = 0;
        for (int e = 0; e < 4; e++) {
            const int e1 = (e + 1) % 4;
            const double e0x = q[2 * e], e0y = q[2 * e + 1];
            const double edx = q[2 * e1] - e0x, edy = q[2 * e1 + 1] - e0y;
            const double s0 = edx * (p0y - e0y) - edy * (p0x - e0x);
            const double ds = edx * dy - edy * dx;
            const double safe = ds == 0.0 ? 1.0 : ds;
            const double t = -s0 / safe;
            /* np.maximum / np.minimum: NaN propagates */
            if (ds > 0.0) t_lo = (t_lo != t_lo || t != t) ? (t_lo + t) : (t_lo > t ? t_lo : t);
            if (ds < 0.0) t_hi = (t_hi != t_hi || t != t) ? (t_hi + t) : (t_hi < t ? t_hi : t);
            const int outside = strict ? (s0 <= 0.0) : (s0 < 0.0);
            if (ds == 0.0 && outside) empty = 1;
        }
        const int keep = !empty && (t_hi > t_lo);
        const double a0x = p0x + t_lo * dx, a0y = p0y + t_lo * dy;
        const double a1x = p0x + t_hi * dx, a1y = p0y + t_hi * dy;
        const double v = 0.5 * (a0x * a1y - a1x * a0y);
        part[k] = keep ? v : 0.0;
    }
    /* numpy's sum of 4: from 0, in order */
    double sum = 0.0;
    for (int k = 0; k < 4; k++) sum += part[k];
    return sum;
}

static int get_f64(PyObject *obj, Py_buffer *view, const char *name, int writable) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return -1;
    const char *f = view->format ? view->format : "B";
    if (*f == '=' || *f == '@' || *f == '<') f++;
    if (f[0] != 'd' || f[1] != '\0' || view->itemsize != 8 || (uintptr_t)view->buf % 8) {
        PyErr_Format(PyExc_ValueError, "%s must be a C-contiguous, aligned float64 buffer", name);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static PyObject *overlap(PyObject *Py_UNUSED(self), PyObject *args) {
    PyObject *objs[3];
    Py_buffer b[3];
    static const char *names[] = {"ca", "cb", "out"};
    if (!PyArg_ParseTuple(args, "OOO", &objs[0], &objs[1], &objs[2])) return NULL;
    int got = 0;
    for (; got < 3; got++)
        if (get_f64(objs[got], &b[got], names[got], got == 2) < 0) break;
    PyObject *result = NULL;
    if (got == 3) {
        const Py_ssize_t n = b[2].len / 8;
        const char *o = (const char *)b[2].buf;
        int aliased = 0;
        for (int i = 0; i < 2; i++) {
            const char *in = (const char *)b[i].buf;
            aliased |= b[i].len > 0 && n > 0 && in < o + b[2].len && o < in + b[i].len;
        }
        if (b[0].len != n * 64 || b[1].len != n * 64) {
            PyErr_SetString(PyExc_ValueError, "ca and cb must be [P, 4, 2] for out [P]");
        } else if (aliased) {
            PyErr_SetString(PyExc_ValueError, "out overlaps an input");
        } else {
            const double *ca = (const double *)b[0].buf, *cb = (const double *)b[1].buf;
            double *out = (double *)b[2].buf;
            Py_BEGIN_ALLOW_THREADS
            for (Py_ssize_t i = 0; i < n; i++) {
                const double area = inside_parts(ca + 8 * i, cb + 8 * i, 0) + inside_parts(cb + 8 * i, ca + 8 * i, 1);
                out[i] = area < 0.0 ? 0.0 : area; /* np.clip(min=0) */
            }
            Py_END_ALLOW_THREADS
            Py_INCREF(Py_None);
            result = Py_None;
        }
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    return result;
}

static PyMethodDef methods[] = {
    {"overlap", overlap, METH_VARARGS, "Overlap areas of rotated rectangle pairs given by their corners."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_overlap_kernel", NULL, -1, methods, NULL, NULL, NULL,
                                    NULL};

PyMODINIT_FUNC PyInit__overlap_kernel(void) {
    PyObject *m = PyModule_Create(&module);
    /* iou3d.KERNEL_VERSION must equal this: bump both with any change to what overlap takes or computes. */
    if (m != NULL && PyModule_AddIntConstant(m, "VERSION", 1) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
