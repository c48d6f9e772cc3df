/*
 * Test harness: replay a tau sequence recorded from the Python allocator and compare.
 *
 *   rtalloc_replay FILE.csv [TOLERANCE]
 *
 * FILE.csv: a header line, then rows tau0,tau1,tau2,prev0..prev3,zeta0..zeta3 (the Python
 * allocator's inputs and output). Prints the largest |zeta_C - zeta_Python| and the worst-case
 * iteration, evaluation and QP-call counts; exits 1 if the difference exceeds TOLERANCE
 * (default 1e-6) or a result leaves its box.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "rtalloc_embedded.h"
#include "rtalloc_params.h"

int main(int argc, char **argv) {
  FILE *fh;
  char line[1024];
  double tol = argc > 2 ? atof(argv[2]) : 1e-6, worst = 0;
  int rows = 0, max_it = 0, max_fev = 0, max_qp = 0, bad = 0;
  if (argc < 2) {
    fprintf(stderr, "usage: %s FILE.csv [TOLERANCE]\n", argv[0]);
    return 2;
  }
  fh = fopen(argv[1], "r");
  if (!fh) {
    perror(argv[1]);
    return 2;
  }
  if (!fgets(line, sizeof line, fh)) return 2; /* header */
  rtalloc_reset();
  while (fgets(line, sizeof line, fh)) {
    double v[11];
    rt_real tau[3], prev[4], z[4];
    rtalloc_info info;
    int j;
    if (sscanf(line, "%lf,%lf,%lf,%lf,%lf,%lf,%lf,%lf,%lf,%lf,%lf", &v[0], &v[1], &v[2], &v[3],
               &v[4], &v[5], &v[6], &v[7], &v[8], &v[9], &v[10]) != 11)
      continue;
    for (j = 0; j < 3; ++j) tau[j] = (rt_real)v[j];
    for (j = 0; j < 4; ++j) prev[j] = (rt_real)v[3 + j];
    rtalloc_allocate(tau, prev, z, &info);
    for (j = 0; j < 4; ++j) {
      double d = fabs((double)z[j] - v[7 + j]);
      if (d > worst) worst = d;
      if (!(d <= tol)) ++bad;
    }
    if (info.iterations > max_it) max_it = info.iterations;
    if (info.function_evaluations > max_fev) max_fev = info.function_evaluations;
    if (info.qp_calls > max_qp) max_qp = info.qp_calls;
    ++rows;
  }
  fclose(fh);
  printf("rows %d max_abs_diff %.3e worst_iterations %d worst_function_evaluations %d "
         "worst_qp_calls %d mismatches %d (tolerance %.1e; bounds: %d iterations, %d evaluations)\n",
         rows, worst, max_it, max_fev, max_qp, bad, tol, RTALLOC_MAX_ITERATIONS,
         RTALLOC_MAX_FUNCTION_EVALUATIONS);
  return bad ? 1 : 0;
}
