/*
 * A complete bare-metal Cortex-M4F program around a generated controller: the way from
 * generated/ into a firmware tree, built and run in CI (tests/test_firmware.py).
 *
 *   startup      ../../templates/firmware/startup_mps2_an386.c (vector table, FPU on, .data/.bss,
 *                semihosting), linker script ../../templates/firmware/mps2_an386.ld
 *   controller   chua_ismpc.c/.h, rendered in single precision (`ismpc-gen render
 *                generated/chua --precision single`), compiled unchanged
 *   plant        Chua's circuit (ismpc_gen/examples/chua.toml) in C, integrated with RK4 over
 *                each sample while the input is held (zero-order hold)
 *   loop         every CHUA_ISMPC_SAMPLE_TIME: step the controller with the measured state,
 *                stop on a status flag or when the certified margin V/level exceeds 1
 *
 * It prints a trajectory summary through semihosting and returns 0 only when the run ended
 * inside X x U with every flag clear and the margin never above 1.
 */
#include <math.h>
#include <stdio.h>

#include "chua_ismpc.h"

#define NX CHUA_ISMPC_NX
#define NU CHUA_ISMPC_NU
#define SUBSTEPS 4            /* RK4 steps of the plant per sample */
#define T_END 2.0f            /* seconds of simulated time */

typedef chua_ismpc_real real;

/* Chua's circuit with the cubic resistor, the parameters of ismpc_gen/examples/chua.toml. */
static void plant_rhs(const real x[NX], real u, real dx[NX])
{
    const real C1 = 1.0f / 10.4f, C2 = 1.0f, R = 1.0f, L = 1.0f / 16.5f;
    const real a = -1.16f, c = 0.041f;
    dx[0] = ((x[1] - x[0]) / R - (a * x[0] + c * x[0] * x[0] * x[0]) - u) / C1;
    dx[1] = ((x[0] - x[1]) / R - x[2]) / C2;
    dx[2] = x[1] / L;
}

static void plant_step(real x[NX], real u, real h)
{
    real k1[NX], k2[NX], k3[NX], k4[NX], y[NX];
    int i;
    plant_rhs(x, u, k1);
    for (i = 0; i < NX; ++i) { y[i] = x[i] + 0.5f * h * k1[i]; }
    plant_rhs(y, u, k2);
    for (i = 0; i < NX; ++i) { y[i] = x[i] + 0.5f * h * k2[i]; }
    plant_rhs(y, u, k3);
    for (i = 0; i < NX; ++i) { y[i] = x[i] + h * k3[i]; }
    plant_rhs(y, u, k4);
    for (i = 0; i < NX; ++i) {
        x[i] += h / 6.0f * (k1[i] + 2.0f * k2[i] + 2.0f * k3[i] + k4[i]);
    }
}

static real norm(const real v[NX])
{
    real acc = 0.0f;
    int i;
    for (i = 0; i < NX; ++i) { acc += v[i] * v[i]; }
    return sqrtf(acc);
}

int main(void)
{
    const real dt = (real)CHUA_ISMPC_SAMPLE_TIME;
    const long steps = (long)(T_END / dt + 0.5f);
    chua_ismpc_state st;
    real x[NX] = {1.5f, 0.0f, 0.5f};     /* inside the certified set: margin printed below */
    real u[NU] = {0.0f};
    real margin, max_margin, max_u = 0.0f, half_time = -1.0f;
    real x0_norm = norm(x);
    long k;
    int status = chua_ismpc_init(&st, x, NULL);
    const char *stop = "completed";

    margin = chua_ismpc_certified_margin(&st, x);
    max_margin = margin;
    printf("chua on Cortex-M4F: %s, dt = %g s, %ld steps\n", CHUA_ISMPC_VERDICT, (double)dt, steps);
    printf("start x = [%g, %g, %g], certified margin %.6f\n", (double)x[0], (double)x[1],
           (double)x[2], (double)margin);
    if (status != CHUA_ISMPC_OK || margin > 1.0f) {
        printf("stop: the start is not inside the certified set (status %d)\n", status);
        return 1;
    }
    for (k = 0; k < steps; ++k) {
        int j;
        status = chua_ismpc_step(&st, x, dt, u);
        if (status != CHUA_ISMPC_OK) {
            stop = "status flag";
            break;
        }
        margin = chua_ismpc_certified_margin(&st, x);
        if (margin > max_margin) { max_margin = margin; }
        if (margin > 1.0f) {
            stop = "certified margin above 1";
            break;
        }
        if (fabsf(u[0]) > max_u) { max_u = fabsf(u[0]); }
        for (j = 0; j < SUBSTEPS; ++j) {
            plant_step(x, u[0], dt / (real)SUBSTEPS);
        }
        if (half_time < 0.0f && norm(x) <= 0.5f * x0_norm) {
            half_time = (real)(k + 1) * dt;
        }
    }
    printf("stop: %s after %ld steps (t = %.4f s), status %d, outside index %d\n", stop, k,
           (double)((real)k * dt), status, st.outside);
    printf("final x = [%.3e, %.3e, %.3e], |x| = %.3e, max |u| = %.3f, max margin %.4f, "
           "|x| halved at t = %.4f s\n", (double)x[0], (double)x[1], (double)x[2],
           (double)norm(x), (double)max_u, (double)max_margin, (double)half_time);
    return (k == steps && status == CHUA_ISMPC_OK && max_margin <= 1.0f) ? 0 : 1;
}
