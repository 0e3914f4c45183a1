/* Reset for the QEMU board mps2-an386 (a Cortex-M4 with FPU, like the Crazyflie's STM32F405):
 * the vector table and a reset handler that turns the FPU on before newlib's _start runs main
 * (with semihosting for files and output: --specs=rdimon.specs). */
#include <stdint.h>

extern uint32_t __stack;
extern void _start(void);

void reset_handler(void);
void fault_handler(void);

void reset_handler(void) {
    /* CPACR: full access to the coprocessors CP10 and CP11 (the FPU). */
    *(volatile uint32_t *)0xE000ED88u |= 0xFu << 20;
    __asm volatile("dsb\n\tisb");
    _start();
}

void fault_handler(void) {
    for (;;) {
    }
}

__attribute__((section(".vectors"), used)) static const void *const vectors[16] = {
    &__stack,      reset_handler, fault_handler, fault_handler, fault_handler, fault_handler,
    fault_handler, 0,             0,             0,             0,             fault_handler,
    fault_handler, 0,             fault_handler, fault_handler,
};
