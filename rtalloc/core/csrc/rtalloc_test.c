/*
 * Unit tests of the C allocator, run by CTest in an `rtalloc codegen` folder
 * (cmake -DRTALLOC_BUILD_TESTS=ON; ctest). Plain C99 with asserts of its own (no framework):
 * every check counts, a failing one prints its line and the program exits 1.
 *
 *   rtalloc_test          every group of tests
 *   rtalloc_test GROUP    one group (random_fixed_yaw, random_free_yaw, invalid_input, limits,
 *                         deadline, baked_entry_point): each is its own CTest test
 *   rtalloc_test --dump   the answers to a fixed sequence, one line per sample (the float and
 *                         double builds are compared by tests/test_c_library.py)
 *
 * The optimality check is independent of the solver: the objective of rtalloc_embedded.h is
 * evaluated here in double from eq 10, its gradient by central differences, and the first-order
 * condition of the box-constrained problem ||zeta - P(zeta - grad f)||_inf is computed on the
 * per-sample box built here from the bounds (eqs 7-8).
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "rtalloc_embedded.h"
#include "rtalloc_params.h"

static int g_checks, g_failures;

#define CHECK(cond, ...)                                    \
  do {                                                      \
    ++g_checks;                                             \
    if (!(cond)) {                                          \
      ++g_failures;                                         \
      if (g_failures <= 20) {                               \
        printf("FAIL %s:%d: %s: ", __FILE__, __LINE__, #cond); \
        printf(__VA_ARGS__);                                \
        printf("\n");                                       \
      }                                                     \
    }                                                       \
  } while (0)

#ifdef RTALLOC_SINGLE_PRECISION
/* float reaches its baked 1e-4 tolerance on its own objective; measured in double, allow 20x. */
#define OPT_SLACK 20.0
#else
#define OPT_SLACK 10.0
#endif

/* ---- deterministic random numbers (xorshift64*) ---------------------------------------- */
static unsigned long long g_rng = 0x9E3779B97F4A7C15ULL;

static double uniform(void) {
  g_rng ^= g_rng >> 12;
  g_rng ^= g_rng << 25;
  g_rng ^= g_rng >> 27;
  return (double)((g_rng * 2685821657736338717ULL) >> 11) * (1.0 / 9007199254740992.0);
}

static double normal(void) {
  double u = uniform(), v = uniform();
  if (u < 1e-300) u = 1e-300;
  return sqrt(-2.0 * log(u)) * cos(6.283185307179586 * v);
}

/* ---- the problem, independently ------------------------------------------------------- */
/* The per-sample box of eqs 7-8 (fixed yaw: a point). Returns 1 when the rate was relaxed. */
static int box(const rtalloc_problem *p, const double prev[4], double lo[4], double hi[4]) {
  int j, relaxed = 0;
  for (j = 0; j < 4; ++j) {
    double l = (double)p->lower[j], u = (double)p->upper[j], r = (double)p->rate[j];
    double a = prev[j] - r > l ? prev[j] - r : l, b = prev[j] + r < u ? prev[j] + r : u;
    if (!(a <= b)) {
      a = b = prev[j] < l ? l : (prev[j] > u ? u : prev[j]);
      relaxed = 1;
    }
    lo[j] = a;
    hi[j] = b;
  }
  if (p->fixed_yaw) lo[2] = hi[2] = (double)p->yaw;
  return relaxed;
}

/* 1/2 ||tau - B(z)||^2 + 1/2 sum w_j (z_j - z0_j)^2 + 1/2 w_yaw (psi - psi_target)^2. */
static double objective(const rtalloc_problem *p, const double tau[3], const double z0[4],
                        const double z[4]) {
  double sf = sin(z[0]), cf = cos(z[0]), st = sin(z[1]), ct = cos(z[1]);
  double sp = sin(z[2]), cp = cos(z[2]), a = z[3] / (double)p->mass;
  double b[3], f = 0.0, d;
  int j;
  b[0] = (sp * sf + cp * st * cf) * a;
  b[1] = (-cp * sf + sp * st * cf) * a;
  b[2] = ct * cf * a - (double)p->g;
  for (j = 0; j < 3; ++j) f += 0.5 * (tau[j] - b[j]) * (tau[j] - b[j]);
  for (j = 0; j < 4; ++j) f += 0.5 * (double)p->weight[j] * (z[j] - z0[j]) * (z[j] - z0[j]);
  d = z[2] - (double)p->yaw_target;
  return f + 0.5 * (double)p->yaw_weight * d * d;
}

/* ||z - P(z - grad f)||_inf on the box, grad f by central differences. */
static double optimality(const rtalloc_problem *p, const double tau[3], const double prev[4],
                         const double z[4]) {
  double lo[4], hi[4], z0[4], worst = 0.0;
  int j;
  box(p, prev, lo, hi);
  for (j = 0; j < 4; ++j) z0[j] = prev[j] < lo[j] ? lo[j] : (prev[j] > hi[j] ? hi[j] : prev[j]);
  for (j = 0; j < 4; ++j) {
    double zp[4], zm[4], h = 1e-6 * (1.0 + fabs(z[j])), g, step, proj;
    if (lo[j] == hi[j]) continue; /* fixed: no freedom */
    memcpy(zp, z, sizeof zp);
    memcpy(zm, z, sizeof zm);
    zp[j] += h;
    zm[j] -= h;
    g = (objective(p, tau, z0, zp) - objective(p, tau, z0, zm)) / (2.0 * h);
    step = z[j] - g;
    proj = step < lo[j] ? lo[j] : (step > hi[j] ? hi[j] : step);
    if (fabs(z[j] - proj) > worst) worst = fabs(z[j] - proj);
  }
  return worst;
}

static int finite4(const rt_real z[4]) {
  int j;
  for (j = 0; j < 4; ++j)
    if (!isfinite((double)z[j])) return 0;
  return 1;
}

/* Inside the magnitude bounds exactly, and inside the per-sample box to the build's rounding
 * (the float build forms prev -/+ rate in float, one rounding from the box computed here). */
static int inside(const rtalloc_problem *p, const double prev[4], const rt_real z[4]) {
  double lo[4], hi[4];
#ifdef RTALLOC_SINGLE_PRECISION
  const double eps = 2.4e-7;
#else
  const double eps = 0.0;
#endif
  int j;
  box(p, prev, lo, hi);
  for (j = 0; j < 4; ++j) {
    double v = (double)z[j], tol = eps * (1.0 + fabs(prev[j]) + (double)p->rate[j]);
    if (j != 2 || !p->fixed_yaw)
      if (!(z[j] >= p->lower[j] && z[j] <= p->upper[j])) return 0;
    if (!(v >= lo[j] - tol && v <= hi[j] + tol)) return 0;
  }
  return 1;
}

static void problem_of(rtalloc_problem *p, int fixed_yaw) {
  *p = *rtalloc_baked_problem();
  p->fixed_yaw = fixed_yaw;
  p->yaw = (rt_real)(fixed_yaw ? 0.061 : 0.0); /* 3.5 deg */
}

static void hover(const rtalloc_problem *p, double prev[4]) {
  prev[0] = prev[1] = 0.0;
  prev[2] = p->fixed_yaw ? (double)p->yaw : 0.0;
  prev[3] = (double)p->hover_thrust;
}

static void to_real(const double *in, rt_real *out, int n) {
  int i;
  for (i = 0; i < n; ++i) out[i] = (rt_real)in[i];
}

/* ---- the tests -------------------------------------------------------------------------- */
/* 10,000 random commands (a tenth of them far beyond the envelope), each from the previous
 * answer: every answer finite and inside its box, every status a known one, and every
 * "converged" answer a first-order point of the box-constrained problem. */
static void test_random_commands(int fixed_yaw) {
  rtalloc_problem p;
  rtalloc_settings s;
  rtalloc_state st;
  double prev[4];
  int k, converged = 0, counts[9] = {0};
  problem_of(&p, fixed_yaw);
  s = *rtalloc_baked_settings();
  memset(&st, 0, sizeof st);
  hover(&p, prev);
  for (k = 0; k < 10000; ++k) {
    double scale = uniform() < 0.1 ? 30.0 : 5.0, t[3], opt;
    rt_real tau[3], zp[4], z[4];
    rtalloc_info info;
    int status, j;
    for (j = 0; j < 3; ++j) t[j] = scale * normal();
    if (k % 97 == 0) /* now and then a jump of the previous reference inside the bounds */
      for (j = 0; j < 4; ++j)
        prev[j] = (double)p.lower[j] + uniform() * (double)(p.upper[j] - p.lower[j]);
    to_real(t, tau, 3);
    to_real(prev, zp, 4);
    for (j = 0; j < 4; ++j) prev[j] = (double)zp[j]; /* the box is around what the solver saw */
    status = rtalloc_solve(&p, &s, &st, tau, zp, (double)INFINITY, z, &info);
    CHECK(status >= 0 && status <= 8 && status == info.status, "status %d", status);
    CHECK(finite4(z), "non-finite answer at sample %d", k);
    CHECK(inside(&p, prev, z), "answer outside its box at sample %d", k);
    CHECK(info.iterations <= s.max_iterations, "iterations %d", info.iterations);
    CHECK(info.function_evaluations <= s.max_function_evaluations + 2, "evaluations %d",
          info.function_evaluations);
    if (status >= 0 && status <= 8) ++counts[status];
    if (status == RTALLOC_STATUS_CONVERGED) {
      double zd[4], td[3];
      ++converged;
      for (j = 0; j < 4; ++j) zd[j] = (double)z[j];
      for (j = 0; j < 3; ++j) td[j] = (double)tau[j];
      opt = optimality(&p, td, prev, zd);
      CHECK(opt <= OPT_SLACK * (double)s.optimality_tolerance + 1e-7,
            "optimality %.3g at sample %d (yaw %s)", opt, k, fixed_yaw ? "fixed" : "free");
    }
    for (j = 0; j < 4; ++j) prev[j] = (double)z[j];
  }
  CHECK(converged > 9000, "only %d of 10000 converged", converged);
  printf("random commands (%s yaw): converged %d, function_tolerance %d, step_tolerance %d, "
         "max_iterations %d, max_evaluations %d, qp_failed %d\n",
         fixed_yaw ? "fixed" : "free", counts[0], counts[1], counts[2], counts[3], counts[4],
         counts[5]);
}

/* Non-finite or huge input: the documented safe output, never a NaN. */
static void test_invalid_input(void) {
  rtalloc_problem p;
  rtalloc_settings s;
  rtalloc_state st;
  rtalloc_info info;
  rt_real prev[4] = {(rt_real)0.1, (rt_real)-0.05, (rt_real)0.02, (rt_real)7.0}, z[4];
  rt_real bad_tau[4][3] = {{(rt_real)NAN, 0, 0}, {0, (rt_real)INFINITY, 0}, {0, 0, (rt_real)-INFINITY},
                           {(rt_real)2e6, 0, 0}};
  rt_real tau[3] = {1, 2, 3}, nan_prev[4] = {0, (rt_real)NAN, 0, 6};
  double prevd[4];
  int i, j;
  problem_of(&p, 0);
  s = *rtalloc_baked_settings();
  memset(&st, 0, sizeof st);
  for (j = 0; j < 4; ++j) prevd[j] = (double)prev[j];
  for (i = 0; i < 4; ++i) {
    int status = rtalloc_solve(&p, &s, &st, bad_tau[i], prev, (double)INFINITY, z, &info);
    CHECK(status == RTALLOC_STATUS_INVALID_INPUT, "bad tau %d: status %d", i, status);
    CHECK(finite4(z) && inside(&p, prevd, z), "bad tau %d: unsafe answer", i);
    for (j = 0; j < 4; ++j) CHECK(z[j] == prev[j], "bad tau %d: not the held reference", i);
  }
  /* A non-finite previous reference: level hover. */
  CHECK(rtalloc_solve(&p, &s, &st, tau, nan_prev, (double)INFINITY, z, &info) ==
            RTALLOC_STATUS_INVALID_INPUT,
        "nan prev");
  CHECK(finite4(z) && z[0] == 0 && z[1] == 0 && z[3] == p.hover_thrust, "nan prev: not hover");
}

/* The iteration and evaluation caps hold, whatever the command. */
static void test_limits(void) {
  rtalloc_problem p;
  rtalloc_settings s;
  rtalloc_state st;
  double prev[4];
  int k, capped = 0;
  problem_of(&p, 0);
  s = *rtalloc_baked_settings();
  s.max_iterations = 1;
  s.max_function_evaluations = 3;
  memset(&st, 0, sizeof st);
  hover(&p, prev);
  for (k = 0; k < 500; ++k) {
    rt_real tau[3], zp[4], z[4];
    rtalloc_info info;
    int status, j;
    for (j = 0; j < 3; ++j) tau[j] = (rt_real)(12.0 * normal());
    to_real(prev, zp, 4);
    status = rtalloc_solve(&p, &s, &st, tau, zp, (double)INFINITY, z, &info);
    CHECK(info.iterations <= 1, "iterations %d", info.iterations);
    CHECK(finite4(z) && inside(&p, prev, z), "capped answer unsafe at %d", k);
    capped += status == RTALLOC_STATUS_MAX_ITERATIONS ||
              status == RTALLOC_STATUS_MAX_FUNCTION_EVALUATIONS;
    for (j = 0; j < 4; ++j) prev[j] = (double)z[j];
  }
  CHECK(capped > 100, "the caps never bound (%d)", capped);
}

/* A clock that jumps a second per reading: every budget runs out at once. */
static double g_fake_time;
static double fake_clock(void) { return g_fake_time += 1.0; }

static void test_deadline(void) {
  rtalloc_problem p;
  rtalloc_settings s;
  rtalloc_state st;
  double prev[4];
  int k, late = 0;
  problem_of(&p, 1);
  s = *rtalloc_baked_settings();
  memset(&st, 0, sizeof st);
  st.clock = fake_clock;
  hover(&p, prev);
  for (k = 0; k < 200; ++k) {
    rt_real tau[3], zp[4], z[4];
    rtalloc_info info;
    int status, j;
    for (j = 0; j < 3; ++j) tau[j] = (rt_real)(8.0 * normal());
    to_real(prev, zp, 4);
    status = rtalloc_solve(&p, &s, &st, tau, zp, 0.5, z, &info);
    CHECK(finite4(z) && inside(&p, prev, z), "late answer unsafe at %d", k);
    CHECK(z[2] == p.yaw, "fixed yaw moved at %d", k);
    late += status == RTALLOC_STATUS_DEADLINE || status == RTALLOC_STATUS_FALLBACK;
    for (j = 0; j < 4; ++j) prev[j] = (double)z[j];
  }
  CHECK(late > 100, "the deadline never bound (%d)", late);
}

/* The firmware entry point is rtalloc_solve on the baked problem with one static state. */
static void test_baked_entry_point(void) {
  rtalloc_state st;
  rt_real prev[4] = {0, 0, 0, (rt_real)6.38}, tau[3] = {(rt_real)1.5, (rt_real)-0.5, (rt_real)0.3};
  rt_real a[4], b[4];
  rtalloc_info ia, ib;
  int j;
  rtalloc_reset();
  memset(&st, 0, sizeof st);
  rtalloc_qp_reset();
  CHECK(rtalloc_solve(rtalloc_baked_problem(), rtalloc_baked_settings(), &st, tau, prev, (double)INFINITY,
                      a, &ia) == RTALLOC_STATUS_CONVERGED,
        "solve");
  rtalloc_qp_reset();
  CHECK(rtalloc_allocate(tau, prev, b, &ib) == RTALLOC_STATUS_CONVERGED, "allocate");
  for (j = 0; j < 4; ++j) CHECK(a[j] == b[j], "component %d differs", j);
}

/* The answers to a fixed sequence (the flown circle of the replay tests, then saturating
 * steps), for the float/double comparison. */
static void dump(void) {
  rtalloc_problem p;
  rtalloc_settings s;
  rtalloc_state st;
  double prev[4];
  int k, j;
  problem_of(&p, 1);
  s = *rtalloc_baked_settings();
  memset(&st, 0, sizeof st);
  hover(&p, prev);
  for (k = 0; k < 400; ++k) {
    double t = 0.01 * k, w = 0.8;
    double td[3] = {3.0 * w * w * cos(w * t), 3.0 * w * w * sin(w * t), 0.5 * sin(2 * w * t)};
    rt_real tau[3], zp[4], z[4];
    rtalloc_info info;
    if (k >= 300) td[0] = (k % 20 < 10 ? 9.0 : -9.0); /* saturating steps */
    to_real(td, tau, 3);
    to_real(prev, zp, 4);
    rtalloc_solve(&p, &s, &st, tau, zp, (double)INFINITY, z, &info);
    printf("%d", info.status);
    for (j = 0; j < 4; ++j) printf(" %.9g", (double)z[j]);
    printf("\n");
    for (j = 0; j < 4; ++j) prev[j] = (double)z[j];
  }
}

static void test_random_fixed_yaw(void) { test_random_commands(1); }
static void test_random_free_yaw(void) { test_random_commands(0); }

/* The groups, each its own CTest test (CMakeLists.txt); no argument runs them all. */
static const struct {
  const char *name;
  void (*run)(void);
} GROUPS[] = {
    {"random_fixed_yaw", test_random_fixed_yaw},
    {"random_free_yaw", test_random_free_yaw},
    {"invalid_input", test_invalid_input},
    {"limits", test_limits},
    {"deadline", test_deadline},
    {"baked_entry_point", test_baked_entry_point},
};
#define N_GROUPS (sizeof GROUPS / sizeof GROUPS[0])

int main(int argc, char **argv) {
  size_t i;
  int ran = 0;
  if (argc > 1 && strcmp(argv[1], "--dump") == 0) {
    dump();
    return 0;
  }
  for (i = 0; i < N_GROUPS; ++i) {
    if (argc > 1 && strcmp(argv[1], GROUPS[i].name) != 0) continue;
    GROUPS[i].run();
    ++ran;
  }
  if (!ran) {
    printf("unknown test group %s; the groups:", argv[1]);
    for (i = 0; i < N_GROUPS; ++i) printf(" %s", GROUPS[i].name);
    printf("\n");
    return 2;
  }
  printf("rtalloc %s (%s) %s: checks %d failures %d\n", RTALLOC_VERSION,
         sizeof(rt_real) == 4 ? "float" : "double", argc > 1 ? argv[1] : "all", g_checks,
         g_failures);
  return g_failures ? 1 : 0;
}
