/* Timing of rtalloc_allocate inside C (benchmark and test support; uses libc's clock). */
#define _POSIX_C_SOURCE 199309L
#include <time.h>

#include "rtalloc_embedded.h"

/* Allocate n samples (tau: n x 3, prev: n x 4, row-major), chaining nothing: each call gets its
 * own zeta_prev. Writes zeta (n x 4), the call time in ns, the status and the iterations. */
int rtalloc_time_calls(const rt_real *tau, const rt_real *prev, int n, rt_real *zeta,
                       double *ns, int *status, int *iterations) {
  struct timespec a, b;
  rtalloc_info info;
  int k;
  for (k = 0; k < n; ++k) {
    clock_gettime(CLOCK_MONOTONIC, &a);
    status[k] = rtalloc_allocate(tau + 3 * k, prev + 4 * k, zeta + 4 * k, &info);
    clock_gettime(CLOCK_MONOTONIC, &b);
    ns[k] = (double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec);
    iterations[k] = info.iterations;
  }
  return n;
}
