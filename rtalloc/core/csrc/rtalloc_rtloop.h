/*
 * The real-time flight in a native thread: rtalloc.rt.realtime.FixedRateLoop with the step of
 * rtalloc.rt.realtime_sim.NativeRealTimeStep, tick for tick, with no Python in the tick.
 *
 * The thread wakes at absolute deadlines t0 + k T (clock_nanosleep on CLOCK_MONOTONIC with
 * TIMER_ABSTIME until `spin` before the deadline, then a spin on the clock), flies one control
 * sample of the compiled closed loop (rtalloc_flight_run: position PID, allocator, attitude PID,
 * plant), records its lateness and compute time, and on an overrun skips ahead to the first
 * deadline still in the future, flying the skipped samples on the held reference
 * (rtalloc_flight_hold), as the Python loop does.
 *
 * The caller (rtalloc.rt.native_thread) shares two rolling buffers with the thread, each of the
 * flight's ring rows (one per sample without a ring): the reference, which it refills ahead of the thread and publishes with
 * rtalloc_rtloop_publish, and the log, which it drains behind it with rtalloc_rtloop_drain. The
 * thread never waits for the caller: a sample whose reference was not published in time is flown
 * on the held reference (counted as starved), and a log row not drained in time is overwritten
 * (counted, and recognised by the drain). Counters and statistics are read with
 * rtalloc_rtloop_read at any time.
 *
 * A virtual clock (config.costs) makes the loop deterministic for tests: time stands still
 * except in the waits (which end exactly at the deadline) and in each tick, which takes
 * costs[n % n_costs] seconds; the Python loop run on the same virtual clock makes the same ticks.
 *
 * Host-only (POSIX threads and clocks); the caller owns every array.
 */
#ifndef RTALLOC_RTLOOP_H
#define RTALLOC_RTLOOP_H

#include "rtalloc_flight.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
  const rtalloc_flight *flight;  /* its ring rows (n without a ring) are the shared buffers */
  rtalloc_flight_state *state;   /* started (rtalloc_flight_start) */
  const rtalloc_flight_log *log; /* ring rows */
  int *row_sample;               /* one per row: the sample a log row holds, -1: none */
  double period;                 /* wall time between ticks [s] */
  double start_delay;            /* from the thread's start to the first tick [s] */
  double duration;               /* from the first tick [s]; INFINITY: none */
  long long max_steps;           /* ticks run at most; <= 0: none */
  double budget;                 /* the allocation's deadline after the tick's deadline [s] */
  double floor;                  /* the allocation gets at least this from its call [s] */
  double spin;                   /* sleep until this long before a deadline, then spin [s] */
  int samples;                   /* the flight's samples (the tick after the last stops) */
  double *lateness, *compute;    /* per tick [s], capacity entries each, tick n at n % capacity */
  long long capacity;
  int priority;                  /* SCHED_FIFO priority for the thread; 0: the default */
  int cpu;                       /* pin the thread to this CPU; -1: unpinned */
  const double *costs;           /* virtual clock (tests): tick n takes costs[n % n_costs] [s] */
  long long n_costs;             /* 0: the wall clock */
} rtalloc_rtloop_config;

/* What the thread measured so far (rtalloc_rtloop_read). */
typedef struct {
  long long steps;      /* ticks run */
  long long missed;     /* ticks that ended after the next tick's deadline */
  long long skipped;    /* deadlines passed over after an overrun */
  long long held;       /* samples flown on the held reference (skipped deadlines, starved) */
  long long starved;    /* ticks whose reference row was not published in time */
  long long overwritten; /* log rows overwritten before they were drained */
  double lateness_max, compute_max; /* over every tick [s] */
  double wall_time;     /* from the start to now, or to the end [s] */
  int k;                /* the next control sample: samples < k are flown or held */
  int running;          /* the thread has not ended */
  int end;              /* enum rtalloc_flight_end of the flight's last call */
  int priority;         /* SCHED_FIFO priority granted, 0: the default scheduler */
  int cpu;              /* CPU pinned to, -1: none */
  int priority_error, cpu_error; /* errno of a refused request, 0 */
} rtalloc_rtloop_stats;

typedef struct rtalloc_rtloop rtalloc_rtloop;

/* A loop for config (copied; the arrays it points to must outlive the loop). NULL for an invalid
 * configuration (no rows, a period that is not finite and > 0, ...) or no memory. */
rtalloc_rtloop *rtalloc_rtloop_new(const rtalloc_rtloop_config *config);
/* Start the thread. 0, or the errno of pthread_create. */
int rtalloc_rtloop_start(rtalloc_rtloop *loop);
/* The reference rows hold every sample < filled (the caller wrote them before this call). */
void rtalloc_rtloop_publish(rtalloc_rtloop *loop, int filled);
/* Ask the thread to end after the tick in progress. */
void rtalloc_rtloop_stop(rtalloc_rtloop *loop);
/* Wait until the thread has ended (0, or the errno of pthread_join). */
int rtalloc_rtloop_join(rtalloc_rtloop *loop);
void rtalloc_rtloop_read(rtalloc_rtloop *loop, rtalloc_rtloop_stats *out);
/* Copy the log rows of the samples flown since the last drain, at most max_rows, into rows
 * 0.. of dst (dst->status: the codes) and their sample numbers into samples; rows overwritten
 * before this call or while it copied are left out. Returns the rows copied. */
int rtalloc_rtloop_drain(rtalloc_rtloop *loop, const rtalloc_flight_log *dst, int *samples,
                         int max_rows);
/* Free a loop whose thread has been joined (or never started). */
void rtalloc_rtloop_free(rtalloc_rtloop *loop);

#ifdef __cplusplus
}
#endif
#endif
