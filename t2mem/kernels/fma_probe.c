/* Peak FP32 fused multiply-add throughput of one core, measured: ACC independent chains of
 * packed FMAs (enough to cover the FMA latency on every pipe) over registers only, no memory.
 * Vector width as in cpu_write.c: 16 lanes with AVX-512F, else 8; -DT2MEM_VL forces one.
 * Returns the FLOP done (2 per lane per FMA); the caller times the call.
 */
#include <stdint.h>

#ifndef T2MEM_VL
#if defined(__AVX512F__)
#define T2MEM_VL 16
#else
#define T2MEM_VL 8
#endif
#endif
#define VL T2MEM_VL
#define ACC 12
typedef float vf __attribute__((vector_size(4 * VL)));

double t2mem_fma_probe(long iters, float seed, float *sink) {
    const vf m = (vf){0} + (1.0f - 1e-7f * seed), a = (vf){0} + 1e-7f * seed;
#define CHAINS(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7) X(8) X(9) X(10) X(11)
#define INIT(i) vf c##i = (vf){0} + (seed + (float)i);
#define STEP(i) c##i = c##i * m + a;
#define SUM(i) s += c##i;
    CHAINS(INIT)
    for (long it = 0; it < iters; it++) {
        CHAINS(STEP)
    }
    vf s = {0};
    CHAINS(SUM)
    float total = 0.0f;
    for (int i = 0; i < VL; i++) total += s[i];
    *sink = total; /* the result is used: the chains cannot be dropped */
    return 2.0 * VL * ACC * (double)iters;
}

int t2mem_probe_lanes(void) { return VL; }
