/* Range image -> points in one pass per image: the compiled half of conquer.wod.range_image.

   numpy needs ~10 passes over a frame's 1.3M range pixels (mask, nonzero, gathers, multiply, add, copies),
   ~16 ms per frame against the ~19 ms that parsing and inflating the frame cost; this loop reads each
   pixel once (~1.5 ms on images in the CPU's cache, ~3.5 ms as prepare calls it). No library converts WOD range images outside TensorFlow, hence the hand-written
   C. It is an optional build: without a compiler conquer falls back to the numpy path, which gives
   the same bits (the tests compare the two).

   Every float operation is the numpy path's, in the same order and precision (float32 multiply,
   then float32 add; the build turns off FMA contraction), so both paths agree bit for bit.
   Buffers come through the buffer protocol (contiguous, native float32 / bool), so no numpy
   headers are needed to build this; every index is checked against the buffers' lengths. */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#define POINT_FEATURES 5

/* The loops of fill(), one per layout so that every stride is a constant the compiler sees (measured
   3x faster than one loop over runtime strides), branching on the range (a branch-free loop that
   writes every pixel measured 1.6x slower: most images are mostly empty). */

/* A pixel's unit ray, from rays [3, H * W]. */
#define RAY(c) (ray[(c) * hw + p])

static Py_ssize_t fill_plain(const float *restrict px, const float *restrict ray, const float *restrict origin,
                             Py_ssize_t h, Py_ssize_t w, Py_ssize_t ch, float *restrict out, uint8_t *restrict flag,
                             Py_ssize_t k, Py_ssize_t cap, Py_ssize_t *pixel) {
    const float ox = origin[0], oy = origin[1], oz = origin[2];
    const Py_ssize_t hw = h * w;
    Py_ssize_t p = *pixel;
    for (; p < hw; p++) {
        const float *v = px + p * ch;
        const float r = v[0];
        if (!(r > 0.0f)) continue;
        if (k == cap) break;
        float *q = out + k * POINT_FEATURES;
        const float tx = RAY(0) * r, ty = RAY(1) * r, tz = RAY(2) * r; /* float32 products, then the adds */
        q[0] = tx + ox;
        q[1] = ty + oy;
        q[2] = tz + oz;
        q[3] = v[1];
        q[4] = v[2];
        flag[k++] = v[3] > 0.0f;
    }
    *pixel = p;
    return k;
}

/* As fill_plain, each column's rays turned and offset. */
static Py_ssize_t fill_turned(const float *restrict px, const float *restrict ray, const float *restrict rot,
                              const float *restrict off, Py_ssize_t h, Py_ssize_t w, Py_ssize_t ch,
                              float *restrict out, uint8_t *restrict flag, Py_ssize_t k, Py_ssize_t cap,
                              Py_ssize_t *pixel) {
    const Py_ssize_t hw = h * w;
    Py_ssize_t p = *pixel, col = p % w;
    for (; p < hw; p++, col = col + 1 == w ? 0 : col + 1) {
        const float *v = px + p * ch;
        const float r = v[0];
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
        q[3] = v[1];
        q[4] = v[2];
        flag[k++] = v[3] > 0.0f;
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
static PyObject *fill(PyObject *self, PyObject *args) {
    Py_buffer image, rays, rotations, offsets, points, nlz;
    Py_ssize_t h, w, ch, start, pixel;
    if (!PyArg_ParseTuple(args, "y*nnny*y*y*w*w*nn", &image, &h, &w, &ch, &rays, &rotations, &offsets, &points,
                          &nlz, &start, &pixel))
        return NULL;
    PyObject *result = NULL;
    const Py_ssize_t fsize = (Py_ssize_t)sizeof(float);
    const Py_ssize_t capacity = points.len / fsize / POINT_FEATURES, hw = h * w;
    const int turn = rotations.len > 0;
    if (h < 1 || w < 1 || ch < 4 || image.len / fsize < hw * ch) {
        PyErr_Format(PyExc_ValueError, "image of %zd floats is not %zd x %zd x %zd (>= 4 channels)",
                     image.len / fsize, h, w, ch);
    } else if (rays.len / fsize < 3 * hw) {
        PyErr_SetString(PyExc_ValueError, "rays must be [3, H * W] float32");
    } else if (turn ? rotations.len / fsize < 9 * w || offsets.len / fsize < 3 * w : offsets.len / fsize < 3) {
        PyErr_SetString(PyExc_ValueError, "rotations / offsets must be [W, 3, 3] / [W, 3] float32 (offsets [3] "
                                          "without rotations)");
    } else if (start < 0 || start > capacity || nlz.len < capacity || pixel < 0 || pixel > hw) {
        PyErr_SetString(PyExc_ValueError, "start past the points buffer, an nlz buffer shorter than it, or a "
                                          "pixel outside the image");
    } else {
        const float *px = (const float *)image.buf, *ray = (const float *)rays.buf;
        const float *rot = (const float *)rotations.buf, *off = (const float *)offsets.buf;
        float *out = (float *)points.buf;
        uint8_t *flag = (uint8_t *)nlz.buf;
        Py_ssize_t k = start;
        Py_BEGIN_ALLOW_THREADS
        if (turn)
            k = fill_turned(px, ray, rot, off, h, w, ch, out, flag, k, capacity, &pixel);
        else
            k = fill_plain(px, ray, off, h, w, ch, out, flag, k, capacity, &pixel);
        Py_END_ALLOW_THREADS
        result = Py_BuildValue("(nn)", k, pixel);
    }
    PyBuffer_Release(&image);
    PyBuffer_Release(&rays);
    PyBuffer_Release(&rotations);
    PyBuffer_Release(&offsets);
    PyBuffer_Release(&points);
    PyBuffer_Release(&nlz);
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
        PyBuffer_Release(&buf);
        return PyErr_Format(PyExc_ValueError, "a buffer of %zd bytes is not %zd rows", buf.len, rows);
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
    /* The Python side checks this, so a stale build (an edited .c, not rebuilt) falls back to numpy. */
    if (m != NULL && PyModule_AddIntConstant(m, "VERSION", 8) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
