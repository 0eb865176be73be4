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
 * A design written in physical coordinates (its header defines <P>_PHYSICAL 1 and the
 * equilibrium <P>_XBAR_EQ) takes physical values: the box of fuzz_config.h (in deviations) is
 * shifted by the equilibrium, and a point within rounding of a face is not judged by region().
 * Exit status 0 when every check held, 1 otherwise (the first violations are printed).
 * The oracle is independent of the library's own finiteness test (an exponent mask): every
 * input's class (finite or not) is known by construction, from the branch that drew it (a
 * random bit pattern is built from a chosen class: an all-ones exponent or not), and an output
 * is finite when its magnitude, as an unsigned integer, is at most that of R_MAX. Neither uses
 * isfinite(), so the oracle stays honest even in a -ffast-math build; an IEEE build also
 * cross-checks every drawn class with fpclassify(). */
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

#if MC(PHYSICAL)
static const real FUZZ_EQ[NB] = MC(XBAR_EQ);
#define LO(k) (FUZZ_LO[k] + (double)FUZZ_EQ[k])
#define HI(k) (FUZZ_HI[k] + (double)FUZZ_EQ[k])
/* how far from a face the library's deviation (x - eq, rounded) may put a point */
#define FACE_SLACK(k) (1e-5 * (fabs(LO(k)) + fabs(HI(k)) + fabs((double)FUZZ_EQ[k])))
#else
#define LO(k) FUZZ_LO[k]
#define HI(k) FUZZ_HI[k]
#endif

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

/* A drawn value and its class, known from how it was drawn (the oracle's ground truth). */
typedef struct {
    real v;
    int finite;
} drawn;

static drawn finite_value(real v)
{
    drawn d;
    d.v = v;
    d.finite = 1;
    return d;
}

static drawn nonfinite_value(real v)
{
    drawn d;
    d.v = v;
    d.finite = 0;
    return d;
}

/* A random bit pattern of a class chosen first (1 in 32 is NaN or +-Inf): the sign and the
 * fraction are random, the exponent is all ones for the non-finite class and any other value
 * for the finite one. */
static drawn random_bits(void)
{
    uint64_t b = next_u64();
    int nonfinite = (b >> 59) == 0u;
    real v;
#if FUZZ_SINGLE
    uint32_t exponent = nonfinite ? 0xFFu : (uint32_t)((b >> 32) % 0xFFu);
    uint32_t bits = ((uint32_t)b & 0x807FFFFFu) | (exponent << 23);
#else
    uint64_t exponent = nonfinite ? 0x7FFu : (b >> 40) % 0x7FFu;
    uint64_t bits = (b & 0x800FFFFFFFFFFFFFull) | (exponent << 52);
#endif
    memcpy(&v, &bits, sizeof v);
    return nonfinite ? nonfinite_value(v) : finite_value(v);
}

/* One component: mostly inside [lo, hi], sometimes an edge case. */
static drawn component(double lo, double hi)
{
    double w = hi - lo;
    switch (next_u64() % 20u) {
    case 0: return nonfinite_value((real)NAN);
    case 1: return nonfinite_value((real)INFINITY);
    case 2: return nonfinite_value(-(real)INFINITY);
    case 3: return finite_value((next_u64() & 1u) ? R_MAX : -R_MAX);
    case 4: return finite_value((real)((next_u64() & 1u) ? 1e30 : -1e30));
    case 5: return finite_value((next_u64() & 1u) ? R_TRUE_MIN : -R_MIN / (real)2);
    case 6: return finite_value((next_u64() & 1u) ? (real)0 : -(real)0);
    case 7: return random_bits();
    case 8: case 9: return finite_value((real)(lo - w * 2.0 * uniform()));   /* below the box */
    case 10: case 11: return finite_value((real)(hi + w * 2.0 * uniform())); /* above the box */
    default: return finite_value((real)(lo + w * uniform()));
    }
}

static drawn random_dt(void)
{
    if (next_u64() % 8u != 0u) {
        return finite_value((real)FUZZ_SAMPLE_TIME);
    }
    switch (next_u64() % 8u) {
    case 0: return finite_value((real)0);
    case 1: return finite_value(-(real)FUZZ_SAMPLE_TIME);
    case 2: return nonfinite_value((real)NAN);
    case 3: return nonfinite_value((real)INFINITY);
    case 4: return finite_value((real)1e30);
    case 5: return finite_value(R_TRUE_MIN);
    case 6: return finite_value((real)(10.0 * uniform()));
    default: return random_bits();
    }
}

/* The oracle's check of the drawing itself: in an IEEE build, fpclassify() must agree with
 * every class known by construction (a -ffast-math build may fold fpclassify, so it is not
 * asked there). */
static int class_agrees(drawn d)
{
#ifdef __FAST_MATH__
    (void)d;
    return 1;
#else
    int c = fpclassify(d.v);
    return d.finite == (c != FP_NAN && c != FP_INFINITE);
#endif
}

/* An output value is finite when its magnitude bits (sign cleared), read as an unsigned
 * integer, do not exceed those of R_MAX: IEEE 754 orders non-negative values like their bit
 * patterns, and NaN and +-Inf lie above the largest finite value. */
static int finite_output(real v)
{
    real rmax = R_MAX;
    if (sizeof v == sizeof(uint64_t)) {
        uint64_t b = 0u, m = 0u;
        memcpy(&b, &v, sizeof v);
        memcpy(&m, &rmax, sizeof rmax);
        return (b & 0x7FFFFFFFFFFFFFFFull) <= m;
    } else {
        uint32_t b = 0u, m = 0u;
        memcpy(&b, &v, sizeof b);
        memcpy(&m, &rmax, sizeof m);
        return (b & 0x7FFFFFFFu) <= m;
    }
}

static int all_finite_outputs(const real *v, int n)
{
    int k;
    for (k = 0; k < n; ++k) {
        if (!finite_output(v[k])) {
            return 0;
        }
    }
    return 1;
}

static void in_box_point(real *xb)
{
    int k;
    for (k = 0; k < NB; ++k) {
        xb[k] = (real)(LO(k) + (HI(k) - LO(k)) * (0.05 + 0.9 * uniform()));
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
        drawn d = component(LO(k), HI(k));
        check(class_agrees(d), "the driver drew a value of the wrong class", step);
        xb[k] = d.v;
        if (!d.finite) {
            inside = 0;
            outside = 1;
            continue;
        }
#if MC(PHYSICAL)
        /* judged in double, a rounding's width away from each face (see the top) */
        if (!((double)xb[k] > LO(k) + FACE_SLACK(k) && (double)xb[k] < HI(k) - FACE_SLACK(k))) {
            inside = 0;
        }
        if ((double)xb[k] < LO(k) - FACE_SLACK(k) || (double)xb[k] > HI(k) + FACE_SLACK(k)) {
            outside = 1;
        }
#else
        if (!(xb[k] > (real)FUZZ_LO[k] && xb[k] < (real)FUZZ_HI[k])) {
            inside = 0;
        }
        if (!(xb[k] >= (real)FUZZ_LO[k] && xb[k] <= (real)FUZZ_HI[k])) {
            outside = 1;
        }
#endif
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
        int finite_start = 1;
        long len = 1 + (long)(next_u64() % 200u);
        for (k = 0; k < NX; ++k) {
            drawn d = (episode % 8 == 7) ? component(LO(k), HI(k))
                : finite_value((real)(LO(k) + (HI(k) - LO(k)) * uniform()));
            check(class_agrees(d), "the driver drew a value of the wrong class", call);
            x0[k] = d.v;
            finite_start = finite_start && d.finite;
        }
        for (k = 0; k < NU; ++k) {
            drawn d = (episode % 8 == 6) ? component(LO(NX + k), HI(NX + k))
                : finite_value((real)(LO(NX + k) + (HI(NX + k) - LO(NX + k)) * uniform() * 0.1));
            check(class_agrees(d), "the driver drew a value of the wrong class", call);
            u0[k] = d.v;
            finite_start = finite_start && d.finite;
        }
        k = FN(init)(&st, x0, u0);
        check((k & ~FUZZ_FLAG_MASK) == 0, "init() returned an undocumented status", call);
        if (!finite_start) {
            check((k & FUZZ_NONFINITE) != 0, "init() with a non-finite x0/u0 did not flag NONFINITE", call);
        }
#if MC(PHYSICAL)
        FN(get_u)(&st, prev_u);    /* u0 - U_EQ + U_EQ: u0 up to the rounding of the shift */
#else
        memcpy(prev_u, u0, sizeof prev_u);
#endif
        for (; len > 0 && call < FUZZ_STEPS; --len, ++call) {
            real x[NX], u[NU], s[NU];
            drawn ddt = random_dt();
            real dt = ddt.v;
            state_t before = st;
            int status, bad_x = 0, bad_dt;
            check(class_agrees(ddt), "the driver drew a value of the wrong class", call);
            for (k = 0; k < NX; ++k) {
                drawn d = (next_u64() % 8u == 0u) ? component(LO(k), HI(k))
                    : finite_value((real)(LO(k) + (HI(k) - LO(k)) * uniform()));
                check(class_agrees(d), "the driver drew a value of the wrong class", call);
                x[k] = d.v;
                bad_x = bad_x || !d.finite;
            }
#if FUZZ_BAD_DT
            bad_dt = !(ddt.finite && dt > (real)0);
#else
            bad_dt = !ddt.finite;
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
                check(all_finite_outputs(u, NU), "u is not finite after a finite init", call);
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
