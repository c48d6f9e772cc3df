/*
 * The 4-variable box QP through the generated OSQP workspace (embedded mode 2: P's values are
 * updated in place, the sparsity is fixed; A = I). Used by the C SQP and, through ctypes, as the
 * "osqp-codegen" QP back end of the Python SQP.
 */
#include "osqp.h"
#include "workspace.h"
#include "rtalloc_embedded.h"

void rtalloc_qp_warm_start(const rt_real x[4], const rt_real y[4]) {
  OSQPFloat xx[4] = {0, 0, 0, 0}, yy[4] = {0, 0, 0, 0};
  int j;
  if (x && y) {
    for (j = 0; j < 4; ++j) {
      xx[j] = (OSQPFloat)x[j];
      yy[j] = (OSQPFloat)y[j];
    }
  }
  osqp_warm_start(&solver, xx, yy);
}

void rtalloc_qp_reset(void) { rtalloc_qp_warm_start(0, 0); }

double rtalloc_qp_rho(void) { return (double)solver.settings->rho; }

void rtalloc_qp_set_rho(double rho) {
  if (rho > 0 && (OSQPFloat)rho != solver.settings->rho) osqp_update_rho(&solver, (OSQPFloat)rho);
}

int rtalloc_qp_solve(const rt_real P_upper[10], const rt_real q[4], const rt_real l[4],
                     const rt_real u[4], rt_real x[4], rt_real y[4], int *iterations) {
  OSQPFloat Px[10], qq[4], ll[4], uu[4];
  int j;
  for (j = 0; j < 10; ++j) Px[j] = (OSQPFloat)P_upper[j];
  for (j = 0; j < 4; ++j) {
    qq[j] = (OSQPFloat)q[j];
    ll[j] = (OSQPFloat)l[j];
    uu[j] = (OSQPFloat)u[j];
  }
  osqp_update_data_mat(&solver, Px, OSQP_NULL, 10, OSQP_NULL, OSQP_NULL, 0);
  osqp_update_data_vec(&solver, qq, ll, uu);
  osqp_solve(&solver);
  for (j = 0; j < 4; ++j) {
    x[j] = (rt_real)solver.solution->x[j];
    y[j] = (rt_real)solver.solution->y[j];
  }
  *iterations = (int)solver.info->iter;
  return (int)solver.info->status_val;
}
