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
   protocol, checked for format, C-contiguity, alignment and size.

   frame_pairs(...): the eval's candidate search for a block of predictions (conquer.eval.candidate_pairs):
   for each prediction, the GTs of its frame, cut by touching BEV circles, then by the IoU upper bound
   (iou3d.iou_upper_bound), then by the exact 3D IoU (iou3d.iou_3d_pairs) > 0. The numpy path gathers
   [P, 7] boxes and [P, 4, 2] corners for each of ~10 candidate GTs a prediction, ~1 s of array passes and
   allocations at WOD-val scale; here each pair is a few hundred register operations. Each step is the
   numpy path's arithmetic in its order, from the cosine, sine and circle radius numpy computes once per
   box (libm's cos and numpy's may differ in the last bit), so both give the same pairs and bits. */

#include "_buffers.h"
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
    return get_typed(obj, view, name, writable, 'd', 8);
}

/* np.maximum / np.minimum of two doubles: NaN propagates. */
static double np_max(double a, double b) { return (a != a || b != b) ? a + b : (a > b ? a : b); }
static double np_min(double a, double b) { return (a != a || b != b) ? a + b : (a < b ? a : b); }

/* iou3d._dims_ok(box, with_height=True) */
static int dims_ok(const double *box) {
    return box[3] > 1e-2 && box[4] > 1e-2 && box[5] > 1e-2 && box[3] < 1e6 && box[4] < 1e6 && box[5] < 1e6;
}

/* A box's footprint as the numpy path derives it from the box and its (cos, sin, radius) row: the half
   extents of its axis-aligned bounding box (iou3d.half_extents) and its corners [4, 2] counter-clockwise
   from front-left (boxes.box_corners_bev: a corner's offset is +-(l/2) c -+ (w/2) s, negation exact). */
typedef struct {
    double hx, hy, corner[8];
} Footprint;

static void footprint(const double *box, const double *trig, int with_corners, Footprint *f) {
    const double c = trig[0], s = trig[1], hl = box[3] / 2.0, hw = box[4] / 2.0;
    const double ac = c < 0 ? -c : c, as = s < 0 ? -s : s;
    f->hx = hl * ac + hw * as;
    f->hy = hl * as + hw * ac;
    if (!with_corners) return;
    const double hlc = hl * c, hls = hl * s, hwc = hw * c, hws = hw * s;
    const double x_off[4] = {hlc - hws, -(hlc + hws), -(hlc - hws), hlc + hws};
    const double y_off[4] = {hls + hwc, -(hls - hwc), -(hls + hwc), hls - hwc};
    for (int k = 0; k < 4; k++) {
        f->corner[2 * k] = x_off[k] + box[0];
        f->corner[2 * k + 1] = y_off[k] + box[1];
    }
}

/* iou3d.iou_upper_bound of one pair. */
static double upper_bound(const double *a, const Footprint *fa, const double *b, const Footprint *fb) {
    const double ox = np_max(np_min(a[0] + fa->hx, b[0] + fb->hx) - np_max(a[0] - fa->hx, b[0] - fb->hx), 0.0);
    const double oy = np_max(np_min(a[1] + fa->hy, b[1] + fb->hy) - np_max(a[1] - fa->hy, b[1] - fb->hy), 0.0);
    const double area = np_min(ox * oy, np_min(a[3] * a[4], b[3] * b[4]));
    const double oz = np_max(np_min(a[2] + a[5] / 2, b[2] + b[5] / 2) - np_max(a[2] - a[5] / 2, b[2] - b[5] / 2), 0.0);
    const double inter = area * oz;
    const double uni = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter;
    return uni > 0 ? inter / uni : 0.0;
}

/* iou3d.iou_3d_pairs of one pair, from the boxes and their BEV corners [4, 2] (not yet translated). */
static double iou_3d(const double *a, const double *ac, const double *b, const double *bc) {
    const double z_lo = np_max(a[2] - a[5] * 0.5, b[2] - b[5] * 0.5);
    const double z_hi = np_min(a[2] + a[5] * 0.5, b[2] + b[5] * 0.5);
    const int ok = dims_ok(a) && dims_ok(b) && z_lo <= z_hi;
    double inter = 0.0;
    if (ok) {
        double ca[8], cb[8]; /* bev_intersection_area: both translated to a's centre */
        for (int k = 0; k < 8; k++) {
            ca[k] = ac[k] - a[k % 2];
            cb[k] = bc[k] - a[k % 2];
        }
        double area = inside_parts(ca, cb, 0) + inside_parts(cb, ca, 1);
        area = area < 0.0 ? 0.0 : area;
        inter = area * (z_hi - z_lo);
    }
    const double uni = a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter;
    double iou = ok && uni > 1e-6 ? inter / uni : 0.0;
    return iou < 0.0 ? 0.0 : (iou > 1.0 ? 1.0 : iou); /* np.clip(0, 1) */
}

/* A float32 box as double (exact). */
static void widen(const float *box, double *out) {
    for (int k = 0; k < 7; k++) out[k] = (double)box[k];
}

enum { PD_BOX, PD_TRIG, GT_BOX, GT_TRIG, GT_INDEX, LO, HI, OUT_PD, OUT_GT, OUT_IOU, N_BUF };

static PyObject *frame_pairs(PyObject *Py_UNUSED(self), PyObject *args) {
    /* frame_pairs(pd_box [N, 7] float32, pd_trig [N, 3], gt_box [M, 7] float32, gt_trig [M, 3] (the GTs sorted by
       frame; boxes widened to double here, exactly, as numpy's astype widens them; trig:
       cos and sin of the heading, BEV circle radius), gt_index [M] int64 (their rows), lo [N], hi [N] int64
       (prediction i's frame's GTs are sorted positions lo[i]..hi[i]), bound_floor, out_pd, out_gt int64 [cap],
       out_iou float32 [cap]) -> pairs written (prediction row, GT row, float32 IoU), by prediction then
       sorted position. */
    PyObject *objs[N_BUF];
    double bound_floor;
    if (!PyArg_ParseTuple(args, "OOOOOOOdOOO", &objs[PD_BOX], &objs[PD_TRIG], &objs[GT_BOX], &objs[GT_TRIG],
                          &objs[GT_INDEX], &objs[LO], &objs[HI], &bound_floor, &objs[OUT_PD], &objs[OUT_GT],
                          &objs[OUT_IOU]))
        return NULL;
    static const char *const names[N_BUF] = {"pd_box", "pd_trig", "gt_box", "gt_trig", "gt_index", "lo", "hi",
                                             "out_pd", "out_gt", "out_iou"};
    static const char types[N_BUF] = {'f', 'd', 'f', 'd', 'q', 'q', 'q', 'q', 'q', 'f'};
    Py_buffer b[N_BUF];
    if (get_all(objs, b, N_BUF, names, types, OUT_PD) < 0) return NULL;
    PyObject *result = NULL;
    const Py_ssize_t n_pd = b[PD_BOX].len / 28, n_gt = b[GT_BOX].len / 28, cap = b[OUT_PD].len / 8;
    const int64_t *lo = b[LO].buf, *hi = b[HI].buf, *gt_index = b[GT_INDEX].buf;
    int bad = b[PD_BOX].len != n_pd * 28 || b[PD_TRIG].len != n_pd * 24 || b[GT_BOX].len != n_gt * 28 ||
              b[GT_TRIG].len != n_gt * 24 || b[GT_INDEX].len != n_gt * 8 || b[LO].len != n_pd * 8 ||
              b[HI].len != n_pd * 8 || b[OUT_GT].len != cap * 8 || b[OUT_IOU].len != cap * 4;
    for (Py_ssize_t i = 0; i < n_pd && !bad; i++) bad = lo[i] < 0 || hi[i] < lo[i] || hi[i] > n_gt;
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "frame_pairs: inconsistent shapes or ranges");
    } else {
        const float *pb = b[PD_BOX].buf, *gb = b[GT_BOX].buf;
        const double *pt = b[PD_TRIG].buf, *gt = b[GT_TRIG].buf;
        int64_t *out_pd = b[OUT_PD].buf, *out_gt = b[OUT_GT].buf;
        float *out_iou = b[OUT_IOU].buf;
        Py_ssize_t count = 0;
        int full = 0;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n_pd && !full; i++) {
            const double *at = pt + 3 * i;
            double a[7];
            widen(pb + 7 * i, a);
            Footprint fa;
            int fa_corners = 0;
            footprint(a, at, 0, &fa);
            for (int64_t j = lo[i]; j < hi[i]; j++) {
                const double *gx = gt + 3 * j;
                const double dx = a[0] - (double)gb[7 * j], dy = a[1] - (double)gb[7 * j + 1], r = at[2] + gx[2];
                if (!(dx * dx + dy * dy <= r * r)) continue;
                double g[7];
                widen(gb + 7 * j, g);
                Footprint fg;
                footprint(g, gx, 0, &fg);
                if (!(upper_bound(a, &fa, g, &fg) >= bound_floor)) continue;
                footprint(g, gx, 1, &fg);
                if (!fa_corners) footprint(a, at, 1, &fa), fa_corners = 1;
                const float iou = (float)iou_3d(a, fa.corner, g, fg.corner);
                if (!(iou > 0.0f)) continue;
                if (count == cap) {
                    full = 1;
                    break;
                }
                out_pd[count] = i;
                out_gt[count] = gt_index[j];
                out_iou[count] = iou;
                count++;
            }
        }
        Py_END_ALLOW_THREADS
        if (full)
            PyErr_SetString(PyExc_ValueError, "frame_pairs: the output buffers are too small");
        else
            result = PyLong_FromSsize_t(count);
    }
    for (int i = 0; i < N_BUF; i++) PyBuffer_Release(&b[i]);
    return result;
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
    {"frame_pairs", frame_pairs, METH_VARARGS, "The eval's candidate (prediction, GT) pairs with IoU > 0."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_overlap_kernel", NULL, -1, methods, NULL, NULL, NULL,
                                    NULL};

PyMODINIT_FUNC PyInit__overlap_kernel(void) {
    PyObject *m = PyModule_Create(&module);
    /* iou3d.KERNEL_VERSION must equal this: bump both with any change to what overlap takes or computes. */
    if (m != NULL && PyModule_AddIntConstant(m, "VERSION", 4) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
