/*
 * rtalloc_fly: the closed loop of rtalloc/sim/simulation.py (ClosedLoop, simulate) in C.
 * Each function names its Python twin; the expressions keep the Python order of operations
 * (no FMA contraction: -ffp-contract=off), so both loops fly the same flight to rounding.
 */
#include "rtalloc_flight.h"

#include <math.h>
#include <string.h>

double rtalloc_monotonic(void); /* rtalloc_timing.c */

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif
#define MAX_ACCEL 1.0e6 /* rtalloc.core.inputs.MAX_ACCELERATION */

/* ---- the plant (rtalloc/sim/plant.py, QuadrotorPlant) ---------------------------------- */
/* s->xi is the integrated state (x, v, the quaternion qw qx qy qz, body rates, rotor speeds);
 * s->x the reported one, its Euler angles derived from xi where they are read (s->stale). */
typedef struct {
  const rtalloc_flight *f;
  rtalloc_flight_state *s;
  double inv_I[3]; /* 1 / Ixx, 1 / Iyy, 1 / Izz (QuadrotorPlant._inv_I) */
  double inv_m;    /* 1 / mass */
} plant_t;

static plant_t plant_of(const rtalloc_flight *f, rtalloc_flight_state *s) {
  plant_t pl;
  pl.f = f;
  pl.s = s;
  pl.inv_I[0] = 1.0 / f->Ixx;
  pl.inv_I[1] = 1.0 / f->Iyy;
  pl.inv_I[2] = 1.0 / f->Izz;
  pl.inv_m = 1.0 / f->mass;
  return pl;
}

#define TWO_PI (2.0 * M_PI)

/* rtalloc.core.rotation.quaternion_from_euler. */
static void quaternion_from_euler(double phi, double theta, double psi, double *q) {
  double cf = cos(0.5 * phi), sf = sin(0.5 * phi);
  double ct = cos(0.5 * theta), st = sin(0.5 * theta);
  double cp = cos(0.5 * psi), sp = sin(0.5 * psi);
  q[0] = cf * ct * cp + sf * st * sp;
  q[1] = sf * ct * cp - cf * st * sp;
  q[2] = cf * st * cp + sf * ct * sp;
  q[3] = cf * ct * sp - sf * st * cp;
}

/* plant.euler_from_quaternion: phi, theta, and the psi nearest psi_near. */
static void euler_from_quaternion(const double *q, double psi_near, double *angles) {
  double qw = q[0], qx = q[1], qy = q[2], qz = q[3], s, raw, turns;
  angles[0] = atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy));
  s = 2.0 * (qw * qy - qz * qx);
  s = s > 1.0 ? 1.0 : (s < -1.0 ? -1.0 : s);
  angles[1] = asin(s);
  raw = atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz));
  turns = (psi_near - raw) / TWO_PI;
  angles[2] = isfinite(turns) ? raw + TWO_PI * nearbyint(turns) : NAN;
}

/* QuadrotorPlant.state_values: the reported state brought up to date. */
static void sync_state(rtalloc_flight_state *s) {
  const double *xi = s->xi;
  double angles[3];
  int i;
  if (!s->stale) return;
  euler_from_quaternion(xi + 6, s->x[8], angles);
  for (i = 0; i < 6; ++i) s->x[i] = xi[i];
  for (i = 0; i < 3; ++i) s->x[6 + i] = angles[i];
  for (i = 9; i < 16; ++i) s->x[i] = xi[i + 1];
  s->stale = 0;
}

/* QuadrotorPlant.reset: both states from a reported one. */
static void set_state(rtalloc_flight_state *s, const double x[16]) {
  int i;
  memcpy(s->x, x, sizeof s->x);
  for (i = 0; i < 6; ++i) s->xi[i] = x[i];
  quaternion_from_euler(x[6], x[7], x[8], s->xi + 6);
  for (i = 9; i < 16; ++i) s->xi[i + 1] = x[i];
  s->stale = 0;
}

/* QuadrotorPlant.wrench: U1..U4 from rotor speeds (eq 2). */
static void wrench(const rtalloc_flight *f, const double *w, double u[4]) {
  double a = w[0] * w[0], b = w[1] * w[1], c = w[2] * w[2], d = w[3] * w[3];
  u[0] = f->thrust_factor * (a + b + c + d);
  u[1] = f->lb * (d - b);
  u[2] = f->lb * (c - a);
  u[3] = f->drag_factor * (b - a + d - c);
}

/* QuadrotorPlant._update_contact (and _lift_exceeds_weight). */
static void update_contact(plant_t *pl) {
  const rtalloc_flight *f = pl->f;
  const double *xi = pl->s->xi, *q = xi + 6;
  double u[4];
  int lifts;
  wrench(f, xi + 13, u);
  lifts = u[0] * (q[0] * q[0] - q[1] * q[1] - q[2] * q[2] + q[3] * q[3]) > f->mass * f->g;
  pl->s->landed = f->ground && xi[2] <= 0.0 && xi[5] <= 0.0 && !lifts;
}

/* QuadrotorPlant.set_command: rotor speeds for U1..U4 (eq 2 inverted), saturated. */
static void set_command(plant_t *pl, double u1, double u2, double u3, double u4) {
  const rtalloc_flight *f = pl->f;
  double t = u1 / (4.0 * f->thrust_factor);
  double r = u2 / (2.0 * f->lb);
  double s = u3 / (2.0 * f->lb);
  double y = u4 / (4.0 * f->drag_factor);
  double w2[4];
  int i;
  w2[0] = t - s - y;
  w2[1] = t - r + y;
  w2[2] = t + s - y;
  w2[3] = t + r + y;
  pl->s->rotors_saturated = 0;
  for (i = 0; i < 4; ++i) {
    double v = w2[i];
    if (!(v >= f->w2_min)) { /* also NaN: the rotor stops at its minimum */
      v = f->w2_min;
      pl->s->rotors_saturated = 1;
    } else if (v > f->w2_max) {
      v = f->w2_max;
      pl->s->rotors_saturated = 1;
    }
    pl->s->cmd[i] = sqrt(v);
  }
  if (f->inv_tm == 0.0)
    for (i = 0; i < 4; ++i) pl->s->xi[13 + i] = pl->s->x[12 + i] = pl->s->cmd[i];
  update_contact(pl);
}

/* QuadrotorPlant._rotor_terms: U1/m, U2, U3, U4 and the rotor speed sum. */
static void rotor_terms(const plant_t *pl, const double *xi, double out[5]) {
  const rtalloc_flight *f = pl->f;
  double w1 = xi[13], w2 = xi[14], w3 = xi[15], w4 = xi[16];
  double a1 = w1 * w1, a2 = w2 * w2, a3 = w3 * w3, a4 = w4 * w4;
  out[0] = f->thrust_factor * (a1 + a2 + a3 + a4) * pl->inv_m;
  out[1] = f->lb * (a4 - a2);
  out[2] = f->lb * (a3 - a1);
  out[3] = f->drag_factor * (a2 + a4 - a1 - a3);
  out[4] = w2 + w4 - w1 - w3;
}

/* QuadrotorPlant._rigid_body: the derivative of the first 13 integrated states (eq 1, and
 * eq 3's kinematics as q' = q (0, p, q, r) / 2). */
static void rigid_body(const plant_t *pl, const double *xi, const double rt[5], double d[13]) {
  const rtalloc_flight *f = pl->f;
  double qw = xi[6], qx = xi[7], qy = xi[8], qz = xi[9], p = xi[10], q = xi[11], r = xi[12];
  double Ixx = f->Ixx, Iyy = f->Iyy, Izz = f->Izz, Jr = f->rotor_inertia;
  double fs = rt[0], t2 = rt[1], t3 = rt[2], t4 = rt[3], w_sum = rt[4];
  double ax = 0.0, ay = 0.0, az = 0.0;
  if (f->c1 > 0.0 || f->c2 > 0.0) {
    const double *w = pl->s->wind;
    double vx = xi[3] - w[0], vy = xi[4] - w[1], vz = xi[5] - w[2];
    double k = -(f->c1 + f->c2 * sqrt(vx * vx + vy * vy + vz * vz));
    ax = k * vx;
    ay = k * vy;
    az = k * vz;
  }
  d[0] = xi[3];
  d[1] = xi[4];
  d[2] = xi[5];
  d[3] = 2.0 * (qx * qz + qw * qy) * fs + ax;
  d[4] = 2.0 * (qy * qz - qw * qx) * fs + ay;
  d[5] = (qw * qw - qx * qx - qy * qy + qz * qz) * fs - f->g + az;
  d[6] = 0.5 * (-qx * p - qy * q - qz * r);
  d[7] = 0.5 * (qw * p + qy * r - qz * q);
  d[8] = 0.5 * (qw * q + qz * p - qx * r);
  d[9] = 0.5 * (qw * r + qx * q - qy * p);
  d[10] = ((Iyy - Izz) * q * r - Jr * q * w_sum + t2) * pl->inv_I[0];
  d[11] = ((Izz - Ixx) * p * r + Jr * p * w_sum + t3) * pl->inv_I[1];
  d[12] = ((Ixx - Iyy) * p * q + t4) * pl->inv_I[2];
}

/* QuadrotorPlant.derivative: all 17 integrated states (the rotor terms from xi itself). */
static void derivative(const plant_t *pl, const double *xi, double d[17]) {
  double rt[5];
  int i;
  rotor_terms(pl, xi, rt);
  rigid_body(pl, xi, rt, d);
  for (i = 0; i < 4; ++i)
    d[13 + i] = pl->f->inv_tm == 0.0 ? 0.0 : (pl->s->cmd[i] - xi[13 + i]) * pl->f->inv_tm;
}

/* _rk4 over the first m states (13: the rotor terms held; 17: with the motor lag). */
static void rk4(plant_t *pl, int m, const double rt[5]) {
  double h = pl->f->physics_dt, hh = 0.5 * h, h6 = h / 6.0;
  double k1[17], k2[17], k3[17], k4[17], y[17];
  double *x = pl->s->xi;
  int i;
#define DERIV(xx, kk) (m == 13 ? rigid_body(pl, xx, rt, kk) : derivative(pl, xx, kk))
  memcpy(y, x, sizeof y);
  DERIV(x, k1);
  for (i = 0; i < m; ++i) y[i] = x[i] + hh * k1[i];
  DERIV(y, k2);
  for (i = 0; i < m; ++i) y[i] = x[i] + hh * k2[i];
  DERIV(y, k3);
  for (i = 0; i < m; ++i) y[i] = x[i] + h * k3[i];
  DERIV(y, k4);
#undef DERIV
  for (i = 0; i < m; ++i) x[i] = x[i] + h6 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]);
}

/* QuadrotorPlant._level: level at yaw psi (the yaw angle is the truth on the ground). */
static void level(rtalloc_flight_state *s, double psi) {
  quaternion_from_euler(0.0, 0.0, psi, s->xi + 6);
  s->x[6] = 0.0;
  s->x[7] = 0.0;
  s->x[8] = psi;
}

/* QuadrotorPlant._settle. */
static void settle(rtalloc_flight_state *s) {
  double *xi = s->xi;
  int i;
  sync_state(s);
  level(s, s->x[8]);
  xi[3] = xi[4] = xi[5] = 0.0;
  xi[10] = xi[11] = 0.0;
  for (i = 0; i < 6; ++i) s->x[i] = xi[i];
  s->x[9] = s->x[10] = 0.0;
}

/* QuadrotorPlant._rest_step: on the ground only yaw and the motors evolve. */
static void rest_step(plant_t *pl) {
  rtalloc_flight_state *s = pl->s;
  double *xi = s->xi, h = pl->f->physics_dt, d[17];
  int i;
  settle(s);
  derivative(pl, xi, d);
  xi[12] += h * d[12];
  s->x[11] = xi[12];
  level(s, s->x[8] + h * xi[12]);
  for (i = 13; i < 17; ++i) {
    xi[i] += h * d[i];
    s->x[i - 1] = xi[i];
  }
  update_contact(pl);
}

/* QuadrotorPlant.step (with _touch_down). */
static void plant_step(plant_t *pl) {
  const rtalloc_flight *f = pl->f;
  double *xi = pl->s->xi, *q = xi + 6, n;
  if (pl->s->landed) {
    rest_step(pl);
    return;
  }
  if (f->inv_tm == 0.0) {
    double rt[5];
    rotor_terms(pl, xi, rt);
    rk4(pl, 13, rt);
  } else {
    rk4(pl, 17, 0);
  }
  /* Unit norm again: one Newton step for 1/sqrt (QuadrotorPlant.step). */
  n = 1.5 - 0.5 * (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  q[0] = q[0] * n;
  q[1] = q[1] * n;
  q[2] = q[2] * n;
  q[3] = q[3] * n;
  pl->s->stale = 1;
  if (f->ground && xi[2] <= 0.0) {
    xi[2] = 0.0;
    if (xi[5] < 0.0) xi[5] = 0.0; /* inelastic impact */
    update_contact(pl);
    if (pl->s->landed) settle(pl->s);
  }
}

/* ---- the controllers (rtalloc/sim/control.py) ------------------------------------------ */
/* _Integrator.update: clamped, conditional integration. */
static void integrate(double v[3], const double e[3], const double limit[3], double dt,
                      int saturated) {
  int i;
  for (i = 0; i < 3; ++i) {
    double nv = v[i] + e[i] * dt, lim = limit[i];
    if (saturated && fabs(nv) > fabs(v[i])) continue;
    v[i] = nv > lim ? lim : (nv < -lim ? -lim : nv);
  }
}

/* Python's float a % b for b > 0 (the sign of the divisor). */
static double py_mod(double a, double b) {
  double m = fmod(a, b);
  if (m != 0.0) {
    if ((b < 0.0) != (m < 0.0)) m += b;
  } else {
    m = copysign(0.0, b);
  }
  return m;
}

/* control.wrap_angle: a in [-pi, pi). */
static double wrap_angle(double a) { return py_mod(a + M_PI, 2.0 * M_PI) - M_PI; }

/* _Integrator.update_tracking: back-calculation, clamped. */
static void integrate_tracking(double v[3], const double e[3], const double excess[3],
                               const double gain[3], const double limit[3], double dt) {
  int i;
  for (i = 0; i < 3; ++i) {
    double nv = v[i] + (e[i] - gain[i] * excess[i]) * dt, lim = limit[i];
    v[i] = nv > lim ? lim : (nv < -lim ? -lim : nv);
  }
}

/* ---- the allocators -------------------------------------------------------------------- */
/* FixedYawAllocator.zeta_for_force (allocation_model.attitude_for_direction): the zeta whose
 * thrust per unit mass is the specific force (ax, ay, az). */
static void zeta_for_force(const rtalloc_flight *f, double ax, double ay, double az,
                           double z[4]) {
  double psi = f->yaw;
  double norm = sqrt(ax * ax + ay * ay + az * az), sp, cp, nx, ny, nz, sin_phi;
  if (norm == 0.0) {
    z[0] = 0.0;
    z[1] = 0.0;
    z[2] = psi;
    z[3] = 0.0;
    return;
  }
  nx = ax / norm;
  ny = ay / norm;
  nz = az / norm;
  sp = sin(psi);
  cp = cos(psi);
  sin_phi = sp * nx - cp * ny;
  sin_phi = sin_phi > 1.0 ? 1.0 : (sin_phi < -1.0 ? -1.0 : sin_phi);
  z[0] = asin(sin_phi);
  z[1] = atan2(cp * nx + sp * ny, nz);
  z[2] = psi;
  z[3] = f->alloc_mass * norm;
}

/* The closed form's zeta (FixedYawAllocator.exact_zeta). */
static void closed_form(const rtalloc_flight *f, const double tau[3], double z[4]) {
  zeta_for_force(f, tau[0], tau[1], tau[2] + f->alloc_g, z);
}

/* tilt_limited.horizontal_scale: the factor of the horizontal demand. */
static double horizontal_scale(const rtalloc_flight *f, double ax, double ay, double az,
                               double force_max) {
  double big = fabs(ax) > fabs(ay) ? fabs(ax) : fabs(ay), ux, uy, n, h, limit, rest,
         thrust_limit, s, sp, cp, c, d;
  if (big == 0.0) return 1.0;
  /* |h| and the unit direction without squaring the demand (underflow below 1e-154). */
  ux = ax / big;
  uy = ay / big;
  n = sqrt(ux * ux + uy * uy);
  h = big * n;
  ux = ux / n;
  uy = uy / n;
  limit = az * tan(f->tilt_max);
  rest = force_max * force_max - az * az;
  thrust_limit = rest > 0.0 ? sqrt(rest) : 0.0;
  if (thrust_limit < limit) limit = thrust_limit;
  s = h <= limit ? 1.0 : limit / h;
  sp = sin(f->yaw);
  cp = cos(f->yaw);
  c = cp * ux + sp * uy;
  d = sp * ux - cp * uy;
  if (c != 0.0) {
    double theta_max = c > 0.0 ? f->upper[1] : -f->lower[1];
    double reach = az * tan(theta_max), demand = fabs(c) * h;
    if (reach < s * demand) s = reach / demand;
  }
  if (d != 0.0) {
    double phi_max = d > 0.0 ? f->upper[0] : -f->lower[0], k = sin(phi_max);
    double excess = d * d - k * k;
    if (excess > 0.0) {
      double reach = az * k, demand = h * sqrt(excess);
      if (reach < s * demand) s = reach / demand;
    }
  }
  return s > 0.0 ? s : 0.0;
}

/* TiltLimitedAllocator.unclipped_zeta: vertical priority, then the horizontal demand scaled
 * in its own direction. Returns 1 when a limit acted. */
static int tilt_limited(const rtalloc_flight *f, const double tau[3], double z[4]) {
  double ax = tau[0], ay = tau[1], az = tau[2] + f->alloc_g;
  double lo = f->lower[3] / f->alloc_mass, hi = f->upper[3] / f->alloc_mass;
  double vz = az < lo ? lo : (az > hi ? hi : az);
  double s = horizontal_scale(f, ax, ay, vz, hi);
  zeta_for_force(f, s * ax, s * ay, vz, z);
  return vz != az || s < 1.0;
}

/* simulation.unmet_acceleration: tau - B(zeta) (B as allocation_model.residual_terms). */
static void unmet(const rtalloc_flight *f, const double tau[3], const double z[4], double d[3]) {
  double sf = sin(z[0]), cf = cos(z[0]), st = sin(z[1]), ct = cos(z[1]);
  double sp = sin(z[2]), cp = cos(z[2]), a = z[3] / f->alloc_mass;
  double nx = sp * sf + cp * st * cf, ny = -cp * sf + sp * st * cf, nz = ct * cf;
  d[0] = tau[0] - nx * a;
  d[1] = tau[1] - ny * a;
  d[2] = tau[2] - (nz * a - f->alloc_g);
}

/* AllocatorBase.residual_of: ||tau - B(zeta)|| (evaluate() negates 0 - n a, which is n a
 * exactly, so this is the same number). */
static double residual_of(const rtalloc_flight *f, const double tau[3], const double z[4]) {
  double d[3];
  unmet(f, tau, z, d);
  return sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
}

/* bounds.per_sample_box_values with the closed form's fixed yaw, then np.clip. Returns 1 when
 * a component was clipped (status "saturated"). */
static int saturate(const rtalloc_flight *f, const double prev[4], double z[4]) {
  int j, clipped = 0;
  for (j = 0; j < 4; ++j) {
    double p = prev[j], a = p - f->rate[j], b = p + f->rate[j], v;
    if (a < f->lower[j]) a = f->lower[j];
    if (b > f->upper[j]) b = f->upper[j];
    if (!(a <= b)) a = b = p < f->lower[j] ? f->lower[j] : (p > f->upper[j] ? f->upper[j] : p);
    if (j == 2) a = b = f->yaw;
    v = z[j] < a ? a : z[j];
    v = v > b ? b : v;
    if (v != z[j]) clipped = 1;
    z[j] = v;
  }
  return clipped;
}

/* ---- the loop (ClosedLoop.step, ClosedLoop.hold, simulate) ------------------------------- */
static int finite_vector(const double *v, int n) {
  int i;
  for (i = 0; i < n; ++i)
    if (!isfinite(v[i])) return 0;
  return 1;
}

int rtalloc_flight_start(const rtalloc_flight *f, rtalloc_flight_state *s) {
  plant_t pl = plant_of(f, s);
  memset(s, 0, sizeof *s);
  if (f->n < 0 || f->ring < 0 || !f->ref || f->n_att < 1 || f->n_phys < 1 ||
      f->delay_samples < 0 || f->delay_samples > RTALLOC_FLIGHT_MAX_DELAY ||
      (f->allocator == RTALLOC_FLIGHT_SQP && (!f->problem || !f->settings || !f->state)))
    return RTALLOC_FLIGHT_BAD_INPUT;
  set_state(s, f->x0);
  memcpy(s->zeta, f->zeta0, sizeof s->zeta);
  update_contact(&pl);
  return 0;
}

/* Sensors.position_velocity, with its delay line (a ring of delay_samples + 1 entries). */
static void measure_position(const rtalloc_flight *f, rtalloc_flight_state *s,
                             const double *noise, double pos[3], double vel[3]) {
  const double *x = s->x;
  int i, cap, oldest;
  double *slot;
  if (!noise) {
    for (i = 0; i < 3; ++i) {
      pos[i] = x[i];
      vel[i] = x[3 + i];
    }
    return;
  }
  for (i = 0; i < 3; ++i) {
    pos[i] = x[i] + f->position_bias[i] + f->position_noise * noise[i];
    vel[i] = x[3 + i] + f->velocity_bias[i] + f->velocity_noise * noise[3 + i];
  }
  if (f->delay_samples == 0) return;
  cap = f->delay_samples + 1;
  slot = s->line[(s->line_head + s->line_len) % cap];
  for (i = 0; i < 3; ++i) {
    slot[i] = pos[i];
    slot[3 + i] = vel[i];
  }
  if (s->line_len < cap)
    ++s->line_len;
  else
    s->line_head = (s->line_head + 1) % cap; /* the oldest was overwritten */
  oldest = s->line_head;
  for (i = 0; i < 3; ++i) {
    pos[i] = s->line[oldest][i];
    vel[i] = s->line[oldest][3 + i];
  }
}

/* The allocation of one sample: zeta_out, and the log's status, residual and counters
 * (in row k). */
static void allocate(const rtalloc_flight *f, rtalloc_flight_state *s, const double tau[3],
                     double z[4], rtalloc_flight_log *log, int k, double budget) {
  double t0 = rtalloc_monotonic();
  int status;
  if (f->allocator == RTALLOC_FLIGHT_SQP) {
    rtalloc_info info;
    status = rtalloc_solve(f->problem, f->settings, f->state, tau, s->zeta, budget, z, &info);
    log->residual[k] = info.residual;
    log->iterations[k] = info.iterations;
    log->qp_iterations[k] = info.qp_iterations;
  } else {
    int limited = 0;
    if (f->allocator == RTALLOC_FLIGHT_TILT_LIMITED)
      limited = tilt_limited(f, tau, z);
    else
      closed_form(f, tau, z);
    if (f->allocator != RTALLOC_FLIGHT_CLOSED_FORM && saturate(f, s->zeta, z)) limited = 1;
    status = limited ? RTALLOC_FLIGHT_SATURATED_STATUS : RTALLOC_STATUS_CONVERGED;
    log->residual[k] = residual_of(f, tau, z);
    log->iterations[k] = 0;
    log->qp_iterations[k] = 0;
  }
  log->solve_time[k] = rtalloc_monotonic() - t0;
  log->status[k] = status;
}

/* ClosedLoop.hold(1): the attitude loop (eq 28) and the plant over one control period. */
static void hold(const rtalloc_flight *f, rtalloc_flight_state *s, const double *noise) {
  plant_t pl = plant_of(f, s);
  const double *zeta = s->zeta, *x = s->x;
  int a, i, st;
  for (a = 0; a < f->n_att; ++a) {
    double att[3], rates[3], u[3], e[3], er[3], sf, cf, ct, ee;
    if (noise) { /* Sensors.attitude_rates */
      const double *nn = noise + 6 + 6 * a;
      for (i = 0; i < 3; ++i) {
        att[i] = x[6 + i] + f->attitude_bias[i] + f->attitude_noise * nn[i];
        rates[i] = x[9 + i] + f->rate_bias[i] + f->rate_noise * nn[3 + i];
      }
    } else {
      for (i = 0; i < 3; ++i) {
        att[i] = x[6 + i];
        rates[i] = x[9 + i];
      }
    }
    /* AttitudeController.update with control.euler_rates. */
    sf = sin(att[0]);
    cf = cos(att[0]);
    ct = cos(att[1]);
    ee = sf * rates[1] + cf * rates[2];
    er[0] = rates[0] + ee * sin(att[1]) / ct;
    er[1] = cf * rates[1] - sf * rates[2];
    er[2] = ee / ct;
    e[0] = zeta[0] - att[0];
    e[1] = zeta[1] - att[1];
    e[2] = wrap_angle(zeta[2] - att[2]);
    integrate(s->att_int, e, f->att_limit, f->attitude_period, s->rotors_saturated);
    for (i = 0; i < 3; ++i)
      u[i] = f->inertia[i] *
             (f->att_kp[i] * e[i] - f->att_kd[i] * er[i] + f->att_ki[i] * s->att_int[i]);
    set_command(&pl, zeta[3], u[0], u[1], u[2]);
    for (st = 0; st < f->n_phys; ++st) plant_step(&pl);
    sync_state(s); /* the next sample reads the angles */
  }
}

/* The row of sample k in the inputs and the log (f->ring: a rolling buffer). */
static int row_of(const rtalloc_flight *f, int k) { return f->ring > 0 ? k % f->ring : k; }

int rtalloc_flight_hold(const rtalloc_flight *f, rtalloc_flight_state *s, int samples) {
  int j;
  if (f->noise) return -1; /* held samples would draw attitude noise only: not supported */
  if (f->wind && s->k < f->n)
    for (j = 0; j < 3; ++j) s->wind[j] = f->wind[3 * row_of(f, s->k) + j];
  for (j = 0; j < samples; ++j) hold(f, s, 0);
  s->k += samples;
  return 0;
}

int rtalloc_flight_run(const rtalloc_flight *f, rtalloc_flight_state *s, rtalloc_flight_log *log,
                       int k_end, double budget, int *end) {
  int k, i, flown = 0;
  int stride = 6 + 6 * f->n_att;
  *end = RTALLOC_FLIGHT_DONE;
  if (k_end > f->n) k_end = f->n;
  for (k = s->k; k < k_end; ++k) {
    const int r = row_of(f, k);
    const double *ref = f->ref + 9 * r;
    const double *noise = f->noise ? f->noise + (size_t)stride * r : 0;
    const double *x = s->x;
    double pos[3], vel[3], e[3], tau[3], z[4], ctrl[4];
    if (!finite_vector(x, 16)) {
      *end = RTALLOC_FLIGHT_CRASHED;
      break;
    }
    /* Row k: the state measured at t_k (simulate's x_before) and its commands. */
    log->t[r] = k * f->control_period;
    for (i = 0; i < 3; ++i) {
      log->position[3 * r + i] = x[i];
      log->velocity[3 * r + i] = x[3 + i];
      log->attitude[3 * r + i] = x[6 + i];
      log->body_rates[3 * r + i] = x[9 + i];
      log->position_ref[3 * r + i] = ref[i];
      log->velocity_ref[3 * r + i] = ref[3 + i];
    }
    for (i = 0; i < 4; ++i) log->rotor_speeds[4 * r + i] = x[12 + i];
    measure_position(f, s, noise, pos, vel);
    /* PositionController.update (eq 21). */
    for (i = 0; i < 3; ++i) e[i] = ref[i] - pos[i];
    if (f->anti_windup == RTALLOC_FLIGHT_BACK_CALCULATION)
      integrate_tracking(s->pos_int, e, s->excess, f->tracking_gain, f->pos_limit,
                         f->control_period);
    else
      integrate(s->pos_int, e, f->pos_limit, f->control_period, s->saturated);
    for (i = 0; i < 3; ++i)
      tau[i] = ref[6 + i] + f->pos_kp[i] * e[i] + f->pos_kd[i] * (ref[3 + i] - vel[i]) +
               f->pos_ki[i] * s->pos_int[i];
    if (!(finite_vector(tau, 3) && fabs(tau[0]) <= MAX_ACCEL && fabs(tau[1]) <= MAX_ACCEL &&
          fabs(tau[2]) <= MAX_ACCEL)) {
      *end = RTALLOC_FLIGHT_CRASHED; /* a command no allocator takes: the flight is lost */
      break;
    }
    allocate(f, s, tau, z, log, r, budget);
    s->saturated = log->residual[r] > f->saturation_tolerance;
    if (f->anti_windup == RTALLOC_FLIGHT_BACK_CALCULATION) unmet(f, tau, z, s->excess);
    memcpy(s->zeta, z, sizeof z);
    for (i = 0; i < 3; ++i) log->tau[3 * r + i] = tau[i];
    for (i = 0; i < 4; ++i) log->zeta[4 * r + i] = z[i];
    if (f->wind)
      for (i = 0; i < 3; ++i) s->wind[i] = f->wind[3 * r + i];
    hold(f, s, noise);
    if (!finite_vector(s->x, 16)) {
      *end = RTALLOC_FLIGHT_CRASHED; /* the state blew up within the sample: not logged */
      break;
    }
    wrench(f, s->x + 12, ctrl);
    for (i = 0; i < 4; ++i) log->controls[4 * r + i] = ctrl[i];
    ++flown;
  }
  s->k = k;
  return flown;
}

/* WindField._turbulence's recursion for one Dryden shaping filter of order m (1 or 2), over
 * samples begin .. end-1: x <- Phi x + L e (e: columns column.. of the noise rows, one row per
 * sample after sample 0), out[(k - begin) * stride] = C x. Phi and L row-major m x m. The
 * same operations in the same order as the Python loop, so the two give the same bits. */
void rtalloc_shaping_filter(int begin, int end, int m, const double *Phi, const double *L,
                            const double *C, double *x, const double *noise, int column,
                            double *out, int stride) {
  int k, j = 0;
  for (k = begin; k < end; ++k) {
    if (k > 0) {
      const double *e = noise + 5 * j + column;
      if (m == 1) {
        x[0] = Phi[0] * x[0] + L[0] * e[0];
      } else {
        double a = Phi[0] * x[0] + Phi[1] * x[1] + (L[0] * e[0] + L[1] * e[1]);
        double b = Phi[2] * x[0] + Phi[3] * x[1] + (L[2] * e[0] + L[3] * e[1]);
        x[0] = a;
        x[1] = b;
      }
      ++j;
    }
    out[(k - begin) * stride] = C[0] * x[0] + (m == 2 ? C[1] * x[1] : 0.0);
  }
}

/* ---- the plant alone (rtalloc.sim.native_loop.NativePlant: the SITL peer's plant) ------- */
void rtalloc_plant_reset(const rtalloc_flight *f, rtalloc_flight_state *s, const double x[16]) {
  plant_t pl = plant_of(f, s);
  set_state(s, x);
  update_contact(&pl);
}

void rtalloc_plant_command(const rtalloc_flight *f, rtalloc_flight_state *s, double u1, double u2,
                           double u3, double u4) {
  plant_t pl = plant_of(f, s);
  set_command(&pl, u1, u2, u3, u4);
}

void rtalloc_plant_steps(const rtalloc_flight *f, rtalloc_flight_state *s, int steps) {
  plant_t pl = plant_of(f, s);
  int i;
  for (i = 0; i < steps; ++i) plant_step(&pl);
  sync_state(s);
}
