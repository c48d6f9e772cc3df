/*
 * The firmware entry point: rtalloc_allocate() with the problem and settings baked into
 * rtalloc_params.h by `rtalloc codegen`, and one static state (no clock: no budgets).
 */
#include <math.h>

#include "rtalloc_embedded.h"
#include "rtalloc_params.h"

static const rtalloc_problem g_problem = {
    RTALLOC_MASS, RTALLOC_G, RTALLOC_HOVER_THRUST, RTALLOC_LOWER, RTALLOC_UPPER, RTALLOC_RATE,
    RTALLOC_FIXED_YAW, RTALLOC_YAW, {RTALLOC_W0, RTALLOC_W1, RTALLOC_W2, RTALLOC_W3},
    RTALLOC_YAW_WEIGHT, RTALLOC_YAW_TARGET, RTALLOC_MAX_ACCELERATION};

static const rtalloc_settings g_settings = {
    RTALLOC_MAX_ITERATIONS, RTALLOC_MAX_FUNCTION_EVALUATIONS, RTALLOC_STALL_ITERATIONS,
    RTALLOC_HESSIAN, RTALLOC_INTERIOR_STEP, RTALLOC_ACTIVE_SET_GUESS, RTALLOC_SECOND_ORDER,
    RTALLOC_PREDICTED_START,
    RTALLOC_OPTIMALITY_TOLERANCE, RTALLOC_FUNCTION_TOLERANCE, RTALLOC_CONSTRAINT_TOLERANCE,
    RTALLOC_STEP_TOLERANCE, RTALLOC_ARMIJO, RTALLOC_BACKTRACK, RTALLOC_REFINE_TOLERANCE};

static rtalloc_state g_state;

void rtalloc_reset(void) {
  rtalloc_state_reset(&g_state);
  rtalloc_qp_reset();
}

int rtalloc_allocate(const rt_real tau[3], const rt_real zeta_prev[4], rt_real zeta_out[4],
                     rtalloc_info *info) {
  return rtalloc_solve(&g_problem, &g_settings, &g_state, tau, zeta_prev, (double)INFINITY, zeta_out,
                       info);
}

/* The baked problem, settings and state (for host-side timing and tests). */
const rtalloc_problem *rtalloc_baked_problem(void) { return &g_problem; }
const rtalloc_settings *rtalloc_baked_settings(void) { return &g_settings; }
rtalloc_state *rtalloc_baked_state(void) { return &g_state; }
