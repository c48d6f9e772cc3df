/*
 * The real-time flight in a native thread (rtalloc_rtloop.h). run() is FixedRateLoop.run and
 * tick() NativeRealTimeStep.__call__, expression for expression, so that on the same virtual
 * clock the two make the same ticks.
 */
#define _GNU_SOURCE /* pthread_setaffinity_np */
#include "rtalloc_rtloop.h"

#include <errno.h>
#include <limits.h>
#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

double rtalloc_monotonic(void); /* rtalloc_timing.c */

struct rtalloc_rtloop {
  rtalloc_rtloop_config c;
  pthread_t thread;
  int started;
  /* Shared with the caller's thread. */
  int filled;  /* caller -> thread: reference rows hold samples < filled */
  int drained; /* caller: log rows of samples < drained are copied out */
  int stop;    /* caller -> thread */
  unsigned seq; /* even: stats consistent; odd: being written (a seqlock, one writer) */
  rtalloc_rtloop_stats stats; /* the copy the caller reads */
  /* The thread's own. */
  rtalloc_rtloop_stats own; /* counted as it goes, copied to stats after each tick */
  double vnow;      /* virtual clock */
  long long n;      /* ticks run (indexes costs) */
  long long flown;  /* samples flown (NativeRealTimeStep.flown) */
  double t_start;
};

/* ---- the clock ------------------------------------------------------------------------ */
static double now_of(const rtalloc_rtloop *l) { return l->c.costs ? l->vnow : rtalloc_monotonic(); }

static void sleep_until(double t) {
  struct timespec ts;
  double s = floor(t);
  ts.tv_sec = (time_t)s;
  ts.tv_nsec = (long)((t - s) * 1e9);
  if (ts.tv_nsec > 999999999L) ts.tv_nsec = 999999999L;
  while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, 0) == EINTR) {
  }
}

/* FixedRateLoop._wait_until: sleep until spin before target, then spin. The virtual clock's
 * sleep of `remaining - spin` and its spin end exactly at target (as the Python test clock's). */
static double wait_until(rtalloc_rtloop *l, double target) {
  double now = now_of(l), remaining = target - now;
  if (l->c.costs) {
    if (remaining > l->c.spin) l->vnow = now + (remaining - l->c.spin);
    if (l->vnow < target) l->vnow = target;
    return l->vnow;
  }
  if (remaining > l->c.spin) {
    sleep_until(target - l->c.spin);
    now = rtalloc_monotonic();
  }
  while (now < target) now = rtalloc_monotonic();
  return now;
}

/* ---- the statistics (seqlock: the caller retries a read that overlapped a write) ---------- */
static void publish_stats(rtalloc_rtloop *l) {
  __atomic_store_n(&l->seq, l->seq + 1, __ATOMIC_RELAXED);
  __atomic_thread_fence(__ATOMIC_RELEASE);
  memcpy(&l->stats, &l->own, sizeof l->stats);
  __atomic_store_n(&l->seq, l->seq + 1, __ATOMIC_RELEASE);
}

void rtalloc_rtloop_read(rtalloc_rtloop *l, rtalloc_rtloop_stats *out) {
  unsigned a, b;
  do {
    a = __atomic_load_n(&l->seq, __ATOMIC_ACQUIRE);
    memcpy(out, &l->stats, sizeof *out);
    __atomic_thread_fence(__ATOMIC_ACQUIRE);
    b = __atomic_load_n(&l->seq, __ATOMIC_RELAXED);
  } while ((a & 1u) || a != b);
}

/* ---- the step: NativeRealTimeStep.__call__ -------------------------------------------- */
static void hold(rtalloc_rtloop *l, long long samples) {
  rtalloc_flight_hold(l->c.flight, l->c.state, (int)samples);
  l->own.held += samples;
}

/* The rows of the shared buffers: the flight's ring, or one per sample without one. */
static int rows_of(const rtalloc_flight *f) { return f->ring > 0 ? f->ring : f->n; }

static int row_of(const rtalloc_rtloop *l, int k) { return k % rows_of(l->c.flight); }

/* Tick k, ending by deadline: the samples behind it held, then one sample flown. 0: stop. */
static int tick(rtalloc_rtloop *l, long long k, double deadline) {
  rtalloc_flight_state *st = l->c.state;
  const int ring = rows_of(l->c.flight);
  long long behind = k - st->k;
  double now, budget;
  int sample, row, flown, end;
  if (behind > 0) /* ticks skipped after an overrun; never past the flight's end */
    hold(l, behind < l->c.samples - st->k ? behind : (long long)(l->c.samples - st->k));
  if (st->k >= l->c.samples) return 0;
  sample = st->k;
  if (sample >= __atomic_load_n(&l->filled, __ATOMIC_ACQUIRE)) {
    l->own.starved += 1; /* the caller fell behind: no reference row for this sample */
    hold(l, 1);
    return 1;
  }
  row = row_of(l, sample);
  if (sample - __atomic_load_n(&l->drained, __ATOMIC_ACQUIRE) >= ring &&
      __atomic_load_n(&l->c.row_sample[row], __ATOMIC_RELAXED) == sample - ring)
    l->own.overwritten += 1;
  __atomic_store_n(&l->c.row_sample[row], -1, __ATOMIC_RELAXED);
  __atomic_thread_fence(__ATOMIC_RELEASE);
  now = now_of(l);
  budget = fmax(deadline - l->c.period + l->c.budget, now + l->c.floor) - now;
  flown = rtalloc_flight_run(l->c.flight, st, (rtalloc_flight_log *)l->c.log, sample + 1, budget,
                             &end);
  __atomic_store_n(&l->c.row_sample[row], flown ? sample : -1, __ATOMIC_RELEASE);
  l->own.end = end;
  if (end != RTALLOC_FLIGHT_DONE) return 0;
  l->flown += flown;
  return l->flown < l->c.samples;
}

/* ---- the loop: FixedRateLoop.run -------------------------------------------------------- */
static void request_realtime(rtalloc_rtloop *l) {
  if (l->c.priority > 0) {
    struct sched_param sp;
    int err;
    memset(&sp, 0, sizeof sp);
    sp.sched_priority = l->c.priority;
    err = pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp);
    if (err == 0)
      l->own.priority = l->c.priority;
    else
      l->own.priority_error = err;
  }
  if (l->c.cpu >= 0) {
    cpu_set_t set;
    int err;
    CPU_ZERO(&set);
    if (l->c.cpu < CPU_SETSIZE) CPU_SET((size_t)l->c.cpu, &set);
    err = l->c.cpu < CPU_SETSIZE ? pthread_setaffinity_np(pthread_self(), sizeof set, &set) : EINVAL;
    if (err == 0)
      l->own.cpu = l->c.cpu;
    else
      l->own.cpu_error = err;
  }
}

static void record(rtalloc_rtloop *l, double late, double used, double done) {
  long long i = l->n % l->c.capacity;
  l->c.lateness[i] = late;
  l->c.compute[i] = used;
  if (late > l->own.lateness_max) l->own.lateness_max = late;
  if (used > l->own.compute_max) l->own.compute_max = used;
  l->n += 1;
  l->own.steps = l->n;
  l->own.k = l->c.state->k;
  l->own.wall_time = done - l->t_start;
}

static void *run(void *arg) {
  rtalloc_rtloop *l = (rtalloc_rtloop *)arg;
  const double period = l->c.period;
  const long long limit = l->c.max_steps > 0 ? l->c.max_steps : LLONG_MAX;
  double t0, end;
  long long k = 0;
  request_realtime(l);
  l->t_start = now_of(l);
  publish_stats(l);
  t0 = l->t_start + l->c.start_delay;
  end = t0 + l->c.duration;
  while (l->n < limit && !__atomic_load_n(&l->stop, __ATOMIC_ACQUIRE)) {
    double target = t0 + (double)k * period, wake, next_deadline, done;
    int more;
    if (target >= end) break;
    wake = wait_until(l, target);
    next_deadline = target + period;
    more = tick(l, k, next_deadline);
    if (l->c.costs) l->vnow += l->c.costs[l->n % l->c.n_costs];
    done = now_of(l);
    record(l, wake - target, done - wake, done);
    if (more && done > next_deadline) {
      /* Skip ahead to the first deadline still in the future; never burst. */
      long long k_next = (long long)ceil((done - t0) / period);
      l->own.missed += 1;
      l->own.skipped += k_next - (k + 1);
      k = k_next;
    } else {
      k += 1;
    }
    publish_stats(l);
    if (!more) break;
  }
  l->own.wall_time = now_of(l) - l->t_start;
  l->own.running = 0;
  publish_stats(l);
  return 0;
}

/* ---- the caller's side ---------------------------------------------------------------- */
rtalloc_rtloop *rtalloc_rtloop_new(const rtalloc_rtloop_config *c) {
  rtalloc_rtloop *l;
  int r;
  if (!c || !c->flight || !c->state || !c->log || !c->row_sample || !c->lateness ||
      !c->compute || rows_of(c->flight) <= 0 || !(c->period > 0.0 && isfinite(c->period)) ||
      !(c->start_delay >= 0.0 && isfinite(c->start_delay)) || !(c->duration > 0.0) ||
      !(c->budget >= 0.0 && c->floor >= 0.0 && c->spin >= 0.0) || c->samples < 0 ||
      c->samples > c->flight->n || c->capacity < 1 || (c->costs && c->n_costs < 1))
    return 0;
  l = (rtalloc_rtloop *)calloc(1, sizeof *l);
  if (!l) return 0;
  l->c = *c;
  if (!c->costs) l->c.n_costs = 0;
  l->vnow = 1000.0; /* within a factor 2 of every time of a short test flight: exact sums */
  l->own.running = 1;
  l->own.cpu = -1;
  l->own.k = c->state->k;
  l->own.end = RTALLOC_FLIGHT_DONE;
  l->stats = l->own;
  for (r = 0; r < rows_of(c->flight); ++r) l->c.row_sample[r] = -1;
  return l;
}

int rtalloc_rtloop_start(rtalloc_rtloop *l) {
  int err = pthread_create(&l->thread, 0, run, l);
  l->started = err == 0;
  if (err) l->stats.running = l->own.running = 0;
  return err;
}

void rtalloc_rtloop_publish(rtalloc_rtloop *l, int filled) {
  __atomic_store_n(&l->filled, filled, __ATOMIC_RELEASE);
}

void rtalloc_rtloop_stop(rtalloc_rtloop *l) { __atomic_store_n(&l->stop, 1, __ATOMIC_RELEASE); }

int rtalloc_rtloop_join(rtalloc_rtloop *l) {
  int err = 0;
  if (l->started) err = pthread_join(l->thread, 0);
  l->started = 0;
  return err;
}

/* One log row, field by field (the widths of rtalloc_flight_log's arrays). */
static void copy_row(const rtalloc_flight_log *src, int r, const rtalloc_flight_log *dst, int m) {
  const size_t to = (size_t)m, from = (size_t)r;
#define COPY(field, w) \
  memcpy(dst->field + (w) * to, src->field + (w) * from, (w) * sizeof *src->field)
  COPY(t, 1u);
  COPY(position, 3u);
  COPY(velocity, 3u);
  COPY(position_ref, 3u);
  COPY(velocity_ref, 3u);
  COPY(attitude, 3u);
  COPY(body_rates, 3u);
  COPY(zeta, 4u);
  COPY(tau, 3u);
  COPY(controls, 4u);
  COPY(rotor_speeds, 4u);
  COPY(residual, 1u);
  COPY(solve_time, 1u);
  COPY(iterations, 1u);
  COPY(qp_iterations, 1u);
  COPY(status, 1u);
#undef COPY
}

int rtalloc_rtloop_drain(rtalloc_rtloop *l, const rtalloc_flight_log *dst, int *samples,
                         int max_rows) {
  rtalloc_rtloop_stats now;
  int j = l->drained, m = 0;
  rtalloc_rtloop_read(l, &now);
  for (; j < now.k && m < max_rows; ++j) {
    int r = row_of(l, j);
    if (__atomic_load_n(&l->c.row_sample[r], __ATOMIC_ACQUIRE) != j) continue; /* held, lost */
    copy_row(l->c.log, r, dst, m);
    __atomic_thread_fence(__ATOMIC_ACQUIRE);
    if (__atomic_load_n(&l->c.row_sample[r], __ATOMIC_RELAXED) != j) continue; /* overwritten */
    samples[m++] = j;
  }
  __atomic_store_n(&l->drained, j, __ATOMIC_RELEASE);
  return m;
}

void rtalloc_rtloop_free(rtalloc_rtloop *l) {
  if (!l) return;
  rtalloc_rtloop_join(l);
  free(l);
}
