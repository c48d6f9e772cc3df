/*
 * Replay harness for a Cortex-M under QEMU (MPS2 board, semihosting; no libc I/O): runs the
 * baked allocator (rtalloc_allocate) over the recorded samples of rtalloc_samples.h, compares
 * with the recorded host/Python results and prints one line:
 *
 *   rows N max_abs_diff_e12 D mismatches M instr_mean I instr_max J stack_bytes S
 *
 * max_abs_diff in units of 1e-12; instructions per allocation from SysTick with QEMU's -icount
 * (calibrated on a loop of known length); stack high-water mark of the allocations by painting.
 * Exits with a run-time error report (QEMU exit status 1) on a mismatch beyond the tolerance.
 */
#include <math.h>
#include <stdint.h>

#include "cortexm_common.h"
#include "rtalloc_embedded.h"
#include "rtalloc_samples.h"

#define STACK_PAINT 0xA5A5A5A5u
#define PAINT_WORDS 4096 /* 16 KiB below the current stack pointer */

static void put(const char *s) { semihost(0x04, (void *)s); }

static void put_uint(unsigned long long v) {
  char buf[24];
  int i = 22;
  buf[23] = 0;
  do {
    buf[i--] = (char)('0' + v % 10);
    v /= 10;
  } while (v && i >= 0);
  put(&buf[i + 1]);
}

int main(void) {
  static rt_real out[4];
  rtalloc_info info;
  double worst = 0, ipt;
  unsigned long long total = 0, worst_ticks = 0;
  uint32_t k, j, mismatches = 0, nonfinite = 0, worst_sample = 0, statuses[10] = {0};
  volatile uint32_t *sp, *lowest;
  ipt = start_systick(); /* instructions per SysTick tick */
  __asm__ volatile("mov %0, sp" : "=r"(sp));
  for (k = 1; k <= PAINT_WORDS; ++k) sp[-(int32_t)k - 16] = STACK_PAINT;
  rtalloc_reset();
  for (k = 0; k < RTALLOC_SAMPLES; ++k) {
    rt_real tau[3], prev[4];
    uint32_t t0, dt;
    for (j = 0; j < 3; ++j) tau[j] = (rt_real)rtalloc_samples[k][j];
    for (j = 0; j < 4; ++j) prev[j] = (rt_real)rtalloc_samples[k][3 + j];
    t0 = ticks_now();
    rtalloc_allocate(tau, prev, out, &info);
    dt = ticks_since(t0);
    total += dt;
    if (dt > worst_ticks) {
      worst_ticks = dt;
      worst_sample = k;
    }
    ++statuses[info.status >= 0 && info.status < 9 ? info.status : 9];
    for (j = 0; j < 4; ++j) {
      if (!isfinite((double)out[j])) ++nonfinite;
      double d = (double)out[j] - rtalloc_samples[k][7 + j];
      if (d < 0) d = -d;
      if (d > worst) worst = d;
      if (!(d <= RTALLOC_REPLAY_TOLERANCE)) ++mismatches;
    }
  }
  lowest = sp - 16 - PAINT_WORDS;
  while (lowest < sp && *lowest == STACK_PAINT) ++lowest;
  put("rows ");
  put_uint(RTALLOC_SAMPLES);
  put(" max_abs_diff_e12 ");
  put_uint((unsigned long long)(worst * 1e12));
  put(" mismatches ");
  put_uint(mismatches);
  put(" instr_mean ");
  put_uint((unsigned long long)((double)total * ipt / RTALLOC_SAMPLES));
  put(" instr_max ");
  put_uint((unsigned long long)((double)worst_ticks * ipt));
  put(" stack_bytes ");
  put_uint((unsigned long long)((uintptr_t)sp - (uintptr_t)lowest));
  put(" nonfinite ");
  put_uint(nonfinite);
  put(" worst_sample ");
  put_uint(worst_sample);
  put(" statuses");
  for (j = 0; j < 10; ++j) {
    put(" ");
    put_uint(statuses[j]);
  }
  put("\n");
  stop(mismatches == 0);
  return 0;
}

void Reset_Handler(void) {
  start_memory_and_fpu();
  main();
  stop(1);
}

static void Fault_Handler(void) {
  put("fault\n");
  stop(0);
}

__attribute__((section(".isr_vector"), used)) static void (*const vectors[16])(void) = {
    (void (*)(void))(&_estack), Reset_Handler, Fault_Handler, Fault_Handler, Fault_Handler,
    Fault_Handler, Fault_Handler, 0, 0, 0, 0, Fault_Handler, Fault_Handler, 0, Fault_Handler,
    Fault_Handler};
