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

#include "cortexm_common.h"
#include "rtalloc_embedded.h"

#define UART_DATA (*(volatile uint32_t *)0x40004000u)
#define UART_STATE (*(volatile uint32_t *)0x40004004u)
#define UART_CTRL (*(volatile uint32_t *)0x40004008u)
#define UART_BAUDDIV (*(volatile uint32_t *)0x40004010u)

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

int main(void) {
  double ipt = start_systick();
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
  start_memory_and_fpu();
  main();
  stop(1);
}

static void Fault_Handler(void) { stop(0); }

__attribute__((section(".isr_vector"), used)) static void (*const vectors[16])(void) = {
    (void (*)(void))(&_estack), Reset_Handler, Fault_Handler, Fault_Handler, Fault_Handler,
    Fault_Handler, Fault_Handler, 0, 0, 0, 0, Fault_Handler, Fault_Handler, 0, Fault_Handler,
    Fault_Handler};
