/* Range image -> points in one pass per image: the compiled half of conquer.wod.range_image.

   numpy needs ~10 passes over a frame's 1.3M range pixels (mask, nonzero, gathers, multiply, add,
   copies): ~16 ms per frame, against ~16-18 ms for parsing and inflating the frame. This loop reads
   each pixel once: ~1.5 ms for a frame's images in the CPU's cache, ~3.5 ms as prepare calls it. No
   library converts WOD range images outside TensorFlow, hence the hand-written C. It is an optional
   build: without a compiler conquer falls back to the numpy path, which gives the same bits (the
   tests compare the two).

   Every float operation is the numpy path's, in the same order and precision (float32 multiply,
   then float32 add; the build turns off FMA contraction), so both paths agree bit for bit.
   Buffers come through the buffer protocol, no numpy headers needed. Each is checked for its
   format (native float32, bool), C-contiguity, alignment (but the image's, read by memcpy) and
   length, the outputs for not overlapping each other or the inputs, and every size product for
   overflow, so no argument can make it read or write outside its buffers. */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#if defined(_MSC_VER)
#define RESTRICT __restrict
#else
#define RESTRICT restrict
#endif

#define POINT_FEATURES 5

/* A float of the image, which may be unaligned: a range image is read in place from its inflated
   MatrixFloat, where the floats start wherever the header ends (memcpy compiles to one load). */
static inline float load(const unsigned char *p) {
    float x;
    memcpy(&x, p, sizeof x);
    return x;
}

/* The loops of fill(), one per layout so that every stride is a constant the compiler sees (measured
   3x faster than one loop over runtime strides), branching on the range (a branch-free loop that
   writes every pixel measured 1.6x slower: most images are mostly empty). */

/* A pixel's unit ray, from rays [3, H * W]. */
#define RAY(c) (ray[(c) * hw + p])

static Py_ssize_t fill_plain(const unsigned char *RESTRICT px, const float *RESTRICT ray, const float *RESTRICT origin,
                             Py_ssize_t h, Py_ssize_t w, Py_ssize_t ch, float *RESTRICT out, uint8_t *RESTRICT flag,
                             Py_ssize_t k, Py_ssize_t cap, Py_ssize_t *pixel) {
    const float ox = origin[0], oy = origin[1], oz = origin[2];
    const Py_ssize_t hw = h * w;
    Py_ssize_t p = *pixel;
    for (; p < hw; p++) {
        const unsigned char *v = px + p * ch * (Py_ssize_t)sizeof(float);
        const float r = load(v);
        if (!(r > 0.0f)) continue;
        if (k == cap) break;
        float *q = out + k * POINT_FEATURES;
        const float tx = RAY(0) * r, ty = RAY(1) * r, tz = RAY(2) * r; /* float32 products, then the adds */
        q[0] = tx + ox;
        q[1] = ty + oy;
        q[2] = tz + oz;
        q[3] = load(v + sizeof(float));
        q[4] = load(v + 2 * sizeof(float));
        flag[k++] = load(v + 3 * sizeof(float)) > 0.0f;
    }
    *pixel = p;
    return k;
}

/* As fill_plain, each column's rays turned and offset. */
static Py_ssize_t fill_turned(const unsigned char *RESTRICT px, const float *RESTRICT ray, const float *RESTRICT rot,
                              const float *RESTRICT off, Py_ssize_t h, Py_ssize_t w, Py_ssize_t ch,
                              float *RESTRICT out, uint8_t *RESTRICT flag, Py_ssize_t k, Py_ssize_t cap,
                              Py_ssize_t *pixel) {
    const Py_ssize_t hw = h * w;
    Py_ssize_t p = *pixel, col = p % w;
    for (; p < hw; p++, col = col + 1 == w ? 0 : col + 1) {
        const unsigned char *v = px + p * ch * (Py_ssize_t)sizeof(float);
        const float r = load(v);
        if (!(r > 0.0f)) continue;
        if (k == cap) break;
        const float *m = rot + col * 9, *o = off + col * 3;
        const float d0 = RAY(0), d1 = RAY(1), d2 = RAY(2);
        float *q = out + k * POINT_FEATURES;
        for (int c = 0; c < 3; c++) {
            /* each product and sum rounded to float32, in numpy's order */
            const float a = m[3 * c] * d0, b = m[3 * c + 1] * d1, e = m[3 * c + 2] * d2;
            const float dc = (a + b) + e;
            const float t = dc * r;
            q[c] = t + o[c];
        }
        q[3] = load(v + sizeof(float));
        q[4] = load(v + 2 * sizeof(float));
        flag[k++] = load(v + 3 * sizeof(float)) > 0.0f;
    }
    *pixel = p;
    return k;
}

/* fill(image, height, width, channels, rays, rotations, offsets, points, nlz, start, pixel) -> (end, pixel)

   For each pixel (row, col) from flat index ``pixel`` on, in row-major order, with range
   r = image[row, col, 0] > 0, writes point k (from ``start``): x_c = d_c * r + o_c for c in 0..2, then
   intensity and elongation (channels 1, 2), and nlz[k] = image[row, col, 3] > 0. ``rays`` [3, H * W] are
   the unit rays of the pixels (row-major). With ``rotations`` empty, d = the ray and o = ``offsets`` [3]
   (the lidar's origin); else (the TOP sweep) ``rotations`` [W, 3, 3] turn each column's rays,
   d_c = (R[c, 0] * ray_0 + R[c, 1] * ray_1) + R[c, 2] * ray_2, and o = ``offsets`` [W, 3] of the column.
   Stops when ``points`` (and ``nlz``, as long) are full: returns the index after the last point written
   and the pixel to go on from (H * W when the image is done), so the caller can grow them and call
   again. */
/* Gets a C-contiguous buffer of ``format`` ("f": float32, "?": bool) items, aligned unless ``unaligned``;
   0, or -1 with an error set. */
static int get_buffer(PyObject *obj, Py_buffer *view, const char *name, char format, int writable, int unaligned) {
    const int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) return -1;
    const char *f = view->format ? view->format : "B";
    const uint16_t one = 1;
    const int little = *(const uint8_t *)&one == 1;
    if (*f == '=' || *f == '@' || (*f == '<' && little) || (*f == '>' && !little)) f++;  /* native order only */
    const Py_ssize_t size = format == 'f' ? (Py_ssize_t)sizeof(float) : 1;
    if (f[0] != format || f[1] != '\0' || view->itemsize != size ||
        (!unaligned && (uintptr_t)view->buf % (uintptr_t)size)) {
        PyErr_Format(PyExc_ValueError, "%s must be a C-contiguous%s %s buffer (got format '%s')", name,
                     unaligned ? "" : ", aligned",
                     format == 'f' ? "float32" : "bool", view->format ? view->format : "B");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static int overlap(const Py_buffer *a, const Py_buffer *b) {
    const char *pa = (const char *)a->buf, *pb = (const char *)b->buf;
    return a->len > 0 && b->len > 0 && pa < pb + b->len && pb < pa + a->len;
}

/* The sizes fill() needs, or a ValueError: every product is checked by division, so none can overflow. */
static int check_sizes(Py_ssize_t h, Py_ssize_t w, Py_ssize_t ch, Py_ssize_t n_image, Py_ssize_t n_rays,
                       int turn, Py_ssize_t n_rot, Py_ssize_t n_off, Py_ssize_t capacity, Py_ssize_t n_nlz,
                       Py_ssize_t start, Py_ssize_t pixel) {
    if (h < 1 || w < 1 || ch < 4 || w > PY_SSIZE_T_MAX / h || n_image / ch < h * w) {
        PyErr_Format(PyExc_ValueError, "image of %zd floats is not %zd x %zd x %zd (>= 4 channels)", n_image, h, w,
                     ch);
    } else if (n_rays / 3 < h * w) {
        PyErr_SetString(PyExc_ValueError, "rays must be [3, H * W] float32");
    } else if (turn ? n_rot / 9 < w || n_off / 3 < w : n_off < 3) {
        PyErr_SetString(PyExc_ValueError, "rotations / offsets must be [W, 3, 3] / [W, 3] float32 (offsets [3] "
                                          "without rotations)");
    } else if (start < 0 || start > capacity || n_nlz < capacity || pixel < 0 || pixel > h * w) {
        PyErr_SetString(PyExc_ValueError, "start past the points buffer, an nlz buffer shorter than it, or a "
                                          "pixel outside the image");
    } else {
        return 0;
    }
    return -1;
}

static PyObject *fill(PyObject *self, PyObject *args) {
    PyObject *objs[6];
    Py_buffer b[6];  /* image, rays, rotations, offsets (read); points, nlz (written) */
    static const char *names[] = {"image", "rays", "rotations", "offsets", "points", "nlz"};
    Py_ssize_t h, w, ch, start, pixel;
    if (!PyArg_ParseTuple(args, "OnnnOOOOOnn", &objs[0], &h, &w, &ch, &objs[1], &objs[2], &objs[3], &objs[4],
                          &objs[5], &start, &pixel))
        return NULL;
    int got = 0;
    for (; got < 6; got++) {
        if (get_buffer(objs[got], &b[got], names[got], got == 5 ? '?' : 'f', got >= 4, got == 0) < 0) break;
    }
    PyObject *result = NULL;
    if (got == 6) {
        const Py_ssize_t fsize = (Py_ssize_t)sizeof(float);
        const Py_ssize_t capacity = b[4].len / fsize / POINT_FEATURES;
        const int turn = b[2].len > 0;
        int aliased = overlap(&b[4], &b[5]);
        for (int i = 0; i < 4; i++) aliased |= overlap(&b[4], &b[i]) || overlap(&b[5], &b[i]);
        if (aliased) {
            PyErr_SetString(PyExc_ValueError, "points / nlz overlap each other or an input");
        } else if (check_sizes(h, w, ch, b[0].len / fsize, b[1].len / fsize, turn, b[2].len / fsize,
                               b[3].len / fsize, capacity, b[5].len, start, pixel) == 0) {
            const unsigned char *px = (const unsigned char *)b[0].buf;
        const float *ray = (const float *)b[1].buf;
            const float *rot = (const float *)b[2].buf, *off = (const float *)b[3].buf;
            float *out = (float *)b[4].buf;
            uint8_t *flag = (uint8_t *)b[5].buf;
            Py_ssize_t k = start;
            Py_BEGIN_ALLOW_THREADS
            if (turn)
                k = fill_turned(px, ray, rot, off, h, w, ch, out, flag, k, capacity, &pixel);
            else
                k = fill_plain(px, ray, off, h, w, ch, out, flag, k, capacity, &pixel);
            Py_END_ALLOW_THREADS
            result = Py_BuildValue("(nn)", k, pixel);
        }
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    return result;
}

/* rows_equal(array, rows) -> whether every row of a C-contiguous buffer of ``rows`` rows has the bytes of
   row 0: for the TOP pixel pose [H, W, 6], whether each column holds one pose (memcmp: ~20x faster than
   comparing floats one by one). */
static PyObject *rows_equal(PyObject *self, PyObject *args) {
    Py_buffer buf;
    Py_ssize_t rows;
    if (!PyArg_ParseTuple(args, "y*n", &buf, &rows)) return NULL;
    if (rows < 1 || buf.len % rows) {
        PyErr_Format(PyExc_ValueError, "a buffer of %zd bytes is not %zd rows", buf.len, rows);
        PyBuffer_Release(&buf);
        return NULL;
    }
    const char *p = (const char *)buf.buf;
    const Py_ssize_t row = buf.len / rows;
    int same = 1;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 1; i < rows && same; i++) same = memcmp(p, p + i * row, (size_t)row) == 0;
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&buf);
    return PyBool_FromLong(same);
}

static PyMethodDef methods[] = {
    {"rows_equal", rows_equal, METH_VARARGS, "Whether every row of a buffer has the bytes of row 0."},
    {"fill", fill, METH_VARARGS, "Write the points of a range image's valid pixels; returns the end index."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_point_kernel", NULL, -1, methods};

PyMODINIT_FUNC PyInit__point_kernel(void) {
    PyObject *m = PyModule_Create(&module);
    /* range_image.KERNEL_VERSION must equal this: bump both with any change to what the functions take
       or compute, so that a stale build (an edited .c not rebuilt) is not used. */
    if (m != NULL && PyModule_AddIntConstant(m, "VERSION", 9) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
