// C++ consumer of a generated ISMPC controller, built by `ismpc-gen verify` (host target).
// Part of ismpc-gen's verification harness (templates/verify/cxx_consumer.cpp).
// Compiled as C++ and linked against the library compiled as C: it fails to link unless the
// header gives the API C linkage (extern "C") when included from C++.
#include FUZZ_HEADER

#define CXX_CAT_(a, b) a##b
#define CXX_CAT(a, b) CXX_CAT_(a, b)
#define FN(name) CXX_CAT(FUZZ_P, name)
#define MC(name) CXX_CAT(FUZZ_U, name)

int main()
{
    FN(state) st;
    FN(real) x[MC(NX)] = {};
    FN(real) u[MC(NU)] = {};
    FN(real) xb[MC(NX) + MC(NU)] = {};
    FN(real) s[MC(NU)] = {};
    int status = FN(init)(&st, x, u);
    status |= FN(step)(&st, x, static_cast<FN(real)>(MC(SAMPLE_TIME)), u);
    FN(surface)(&st, x, s);
    return (status & ~7) != 0 || FN(region)(xb) < -1;
}
