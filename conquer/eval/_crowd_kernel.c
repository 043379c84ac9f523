/* The matching of crowds, components with several GTs: the compiled half of conquer.eval.crowd_matching.

   A crowd is matched once per distinct set of active predictions (a prefix of its predictions by score):
   a maximum-weight assignment of the prefix's rows to the GTs (the official matcher's Hungarian). The
   Python path calls scipy.optimize.linear_sum_assignment per solve: ~40 us of Python around each ~2 us
   solve (5,643 solves at WOD-val scale) and ~0.2 s to import scipy.optimize. No library solves many
   small assignment problems in one call, hence the C. Optional: without a compiler the Python path runs,
   to the same matches (the tests compare the two).

   The solver is the shortest augmenting path method (D. F. Crouse, "On implementing 2D rectangular
   assignment algorithms", IEEE TAES 2016), with scipy's conventions where optima tie: columns are scanned
   from the last, a free column wins a tie of path costs, a tall problem is solved transposed. The weights
   are integers (round(IoU * 1e6)), so every dual and path cost is exact in double precision.

   crowd_matches(row_off, col_off, edge_off [C + 1], row_pd, row_hi [R], col_gt [G], edge_row, edge_col,
   edge_weight [E] int64, edge_ha [E] float32, out_pd, out_gt, out_lo, out_hi [cap] int64, out_ha [cap]
   float32) -> matches written. Crowd c has rows row_off[c]..row_off[c+1] (its predictions, by score
   descending: row_pd, and the number of cutoffs each passes: row_hi, non-increasing), columns (its GTs:
   col_gt) and edges (crowd-local row and column, weight, heading accuracy). For each prefix of k rows that
   is the active set for the cutoffs [lo, hi) (hi = row_hi[k-1], lo = row_hi[k] or 0 for the last, hi > lo),
   each assigned (row, column) pair that is an edge is written as (prediction, GT, lo, hi, heading accuracy),
   by row. */

#include "../ops/_buffers.h"
#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    double *u, *v, *path_cost;
    Py_ssize_t *path, *row4col, *col4row, *remaining;
    char *row_seen, *col_seen;
} Solver;

static void solver_free(Solver *s) {
    free(s->u);
    free(s->v);
    free(s->path_cost);
    free(s->path);
    free(s->row4col);
    free(s->col4row);
    free(s->remaining);
    free(s->row_seen);
    free(s->col_seen);
}

/* Work buffers for problems of at most n rows and n columns; 0 when out of memory. */
static int solver_alloc(Solver *s, Py_ssize_t n) {
    memset(s, 0, sizeof *s);
    s->u = malloc(n * sizeof(double));
    s->v = malloc(n * sizeof(double));
    s->path_cost = malloc(n * sizeof(double));
    s->path = malloc(n * sizeof(Py_ssize_t));
    s->row4col = malloc(n * sizeof(Py_ssize_t));
    s->col4row = malloc(n * sizeof(Py_ssize_t));
    s->remaining = malloc(n * sizeof(Py_ssize_t));
    s->row_seen = malloc(n);
    s->col_seen = malloc(n);
    if (!s->u || !s->v || !s->path_cost || !s->path || !s->row4col || !s->col4row || !s->remaining ||
        !s->row_seen || !s->col_seen) {
        solver_free(s);
        return 0;
    }
    return 1;
}

/* The shortest augmenting path from row `start` (Crouse's Algorithm); returns its sink column and the
   path's cost in *min_val. Some column is free, as nr <= nc. */
static Py_ssize_t augmenting_path(Py_ssize_t nr, Py_ssize_t nc, const double *cost, Solver *s, Py_ssize_t start,
                                  double *min_val) {
    Py_ssize_t n_left = nc;
    for (Py_ssize_t k = 0; k < nc; k++) {
        s->remaining[k] = nc - 1 - k;
        s->path_cost[k] = INFINITY;
        s->col_seen[k] = 0;
    }
    memset(s->row_seen, 0, nr);
    double low_val = 0.0;
    Py_ssize_t i = start, sink = -1;
    while (sink < 0) {
        Py_ssize_t best = 0;
        double lowest = INFINITY;
        s->row_seen[i] = 1;
        for (Py_ssize_t k = 0; k < n_left; k++) {
            const Py_ssize_t j = s->remaining[k];
            const double r = low_val + cost[i * nc + j] - s->u[i] - s->v[j];
            if (r < s->path_cost[j]) {
                s->path[j] = i;
                s->path_cost[j] = r;
            }
            if (s->path_cost[j] < lowest || (s->path_cost[j] == lowest && s->row4col[j] < 0)) {
                lowest = s->path_cost[j];
                best = k;
            }
        }
        low_val = lowest;
        const Py_ssize_t j = s->remaining[best];
        if (s->row4col[j] < 0)
            sink = j;
        else
            i = s->row4col[j];
        s->col_seen[j] = 1;
        s->remaining[best] = s->remaining[--n_left];
    }
    *min_val = low_val;
    return sink;
}

/* Minimum-cost assignment of every row of cost [nr, nc] (nr <= nc) to a distinct column: s->col4row. */
static void assign_rows(Py_ssize_t nr, Py_ssize_t nc, const double *cost, Solver *s) {
    for (Py_ssize_t i = 0; i < nr; i++) s->u[i] = 0.0, s->col4row[i] = -1;
    for (Py_ssize_t j = 0; j < nc; j++) s->v[j] = 0.0, s->row4col[j] = -1;
    for (Py_ssize_t start = 0; start < nr; start++) {
        double min_val;
        Py_ssize_t j = augmenting_path(nr, nc, cost, s, start, &min_val);
        s->u[start] += min_val;
        for (Py_ssize_t i = 0; i < nr; i++)
            if (s->row_seen[i] && i != start) s->u[i] += min_val - s->path_cost[s->col4row[i]];
        for (Py_ssize_t k = 0; k < nc; k++)
            if (s->col_seen[k]) s->v[k] -= min_val - s->path_cost[k];
        for (;;) { /* augment along the path back to the start row */
            const Py_ssize_t i = s->path[j];
            s->row4col[j] = i;
            const Py_ssize_t held = s->col4row[i];
            s->col4row[i] = j;
            j = held;
            if (i == start) break;
        }
    }
}

enum { ROW_OFF, COL_OFF, EDGE_OFF, ROW_PD, ROW_HI, COL_GT, EDGE_ROW, EDGE_COL, EDGE_W, EDGE_HA,
       OUT_PD, OUT_GT, OUT_LO, OUT_HI, OUT_HA, N_BUF };

typedef struct {
    const int64_t *row_off, *col_off, *edge_off, *row_pd, *row_hi, *col_gt, *edge_row, *edge_col, *edge_w;
    const float *edge_ha;
    int64_t *out_pd, *out_gt, *out_lo, *out_hi;
    float *out_ha;
    Py_ssize_t cap;
} Crowds;

/* One crowd's matches from position `count` on; returns the new count, -1 if past cap. Work buffers: `cost`
   [nr * nc] (the negated weights), `cost_t` [nc * nr] (its transpose, for tall prefixes), `ha`, `edge`
   [nr * nc] and `match` [nr] (a row's column, -1). */
static Py_ssize_t crowd(const Crowds *c, Py_ssize_t k_crowd, Py_ssize_t count, Solver *s, double *cost,
                        double *cost_t, float *ha, char *edge, Py_ssize_t *match) {
    const Py_ssize_t r0 = c->row_off[k_crowd], nr = c->row_off[k_crowd + 1] - r0;
    const Py_ssize_t c0 = c->col_off[k_crowd], nc = c->col_off[k_crowd + 1] - c0;
    memset(edge, 0, nr * nc);
    for (Py_ssize_t i = 0; i < nr * nc; i++) cost[i] = -0.0;
    for (int64_t e = c->edge_off[k_crowd]; e < c->edge_off[k_crowd + 1]; e++) {
        const Py_ssize_t at = c->edge_row[e] * nc + c->edge_col[e];
        cost[at] = -(double)c->edge_w[e];
        ha[at] = c->edge_ha[e];
        edge[at] = 1;
    }
    for (Py_ssize_t k = 1; k <= nr; k++) {
        const int64_t hi = c->row_hi[r0 + k - 1], lo = k < nr ? c->row_hi[r0 + k] : 0;
        if (hi <= lo) continue;
        if (k <= nc) { /* rows 0..k-1 are the first k rows of cost */
            assign_rows(k, nc, cost, s);
            for (Py_ssize_t r = 0; r < k; r++) match[r] = s->col4row[r];
        } else { /* tall: the columns are assigned to rows */
            for (Py_ssize_t r = 0; r < k; r++) {
                match[r] = -1;
                for (Py_ssize_t j = 0; j < nc; j++) cost_t[j * k + r] = cost[r * nc + j];
            }
            assign_rows(nc, k, cost_t, s);
            for (Py_ssize_t j = 0; j < nc; j++) match[s->col4row[j]] = j;
        }
        for (Py_ssize_t r = 0; r < k; r++) {
            if (match[r] < 0 || !edge[r * nc + match[r]]) continue;
            if (count == c->cap) return -1;
            c->out_pd[count] = c->row_pd[r0 + r];
            c->out_gt[count] = c->col_gt[c0 + match[r]];
            c->out_lo[count] = lo;
            c->out_hi[count] = hi;
            c->out_ha[count] = ha[r * nc + match[r]];
            count++;
        }
    }
    return count;
}

/* The crowds' sizes are consistent with their offsets and every edge lies in its crowd's matrix; the largest
   side and the largest matrix of any crowd (the work buffers' sizes). */
static int crowds_ok(const Crowds *c, Py_ssize_t n_crowd, Py_ssize_t n_rows, Py_ssize_t n_cols, Py_ssize_t n_edges,
                     Py_ssize_t *max_dim, Py_ssize_t *max_cells) {
    *max_dim = 1;
    *max_cells = 1;
    if (c->row_off[0] != 0 || c->col_off[0] != 0 || c->edge_off[0] != 0 || c->row_off[n_crowd] != n_rows ||
        c->col_off[n_crowd] != n_cols || c->edge_off[n_crowd] != n_edges)
        return 0;
    for (Py_ssize_t k = 0; k < n_crowd; k++) {
        const int64_t nr = c->row_off[k + 1] - c->row_off[k], nc = c->col_off[k + 1] - c->col_off[k];
        if (nr < 1 || nc < 1 || c->edge_off[k + 1] < c->edge_off[k] || nr > 65536 || nc > 65536) return 0;
        if (nr > *max_dim) *max_dim = nr;
        if (nc > *max_dim) *max_dim = nc;
        if (nr * nc > *max_cells) *max_cells = nr * nc;
        for (int64_t e = c->edge_off[k]; e < c->edge_off[k + 1]; e++)
            if (c->edge_row[e] < 0 || c->edge_row[e] >= nr || c->edge_col[e] < 0 || c->edge_col[e] >= nc) return 0;
    }
    return 1;
}

static PyObject *crowd_matches(PyObject *Py_UNUSED(self), PyObject *args) {
    PyObject *objs[N_BUF];
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOOOOO", &objs[0], &objs[1], &objs[2], &objs[3], &objs[4], &objs[5],
                          &objs[6], &objs[7], &objs[8], &objs[9], &objs[10], &objs[11], &objs[12], &objs[13],
                          &objs[14]))
        return NULL;
    static const char *const names[N_BUF] = {"row_off", "col_off", "edge_off", "row_pd", "row_hi", "col_gt",
                                             "edge_row", "edge_col", "edge_weight", "edge_ha", "out_pd",
                                             "out_gt", "out_lo", "out_hi", "out_ha"};
    static const char types[N_BUF] = {'q', 'q', 'q', 'q', 'q', 'q', 'q', 'q', 'q', 'f', 'q', 'q', 'q', 'q', 'f'};
    Py_buffer b[N_BUF];
    if (get_all(objs, b, N_BUF, names, types, OUT_PD) < 0) return NULL;
    Crowds c = {b[ROW_OFF].buf, b[COL_OFF].buf, b[EDGE_OFF].buf, b[ROW_PD].buf, b[ROW_HI].buf, b[COL_GT].buf,
                b[EDGE_ROW].buf, b[EDGE_COL].buf, b[EDGE_W].buf, b[EDGE_HA].buf, b[OUT_PD].buf, b[OUT_GT].buf,
                b[OUT_LO].buf, b[OUT_HI].buf, b[OUT_HA].buf, b[OUT_PD].len / 8};
    const Py_ssize_t n_crowd = b[ROW_OFF].len / 8 - 1, n_rows = b[ROW_PD].len / 8, n_cols = b[COL_GT].len / 8;
    const Py_ssize_t n_edges = b[EDGE_ROW].len / 8;
    PyObject *result = NULL;
    Py_ssize_t max_dim = 1, max_cells = 1;
    if (n_crowd < 0 || b[COL_OFF].len != b[ROW_OFF].len || b[EDGE_OFF].len != b[ROW_OFF].len ||
        b[ROW_HI].len != n_rows * 8 || b[EDGE_COL].len != n_edges * 8 || b[EDGE_W].len != n_edges * 8 ||
        b[EDGE_HA].len != n_edges * 4 || b[OUT_GT].len != c.cap * 8 || b[OUT_LO].len != c.cap * 8 ||
        b[OUT_HI].len != c.cap * 8 || b[OUT_HA].len != c.cap * 4 ||
        !crowds_ok(&c, n_crowd, n_rows, n_cols, n_edges, &max_dim, &max_cells)) {
        PyErr_SetString(PyExc_ValueError, "crowd_matches: inconsistent shapes or offsets");
        goto done;
    }
    Solver s;
    /* a crowd's matrix and its transpose: nr * nc cells each (a tall one transposed is nc * k <= nr * nc) */
    double *cost = malloc(max_cells * sizeof(double)), *cost_t = malloc(max_cells * sizeof(double));
    float *ha = malloc(max_cells * sizeof(float));
    char *edge = malloc(max_cells);
    Py_ssize_t *match = malloc(max_dim * sizeof(Py_ssize_t));
    Py_ssize_t count = 0;
    if (!cost || !cost_t || !ha || !edge || !match || !solver_alloc(&s, max_dim)) {
        PyErr_NoMemory();
    } else {
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t k = 0; k < n_crowd && count >= 0; k++) count = crowd(&c, k, count, &s, cost, cost_t, ha, edge, match);
        Py_END_ALLOW_THREADS
        solver_free(&s);
        if (count < 0)
            PyErr_SetString(PyExc_ValueError, "crowd_matches: the output buffers are too small");
        else
            result = PyLong_FromSsize_t(count);
    }
    free(cost);
    free(cost_t);
    free(ha);
    free(edge);
    free(match);
done:
    for (int i = 0; i < N_BUF; i++) PyBuffer_Release(&b[i]);
    return result;
}

static PyMethodDef methods[] = {
    {"crowd_matches", crowd_matches, METH_VARARGS, "The matches of every crowd at each of its active sets."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_crowd_kernel", NULL, -1, methods, NULL, NULL, NULL,
                                    NULL};

PyMODINIT_FUNC PyInit__crowd_kernel(void) {
    PyObject *m = PyModule_Create(&module);
    /* crowd_matching.KERNEL_VERSION must equal this: bump both with any change to what it takes or gives. */
    if (m != NULL && PyModule_AddIntConstant(m, "VERSION", 1) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
