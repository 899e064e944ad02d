/*
 * Minimal Cortex-M4F start-up for QEMU's mps2-an386 (tools/embedded.py): a vector table,
 * a reset handler that copies .data, clears .bss, enables the FPU (CP10/CP11) and calls
 * main, and exit() through newlib's semihosting (librdimon), which ends QEMU with main's
 * return value. Faults print their name over semihosting and exit with status 3.
 */
#include <stdio.h>
#include <stdlib.h>

extern unsigned long __data_load[], __data_start[], __data_end[], __bss_start[], __bss_end[];
extern unsigned long __stack_top[];
extern void initialise_monitor_handles(void);
extern int main(void);

void reset_handler(void);
void fault_handler(void);
void _init(void);
void _fini(void);

/* -nostartfiles leaves out crti.o/crtn.o; newlib's __libc_init_array and exit call these. */
void _init(void)
{
}

void _fini(void)
{
}

#define CPACR (*(volatile unsigned long *)0xE000ED88UL)

void reset_handler(void)
{
    unsigned long *src = __data_load, *dst = __data_start;
    while (dst < __data_end) {
        *dst++ = *src++;
    }
    for (dst = __bss_start; dst < __bss_end; ++dst) {
        *dst = 0;
    }
    CPACR |= 0xFUL << 20; /* full access to CP10 and CP11: the single-precision FPU */
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    initialise_monitor_handles();
    exit(main());
}

void fault_handler(void)
{
    fputs("FAULT: processor exception\n", stdout);
    exit(3);
}

/* The initial stack pointer, then reset, NMI .. SysTick (15 handlers). */
struct vector_table {
    unsigned long *stack_top;
    void (*handler[15])(void);
};

__attribute__((section(".vectors"), used)) static const struct vector_table vectors = {
    __stack_top,
    {reset_handler, fault_handler, fault_handler, fault_handler, fault_handler, fault_handler,
     0, 0, 0, 0, fault_handler, fault_handler, 0, fault_handler, fault_handler},
};
