/* Host helpers: a monotonic clock for budgets, and timing of many calls inside C (benchmarks
 * and tests). Uses libc's clock_gettime; not part of the firmware library. */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <time.h>

#include "rtalloc_embedded.h"

/* Seconds on CLOCK_MONOTONIC (the clock of Python's time.perf_counter on Linux). */
double rtalloc_monotonic(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

/* Allocate n samples (tau: n x 3, prev: n x 4, row-major); with chain != 0 each call's
 * zeta_prev is the previous answer (prev's first row starts it). Writes zeta (n x 4), the call
 * time in ns, the status and the iterations. */
int rtalloc_time_solve(const rtalloc_problem *p, const rtalloc_settings *s, rtalloc_state *st,
                       const rt_real *tau, const rt_real *prev, int n, int chain, rt_real *zeta,
                       double *ns, int *status, int *iterations) {
  struct timespec a, b;
  rtalloc_info info;
  int k;
  for (k = 0; k < n; ++k) {
    const rt_real *pv = (chain && k > 0) ? zeta + 4 * (k - 1) : prev + 4 * k;
    clock_gettime(CLOCK_MONOTONIC, &a);
    status[k] = rtalloc_solve(p, s, st, tau + 3 * k, pv, INFINITY, zeta + 4 * k, &info);
    clock_gettime(CLOCK_MONOTONIC, &b);
    ns[k] = (double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec);
    iterations[k] = info.iterations;
  }
  return n;
}
