/*
 * The SQP of the Python engine (rtalloc.core.engine.python_sqp) in C (see rtalloc_embedded.h
 * for the problem and the contract). Each function names the Python function it mirrors (in
 * that package's modules: objective, hessian, qp_subproblem, line_search, saddle, stopping,
 * engine): the two engines agree to rounding, and the Python one is the readable reference.
 */
#include <math.h>

#include "osqp.h"
#include "rtalloc_embedded.h"

#ifdef RTALLOC_SINGLE_PRECISION
#define RSQRT sqrtf
#define RSIN sinf
#define RCOS cosf
#define RFABS fabsf
#define RASIN asinf
#define RATAN2 atan2f
#else
#define RSQRT sqrt
#define RSIN sin
#define RCOS cos
#define RFABS fabs
#define RASIN asin
#define RATAN2 atan2
#endif
/* Infinity in the build's precision (INFINITY is a float: comparing it to a double would
 * promote it implicitly). */
#define RT_INF ((rt_real)INFINITY)

/* Passes of the active-set iteration before OSQP (qp_subproblem.ACTIVE_SET_PASSES).
 * tests/test_native_build.py holds every constant here equal to its Python twin. */
#define RTALLOC_ACTIVE_SET_PASSES 6
/* zeta_prev counts as the last answer for the predicted start (engine.SAME_REFERENCE). */
#define RTALLOC_SAME_REFERENCE 1e-9
/* Iterations after which a free-yaw iteration tries the valley point (engine.VALLEY_ITERATION),
 * and the valley search's grid and golden-section steps (valley.GRID_INTERVALS, GOLDEN_STEPS). */
#define RTALLOC_VALLEY_ITERATION 8
#define RTALLOC_VALLEY_GRID 32
#define RTALLOC_VALLEY_GOLDEN_STEPS 60
/* Slope along a saddle-escape direction treated as zero (saddle.FLAT_SLOPE). */
#define RTALLOC_FLAT_SLOPE 1e-12
/* Relative size of f's rounding for the line search (line_search.ROUNDING). */
#ifdef RTALLOC_SINGLE_PRECISION
#define RTALLOC_ROUNDING (8 * (rt_real)1.1920929e-07)
#else
#define RTALLOC_ROUNDING (8 * 2.220446049250313e-16)
#endif
/* Unroll the fixed-length loops of the per-iteration path (objective, Hessian, active-set
 * solves) whatever the optimisation level: at -O2 or -Os GCC keeps them as loops, whose
 * counters and branches cost the Cortex-M4F about a quarter of its instructions per
 * allocation (bench/bench_wcet.py; docs/guides/firmware.md). */
#if defined(__GNUC__)
#define RT_UNROLL _Pragma("GCC unroll 16")
#else
#define RT_UNROLL
#endif
#define CLIP(v, a, b) ((v) < (a) ? (a) : ((v) > (b) ? (b) : (v)))

static int is_finite(rt_real v) { return v == v && v - v == 0; }

/* The state whose warm start the static OSQP workspace holds. */
static const rtalloc_state *g_qp_owner = 0;
static int g_qp_used = 0; /* the workspace has solved a QP */
static double g_rho0 = 0; /* OSQP's initial rho, read before the first solve */

void rtalloc_default_settings(rtalloc_settings *s) {
  s->max_iterations = 400;
  s->max_function_evaluations = 100;
  s->stall_iterations = 3;
  s->hessian = RTALLOC_HESSIAN_EXACT;
  s->interior_step = 1;
  s->active_set_guess = 1;
  s->second_order = 1;
  s->predicted_start = 1;
  s->optimality_tolerance = (rt_real)1e-6;
  s->function_tolerance = (rt_real)1e-6;
  s->constraint_tolerance = (rt_real)1e-6;
  s->step_tolerance = (rt_real)1e-12;
  s->armijo = (rt_real)1e-4;
  s->backtrack = (rt_real)0.5;
  s->refine_tolerance = (rt_real)1e-9;
}

void rtalloc_state_reset(rtalloc_state *st) {
  int j;
  for (j = 0; j < 4; ++j) {
    st->side[j] = 0;
    st->qp_x[j] = st->qp_y[j] = 0;
  }
  st->qp_rho = 0;
  st->have_last = 0;
  if (g_qp_owner == st) g_qp_owner = 0;
}

/* ---- the model (rtalloc.core.allocation_model) ------------------------------------------- */

/* One evaluated iterate: f, s = tau - B, J = dB/dzeta (row-major 3x4), grad f, and the sines
 * and cosines of its angles (sin phi, cos phi, sin theta, cos theta, sin psi, cos psi), which the
 * curvature at the same point reuses. */
typedef struct {
  rt_real f, s[3], J[12], grad[4], trig[6];
} point;

/* B(zeta) and J (eq 10): allocation_model.evaluate. yaw_trig: sin and cos of z[2] when the
 * caller has them (a fixed yaw: the same for every iterate), else NULL. */
static void evaluate(const rtalloc_problem *p, const rt_real z[4], const rt_real *yaw_trig,
                     rt_real B[3], rt_real J[12], rt_real trig[6]) {
  rt_real sf = RSIN(z[0]), cf = RCOS(z[0]);
  rt_real st = RSIN(z[1]), ct = RCOS(z[1]);
  rt_real sp = yaw_trig ? yaw_trig[0] : RSIN(z[2]), cp = yaw_trig ? yaw_trig[1] : RCOS(z[2]);
  rt_real a = z[3] / p->mass, inv_m = (rt_real)1 / p->mass;
  rt_real nx = sp * sf + cp * st * cf;
  rt_real ny = -cp * sf + sp * st * cf;
  rt_real nz = ct * cf;
  B[0] = nx * a;
  B[1] = ny * a;
  B[2] = nz * a - p->g;
  J[0] = (sp * cf - cp * st * sf) * a;
  J[1] = cp * ct * cf * a;
  J[2] = (cp * sf - sp * st * cf) * a;
  J[3] = nx * inv_m;
  J[4] = (-cp * cf - sp * st * sf) * a;
  J[5] = sp * ct * cf * a;
  J[6] = nx * a;
  J[7] = ny * inv_m;
  J[8] = -ct * sf * a;
  J[9] = -st * cf * a;
  J[10] = 0;
  J[11] = nz * inv_m;
  trig[0] = sf;
  trig[1] = cf;
  trig[2] = st;
  trig[3] = ct;
  trig[4] = sp;
  trig[5] = cp;
}

/* C = sum_i s_i d2B_i/dzeta2 at the evaluated point pt (its s and trig), upper triangle
 * row-major (C00 C01 C02 C03 C11 C12 C13 C22 C23 C33): allocation_model.curvature. */
static void curvature(const rtalloc_problem *p, const rt_real z[4], const point *pt,
                      rt_real C[10]) {
  rt_real sf = pt->trig[0], cf = pt->trig[1], st = pt->trig[2], ct = pt->trig[3];
  rt_real sp = pt->trig[4], cp = pt->trig[5];
  rt_real a = z[3] / p->mass, inv_m = (rt_real)1 / p->mass;
  rt_real s1 = pt->s[0], s2 = pt->s[1], s3 = pt->s[2];
  rt_real nx = sp * sf + cp * st * cf, ny = -cp * sf + sp * st * cf, nz = ct * cf;
  rt_real nx_f = sp * cf - cp * st * sf, nx_t = cp * ct * cf, nx_p = cp * sf - sp * st * cf;
  rt_real ny_f = -cp * cf - sp * st * sf, ny_t = sp * ct * cf, ny_p = nx;
  rt_real nz_f = -ct * sf, nz_t = -st * cf;
  rt_real nx_ff = -nx, nx_tt = -cp * st * cf, nx_pp = -nx;
  rt_real nx_ft = -cp * ct * sf, nx_fp = cp * cf + sp * st * sf, nx_tp = -sp * ct * cf;
  rt_real ny_ff = -ny, ny_tt = -sp * st * cf, ny_pp = -ny;
  rt_real ny_ft = -sp * ct * sf, ny_fp = sp * cf - cp * st * sf, ny_tp = cp * ct * cf;
  rt_real nz_ff = -nz, nz_tt = -nz, nz_ft = st * sf;
  C[0] = a * (s1 * nx_ff + s2 * ny_ff + s3 * nz_ff);
  C[1] = a * (s1 * nx_ft + s2 * ny_ft + s3 * nz_ft);
  C[2] = a * (s1 * nx_fp + s2 * ny_fp);
  C[3] = inv_m * (s1 * nx_f + s2 * ny_f + s3 * nz_f);
  C[4] = a * (s1 * nx_tt + s2 * ny_tt + s3 * nz_tt);
  C[5] = a * (s1 * nx_tp + s2 * ny_tp);
  C[6] = inv_m * (s1 * nx_t + s2 * ny_t + s3 * nz_t);
  C[7] = a * (s1 * nx_pp + s2 * ny_pp);
  C[8] = inv_m * (s1 * nx_p + s2 * ny_p);
  C[9] = 0;
}

/* f, s, J and grad f with the tie-break and the yaw preference: Objective.evaluate (yaw_trig:
 * as evaluate's). */
static void objective(const rtalloc_problem *p, const rt_real tau[3], const rt_real z[4],
                      const rt_real z0[4], const rt_real *yaw_trig, point *pt) {
  const rt_real *w = p->weight;
  rt_real B[3], d[4], *J = pt->J, *s = pt->s, e = z[2] - p->yaw_target;
  int j;
  evaluate(p, z, yaw_trig, B, J, pt->trig);
  s[0] = tau[0] - B[0];
  s[1] = tau[1] - B[1];
  s[2] = tau[2] - B[2];
  RT_UNROLL
  for (j = 0; j < 4; ++j) {
    d[j] = z[j] - z0[j];
    pt->grad[j] = w[j] * d[j] - (s[0] * J[j] + s[1] * J[4 + j] + s[2] * J[8 + j]);
  }
  pt->grad[2] += p->yaw_weight * e;
  pt->f = (rt_real)0.5 * (s[0] * s[0] + s[1] * s[1] + s[2] * s[2] + w[0] * d[0] * d[0] +
                          w[1] * d[1] * d[1] + w[2] * d[2] * d[2] + w[3] * d[3] * d[3] +
                          p->yaw_weight * e * e);
}

/* ||z - clip(z - g, lo, hi)||_inf: stopping.box_optimality. */
static rt_real box_optimality(const rt_real z[4], const rt_real g[4], const rt_real lo[4],
                              const rt_real hi[4]) {
  rt_real worst = 0;
  int j;
  RT_UNROLL
  for (j = 0; j < 4; ++j) {
    rt_real v = z[j] - g[j];
    rt_real gap = RFABS(z[j] - CLIP(v, lo[j], hi[j]));
    if (gap > worst) worst = gap;
  }
  return worst;
}

/* ---- the valley of exact solutions with free yaw (rtalloc.core.valley) ------------------- */

/* (phi, theta) pointing the thrust along n at yaw psi:
 * allocation_model.attitude_for_direction. */
static void valley_angles(rt_real psi, const rt_real n[3], rt_real *phi, rt_real *theta) {
  rt_real sp = RSIN(psi), cp = RCOS(psi);
  rt_real sin_phi = sp * n[0] - cp * n[1];
  sin_phi = sin_phi > 1 ? 1 : (sin_phi < -1 ? -1 : sin_phi);
  *phi = RASIN(sin_phi);
  *theta = RATAN2(cp * n[0] + sp * n[1], n[2]);
}

/* The tie-break at the valley's point of yaw psi, INFINITY outside the box: valley_point's
 * cost. */
static rt_real valley_cost(const rtalloc_problem *p, rt_real psi, const rt_real n[3],
                           const rt_real z0[4], const rt_real lo[4], const rt_real hi[4]) {
  const rt_real *w = p->weight;
  rt_real phi, theta, d0, d1, d2, e;
  valley_angles(psi, n, &phi, &theta);
  if (!(lo[0] <= phi && phi <= hi[0] && lo[1] <= theta && theta <= hi[1])) return RT_INF;
  d0 = phi - z0[0];
  d1 = theta - z0[1];
  d2 = psi - z0[2];
  e = psi - p->yaw_target;
  return w[0] * d0 * d0 + w[1] * d1 * d1 + w[2] * d2 * d2 + p->yaw_weight * e * e;
}

/* The valley point with the smallest tie-break inside the box; 0 if there is none:
 * valley.valley_point. */
static int valley_point(const rtalloc_problem *p, const rt_real tau[3], const rt_real z0[4],
                        const rt_real lo[4], const rt_real hi[4], rt_real z[4]) {
  const rt_real inv_phi = (rt_real)0.6180339887498949;
  rt_real ax = tau[0], ay = tau[1], az = tau[2] + p->g, n[3], norm, thrust, width;
  rt_real best_cost = RT_INF, psi, psi_cost, a, b, x1, x2, c1, c2;
  int k, best = 0;
  norm = RSQRT(ax * ax + ay * ay + az * az);
  if (!(az > 0 && lo[2] < hi[2])) return 0;
  thrust = p->mass * norm;
  if (!(lo[3] <= thrust && thrust <= hi[3])) return 0;
  n[0] = ax / norm;
  n[1] = ay / norm;
  n[2] = az / norm;
  width = (hi[2] - lo[2]) / RTALLOC_VALLEY_GRID;
  for (k = 0; k <= RTALLOC_VALLEY_GRID; ++k) {
    rt_real c = valley_cost(p, lo[2] + (rt_real)k * width, n, z0, lo, hi);
    if (c < best_cost) {
      best = k;
      best_cost = c;
    }
  }
  if (best_cost == RT_INF) return 0;
  /* Golden section on the grid intervals either side of the best grid point. */
  a = lo[2] + (rt_real)(best > 0 ? best - 1 : 0) * width;
  b = lo[2] + (rt_real)(best < RTALLOC_VALLEY_GRID ? best + 1 : RTALLOC_VALLEY_GRID) * width;
  psi = lo[2] + (rt_real)best * width;
  psi_cost = best_cost;
  x1 = b - inv_phi * (b - a);
  x2 = a + inv_phi * (b - a);
  c1 = valley_cost(p, x1, n, z0, lo, hi);
  c2 = valley_cost(p, x2, n, z0, lo, hi);
  for (k = 0; k < RTALLOC_VALLEY_GOLDEN_STEPS; ++k) {
    if (c1 <= c2) {
      b = x2;
      x2 = x1;
      c2 = c1;
      x1 = b - inv_phi * (b - a);
      c1 = valley_cost(p, x1, n, z0, lo, hi);
    } else {
      a = x1;
      x1 = x2;
      c1 = c2;
      x2 = a + inv_phi * (b - a);
      c2 = valley_cost(p, x2, n, z0, lo, hi);
    }
  }
  if (c1 < psi_cost && c1 <= c2)
    psi = x1;
  else if (c2 < psi_cost)
    psi = x2;
  valley_angles(psi, n, &z[0], &z[1]);
  z[2] = psi;
  z[3] = thrust;
  for (k = 0; k < 4; ++k) z[k] = CLIP(z[k], lo[k], hi[k]);
  return 1;
}

/* ---- small linear algebra (rtalloc.core.small_linalg) ------------------------------------ */

/* Cholesky of a symmetric 4x4 (row-major, lower triangle read) into 10 entries; 0 if not PD. */
static int cholesky4(const rt_real H[16], rt_real L[10]) {
  rt_real a = H[0];
  if (!(a > 0)) return 0;
  L[0] = RSQRT(a);
  L[1] = H[4] / L[0];
  L[3] = H[8] / L[0];
  L[6] = H[12] / L[0];
  a = H[5] - L[1] * L[1];
  if (!(a > 0)) return 0;
  L[2] = RSQRT(a);
  L[4] = (H[9] - L[3] * L[1]) / L[2];
  L[7] = (H[13] - L[6] * L[1]) / L[2];
  a = H[10] - L[3] * L[3] - L[4] * L[4];
  if (!(a > 0)) return 0;
  L[5] = RSQRT(a);
  L[8] = (H[14] - L[6] * L[3] - L[7] * L[4]) / L[5];
  a = H[15] - L[6] * L[6] - L[7] * L[7] - L[8] * L[8];
  if (!(a > 0)) return 0;
  L[9] = RSQRT(a);
  return 1;
}

static void cholesky4_solve(const rt_real L[10], const rt_real b[4], rt_real x[4]) {
  rt_real y0 = b[0] / L[0];
  rt_real y1 = (b[1] - L[1] * y0) / L[2];
  rt_real y2 = (b[2] - L[3] * y0 - L[4] * y1) / L[5];
  rt_real y3 = (b[3] - L[6] * y0 - L[7] * y1 - L[8] * y2) / L[9];
  x[3] = y3 / L[9];
  x[2] = (y2 - L[8] * x[3]) / L[5];
  x[1] = (y1 - L[4] * x[2] - L[7] * x[3]) / L[2];
  x[0] = (y0 - L[1] * x[1] - L[3] * x[2] - L[6] * x[3]) / L[0];
}

/* The 4x4 system of the free components (free[i] != 0) with the others decoupled: A holds H's
 * entries between free components, shift added on their diagonal, and the identity's rows and
 * columns for the others. Its Cholesky factor is the free block's, entry for entry (the
 * decoupled rows only subtract zeros), so cholesky4 and cholesky4_solve serve every active
 * set without a solver for each size. */
static void free_block(const rt_real H[16], const int free[4], rt_real shift, rt_real A[16]) {
  int i, j;
  RT_UNROLL
  for (i = 0; i < 4; ++i) {
    RT_UNROLL
    for (j = 0; j < 4; ++j)
      A[4 * i + j] = (free[i] && free[j]) ? H[4 * i + j] + (i == j ? shift : 0)
                                          : (i == j ? (rt_real)1 : (rt_real)0);
  }
}

/* Smallest eigenpair of a symmetric n x n (n <= 4, row-major) by cyclic Jacobi rotations. */
static void smallest_eigenpair(int n, const rt_real *A, rt_real *value, rt_real vec[4]) {
  rt_real a[16], v[16];
  int i, j, k, sweep, best = 0;
  for (i = 0; i < n * n; ++i) a[i] = A[i];
  for (i = 0; i < n; ++i)
    for (j = 0; j < n; ++j) v[i * n + j] = i == j ? (rt_real)1 : (rt_real)0;
  for (sweep = 0; sweep < 30; ++sweep) {
    rt_real off = 0, scale = 0;
    for (i = 0; i < n; ++i)
      for (j = 0; j < n; ++j) {
        if (i != j) off += a[i * n + j] * a[i * n + j];
        scale += a[i * n + j] * a[i * n + j];
      }
    if (!(off > (rt_real)1e-30 * scale)) break;
    for (i = 0; i < n - 1; ++i)
      for (j = i + 1; j < n; ++j) {
        rt_real apq = a[i * n + j], theta, t, c, s;
        if (apq == 0) continue;
        theta = (a[j * n + j] - a[i * n + i]) / (2 * apq);
        t = (theta >= 0 ? (rt_real)1 : (rt_real)-1) / (RFABS(theta) + RSQRT(theta * theta + 1));
        c = (rt_real)1 / RSQRT(t * t + 1);
        s = t * c;
        for (k = 0; k < n; ++k) { /* A <- A R (columns i, j) */
          rt_real aki = a[k * n + i], akj = a[k * n + j];
          a[k * n + i] = c * aki - s * akj;
          a[k * n + j] = s * aki + c * akj;
        }
        for (k = 0; k < n; ++k) { /* A <- R' A (rows i, j) */
          rt_real aik = a[i * n + k], ajk = a[j * n + k];
          a[i * n + k] = c * aik - s * ajk;
          a[j * n + k] = s * aik + c * ajk;
        }
        for (k = 0; k < n; ++k) { /* V <- V R */
          rt_real vki = v[k * n + i], vkj = v[k * n + j];
          v[k * n + i] = c * vki - s * vkj;
          v[k * n + j] = s * vki + c * vkj;
        }
      }
  }
  for (i = 1; i < n; ++i)
    if (a[i * n + i] < a[best * n + best]) best = i;
  *value = a[best * n + best];
  for (i = 0; i < n; ++i) vec[i] = v[i * n + best];
}

/* ---- Hessians (hessian.ExactHessian, hessian.GaussNewtonHessian) ----------------------------- */

static void decouple(rt_real H[16], int j, rt_real diagonal) {
  int k;
  RT_UNROLL
  for (k = 0; k < 4; ++k) H[4 * j + k] = H[4 * k + j] = 0;
  H[5 * j] = diagonal;
}

/* J'J + W (W: the weights, the yaw preference on psi): Objective.gauss_newton. */
static void gauss_newton(const rtalloc_problem *p, const rt_real J[12], rt_real H[16]) {
  int a, b;
  RT_UNROLL
  for (a = 0; a < 4; ++a)
    for (b = a; b < 4; ++b) {
      rt_real v = J[a] * J[b] + J[4 + a] * J[4 + b] + J[8 + a] * J[8 + b];
      if (a == b) v += p->weight[a] + (a == 2 ? p->yaw_weight : 0);
      H[a * 4 + b] = H[b * 4 + a] = v;
    }
}

/* J'J + W - C: Objective.exact_hessian. */
static void exact_hessian(const rtalloc_problem *p, const rt_real z[4], const point *pt,
                          rt_real H[16]) {
  static const int row[10] = {0, 0, 0, 0, 1, 1, 1, 2, 2, 3}, col[10] = {0, 1, 2, 3, 1, 2, 3, 2, 3, 3};
  rt_real C[10];
  int k;
  gauss_newton(p, pt->J, H);
  curvature(p, z, pt, C);
  RT_UNROLL
  for (k = 0; k < 10; ++k) {
    H[row[k] * 4 + col[k]] -= C[k];
    if (row[k] != col[k]) H[col[k] * 4 + row[k]] -= C[k];
  }
}

static rt_real curvature_threshold(const rt_real H[16], const int *idx, int n) {
  rt_real m = 0;
  int k;
  for (k = 0; k < n; ++k)
    if (RFABS(H[5 * idx[k]]) > m) m = RFABS(H[5 * idx[k]]);
  return (rt_real)1e-6 * (1 + m);
}

static int is_binding(const rt_real z[4], const rt_real g[4], const rt_real lo[4],
                      const rt_real hi[4], int j) {
  return (z[j] <= lo[j] && g[j] > 0) || (z[j] >= hi[j] && g[j] < 0);
}

/* The QP matrix, its Cholesky factor (have_L) and whether the exact Hessian was PD:
 * ExactHessian.matrix / GaussNewtonHessian.matrix and make_positive_definite. */
static int hessian_matrix(const rtalloc_problem *p, const rtalloc_settings *cfg, const rt_real z[4],
                          const point *pt, const rt_real lo[4], const rt_real hi[4], rt_real H[16],
                          rt_real L[10], int *have_L) {
  static const int all[4] = {0, 1, 2, 3};
  rt_real Hs[16], gn[16], shift;
  int j, pd, any = 0;
  if (cfg->hessian == RTALLOC_HESSIAN_GAUSS_NEWTON) {
    gauss_newton(p, pt->J, H);
    if (p->fixed_yaw) decouple(H, 2, H[10]);
    *have_L = cholesky4(H, L);
    return 0;
  }
  exact_hessian(p, z, pt, H);
  if (p->fixed_yaw) {
    const rt_real *J = pt->J;
    decouple(H, 2, J[2] * J[2] + J[6] * J[6] + J[10] * J[10] + p->weight[2]);
  }
  if (cholesky4(H, L)) {
    *have_L = 1;
    return 1;
  }
  /* No curvature below the second-order check's threshold also counts as PD for skipping
   * that check: free yaw's flat direction is often a hair negative, which is not a saddle. */
  shift = curvature_threshold(H, all, 4);
  RT_UNROLL
  for (j = 0; j < 16; ++j) Hs[j] = H[j];
  RT_UNROLL
  for (j = 0; j < 4; ++j) Hs[5 * j] += shift;
  pd = cholesky4(Hs, L);
  /* Repair: decouple components held at a bound (GN diagonal), else Gauss-Newton. */
  gauss_newton(p, pt->J, gn);
  RT_UNROLL
  for (j = 0; j < 16; ++j) Hs[j] = H[j];
  RT_UNROLL
  for (j = 0; j < 4; ++j)
    if (is_binding(z, pt->grad, lo, hi, j)) {
      decouple(Hs, j, gn[5 * j]);
      any = 1;
    }
  if (any && cholesky4(Hs, L)) {
    /* The exact curvature with only the holding bounds decoupled is PD: no saddle among the
     * other components either (ExactHessian.matrix). */
    RT_UNROLL
    for (j = 0; j < 16; ++j) H[j] = Hs[j];
    *have_L = 1;
    return 1;
  }
  RT_UNROLL
  for (j = 0; j < 16; ++j) H[j] = gn[j];
  *have_L = cholesky4(H, L);
  return pd;
}

/* ---- the step chain ----------------------------------------------------------------------- */

/* A direction of negative curvature among the strictly free components, scaled to the box and
 * signed not to increase f to first order: saddle.saddle_escape. */
static int saddle_escape(const rtalloc_problem *p, const rt_real z[4], const point *pt,
                         const rt_real lo[4], const rt_real hi[4], rt_real d[4]) {
  rt_real H[16], A[16], L[10], block[16], e[4] = {0, 0, 0, 0}, vec[4], value;
  rt_real shift, dot = 0, sign, reach = RT_INF;
  int freeidx[4], is_free[4], nf = 0, i, j, big = 0;
  for (j = 0; j < 4; ++j) {
    is_free[j] = lo[j] < z[j] && z[j] < hi[j];
    if (is_free[j]) freeidx[nf++] = j;
  }
  if (nf < 2) return 0;
  exact_hessian(p, z, pt, H);
  shift = curvature_threshold(H, freeidx, nf);
  free_block(H, is_free, shift, A);
  if (cholesky4(A, L)) return 0; /* the free block, shifted, is PD: no saddle */
  for (i = 0; i < nf; ++i)
    for (j = 0; j < nf; ++j) block[i * nf + j] = A[freeidx[i] * 4 + freeidx[j]];
  smallest_eigenpair(nf, block, &value, vec);
  if (!(value < 0)) return 0;
  for (i = 0; i < nf; ++i) e[freeidx[i]] = vec[i];
  /* The eigenvector's sign is arbitrary: the largest component positive (as in Python). */
  for (j = 1; j < 4; ++j)
    if (RFABS(e[j]) > RFABS(e[big])) big = j;
  if (e[big] < 0)
    for (j = 0; j < 4; ++j) e[j] = -e[j];
  for (j = 0; j < 4; ++j) dot += pt->grad[j] * e[j];
  sign = dot > (rt_real)RTALLOC_FLAT_SLOPE ? (rt_real)-1 : (rt_real)1;
  for (j = 0; j < 4; ++j) {
    rt_real se = sign * e[j], r;
    if (e[j] == 0) continue;
    r = se > 0 ? (hi[j] - z[j]) / se : (lo[j] - z[j]) / se;
    if (r < reach) reach = r;
  }
  if (reach > 1) reach = 1;
  for (j = 0; j < 4; ++j) d[j] = sign * e[j] * reach;
  return 1;
}

/* The Newton step -H^-1 g if strictly inside the step box: QPSubproblem.interior_step. */
static int interior_step(const rtalloc_problem *p, const rt_real L[10], const rt_real g[4],
                         const rt_real dl[4], const rt_real du[4], rt_real d[4]) {
  rt_real b[4], n[4];
  int j;
  b[0] = -g[0];
  b[1] = -g[1];
  b[2] = p->fixed_yaw ? 0 : -g[2];
  b[3] = -g[3];
  cholesky4_solve(L, b, n);
  RT_UNROLL
  for (j = 0; j < 4; ++j)
    if (!(j == 2 && p->fixed_yaw) && !(dl[j] < n[j] && n[j] < du[j])) return 0;
  RT_UNROLL
  for (j = 0; j < 4; ++j) d[j] = n[j];
  return 1;
}

/* The QP's minimiser with the bounds in `side` held: the free components from their linear
 * system, rejected (0) when the free block is not PD or a free component lies more than `tol`
 * outside its bounds (tol < 0: no check). qp.active_set._on_active_set. */
static int on_active_set(const rt_real H[16], const rt_real q[4], const rt_real l[4],
                         const rt_real u[4], const int side[4], rt_real tol, rt_real x[4]) {
  int is_free[4], nf = 0, i, j;
  rt_real A[16], L[10], rhs[4], sol[4];
  RT_UNROLL
  for (i = 0; i < 4; ++i) {
    x[i] = side[i] < 0 ? l[i] : (side[i] > 0 ? u[i] : 0);
    is_free[i] = side[i] == 0;
    nf += is_free[i];
  }
  if (nf == 0) return 1;
  RT_UNROLL
  for (i = 0; i < 4; ++i) {
    rt_real acc = q[i];
    if (!is_free[i]) {
      rhs[i] = x[i];
      continue;
    }
    RT_UNROLL
    for (j = 0; j < 4; ++j)
      if (!is_free[j]) acc += H[i * 4 + j] * x[j];
    rhs[i] = -acc;
  }
  free_block(H, is_free, 0, A);
  if (!cholesky4(A, L)) return 0;
  cholesky4_solve(L, rhs, sol);
  RT_UNROLL
  for (i = 0; i < 4; ++i) {
    if (!is_free[i]) continue;
    if (tol >= 0 && !(l[i] - tol <= sol[i] && sol[i] <= u[i] + tol)) return 0;
    x[i] = sol[i];
  }
  return 1;
}

/* The gradient of the QP at x, component i. */
static rt_real qp_gradient(const rt_real H[16], const rt_real q[4], const rt_real x[4], int i) {
  rt_real g = q[i];
  int k;
  RT_UNROLL
  for (k = 0; k < 4; ++k) g += H[i * 4 + k] * x[k];
  return g;
}

/* The box QP solved exactly on the active set `side`, kept only if it is a KKT point:
 * qp.active_set.solve_on_active_set. */
static int solve_on_active_set(const rt_real H[16], const rt_real q[4], const rt_real l[4],
                               const rt_real u[4], const int side[4], rt_real tol, rt_real x[4]) {
  int i;
  if (!on_active_set(H, q, l, u, side, tol, x)) return 0;
  RT_UNROLL
  for (i = 0; i < 4; ++i)
    if (side[i] != 0 && l[i] != u[i] &&
        (rt_real)side[i] * qp_gradient(H, q, x, i) > tol * (1 + RFABS(q[i])))
      return 0;
  return 1;
}

/* The box QP by a primal-dual active-set iteration from `side` (at most `passes` exact solves);
 * 1 with x and the final active set when a pass changes nothing (then x is the KKT point):
 * qp.active_set.active_set_iteration. */
static int active_set_iteration(const rt_real H[16], const rt_real q[4], const rt_real l[4],
                                const rt_real u[4], const int side_in[4], rt_real tol,
                                int passes, rt_real x[4], int side_out[4]) {
  int side[4], next[4], i, pass, same;
  RT_UNROLL
  for (i = 0; i < 4; ++i) side[i] = l[i] == u[i] ? -1 : side_in[i];
  for (pass = 0; pass < passes; ++pass) {
    if (!on_active_set(H, q, l, u, side, -1, x)) return 0;
    same = 1;
    RT_UNROLL
    for (i = 0; i < 4; ++i) {
      next[i] = side[i];
      if (l[i] == u[i]) continue;
      if (side[i] == 0) {
        if (!(x[i] >= l[i] - tol)) next[i] = -1;
        else if (x[i] > u[i] + tol) next[i] = 1;
      } else if ((rt_real)side[i] * qp_gradient(H, q, x, i) > tol * (1 + RFABS(q[i]))) {
        next[i] = 0;
      }
      same = same && next[i] == side[i];
    }
    if (same) {
      RT_UNROLL
      for (i = 0; i < 4; ++i) {
        x[i] = CLIP(x[i], l[i], u[i]);
        side_out[i] = side[i];
      }
      return 1;
    }
    RT_UNROLL
    for (i = 0; i < 4; ++i) side[i] = next[i];
  }
  return 0;
}

/* The previous step's active set, then the bounds binding now, then the active-set iteration
 * from the binding bounds: QPSubproblem.guess_active_set. */
static int guess_active_set(const rtalloc_problem *p, const rtalloc_settings *cfg,
                            rtalloc_state *st, const rt_real H[16], const rt_real g[4],
                            const rt_real dl[4], const rt_real du[4], const rt_real z[4],
                            const rt_real lo[4], const rt_real hi[4], rt_real d[4]) {
  int binding[4], j, pass, any, same;
  rt_real x[4];
  RT_UNROLL
  for (j = 0; j < 4; ++j)
    binding[j] = (z[j] <= lo[j] && g[j] > 0) ? -1 : ((z[j] >= hi[j] && g[j] < 0) ? 1 : 0);
  if (p->fixed_yaw) binding[2] = -1; /* the fixed yaw's step box is the point 0 */
  for (pass = 0; pass < 2; ++pass) {
    const int *side = pass == 0 ? st->side : binding;
    any = 0;
    RT_UNROLL
    for (j = 0; j < 4; ++j) any = any || side[j] != 0;
    if (any && solve_on_active_set(H, g, dl, du, side, cfg->constraint_tolerance, x)) {
      RT_UNROLL
      for (j = 0; j < 4; ++j) {
        st->side[j] = side[j];
        d[j] = CLIP(x[j], dl[j], du[j]);
      }
      return 1;
    }
    if (pass == 1) break;
    same = 1;
    RT_UNROLL
    for (j = 0; j < 4; ++j) same = same && st->side[j] == binding[j];
    if (any && same) break; /* the second guess is the first: already rejected */
  }
  if (active_set_iteration(H, g, dl, du, binding, cfg->constraint_tolerance,
                           RTALLOC_ACTIVE_SET_PASSES, d, st->side))
    return 1;
  return 0;
}

/* The QP (eq 15) through OSQP with the exact refinement: QPSubproblem.backend_step with the OSQP
 * back end (qp.osqp_solver). 1 if usable. */
static int qp_step(const rtalloc_settings *cfg, rtalloc_state *st, const rt_real H[16],
                   const rt_real g[4], const rt_real dl[4], const rt_real du[4], rt_real d[4],
                   int *iters) {
  rt_real Pu[10], x[4], y[4], xr[4];
  int side[4], side2[4], status, j, finite = 1;
  Pu[0] = H[0];
  Pu[1] = H[1];
  Pu[2] = H[5];
  Pu[3] = H[2];
  Pu[4] = H[6];
  Pu[5] = H[10];
  Pu[6] = H[3];
  Pu[7] = H[7];
  Pu[8] = H[11];
  Pu[9] = H[15];
  if (g_qp_owner != st) {
    /* Another state used the workspace: restore this one's warm start. The workspace's first
     * user keeps its pristine cold start (what OSQP in Python does on its first solve). */
    if (g_qp_used) {
      rtalloc_qp_warm_start(st->qp_x, st->qp_y);
      rtalloc_qp_set_rho(st->qp_rho > 0 ? st->qp_rho : g_rho0);
    }
    g_qp_owner = st;
  }
  if (!g_qp_used) g_rho0 = rtalloc_qp_rho();
  g_qp_used = 1;
  status = rtalloc_qp_solve(Pu, g, dl, du, x, y, iters);
  for (j = 0; j < 4; ++j) finite = finite && is_finite(x[j]) && is_finite(y[j]);
  if (!finite || !(status == OSQP_SOLVED || status == OSQP_SOLVED_INACCURATE ||
                   status == OSQP_MAX_ITER_REACHED)) {
    rtalloc_qp_reset(); /* a failed solve can leave a poisoned warm start */
    for (j = 0; j < 4; ++j) st->qp_x[j] = st->qp_y[j] = 0;
    st->qp_rho = rtalloc_qp_rho();
    return 0;
  }
  st->qp_rho = rtalloc_qp_rho();
  for (j = 0; j < 4; ++j) {
    st->qp_x[j] = x[j];
    st->qp_y[j] = y[j];
    side[j] = (x[j] - dl[j] < -y[j]) ? -1 : ((du[j] - x[j] < y[j]) ? 1 : 0);
  }
  /* The exact refinement on OSQP's active set; when that set is not quite right, the
   * active-set iteration from it (QPSubproblem.backend_step). */
  if (active_set_iteration(H, g, dl, du, side, cfg->refine_tolerance, RTALLOC_ACTIVE_SET_PASSES,
                           xr, side2))
    for (j = 0; j < 4; ++j) x[j] = xr[j];
  for (j = 0; j < 4; ++j) {
    if (!(dl[j] - cfg->constraint_tolerance <= x[j] && x[j] <= du[j] + cfg->constraint_tolerance))
      return 0;
    d[j] = CLIP(x[j], dl[j], du[j]);
  }
  for (j = 0; j < 4; ++j) st->side[j] = d[j] <= dl[j] ? -1 : (d[j] >= du[j] ? 1 : 0);
  return 1;
}

/* An escape step as it is; a failed or non-descent step replaced by the scaled projected
 * gradient: qp_subproblem.descent_step. 1 with the step and its slope, 0 if nothing descends. */
static int descent_step(int have_d, int escaping, const rt_real H[16], const rt_real g[4],
                        const rt_real dl[4], const rt_real du[4], rt_real d[4], rt_real *slope) {
  rt_real hmax = 0, scale;
  int j;
  *slope = have_d ? g[0] * d[0] + g[1] * d[1] + g[2] * d[2] + g[3] * d[3] : 0;
  if (escaping) {
    if (*slope > 0) *slope = 0;
    return 1;
  }
  if (have_d && *slope < 0) return 1;
  RT_UNROLL
  for (j = 0; j < 16; ++j)
    if (RFABS(H[j]) > hmax) hmax = RFABS(H[j]);
  scale = (rt_real)1 / (hmax > (rt_real)1e-12 ? hmax : (rt_real)1e-12);
  *slope = 0;
  RT_UNROLL
  for (j = 0; j < 4; ++j) {
    rt_real v = -scale * g[j];
    d[j] = CLIP(v, dl[j], du[j]);
    *slope += g[j] * d[j];
  }
  return *slope < 0;
}

/* ---- the iteration (PythonSQPEngine._iterate) ------------------------------------------------ */

typedef struct {
  int iterations, qp_iterations, qp_calls, qp_failures, nfev;
} counters;

static int final_status(int stop, const counters *c, int improved) {
  if (stop == RTALLOC_STATUS_DEADLINE && !improved) return RTALLOC_STATUS_FALLBACK;
  if (c->qp_failures) return RTALLOC_STATUS_QP_FAILED;
  return stop;
}

/* Table I's stopping rules and the deadline, in stopping.stop_reason's order; -1: go on. */
static int stop_reason(const rtalloc_settings *cfg, const rtalloc_state *st, rt_real last_step,
                       int stalls, const counters *c, double deadline) {
  if (last_step <= cfg->step_tolerance) return RTALLOC_STATUS_STEP_TOLERANCE;
  if (stalls >= cfg->stall_iterations) return RTALLOC_STATUS_FUNCTION_TOLERANCE;
  if (c->iterations >= cfg->max_iterations) return RTALLOC_STATUS_MAX_ITERATIONS;
  if (c->nfev >= cfg->max_function_evaluations) return RTALLOC_STATUS_MAX_FUNCTION_EVALUATIONS;
  if (st->clock && deadline < (double)INFINITY && deadline - st->clock() <= 0)
    return RTALLOC_STATUS_DEADLINE;
  return -1;
}

/* The SQP iteration from z0, or from start (NULL: none) when its f is lower:
 * PythonSQPEngine._iterate. */
static int iterate(const rtalloc_problem *p, const rtalloc_settings *cfg, rtalloc_state *st,
                   const rt_real tau[3], const rt_real z0[4], const rt_real lo[4],
                   const rt_real hi[4], double deadline, const rt_real *start, rt_real z[4],
                   point *cur, counters *c, rt_real *optimality) {
  point trial;
  rt_real H[16], L[10], d[4], dl[4], du[4], zt[4], f_start, last_step = RT_INF, yaw_sc[2];
  const rt_real *yaw_trig = 0;
  int j, stalls = 0, exact_pd = 0, valley_tried = 0;
  if (p->fixed_yaw) { /* every iterate's yaw is p->yaw (its box is that point) */
    yaw_sc[0] = RSIN(p->yaw);
    yaw_sc[1] = RCOS(p->yaw);
    yaw_trig = yaw_sc;
  }
  RT_UNROLL
  for (j = 0; j < 4; ++j) z[j] = z0[j];
  objective(p, tau, z, z0, yaw_trig, cur);
  f_start = cur->f;
  c->nfev = 1;
  if (start && (start[0] != z0[0] || start[1] != z0[1] || start[2] != z0[2] ||
                start[3] != z0[3])) {
    objective(p, tau, start, z0, yaw_trig, &trial);
    ++c->nfev;
    if (trial.f < cur->f) {
      RT_UNROLL
      for (j = 0; j < 4; ++j) z[j] = start[j];
      *cur = trial;
    }
  }
  *optimality = box_optimality(z, cur->grad, lo, hi);
  for (;;) {
    rt_real slope, alpha = 1, allowance;
    int escaping = 0, have_d = 0, have_L = 0, accepted = 0, stop;
    if (*optimality <= cfg->optimality_tolerance) {
      /* A first-order point: converged unless a saddle (skipped when the exact Hessian was PD
       * one step ago), which is left along negative curvature. */
      if (cfg->second_order && !exact_pd) escaping = saddle_escape(p, z, cur, lo, hi, d);
      if (!escaping || c->iterations >= cfg->max_iterations) return RTALLOC_STATUS_CONVERGED;
    }
    stop = stop_reason(cfg, st, last_step, stalls, c, deadline);
    if (stop >= 0) return final_status(stop, c, cur->f < f_start);
    if (c->iterations == RTALLOC_VALLEY_ITERATION && !valley_tried) {
      /* Crawling along the curved valley of exact solutions: jump to its best point if that
       * lowers f (PythonSQPEngine._valley_jump). */
      valley_tried = 1;
      if (!p->fixed_yaw && valley_point(p, tau, z0, lo, hi, zt)) {
        objective(p, tau, zt, z0, yaw_trig, &trial);
        ++c->nfev;
        if (trial.f < cur->f) {
          last_step = 0;
          RT_UNROLL
          for (j = 0; j < 4; ++j) {
            rt_real step = RFABS(zt[j] - z[j]);
            if (step > last_step) last_step = step;
            z[j] = zt[j];
          }
          *cur = trial;
          *optimality = box_optimality(z, cur->grad, lo, hi);
          stalls = 0;
          continue;
        }
      }
    }
    ++c->iterations;
    exact_pd = hessian_matrix(p, cfg, z, cur, lo, hi, H, L, &have_L);
    RT_UNROLL
    for (j = 0; j < 4; ++j) {
      dl[j] = lo[j] - z[j];
      du[j] = hi[j] - z[j];
    }
    /* The step chain: escape, interior Newton, active-set guess, OSQP (eq 15). */
    have_d = escaping;
    if (!have_d && cfg->interior_step && have_L) have_d = interior_step(p, L, cur->grad, dl, du, d);
    if (!have_d && cfg->active_set_guess)
      have_d = guess_active_set(p, cfg, st, H, cur->grad, dl, du, z, lo, hi, d);
    if (!have_d) {
      int its = 0;
      ++c->qp_calls;
      have_d = qp_step(cfg, st, H, cur->grad, dl, du, d, &its);
      c->qp_iterations += its;
      if (!have_d) ++c->qp_failures;
    }
    if (!descent_step(have_d, escaping, H, cur->grad, dl, du, d, &slope))
      return final_status(RTALLOC_STATUS_STEP_TOLERANCE, c, 1);
    /* Armijo backtracking (eq 17); the box is convex, the clip guards against rounding. With
     * the exact curvature PD, a decrease below f's rounding is accepted
     * (line_search.rounding_allowance, line_search.line_search). */
    allowance = (exact_pd && -slope < RTALLOC_ROUNDING * RFABS(cur->f))
                    ? RTALLOC_ROUNDING * RFABS(cur->f)
                    : 0;
    while (c->nfev < cfg->max_function_evaluations) {
      RT_UNROLL
      for (j = 0; j < 4; ++j) zt[j] = CLIP(z[j] + alpha * d[j], lo[j], hi[j]);
      objective(p, tau, zt, z0, yaw_trig, &trial);
      ++c->nfev;
      if (trial.f <= cur->f + cfg->armijo * alpha * slope + allowance &&
          (slope < 0 || trial.f < cur->f)) {
        accepted = 1;
        break;
      }
      alpha *= cfg->backtrack;
    }
    if (!accepted) {
      /* No decrease along a negative-curvature direction: a local minimum after all. */
      if (escaping && c->nfev < cfg->max_function_evaluations) return RTALLOC_STATUS_CONVERGED;
      return final_status(RTALLOC_STATUS_MAX_FUNCTION_EVALUATIONS, c, 1);
    }
    last_step = 0;
    RT_UNROLL
    for (j = 0; j < 4; ++j) {
      rt_real step = RFABS(zt[j] - z[j]);
      if (step > last_step) last_step = step;
    }
    {
      rt_real f_prev = cur->f, opt_prev = *optimality;
      RT_UNROLL
      for (j = 0; j < 4; ++j) z[j] = zt[j];
      *cur = trial;
      *optimality = box_optimality(z, cur->grad, lo, hi);
      /* A stall: neither the objective nor the optimality measure is still improving. */
      stalls = (RFABS(f_prev - cur->f) <= cfg->function_tolerance * (f_prev > 1 ? f_prev : 1) &&
                *optimality > (rt_real)0.99 * opt_prev)
                   ? stalls + 1
                   : 0;
    }
  }
}

/* ---- the entry point (PythonSQPEngine.allocate) ---------------------------------------------- */

int rtalloc_solve(const rtalloc_problem *p, const rtalloc_settings *cfg, rtalloc_state *st,
                  const rt_real tau[3], const rt_real zeta_prev[4], double budget,
                  rt_real zeta_out[4], rtalloc_info *info) {
  rt_real lo[4], hi[4], z0[4], optimality = RT_INF;
  point cur;
  counters c = {0, 0, 0, 0, 0};
  double deadline = (double)INFINITY;
  int j, relaxed = 0, valid_tau = 1, valid_prev = 1, status;
  if (st->clock && budget < (double)INFINITY) deadline = st->clock() + (budget > 0 ? budget : 0);
  for (j = 0; j < 3; ++j)
    valid_tau = valid_tau && -p->max_acceleration <= tau[j] && tau[j] <= p->max_acceleration;
  for (j = 0; j < 4; ++j) valid_prev = valid_prev && is_finite(zeta_prev[j]);
  if (valid_prev) {
    /* The per-sample box (eqs 7-8): bounds.per_sample_box_values. */
    for (j = 0; j < 4; ++j) {
      rt_real a = zeta_prev[j] - p->rate[j], b = zeta_prev[j] + p->rate[j];
      if (a < p->lower[j]) a = p->lower[j];
      if (b > p->upper[j]) b = p->upper[j];
      if (!(a <= b)) {
        a = b = CLIP(zeta_prev[j], p->lower[j], p->upper[j]);
        relaxed = 1;
      }
      lo[j] = a;
      hi[j] = b;
    }
    if (p->fixed_yaw) lo[2] = hi[2] = p->yaw;
    for (j = 0; j < 4; ++j) z0[j] = CLIP(zeta_prev[j], lo[j], hi[j]);
  } else { /* AllocatorBase.hover_zeta: level at hover thrust */
    z0[0] = z0[1] = 0;
    z0[2] = p->fixed_yaw ? p->yaw : 0;
    z0[3] = p->hover_thrust;
    for (j = 0; j < 4; ++j) z0[j] = CLIP(z0[j], p->lower[j], p->upper[j]);
  }
  if (!(valid_tau && valid_prev)) {
    for (j = 0; j < 4; ++j) zeta_out[j] = z0[j];
    status = RTALLOC_STATUS_INVALID_INPUT;
    cur.s[0] = cur.s[1] = cur.s[2] = RT_INF;
  } else {
    /* Closed loop (zeta_prev is the last answer): the reference extrapolated one sample,
     * clipped to the box (PythonSQPEngine._predicted_start). */
    rt_real start[4], *use_start = 0;
    int same = cfg->predicted_start && st->have_last;
    for (j = 0; j < 4 && same; ++j)
      same = RFABS(zeta_prev[j] - st->last_out[j]) <=
             (rt_real)RTALLOC_SAME_REFERENCE * (1 + RFABS(st->last_out[j]));
    if (same) {
      for (j = 0; j < 4; ++j) start[j] = CLIP(2 * zeta_prev[j] - st->last_prev[j], lo[j], hi[j]);
      use_start = start;
    }
    status = iterate(p, cfg, st, tau, z0, lo, hi, deadline, use_start, zeta_out, &cur, &c,
                     &optimality);
    for (j = 0; j < 4; ++j) {
      st->last_prev[j] = zeta_prev[j];
      st->last_out[j] = zeta_out[j];
    }
  }
  st->have_last = valid_tau && valid_prev;
  if (info) {
    info->status = status;
    info->iterations = c.iterations;
    info->qp_iterations = c.qp_iterations;
    info->qp_calls = c.qp_calls;
    info->function_evaluations = c.nfev;
    info->box_relaxed = relaxed;
    info->residual = RSQRT(cur.s[0] * cur.s[0] + cur.s[1] * cur.s[1] + cur.s[2] * cur.s[2]);
    info->optimality = optimality;
  }
  return status;
}
