/* Fused adaptive write (Appendix A) for FP32 fast states on the CPU.
 *
 * One task is one (layer, episode, head): its weights (w1 [d,h], w2 [h,d], 2 x 64 KiB at the
 * reference size), its W0 and every intermediate stay in the core's L2 while the whole rule
 * runs, and the state is read once from memory and written once. Tasks are independent (every
 * quantity of the rule is per head), so threads take them from a shared counter, in the order
 * (layer, head, episode) so that consecutive tasks share W0. A thread claims its next task
 * before it starts the current one and prefetches that task's weights and W0 a cache line per
 * inner-loop step of the current products, so the memory traffic overlaps the arithmetic.
 *
 * Per head, with N tokens, d = D, h = HD, s = 1 / (H N D):
 *   z = K w1 + b1, a = gelu(z), y = a w2 + b2, err = y - V, L = s |err|^2, dy = 2 s err
 *   dz = (dy w2^T) * gelu'(z); gb1 = sum_n dz, gb2 = sum_n dy
 *   g1 = K^T dz [D,HD], g2 = a^T dy [HD,D] (formed: the update and <g, W - W0> share them)
 *   G = |g1|^2 + |g2|^2 + |gb1|^2 + |gb2|^2
 *   J_f g: dz_t = (K K^T) dz + gb1, dy_t = (gelu'(z) dz_t) w2 + (a a^T) dy + gb2, C = 2 s |dy_t|^2
 *   q = clip(G / max(C, 1e-30), 1e-12, 1e3)
 *   probe L(W - q g): a' = gelu(z - q dz_t), err' = a' w2 + b2 - V - q ((a' a^T) dy + gb2)
 *   b = (L' - L + G q) / q^2, ell = min(1e3, b > 0 ? G / max(2 b, 1e-30) : q)
 *   r, and with adaptive: Delta = W - W0 exactly, a = <-g, Delta> / max(|g| |Delta|, 1e-12), n, beta
 *   step = beta * ell * mult (0 for masked rows): W -= step * g
 * Multiply-adds per head: 7 N D HD (the forward's product with w1; the forward's, the
 * gradient's, the JVP's and the probe's with w2; the outer products g1, g2) plus
 * 3 N^2 (HD + D) for the Gram terms.
 *
 * Precision: FP32 storage and products; reductions are summed in FP32 vector lanes and then in
 * double. GELU uses erf from Abramowitz & Stegun 7.1.26 (absolute error <= 1.5e-7) and a
 * degree-7 exp; both share exp(-z^2 / 2).
 *
 * Requires N, D and HD to be multiples of 16 and every array contiguous; the Python side checks.
 *
 * Machine fit, chosen at compile time (-march=native) and load time:
 *   - vector width VL: 16 FP32 lanes where AVX-512F is available (__AVX512F__), else 8 (AVX2 and
 *     others); -DT2MEM_VL=8|16 forces one (tests build both). GCC vector extensions of exactly
 *     the machine's register width, so no type is split into register pairs.
 *   - register tiles of the products: as many accumulators as the register file holds beside the
 *     B row and the broadcast A value: 16 of 32 zmm registers with 16 lanes (4x4, 8x2, 16x1
 *     vectors), 12 of 16 ymm registers with 8 lanes (6x2 vectors, rows left over in 5x2).
 *   - cache blocking: the K panel of a product is sized so that its slice of B fits the L1
 *     data cache, read with sysconf(_SC_LEVEL1_DCACHE_SIZE) at load (32 KiB when unknown;
 *     -DT2MEM_L1_BYTES forces one). The L2 size (sysconf(_SC_LEVEL2_CACHE_SIZE)) is reported
 *     beside the head's working set (t2mem_kernel_info): scratch buffers with disjoint lives
 *     share storage, so at the reference size a task (scratch, state and W0) is about 536 KiB.
 *     Starting the next task's prefetch later, when that and the prefetch overflow a 512 KiB L2,
 *     measured no different on a Zen 3 (AVX2, 512 KiB L2), so the prefetch starts at once.
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#ifndef T2MEM_VL
#if defined(__AVX512F__)
#define T2MEM_VL 16
#else
#define T2MEM_VL 8
#endif
#endif
#if T2MEM_VL != 8 && T2MEM_VL != 16
#error "T2MEM_VL must be 8 or 16"
#endif
#define VL T2MEM_VL
typedef float vf __attribute__((vector_size(4 * VL), aligned(4)));
typedef int32_t vi __attribute__((vector_size(4 * VL), aligned(4)));

enum { S_LOSS, S_GRAD_SQ, S_CURV, S_Q, S_B, S_ELL, S_ETA, S_ALIGN, S_RESID, S_NOVELTY, S_BETA, S_STEP, NSTAT };

static inline vf vload(const float *p) { return *(const vf *)p; }
static inline void vstore(float *p, vf x) { *(vf *)p = x; }
#if VL == 16
static inline vf vsplat(float x) { return (vf){x, x, x, x, x, x, x, x, x, x, x, x, x, x, x, x}; }
#else
static inline vf vsplat(float x) { return (vf){x, x, x, x, x, x, x, x}; }
#endif
static inline vf vselect(vi mask, vf yes, vf no) { return (vf)((mask & (vi)yes) | (~mask & (vi)no)); }

static double vsum(vf x) {
    double s = 0.0;
    for (int i = 0; i < VL; i++) s += x[i];
    return s;
}

/* ------------------------------------------------------------------------------------------ */
/* Products: C[i, j] = alpha * sum_k A(i, k) B[k, j] (+ bias[j]) (+ C[i, j] if accumulate).
 * A(i, k) = A[i * rsa + k * csa] (so A may be read transposed); B and C row-major. */

/* Prefetch of the next task's state and W0, issued one cache line per inner-loop step of the
 * products (a steady trickle the hardware overlaps with the arithmetic). */
typedef struct {
    const char *p;
    long left, len; /* lines left in the current region, lines per region */
    const char *region[4];
    int idx;
} Trickle;

static void trickle_refill(Trickle *tr) {
    while (tr->left == 0 && tr->idx < 4) {
        const char *p = tr->region[tr->idx++];
        if (p) {
            tr->p = p;
            tr->left = tr->len;
        }
    }
}

/* 8 lanes: each tile is its own function, so its row pointers stay in registers (inlined into
 * the column loops, GCC spilled them); 16 lanes: inlined, as that build was tuned. */
#if VL == 16
#define TILE_LINKAGE static inline
#else
#define TILE_LINKAGE __attribute__((noinline)) static
#endif

#define DEF_TILE(RB, CW)                                                                            \
    TILE_LINKAGE void tile_##RB##_##CW(int K, const float *A, long rsa, long csa, const float *B, \
                                        long ldb, float *C, long ldc, float alpha, int acc,         \
                                        const float *bias, Trickle *tr) {                           \
        const char *pp = tr->p;                                                                     \
        long pl = tr->left;                                                                         \
        vf c[RB][CW];                                                                               \
        for (int r = 0; r < RB; r++)                                                                \
            for (int v = 0; v < CW; v++) c[r][v] = (vf){0};                                         \
        for (int k = 0; k < K; k++) {                                                               \
            if (pl > 0) {                                                                           \
                __builtin_prefetch(pp, 0, 2);                                                       \
                pp += 64;                                                                           \
                pl--;                                                                               \
            }                                                                                       \
            vf b[CW];                                                                               \
            for (int v = 0; v < CW; v++) b[v] = vload(B + k * ldb + v * VL);                        \
            for (int r = 0; r < RB; r++) {                                                          \
                vf a = vsplat(A[r * rsa + k * csa]);                                                \
                for (int v = 0; v < CW; v++) c[r][v] += a * b[v];                                   \
            }                                                                                       \
        }                                                                                           \
        for (int r = 0; r < RB; r++)                                                                \
            for (int v = 0; v < CW; v++) {                                                          \
                vf out = c[r][v] * alpha;                                                           \
                if (bias) out += vload(bias + v * VL);                                              \
                if (acc) out += vload(C + r * ldc + v * VL);                                        \
                vstore(C + r * ldc + v * VL, out);                                                  \
            }                                                                                       \
        tr->p = pp;                                                                                 \
        tr->left = pl;                                                                              \
        if (!pl) trickle_refill(tr);                                                                \
    }

/* Register tiles: RB rows x CW vectors of accumulators, plus CW vectors of B and one broadcast
 * of A in registers; sized to the register file (see the header). */
#if VL == 16
DEF_TILE(4, 4)
DEF_TILE(8, 2)
DEF_TILE(16, 1)
#define WIDE_CW 4
#else
DEF_TILE(6, 2)
DEF_TILE(5, 2)
DEF_TILE(6, 1)
DEF_TILE(5, 1)
#define WIDE_CW 2
#endif
#if VL == 16
DEF_TILE(1, 4)
#endif
DEF_TILE(1, 2)
DEF_TILE(1, 1)

/* Column blocks of CW vectors; rows in blocks of RB, then of RB2 (with RB2 = RB - 1, the split
 * RB a + RB2 b = M with the fewest RB2 blocks where M allows: 16 = 6 + 5 + 5), then one by one. */
#define COLUMN_BLOCKS(CW, RB, RB2)                                                                  \
    for (; j + CW * VL <= NC; j += CW * VL) {                                                       \
        int b2 = (RB - M % RB) % RB, i = 0;                                                         \
        if (b2 * RB2 > M) b2 = 0;                                                                   \
        for (; i + RB <= M - b2 * RB2; i += RB)                                                     \
            tile_##RB##_##CW(K, A + i * rsa, rsa, csa, B + j, ldb, C + i * ldc + j, ldc, alpha, acc, \
                             bias ? bias + j : 0, tr);                                             \
        for (; i + RB2 <= M; i += RB2)                                                              \
            tile_##RB2##_##CW(K, A + i * rsa, rsa, csa, B + j, ldb, C + i * ldc + j, ldc, alpha,     \
                              acc, bias ? bias + j : 0, tr);                                       \
        for (; i < M; i++)                                                                          \
            tile_1_##CW(K, A + i * rsa, rsa, csa, B + j, ldb, C + i * ldc + j, ldc, alpha, acc,      \
                        bias ? bias + j : 0, tr);                                                  \
    }

static void gemm_panel(int M, int NC, int K, const float *A, long rsa, long csa, const float *B, long ldb,
                       float *C, long ldc, float alpha, int acc, const float *bias, Trickle *tr) {
    int j = 0;
#if VL == 16
    COLUMN_BLOCKS(4, 4, 4)
    COLUMN_BLOCKS(2, 8, 8)
    COLUMN_BLOCKS(1, 16, 16)
#else
    COLUMN_BLOCKS(2, 6, 5)
    COLUMN_BLOCKS(1, 6, 5)
#endif
}

#ifndef T2MEM_L1_BYTES
#define T2MEM_L1_BYTES 0 /* 0: read at load */
#endif
static long l1_bytes = 32768, l2_bytes = 524288;

__attribute__((constructor)) static void read_cache_sizes(void) {
    long l1 = T2MEM_L1_BYTES > 0 ? T2MEM_L1_BYTES : sysconf(_SC_LEVEL1_DCACHE_SIZE);
    long l2 = sysconf(_SC_LEVEL2_CACHE_SIZE);
    if (l1 > 0) l1_bytes = l1;
    if (l2 > 0) l2_bytes = l2;
}

/* K is split so that the slice of B one column block reads (up to WIDE_CW vectors wide) fits
 * the L1, staying there while every row block passes over it (A is broadcast, C in registers). */
static void gemm(int M, int NC, int K, const float *A, long rsa, long csa, const float *B, long ldb,
                 float *C, long ldc, float alpha, int acc, const float *bias, Trickle *tr) {
    const int width = NC < WIDE_CW * VL ? NC : WIDE_CW * VL;
    int kc = (int)(l1_bytes / ((long)sizeof(float) * width)) / 16 * 16;
    if (kc < 16) kc = 16;
    for (int k0 = 0; k0 < K; k0 += kc) {
        const int kk = K - k0 < kc ? K - k0 : kc;
        gemm_panel(M, NC, kk, A + k0 * csa, rsa, csa, B + (long)k0 * ldb, ldb, C, ldc, alpha, acc || k0 > 0,
                   k0 == 0 ? bias : 0, tr);
    }
}

/* dst[c, r] = src[r, c] for rows and cols multiples of VL, in VL x VL blocks held in vectors:
 * log2(VL) stages, stage k swapping bit k of the row index with bit k of the column index
 * (lo[k][j] = j & 2^k ? VL + j - 2^k : j, hi[k][j] = j & 2^k ? VL + j : j + 2^k). */
static void transpose(const float *src, int rows, int cols, float *dst) {
#if VL == 16
    enum { STAGES = 4 };
    static const vi lo[4] = {
        {0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30},
        {0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29},
        {0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27},
        {0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23},
    };
    static const vi hi[4] = {
        {1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31},
        {2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31},
        {4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31},
        {8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31},
    };
#else
    enum { STAGES = 3 };
    static const vi lo[3] = {
        {0, 8, 2, 10, 4, 12, 6, 14},
        {0, 1, 8, 9, 4, 5, 12, 13},
        {0, 1, 2, 3, 8, 9, 10, 11},
    };
    static const vi hi[3] = {
        {1, 9, 3, 11, 5, 13, 7, 15},
        {2, 3, 10, 11, 6, 7, 14, 15},
        {4, 5, 6, 7, 12, 13, 14, 15},
    };
#endif
    for (int bi = 0; bi < rows; bi += VL)
        for (int bj = 0; bj < cols; bj += VL) {
            vf r[VL];
            for (int i = 0; i < VL; i++) r[i] = vload(src + (long)(bi + i) * cols + bj);
            for (int k = 0; k < STAGES; k++) {
                const int bit = 1 << k;
                for (int i = 0; i < VL; i++) {
                    if (i & bit) continue;
                    const vf a = r[i], b = r[i | bit];
                    r[i] = __builtin_shuffle(a, b, lo[k]);
                    r[i | bit] = __builtin_shuffle(a, b, hi[k]);
                }
            }
            for (int i = 0; i < VL; i++) vstore(dst + (long)(bj + i) * rows + bi, r[i]);
        }
}

/* ------------------------------------------------------------------------------------------ */
/* Pointwise: exp on x <= 0 and exact GELU with its derivative. */

static inline vf vexp_nonpos(vf x) {
    const vf lo = vsplat(-87.0f);
    x = vselect(x < lo, lo, x);
    const vf magic = vsplat(12582912.0f); /* 1.5 * 2^23: adding it rounds to an integer */
    vf t = x * 1.44269504088896341f + magic;
    vf n = t - magic;
    vi ni = (vi)t - (vi)magic;
    vf r = x - n * 0.693145751953125f; /* ln 2, split in two for an exact n * ln2_hi */
    r = r - n * 1.428606765330187045e-06f;
    vf p = vsplat(1.0f / 5040.0f);
    p = p * r + 1.0f / 720.0f;
    p = p * r + 1.0f / 120.0f;
    p = p * r + 1.0f / 24.0f;
    p = p * r + 1.0f / 6.0f;
    p = p * r + 0.5f;
    p = p * r + 1.0f;
    p = p * r + 1.0f;
    return (vf)((vi)p + (ni << 23));
}

/* Phi(z) = 0.5 (1 + erf(z / sqrt 2)) and phi(z) = exp(-z^2 / 2) / sqrt(2 pi). */
static inline void vnormal(vf z, vf *Phi, vf *phi) {
    vf x = z * 0.70710678118654752f;
    vi neg = x < vsplat(0.0f);
    vf ax = vselect(neg, -x, x);
    vf e = vexp_nonpos(-(ax * ax));
    vf t = 1.0f / (1.0f + 0.3275911f * ax);
    vf poly = t * (0.254829592f + t * (-0.284496736f + t * (1.421413741f + t * (-1.453152027f + t * 1.061405429f))));
    vf erf_abs = 1.0f - poly * e;
    vf erf = vselect(neg, -erf_abs, erf_abs);
    *Phi = 0.5f * (1.0f + erf);
    *phi = e * 0.39894228040143268f;
}

static void gelu_and_slope(const float *z, float *a, float *gp, long n) {
    for (long i = 0; i < n; i += VL) {
        vf zz = vload(z + i), Phi, phi;
        vnormal(zz, &Phi, &phi);
        vstore(a + i, zz * Phi);
        vstore(gp + i, Phi + zz * phi);
    }
}

/* a = gelu(z - q t) */
static void gelu_shifted(const float *z, const float *t, float q, float *a, long n) {
    vf qq = vsplat(q);
    for (long i = 0; i < n; i += VL) {
        vf zz = vload(z + i) - qq * vload(t + i), Phi, phi;
        vnormal(zz, &Phi, &phi);
        vstore(a + i, zz * Phi);
    }
}

static double sq_sum(const float *x, long n) {
    vf acc = {0};
    for (long i = 0; i < n; i += VL) {
        vf v = vload(x + i);
        acc += v * v;
    }
    return vsum(acc);
}

/* |g|^2, and with w0: <g, w - w0> and |w - w0|^2, in one pass (accumulated into the sums). */
typedef struct {
    double gg, gd, dd;
} GradTerms;

static void grad_terms(const float *g, const float *w, const float *w0, long n, GradTerms *t) {
    vf ag = {0}, agd = {0}, add = {0};
    if (!w0) {
        for (long i = 0; i < n; i += VL) {
            vf gv = vload(g + i);
            ag += gv * gv;
        }
    } else {
        for (long i = 0; i < n; i += VL) {
            vf gv = vload(g + i), d = vload(w + i) - vload(w0 + i);
            ag += gv * gv;
            agd += gv * d;
            add += d * d;
        }
    }
    t->gg += vsum(ag);
    t->gd += vsum(agd);
    t->dd += vsum(add);
}

static void axpy_neg(float *w, const float *g, float s, long n) { /* w -= s g */
    vf ss = vsplat(s);
    for (long i = 0; i < n; i += VL) vstore(w + i, vload(w + i) - ss * vload(g + i));
}

static void col_sum(const float *x, int rows, int cols, float *out) { /* out[c] = sum_r x[r, c] */
    for (int c = 0; c < cols; c += VL) {
        vf acc = {0};
        for (int r = 0; r < rows; r++) acc += vload(x + (long)r * cols + c);
        vstore(out + c, acc);
    }
}

static inline float clampf(float x, float lo, float hi) { return x < lo ? lo : (x > hi ? hi : x); }

/* ------------------------------------------------------------------------------------------ */
/* One head. */

typedef struct {
    float *z, *a, *gp, *dz, *dzt, *u, *ap, *tT, *g1, *g2, *kT, *aT; /* [N,HD] or [HD,N] or [D,HD] */
    float *y, *dy, *dyT, *dyt, *errp, *cross, *zero;                 /* [N,D] */
    float *gk, *ga, *pr;                                             /* [N,N] */
    float *gb1, *gb2;
    Trickle tr;
} Scratch;

typedef struct {
    int L, B, H, N, D, HD, adaptive;
    float *const *w1, *const *b1, *const *w2, *const *b2;
    const float *const *i1, *const *ib1, *const *i2, *const *ib2;
    const float *const *k, *const *v;
    const float *mult;
    const unsigned char *mask;
    float *stats; /* [L, NSTAT, B, H] */
    long tasks;
    long next; /* shared task counter */
} Job;

/* Task order is (layer, head, episode): consecutive tasks share the head's W0 in cache. */
typedef struct {
    int l, b, h;
    long eh; /* episode-head row */
} Where;

static Where locate(const Job *jb, long task) {
    Where w;
    w.l = (int)(task / ((long)jb->B * jb->H));
    w.h = (int)(task / jb->B % jb->H);
    w.b = (int)(task % jb->B);
    w.eh = (long)w.b * jb->H + w.h;
    return w;
}

static void write_head(const Job *jb, long task, Scratch *s) {
    const int N = jb->N, D = jb->D, HD = jb->HD, H = jb->H;
    const Where at = locate(jb, task);
    const int l = at.l, b = at.b, h = at.h;
    const long eh = at.eh;
    float *w1 = jb->w1[l] + eh * D * HD, *b1 = jb->b1[l] + eh * HD;
    float *w2 = jb->w2[l] + eh * HD * D, *b2 = jb->b2[l] + eh * D;
    const float *i1 = jb->i1[l] + (long)h * D * HD, *ib1 = jb->ib1[l] + (long)h * HD;
    const float *i2 = jb->i2[l] + (long)h * HD * D, *ib2 = jb->ib2[l] + (long)h * D;
    const int keep = jb->mask ? jb->mask[b] != 0 : 1;
    const float *k = keep ? jb->k[l] + eh * N * D : s->zero;
    const float *v = keep ? jb->v[l] + eh * N * D : s->zero;
    float *st = jb->stats + (long)l * NSTAT * jb->B * H + eh; /* stat i at st[i * B * H] */
    const long ss = (long)jb->B * H;
    const float scale = 1.0f / ((float)H * N * D);
    const long nh = (long)N * HD, nd = (long)N * D, dh = (long)D * HD;

    /* forward and loss */
    gemm(N, HD, D, k, D, 1, w1, HD, s->z, HD, 1.0f, 0, b1, &s->tr);
    gelu_and_slope(s->z, s->a, s->gp, nh);
    gemm(N, D, HD, s->a, HD, 1, w2, D, s->y, D, 1.0f, 0, b2, &s->tr);
    vf e2 = {0}, v2 = {0};
    for (long i = 0; i < nd; i += VL) {
        vf vv = vload(v + i), e = vload(s->y + i) - vv;
        e2 += e * e;
        v2 += vv * vv;
        vstore(s->dy + i, e * (2.0f * scale));
    }
    const double err_sq = vsum(e2), v_sq = vsum(v2);
    const float loss = (float)(err_sq * scale);

    /* gradient: dz = (dy w2^T) * gelu'(z), computed as (w2 dy^T)^T */
    transpose(s->dy, N, D, s->dyT);
    gemm(HD, N, D, w2, D, 1, s->dyT, N, s->tT, N, 1.0f, 0, 0, &s->tr);
    transpose(s->tT, HD, N, s->dz);
    for (long i = 0; i < nh; i += VL) vstore(s->dz + i, vload(s->dz + i) * vload(s->gp + i));
    col_sum(s->dz, N, HD, s->gb1);
    col_sum(s->dy, N, D, s->gb2);
    gemm(D, HD, N, k, 1, D, s->dz, HD, s->g1, HD, 1.0f, 0, 0, &s->tr);     /* g1 = K^T dz */
    gemm(HD, D, N, s->a, 1, HD, s->dy, D, s->g2, D, 1.0f, 0, 0, &s->tr);   /* g2 = a^T dy */
    GradTerms gt = {0.0, 0.0, 0.0}; /* G, and <g, W - W0>, |W - W0|^2 when adaptive */
    const int ad = jb->adaptive;
    grad_terms(s->g1, w1, ad ? i1 : 0, dh, &gt);
    grad_terms(s->g2, w2, ad ? i2 : 0, dh, &gt);
    grad_terms(s->gb1, b1, ad ? ib1 : 0, HD, &gt);
    grad_terms(s->gb2, b2, ad ? ib2 : 0, D, &gt);
    const float Gf = (float)gt.gg;

    /* J_f g */
    transpose(k, N, D, s->kT);
    gemm(N, N, D, k, D, 1, s->kT, N, s->gk, N, 1.0f, 0, 0, &s->tr);       /* K K^T */
    transpose(s->a, N, HD, s->aT);
    gemm(N, N, HD, s->a, HD, 1, s->aT, N, s->ga, N, 1.0f, 0, 0, &s->tr);  /* a a^T */
    gemm(N, HD, N, s->gk, N, 1, s->dz, HD, s->dzt, HD, 1.0f, 0, s->gb1, &s->tr);
    for (long i = 0; i < nh; i += VL) vstore(s->u + i, vload(s->gp + i) * vload(s->dzt + i));
    gemm(N, D, HD, s->u, HD, 1, w2, D, s->dyt, D, 1.0f, 0, s->gb2, &s->tr);
    gemm(N, D, N, s->ga, N, 1, s->dy, D, s->dyt, D, 1.0f, 1, 0, &s->tr);
    const float curv = (float)(2.0 * sq_sum(s->dyt, nd) * scale);

    /* Gauss-Newton ratio, line probe, step */
    const float q = clampf(Gf / (curv > 1e-30f ? curv : 1e-30f), 1e-12f, 1e3f);
    gelu_shifted(s->z, s->dzt, q, s->ap, nh);
    gemm(N, N, HD, s->ap, HD, 1, s->aT, N, s->pr, N, 1.0f, 0, 0, &s->tr);  /* a' a^T */
    gemm(N, D, N, s->pr, N, 1, s->dy, D, s->cross, D, 1.0f, 0, s->gb2, &s->tr);
    gemm(N, D, HD, s->ap, HD, 1, w2, D, s->errp, D, 1.0f, 0, b2, &s->tr);
    vf p2 = {0}, qq = vsplat(q);
    for (long i = 0; i < nd; i += VL) {
        vf e = vload(s->errp + i) - vload(v + i) - qq * vload(s->cross + i);
        p2 += e * e;
    }
    const float probe = (float)(vsum(p2) * scale);
    const float bcurv = (probe - loss + Gf * q) / (q * q);
    float ell = bcurv > 0 ? Gf / (2.0f * bcurv > 1e-30f ? 2.0f * bcurv : 1e-30f) : q;
    if (ell > 1e3f) ell = 1e3f;

    const float count = (float)nd;
    const float rms_err = sqrtf((float)err_sq / count), rms_v = sqrtf((float)v_sq / count);
    const float resid = clampf(rms_err / (rms_v > 1e-8f ? rms_v : 1e-8f), 0.0f, 1.0f);

    float align = 0.0f, novelty = 1.0f, beta = 1.0f;
    if (ad) {
        const float dsq = (float)gt.dd;
        const int at_init = dsq <= 1e-24f;
        if (!at_init) {
            float den = sqrtf(Gf) * sqrtf(dsq);
            align = (float)(-gt.gd) / (den > 1e-12f ? den : 1e-12f);
        }
        novelty = 1.0f - clampf(align, 0.0f, 1.0f);
        if (at_init) novelty = 1.0f;
        if (Gf <= 1e-24f) novelty = 0.0f;
        const float zz = novelty * (1.0f + resid) * 0.5f;
        beta = 0.1f + 0.9f * (zz * zz * (3.0f - 2.0f * zz));
    }
    const float mult = jb->mult[l];
    const float step = keep ? beta * ell * mult : 0.0f;
    if (step != 0.0f) {
        axpy_neg(w1, s->g1, step, dh);
        axpy_neg(w2, s->g2, step, dh);
        axpy_neg(b1, s->gb1, step, HD);
        axpy_neg(b2, s->gb2, step, D);
    }
    st[S_LOSS * ss] = loss;
    st[S_GRAD_SQ * ss] = Gf;
    st[S_CURV * ss] = curv;
    st[S_Q * ss] = q;
    st[S_B * ss] = bcurv;
    st[S_ELL * ss] = ell;
    st[S_ETA * ss] = mult * ell;
    st[S_ALIGN * ss] = align;
    st[S_RESID * ss] = resid;
    st[S_NOVELTY * ss] = novelty;
    st[S_BETA * ss] = beta;
    st[S_STEP * ss] = step;
}

/* ------------------------------------------------------------------------------------------ */
/* Threads */

static float *carve(float **cursor, long n) {
    float *p = *cursor;
    *cursor += (n + VL - 1) / VL * VL;
    return p;
}

/* Scratch per worker, kept between calls (fresh allocations of this size would page-fault on
 * every call); calls are serialised by ``call_lock``, which also guards these buffers. */
#define MAX_THREADS 64
static pthread_mutex_t call_lock = PTHREAD_MUTEX_INITIALIZER;

/* fork() while another thread is inside a call would leave the child's lock held forever:
 * take the lock around fork, so the child starts with it free and the scratch consistent. */
static void fork_prepare(void) { pthread_mutex_lock(&call_lock); }
static void fork_release(void) { pthread_mutex_unlock(&call_lock); }
__attribute__((constructor)) static void install_fork_handlers(void) {
    pthread_atfork(fork_prepare, fork_release, fork_release);
}
static float *scratch_mem[MAX_THREADS];
static long scratch_len[MAX_THREADS];

typedef struct {
    Job *jb;
    int slot;
} WorkerArg;

/* Exactly what ``worker`` carves: 7 [N,HD], 2 [D,HD], 1 [D,N], 7 [N,D], 3 [N,N], [HD], [D]. */
static long scratch_floats(long N, long D, long HD) {
    return 7 * N * HD + 2 * D * HD + D * N + 7 * N * D + 3 * N * N + HD + D + 32 * VL;
}

static void *worker(void *arg) {
    Job *jb = ((WorkerArg *)arg)->jb;
    const int slot = ((WorkerArg *)arg)->slot;
    const long N = jb->N, D = jb->D, HD = jb->HD;
    const long total = scratch_floats(N, D, HD);
    if (scratch_len[slot] < total) {
        free(scratch_mem[slot]);
        scratch_mem[slot] = NULL;
        scratch_len[slot] = 0;
        if (posix_memalign((void **)&scratch_mem[slot], 64, (size_t)total * sizeof(float)) != 0) {
            scratch_mem[slot] = NULL;
            return NULL;
        }
        scratch_len[slot] = total;
    }
    float *cur = scratch_mem[slot];
    Scratch s;
    s.z = carve(&cur, N * HD); s.a = carve(&cur, N * HD); s.gp = carve(&cur, N * HD);
    s.dz = carve(&cur, N * HD); s.dzt = carve(&cur, N * HD); s.aT = carve(&cur, N * HD);
    s.ap = carve(&cur, N * HD); s.u = s.ap; s.tT = s.ap; /* tT, then u, then ap: disjoint lives */
    s.g1 = carve(&cur, D * HD); s.g2 = carve(&cur, D * HD); s.kT = carve(&cur, D * N);
    s.y = carve(&cur, N * D); s.dy = carve(&cur, N * D); s.dyT = carve(&cur, N * D);
    s.dyt = carve(&cur, N * D); s.errp = carve(&cur, N * D); s.cross = carve(&cur, N * D);
    s.zero = carve(&cur, N * D);
    s.gk = carve(&cur, N * N); s.ga = carve(&cur, N * N); s.pr = carve(&cur, N * N);
    s.gb1 = carve(&cur, HD); s.gb2 = carve(&cur, D);
    memset(s.zero, 0, (size_t)N * D * sizeof(float));
    long t = __atomic_fetch_add(&jb->next, 1, __ATOMIC_RELAXED);
    while (t < jb->tasks) {
        const long nx = __atomic_fetch_add(&jb->next, 1, __ATOMIC_RELAXED); /* claimed now, */
        memset(&s.tr, 0, sizeof s.tr);                                        /* fetched meanwhile */
        if (nx < jb->tasks) {
            const Where w = locate(jb, nx);
            const long dh = (long)jb->D * jb->HD;
            s.tr.len = dh * (long)sizeof(float) / 64;
            s.tr.region[0] = (const char *)(jb->w1[w.l] + w.eh * dh);
            s.tr.region[1] = (const char *)(jb->w2[w.l] + w.eh * dh);
            if (jb->adaptive && (w.b == 0 || jb->B == 1)) {
                s.tr.region[2] = (const char *)(jb->i1[w.l] + (long)w.h * dh);
                s.tr.region[3] = (const char *)(jb->i2[w.l] + (long)w.h * dh);
            }
            trickle_refill(&s.tr);
        }
        write_head(jb, t, &s);
        t = nx;
    }
    return NULL;
}

/* Runs every (layer, episode, head) task on up to ``threads`` threads (the caller's among them).
 * Returns 0; -2 for sizes that are not multiples of 16; -1 when no thread could allocate its
 * scratch (about 0.33 MiB at the reference size), in which case some tasks may not have run. */
int t2mem_write_fp32(int L, int B, int H, int N, int D, int HD, float *const *w1, float *const *b1,
                     float *const *w2, float *const *b2, const float *const *i1, const float *const *ib1,
                     const float *const *i2, const float *const *ib2, const float *const *k,
                     const float *const *v, const float *mult, const unsigned char *mask, int adaptive,
                     float *stats, int threads) {
    if (N % VL || D % VL || HD % VL || L < 1 || B < 1 || H < 1) return -2;
    Job jb = {L, B, H, N, D, HD, adaptive, w1, b1, w2, b2, i1, ib1, i2, ib2, k, v, mult, mask, stats,
              (long)L * B * H, 0};
    if (threads < 1) threads = 1;
    if (threads > jb.tasks) threads = (int)jb.tasks;
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    pthread_t tid[MAX_THREADS];
    WorkerArg args[MAX_THREADS];
    pthread_mutex_lock(&call_lock);
    int started = 0;
    for (int i = 1; i < threads; i++) {
        args[i] = (WorkerArg){&jb, i};
        if (pthread_create(&tid[started], NULL, worker, &args[i]) != 0) break;
        started++;
    }
    args[0] = (WorkerArg){&jb, 0};
    worker(&args[0]);
    for (int i = 0; i < started; i++) pthread_join(tid[i], NULL);
    pthread_mutex_unlock(&call_lock);
    return jb.next < jb.tasks ? -1 : 0;
}


/* The build's machine fit, in words: lanes, tiles, cache sizes it blocks for. */
int t2mem_kernel_info(char *buf, int len) {
#if VL == 16
    const char *tiles = "4x4, 8x2, 16x1";
#else
    const char *tiles = "6x2, 5x2";
#endif
    return snprintf(buf, (size_t)len, "%d lanes, tiles %s vectors, L1 %ld KiB, L2 %ld KiB", VL, tiles,
                    l1_bytes / 1024, l2_bytes / 1024);
}

int t2mem_lanes(void) { return VL; }

/* Bytes one task keeps hot: its scratch, its state and (adaptive) its W0. */
long t2mem_task_bytes(int N, int D, int HD, int adaptive) {
    const long dh = (long)D * HD, state = 2 * dh + HD + D;
    return (scratch_floats(N, D, HD) + state + (adaptive ? state : 0)) * (long)sizeof(float);
}
