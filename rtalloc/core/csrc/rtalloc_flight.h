/*
 * The closed loop of rtalloc.sim.simulation.ClosedLoop in C: one call flies a whole flight.
 *
 * Per control sample: the trajectory reference (sampled beforehand, n x 9: p_r, v_r, a_r), the
 * measured position and velocity (plus noise and bias, optionally delayed), the position PID with
 * its anti-windup (eq 21; conditional or back-calculation), the allocator (closed form, saturated
 * closed form, tilt limit or the C SQP), then n_att attitude samples of the attitude PID (eq 28),
 * each holding the wrench over n_phys RK4 steps of the plant (eqs 1-3: rotor saturation, motor lag,
 * ground contact, drag on the air-relative velocity). The random streams (wind, sensor noise) are
 * generated in numpy and passed in, so this and the Python loop fly the same air; every expression
 * follows the Python code operation for operation (built with -ffp-contract=off), so the two agree
 * to rounding.
 *
 * Units SI, angles in rad, world frame z up (the paper's). Host-only (uses <math.h> and the
 * rtalloc_solve of rtalloc_sqp.c); no allocation: the caller owns every array.
 */
#ifndef RTALLOC_FLIGHT_H
#define RTALLOC_FLIGHT_H

#include "rtalloc_embedded.h"

#ifdef __cplusplus
extern "C" {
#endif

enum rtalloc_flight_allocator {
  RTALLOC_FLIGHT_CLOSED_FORM = 0, /* eqs 22-24 for a fixed yaw, unbounded */
  RTALLOC_FLIGHT_SATURATED = 1,   /* the same, clipped to the per-sample box */
  RTALLOC_FLIGHT_SQP = 2,         /* rtalloc_solve with the given problem/settings/state */
  RTALLOC_FLIGHT_TILT_LIMITED = 3 /* tilt_limited.TiltLimitedAllocator, then the box */
};

/* The position loop's anti-windup (control.AntiWindup). */
enum rtalloc_flight_anti_windup {
  RTALLOC_FLIGHT_CONDITIONAL = 0,     /* the paper's: no growth while the residual is large */
  RTALLOC_FLIGHT_BACK_CALCULATION = 1 /* I += (e - k_b (tau - B(zeta))) dt */
};

/* Status codes written to the log: 0..8 as rtalloc_status, then the closed form's own. */
#define RTALLOC_FLIGHT_SATURATED_STATUS 9

/* Why a flight ended. */
enum rtalloc_flight_end {
  RTALLOC_FLIGHT_DONE = 0,      /* every sample flown */
  RTALLOC_FLIGHT_CRASHED = 1,   /* the state became non-finite: the log ends before it */
  RTALLOC_FLIGHT_BAD_INPUT = 2  /* an invalid configuration (n < 0, missing arrays) */
};

typedef struct {
  /* The plant's vehicle (the model-error vehicle when there is one). */
  double mass, g, thrust_factor, lb, drag_factor; /* lb = arm_length * thrust_factor */
  double Ixx, Iyy, Izz, rotor_inertia, w2_min, w2_max;
  double physics_dt, inv_tm; /* 1 / motor time constant; 0: no lag */
  double c1, c2;             /* drag_linear / m, drag_quadratic / m */
  int ground;
  /* The controllers (the nominal vehicle). */
  double inertia[3];
  double pos_kp[3], pos_ki[3], pos_kd[3], pos_limit[3], control_period;
  double att_kp[3], att_ki[3], att_kd[3], att_limit[3], attitude_period;
  int n_att, n_phys;
  double saturation_tolerance;
  int anti_windup;          /* enum rtalloc_flight_anti_windup */
  double tracking_gain[3];  /* back-calculation's k_b per axis [s^2] */
  /* The allocator. */
  int allocator; /* enum rtalloc_flight_allocator */
  double alloc_mass, alloc_g, yaw; /* closed forms: the nominal vehicle and the fixed yaw */
  double lower[4], upper[4], rate[4]; /* saturated closed form and tilt limit: the bounds */
  double tilt_max;                    /* tilt limit [rad] */
  const rtalloc_problem *problem;     /* SQP */
  const rtalloc_settings *settings;
  rtalloc_state *state;
  double zeta0[4]; /* the allocator's start (hover_zeta) */
  double x0[16];   /* the plant's start */
  /* Inputs per control sample. */
  int n;              /* samples */
  int ring;           /* 0: ref, wind, noise and the log have n rows, row k for sample k; else
                         they have ring rows and sample k is row k % ring (a real-time loop's
                         rolling buffers, refilled and drained by the caller as it flies) */
  const double *ref;  /* n (or ring) x 9 */
  const double *wind; /* n (or ring) x 3 (world m/s), or NULL: calm */
  const double *noise; /* n (or ring) x (6 + 6 n_att) standard normals, or NULL: perfect sensors */
  double position_noise, velocity_noise, attitude_noise, rate_noise;
  double position_bias[3], velocity_bias[3], attitude_bias[3], rate_bias[3];
  int delay_samples; /* position/velocity delay, 0..100 control samples */
} rtalloc_flight;

/* The log: every array n rows (the caller's; ring rows with a ring), row k (k % ring) the state
 * at t_k and its commands. */
typedef struct {
  double *t, *position, *velocity, *position_ref, *velocity_ref, *attitude, *body_rates;
  double *zeta, *tau, *controls, *rotor_speeds, *residual, *solve_time, *iterations;
  double *qp_iterations;
  int *status;
} rtalloc_flight_log;

#define RTALLOC_FLIGHT_MAX_DELAY 100

/* What the loop carries from one sample to the next (ClosedLoop's attributes). */
typedef struct {
  double x[16];      /* the plant's reported state (QuadrotorPlant.state_values) */
  double xi[17];     /* its integrated state, the quaternion for the angles (integration_state) */
  int stale;         /* x's angles lag xi's quaternion */
  double cmd[4];     /* commanded rotor speeds */
  double wind[3];    /* the wind the plant is in */
  int rotors_saturated, landed;
  double zeta[4];    /* the last reference */
  double pos_int[3], att_int[3]; /* the PID integrals */
  int saturated;     /* the last allocation missed tau: the position integrals hold */
  double excess[3];  /* tau - B(zeta) of the last allocation (back-calculation) */
  double line[RTALLOC_FLIGHT_MAX_DELAY + 1][6]; /* the position/velocity delay line */
  int line_len, line_head;
  int k;             /* the next control sample */
} rtalloc_flight_state;

/* The state at sample 0: the plant at f->x0, the allocator at f->zeta0. 0, or
 * RTALLOC_FLIGHT_BAD_INPUT for an invalid configuration. */
int rtalloc_flight_start(const rtalloc_flight *f, rtalloc_flight_state *s);

/* Fly samples s->k .. k_end - 1 (at most f->n) into the log rows of the same index (modulo
 * f->ring when it is set), each
 * allocation within budget seconds (INFINITY: none; the SQP needs its state's clock). Returns
 * the number flown and sets *end (RTALLOC_FLIGHT_CRASHED stops before the bad sample). */
int rtalloc_flight_run(const rtalloc_flight *f, rtalloc_flight_state *s, rtalloc_flight_log *log,
                       int k_end, double budget, int *end);

/* ClosedLoop.hold: fly `samples` control periods on the held reference (a real-time loop's
 * skipped ticks), unlogged. -1 for a flight with sensor noise (not supported), else 0. */
int rtalloc_flight_hold(const rtalloc_flight *f, rtalloc_flight_state *s, int samples);

/* The plant alone (QuadrotorPlant.reset, set_command, step), on the plant fields of f and the
 * x, cmd, wind, rotors_saturated and landed fields of s. */
void rtalloc_plant_reset(const rtalloc_flight *f, rtalloc_flight_state *s, const double x[16]);
void rtalloc_plant_command(const rtalloc_flight *f, rtalloc_flight_state *s, double u1, double u2,
                           double u3, double u4);
void rtalloc_plant_steps(const rtalloc_flight *f, rtalloc_flight_state *s, int steps);

/* One Dryden shaping filter's recursion over samples begin .. end-1 (WindField._turbulence). */
void rtalloc_shaping_filter(int begin, int end, int m, const double *Phi, const double *L,
                            const double *C, double *x, const double *noise, int column,
                            double *out, int stride);

#ifdef __cplusplus
}
#endif
#endif
