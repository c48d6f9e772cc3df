/*
 * rtalloc embedded allocator: the SQP of rtalloc (eqs 4-17 of "Trajectory Control of a Quadrotor
 * Using a Control Allocation Approach") in C, with its QP subproblems solved by an OSQP workspace
 * generated for the fixed 4x4 sparsity (embedded mode 2).
 *
 *   zeta = [phi, theta, psi, U1] (rad, rad, rad, N) minimising
 *       1/2 ||tau - B(zeta)||^2 + 1/2 sum_j w_j (zeta_j - zeta0_j)^2
 *   over the per-sample box max(lower, prev - rate) <= zeta <= min(upper, prev + rate),
 *   tau = desired world acceleration (m/s^2, z up), zeta0 = prev projected onto the box.
 *
 * Gauss-Newton Hessian J'J + W (always positive definite through the tie-break W), interior
 * Newton step when it lies strictly inside the box, else the previous QP step's active set if it
 * passes the KKT check, else OSQP followed by an exact active-set refinement; projected-gradient
 * step if a QP fails; Armijo backtracking; the stopping rules of Table I. No dynamic memory, no
 * libc beyond <math.h>; iterations bounded by RTALLOC_MAX_ITERATIONS and
 * RTALLOC_MAX_FUNCTION_EVALUATIONS (rtalloc_params.h, written at generation time together with
 * the vehicle mass, g, the bounds and the tolerances). Not reentrant: one allocator per program
 * (the OSQP workspace and the warm-start state are static).
 */
#ifndef RTALLOC_EMBEDDED_H
#define RTALLOC_EMBEDDED_H

#include "rtalloc_params.h"

#ifdef __cplusplus
extern "C" {
#endif

#ifdef RTALLOC_SINGLE_PRECISION
typedef float rt_real;
#else
typedef double rt_real;
#endif

/* Status codes (the same meanings as rtalloc.AllocationStatus). */
enum rtalloc_status {
  RTALLOC_STATUS_CONVERGED = 0,
  RTALLOC_STATUS_FUNCTION_TOLERANCE = 1,
  RTALLOC_STATUS_STEP_TOLERANCE = 2,
  RTALLOC_STATUS_MAX_ITERATIONS = 3,
  RTALLOC_STATUS_MAX_FUNCTION_EVALUATIONS = 4,
  RTALLOC_STATUS_QP_FAILED = 5,
  RTALLOC_STATUS_INVALID_INPUT = 6 /* non-finite input: zeta_out = prev projected, or level hover */
};

typedef struct {
  int status;              /* enum rtalloc_status */
  int iterations;          /* SQP iterations */
  int qp_iterations;       /* OSQP ADMM iterations, summed */
  int qp_calls;            /* OSQP solves */
  int function_evaluations;
  int box_relaxed;         /* prev lay more than one rate step outside the bounds */
  rt_real residual;        /* ||tau - B(zeta)|| */
  rt_real optimality;      /* ||zeta - P(zeta - grad f)||_inf */
} rtalloc_info;

/* One allocation. zeta_out is always finite and inside the per-sample box. Returns status. */
int rtalloc_allocate(const rt_real tau[3], const rt_real zeta_prev[4], rt_real zeta_out[4],
                     rtalloc_info *info);

/* Forget the warm start (OSQP iterate and remembered active set). */
void rtalloc_reset(void);

/* Zero the OSQP warm start only. */
void rtalloc_qp_reset(void);

/* The QP step alone: min 1/2 x'Px + q'x, l <= x <= u, P given by its upper triangle in CSC
 * order (p00 p01 p11 p02 p12 p22 p03 p13 p23 p33). Returns OSQP's status_val (1 = solved);
 * x, y and the ADMM iteration count are written. Shares the allocator's workspace. */
int rtalloc_qp_solve(const rt_real P_upper[10], const rt_real q[4], const rt_real l[4],
                     const rt_real u[4], rt_real x[4], rt_real y[4], int *iterations);

#ifdef __cplusplus
}
#endif
#endif
