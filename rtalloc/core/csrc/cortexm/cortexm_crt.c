/*
 * Start-up for a hosted test program on QEMU's MPS2 board: the vector table, .data copied from
 * flash, the FPU on, then newlib's semihosting C runtime (rdimon: crt0 zeroes .bss, sets the
 * stack and heap from the debugger, calls main, and exit() ends QEMU with main's status).
 * Linked with --specs=rdimon.specs by rtalloc.embedded.cortexm.build_tests.
 */
#include <stdint.h>
extern uint32_t _estack, _sidata, _sdata, _edata;
extern void _start(void);
#define CPACR (*(volatile uint32_t *)0xE000ED88u)
void Reset_Handler(void) {
  uint32_t *src = &_sidata, *dst = &_sdata;
  while (dst < &_edata) *dst++ = *src++; /* .data from flash; crt0 zeroes .bss */
  CPACR |= 0xFu << 20; /* the FPU */
  __asm__ volatile("dsb\n isb");
  _start();
  for (;;) {}
}
static void Fault_Handler(void) { for (;;) {} }
__attribute__((section(".isr_vector"), used)) static void (*const vectors[16])(void) = {
    (void (*)(void))(&_estack), Reset_Handler, Fault_Handler, Fault_Handler, Fault_Handler,
    Fault_Handler, Fault_Handler, 0, 0, 0, 0, Fault_Handler, Fault_Handler, 0, Fault_Handler,
    Fault_Handler};
