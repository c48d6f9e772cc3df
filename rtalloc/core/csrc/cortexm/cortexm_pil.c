/*
 * Processor-in-the-loop harness: the baked allocator on the target, fed one allocation at a
 * time over the MPS2 board's first UART (CMSDK APB UART0 at 0x40004000; QEMU -serial stdio),
 * as a flight controller's allocation task would be fed by its position loop.
 *
 * Protocol (little endian, both ways, nothing batched):
 *   host -> target  'R' tau[3] zeta_prev[4]                      (1 + 7 x 8 bytes, doubles)
 *   target -> host  'A' zeta[4] status iterations instructions   (1 + 4 x 8 + 3 x 4 bytes)
 *   host -> target  'Q'                                          (stop: QEMU exits 0)
 * The target converts the doubles to its rt_real (float in the float build) and back.
 * Instructions per allocation from SysTick with QEMU's -icount, calibrated as in
 * cortexm_main.c.
 */
#include <stdint.h>
#include <string.h>

#include "rtalloc_embedded.h"

#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define CPACR (*(volatile uint32_t *)0xE000ED88u)
#define UART_DATA (*(volatile uint32_t *)0x40004000u)
#define UART_STATE (*(volatile uint32_t *)0x40004004u)
#define UART_CTRL (*(volatile uint32_t *)0x40004008u)
#define UART_BAUDDIV (*(volatile uint32_t *)0x40004010u)

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;

static int semihost(int op, void *arg) {
  register int r0 __asm__("r0") = op;
  register void *r1 __asm__("r1") = arg;
  __asm__ volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
  return r0;
}

static void stop(int ok) {
  semihost(0x18, (void *)(uintptr_t)(ok ? 0x20026 : 0x20023));
  for (;;) {
  }
}

static uint8_t get_byte(void) {
  while (!(UART_STATE & 2u)) {
  }
  return (uint8_t)(UART_DATA & 0xFFu);
}

static void put_byte(uint8_t c) {
  while (UART_STATE & 1u) {
  }
  UART_DATA = c;
}

static void get_bytes(void *dst, uint32_t n) {
  uint8_t *p = (uint8_t *)dst;
  while (n--) *p++ = get_byte();
}

static void put_bytes(const void *src, uint32_t n) {
  const uint8_t *p = (const uint8_t *)src;
  while (n--) put_byte(*p++);
}

static uint32_t ticks_now(void) { return SYST_CVR; }
static uint32_t ticks_since(uint32_t start) { return (start - SYST_CVR) & 0xFFFFFFu; }

static uint32_t calibration_ticks(uint32_t n) { /* 2 instructions per iteration */
  uint32_t t0 = ticks_now();
  __asm__ volatile("1: subs %0, %0, #1\n bne 1b\n" : "+r"(n) : : "cc");
  return ticks_since(t0);
}

int main(void) {
  double ipt;
  uint32_t cal;
  SYST_RVR = 0xFFFFFFu;
  SYST_CVR = 0;
  SYST_CSR = 5;
  cal = calibration_ticks(2000000u);
  ipt = cal ? 4000000.0 / (double)cal : 0.0;
  UART_BAUDDIV = 16;
  UART_CTRL = 3; /* TX and RX enabled */
  rtalloc_reset();
  for (;;) {
    double in[7], out[4];
    rt_real tau[3], prev[4], zeta[4];
    rtalloc_info info;
    int32_t reply[3];
    uint32_t t0, dt, j;
    uint8_t cmd = get_byte();
    if (cmd == 'Q') stop(1);
    if (cmd != 'R') stop(0); /* out of step: end with an error the host sees */
    get_bytes(in, sizeof in);
    for (j = 0; j < 3; ++j) tau[j] = (rt_real)in[j];
    for (j = 0; j < 4; ++j) prev[j] = (rt_real)in[3 + j];
    t0 = ticks_now();
    rtalloc_allocate(tau, prev, zeta, &info);
    dt = ticks_since(t0);
    for (j = 0; j < 4; ++j) out[j] = (double)zeta[j];
    reply[0] = info.status;
    reply[1] = info.iterations;
    reply[2] = (int32_t)((double)dt * ipt);
    put_byte('A');
    put_bytes(out, sizeof out);
    put_bytes(reply, sizeof reply);
  }
  return 0;
}

void Reset_Handler(void) {
  uint32_t *src = &_sidata, *dst = &_sdata;
  while (dst < &_edata) *dst++ = *src++;
  for (dst = &_sbss; dst < &_ebss;) *dst++ = 0;
  CPACR |= 0xFu << 20;
  __asm__ volatile("dsb\n isb");
  main();
  stop(1);
}

static void Fault_Handler(void) { stop(0); }

__attribute__((section(".isr_vector"), used)) static void (*const vectors[16])(void) = {
    (void (*)(void))(&_estack), Reset_Handler, Fault_Handler, Fault_Handler, Fault_Handler,
    Fault_Handler, Fault_Handler, 0, 0, 0, 0, Fault_Handler, Fault_Handler, 0, Fault_Handler,
    Fault_Handler};
