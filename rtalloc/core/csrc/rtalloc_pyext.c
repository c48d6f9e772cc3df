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
#include "rtalloc_flight.h"
#include "rtalloc_rtloop.h"

#ifndef RTALLOC_SOURCE_DIGEST
#define RTALLOC_SOURCE_DIGEST "unknown"
#endif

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

/* The C compiler's layout of the structs the Python side mirrors with ctypes:
 * {struct: (sizeof, {field: offsetof})}, for the layout test (tests/test_native_build.py). */
#define FIELD(T, f) Py_BuildValue("sn", #f, (Py_ssize_t)offsetof(T, f))
static PyObject *struct_layout(const char *name, Py_ssize_t size, PyObject **fields, int n) {
  PyObject *d = PyDict_New(), *out;
  int k;
  if (!d) return NULL;
  for (k = 0; k < n; ++k) {
    if (!fields[k] || PyDict_SetItem(d, PyTuple_GET_ITEM(fields[k], 0),
                                     PyTuple_GET_ITEM(fields[k], 1)) < 0) {
      for (; k < n; ++k) Py_XDECREF(fields[k]);
      Py_DECREF(d);
      return NULL;
    }
    Py_DECREF(fields[k]);
  }
  out = Py_BuildValue("s(nN)", name, size, d);
  return out;
}

static PyObject *layout(PyObject *self, PyObject *unused) {
  PyObject *problem[] = {
      FIELD(rtalloc_problem, mass),       FIELD(rtalloc_problem, g),
      FIELD(rtalloc_problem, hover_thrust), FIELD(rtalloc_problem, lower),
      FIELD(rtalloc_problem, upper),      FIELD(rtalloc_problem, rate),
      FIELD(rtalloc_problem, fixed_yaw),  FIELD(rtalloc_problem, yaw),
      FIELD(rtalloc_problem, weight),     FIELD(rtalloc_problem, yaw_weight),
      FIELD(rtalloc_problem, yaw_target), FIELD(rtalloc_problem, max_acceleration)};
  PyObject *settings[] = {FIELD(rtalloc_settings, max_iterations),
                          FIELD(rtalloc_settings, max_function_evaluations),
                          FIELD(rtalloc_settings, stall_iterations),
                          FIELD(rtalloc_settings, hessian),
                          FIELD(rtalloc_settings, interior_step),
                          FIELD(rtalloc_settings, active_set_guess),
                          FIELD(rtalloc_settings, second_order),
                          FIELD(rtalloc_settings, predicted_start),
                          FIELD(rtalloc_settings, optimality_tolerance),
                          FIELD(rtalloc_settings, function_tolerance),
                          FIELD(rtalloc_settings, constraint_tolerance),
                          FIELD(rtalloc_settings, step_tolerance),
                          FIELD(rtalloc_settings, armijo),
                          FIELD(rtalloc_settings, backtrack),
                          FIELD(rtalloc_settings, refine_tolerance)};
  PyObject *state[] = {FIELD(rtalloc_state, side),      FIELD(rtalloc_state, qp_x),
                       FIELD(rtalloc_state, qp_y),      FIELD(rtalloc_state, qp_rho),
                       FIELD(rtalloc_state, clock),     FIELD(rtalloc_state, last_prev),
                       FIELD(rtalloc_state, last_out),  FIELD(rtalloc_state, have_last)};
  PyObject *info[] = {FIELD(rtalloc_info, status),       FIELD(rtalloc_info, iterations),
                      FIELD(rtalloc_info, qp_iterations), FIELD(rtalloc_info, qp_calls),
                      FIELD(rtalloc_info, function_evaluations),
                      FIELD(rtalloc_info, box_relaxed),   FIELD(rtalloc_info, residual),
                      FIELD(rtalloc_info, optimality)};
  PyObject *flight_fields[] = {
      FIELD(rtalloc_flight, mass),
      FIELD(rtalloc_flight, g),
      FIELD(rtalloc_flight, thrust_factor),
      FIELD(rtalloc_flight, lb),
      FIELD(rtalloc_flight, drag_factor),
      FIELD(rtalloc_flight, Ixx),
      FIELD(rtalloc_flight, Iyy),
      FIELD(rtalloc_flight, Izz),
      FIELD(rtalloc_flight, rotor_inertia),
      FIELD(rtalloc_flight, w2_min),
      FIELD(rtalloc_flight, w2_max),
      FIELD(rtalloc_flight, physics_dt),
      FIELD(rtalloc_flight, inv_tm),
      FIELD(rtalloc_flight, c1),
      FIELD(rtalloc_flight, c2),
      FIELD(rtalloc_flight, ground),
      FIELD(rtalloc_flight, inertia),
      FIELD(rtalloc_flight, pos_kp),
      FIELD(rtalloc_flight, pos_ki),
      FIELD(rtalloc_flight, pos_kd),
      FIELD(rtalloc_flight, pos_limit),
      FIELD(rtalloc_flight, control_period),
      FIELD(rtalloc_flight, att_kp),
      FIELD(rtalloc_flight, att_ki),
      FIELD(rtalloc_flight, att_kd),
      FIELD(rtalloc_flight, att_limit),
      FIELD(rtalloc_flight, attitude_period),
      FIELD(rtalloc_flight, n_att),
      FIELD(rtalloc_flight, n_phys),
      FIELD(rtalloc_flight, saturation_tolerance),
      FIELD(rtalloc_flight, anti_windup),
      FIELD(rtalloc_flight, tracking_gain),
      FIELD(rtalloc_flight, allocator),
      FIELD(rtalloc_flight, alloc_mass),
      FIELD(rtalloc_flight, alloc_g),
      FIELD(rtalloc_flight, yaw),
      FIELD(rtalloc_flight, lower),
      FIELD(rtalloc_flight, upper),
      FIELD(rtalloc_flight, rate),
      FIELD(rtalloc_flight, tilt_max),
      FIELD(rtalloc_flight, problem),
      FIELD(rtalloc_flight, settings),
      FIELD(rtalloc_flight, state),
      FIELD(rtalloc_flight, zeta0),
      FIELD(rtalloc_flight, x0),
      FIELD(rtalloc_flight, n),
      FIELD(rtalloc_flight, ring),
      FIELD(rtalloc_flight, ref),
      FIELD(rtalloc_flight, wind),
      FIELD(rtalloc_flight, noise),
      FIELD(rtalloc_flight, position_noise),
      FIELD(rtalloc_flight, velocity_noise),
      FIELD(rtalloc_flight, attitude_noise),
      FIELD(rtalloc_flight, rate_noise),
      FIELD(rtalloc_flight, position_bias),
      FIELD(rtalloc_flight, velocity_bias),
      FIELD(rtalloc_flight, attitude_bias),
      FIELD(rtalloc_flight, rate_bias),
      FIELD(rtalloc_flight, delay_samples),
  };
  PyObject *flight_log_fields[] = {
      FIELD(rtalloc_flight_log, t),
      FIELD(rtalloc_flight_log, position),
      FIELD(rtalloc_flight_log, velocity),
      FIELD(rtalloc_flight_log, position_ref),
      FIELD(rtalloc_flight_log, velocity_ref),
      FIELD(rtalloc_flight_log, attitude),
      FIELD(rtalloc_flight_log, body_rates),
      FIELD(rtalloc_flight_log, zeta),
      FIELD(rtalloc_flight_log, tau),
      FIELD(rtalloc_flight_log, controls),
      FIELD(rtalloc_flight_log, rotor_speeds),
      FIELD(rtalloc_flight_log, residual),
      FIELD(rtalloc_flight_log, solve_time),
      FIELD(rtalloc_flight_log, iterations),
      FIELD(rtalloc_flight_log, qp_iterations),
      FIELD(rtalloc_flight_log, status),
  };
  PyObject *flight_state_fields[] = {
      FIELD(rtalloc_flight_state, x),
      FIELD(rtalloc_flight_state, xi),
      FIELD(rtalloc_flight_state, stale),
      FIELD(rtalloc_flight_state, cmd),
      FIELD(rtalloc_flight_state, wind),
      FIELD(rtalloc_flight_state, rotors_saturated),
      FIELD(rtalloc_flight_state, landed),
      FIELD(rtalloc_flight_state, zeta),
      FIELD(rtalloc_flight_state, pos_int),
      FIELD(rtalloc_flight_state, att_int),
      FIELD(rtalloc_flight_state, saturated),
      FIELD(rtalloc_flight_state, excess),
      FIELD(rtalloc_flight_state, line),
      FIELD(rtalloc_flight_state, line_len),
      FIELD(rtalloc_flight_state, line_head),
      FIELD(rtalloc_flight_state, k),
  };
  PyObject *rtloop_config_fields[] = {
      FIELD(rtalloc_rtloop_config, flight),
      FIELD(rtalloc_rtloop_config, state),
      FIELD(rtalloc_rtloop_config, log),
      FIELD(rtalloc_rtloop_config, row_sample),
      FIELD(rtalloc_rtloop_config, period),
      FIELD(rtalloc_rtloop_config, start_delay),
      FIELD(rtalloc_rtloop_config, duration),
      FIELD(rtalloc_rtloop_config, max_steps),
      FIELD(rtalloc_rtloop_config, budget),
      FIELD(rtalloc_rtloop_config, floor),
      FIELD(rtalloc_rtloop_config, spin),
      FIELD(rtalloc_rtloop_config, samples),
      FIELD(rtalloc_rtloop_config, lateness),
      FIELD(rtalloc_rtloop_config, compute),
      FIELD(rtalloc_rtloop_config, capacity),
      FIELD(rtalloc_rtloop_config, priority),
      FIELD(rtalloc_rtloop_config, cpu),
      FIELD(rtalloc_rtloop_config, costs),
      FIELD(rtalloc_rtloop_config, n_costs),
  };
  PyObject *rtloop_stats_fields[] = {
      FIELD(rtalloc_rtloop_stats, steps),
      FIELD(rtalloc_rtloop_stats, missed),
      FIELD(rtalloc_rtloop_stats, skipped),
      FIELD(rtalloc_rtloop_stats, held),
      FIELD(rtalloc_rtloop_stats, starved),
      FIELD(rtalloc_rtloop_stats, overwritten),
      FIELD(rtalloc_rtloop_stats, lateness_max),
      FIELD(rtalloc_rtloop_stats, compute_max),
      FIELD(rtalloc_rtloop_stats, wall_time),
      FIELD(rtalloc_rtloop_stats, k),
      FIELD(rtalloc_rtloop_stats, running),
      FIELD(rtalloc_rtloop_stats, end),
      FIELD(rtalloc_rtloop_stats, priority),
      FIELD(rtalloc_rtloop_stats, cpu),
      FIELD(rtalloc_rtloop_stats, priority_error),
      FIELD(rtalloc_rtloop_stats, cpu_error),
  };
  PyObject *items[9], *result;
  int k;
  (void)self;
  (void)unused;
#define LAYOUT(i, T, arr) items[i] = struct_layout(#T, sizeof(T), arr, (int)(sizeof arr / sizeof *arr))
  LAYOUT(0, rtalloc_problem, problem);
  LAYOUT(1, rtalloc_settings, settings);
  LAYOUT(2, rtalloc_state, state);
  LAYOUT(3, rtalloc_info, info);
  LAYOUT(4, rtalloc_flight, flight_fields);
  LAYOUT(5, rtalloc_flight_log, flight_log_fields);
  LAYOUT(6, rtalloc_flight_state, flight_state_fields);
  LAYOUT(7, rtalloc_rtloop_config, rtloop_config_fields);
  LAYOUT(8, rtalloc_rtloop_stats, rtloop_stats_fields);
#undef LAYOUT
  result = PyDict_New();
  for (k = 0; k < 9; ++k) {
    if (!result || !items[k] ||
        PyDict_SetItem(result, PyTuple_GET_ITEM(items[k], 0), PyTuple_GET_ITEM(items[k], 1)) < 0) {
      Py_XDECREF(result);
      result = NULL;
    }
  }
  for (k = 0; k < 9; ++k) Py_XDECREF(items[k]);
  return result;
}

static PyMethodDef methods[] = {
    {"layout", layout, METH_NOARGS, "{struct: (sizeof, {field: offsetof})} as compiled."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_rtalloc_native", "The native SQP's hot call.", -1, methods,
    NULL,                  NULL,              NULL,                         NULL};

PyMODINIT_FUNC PyInit__rtalloc_native(void) {
  PyObject *m;
  import_array();
  if (PyType_Ready(&CallerType) < 0) return NULL;
  m = PyModule_Create(&module);
  if (!m) return NULL;
  /* What it was built from (setup.py): checked at load against the installed sources. */
  if (PyModule_AddStringConstant(m, "source_digest", RTALLOC_SOURCE_DIGEST) < 0) {
    Py_DECREF(m);
    return NULL;
  }
  Py_INCREF(&CallerType);
  if (PyModule_AddObject(m, "Caller", (PyObject *)&CallerType) < 0) {
    Py_DECREF(&CallerType);
    Py_DECREF(m);
    return NULL;
  }
  return m;
}
