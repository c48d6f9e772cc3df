/*
 * The allocation task of a flight controller, as rtalloc expects to be called: once per
 * position-loop sample, from one task, with the previous answer. Here the position loop is a
 * recorded-looking stand-in (a circle, then a demand beyond the envelope); on a vehicle, tau is
 * the position controller's output and zeta goes to the attitude controller.
 *
 * Prints one line per 100 samples and a summary; exits 1 if any answer was not finite or a
 * safety fallback persisted (what a firmware would turn into a failsafe).
 */
#include <math.h>
#include <stdio.h>

#include "rtalloc_embedded.h"

#define SAMPLES 1000
#define FALLBACK_LIMIT 5 /* consecutive fallbacks before the vehicle should fail safe */

int main(void) {
  rt_real zeta[4] = {0, 0, 0, (rt_real)6.3765}, next[4]; /* level hover at m g */
  int k, j, fallbacks = 0, worst_run = 0, counts[9] = {0}, nonfinite = 0;
  rtalloc_reset(); /* at arming: forget the warm starts */
  for (k = 0; k < SAMPLES; ++k) {
    double t = 0.01 * k;
    rt_real tau[3]; /* m/s^2, world frame z up, gravity excluded */
    rtalloc_info info;
    int status;
    tau[0] = (rt_real)(k < 800 ? -4.3 * cos(1.2 * t) : 12.0);
    tau[1] = (rt_real)(k < 800 ? -4.3 * sin(1.2 * t) : 0.0);
    tau[2] = (rt_real)(0.5 * sin(0.5 * t));
    status = rtalloc_allocate(tau, zeta, next, &info);
    for (j = 0; j < 4; ++j)
      if (!isfinite((double)next[j])) ++nonfinite;
    ++counts[status >= 0 && status < 9 ? status : 0];
    /* Every status gives a safe zeta; fallbacks (6, 8) count toward a failsafe. */
    if (status == RTALLOC_STATUS_INVALID_INPUT || status == RTALLOC_STATUS_FALLBACK) {
      if (++fallbacks > worst_run) worst_run = fallbacks;
    } else {
      fallbacks = 0;
    }
    for (j = 0; j < 4; ++j) zeta[j] = next[j]; /* the reference the attitude loop tracks */
    if (k % 100 == 0)
      printf("t %.2f s: roll %.2f pitch %.2f yaw %.2f deg, U1 %.2f N, status %d, %d iterations\n",
             t, (double)zeta[0] * 57.29578, (double)zeta[1] * 57.29578,
             (double)zeta[2] * 57.29578, (double)zeta[3], status, info.iterations);
  }
  printf("rtalloc %s: %d samples, converged %d, capped %d, fallbacks %d, non-finite %d\n",
         RTALLOC_VERSION, SAMPLES, counts[RTALLOC_STATUS_CONVERGED],
         counts[RTALLOC_STATUS_MAX_ITERATIONS] + counts[RTALLOC_STATUS_MAX_FUNCTION_EVALUATIONS],
         counts[RTALLOC_STATUS_INVALID_INPUT] + counts[RTALLOC_STATUS_FALLBACK], nonfinite);
  return (nonfinite || worst_run >= FALLBACK_LIMIT) ? 1 : 0;
}
