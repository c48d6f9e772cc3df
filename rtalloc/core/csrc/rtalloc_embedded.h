/**
 * @file
 * rtalloc native allocator: the SQP of rtalloc (eqs 4-17 of "Trajectory Control of a Quadrotor
 * Using a Control Allocation Approach") in C, with its QP subproblems solved by an OSQP workspace
 * generated for the fixed 4x4 sparsity (embedded mode 2: P's values change, A = I).
 *
 * @verbatim
   zeta = [phi, theta, psi, U1] (rad, rad, rad, N) minimising
       1/2 ||tau - B(zeta)||^2 + 1/2 sum_j w_j (zeta_j - zeta0_j)^2
                              + 1/2 w_yaw (psi - psi_target)^2
   over the per-sample box max(lower, prev - rate) <= zeta <= min(upper, prev + rate),
   tau = desired world acceleration (m/s^2, z up), zeta0 = prev projected onto the box.
   @endverbatim
 *
 * It is step for step the Python engine (rtalloc.core.engine.python_sqp, engine="python", one
 * module per step): the exact Hessian with its positive-definite repair (or Gauss-Newton J'J + W),
 * the second-order escape from saddles (a cyclic-Jacobi eigen-solve of the free block), the
 * interior Newton step, the KKT-verified active-set guess, OSQP with the exact active-set
 * refinement, the projected-gradient fallback, Armijo backtracking, the stopping rules of Table I
 * and an optional time budget.
 *
 * Everything about the vehicle and the problem is a run-time rtalloc_problem, everything about
 * the iteration an rtalloc_settings, so one compiled library serves every vehicle and sample
 * time; rtalloc_state holds what carries over between calls (warm starts). No dynamic memory, no
 * libc beyond <math.h>; iterations bounded by max_iterations and max_function_evaluations. The
 * OSQP workspace is static and shared by all states (each state restores its own warm start
 * before every QP solve): calls must not run concurrently.
 *
 * Firmware that bakes its problem at generation time uses rtalloc_default.c: rtalloc_allocate()
 * with the problem and settings of rtalloc_params.h.
 *
 * The contract, for firmware:
 *
 * - Frames and units. World frame of the paper: x, y horizontal, z up (a NED autopilot negates
 *     its down axis and swaps north/east into this frame); tau in m/s^2, the acceleration the
 *     position loop wants (gravity not included: hover is tau = 0). zeta = [phi, theta, psi, U1]:
 *     roll, pitch, yaw in rad with R = Rz(psi) Ry(theta) Rx(phi), collective thrust in N.
 * - Ownership. The caller owns every array and struct passed in; nothing is kept after a call
 *     except in rtalloc_state (and the static OSQP workspace). No dynamic memory, no libc
 *     beyond <math.h>.
 * - Threads. Not reentrant: the OSQP workspace is one static object. Call from one task, or
 *     serialise the calls; separate states do not make concurrent calls safe.
 * - Output. zeta_out is finite and inside the per-sample box (eqs 7-8) whatever the input and
 *     the status: every status is usable, the status says how good it is (enum rtalloc_status).
 * - Worst case. Each call does at most max_iterations QP steps and max_function_evaluations
 *     evaluations of B (rtalloc_params.h for the baked entry point); the firmware guide's
 *     "Worst case" for what that costs on Cortex-M4F and M7.
 * - Precision. rt_real is double, or float with RTALLOC_SINGLE_PRECISION (the OSQP workspace
 *     must have been generated to match: rtalloc codegen --float).
 */
#ifndef RTALLOC_EMBEDDED_H
#define RTALLOC_EMBEDDED_H

/** The library's version: the Python package's (rtalloc.__version__), checked by the tests. */
#define RTALLOC_VERSION "0.1.0"
#define RTALLOC_VERSION_MAJOR 0
#define RTALLOC_VERSION_MINOR 1
#define RTALLOC_VERSION_PATCH 0

#ifdef __cplusplus
extern "C" {
#endif

#ifdef RTALLOC_SINGLE_PRECISION
typedef float rt_real;
#else
typedef double rt_real;
#endif

/** Status codes (the same meanings as rtalloc.AllocationStatus). Every zeta_out is safe to
 * command; 0 is the constrained optimum, 1-5 and 7 the best iterate found (use it, count it),
 * 6 and 8 a safety fallback (the held reference or level hover: count it, and fail safe if it
 * persists). */
enum rtalloc_status {
  RTALLOC_STATUS_CONVERGED = 0,         /**< first-order optimal to optimality_tolerance */
  RTALLOC_STATUS_FUNCTION_TOLERANCE = 1, /**< the objective stopped improving */
  RTALLOC_STATUS_STEP_TOLERANCE = 2,    /**< the step became negligible */
  RTALLOC_STATUS_MAX_ITERATIONS = 3,    /**< the iteration cap: best iterate */
  RTALLOC_STATUS_MAX_FUNCTION_EVALUATIONS = 4, /**< the evaluation cap: best iterate */
  RTALLOC_STATUS_QP_FAILED = 5,         /**< a QP step failed: best iterate */
  RTALLOC_STATUS_INVALID_INPUT = 6, /**< zeta_out = prev projected onto its box, or level hover */
  RTALLOC_STATUS_DEADLINE = 7,      /**< the budget ran out: best iterate so far */
  RTALLOC_STATUS_FALLBACK = 8       /**< the budget ran out before any improvement: start point */
};

/** The Hessian of the SQP's quadratic model (rtalloc_settings.hessian). */
enum rtalloc_hessian {
  RTALLOC_HESSIAN_EXACT = 0,       /**< the exact Hessian, repaired to positive definite */
  RTALLOC_HESSIAN_GAUSS_NEWTON = 1 /**< J'J plus the weights */
};

/** The problem: vehicle, bounds and objective weights (absolute, not relative). */
typedef struct {
  rt_real mass;         /**< kg */
  rt_real g;            /**< m/s^2 */
  rt_real hover_thrust; /**< N, for the level-hover safe output */
  rt_real lower[4], upper[4], rate[4]; /**< magnitude bounds, per-sample rate bounds */
  int fixed_yaw;        /**< 1: psi = yaw (scenario 1); 0: psi free inside its bounds */
  rt_real yaw;          /**< rad, with fixed_yaw */
  rt_real weight[4];    /**< w: tie-break plus rate smoothing, on zeta - zeta0 */
  rt_real yaw_weight;   /**< w_yaw >= 0: preference for psi_target when the command allows */
  rt_real yaw_target;   /**< rad */
  rt_real max_acceleration; /**< |tau_i| above this is invalid input */
} rtalloc_problem;

/** The iteration (defaults: Table I; see rtalloc.core.sqp_settings.SQPSettings). */
typedef struct {
  int max_iterations;
  int max_function_evaluations;
  int stall_iterations;
  int hessian; /**< enum rtalloc_hessian */
  int interior_step, active_set_guess, second_order;
  int predicted_start; /**< closed loop: also try 2 zeta_prev - the last call's zeta_prev */
  rt_real optimality_tolerance, function_tolerance, constraint_tolerance, step_tolerance;
  rt_real armijo, backtrack;
  rt_real refine_tolerance; /**< of the active-set refinement of an OSQP answer */
} rtalloc_settings;

/** What carries over from one call to the next. Zero-initialise (or rtalloc_state_reset). */
typedef struct {
  int side[4];           /**< active set of the last QP step: -1 lower, +1 upper, 0 free */
  rt_real qp_x[4], qp_y[4]; /**< OSQP warm start of this state */
  double qp_rho;         /**< its ADMM step size (adapted by OSQP); 0: OSQP's initial value */
  double (*clock)(void); /**< seconds, monotonic; NULL: budgets are ignored */
  rt_real last_prev[4], last_out[4]; /**< the last call's zeta_prev and answer */
  int have_last;                     /**< they are set (PythonSQPEngine._last) */
} rtalloc_state;

/** What one allocation did (filled by rtalloc_solve and rtalloc_allocate). */
typedef struct {
  int status;              /**< enum rtalloc_status */
  int iterations;          /**< SQP iterations */
  int qp_iterations;       /**< OSQP ADMM iterations, summed */
  int qp_calls;            /**< OSQP solves */
  int function_evaluations;
  int box_relaxed;         /**< prev lay more than one rate step outside the bounds */
  rt_real residual;        /**< ||tau - B(zeta)|| */
  rt_real optimality;      /**< ||zeta - P(zeta - grad f)||_inf */
} rtalloc_info;

/** One allocation. budget: seconds from now (needs state->clock; INFINITY or <= 0 with no clock:
 * none). zeta_out is always finite and inside the per-sample box. Returns the status. */
int rtalloc_solve(const rtalloc_problem *problem, const rtalloc_settings *settings,
                  rtalloc_state *state, const rt_real tau[3], const rt_real zeta_prev[4],
                  double budget, rt_real zeta_out[4], rtalloc_info *info);

/** Table I's settings with the exact Hessian and every step option on. */
void rtalloc_default_settings(rtalloc_settings *settings);

/** Forget a state's warm starts (keeps its clock). */
void rtalloc_state_reset(rtalloc_state *state);

/** The baked problem of rtalloc_params.h (rtalloc_default.c): one allocation, one static state. */
int rtalloc_allocate(const rt_real tau[3], const rt_real zeta_prev[4], rt_real zeta_out[4],
                     rtalloc_info *info);
/** Forget the baked allocator's warm start. */
void rtalloc_reset(void);
/** The baked problem (rtalloc_params.h). */
const rtalloc_problem *rtalloc_baked_problem(void);
/** The baked settings (rtalloc_params.h). */
const rtalloc_settings *rtalloc_baked_settings(void);
/** The baked allocator's one static state. */
rtalloc_state *rtalloc_baked_state(void);

/** The QP step alone: min 1/2 x'Px + q'x, l <= x <= u, P given by its upper triangle in CSC
 * order (p00 p01 p11 p02 p12 p22 p03 p13 p23 p33), from the workspace's own warm start.
 * Returns OSQP's status_val (1 = solved); x, y and the ADMM iteration count are written. */
int rtalloc_qp_solve(const rt_real P_upper[10], const rt_real q[4], const rt_real l[4],
                     const rt_real u[4], rt_real x[4], rt_real y[4], int *iterations);
/** Set the workspace's warm start (x, y); zeros with NULL. */
void rtalloc_qp_warm_start(const rt_real x[4], const rt_real y[4]);
/** Zero the OSQP warm start. */
void rtalloc_qp_reset(void);
/** The workspace's current ADMM step size rho. */
double rtalloc_qp_rho(void);
/** Set the workspace's ADMM step size rho (refactors the KKT matrix). */
void rtalloc_qp_set_rho(double rho);

#ifdef __cplusplus
}
#endif
#endif
