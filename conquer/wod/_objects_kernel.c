/* WOD ``Objects`` files -> columns, in one pass over the bytes: the compiled half of conquer.wod.objects_file.

   An ``Objects`` file (metrics.proto: every WOD detector's prediction export, and the official metric's
   ground truth) is one message of ``repeated Object objects = 1``: ~100 bytes per object, ~2.4M objects
   for WOD val. The protobuf library parses it in C (~0.3 s per million objects) but hands the fields out
   one Python attribute at a time (~0.25 s per million objects per field, ~3 s for the twelve read here),
   and no library decodes a repeated message into arrays. This decoder reads each byte once and writes
   the columns directly (~0.1 s per million objects). It is an optional build: without a compiler
   conquer reads the file through the protobuf library, to the same columns (the tests compare the two).

   decode(data, final, ids) reads the top-level records of ``data`` (which starts at a record boundary) to
   the last complete one: field 1 records are objects, other fields are skipped. A record
   that runs past the end is left for the next call (streaming), or, with ``final``, is an error.
   Returns (end, n, runs, box, score, type, difficulty, num_points, present, run_start, run_timestamp,
   run_ctx_offsets, run_ctx_bytes, id_offsets, id_bytes): ``end`` the byte after the last record read, ``n``
   objects, then bytearrays of float32 [n, 7] (x, y, z, length, width, height, heading: the proto's doubles
   rounded as numpy's astype rounds them, the metric's precision), float32 [n] (score, 1.0 when absent, the
   proto's default), int32 [n] (type, detection_difficulty_level, num_lidar_points_in_box) and uint8 [n]
   (PRESENT_* bits). Context name and timestamp are given per run (consecutive objects of one frame, as a
   detector writes them: one frame id per run rather than per object, ~50x fewer at WOD scale): int64
   [runs + 1] the objects each run starts at (the last ``n``), int64 [runs] frame_timestamp_micros, and
   context_name as an Arrow string column (int32 offsets [runs + 1] and their bytes). object.id as such a
   column over the objects [n] when ``ids``, else None twice. Proto semantics: of a scalar or string
   field given twice the last wins, a message field given twice is merged; unknown fields are skipped by
   wire type. A malformed object raises ValueError naming the object and the byte. */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#define PRESENT_LABEL 1
#define PRESENT_BOX 2
#define PRESENT_CONTEXT 4
#define PRESENT_TIMESTAMP 8
#define PRESENT_TYPE 16

typedef struct {
    const uint8_t *p, *end;
} Cursor;

/* A varint at c->p (at most 10 bytes); 0, or -1 when it runs past ``end`` or is longer. */
static int varint(Cursor *c, uint64_t *out) {
    uint64_t v = 0;
    for (int shift = 0; shift < 70; shift += 7) {
        if (c->p >= c->end) return -1;
        const uint8_t b = *c->p++;
        v |= (uint64_t)(b & 0x7f) << shift;
        if (!(b & 0x80)) {
            *out = v;
            return 0;
        }
    }
    return -1;
}

/* The next field's number and wire type; 0, or -1 when its key runs past the end. */
static int next_key(Cursor *c, unsigned *field, unsigned *wire) {
    uint64_t key;
    if (varint(c, &key) < 0) return -1;
    *field = (unsigned)(key >> 3);
    *wire = (unsigned)(key & 7);
    return 0;
}

/* Skips the value of a field of ``wire`` type; 0, or -1 (past the end, or a group / unknown wire type). */
static int skip(Cursor *c, unsigned wire) {
    uint64_t n;
    switch (wire) {
        case 0: return varint(c, &n);
        case 1: n = 8; break;
        case 5: n = 4; break;
        case 2:
            if (varint(c, &n) < 0) return -1;
            break;
        default: return -1;
    }
    if (n > (uint64_t)(c->end - c->p)) return -1;
    c->p += n;
    return 0;
}

/* A length-delimited field's body as a cursor; 0, or -1 when it runs past the end. */
static int body(Cursor *c, Cursor *inner) {
    uint64_t n;
    if (varint(c, &n) < 0 || n > (uint64_t)(c->end - c->p)) return -1;
    inner->p = c->p;
    inner->end = c->p + n;
    c->p += n;
    return 0;
}

static double load_f64(const uint8_t *p) {
    double x;
    memcpy(&x, p, sizeof x); /* the wire is little-endian, as every platform conquer builds on */
    return x;
}

/* Label.Box: center_x 1, center_y 2, center_z 3, width 4, length 5, height 6, heading 7 (doubles) ->
   box[0..6] in x, y, z, length, width, height, heading order. */
static const int BOX_SLOT[8] = {-1, 0, 1, 2, 4, 3, 5, 6};

static int read_box(Cursor c, double box[7]) {
    while (c.p < c.end) {
        unsigned field, wire;
        if (next_key(&c, &field, &wire) < 0) return -1;
        if (field >= 1 && field <= 7 && wire == 1) {
            if (c.end - c.p < 8) return -1;
            box[BOX_SLOT[field]] = load_f64(c.p);
            c.p += 8;
        } else if (skip(&c, wire) < 0) {
            return -1;
        }
    }
    return 0;
}

typedef struct {
    float *box;
    float *score;
    int32_t *type, *difficulty, *num_points;
    uint8_t *present;
    int64_t *run_start, *run_ts;
    int32_t *run_ctx_off, *id_off; /* id_off NULL: ids not read */
    uint8_t *ctx_bytes, *id_bytes;
    Py_ssize_t runs;             /* runs closed so far */
    Py_ssize_t ctx_len, id_len;  /* bytes written so far (ctx: with the current object's, not yet kept) */
    double cur_box[7];           /* the current object's box and timestamp, as the wire gives them */
    int64_t cur_ts;
} Columns;

/* A string field written at ``start``: the last one given wins, so it replaces what the object wrote before. */
static void put_string(Cursor s, uint8_t *bytes, Py_ssize_t start, Py_ssize_t *len) {
    const Py_ssize_t n = s.end - s.p;
    *len = start + n;
    memcpy(bytes + start, s.p, (size_t)n);
}

/* Object ``i`` read: its box rounded to float32, and it joins the open run when its context name and
   timestamp (and whether each is present) equal the run's, else it opens a new run. */
static void close_object(Columns *col, Py_ssize_t i) {
    for (int k = 0; k < 7; k++) col->box[7 * i + k] = (float)col->cur_box[k];
    const uint8_t bits = col->present[i] & (PRESENT_CONTEXT | PRESENT_TIMESTAMP);
    const Py_ssize_t slot = col->run_ctx_off[col->runs], len = col->ctx_len - slot;
    if (col->runs > 0) {
        const Py_ssize_t r = col->runs - 1, prev = col->run_ctx_off[r];
        const uint8_t prev_bits = col->present[col->run_start[r]] & (PRESENT_CONTEXT | PRESENT_TIMESTAMP);
        if (bits == prev_bits && col->cur_ts == col->run_ts[r] && len == slot - prev &&
            memcmp(col->ctx_bytes + prev, col->ctx_bytes + slot, (size_t)len) == 0) {
            col->ctx_len = slot; /* the run's bytes stand for this object's */
            return;
        }
    }
    col->run_start[col->runs] = i;
    col->run_ts[col->runs] = col->cur_ts;
    col->runs++;
    col->run_ctx_off[col->runs] = (int32_t)col->ctx_len;
}

static int read_label(Cursor c, Columns *col, Py_ssize_t i) {
    col->present[i] |= PRESENT_LABEL;
    while (c.p < c.end) {
        uint64_t v;
        unsigned field, wire;
        Cursor inner;
        if (next_key(&c, &field, &wire) < 0) return -1;
        if (field == 1 && wire == 2) {
            if (body(&c, &inner) < 0 || read_box(inner, col->cur_box) < 0) return -1;
            col->present[i] |= PRESENT_BOX;
        } else if ((field == 3 || field == 5 || field == 7) && wire == 0) {
            if (varint(&c, &v) < 0) return -1;
            /* int32 / enum: the low 32 bits, as the protobuf library reads them (negatives are 10 bytes). The
               enums are proto2's closed ones: a value outside Label.Type (0..4) or DifficultyLevel (0..2)
               is an unknown field to the library (and to the official tool), so it sets nothing here. */
            const int32_t x = (int32_t)(uint32_t)v;
            if (field == 3) {
                if (x >= 0 && x <= 4) {
                    col->type[i] = x;
                    col->present[i] |= PRESENT_TYPE;
                }
            } else if (field == 5) {
                if (x >= 0 && x <= 2) col->difficulty[i] = x;
            } else {
                col->num_points[i] = x;
            }
        } else if (field == 4 && wire == 2) {
            if (body(&c, &inner) < 0) return -1;
            if (col->id_off != NULL) put_string(inner, col->id_bytes, col->id_off[i], &col->id_len);
        } else if (skip(&c, wire) < 0) {
            return -1;
        }
    }
    return 0;
}

static int read_object(Cursor c, Columns *col, Py_ssize_t i) {
    while (c.p < c.end) {
        uint64_t v;
        unsigned field, wire;
        Cursor inner;
        if (next_key(&c, &field, &wire) < 0) return -1;
        if (field == 1 && wire == 2) {
            if (body(&c, &inner) < 0 || read_label(inner, col, i) < 0) return -1;
        } else if (field == 2 && wire == 5) {
            if (c.end - c.p < 4) return -1;
            memcpy(&col->score[i], c.p, 4);
            c.p += 4;
        } else if (field == 4 && wire == 2) {
            if (body(&c, &inner) < 0) return -1;
            put_string(inner, col->ctx_bytes, col->run_ctx_off[col->runs], &col->ctx_len);
            col->present[i] |= PRESENT_CONTEXT;
        } else if (field == 5 && wire == 0) {
            if (varint(&c, &v) < 0) return -1;
            col->cur_ts = (int64_t)v;
            col->present[i] |= PRESENT_TIMESTAMP;
        } else if (skip(&c, wire) < 0) {
            return -1;
        }
    }
    return 0;
}

/* The top-level records: counts field-1 records and their bytes up to the last complete
   record; -1 for a key that is not a valid length-delimited field 1 or a skippable other field. */
static int scan(const uint8_t *data, Py_ssize_t size, Py_ssize_t *end, Py_ssize_t *n,
                Py_ssize_t *bytes, Py_ssize_t *bad_at) {
    Cursor c = {data, data + size};
    *n = 0;
    *bytes = 0;
    *end = 0;
    while (c.p < c.end) {
        const uint8_t *record = c.p;
        unsigned field, wire;
        if (next_key(&c, &field, &wire) < 0) break; /* incomplete key: the next call's */
        if (field == 0 || wire == 3 || wire == 4 || wire == 6 || wire == 7) {
            *bad_at = record - data;
            return -1;
        }
        if (skip(&c, wire) < 0) break; /* runs past the end */
        if (field == 1) {
            if (wire != 2) {
                *bad_at = record - data;
                return -1;
            }
            (*n)++;
            *bytes += c.p - record;
        }
        *end = c.p - data;
    }
    return 0;
}

/* A bytearray of ``n`` items, not initialised: the decoder writes each item before anything reads it. */
static PyObject *new_column(Py_ssize_t n, Py_ssize_t itemsize, char **buf) {
    if (n > PY_SSIZE_T_MAX / itemsize) return PyErr_NoMemory();
    PyObject *b = PyByteArray_FromStringAndSize(NULL, n * itemsize);
    if (b != NULL) *buf = PyByteArray_AS_STRING(b);
    return b;
}

#define N_COLUMNS 12

static PyObject *decode(PyObject *Py_UNUSED(self), PyObject *args) {
    Py_buffer view;
    int final, ids;
    if (!PyArg_ParseTuple(args, "y*pp", &view, &final, &ids)) return NULL;
    const uint8_t *data = (const uint8_t *)view.buf;
    const Py_ssize_t size = view.len;
    PyObject *cols[N_COLUMNS] = {NULL};
    PyObject *result = NULL;
    Py_ssize_t end, n, bytes, bad_at = -1;
    if (scan(data, size, &end, &n, &bytes, &bad_at) < 0) {
        PyErr_Format(PyExc_ValueError, "byte %zd: not an Objects record (bad field key)", bad_at);
        goto done;
    }
    if (final && end < size) {
        PyErr_Format(PyExc_ValueError, "byte %zd: the last record runs past the end of the file (%zd bytes): "
                     "truncated", end, size);
        goto done;
    }
    if (bytes > INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "a chunk of over 2 GiB of objects: read it in smaller chunks");
        goto done;
    }
    /* box, score, type, difficulty, num_points, present, run_start, run_ts, run_ctx_off, ctx_bytes, id_off,
       id_bytes; runs are at most the objects, string bytes at most the records' bytes */
    static const Py_ssize_t item[N_COLUMNS] = {28, 4, 4, 4, 4, 1, 8, 8, 4, 1, 4, 1};
    const Py_ssize_t len[N_COLUMNS] = {n, n, n, n, n, n, n + 1, n, n + 1, bytes, n + 1, bytes};
    char *buf[N_COLUMNS];
    for (int k = 0; k < N_COLUMNS; k++) {
        if (k >= 10 && !ids) {
            buf[k] = NULL;
            continue;
        }
        cols[k] = new_column(len[k], item[k], &buf[k]);
        if (cols[k] == NULL) goto done;
    }
    Columns col = {(float *)buf[0], (float *)buf[1], (int32_t *)buf[2], (int32_t *)buf[3], (int32_t *)buf[4],
                   (uint8_t *)buf[5], (int64_t *)buf[6], (int64_t *)buf[7], (int32_t *)buf[8], (int32_t *)buf[10],
                   (uint8_t *)buf[9], (uint8_t *)buf[11], 0, 0, 0, {0}, 0};
    col.run_ctx_off[0] = 0;
    if (ids) col.id_off[0] = 0;
    Py_ssize_t i = 0, failed = -1, failed_at = 0;
    Py_BEGIN_ALLOW_THREADS
    Cursor c = {data, data + end};
    while (c.p < c.end) {
        const uint8_t *record = c.p;
        uint64_t key = 0;
        Cursor inner;
        varint(&c, &key); /* scan() checked every record */
        if ((key >> 3) != 1) {
            skip(&c, (unsigned)(key & 7));
            continue;
        }
        body(&c, &inner);
        col.score[i] = 1.0f;
        col.type[i] = col.difficulty[i] = col.num_points[i] = 0;
        col.present[i] = 0;
        memset(col.cur_box, 0, sizeof col.cur_box);
        col.cur_ts = 0;
        col.ctx_len = col.run_ctx_off[col.runs];
        if (read_object(inner, &col, i) < 0) {
            failed = i;
            failed_at = record - data;
            break;
        }
        close_object(&col, i);
        i++;
        if (ids) col.id_off[i] = (int32_t)col.id_len;
    }
    if (failed < 0) col.run_start[col.runs] = n;
    Py_END_ALLOW_THREADS
    if (failed >= 0) {
        PyErr_Format(PyExc_ValueError, "object %zd (byte %zd): malformed (a field runs past the object's end, a "
                     "varint over 10 bytes, or a group)", failed, failed_at);
        goto done;
    }
    if (PyByteArray_Resize(cols[6], (col.runs + 1) * 8) < 0 || PyByteArray_Resize(cols[7], col.runs * 8) < 0 ||
        PyByteArray_Resize(cols[8], (col.runs + 1) * 4) < 0 ||
        PyByteArray_Resize(cols[9], col.run_ctx_off[col.runs]) < 0 ||
        (ids && PyByteArray_Resize(cols[11], col.id_len) < 0))
        goto done;
    result = Py_BuildValue("(nnnOOOOOOOOOOOO)", end, n, col.runs, cols[0], cols[1], cols[2], cols[3], cols[4],
                           cols[5], cols[6], cols[7], cols[8], cols[9], ids ? cols[10] : Py_None,
                           ids ? cols[11] : Py_None);
done:
    for (int k = 0; k < N_COLUMNS; k++) Py_XDECREF(cols[k]);
    PyBuffer_Release(&view);
    return result;
}

static PyMethodDef methods[] = {
    {"decode", decode, METH_VARARGS, "Decode the complete top-level records of an Objects file into columns."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_objects_kernel", NULL, -1, methods};

PyMODINIT_FUNC PyInit__objects_kernel(void) {
    PyObject *m = PyModule_Create(&module);
    /* objects_file.KERNEL_VERSION must equal this: bump both with any change to what decode takes or gives. */
    if (m != NULL && PyModule_AddIntConstant(m, "VERSION", 4) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
