/*
 * The hot call of the native engine as a CPython extension type (rtalloc.core.native.engine):
 * Caller(problem, settings, state, result_class, statuses)(tau, zeta_prev, budget) runs
 * rtalloc_solve on the C structs owned by the Python side (passed as addresses) and returns the
 * AllocationResult directly, so a call costs one vectorcall, two buffer reads, one new array
 * and the result object. Built into the same shared object as the allocator, so ctypes and this
 * module share one OSQP workspace.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h> /* first: it sets the POSIX feature macros (clock_gettime) */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>

#include "rtalloc_embedded.h"

typedef struct {
  PyObject_HEAD vectorcallfunc vectorcall;
  rtalloc_problem *problem;
  rtalloc_settings *settings;
  rtalloc_state *state;
  PyObject *result_class;
  PyObject *statuses; /* tuple indexed by status code */
} Caller;

static int read_vector(PyObject *o, npy_intp n, double *out, const char *name) {
  PyArrayObject *a = (PyArrayObject *)o;
  npy_intp k;
  if (!PyArray_Check(o) || PyArray_TYPE(a) != NPY_DOUBLE || PyArray_NDIM(a) != 1 ||
      PyArray_DIM(a, 0) != n) {
    PyErr_Format(PyExc_TypeError, "%s must be a float64 array of shape (%d,)", name, (int)n);
    return 0;
  }
  for (k = 0; k < n; ++k) out[k] = *(double *)PyArray_GETPTR1(a, k);
  return 1;
}

double rtalloc_monotonic(void); /* rtalloc_timing.c, in the same shared object */

static PyObject *caller_call(PyObject *self_, PyObject *const *args, size_t nargsf,
                             PyObject *kwnames) {
  Caller *self = (Caller *)self_;
  Py_ssize_t nargs = PyVectorcall_NARGS(nargsf);
  double tau[3], prev[4], out[4], budget, t0;
  rtalloc_info info;
  npy_intp dims[1] = {4};
  PyObject *zeta, *result, *fields[9];
  int code, k;
  if (nargs != 3 || kwnames) {
    PyErr_SetString(PyExc_TypeError, "Caller(tau, zeta_prev, budget)");
    return NULL;
  }
  if (!read_vector(args[0], 3, tau, "tau") || !read_vector(args[1], 4, prev, "zeta_prev"))
    return NULL;
  budget = PyFloat_AsDouble(args[2]);
  if (budget == -1.0 && PyErr_Occurred()) return NULL;
  t0 = rtalloc_monotonic();
  code = rtalloc_solve(self->problem, self->settings, self->state, tau, prev, budget, out, &info);
  zeta = PyArray_SimpleNew(1, dims, NPY_DOUBLE);
  if (!zeta) return NULL;
  for (k = 0; k < 4; ++k) ((double *)PyArray_DATA((PyArrayObject *)zeta))[k] = out[k];
  fields[0] = zeta;
  fields[1] = PyTuple_GET_ITEM(self->statuses, code);
  Py_INCREF(fields[1]);
  fields[2] = PyLong_FromLong(info.iterations);
  fields[3] = PyLong_FromLong(info.qp_iterations);
  fields[4] = PyLong_FromLong(info.function_evaluations);
  fields[5] = PyFloat_FromDouble(info.residual);
  fields[6] = PyFloat_FromDouble(info.optimality);
  fields[7] = PyFloat_FromDouble(rtalloc_monotonic() - t0);
  fields[8] = info.box_relaxed ? Py_True : Py_False;
  Py_INCREF(fields[8]);
  result = NULL;
  for (k = 2; k < 8; ++k)
    if (!fields[k]) goto done;
  result = PyObject_Vectorcall(self->result_class, fields, 9, NULL);
done:
  for (k = 0; k < 9; ++k) Py_XDECREF(fields[k]);
  return result;
}

static int caller_init(PyObject *self_, PyObject *args, PyObject *kw) {
  Caller *self = (Caller *)self_;
  unsigned long long p, s, st;
  PyObject *cls, *statuses;
  (void)kw;
  if (!PyArg_ParseTuple(args, "KKKOO!", &p, &s, &st, &cls, &PyTuple_Type, &statuses)) return -1;
  if (PyTuple_GET_SIZE(statuses) < RTALLOC_STATUS_FALLBACK + 1) {
    PyErr_SetString(PyExc_ValueError, "statuses must cover every status code");
    return -1;
  }
  self->problem = (rtalloc_problem *)(uintptr_t)p;
  self->settings = (rtalloc_settings *)(uintptr_t)s;
  self->state = (rtalloc_state *)(uintptr_t)st;
  Py_INCREF(cls);
  Py_INCREF(statuses);
  Py_XSETREF(self->result_class, cls);
  Py_XSETREF(self->statuses, statuses);
  self->vectorcall = caller_call;
  return 0;
}

static void caller_dealloc(PyObject *self_) {
  Caller *self = (Caller *)self_;
  Py_XDECREF(self->result_class);
  Py_XDECREF(self->statuses);
  Py_TYPE(self_)->tp_free(self_);
}

static PyTypeObject CallerType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "_rtalloc_native.Caller",
    .tp_basicsize = sizeof(Caller),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_VECTORCALL,
    .tp_vectorcall_offset = offsetof(Caller, vectorcall),
    .tp_call = PyVectorcall_Call,
    .tp_new = PyType_GenericNew,
    .tp_init = caller_init,
    .tp_dealloc = caller_dealloc,
    .tp_doc = "Caller(problem_addr, settings_addr, state_addr, result_class, statuses)",
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_rtalloc_native", "The native SQP's hot call.", -1, NULL,
    NULL,                  NULL,              NULL,                         NULL};

PyMODINIT_FUNC PyInit__rtalloc_native(void) {
  PyObject *m;
  import_array();
  if (PyType_Ready(&CallerType) < 0) return NULL;
  m = PyModule_Create(&module);
  if (!m) return NULL;
  Py_INCREF(&CallerType);
  if (PyModule_AddObject(m, "Caller", (PyObject *)&CallerType) < 0) {
    Py_DECREF(&CallerType);
    Py_DECREF(m);
    return NULL;
  }
  return m;
}
