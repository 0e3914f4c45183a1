/* The kernel over recorded states, on the host and on the Cortex-M4F in QEMU (mps2-an386).
 *
 * Reads blob.bin (one planner packed with this build's vp_real) and states.bin (x, y, z, yaw per
 * state, vp_real each) from the working folder; writes out.bin: per state the field's input and
 * the guarded input (8 vp_real); prints one "name value" line per figure. On the Cortex-M4F it
 * also counts the instructions of each step with SysTick (QEMU's -icount ties its clock to
 * instructions: VP_INSNS_PER_TICK of them per tick) and the deepest stack the steps used (the
 * stack below main's frame painted before, read after). No heap: static buffers. */
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include "visplan_kernel.h"

#define MAX_BLOB_BYTES (128 * 1024)
#define MAX_STATES 4096
#define STACK_PAINT_BYTES (16 * 1024)
#define PAINT 0xA5C3E187u

static uint64_t blob_store[MAX_BLOB_BYTES / 8];
static vp_real states[4 * MAX_STATES];
static vp_real outputs[8 * MAX_STATES];

static long read_file(const char *name, void *buffer, long capacity) {
    FILE *f = fopen(name, "rb");
    if (f == NULL) return -1;
    long n = (long)fread(buffer, 1, (size_t)capacity, f);
    int more = fgetc(f) != EOF;
    fclose(f);
    return more ? -2 : n;
}

#ifdef __arm__
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#ifndef VP_INSNS_PER_TICK
#define VP_INSNS_PER_TICK 5
#endif

/* The stack pointer: below it nothing is live (no interrupt is enabled), so the steps' depth is
 * read by painting under it before the steps and finding the deepest word changed after. */
static inline __attribute__((always_inline)) uint32_t *stack_pointer(void) {
    uint32_t *sp;
    __asm volatile("mov %0, sp" : "=r"(sp));
    return sp;
}

static uint32_t stack_used(uint32_t *top) {
    uint32_t *p = top - STACK_PAINT_BYTES / 4;
    while (p < top && *p == PAINT) p++;
    return (uint32_t)((uintptr_t)top - (uintptr_t)p);
}
#endif

int main(void) {
    long blob_bytes = read_file("blob.bin", blob_store, sizeof blob_store);
    long state_bytes = read_file("states.bin", states, sizeof states);
    if (blob_bytes <= 0 || state_bytes <= 0 || state_bytes % (long)(4 * sizeof(vp_real)) != 0) {
        printf("error input blob %ld states %ld\n", blob_bytes, state_bytes);
        return 2;
    }
    int n = (int)(state_bytes / (long)(4 * sizeof(vp_real)));
    static vp_planner planner;
    int code = vp_open(blob_store, (size_t)blob_bytes, &planner);
    if (code != VP_OK) {
        printf("error open %d\n", code);
        return 2;
    }
    static vp_mission guard;
    memset(&guard, 0, sizeof guard);
    guard.dt_s = (vp_real)VP_DT_S;
    guard.max_halvings = 12;
    guard.guard_bound = 1;
    vp_reset_guard(&guard);
#ifdef __arm__
    SYST_RVR = 0xFFFFFFu;
    SYST_CVR = 0u;
    SYST_CSR = 5u; /* the processor's clock, counting, no interrupt */
    uint32_t t0 = SYST_CVR, t1 = SYST_CVR;
    uint32_t overhead = (t0 - t1) & 0xFFFFFFu;
    uint64_t field_ticks = 0, guard_ticks = 0;
    uint32_t field_max = 0, guard_max = 0;
    uint32_t *top = stack_pointer();
    for (uint32_t *p = top - STACK_PAINT_BYTES / 4; p < top; p++) *p = PAINT;
#endif
    for (int i = 0; i < n; i++) {
        vp_real *w = outputs + 8 * i;
#ifdef __arm__
        uint32_t a = SYST_CVR;
        vp_velocity(&planner, states + 4 * i, w);
        uint32_t b = SYST_CVR;
        vp_guard(&planner, &guard, states + 4 * i, w, w + 4);
        uint32_t c = SYST_CVR;
        uint32_t field = ((a - b) & 0xFFFFFFu) - overhead, guarded = ((b - c) & 0xFFFFFFu) - overhead;
        field_ticks += field;
        guard_ticks += guarded;
        field_max = field > field_max ? field : field_max;
        guard_max = guarded > guard_max ? guarded : guard_max;
#else
        vp_velocity(&planner, states + 4 * i, w);
        vp_guard(&planner, &guard, states + 4 * i, w, w + 4);
#endif
    }
#ifdef __arm__
    uint32_t stack_bytes = stack_used(top);
#endif
    FILE *f = fopen("out.bin", "wb");
    if (f == NULL || fwrite(outputs, sizeof(vp_real), (size_t)(8 * n), f) != (size_t)(8 * n)) {
        printf("error output\n");
        return 2;
    }
    fclose(f);
    printf("states %d\n", n);
    printf("real_bytes %d\n", (int)sizeof(vp_real));
    printf("guard_interventions %ld\n", (long)guard.guard_interventions);
#ifdef __arm__
    printf("field_instructions_mean %lu\n", (unsigned long)(field_ticks * VP_INSNS_PER_TICK / (uint64_t)n));
    printf("field_instructions_max %lu\n", (unsigned long)(field_max * VP_INSNS_PER_TICK));
    printf("guard_instructions_mean %lu\n", (unsigned long)(guard_ticks * VP_INSNS_PER_TICK / (uint64_t)n));
    printf("guard_instructions_max %lu\n", (unsigned long)(guard_max * VP_INSNS_PER_TICK));
    printf("stack_bytes %lu\n", (unsigned long)stack_bytes);
#endif
    return 0;
}
