/* Timing harness for one controller step, built -O2 by ismpc_gen/bench/codegen.py.
 * Part of ismpc-gen's benchmark harness (templates/verify/bench_step.c); not generated code.
 *
 * BENCH_CASADI=0: the generated ISMPC step, named through macros as in fuzz_driver.c:
 *   -DFUZZ_HEADER='"pendulum_ismpc.h"' -DFUZZ_P=pendulum_ismpc_ -DFUZZ_U=PENDULUM_ISMPC_
 * BENCH_CASADI=1: a CasADi-generated function casadi_step(x, dt, xbar0, I, u) -> (u+, I+)
 *   of the same step semantics (no NaN/dt guards), called through CasADi's C API.
 * bench_config.h (written by the benchmark) gives BENCH_NX, BENCH_NU, the box, the sample time.
 * Host: ./bench STEPS  -> prints "ns_per_step <v>" and "checksum <v>".
 * BENCH_M4=1 (Cortex-M4 under qemu mps2-an386 -icount shift=0, where one guest instruction
 * is one ns of virtual time): BENCH_STEPS steps timed by SysTick on the 25 MHz processor
 * clock, so one tick is 40 instructions; prints "ticks_per_step <v>" and "checksum <v>".
 * The states fed to the step are drawn once (xorshift, fixed seed) uniformly in the box,
 * 1024 of them, cycled. The figure includes the harness loop (a few instructions). */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#if BENCH_M4
#include <stdint.h>
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#else
#include <time.h>
#endif

#include "bench_config.h"

#define NB (BENCH_NX + BENCH_NU)
#define TABLE 1024

#if BENCH_CASADI
#include "casadi_step.h"
typedef casadi_real real;
#else
#include FUZZ_HEADER
#define FUZZ_CAT_(a, b) a##b
#define FUZZ_CAT(a, b) FUZZ_CAT_(a, b)
#define FN(name) FUZZ_CAT(FUZZ_P, name)
typedef FN(real) real;
#endif

static unsigned long long rng = 0x9E3779B97F4A7C15ull;

static double uniform(void)
{
    rng ^= rng >> 12;
    rng ^= rng << 25;
    rng ^= rng >> 27;
    return (double)((rng * 2685821657736338717ull) >> 11) * (1.0 / 9007199254740992.0);
}

#if BENCH_M4
/* elapsed SysTick ticks since start_timer(), the 24-bit down-counter unwrapped by the
 * caller keeping each timed run below 2^24 ticks (671 M instructions) */
static uint32_t tick_start;

static void start_timer(void)
{
    SYST_RVR = 0xFFFFFFu;
    SYST_CVR = 0u;
    SYST_CSR = 5u; /* enable, processor clock, no interrupt */
    tick_start = SYST_CVR;
}

static double now_ns(void)
{
    return (double)((tick_start - SYST_CVR) & 0xFFFFFFu);
}
#else
static void start_timer(void)
{
}

static double now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}
#endif

static real table[TABLE][BENCH_NX];

#if BENCH_M4
int main(void)
{
    long steps = BENCH_STEPS;
#else
int main(int argc, char **argv)
{
    long steps = argc > 1 ? atol(argv[1]) : 1000000L;
#endif
    long k;
    int i, j;
    double t0, t1, checksum = 0.0;
    real x0[BENCH_NX], u0[BENCH_NU];
    for (i = 0; i < TABLE; ++i) {
        for (j = 0; j < BENCH_NX; ++j) {
            table[i][j] = (real)(BENCH_LO[j] + (BENCH_HI[j] - BENCH_LO[j]) * (0.1 + 0.8 * uniform()));
        }
    }
    for (j = 0; j < BENCH_NX; ++j) {
        x0[j] = table[0][j];
    }
    for (j = 0; j < BENCH_NU; ++j) {
        u0[j] = (real)0;
    }
    start_timer();
#if BENCH_CASADI
    {
        casadi_int sz_arg, sz_res, sz_iw, sz_w;
        const casadi_real **arg;
        casadi_real **res;
        casadi_int *iw;
        casadi_real *w;
        real xb0[NB], integ[BENCH_NU], u[BENCH_NU], integ_new[BENCH_NU], u_new[BENCH_NU];
        real dt = (real)BENCH_SAMPLE_TIME;
        casadi_step_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
        arg = (const casadi_real **)malloc(sizeof(*arg) * (size_t)(sz_arg + 1));
        res = (casadi_real **)malloc(sizeof(*res) * (size_t)(sz_res + 1));
        iw = (casadi_int *)malloc(sizeof(*iw) * (size_t)(sz_iw + 1));
        w = (casadi_real *)malloc(sizeof(*w) * (size_t)(sz_w + 1));
        for (j = 0; j < BENCH_NX; ++j) xb0[j] = x0[j];
        for (j = 0; j < BENCH_NU; ++j) { xb0[BENCH_NX + j] = u0[j]; u[j] = u0[j]; integ[j] = 0; }
        arg[1] = &dt;
        arg[2] = xb0;
        arg[3] = integ;
        arg[4] = u;
        res[0] = u_new;
        res[1] = integ_new;
        t0 = now_ns();
        for (k = 0; k < steps; ++k) {
            arg[0] = table[k & (TABLE - 1)];
            casadi_step(arg, res, iw, w, 0);
            memcpy(u, u_new, sizeof u);
            memcpy(integ, integ_new, sizeof integ);
            checksum += (double)u[0];
        }
        t1 = now_ns();
        free(arg); free(res); free(iw); free(w);
    }
#else
    {
        FN(state) st;
        real u[BENCH_NU];
        FN(init)(&st, x0, u0);
        t0 = now_ns();
        for (k = 0; k < steps; ++k) {
            FN(step)(&st, table[k & (TABLE - 1)], (real)BENCH_SAMPLE_TIME, u);
            checksum += (double)u[0];
        }
        t1 = now_ns();
    }
#endif
#if BENCH_M4
    printf("ticks_per_step %.6f\n", (t1 - t0) / (double)(steps > 0 ? steps : 1));
#else
    printf("ns_per_step %.6f\n", (t1 - t0) / (double)(steps > 0 ? steps : 1));
#endif
    printf("checksum %.17g\n", checksum);
    return 0;
}
