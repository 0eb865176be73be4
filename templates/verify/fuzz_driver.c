/* Fuzz driver for a generated ISMPC controller, built with ASan + UBSan by `ismpc-gen verify`.
 *
 * Part of ismpc-gen's verification harness (templates/verify/fuzz_driver.c); not generated code.
 * The controller is named through macros so one driver serves every design:
 *   -DFUZZ_HEADER='"pendulum_ismpc.h"' -DFUZZ_P=pendulum_ismpc_ -DFUZZ_U=PENDULUM_ISMPC_
 * and verify.py writes fuzz_config.h (box, slab count, flag values, step count, seed).
 *
 * Inputs mix in-box values with NaN, +-Inf, huge values, denormals, signed zeros, states outside
 * the box and random bit patterns; dt is the sample time or 0, negative, NaN, Inf, huge, tiny.
 * Beyond "no sanitizer finding", each call is checked against the documented semantics:
 *   - the status holds only documented flags;
 *   - a non-finite x gives NONFINITE, a non-finite or non-positive dt gives BAD_DT (when the
 *     rendering has that flag, else NONFINITE for a non-finite dt);
 *   - a rejected call (NONFINITE or BAD_DT) returns the previous u and leaves the state as it
 *     was: a copy of the state taken before the call and the state after it answer the same
 *     probe step bit for bit;
 *   - u stays finite after a finite init (overflow is flagged and the state kept);
 *   - region() is -1 outside the box, a valid slab strictly inside it, never anything else.
 * Exit status 0 when every check held, 1 otherwise (the first violations are printed).
 * The driver tests finiteness on the bit pattern (finite_bits), never with isfinite(): verify
 * also links it against a library compiled with -ffast-math, and the oracle must stay honest
 * even if the driver itself is built that way. */
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include FUZZ_HEADER
#include "fuzz_config.h"

#define FUZZ_CAT_(a, b) a##b
#define FUZZ_CAT(a, b) FUZZ_CAT_(a, b)
#define FN(name) FUZZ_CAT(FUZZ_P, name)
#define MC(name) FUZZ_CAT(FUZZ_U, name)

typedef FN(real) real;
typedef FN(state) state_t;

#define NX MC(NX)
#define NU MC(NU)
#define NB (NX + NU)

#if FUZZ_SINGLE
#define R_MAX FLT_MAX
#define R_MIN FLT_MIN
#define R_TRUE_MIN (FLT_MIN * 1.1920928955078125e-07f)
#else
#define R_MAX DBL_MAX
#define R_MIN DBL_MIN
#define R_TRUE_MIN 4.9406564584124654e-324
#endif

static uint64_t rng_state = FUZZ_SEED;
static long violations = 0;
static long checks = 0;
static long rejected = 0;
static long clean = 0;
static long outside = 0;

static uint64_t next_u64(void)
{
    /* xorshift64* */
    rng_state ^= rng_state >> 12;
    rng_state ^= rng_state << 25;
    rng_state ^= rng_state >> 27;
    return rng_state * 2685821657736338717ull;
}

static double uniform(void)
{
    return (double)(next_u64() >> 11) * (1.0 / 9007199254740992.0);
}

/* distinct violation messages (string literals, compared by address) and their counts */
#define MAX_KINDS 16
static const char *kinds[MAX_KINDS];
static long kind_count[MAX_KINDS];
static int nkinds = 0;

static void fail(const char *what, long step)
{
    int i;
    ++violations;
    if (violations <= 20) {
        printf("violation at call %ld: %s\n", step, what);
    }
    for (i = 0; i < nkinds && kinds[i] != what; ++i) {
    }
    if (i == nkinds && nkinds < MAX_KINDS) {
        kinds[nkinds++] = what;
    }
    if (i < nkinds) {
        ++kind_count[i];
    }
}

static void check(int cond, const char *what, long step)
{
    ++checks;
    if (!cond) {
        fail(what, step);
    }
}

static real random_bits(void)
{
    real v;
    uint64_t b = next_u64();
    memcpy(&v, &b, sizeof v);
    return v;
}

/* One component: mostly inside [lo, hi], sometimes an edge case. */
static real component(double lo, double hi)
{
    double w = hi - lo;
    switch (next_u64() % 20u) {
    case 0: return (real)NAN;
    case 1: return (real)INFINITY;
    case 2: return -(real)INFINITY;
    case 3: return (next_u64() & 1u) ? R_MAX : -R_MAX;
    case 4: return (real)((next_u64() & 1u) ? 1e30 : -1e30);
    case 5: return (next_u64() & 1u) ? R_TRUE_MIN : -R_MIN / (real)2;
    case 6: return (next_u64() & 1u) ? (real)0 : -(real)0;
    case 7: return random_bits();
    case 8: case 9: return (real)(lo - w * 2.0 * uniform());   /* below the box */
    case 10: case 11: return (real)(hi + w * 2.0 * uniform()); /* above the box */
    default: return (real)(lo + w * uniform());
    }
}

static real random_dt(void)
{
    if (next_u64() % 8u != 0u) {
        return (real)FUZZ_SAMPLE_TIME;
    }
    switch (next_u64() % 8u) {
    case 0: return (real)0;
    case 1: return -(real)FUZZ_SAMPLE_TIME;
    case 2: return (real)NAN;
    case 3: return (real)INFINITY;
    case 4: return (real)1e30;
    case 5: return R_TRUE_MIN;
    case 6: return (real)(10.0 * uniform());
    default: return random_bits();
    }
}

/* IEEE 754 binary32/binary64: NaN and +-Inf are exactly the all-ones exponents. */
static int finite_bits(real v)
{
    if (sizeof v == sizeof(uint64_t)) {
        uint64_t b = 0u;
        memcpy(&b, &v, sizeof v);
        return ((b >> 52) & 0x7FFu) != 0x7FFu;
    } else {
        uint32_t b = 0u;
        memcpy(&b, &v, sizeof b);
        return ((b >> 23) & 0xFFu) != 0xFFu;
    }
}

static int all_finite(const real *v, int n)
{
    int k;
    for (k = 0; k < n; ++k) {
        if (!finite_bits(v[k])) {
            return 0;
        }
    }
    return 1;
}

static void in_box_point(real *xb)
{
    int k;
    for (k = 0; k < NB; ++k) {
        xb[k] = (real)(FUZZ_LO[k] + (FUZZ_HI[k] - FUZZ_LO[k]) * (0.05 + 0.9 * uniform()));
    }
}

/* Two states that should be equivalent answer one probe step identically. */
static int same_behaviour(const state_t *a, const state_t *b)
{
    state_t ca = *a, cb = *b;
    real xb[NB], ua[NU], ub[NU], sa[NU], sb[NU];
    int ra, rb;
    in_box_point(xb);
    FN(surface)(&ca, xb, sa);
    FN(surface)(&cb, xb, sb);
    ra = FN(step)(&ca, xb, (real)FUZZ_SAMPLE_TIME, ua);
    rb = FN(step)(&cb, xb, (real)FUZZ_SAMPLE_TIME, ub);
    return ra == rb && memcmp(ua, ub, sizeof ua) == 0 && memcmp(sa, sb, sizeof sa) == 0;
}

static void check_region(long step)
{
    real xb[NB];
    int k, r, inside = 1, outside = 0;
    for (k = 0; k < NB; ++k) {
        xb[k] = component(FUZZ_LO[k], FUZZ_HI[k]);
        if (!finite_bits(xb[k])) {
            inside = 0;
            outside = 1;
            continue;
        }
        if (!(xb[k] > (real)FUZZ_LO[k] && xb[k] < (real)FUZZ_HI[k])) {
            inside = 0;
        }
        if (!(xb[k] >= (real)FUZZ_LO[k] && xb[k] <= (real)FUZZ_HI[k])) {
            outside = 1;
        }
    }
    r = FN(region)(xb);
    check(r >= -1 && r < FUZZ_NSLABS, "region() returned an index out of range", step);
    if (inside) {
        check(r >= 0, "region() is -1 for a point strictly inside the box", step);
    }
    if (outside) {
        check(r == -1, "region() is not -1 for a point outside the box", step);
    }
}

int main(void)
{
    long call = 0;
    long episode;
    int k;
    for (episode = 0; call < FUZZ_STEPS; ++episode) {
        state_t st;
        real x0[NX], u0[NU], prev_u[NU];
        int finite_start;
        long len = 1 + (long)(next_u64() % 200u);
        for (k = 0; k < NX; ++k) {
            x0[k] = (episode % 8 == 7) ? component(FUZZ_LO[k], FUZZ_HI[k])
                                       : (real)(FUZZ_LO[k] + (FUZZ_HI[k] - FUZZ_LO[k]) * uniform());
        }
        for (k = 0; k < NU; ++k) {
            u0[k] = (episode % 8 == 6) ? component(FUZZ_LO[NX + k], FUZZ_HI[NX + k])
                                       : (real)(FUZZ_LO[NX + k] + (FUZZ_HI[NX + k] - FUZZ_LO[NX + k]) * uniform() * 0.1);
        }
        finite_start = all_finite(x0, NX) && all_finite(u0, NU);
        k = FN(init)(&st, x0, u0);
        check((k & ~FUZZ_FLAG_MASK) == 0, "init() returned an undocumented status", call);
        if (!finite_start) {
            check((k & FUZZ_NONFINITE) != 0, "init() with a non-finite x0/u0 did not flag NONFINITE", call);
        }
        memcpy(prev_u, u0, sizeof prev_u);
        for (; len > 0 && call < FUZZ_STEPS; --len, ++call) {
            real x[NX], u[NU], s[NU];
            real dt = random_dt();
            state_t before = st;
            int status, bad_x, bad_dt;
            for (k = 0; k < NX; ++k) {
                x[k] = (next_u64() % 8u == 0u) ? component(FUZZ_LO[k], FUZZ_HI[k])
                                               : (real)(FUZZ_LO[k] + (FUZZ_HI[k] - FUZZ_LO[k]) * uniform());
            }
            bad_x = !all_finite(x, NX);
#if FUZZ_BAD_DT
            bad_dt = !(finite_bits(dt) && dt > (real)0);
#else
            bad_dt = !finite_bits(dt);
#endif
            FN(surface)(&st, x, s);
            status = FN(step)(&st, x, dt, u);
            check((status & ~FUZZ_FLAG_MASK) == 0, "step() returned an undocumented status", call);
            if (bad_x) {
                check((status & FUZZ_NONFINITE) != 0, "non-finite x without the NONFINITE flag", call);
            }
            if (bad_dt) {
                check((status & FUZZ_DT_FLAG) != 0, "bad dt without its flag", call);
            }
            if (status == MC(OK)) {
                ++clean;
            }
            if (status & MC(OUTSIDE_REGION)) {
                ++outside;
            }
            if (status & (FUZZ_NONFINITE | FUZZ_DT_FLAG)) {
                ++rejected;
                if (finite_start) {
                    check(memcmp(u, prev_u, sizeof u) == 0, "a rejected step did not return the last u", call);
                }
                check(same_behaviour(&before, &st), "a rejected step changed the state", call);
            }
            if (finite_start) {
                check(all_finite(u, NU), "u is not finite after a finite init", call);
            }
            memcpy(prev_u, u, sizeof prev_u);
            if (call % 4 == 0) {
                check_region(call);
            }
        }
    }
    printf("fuzz: %ld step calls (%ld ok, %ld rejected, %ld outside the box), %ld checks, "
           "%ld violations", call, clean, rejected, outside, checks, violations);
    for (k = 0; k < nkinds; ++k) {
        printf("%s%ld x %s", k == 0 ? " (" : "; ", kind_count[k], kinds[k]);
    }
    printf("%s\n", nkinds > 0 ? ")" : "");
    return violations == 0 ? 0 : 1;
}
