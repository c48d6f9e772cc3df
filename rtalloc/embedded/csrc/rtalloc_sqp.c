/*
 * The SQP of rtalloc.sqp.SQPAllocator (Gauss-Newton Hessian, no second-order escape) in C.
 * It follows the Python code step for step so that the two agree to rounding; see
 * rtalloc_embedded.h for the problem and the contract.
 */
#include <math.h>

#include "osqp.h"
#include "rtalloc_embedded.h"

#ifdef RTALLOC_SINGLE_PRECISION
#define RSQRT sqrtf
#define RSIN sinf
#define RCOS cosf
#define RFABS fabsf
#else
#define RSQRT sqrt
#define RSIN sin
#define RCOS cos
#define RFABS fabs
#endif

/* Active set of the last QP step: -1 lower, +1 upper, 0 free (the next first guess). */
static int g_side[4] = {0, 0, 0, 0};

static int is_finite(rt_real v) { return v == v && v - v == 0; }

void rtalloc_reset(void) {
  int j;
  rtalloc_qp_reset();
  for (j = 0; j < 4; ++j) g_side[j] = 0;
}

/* B(zeta) and J = dB/dzeta (eq 10), as in rtalloc.allocation_model.evaluate. */
static void evaluate(const rt_real z[4], rt_real B[3], rt_real J[12]) {
  rt_real sf = RSIN(z[0]), cf = RCOS(z[0]);
  rt_real st = RSIN(z[1]), ct = RCOS(z[1]);
  rt_real sp = RSIN(z[2]), cp = RCOS(z[2]);
  rt_real a = z[3] / RTALLOC_MASS;
  rt_real inv_m = (rt_real)1 / RTALLOC_MASS;
  rt_real nx = sp * sf + cp * st * cf;
  rt_real ny = -cp * sf + sp * st * cf;
  rt_real nz = ct * cf;
  B[0] = nx * a;
  B[1] = ny * a;
  B[2] = nz * a - RTALLOC_G;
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
}

/* f, s = tau - B, J and grad f with the tie-break (rtalloc.sqp.SQPAllocator._evaluate). */
static rt_real objective(const rt_real tau[3], const rt_real z[4], const rt_real z0[4],
                         rt_real s[3], rt_real J[12], rt_real grad[4]) {
  static const rt_real w[4] = {RTALLOC_W0, RTALLOC_W1, RTALLOC_W2, RTALLOC_W3};
  rt_real B[3], d[4], f;
  int j;
  evaluate(z, B, J);
  s[0] = tau[0] - B[0];
  s[1] = tau[1] - B[1];
  s[2] = tau[2] - B[2];
  for (j = 0; j < 4; ++j) {
    d[j] = z[j] - z0[j];
    grad[j] = w[j] * d[j] - (s[0] * J[j] + s[1] * J[4 + j] + s[2] * J[8 + j]);
  }
  f = (rt_real)0.5 * (s[0] * s[0] + s[1] * s[1] + s[2] * s[2] + w[0] * d[0] * d[0] +
                      w[1] * d[1] * d[1] + w[2] * d[2] * d[2] + w[3] * d[3] * d[3]);
  return f;
}

static rt_real box_optimality(const rt_real z[4], const rt_real g[4], const rt_real lo[4],
                              const rt_real hi[4]) {
  rt_real worst = 0;
  int j;
  for (j = 0; j < 4; ++j) {
    rt_real v = z[j] - g[j];
    rt_real p = v < lo[j] ? lo[j] : (v > hi[j] ? hi[j] : v);
    rt_real gap = RFABS(z[j] - p);
    if (gap > worst) worst = gap;
  }
  return worst;
}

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

/* Solve the small SPD system A x = b (n <= 4, row-major n x n) by Cholesky; 0 if not PD. */
static int solve_spd(int n, const rt_real *A, const rt_real *b, rt_real *x) {
  rt_real L[16], y[4];
  int i, j, k;
  for (i = 0; i < n; ++i) {
    for (j = 0; j <= i; ++j) {
      rt_real acc = A[i * n + j];
      for (k = 0; k < j; ++k) acc -= L[i * 4 + k] * L[j * 4 + k];
      if (i == j) {
        if (!(acc > 0)) return 0;
        L[i * 4 + i] = RSQRT(acc);
      } else {
        L[i * 4 + j] = acc / L[j * 4 + j];
      }
    }
  }
  for (i = 0; i < n; ++i) {
    rt_real acc = b[i];
    for (k = 0; k < i; ++k) acc -= L[i * 4 + k] * y[k];
    y[i] = acc / L[i * 4 + i];
  }
  for (i = n - 1; i >= 0; --i) {
    rt_real acc = y[i];
    for (k = i + 1; k < n; ++k) acc -= L[k * 4 + i] * x[k];
    x[i] = acc / L[i * 4 + i];
  }
  return 1;
}

/* The box QP solved exactly on the active set `side`, kept only if it is a KKT point
 * (rtalloc.qp.active_set.solve_on_active_set). H row-major 4x4. Returns 1 and x, y if so. */
static int solve_on_active_set(const rt_real H[16], const rt_real q[4], const rt_real l[4],
                               const rt_real u[4], const int side[4], rt_real tol,
                               rt_real x[4], rt_real y[4]) {
  int free_idx[4], nf = 0, i, j;
  rt_real A[16], rhs[4], sol[4];
  for (i = 0; i < 4; ++i) {
    x[i] = side[i] < 0 ? l[i] : (side[i] > 0 ? u[i] : 0);
    if (side[i] == 0) free_idx[nf++] = i;
  }
  if (nf > 0) {
    for (i = 0; i < nf; ++i) {
      rt_real acc = q[free_idx[i]];
      for (j = 0; j < 4; ++j)
        if (side[j] != 0) acc += H[free_idx[i] * 4 + j] * x[j];
      rhs[i] = -acc;
      for (j = 0; j < nf; ++j) A[i * nf + j] = H[free_idx[i] * 4 + free_idx[j]];
    }
    if (!solve_spd(nf, A, rhs, sol)) return 0;
    for (i = 0; i < nf; ++i) {
      int k = free_idx[i];
      if (!(l[k] - tol <= sol[i] && sol[i] <= u[k] + tol)) return 0;
      x[k] = sol[i];
    }
  }
  for (i = 0; i < 4; ++i) {
    rt_real g;
    y[i] = 0;
    if (side[i] == 0) continue;
    g = q[i];
    for (j = 0; j < 4; ++j) g += H[i * 4 + j] * x[j];
    if (l[i] != u[i] && side[i] * g > tol * (1 + RFABS(q[i]))) return 0;
    y[i] = -g;
  }
  return 1;
}

/* QP step through OSQP plus the exact refinement (rtalloc.qp.osqp_solver). 1 if usable. */
static int qp_step(const rt_real H[16], const rt_real g[4], const rt_real dl[4],
                   const rt_real du[4], rt_real d[4], int *iters) {
  rt_real Pu[10], x[4], y[4], xr[4], yr[4];
  int side[4], status, j, finite = 1;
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
  status = rtalloc_qp_solve(Pu, g, dl, du, x, y, iters);
  for (j = 0; j < 4; ++j) finite = finite && is_finite(x[j]) && is_finite(y[j]);
  if (!finite || !(status == OSQP_SOLVED || status == OSQP_SOLVED_INACCURATE ||
                   status == OSQP_MAX_ITER_REACHED)) {
    rtalloc_qp_reset(); /* a failed solve can leave a poisoned warm start */
    return 0;
  }
  for (j = 0; j < 4; ++j) side[j] = (x[j] - dl[j] < -y[j]) ? -1 : ((du[j] - x[j] < y[j]) ? 1 : 0);
  if (solve_on_active_set(H, g, dl, du, side, (rt_real)RTALLOC_REFINE_TOLERANCE, xr, yr)) {
    for (j = 0; j < 4; ++j) x[j] = xr[j];
  }
  for (j = 0; j < 4; ++j) {
    if (!(dl[j] - RTALLOC_CONSTRAINT_TOLERANCE <= x[j] && x[j] <= du[j] + RTALLOC_CONSTRAINT_TOLERANCE))
      return 0;
    d[j] = x[j] < dl[j] ? dl[j] : (x[j] > du[j] ? du[j] : x[j]);
  }
  for (j = 0; j < 4; ++j) g_side[j] = d[j] <= dl[j] ? -1 : (d[j] >= du[j] ? 1 : 0);
  return 1;
}

static int guess_active_set(const rt_real H[16], const rt_real g[4], const rt_real dl[4],
                            const rt_real du[4], const rt_real z[4], const rt_real lo[4],
                            const rt_real hi[4], rt_real d[4]) {
  int binding[4], j, pass, any, same;
  rt_real x[4], y[4];
  for (j = 0; j < 4; ++j)
    binding[j] = (z[j] <= lo[j] && g[j] > 0) ? -1 : ((z[j] >= hi[j] && g[j] < 0) ? 1 : 0);
#if RTALLOC_FIXED_YAW
  binding[2] = -1;
#endif
  for (pass = 0; pass < 2; ++pass) {
    const int *side = pass == 0 ? g_side : binding;
    any = 0;
    for (j = 0; j < 4; ++j) any = any || side[j] != 0;
    if (!any) continue;
    if (solve_on_active_set(H, g, dl, du, side, (rt_real)RTALLOC_CONSTRAINT_TOLERANCE, x, y)) {
      for (j = 0; j < 4; ++j) {
        g_side[j] = side[j];
        d[j] = x[j] < dl[j] ? dl[j] : (x[j] > du[j] ? du[j] : x[j]);
      }
      return 1;
    }
    if (pass == 1) break;
    same = 1;
    for (j = 0; j < 4; ++j) same = same && g_side[j] == binding[j];
    if (same) break; /* the second guess is the first: already rejected */
  }
  return 0;
}

int rtalloc_allocate(const rt_real tau[3], const rt_real zeta_prev[4], rt_real zeta_out[4],
                     rtalloc_info *info) {
  static const rt_real lower[4] = RTALLOC_LOWER, upper[4] = RTALLOC_UPPER, rate[4] = RTALLOC_RATE;
  rt_real lo[4], hi[4], z0[4], z[4], zt[4], s[3], J[12], grad[4], st_[3], Jt[12], gt[4];
  rt_real H[16], L[10], d[4], dl[4], du[4], f, ft, optimality, last_step = INFINITY;
  int j, k, relaxed = 0, valid = 1, it = 0, nfev = 0, stalls = 0, qp_failures = 0, qp_iters = 0;
  int qp_calls = 0, status = RTALLOC_STATUS_MAX_ITERATIONS;

  for (j = 0; j < 3; ++j) valid = valid && is_finite(tau[j]);
  for (j = 0; j < 4; ++j) valid = valid && is_finite(zeta_prev[j]);
  /* The per-sample box (eqs 7-8), as rtalloc.bounds.per_sample_box_values. */
  for (j = 0; j < 4; ++j) {
    rt_real p = is_finite(zeta_prev[j]) ? zeta_prev[j] : (j == 3 ? RTALLOC_HOVER_THRUST : 0);
    rt_real a = p - rate[j], b = p + rate[j];
    if (a < lower[j]) a = lower[j];
    if (b > upper[j]) b = upper[j];
    if (!(a <= b)) {
      a = b = p < lower[j] ? lower[j] : (p > upper[j] ? upper[j] : p);
      relaxed = 1;
    }
    lo[j] = a;
    hi[j] = b;
  }
#if RTALLOC_FIXED_YAW
  lo[2] = hi[2] = RTALLOC_YAW;
#endif
  for (j = 0; j < 4; ++j) {
    rt_real p = is_finite(zeta_prev[j]) ? zeta_prev[j] : (j == 3 ? RTALLOC_HOVER_THRUST : 0);
    z0[j] = p < lo[j] ? lo[j] : (p > hi[j] ? hi[j] : p);
    z[j] = z0[j];
  }
  if (!valid) {
    for (j = 0; j < 4; ++j) zeta_out[j] = z0[j];
    if (info) {
      info->status = RTALLOC_STATUS_INVALID_INPUT;
      info->iterations = info->qp_iterations = info->qp_calls = 0;
      info->function_evaluations = 0;
      info->box_relaxed = relaxed;
      info->residual = INFINITY;
      info->optimality = INFINITY;
    }
    return RTALLOC_STATUS_INVALID_INPUT;
  }
  f = objective(tau, z, z0, s, J, grad);
  nfev = 1;
  optimality = box_optimality(z, grad, lo, hi);
  for (;;) {
    rt_real slope;
    int have_d = 0, accepted = 0;
    rt_real alpha = 1;
    if (optimality <= RTALLOC_OPTIMALITY_TOLERANCE) {
      status = RTALLOC_STATUS_CONVERGED;
      break;
    }
    if (last_step <= RTALLOC_STEP_TOLERANCE) {
      status = RTALLOC_STATUS_STEP_TOLERANCE;
      break;
    }
    if (stalls >= RTALLOC_STALL_ITERATIONS) {
      status = RTALLOC_STATUS_FUNCTION_TOLERANCE;
      break;
    }
    if (it >= RTALLOC_MAX_ITERATIONS) {
      status = RTALLOC_STATUS_MAX_ITERATIONS;
      break;
    }
    if (nfev >= RTALLOC_MAX_FUNCTION_EVALUATIONS) {
      status = RTALLOC_STATUS_MAX_FUNCTION_EVALUATIONS;
      break;
    }
    ++it;
    /* Gauss-Newton Hessian J'J + W (eq 13 with the tie-break). */
    {
      static const rt_real w[4] = {RTALLOC_W0, RTALLOC_W1, RTALLOC_W2, RTALLOC_W3};
      int a, b;
      for (a = 0; a < 4; ++a)
        for (b = 0; b < 4; ++b)
          H[a * 4 + b] = J[a] * J[b] + J[4 + a] * J[4 + b] + J[8 + a] * J[8 + b] + (a == b ? w[a] : 0);
    }
#if RTALLOC_FIXED_YAW
    for (k = 0; k < 4; ++k)
      if (k != 2) H[2 * 4 + k] = H[k * 4 + 2] = 0;
#endif
    for (j = 0; j < 4; ++j) {
      dl[j] = lo[j] - z[j];
      du[j] = hi[j] - z[j];
    }
    if (RTALLOC_INTERIOR_STEP && cholesky4(H, L)) {
      rt_real b[4], n[4];
      b[0] = -grad[0];
      b[1] = -grad[1];
      b[2] = RTALLOC_FIXED_YAW ? 0 : -grad[2];
      b[3] = -grad[3];
      cholesky4_solve(L, b, n);
      if (dl[0] < n[0] && n[0] < du[0] && dl[1] < n[1] && n[1] < du[1] &&
          (RTALLOC_FIXED_YAW || (dl[2] < n[2] && n[2] < du[2])) && dl[3] < n[3] && n[3] < du[3]) {
        for (j = 0; j < 4; ++j) d[j] = n[j];
        have_d = 1;
      }
    }
    if (!have_d && RTALLOC_ACTIVE_SET_GUESS) have_d = guess_active_set(H, grad, dl, du, z, lo, hi, d);
    if (!have_d) {
      int iters = 0;
      ++qp_calls;
      have_d = qp_step(H, grad, dl, du, d, &iters);
      qp_iters += iters;
      if (!have_d) ++qp_failures;
    }
    slope = have_d ? grad[0] * d[0] + grad[1] * d[1] + grad[2] * d[2] + grad[3] * d[3] : 0;
    if (!have_d || !(slope < 0)) {
      /* Never trust a failed or non-descent step: projected gradient, scaled. */
      rt_real hmax = 0, scale;
      for (j = 0; j < 16; ++j)
        if (RFABS(H[j]) > hmax) hmax = RFABS(H[j]);
      scale = (rt_real)1 / (hmax > (rt_real)1e-12 ? hmax : (rt_real)1e-12);
      slope = 0;
      for (j = 0; j < 4; ++j) {
        rt_real v = -scale * grad[j];
        d[j] = v < dl[j] ? dl[j] : (v > du[j] ? du[j] : v);
        slope += grad[j] * d[j];
      }
      if (!(slope < 0)) {
        status = RTALLOC_STATUS_STEP_TOLERANCE;
        break;
      }
    }
    /* Armijo backtracking (eq 17). */
    while (nfev < RTALLOC_MAX_FUNCTION_EVALUATIONS) {
      for (j = 0; j < 4; ++j) {
        zt[j] = z[j] + alpha * d[j];
        if (zt[j] < lo[j]) zt[j] = lo[j];
        else if (zt[j] > hi[j]) zt[j] = hi[j];
      }
      ft = objective(tau, zt, z0, st_, Jt, gt);
      ++nfev;
      if (ft <= f + RTALLOC_ARMIJO * alpha * slope && (slope < 0 || ft < f)) {
        accepted = 1;
        break;
      }
      alpha *= RTALLOC_BACKTRACK;
    }
    if (!accepted) {
      status = RTALLOC_STATUS_MAX_FUNCTION_EVALUATIONS;
      break;
    }
    last_step = 0;
    for (j = 0; j < 4; ++j) {
      rt_real step = RFABS(zt[j] - z[j]);
      if (step > last_step) last_step = step;
    }
    {
      rt_real f_prev = f, opt_prev = optimality, small;
      f = ft;
      for (j = 0; j < 4; ++j) {
        z[j] = zt[j];
        grad[j] = gt[j];
      }
      for (j = 0; j < 3; ++j) s[j] = st_[j];
      for (j = 0; j < 12; ++j) J[j] = Jt[j];
      optimality = box_optimality(z, grad, lo, hi);
      small = RFABS(f_prev - f);
      stalls = (small <= RTALLOC_FUNCTION_TOLERANCE * (f_prev > 1 ? f_prev : 1) &&
                optimality > (rt_real)0.99 * opt_prev)
                   ? stalls + 1
                   : 0;
    }
  }
  if (qp_failures && status != RTALLOC_STATUS_CONVERGED) status = RTALLOC_STATUS_QP_FAILED;
  for (j = 0; j < 4; ++j) zeta_out[j] = z[j];
  if (info) {
    info->status = status;
    info->iterations = it;
    info->qp_iterations = qp_iters;
    info->qp_calls = qp_calls;
    info->function_evaluations = nfev;
    info->box_relaxed = relaxed;
    info->residual = RSQRT(s[0] * s[0] + s[1] * s[1] + s[2] * s[2]);
    info->optimality = optimality;
  }
  return status;
}
