/* Minimal startup for the QEMU mps2-an386 board (Cortex-M4F): a vector table, a reset handler
 * that enables the FPU (CPACR), copies .data, zeroes .bss, opens the semihosting handles and
 * calls main(); exit(status) reaches the host through semihosting SYS_EXIT.
 * Part of ismpc-gen's firmware test harness; not part of the generated controller. */
#include <stdint.h>
#include <stdlib.h>

extern int main(void);
extern void initialise_monitor_handles(void);

extern uint32_t __data_load, __data_start, __data_end, __bss_start__, __bss_end__, __stack_top;

void Reset_Handler(void);
void Fault_Handler(void);
void _init(void);
void _fini(void);

void _init(void) {}
void _fini(void) {}

#define CPACR (*(volatile uint32_t *)0xE000ED88u)

void Reset_Handler(void)
{
    uint32_t *src = &__data_load;
    uint32_t *dst = &__data_start;
    CPACR |= (0xFu << 20);                 /* CP10, CP11: full access (FPU on) */
    __asm volatile ("dsb\n\tisb" ::: "memory");
    while (dst < &__data_end) {
        *dst++ = *src++;
    }
    for (dst = &__bss_start__; dst < &__bss_end__; ++dst) {
        *dst = 0u;
    }
    initialise_monitor_handles();
    exit(main());
}

/* Any fault: report through semihosting SYS_EXIT with a non-zero reason, so the run fails. */
void Fault_Handler(void)
{
    exit(126);
}

__attribute__((section(".isr_vector"), used))
void (*const ismpc_vector_table[16])(void) = {
    (void (*)(void))(&__stack_top),
    Reset_Handler,
    Fault_Handler, /* NMI */
    Fault_Handler, /* HardFault */
    Fault_Handler, /* MemManage */
    Fault_Handler, /* BusFault */
    Fault_Handler, /* UsageFault */
    0, 0, 0, 0,
    Fault_Handler, /* SVCall */
    Fault_Handler, /* DebugMon */
    0,
    Fault_Handler, /* PendSV */
    Fault_Handler, /* SysTick */
};
