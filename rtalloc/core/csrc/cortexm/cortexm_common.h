/*
 * What the bare-metal harnesses share (cortexm_main.c: replay, cortexm_pil.c: processor in the
 * loop) on QEMU's MPS2 board: SysTick, the FPU enable, semihosting calls and the exit, the
 * start-up symbols of cortexm.ld, and SysTick's calibration against a loop of known length
 * (with -icount, SysTick counts instructions).
 */
#ifndef RTALLOC_CORTEXM_COMMON_H
#define RTALLOC_CORTEXM_COMMON_H
#include <stdint.h>

#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define CPACR (*(volatile uint32_t *)0xE000ED88u)

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;

static int semihost(int op, void *arg) {
  register int r0 __asm__("r0") = op;
  register void *r1 __asm__("r1") = arg;
  __asm__ volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
  return r0;
}

static void stop(int ok) {
  /* SYS_EXIT with ADP_Stopped_ApplicationExit (QEMU exits 0) or RunTimeErrorUnknown (1). */
  semihost(0x18, (void *)(uintptr_t)(ok ? 0x20026 : 0x20023));
  for (;;) {
  }
}

static uint32_t ticks_now(void) { return SYST_CVR; }
static uint32_t ticks_since(uint32_t start) { return (start - SYST_CVR) & 0xFFFFFFu; }

static uint32_t calibration_ticks(uint32_t n) { /* 2 instructions per iteration */
  uint32_t t0 = ticks_now();
  __asm__ volatile("1: subs %0, %0, #1\n bne 1b\n" : "+r"(n) : : "cc");
  return ticks_since(t0);
}

/* Start SysTick on the processor clock; instructions per tick, from the calibration. */
static double start_systick(void) {
  uint32_t cal;
  SYST_RVR = 0xFFFFFFu;
  SYST_CVR = 0;
  SYST_CSR = 5; /* enable, processor clock */
  cal = calibration_ticks(2000000u);
  return cal ? 4000000.0 / (double)cal : 0.0;
}

/* .data from flash, .bss zeroed, full access to CP10/CP11 (the FPU). */
static void start_memory_and_fpu(void) {
  uint32_t *src = &_sidata, *dst = &_sdata;
  while (dst < &_edata) *dst++ = *src++;
  for (dst = &_sbss; dst < &_ebss;) *dst++ = 0;
  CPACR |= 0xFu << 20;
  __asm__ volatile("dsb\n isb");
}
#endif
