/* Typed buffer arguments of conquer's compiled kernels: a C-contiguous, aligned buffer of one item type,
   'd' float64, 'f' float32 or 'q' int64 (numpy's int64 is 'l' on LP64 platforms), else ValueError naming
   the argument. */
#ifndef CONQUER_BUFFERS_H
#define CONQUER_BUFFERS_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>

static int get_typed(PyObject *obj, Py_buffer *view, const char *name, int writable, char type, Py_ssize_t size) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return -1;
    const char *f = view->format ? view->format : "B";
    if (*f == '=' || *f == '@' || *f == '<') f++;
    char got = f[0] == 'l' && size == 8 ? 'q' : f[0];
    if (got != type || f[1] != '\0' || view->itemsize != size || (uintptr_t)view->buf % size) {
        PyErr_Format(PyExc_ValueError, "%s must be a C-contiguous, aligned %s buffer", name,
                     type == 'd' ? "float64" : type == 'f' ? "float32" : "int64");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* Typed buffers of several arguments: on failure the ones got are released and -1 returned. */
static int get_all(PyObject **objs, Py_buffer *views, int n, const char *const *names, const char *types,
                   int first_writable) {
    for (int i = 0; i < n; i++) {
        if (get_typed(objs[i], &views[i], names[i], i >= first_writable, types[i], types[i] == 'f' ? 4 : 8) < 0) {
            for (int k = 0; k < i; k++) PyBuffer_Release(&views[k]);
            return -1;
        }
    }
    return 0;
}

#endif
