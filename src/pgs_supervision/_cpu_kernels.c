/*
 * CPU kernels of pgs_supervision (float32), built when the package is installed.
 *
 * Plain C: no Python or torch header, so one build serves every Python and torch version.
 * pgs_supervision._cpu loads the library with ctypes and passes data pointers; the torch
 * ops of pgs_supervision._ops call it. The maths is that of the eager reference
 * (pgs_supervision._reference): keep the two equal (tests/test_kernels.py checks).
 *
 * CPU features: on x86-64 Linux (GCC >= 11) every kernel body is compiled three times
 * (x86-64-v4 = AVX-512, v3 = AVX2 + FMA, baseline) and the loader picks the best for the
 * running CPU (target_clones, resolved once when the library is loaded). Threads: a call
 * that asks for more than one thread starts them (pthreads) and joins them before it
 * returns; nothing outlives a call, so a forked process (a DataLoader worker) inherits no
 * thread pool and no lock.
 *
 * Pair layout: boxes are (x, y, length, width, heading), 5 contiguous floats. A call covers
 * a grid of `ndim` (<= MAX_DIMS) dims `shape`; the box of operand a at grid index
 * (i_0, ..., i_{ndim-1}) starts at a + sum_d i_d * sa[d] (strides in floats; 0 for a
 * broadcast dim), likewise b. Outputs: one value (or 5 gradient values) per grid index,
 * row-major.
 *
 * Headings: cos and sin come from a Cody-Waite reduction by quarter turns and minimax
 * polynomials (exact to 1.5 ulp for |h| <= PGS_POLY_MAX_HEADING); larger finite headings
 * take libm's cosf/sinf, which reduce exactly, so every finite heading agrees with the
 * reference. NaN and infinite headings give NaN, as the reference.
 */
#include <math.h>
#include <pthread.h>
#if defined(__linux__)
#include <sys/mman.h>
#endif
#include <stdint.h>
#include <string.h>

/* Version of the calling convention below; pgs_supervision._cpu refuses other values. */
#define PGS_ABI_VERSION 8

/* The tile loaders and storers of the hot loops: always inlined, so they take the caller's
 * target_clones variant (a helper GCC chose not to inline ran its baseline x86-64 code
 * inside the AVX-512 loop: box_overlap at 0.45x, measured). */
#define HOT static inline __attribute__((always_inline))

#define TILE 64
/* Tiles ahead whose boxes load_tile prefetches: contiguous operands of more than
 * PREFETCH_MIN_BYTES (two boxes: 40 bytes per pair), which come from memory, not the
 * last-level cache. Measured at 1e7 pairs (400 MB): separations 43.4 -> 35.2 ms, gradient
 * 68.9 -> 62.2 ms; at 1e6 (40 MB, partly cached) the prefetches cost the separations 4 %. */
#define PREFETCH_TILES 4
#define PREFETCH_MIN_BYTES ((int64_t)64 << 20)
#define MAX_DIMS 8
#define MAX_THREADS 256

/* PGS_CPU_VARIANT (set by setup.py from the environment variable of that name): 0 builds
 * every x86-64 level below into one library (target_clones); 1, 3 or 4 builds only the
 * level -march names (baseline x86-64, x86-64-v3, x86-64-v4), to time it natively. */
#ifndef PGS_CPU_VARIANT
#define PGS_CPU_VARIANT 0
#endif
#if PGS_CPU_VARIANT == 0 && defined(__x86_64__) && defined(__linux__) && defined(__GNUC__) && \
    !defined(__clang__) && __GNUC__ >= 11
#define CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#define PGS_CLONES 1
#else
#define CLONES
#define PGS_CLONES 0
#endif

/* Floats per vector register of the code that runs: 16 (AVX-512), 8 (AVX2) or 4 (SSE2,
 * NEON). The box tiles' shuffles are written for each width (a 16-float shuffle on AVX2
 * became one scalar move per float: box_overlap at 0.7x of the build before, measured);
 * in a target_clones build every clone holds all three and runs the one of its level, the
 * level the clones' resolver picks (the same two tests). */
#if PGS_CLONES
static int tile_width(void) {
    return __builtin_cpu_supports("x86-64-v4") ? 16 : __builtin_cpu_supports("x86-64-v3") ? 8 : 4;
}
#define TILE_WIDTH(p) ((p)->width)
#else
#if defined(__AVX512F__)
#define PGS_FIXED_WIDTH 16
#elif defined(__AVX2__)
#define PGS_FIXED_WIDTH 8
#else
#define PGS_FIXED_WIDTH 4
#endif
static int tile_width(void) { return PGS_FIXED_WIDTH; }
#define TILE_WIDTH(p) PGS_FIXED_WIDTH
#endif

/* Cody-Waite split of pi / 2 (the first two parts have trailing zero bits, so k * part is
 * exact for |k| < 2**12) and the Cephes sinf/cosf coefficients on [-pi/4, pi/4]. */
#define PIO2_A 1.5703125f
#define PIO2_B 4.837512969970703125e-4f
#define PIO2_C 7.54978995489188216e-8f
#define TWO_OVER_PI 0.636619772367581343f
#define SIN_0 -1.6666654611e-1f
#define SIN_1 8.3321608736e-3f
#define SIN_2 -1.9515295891e-4f
#define COS_0 4.166664568298827e-2f
#define COS_1 -1.388731625493765e-3f
#define COS_2 2.443315711809948e-5f
/* Largest |heading| for the polynomial path: 4096 rad < 2**12 quarter turns. */
#define PGS_POLY_MAX_HEADING 4096.0f

int pgs_abi_version(void) { return PGS_ABI_VERSION; }

/* 1 if the kernels were compiled per CPU feature level (target_clones). */
int pgs_cpu_dispatch(void) { return PGS_CLONES; }

/* The variant that runs: "x86-64-v4", "x86-64-v3" or "baseline" on x86-64 (with
 * target_clones: the one picked for this CPU), else "generic". */
const char *pgs_cpu_variant(void) {
#if defined(__x86_64__)
    int width = tile_width();
    return width == 16 ? "x86-64-v4" : (width == 8 ? "x86-64-v3" : "baseline");
#else
    return "generic";
#endif
}

/* --------------------------------------------------------------------------- maths */

typedef float rows_t[5][TILE];

/* rint(x) (round half to even) for |x| < 2**22, and NaN for NaN (+-inf for +-inf): x + 1.5 *
 * 2**23 lies in [2**23, 2**24), where the spacing of floats is 1. SSE2 has no rounding
 * instruction, and a loop with rintf stays scalar there (baseline box_overlap: 266
 * instructions per pair, measured); the larger values this gets wrong are the headings
 * beyond PGS_POLY_MAX_HEADING, which take libm. Its one difference from rintf, +0 where
 * rintf gives -0 (x in [-0.5, -0]), leaves r = h - k * part with h's own sign of zero. */
static inline float rint_small(float x) {
    const float shift = 12582912.0f; /* 1.5 * 2**23 */
    return (x + shift) - shift;
}

/* x is finite (no NaN, no infinity), without -ffinite-math-only folding it away. */
static inline int is_finite(float x) { return (x - x) == 0.0f; }

/* c ? a : b, through the bits. A ternary that may keep a stored value becomes a
 * conditional store, which GCC vectorises only with masked stores (AVX-512), not AVX2; and
 * a ternary whose arms GCC turns into branches (it sinks a multiply into one) keeps a loop
 * from vectorising on AVX2 at all (the box gradient: 360 scalar instructions per pair). */
static inline float pick(int c, float a, float b) {
    uint32_t m = 0u - (uint32_t)(c != 0), ua, ub;
    memcpy(&ua, &a, sizeof ua);
    memcpy(&ub, &b, sizeof ub);
    ua = (ua & m) | (ub & ~m);
    memcpy(&a, &ua, sizeof a);
    return a;
}

/* (cos h, sin h) up to a common sign (every formula below is even in the sign of a
 * box's axis: a box is unchanged by a half turn): k = rint(2 h / pi) quarter turns, odd
 * k swaps. Valid for |h| <= PGS_POLY_MAX_HEADING; NaN for non-finite h. */
static inline void axis_poly(float h, float *c, float *s) {
    float k = rint_small(h * TWO_OVER_PI);
    float r = h - k * PIO2_A - k * PIO2_B - k * PIO2_C;
    float r2 = r * r;
    float sin_r = r + r * r2 * (SIN_0 + r2 * (SIN_1 + r2 * SIN_2));
    float cos_r = 1.0f - 0.5f * r2 + r2 * r2 * (COS_0 + r2 * (COS_1 + r2 * COS_2));
    float half = 0.5f * k;
    int odd = rint_small(half) != half; /* NaN counts as odd: NaN either way */
    *c = odd ? -sin_r : cos_r;
    *s = odd ? cos_r : sin_r;
}

/* The axis of any heading: the polynomial, or libm beyond its range. */
static inline void axis_any(float h, float *c, float *s) {
    if (__builtin_fabsf(h) > PGS_POLY_MAX_HEADING) {
        *c = cosf(h);
        *s = sinf(h);
    } else {
        axis_poly(h, c, s);
    }
}

/* Axes of a tile's headings: one vectorised polynomial pass, then libm for the (rare)
 * headings beyond the polynomial's range. */
static inline void tile_axes(const float *h, float *c, float *s) {
#pragma omp simd
    for (int t = 0; t < TILE; t++) axis_poly(h[t], &c[t], &s[t]);
    for (int t = 0; t < TILE; t++)
        if (__builtin_expect(__builtin_fabsf(h[t]) > PGS_POLY_MAX_HEADING, 0)) {
            c[t] = cosf(h[t]);
            s[t] = sinf(h[t]);
        }
}

/* Signed separation of box a (unit axis ca, sa) and box b (cb, sb), centre offset
 * dx, dy = b - a, over the four box axes; NaN if any gap is NaN. */
static inline float box_sep_dirs(float dx, float dy, float la, float wa, float ca, float sa,
                                 float lb, float wb, float cb, float sb) {
    float c = __builtin_fabsf(ca * cb + sa * sb);
    float s = __builtin_fabsf(ca * sb - sa * cb);
    la *= 0.5f;
    wa *= 0.5f;
    lb *= 0.5f;
    wb *= 0.5f;
    float g1 = __builtin_fabsf(dx * ca + dy * sa) - la - lb * c - wb * s;
    float g2 = __builtin_fabsf(dy * ca - dx * sa) - wa - lb * s - wb * c;
    float g3 = __builtin_fabsf(dx * cb + dy * sb) - lb - la * c - wa * s;
    float g4 = __builtin_fabsf(dy * cb - dx * sb) - wb - la * s - wa * c;
    float m12 = g1 > g2 ? g1 : g2, m34 = g3 > g4 ? g3 : g4;
    float m = m12 > m34 ? m12 : m34;
    int nan = (g1 != g1) | (g2 != g2) | (g3 != g3) | (g4 != g4);
    return nan ? __builtin_nanf("") : m;
}

/* w * sign(x), sign as torch.sign: 1, -1, or 0 at 0 and NaN; so an infinite or NaN w gives
 * NaN there, as in the reference's autograd (abs' gradient is grad * sign(x)). */
static inline float times_sign(float w, float x) {
    return w * pick(x > 0.0f, 1.0f, pick(x < 0.0f, -1.0f, 0.0f));
}

/* times_sign(w, x) for a finite w without the multiply: w with x's sign bit flipped in, or
 * 0 (fewer vector instructions than the two compares, two blends and a multiply; the same
 * value, up to the sign of a zero). */
static inline float times_sign_finite(float w, float x) {
    uint32_t uw, ux;
    memcpy(&uw, &w, sizeof uw);
    memcpy(&ux, &x, sizeof ux);
    uw ^= ux & 0x80000000u;
    memcpy(&w, &uw, sizeof w);
    return pick((x < 0.0f) | (x > 0.0f), w, 0.0f);
}

/* The gradients g1 .. g4 of the maximum of two gaps get from g, as torch.maximum's
 * backward: the larger one g, the other 0, both g / 2 on a tie, and both g where either is
 * NaN (no comparison holds). */
static inline void max_grads(float a, float b, float g, float *ga, float *gb) {
    float tie = pick(a == b, 0.5f * g, g);
    *ga = pick(a < b, 0.0f, tie);
    *gb = pick(a > b, 0.0f, tie);
}

/* Gradient of g * box_sep_dirs with respect to both boxes' five fields, as torch's autograd
 * of the reference: the gradient flows through the first axis attaining the maximum gap
 * (g1 before g2, g3, g4), and d|x|/dx = sign(x) (0 at 0 and NaN). Where a gap is NaN (the
 * separation is NaN) the reference's gradient flows through the maximum of the four
 * instead, each node as torch.maximum's backward has it (max_grads), and where g is not
 * finite its products with the zero signs and weights are NaN. `exact` (a constant)
 * computes those cases so; without it (the vectorised pass: AVX2 keeps no loop vectorised
 * whose selects GCC can turn into branches) the result is the same wherever the function
 * returns 0, and it returns 1 where a gap is NaN or g is not finite. (With g finite and no
 * gap NaN, -g_c and g_s are finite or cs and ss are not 0: an infinite extent times a zero
 * |cos| or |sin| makes a gap NaN.) */
static inline int box_grad_dirs(float dx, float dy, float la_, float wa_, float ca, float sa,
                                float lb_, float wb_, float cb, float sb, float g, rows_t ga,
                                rows_t gb, int t, int exact) {
    float cs = ca * cb + sa * sb, ss = ca * sb - sa * cb;
    float c = __builtin_fabsf(cs), s = __builtin_fabsf(ss);
    float la = 0.5f * la_, wa = 0.5f * wa_, lb = 0.5f * lb_, wb = 0.5f * wb_;
    float p1 = dx * ca + dy * sa, p2 = dy * ca - dx * sa;
    float p3 = dx * cb + dy * sb, p4 = dy * cb - dx * sb;
    float g1 = __builtin_fabsf(p1) - la - lb * c - wb * s;
    float g2 = __builtin_fabsf(p2) - wa - lb * s - wb * c;
    float g3 = __builtin_fabsf(p3) - lb - la * c - wa * s;
    float g4 = __builtin_fabsf(p4) - wb - la * s - wa * c;
    int s1 = (g1 >= g2) & (g1 >= g3) & (g1 >= g4);
    int s2 = !s1 & (g2 >= g3) & (g2 >= g4);
    int s3 = !s1 & !s2 & (g3 >= g4);
    int s4 = !(s1 | s2 | s3);
    int nan = (g1 != g1) | (g2 != g2) | (g3 != g3) | (g4 != g4);
    float w1 = pick(s1, g, 0.0f), w2 = pick(s2, g, 0.0f);
    float w3 = pick(s3, g, 0.0f), w4 = pick(s4, g, 0.0f);
    if (exact) { /* NaN: max(max(g1, g2), max(g3, g4)) passes g to both halves */
        float n1, n2, n3, n4;
        max_grads(g1, g2, g, &n1, &n2);
        max_grads(g3, g4, g, &n3, &n4);
        w1 = pick(nan, n1, w1);
        w2 = pick(nan, n2, w2);
        w3 = pick(nan, n3, w3);
        w4 = pick(nan, n4, w4);
    }
    float q1, q2, q3, q4, g_ha, g_hb;
    float g_c = -(w1 * lb + w2 * wb + w3 * la + w4 * wa);
    float g_s = -(w1 * wb + w2 * lb + w3 * wa + w4 * la);
    if (exact) { /* the reference's chain through cs, ss and the four axis components */
        q1 = times_sign(w1, p1), q2 = times_sign(w2, p2);
        q3 = times_sign(w3, p3), q4 = times_sign(w4, p4);
        float g_cs = times_sign(g_c, cs), g_ss = times_sign(g_s, ss);
        float g_ca = q1 * dx + q2 * dy + g_cs * cb + g_ss * sb;
        float g_sa = q1 * dy - q2 * dx + g_cs * sb - g_ss * cb;
        float g_cb = q3 * dx + q4 * dy + g_cs * ca - g_ss * sa;
        float g_sb = q3 * dy - q4 * dx + g_cs * sa + g_ss * ca;
        g_ha = g_ca * -sa + g_sa * ca;
        g_hb = g_cb * -sb + g_sb * cb;
    } else { /* the same for finite values, simplified (cs' and ss' derivatives: ss, -cs) */
        q1 = times_sign_finite(w1, p1), q2 = times_sign_finite(w2, p2);
        q3 = times_sign_finite(w3, p3), q4 = times_sign_finite(w4, p4);
        float g_phi = times_sign_finite(-g_c, cs) * ss + times_sign_finite(g_s, ss) * cs;
        g_ha = q1 * p2 - q2 * p1 - g_phi; /* g_phi: d / d(hb - ha) */
        g_hb = q3 * p4 - q4 * p3 + g_phi;
    }
    float gdx = q1 * ca - q2 * sa + q3 * cb - q4 * sb;
    float gdy = q1 * sa + q2 * ca + q3 * sb + q4 * cb;
    ga[0][t] = -gdx;
    ga[1][t] = -gdy;
    ga[2][t] = -0.5f * (w1 + w3 * c + w4 * s);
    ga[3][t] = -0.5f * (w2 + w3 * s + w4 * c);
    ga[4][t] = g_ha;
    gb[0][t] = gdx;
    gb[1][t] = gdy;
    gb[2][t] = -0.5f * (w1 * c + w2 * s + w3);
    gb[3][t] = -0.5f * (w1 * s + w2 * c + w4);
    gb[4][t] = g_hb;
    return nan | !is_finite(g);
}

/* --------------------------------------------------------------------------- threads */

typedef void (*range_fn)(const void *ctx, int64_t lo, int64_t hi);

typedef struct {
    range_fn fn;
    const void *ctx;
    int64_t lo, hi;
} job_t;

static void *run_job(void *p) {
    const job_t *j = (const job_t *)p;
    j->fn(j->ctx, j->lo, j->hi);
    return NULL;
}

/* fn(ctx, lo, hi) over [0, n) in `threads` contiguous parts; the calling thread runs the
 * first. A thread that cannot be started runs its part in the caller. */
static void parallel_for(range_fn fn, const void *ctx, int64_t n, int32_t threads) {
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    if (threads > n) threads = (int32_t)n;
    if (threads <= 1) {
        if (n > 0) fn(ctx, 0, n);
        return;
    }
    pthread_t tid[MAX_THREADS];
    job_t jobs[MAX_THREADS];
    int started[MAX_THREADS];
    for (int32_t i = 1; i < threads; i++) {
        jobs[i] = (job_t){fn, ctx, n * i / threads, n * (i + 1) / threads};
        started[i] = pthread_create(&tid[i], NULL, run_job, &jobs[i]) == 0;
        if (!started[i]) run_job(&jobs[i]);
    }
    fn(ctx, 0, n / threads);
    for (int32_t i = 1; i < threads; i++)
        if (started[i]) pthread_join(tid[i], NULL);
}

/* Ask the kernel for transparent huge pages over the 2 MiB pages inside [p, p + bytes): a
 * fresh output buffer of tens of MB otherwise costs one page fault per 4 KiB on its first
 * write (measured: 15 of 27 ms of a 1e6-pair gradient). Advice only; errors are ignored. */
static void advise_huge(void *p, size_t bytes) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
    const uintptr_t huge = (uintptr_t)1 << 21;
    uintptr_t lo = ((uintptr_t)p + huge - 1) & ~(huge - 1), hi = ((uintptr_t)p + bytes) & ~(huge - 1);
    if (hi > lo) (void)madvise((void *)lo, hi - lo, MADV_HUGEPAGE);
#else
    (void)p;
    (void)bytes;
#endif
}

/* Whether the pages of [p, p + bytes) are already resident, judged by the first, middle
 * and last page (mincore). A reused buffer is; a fresh mmap is not: its first write faults
 * each page in and the kernel zeroes it, leaving its lines in the cache, where a
 * non-temporal store must first evict them (measured: 25 % slower than plain stores into
 * fresh memory at 1e7 pairs, 7-13 % faster into reused memory at 1e6). */
static int resident(const void *p, size_t bytes) {
#if defined(__linux__)
    if (bytes == 0) return 1;
    const uintptr_t page = 4096, lo = (uintptr_t)p;
    const uintptr_t at[3] = {lo, lo + bytes / 2, lo + bytes - 1};
    for (int k = 0; k < 3; k++) {
        unsigned char in = 0;
        if (mincore((void *)(at[k] & ~(page - 1)), 1, &in) != 0 || !(in & 1)) return 0;
    }
    return 1;
#else
    (void)p;
    (void)bytes;
    return 0;
#endif
}

/* --------------------------------------------------------------------------- pair grids */

/* A position in a strided grid, walked in row-major (odometer) order. */
typedef struct {
    int64_t index[MAX_DIMS];
    int64_t offset; /* floats from the operand's start */
} cursor_t;

HOT void cursor_start(cursor_t *c, int64_t i, int32_t ndim, const int64_t *shape,
                                const int64_t *stride) {
    c->offset = 0;
    for (int32_t d = ndim - 1; d >= 0; d--) {
        c->index[d] = i % shape[d];
        i /= shape[d];
        c->offset += c->index[d] * stride[d];
    }
}

HOT void cursor_next(cursor_t *c, int32_t ndim, const int64_t *shape,
                               const int64_t *stride) {
    for (int32_t d = ndim - 1; d >= 0; d--) {
        c->offset += stride[d];
        if (++c->index[d] < shape[d]) return;
        c->offset -= c->index[d] * stride[d];
        c->index[d] = 0;
    }
}

/* Fields [0, nf) of the `count` grid elements from flat index i on, as rows; zeros after. */
HOT void gather(const float *p, int64_t i, int64_t count, int32_t ndim,
                          const int64_t *shape, const int64_t *stride, int nf, rows_t rows) {
    cursor_t c;
    cursor_start(&c, i, ndim, shape, stride);
    for (int64_t t = 0; t < count; t++) {
        for (int f = 0; f < nf; f++) rows[f][t] = p[c.offset + f];
        cursor_next(&c, ndim, shape, stride);
    }
    for (int f = 0; f < nf; f++)
        for (int64_t t = count; t < TILE; t++) rows[f][t] = 0.0f;
}

#if defined(__clang__) || (defined(__GNUC__) && __GNUC__ >= 12)
typedef float v16 __attribute__((vector_size(64)));
typedef float vec8 __attribute__((vector_size(32)));
typedef float vec4 __attribute__((vector_size(16)));

HOT v16 load16(const float *p) {
    v16 v;
    memcpy(&v, p, sizeof v);
    return v;
}

HOT vec8 load8(const float *p) {
    vec8 v;
    memcpy(&v, p, sizeof v);
    return v;
}

HOT vec4 load4(const float *p) {
    vec4 v;
    memcpy(&v, p, sizeof v);
    return v;
}

/* 16 floats per vector (AVX-512): two-source permutes. */

/* Lane j of field F is float 5 j + F of the 80: from v0|v1 (< 32), v2|v3 (< 64), v4. */
#define LO(J, F) ((5 * (J) + (F)) & 31)
#define SEL1(J, F) ((5 * (J) + (F)) < 32 ? (J) : 16 + (J))
#define SEL2(J, F) ((5 * (J) + (F)) < 64 ? (J) : 16 + (5 * (J) + (F) - 64))
#define LANES(M, F)                                                                      \
    M(0, F), M(1, F), M(2, F), M(3, F), M(4, F), M(5, F), M(6, F), M(7, F), M(8, F),     \
        M(9, F), M(10, F), M(11, F), M(12, F), M(13, F), M(14, F), M(15, F)
#define FIELD(F)                                                                         \
    do {                                                                                 \
        v16 lo = __builtin_shufflevector(v0, v1, LANES(LO, F));                          \
        v16 mid = __builtin_shufflevector(v2, v3, LANES(LO, F));                         \
        v16 both = __builtin_shufflevector(lo, mid, LANES(SEL1, F));                     \
        v16 row = __builtin_shufflevector(both, v4, LANES(SEL2, F));                     \
        memcpy(&rows[F][t], &row, sizeof row);                                           \
    } while (0)

/* Rows of TILE consecutive interleaved boxes, 16 at a time in vector registers. */
HOT void transpose16(const float *p, rows_t rows) {
    for (int t = 0; t < TILE; t += 16) {
        const float *q = p + 5 * t;
        v16 v0 = load16(q), v1 = load16(q + 16), v2 = load16(q + 32);
        v16 v3 = load16(q + 48), v4 = load16(q + 64);
        FIELD(0);
        FIELD(1);
        FIELD(2);
        FIELD(3);
        FIELD(4);
    }
}
/* The inverse: 16 boxes' rows back to 80 interleaved floats. Float 16 K + L of the 80 is
 * field E % 5 of box E / 5 (E = 16 K + L): four two-source shuffles bring in the fields in
 * turn (a lane of another field keeps its value; its index is then only a placeholder). */
#define OE(K, L) (16 * (K) + (L))
#define OJ(K, L) (OE(K, L) / 5)
#define OF(K, L) (OE(K, L) % 5)
#define O01(L, K) (OF(K, L) == 1 ? 16 + OJ(K, L) : OJ(K, L))
#define O2(L, K) (OF(K, L) == 2 ? 16 + OJ(K, L) : (L))
#define O3(L, K) (OF(K, L) == 3 ? 16 + OJ(K, L) : (L))
#define O4(L, K) (OF(K, L) == 4 ? 16 + OJ(K, L) : (L))
#define INTERLEAVE(K, STORE)                                                             \
    do {                                                                                 \
        v16 w = __builtin_shufflevector(r0, r1, LANES(O01, K));                          \
        w = __builtin_shufflevector(w, r2, LANES(O2, K));                                \
        w = __builtin_shufflevector(w, r3, LANES(O3, K));                                \
        w = __builtin_shufflevector(w, r4, LANES(O4, K));                                \
        STORE(q + 16 * (K), w);                                                          \
    } while (0)
#define UNTRANSPOSE(STORE)                                                               \
    for (int t = 0; t < TILE; t += 16) {                                                 \
        float *q = p + 5 * t;                                                            \
        v16 r0 = load16(&rows[0][t]), r1 = load16(&rows[1][t]), r2 = load16(&rows[2][t]); \
        v16 r3 = load16(&rows[3][t]), r4 = load16(&rows[4][t]);                          \
        INTERLEAVE(0, STORE);                                                            \
        INTERLEAVE(1, STORE);                                                            \
        INTERLEAVE(2, STORE);                                                            \
        INTERLEAVE(3, STORE);                                                            \
        INTERLEAVE(4, STORE);                                                            \
    }

/* 8 (AVX2) or 4 (SSE2, NEON) floats per vector: blends and one-source permutes, the
 * instructions those have (AVX2's permute crosses its two 128-bit halves; SSE2's
 * shuffles stay in one register). Lane j of field F of W boxes, float 5 j + F of their 5 W,
 * sits at position (5 j + F) % W of vector (5 j + F) / W; as 5 and W are coprime, the W
 * lanes of a field sit at W different positions. So four blends (position P from its
 * vector) and one permute (lane j from position (5 j + F) % W) make a field's row, and
 * the inverse permutes each row, then blends the five. TJ: the lane at position P (INV:
 * the inverse of 5 modulo W), TV: its vector. */
#define TJ(W, INV, P, F) (((((P) - (F)) * (INV)) % (W) + (W)) % (W))
#define TV(W, INV, P, F) ((5 * TJ(W, INV, P, F) + (F)) / (W))
#define EACH4(M, W, INV, A, B) M(0, W, INV, A, B), M(1, W, INV, A, B), M(2, W, INV, A, B),   \
    M(3, W, INV, A, B)
#define EACH8(M, W, INV, A, B) EACH4(M, W, INV, A, B), M(4, W, INV, A, B),                 \
    M(5, W, INV, A, B), M(6, W, INV, A, B), M(7, W, INV, A, B)
/* Gather: position P from vector K (field F). Permute: lane J from position (5 J + F) % W. */
#define GB(P, W, INV, F, K) (TV(W, INV, P, F) == (K) ? (W) + (P) : (P))
#define GP(J, W, INV, F, K) ((5 * (J) + (F)) % (W))
/* Scatter: position P of row F from lane TJ. Blend: position P of output vector K (float
 * W K + P, field (W K + P) % 5) from the permuted row F. */
#define SP(P, W, INV, F, K) TJ(W, INV, P, F)
#define SB(P, W, INV, K, F) ((((W) * (K) + (P)) % 5) == (F) ? (W) + (P) : (P))

#define FIELD_W(T, EACH, W, INV, F)                                                      \
    do {                                                                                 \
        T u = __builtin_shufflevector(v0, v1, EACH(GB, W, INV, F, 1));                   \
        u = __builtin_shufflevector(u, v2, EACH(GB, W, INV, F, 2));                      \
        u = __builtin_shufflevector(u, v3, EACH(GB, W, INV, F, 3));                      \
        u = __builtin_shufflevector(u, v4, EACH(GB, W, INV, F, 4));                      \
        u = __builtin_shufflevector(u, u, EACH(GP, W, INV, F, 0));                       \
        memcpy(&rows[F][t], &u, sizeof u);                                               \
    } while (0)
#define TRANSPOSE_W(T, LOAD, EACH, W, INV)                                               \
    for (int t = 0; t < TILE; t += (W)) {                                                \
        const float *q = p + 5 * t;                                                      \
        T v0 = LOAD(q), v1 = LOAD(q + (W)), v2 = LOAD(q + 2 * (W));                      \
        T v3 = LOAD(q + 3 * (W)), v4 = LOAD(q + 4 * (W));                                \
        FIELD_W(T, EACH, W, INV, 0);                                                     \
        FIELD_W(T, EACH, W, INV, 1);                                                     \
        FIELD_W(T, EACH, W, INV, 2);                                                     \
        FIELD_W(T, EACH, W, INV, 3);                                                     \
        FIELD_W(T, EACH, W, INV, 4);                                                     \
    }
#define INTERLEAVE_W(T, EACH, W, INV, K, STORE)                                          \
    do {                                                                                 \
        T w = __builtin_shufflevector(u0, u1, EACH(SB, W, INV, K, 1));                   \
        w = __builtin_shufflevector(w, u2, EACH(SB, W, INV, K, 2));                      \
        w = __builtin_shufflevector(w, u3, EACH(SB, W, INV, K, 3));                      \
        w = __builtin_shufflevector(w, u4, EACH(SB, W, INV, K, 4));                      \
        STORE(q + (W) * (K), w);                                                         \
    } while (0)
#define ROW_W(T, LOAD, EACH, W, INV, F)                                                  \
    __builtin_shufflevector(LOAD(&rows[F][t]), LOAD(&rows[F][t]), EACH(SP, W, INV, F, 0))
#define UNTRANSPOSE_W(T, LOAD, EACH, W, INV, STORE)                                      \
    for (int t = 0; t < TILE; t += (W)) {                                                \
        float *q = p + 5 * t;                                                            \
        T u0 = ROW_W(T, LOAD, EACH, W, INV, 0), u1 = ROW_W(T, LOAD, EACH, W, INV, 1);    \
        T u2 = ROW_W(T, LOAD, EACH, W, INV, 2), u3 = ROW_W(T, LOAD, EACH, W, INV, 3);    \
        T u4 = ROW_W(T, LOAD, EACH, W, INV, 4);                                          \
        INTERLEAVE_W(T, EACH, W, INV, 0, STORE);                                         \
        INTERLEAVE_W(T, EACH, W, INV, 1, STORE);                                         \
        INTERLEAVE_W(T, EACH, W, INV, 2, STORE);                                         \
        INTERLEAVE_W(T, EACH, W, INV, 3, STORE);                                         \
        INTERLEAVE_W(T, EACH, W, INV, 4, STORE);                                         \
    }

HOT void transpose8(const float *p, rows_t rows) { TRANSPOSE_W(vec8, load8, EACH8, 8, 5) }
HOT void transpose4(const float *p, rows_t rows) { TRANSPOSE_W(vec4, load4, EACH4, 4, 1) }

/* Rows of TILE consecutive interleaved boxes, `width` floats (tile_width) at a time. */
HOT void transpose(const float *p, rows_t rows, int width) {
    if (width == 16)
        transpose16(p, rows);
    else if (width == 8)
        transpose8(p, rows);
    else
        transpose4(p, rows);
}

#define STORE_PLAIN(P, W) memcpy((P), &(W), sizeof(W))

#if defined(__x86_64__)
#define PGS_STREAM 1

/* 16, 8 or 4 floats to p (16-byte aligned) with non-temporal stores (SSE movntps: every
 * clone has it; the write-combining buffers join the four into whole lines). A gradient is
 * written once and not read back by the kernel, so its lines need not be read for
 * ownership nor take cache space (into resident pages only: see resident()). */
HOT void stream16(float *p, v16 w) {
    __builtin_ia32_movntps(p, __builtin_shufflevector(w, w, 0, 1, 2, 3));
    __builtin_ia32_movntps(p + 4, __builtin_shufflevector(w, w, 4, 5, 6, 7));
    __builtin_ia32_movntps(p + 8, __builtin_shufflevector(w, w, 8, 9, 10, 11));
    __builtin_ia32_movntps(p + 12, __builtin_shufflevector(w, w, 12, 13, 14, 15));
}
HOT void stream8(float *p, vec8 w) {
    __builtin_ia32_movntps(p, __builtin_shufflevector(w, w, 0, 1, 2, 3));
    __builtin_ia32_movntps(p + 4, __builtin_shufflevector(w, w, 4, 5, 6, 7));
}
HOT void stream4(float *p, vec4 w) { __builtin_ia32_movntps(p, w); }
#define STORE_STREAM(P, W) stream16((P), (W))
#define STORE_STREAM8(P, W) stream8((P), (W))
#define STORE_STREAM4(P, W) stream4((P), (W))

#if PGS_CLONES || defined(__AVX512F__)
#define PGS_STREAM512 1
#define STORE_STREAM512(P, W) __builtin_ia32_movntps512((P), (W))

/* untranspose with 64-byte non-temporal stores (p 64-byte aligned; AVX-512 CPUs only:
 * pgs_box_grad checks). One store-buffer entry per line instead of four: the 160 SSE
 * streamed stores of a tile's two gradients otherwise stall the core on a full store
 * buffer. Not inlined into the clones without AVX-512, which never call it. */
__attribute__((target("avx512f"))) static void untranspose_stream512(const rows_t rows,
                                                                     float *p) {
    UNTRANSPOSE(STORE_STREAM512)
}
#endif
#else
#define PGS_STREAM 0
#define STORE_STREAM(P, W) STORE_PLAIN(P, W)
#define STORE_STREAM8(P, W) STORE_PLAIN(P, W)
#define STORE_STREAM4(P, W) STORE_PLAIN(P, W)
#endif
#ifndef PGS_STREAM512
#define PGS_STREAM512 0
#endif

/* TILE boxes' rows to TILE interleaved boxes at p, `width` floats (tile_width) at a time;
 * stream 1: with SSE non-temporal stores (p 16-byte aligned), 2: AVX-512 ones (64-byte
 * aligned, width 16 only). */
HOT void untranspose(const rows_t rows, float *p, int stream, int width) {
#if PGS_STREAM512
    if (stream == 2) {
        untranspose_stream512(rows, p);
        return;
    }
#endif
    if (width == 16) {
        if (stream) {
            UNTRANSPOSE(STORE_STREAM)
        } else {
            UNTRANSPOSE(STORE_PLAIN)
        }
    } else if (width == 8) {
        if (stream) {
            UNTRANSPOSE_W(vec8, load8, EACH8, 8, 5, STORE_STREAM8)
        } else {
            UNTRANSPOSE_W(vec8, load8, EACH8, 8, 5, STORE_PLAIN)
        }
    } else {
        if (stream) {
            UNTRANSPOSE_W(vec4, load4, EACH4, 4, 1, STORE_STREAM4)
        } else {
            UNTRANSPOSE_W(vec4, load4, EACH4, 4, 1, STORE_PLAIN)
        }
    }
}
#else
HOT void transpose(const float *p, rows_t rows, int width) {
    (void)width;
    for (int t = 0; t < TILE; t++)
        for (int f = 0; f < 5; f++) rows[f][t] = p[5 * t + f];
}

#define PGS_STREAM 0
#define PGS_STREAM512 0
HOT void untranspose(const rows_t rows, float *p, int stream, int width) {
    (void)stream;
    (void)width;
    for (int t = 0; t < TILE; t++)
        for (int f = 0; f < 5; f++) p[5 * t + f] = rows[f][t];
}
#endif

/* Rows of `count` boxes to interleaved boxes at p (streamed: see untranspose). */
HOT void store_boxes(const rows_t rows, float *p, int64_t count, int stream, int width) {
    if (count == TILE) {
        untranspose(rows, p, stream, width);
        return;
    }
    for (int64_t t = 0; t < count; t++)
        for (int f = 0; f < 5; f++) p[5 * t + f] = rows[f][t];
}

typedef struct {
    const float *a, *b, *grad;
    void *out, *out_b;
    int64_t n;
    int32_t ndim, mask;
    const int64_t *shape, *sa, *sb, *sg;
    int32_t grad_step; /* 0: grad is one value; 1: contiguous; -1: strided (sg) */
    int32_t stream;    /* gradient outputs: 0 plain stores, 1 or 2 non-temporal (untranspose) */
    int32_t prefetch;  /* 1: load_tile prefetches (see PREFETCH_TILES) */
    int32_t width;     /* tile_width(): which shuffles transpose the tiles */
} pairs_t;

/* Whether load_tile prefetches for a grid of n pairs (see PREFETCH_TILES). */
static int32_t wants_prefetch(int32_t ndim, int64_t n) {
    return ndim == 1 && n * 40 > PREFETCH_MIN_BYTES;
}


static inline void prefetch_boxes(const float *p) {
    const char *c = (const char *)p;
    for (int k = 0; k < 5 * TILE * (int)sizeof(float); k += 64) __builtin_prefetch(c + k);
}

/* Rows of both operands of tile q (its first pair index i, `count` pairs). */
HOT void load_tile(const pairs_t *p, int64_t i, int64_t count, rows_t ra,
                             rows_t rb) {
    if (p->prefetch && i + (PREFETCH_TILES + 1) * TILE <= p->n) {
        if (p->sa[0] == 5) prefetch_boxes(p->a + 5 * (i + PREFETCH_TILES * TILE));
        if (p->sb[0] == 5) prefetch_boxes(p->b + 5 * (i + PREFETCH_TILES * TILE));
    }
    if (p->ndim == 1 && p->sa[0] == 5 && count == TILE)
        transpose(p->a + 5 * i, ra, TILE_WIDTH(p));
    else
        gather(p->a, i, count, p->ndim, p->shape, p->sa, 5, ra);
    if (p->ndim == 1 && p->sb[0] == 5 && count == TILE)
        transpose(p->b + 5 * i, rb, TILE_WIDTH(p));
    else
        gather(p->b, i, count, p->ndim, p->shape, p->sb, 5, rb);
}

/* 1 if the heading needs libm (beyond the polynomial's range; NaN does not). */
static inline int big_heading(float h) { return __builtin_fabsf(h) > PGS_POLY_MAX_HEADING; }

/* Separation of pair t of a tile with exact (libm) axes: the rare large headings. */
static inline float tile_sep_exact(const rows_t ra, const rows_t rb, int t) {
    float ca, sa, cb, sb;
    axis_any(ra[4][t], &ca, &sa);
    axis_any(rb[4][t], &cb, &sb);
    return box_sep_dirs(rb[0][t] - ra[0][t], rb[1][t] - ra[1][t], ra[2][t], ra[3][t], ca, sa,
                        rb[2][t], rb[3][t], cb, sb);
}

CLONES static void box_pairs_range(const void *ctx, int64_t q0, int64_t q1) {
    const pairs_t *p = (const pairs_t *)ctx;
    for (int64_t q = q0; q < q1; q++) {
        rows_t ra __attribute__((aligned(64)));
        rows_t rb __attribute__((aligned(64)));
        float sep[TILE] __attribute__((aligned(64)));
        int64_t i = q * TILE;
        int64_t count = p->n - i < TILE ? p->n - i : TILE;
        load_tile(p, i, count, ra, rb);
        int big = 0;
#pragma omp simd reduction(| : big)
        for (int t = 0; t < TILE; t++) {
            float ca, sa, cb, sb;
            axis_poly(ra[4][t], &ca, &sa);
            axis_poly(rb[4][t], &cb, &sb);
            sep[t] = box_sep_dirs(rb[0][t] - ra[0][t], rb[1][t] - ra[1][t], ra[2][t], ra[3][t],
                                  ca, sa, rb[2][t], rb[3][t], cb, sb);
            big |= big_heading(ra[4][t]) | big_heading(rb[4][t]);
        }
        if (__builtin_expect(big, 0))
            for (int t = 0; t < TILE; t++)
                if (big_heading(ra[4][t]) | big_heading(rb[4][t])) sep[t] = tile_sep_exact(ra, rb, t);
        if (p->mask) {
            uint8_t *o = (uint8_t *)p->out + i;
            for (int64_t t = 0; t < count; t++) o[t] = sep[t] <= 0.0f;
        } else {
            memcpy((float *)p->out + i, sep, (size_t)count * sizeof(float));
        }
    }
}

/*
 * Separations (mask = 0: float out) or overlap masks (mask = 1: uint8 0/1 out) of a grid of
 * box pairs (see the layout above). Returns 0, or -1 if ndim is out of range.
 */
int pgs_box_pairs(const float *a, const float *b, void *out, int32_t ndim,
                  const int64_t *shape, const int64_t *sa, const int64_t *sb, int32_t mask,
                  int32_t threads) {
    if (ndim < 1 || ndim > MAX_DIMS) return -1;
    int64_t n = 1;
    for (int32_t d = 0; d < ndim; d++) n *= shape[d];
    pairs_t p = {a, b, NULL, out, NULL, n, ndim, mask, shape, sa, sb, NULL, -1, 0,
                 wants_prefetch(ndim, n), tile_width()};
    advise_huge(out, (size_t)n * (mask ? 1 : sizeof(float)));
    parallel_for(box_pairs_range, &p, (n + TILE - 1) / TILE, threads);
    return 0;
}

CLONES static void box_grad_range(const void *ctx, int64_t q0, int64_t q1) {
    const pairs_t *p = (const pairs_t *)ctx;
    for (int64_t q = q0; q < q1; q++) {
        rows_t ra __attribute__((aligned(64)));
        rows_t rb __attribute__((aligned(64)));
        rows_t rg __attribute__((aligned(64)));
        rows_t ga __attribute__((aligned(64)));
        rows_t gb __attribute__((aligned(64)));
        int64_t i = q * TILE;
        int64_t count = p->n - i < TILE ? p->n - i : TILE;
        load_tile(p, i, count, ra, rb);
        if (p->grad_step == 0) /* a broadcast grad (e.g. of a sum): one value */
            for (int t = 0; t < TILE; t++) rg[0][t] = p->grad[0];
        else if (p->grad_step == 1 && count == TILE)
            memcpy(rg[0], p->grad + i, sizeof rg[0]);
        else
            gather(p->grad, i, count, p->ndim, p->shape, p->sg, 1, rg);
        int redo = 0; /* a heading beyond the polynomial's range, a NaN gap or grad */
#pragma omp simd reduction(| : redo)
        for (int t = 0; t < TILE; t++) {
            float ca, sa, cb, sb;
            axis_poly(ra[4][t], &ca, &sa);
            axis_poly(rb[4][t], &cb, &sb);
            redo |= box_grad_dirs(rb[0][t] - ra[0][t], rb[1][t] - ra[1][t], ra[2][t], ra[3][t],
                                  ca, sa, rb[2][t], rb[3][t], cb, sb, rg[0][t], ga, gb, t, 0);
            redo |= big_heading(ra[4][t]) | big_heading(rb[4][t]);
        }
        if (__builtin_expect(redo, 0)) /* rare: those pairs again, one by one */
            for (int t = 0; t < TILE; t++) {
                float ca, sa, cb, sb, dx = rb[0][t] - ra[0][t], dy = rb[1][t] - ra[1][t];
                axis_any(ra[4][t], &ca, &sa); /* libm's beyond the polynomial's range */
                axis_any(rb[4][t], &cb, &sb);
                if (box_grad_dirs(dx, dy, ra[2][t], ra[3][t], ca, sa, rb[2][t], rb[3][t], cb, sb,
                                  rg[0][t], ga, gb, t, 0))
                    box_grad_dirs(dx, dy, ra[2][t], ra[3][t], ca, sa, rb[2][t], rb[3][t], cb, sb,
                                  rg[0][t], ga, gb, t, 1);
            }
        store_boxes(ga, (float *)p->out + 5 * i, count, p->stream, TILE_WIDTH(p));
        store_boxes(gb, (float *)p->out_b + 5 * i, count, p->stream, TILE_WIDTH(p));
    }
#if PGS_STREAM
    if (p->stream) __builtin_ia32_sfence(); /* the streamed stores before the thread's end */
#endif
}

/*
 * Gradients of sum(grad * separation) with respect to both operands of a grid of box
 * pairs (layout as pgs_box_pairs; grad has its own strides sg, in floats): out_a and
 * out_b get 5 contiguous floats per grid index, row-major. Returns 0, or -1 if ndim is
 * out of range.
 */
int pgs_box_grad(const float *a, const float *b, const float *grad, float *out_a,
                 float *out_b, int32_t ndim, const int64_t *shape, const int64_t *sa,
                 const int64_t *sb, const int64_t *sg, int32_t threads) {
    if (ndim < 1 || ndim > MAX_DIMS) return -1;
    int64_t n = 1;
    for (int32_t d = 0; d < ndim; d++) n *= shape[d];
    int zero = 1;
    for (int32_t d = 0; d < ndim; d++) zero &= sg[d] == 0;
    int32_t step = zero ? 0 : (ndim == 1 && sg[0] == 1 ? 1 : -1);
    size_t bytes = (size_t)n * 5 * sizeof(float);
    uintptr_t align = (uintptr_t)out_a | (uintptr_t)out_b;
    int stream = PGS_STREAM && (align & 15) == 0 && resident(out_a, bytes) && resident(out_b, bytes);
#if PGS_STREAM512
    if (stream && (align & 63) == 0 && __builtin_cpu_supports("avx512f")) stream = 2;
#endif
    pairs_t p = {a, b, grad, out_a, out_b, n, ndim, 0, shape, sa, sb, sg, step, stream,
                 wants_prefetch(ndim, n), tile_width()};
    advise_huge(out_a, bytes);
    advise_huge(out_b, bytes);
    parallel_for(box_grad_range, &p, (n + TILE - 1) / TILE, threads);
    return 0;
}

/* --------------------------------------------------------------------------- NTPS mask */


/* torch.nan_to_num: NaN -> 0, +-inf -> +-FLT_MAX. */
static inline float nan_to_num(float x) {
    float big = 3.40282346638528859812e+38f;
    float y = x > big ? big : x;
    y = y < -big ? -big : y;
    return x != x ? 0.0f : y;
}

typedef struct {
    const float *ax, *ay, *ex, *ey, *a_start, *e_start, *a_size, *e_size;
    uint8_t *out;
    int64_t steps, batch, modes, agents;
    float min_step;
} traj_t;

CLONES static void trajectory_range(const void *ctx, int64_t q0, int64_t q1) {
    const traj_t *p = (const traj_t *)ctx;
    int64_t agents = p->agents, batch = p->batch;
    int64_t per_row = (agents + TILE - 1) / TILE;
    int64_t plane = batch * p->modes * agents; /* one step of (B, M, A) */
    float min2 = p->min_step * p->min_step;
    for (int64_t q = q0; q < q1; q++) {
        int64_t row = q / per_row, a0 = (q % per_row) * TILE, b = row / p->modes;
        int count = (int)(agents - a0 < TILE ? agents - a0 : TILE);
        float pc[TILE], ps[TILE], px[TILE], py[TILE], al[TILE], aw[TILE], gap[TILE];
        float heading[TILE] = {0.0f};
        const float *as = p->a_start + row * agents + a0;
        for (int k = 0; k < count; k++) {
            px[k] = as[k];
            py[k] = as[plane + k];
            heading[k] = as[2 * plane + k];
            al[k] = p->a_size[b * agents + a0 + k];
            aw[k] = p->a_size[(batch + b) * agents + a0 + k];
        }
        tile_axes(heading, pc, ps); /* the start axes: one vectorised pass per tile */
        float epx = p->e_start[b], epy = p->e_start[batch + b], ec, es;
        axis_any(p->e_start[2 * batch + b], &ec, &es);
        float el = p->e_size[b], ew = p->e_size[batch + b];
        for (int64_t t = 0; t < p->steps; t++) {
            float exr = p->ex[t * batch + b], eyr = p->ey[t * batch + b];
            int ego_ok = is_finite(exr) & is_finite(eyr);
            float ex0 = nan_to_num(exr), ey0 = nan_to_num(eyr);
            float eox = ex0 - epx, eoy = ey0 - epy, elen2 = eox * eox + eoy * eoy;
            if (is_finite(elen2) && elen2 >= min2 && elen2 > 0.0f) {
                float inv = 1.0f / sqrtf(elen2);
                ec = eox * inv;
                es = eoy * inv;
            }
            epx = ex0;
            epy = ey0;
            const float *xt = p->ax + t * plane + row * agents + a0;
            const float *yt = p->ay + t * plane + row * agents + a0;
            uint8_t *o = p->out + t * plane + row * agents + a0;
#pragma omp simd
            for (int k = 0; k < count; k++) {
                float x = xt[k], y = yt[k];
                float ox = x - px[k], oy = y - py[k], len2 = ox * ox + oy * oy;
                int valid = is_finite(len2) & (len2 >= min2) & (len2 > 0.0f);
                float inv = 1.0f / sqrtf(len2); /* used only where valid */
                pc[k] = pick(valid, ox * inv, pc[k]);
                ps[k] = pick(valid, oy * inv, ps[k]);
                px[k] = x;
                py[k] = y;
                /* Non-finite steps never overlap: their (NaN) separation is not used. */
                int ok = is_finite(x) & is_finite(y) & ego_ok;
                float sep = box_sep_dirs(x - ex0, y - ey0, el, ew, ec, es, al[k], aw[k], pc[k],
                                         ps[k]);
                gap[k] = ok ? sep : 1.0f;
            }
            for (int k = 0; k < count; k++) o[k] = gap[k] <= 0.0f;
        }
    }
}

/*
 * Step-wise overlap of the ego's and the agents' trajectory boxes, time-major, as
 * pgs_supervision._reference.trajectory_overlap (see there for the rules): ax, ay
 * (T, B, M, A) agent centres; ex, ey (T, B) ego centres; a_start (3, B, M, A) and e_start
 * (3, B) start x, y, heading; a_size (2, B, A) and e_size (2, B) length, width; out
 * (T, B, M, A) uint8 0/1. All contiguous. Each step's heading is its offset from the
 * previous position when at least min_step long (and finite), else the previous heading,
 * from the start heading on. Agents run in tiles of TILE along A, their heading state in
 * registers, the steps in order. Returns 0.
 */
int pgs_trajectory_overlap(const float *ax, const float *ay, const float *ex,
                           const float *ey, const float *a_start, const float *e_start,
                           const float *a_size, const float *e_size, uint8_t *out,
                           int64_t steps, int64_t batch, int64_t modes, int64_t agents,
                           float min_step, int32_t threads) {
    traj_t p = {ax,  ay,    ex,    ey,    a_start, e_start, a_size, e_size,
                out, steps, batch, modes, agents,  min_step};
    int64_t tiles = batch * modes * ((agents + TILE - 1) / TILE);
    parallel_for(trajectory_range, &p, tiles, threads);
    return 0;
}

/* --------------------------------------------------------------------------- NTPS top-1 */

typedef struct {
    const float *agents, *scores;
    float *out;
    int64_t batch, agents_n, modes, steps;
} top1_t;

/* Rows per tile of the top-1 pass. Inside a full tile the mode comparison runs across its
 * rows (the compiler vectorises that loop: compares and blends, no branch); a loop over the
 * modes of one row at a time branches on random winners and measured 2x slower at K = 6. */
#define TOP1_ROWS 64

static inline void top1_copy(const top1_t *p, int64_t r, int64_t best) {
    int64_t plane = p->batch * p->agents_n; /* one step of (B, A) */
    const float *src = p->agents + (r * p->modes + best) * p->steps * 2;
    float *ox = p->out + r, *oy = p->out + p->steps * plane + r;
    for (int64_t t = 0; t < p->steps; t++) {
        ox[t * plane] = src[2 * t];
        oy[t * plane] = src[2 * t + 1];
    }
}

/* torch.argmax's winner: the first maximum, a NaN before any number. */
#define TOP1_BETTER(v, top) (((top) == (top)) & (((v) > (top)) | ((v) != (v))))

/* The winners of one full tile of rows (r .. r + TOP1_ROWS): compares across rows. */
static inline void top1_tile(const top1_t *p, int64_t r, int32_t best[TOP1_ROWS]) {
    int64_t modes = p->modes;
    const float *s = p->scores + r * modes;
    float top[TOP1_ROWS];
    for (int j = 0; j < TOP1_ROWS; j++) {
        top[j] = s[j * modes];
        best[j] = 0;
    }
    for (int32_t k = 1; k < modes; k++) {
        for (int j = 0; j < TOP1_ROWS; j++) {
            float v = s[j * modes + k], t = top[j];
            int better = TOP1_BETTER(v, t);
            best[j] = better ? k : best[j];
            top[j] = better ? v : t;
        }
    }
}

CLONES static void top1_range(const void *ctx, int64_t r0, int64_t r1) {
    const top1_t *p = (const top1_t *)ctx;
    int64_t modes = p->modes, row = modes * p->steps * 2, r = r0;
    int32_t best[2][TOP1_ROWS];
    int cur = 0, pending = 0; /* pending: the previous tile's winners await their copy */
    /* Software pipeline: a tile's winners are found and their points prefetched one tile
     * before they are copied (the winners' points are a scattered, cold read). */
    for (; r + TOP1_ROWS <= r1; r += TOP1_ROWS) { /* r = b * A + a */
        top1_tile(p, r, best[cur]);
        for (int j = 0; j < TOP1_ROWS; j++)
            __builtin_prefetch(p->agents + (r + j) * row + best[cur][j] * p->steps * 2);
        if (pending)
            for (int j = 0; j < TOP1_ROWS; j++)
                top1_copy(p, r - TOP1_ROWS + j, best[cur ^ 1][j]);
        pending = 1;
        cur ^= 1;
    }
    if (pending)
        for (int j = 0; j < TOP1_ROWS; j++) top1_copy(p, r - TOP1_ROWS + j, best[cur ^ 1][j]);
    for (; r < r1; r++) {
        const float *s = p->scores + r * modes;
        int64_t b = 0;
        float top = s[0];
        for (int64_t k = 1; k < modes; k++) {
            int better = TOP1_BETTER(s[k], top);
            b = better ? k : b;
            top = better ? s[k] : top;
        }
        top1_copy(p, r, b);
    }
}

/*
 * The best-scoring mode of every agent, time-major: agents (B, A, K, T, 2) and scores
 * (B, A, K), contiguous; out (2, T, B, A): x and y of the mode with the largest score (the
 * first one on ties; a NaN score counts as the largest, as torch.argmax). K >= 1.
 * Returns 0.
 */
int pgs_top1_modes(const float *agents, const float *scores, float *out, int64_t batch,
                   int64_t agents_n, int64_t modes, int64_t steps, int32_t threads) {
    top1_t p = {agents, scores, out, batch, agents_n, modes, steps};
    parallel_for(top1_range, &p, batch * agents_n, threads);
    return 0;
}

/* --------------------------------------------------------------------------- lane filter */

typedef struct {
    const float *pts, *ego;
    const uint8_t *point_mask, *lane_mask;
    float *d2, *near;
    int64_t *arg;
    uint8_t *valid;
    int64_t batch, lanes, points;
} lanes_t;

/* No multiply-add contraction here: the distances are bit-equal to the reference's (its
 * separate multiplies and add), so slot choices between equally near lanes agree too. */
#if !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")
#endif
/* Points per block of the nearest-point search: the squared distances of a block are
 * computed in one vectorisable loop, then scanned for the first minimum. */
#define NEAREST_BLOCK 64

/* The smallest squared distance from (ex, ey) to a valid point of one lane's `points`
 * points q (+inf if none) and, in *near, its index (the first minimum, as torch.min; 0 if
 * none). A point is valid where its squared distance is finite, lane_ok holds and pm (or
 * NULL) does; `valid` (or NULL) receives that per point. */
HOT float nearest_point(const float *q, const uint8_t *pm, int64_t points, int lane_ok,
                        float ex, float ey, uint8_t *valid, int64_t *near) {
#if defined(__clang__)
#pragma clang fp contract(off)
#endif
    float best = INFINITY, v[NEAREST_BLOCK];
    *near = 0;
    for (int64_t i0 = 0; i0 < points; i0 += NEAREST_BLOCK) {
        int64_t n = points - i0 < NEAREST_BLOCK ? points - i0 : NEAREST_BLOCK;
        for (int64_t i = 0; i < n; i++) {
            float rx = q[2 * (i0 + i)] - ex, ry = q[2 * (i0 + i) + 1] - ey;
            float d2 = rx * rx + ry * ry;
            int ok = is_finite(d2) & lane_ok & (pm ? pm[i0 + i] != 0 : 1);
            v[i] = ok ? d2 : INFINITY;
            if (valid) valid[i0 + i] = (uint8_t)ok;
        }
        for (int64_t i = 0; i < n; i++)
            if (v[i] < best) { /* the first minimum, as torch.min */
                best = v[i];
                *near = i0 + i;
            }
    }
    return best;
}

CLONES static void lane_range(const void *ctx, int64_t r0, int64_t r1) {
#if defined(__clang__)
#pragma clang fp contract(off)
#endif
    const lanes_t *p = (const lanes_t *)ctx;
    int64_t plane = p->batch * p->lanes;
    for (int64_t r = r0; r < r1; r++) { /* r = b * L + l */
        int64_t b = r / p->lanes, arg;
        float ex = p->ego[2 * b], ey = p->ego[2 * b + 1];
        const float *q = p->pts + r * p->points * 2;
        const uint8_t *pm = p->point_mask ? p->point_mask + r * p->points : NULL;
        int lane_ok = p->lane_mask ? p->lane_mask[r] != 0 : 1;
        p->d2[r] = nearest_point(q, pm, p->points, lane_ok, ex, ey, p->valid + r * p->points,
                                 &arg);
        p->arg[r] = arg;
        p->near[r] = p->points ? q[2 * arg] - ex : 0.0f;
        p->near[plane + r] = p->points ? q[2 * arg + 1] - ey : 0.0f;
    }
}
#if !defined(__clang__)
#pragma GCC pop_options
#endif

/*
 * The nearest valid point of every lane to its sample's ego: pts (B, L, P, 2); point_mask
 * (B, L, P) and lane_mask (B, L) uint8 0/1 or NULL; ego (B, 2); all contiguous. A point is
 * valid where its squared distance is finite and both masks hold. Outputs: valid
 * (B, L, P) uint8, d2 (B, L) the smallest squared distance (+inf if no valid point), arg
 * (B, L) its index (the first minimum; 0 if none), near (2, B, L) the offset point - ego
 * at arg. Returns 0.
 */
int pgs_lane_nearest(const float *pts, const uint8_t *point_mask, const uint8_t *lane_mask,
                     const float *ego, uint8_t *valid, float *d2, int64_t *arg, float *near,
                     int64_t batch, int64_t lanes, int64_t points, int32_t threads) {
    lanes_t p = {pts, ego, point_mask, lane_mask, d2, near, arg, valid, batch, lanes, points};
    parallel_for(lane_range, &p, batch * lanes, threads);
    return 0;
}

/* ------------------------------------------------------------------------ lane slots */

typedef struct {
    const float *pts, *ego, *cos_h, *sin_h, *half_w;
    const uint8_t *point_mask, *lane_mask, *candidate;
    int64_t *index;
    uint8_t *slot_valid, *slot_pmask;
    float *slot_d2, *slot_pts;
    int64_t batch, lanes, points;
} slots_t;

/* Point i of lane r (= b * L + l) is valid: finite squared distance, both masks hold. */
static inline int slot_point_ok(const slots_t *p, int64_t r, int64_t i, float ex, float ey,
                                float *d2) {
    const float *q = p->pts + (r * p->points + i) * 2;
    float rx = q[0] - ex, ry = q[1] - ey;
    *d2 = rx * rx + ry * ry;
    return is_finite(*d2) & (p->lane_mask ? p->lane_mask[r] != 0 : 1) &
           (p->point_mask ? p->point_mask[r * p->points + i] != 0 : 1);
}

/* Bit-equal to the reference's separate multiplies and adds (no contraction): the slot
 * thresholds and the nearest-lane choice between equally near lanes agree too. */
#if !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")
#endif
CLONES static void slots_range(const void *ctx, int64_t b0, int64_t b1) {
#if defined(__clang__)
#pragma clang fp contract(off)
#endif
    const slots_t *p = (const slots_t *)ctx;
    int64_t points = p->points;
    for (int64_t b = b0; b < b1; b++) {
        float ex = p->ego[2 * b], ey = p->ego[2 * b + 1];
        float hw = p->half_w[b], inner = hw * hw, outer_w = 3.0f * hw;
        float outer = outer_w * outer_w;
        float best[3] = {INFINITY, INFINITY, INFINITY};
        int64_t arg[3] = {0, 0, 0}, near = 0;
        int found[3] = {0, 0, 0};
        for (int64_t l = 0; l < p->lanes; l++) {
            int64_t r = b * p->lanes + l;
            if ((p->lane_mask && !p->lane_mask[r]) || (p->candidate && !p->candidate[r]))
                continue;
            float d2 = nearest_point(p->pts + r * points * 2,
                                     p->point_mask ? p->point_mask + r * points : NULL,
                                     points, 1, ex, ey, NULL, &near);
            if (!is_finite(d2)) continue;
            const float *q = p->pts + (r * points + near) * 2;
            float phi = (q[0] - ex) * p->sin_h[b] - (q[1] - ey) * p->cos_h[b];
            int slot = d2 <= inner ? 0 : (d2 <= outer ? (phi < 0.0f ? 1 : (phi > 0.0f ? 2 : -1)) : -1);
            if (slot >= 0 && d2 < best[slot]) {
                best[slot] = d2;
                arg[slot] = l;
                found[slot] = 1;
            }
        }
        for (int s = 0; s < 3; s++) {
            int64_t o = b * 3 + s, r = b * p->lanes + arg[s];
            p->index[o] = found[s] ? arg[s] : -1;
            p->slot_valid[o] = (uint8_t)found[s];
            p->slot_d2[o] = best[s];
            float *sp = p->slot_pts + o * points * 2;
            uint8_t *sm = p->slot_pmask + o * points;
            for (int64_t i = 0; i < points; i++) {
                float d;
                int ok = found[s] && slot_point_ok(p, r, i, ex, ey, &d);
                const float *q = p->pts + (r * points + i) * 2;
                sm[i] = (uint8_t)ok;
                sp[2 * i] = ok ? q[0] : 0.0f;
                sp[2 * i + 1] = ok ? q[1] : 0.0f;
            }
        }
    }
}
#if !defined(__clang__)
#pragma GCC pop_options
#endif

/*
 * The lane filter's CURRENT, LEFT and RIGHT slots (_reference.lane_slots, bit for bit):
 * pts (B, L, P, 2); point_mask (B, L, P), lane_mask and candidate (B, L) uint8 0/1 or
 * NULL; ego (B, 2); cos_h, sin_h, half_w (B,); all contiguous. Outputs index (B, 3) (-1:
 * empty), slot_valid (B, 3) uint8, slot_d2 (B, 3) (+inf: empty), slot_pts (B, 3, P, 2)
 * (zeros where not valid) and slot_pmask (B, 3, P) uint8. Returns 0.
 */
int pgs_lane_slots(const float *pts, const uint8_t *point_mask, const uint8_t *lane_mask,
                   const uint8_t *candidate, const float *ego, const float *cos_h,
                   const float *sin_h, const float *half_w, int64_t *index,
                   uint8_t *slot_valid, float *slot_d2, float *slot_pts, uint8_t *slot_pmask,
                   int64_t batch, int64_t lanes, int64_t points, int32_t threads) {
    slots_t p = {pts,   ego,        cos_h,   sin_h,    half_w,    point_mask,
                 lane_mask, candidate, index, slot_valid, slot_pmask, slot_d2,
                 slot_pts, batch,     lanes,   points};
    parallel_for(slots_range, &p, batch, threads);
    return 0;
}

/* ------------------------------------------------------------------ polyline nearest */

typedef struct {
    const float *query, *poly;
    const uint8_t *mask;
    float *dist2, *loc;
    int64_t rows, queries, points;
    int32_t segments;
} polyline_t;

/* Candidate c of a polyline (see pgs_polyline_nearest): its start and its vector. */
static inline int polyline_candidate(const polyline_t *p, const float *v, const uint8_t *m,
                                     int64_t c, float *sx, float *sy, float *ux, float *uy) {
    int64_t i = c, j = c; /* segment (i, j); a vertex is (i, i) */
    if (p->segments) {
        if (c < p->points - 1)
            j = c + 1;
        else
            i = j = c - (p->points - 1);
    }
    *sx = v[2 * i];
    *sy = v[2 * i + 1];
    *ux = p->segments ? v[2 * j] - *sx : 0.0f;
    *uy = p->segments ? v[2 * j + 1] - *sy : 0.0f;
    return m[i] && m[j];
}

/* The clamped projection parameter of r onto u (0 for vertex-only candidates). */
static inline float polyline_t_param(int segments, float rx, float ry, float ux, float uy) {
    if (!segments) return 0.0f;
    float len2 = ux * ux + uy * uy;
    len2 = len2 < 1e-12f ? 1e-12f : len2; /* torch.clamp: NaN stays NaN */
    float t = (rx * ux + ry * uy) / len2;
    t = t < 0.0f ? 0.0f : t;
    return t > 1.0f ? 1.0f : t;
}

/* No multiply-add contraction: bit-equal to the reference's separate multiplies and adds,
 * so the winner between equally near candidates agrees too. */
#if !defined(__clang__)
#pragma GCC push_options
#pragma GCC optimize("fp-contract=off")
#endif
CLONES static void polyline_range(const void *ctx, int64_t r0, int64_t r1) {
#if defined(__clang__)
#pragma clang fp contract(off)
#endif
    const polyline_t *p = (const polyline_t *)ctx;
    int64_t cands = p->segments ? (p->points ? 2 * p->points - 1 : 0) : p->points;
    for (int64_t r = r0; r < r1; r++) { /* r = n * Q + q */
        int64_t n = r / p->queries;
        const float *v = p->poly + n * p->points * 2, *q = p->query + 2 * r;
        const uint8_t *m = p->mask + n * p->points;
        float qx = q[0], qy = q[1], best = INFINITY, sx, sy, ux, uy;
        int64_t arg = 0;
        int found = 0;
        for (int64_t c = 0; c < cands; c++) {
            int ok = polyline_candidate(p, v, m, c, &sx, &sy, &ux, &uy);
            if (!ok) continue; /* +inf: never below best, as torch.where(valid, d2, inf) */
            found = 1;
            float rx = qx - sx, ry = qy - sy;
            float t = polyline_t_param(p->segments, rx, ry, ux, uy);
            float ex = rx - t * ux, ey = ry - t * uy, d2 = ex * ex + ey * ey;
            if (d2 != d2) { /* torch.min: the first NaN wins */
                best = d2;
                arg = c;
                break;
            }
            if (d2 < best) { /* the first minimum */
                best = d2;
                arg = c;
            }
        }
        p->dist2[r] = best;
        if (!found) {
            p->loc[2 * r] = qx;
            p->loc[2 * r + 1] = qy;
            continue;
        }
        polyline_candidate(p, v, m, arg, &sx, &sy, &ux, &uy);
        float t = polyline_t_param(p->segments, qx - sx, qy - sy, ux, uy);
        p->loc[2 * r] = sx + t * ux;
        p->loc[2 * r + 1] = sy + t * uy;
    }
}
#if !defined(__clang__)
#pragma GCC pop_options
#endif

/*
 * The nearest location on a masked polyline for every query point: query (N, Q, 2), poly
 * (N, P, 2), mask (N, P) uint8 0/1, all contiguous. segments != 0: the candidates are the
 * segments (i, i + 1) with both ends valid, then every valid vertex; else the valid
 * vertices. Outputs dist2 (N, Q), the squared distance (+inf where no candidate is valid),
 * and loc (N, Q, 2) (the query where none is): those of _reference.polyline_nearest, bit
 * for bit. Returns 0.
 */
int pgs_polyline_nearest(const float *query, const float *poly, const uint8_t *mask,
                         float *dist2, float *loc, int64_t rows, int64_t queries,
                         int64_t points, int32_t segments, int32_t threads) {
    polyline_t p = {query, poly, mask, dist2, loc, rows, queries, points, segments};
    parallel_for(polyline_range, &p, rows * queries, threads);
    return 0;
}

/* --------------------------------------------------------------------------- NTPS hinge */

typedef struct {
    const float *ax, *ay, *ex, *ey, *beta, *weight, *grad;
    const uint8_t *overlap;
    float *out, *g_ax, *g_ay, *g_ex, *g_ey, *g_w;
    int64_t steps, batch, modes, agents;
} hinge_t;

/* One pair's hinge term as _reference.ntps_hinge_sum computes it, operation for operation,
 * so that its NaN (and infinite) results land where the reference's do: the offset agent -
 * ego (the agent's non-finite coordinates taken as 0, as torch.nan_to_num(..., 0, 0, 0)),
 * its squared length d2, the length d (the losses' safe sqrt: sqrt where d2 > 0, else d2
 * itself, 0 or NaN), h = relu(beta - d) (NaN stays NaN) and the term, h where the boxes
 * overlap, else 0. */
static inline float hinge_term(float x, float y, float ex, float ey, float beta, int overlap,
                               float *dx, float *dy, float *d2, float *d, float *h) {
    *dx = pick(is_finite(x), x, 0.0f) - ex;
    *dy = pick(is_finite(y), y, 0.0f) - ey;
    *d2 = *dx * *dx + *dy * *dy;
    *d = pick(*d2 > 0.0f, sqrtf(*d2), *d2);
    float v = beta - *d;
    *h = pick(v < 0.0f, 0.0f, v);
    return pick(overlap, *h, 0.0f);
}

CLONES static void hinge_range(const void *ctx, int64_t b0, int64_t b1) {
    const hinge_t *p = (const hinge_t *)ctx;
    int64_t agents = p->agents, row = p->modes * agents, plane = p->batch * row;
    for (int64_t b = b0; b < b1; b++) {
        const float *beta = p->beta + b * agents;
        float acc = 0.0f;
        for (int64_t t = 0; t < p->steps; t++) {
            float ex = p->ex[t * p->batch + b], ey = p->ey[t * p->batch + b];
            for (int64_t m = 0; m < p->modes; m++) {
                int64_t base = t * plane + b * row + m * agents;
                const float *x = p->ax + base, *y = p->ay + base, *w = p->weight + b * row + m * agents;
                const uint8_t *o = p->overlap + base;
#pragma omp simd reduction(+ : acc)
                for (int64_t a = 0; a < agents; a++) {
                    float dx, dy, d2, d, h;
                    float term = hinge_term(x[a], y[a], ex, ey, beta[a], o[a], &dx, &dy, &d2, &d, &h);
                    acc += term * w[a]; /* every pair: 0 * a non-finite weight is NaN there too */
                }
            }
        }
        p->out[b] = acc;
    }
}

/*
 * NTPS's hinge sums (paper Eq. 15): out[b] = sum over (t, m, a) of weight[b, m, a] times
 * max(0, beta[b, a] - |agent - ego|) where the boxes overlap and 0 elsewhere, the agent's
 * non-finite coordinates taken as 0 (see hinge_term: NaN where the reference has it). ax,
 * ay, overlap (T, B, M, A); ex, ey (T, B); beta (B, A); weight (B, M, A); out (B,). All
 * contiguous. Returns 0.
 */
int pgs_ntps_hinge(const float *ax, const float *ay, const float *ex, const float *ey,
                   const uint8_t *overlap, const float *beta, const float *weight, float *out,
                   int64_t steps, int64_t batch, int64_t modes, int64_t agents, int32_t threads) {
    hinge_t p = {ax,   ay,   ex,   ey,   beta,  weight, NULL,  overlap, out,
                 NULL, NULL, NULL, NULL, NULL,  steps,  batch, modes,   agents};
    parallel_for(hinge_range, &p, batch, threads);
    return 0;
}

CLONES static void hinge_grad_range(const void *ctx, int64_t b0, int64_t b1) {
    const hinge_t *p = (const hinge_t *)ctx;
    int64_t agents = p->agents, row = p->modes * agents, plane = p->batch * row;
    for (int64_t b = b0; b < b1; b++) {
        const float *beta = p->beta + b * agents;
        float g = p->grad[b], *g_w = p->g_w + b * row;
        for (int64_t j = 0; j < row; j++) g_w[j] = 0.0f;
        for (int64_t t = 0; t < p->steps; t++) {
            float ex = p->ex[t * p->batch + b], ey = p->ey[t * p->batch + b];
            float sx = 0.0f, sy = 0.0f;
            for (int64_t m = 0; m < p->modes; m++) {
                int64_t base = t * plane + b * row + m * agents;
                const float *x = p->ax + base, *y = p->ay + base, *w = p->weight + b * row + m * agents;
                const uint8_t *o = p->overlap + base;
                float *gx = p->g_ax + base, *gy = p->g_ay + base, *gw = g_w + m * agents;
#pragma omp simd reduction(+ : sx, sy)
                for (int64_t a = 0; a < agents; a++) {
                    float dx, dy, d2, d, h;
                    float term = hinge_term(x[a], y[a], ex, ey, beta[a], o[a], &dx, &dy, &d2, &d, &h);
                    /* Back through the reference's graph, each node's rule as torch's autograd
                     * has it: relu passes the gradient where its result is not <= 0 (NaN
                     * included), safe sqrt's gradient is g / (2 d) where d2 > 0 and g itself
                     * else, nan_to_num's is g * isfinite(x) (NaN * 0 is NaN). */
                    float g_h = pick(o[a], g * w[a], 0.0f);
                    float g_d = -pick(h <= 0.0f, 0.0f, g_h);
                    float g_d2 = pick(d2 > 0.0f, g_d / (2.0f * d), g_d);
                    float g_dx = g_d2 * dx + g_d2 * dx, g_dy = g_d2 * dy + g_d2 * dy;
                    gx[a] = g_dx * (is_finite(x[a]) ? 1.0f : 0.0f);
                    gy[a] = g_dy * (is_finite(y[a]) ? 1.0f : 0.0f);
                    sx += -g_dx;
                    sy += -g_dy;
                    gw[a] += g * term;
                }
            }
            p->g_ex[t * p->batch + b] = sx;
            p->g_ey[t * p->batch + b] = sy;
        }
    }
}

/*
 * Gradients of sum_b grad[b] * out[b] of pgs_ntps_hinge with respect to ax, ay (T, B, M, A),
 * ex, ey (T, B) and weight (B, M, A) (beta and the mask carry none), as torch's autograd of
 * _reference.ntps_hinge_sum gives them (see hinge_grad_range: NaN where it has NaN; the
 * hinge's and the distance's subgradients at 0 are 0). Returns 0.
 */
int pgs_ntps_hinge_grad(const float *ax, const float *ay, const float *ex, const float *ey,
                        const uint8_t *overlap, const float *beta, const float *weight,
                        const float *grad, float *g_ax, float *g_ay, float *g_ex, float *g_ey,
                        float *g_w, int64_t steps, int64_t batch, int64_t modes, int64_t agents,
                        int32_t threads) {
    hinge_t p = {ax,   ay,   ex,   ey,   beta, weight, grad,  overlap, NULL,
                 g_ax, g_ay, g_ex, g_ey, g_w,  steps,  batch, modes,   agents};
    parallel_for(hinge_grad_range, &p, batch, threads);
    return 0;
}

/* --------------------------------------------------------------------------- trajectory sets */

/*
 * First collision of N candidate ego trajectories against A agent forecasts (the
 * reduction of box_overlap(ego[:, :, None], agents[:, None]) over agents and steps).
 *
 * Per-box work is done once per box: the agents' axes, half-diagonals and validity go into
 * a table (B, T, SCORE_FIELDS, A padded to SCORE_LANES), time-major, before the threads
 * start; each candidate's axes are computed in tiles of TILE boxes. A step is skipped when
 * the bounding circles of the candidate's box and of every valid agent are apart. The
 * circle radii are enlarged by SCORE_MARGIN (relative) and SCORE_ABS, far beyond the
 * rounding of the radii, of the centre distance and of the separation (a few ulp): two
 * rectangles whose centres are d apart have a gap of at least (d - r_a - r_b) / sqrt(2)
 * on one of their four axes, so a skipped step is one where box_sep_dirs certainly finds
 * every gap > 0. Comparisons with NaN never skip. The steps that are not skipped run
 * box_sep_dirs on every agent with the operands of box_pairs_range (box a = ego, b =
 * agent, offset = agent - ego, the same tile_axes), so the answers are those of
 * pgs_box_pairs bit for bit, in every target_clones variant. The steps of a candidate run
 * in order and stop at the first collision.
 */
#include <stdlib.h>

#define SCORE_MARGIN (1.0f + 0x1p-10f)
#define SCORE_ABS 1e-15f
#define SCORE_LANES 16

/* Table fields; SC_NX is x for the circle test, +inf where the agent is invalid (or
 * padding), so that test needs no mask. */
enum { SC_X, SC_Y, SC_L, SC_W, SC_C, SC_S, SC_R, SC_OK, SC_NX, SCORE_FIELDS };

typedef struct {
    const float *ego, *agents;
    const uint8_t *ego_mask, *agent_mask;
    float *table; /* (B, T, SCORE_FIELDS, a_pad) */
    int64_t *step, *agent;
    uint8_t *out; /* pgs_box_outer's mask */
    int64_t batch, num, agents_n, a_pad, steps;
    /* strides in floats (boxes) or bytes (masks): batch, candidate / agent, step */
    int64_t ego_bs, ego_ns, ego_ts, agents_bs, agents_ns, agents_ts, ego_mask_bs, agent_mask_bs;
} score_t;

/* Half-diagonal of a box, enlarged by the rejection's relative margin. */
static inline float score_radius(float l, float w) {
    return 0.5f * sqrtf(l * l + w * w) * SCORE_MARGIN;
}

/* Table rows r = b * T + t: the agents' fields at step t of batch b. */
CLONES static void score_table(const score_t *p, int64_t r0, int64_t r1) {
    int64_t steps = p->steps, a_pad = p->a_pad;
    for (int64_t r = r0; r < r1; r++) {
        int64_t b = r / steps, t = r % steps;
        float *row = p->table + r * SCORE_FIELDS * a_pad;
        const float *base = p->agents + b * p->agents_bs;
        const uint8_t *mask = p->agent_mask ? p->agent_mask + b * p->agent_mask_bs : NULL;
        for (int64_t a0 = 0; a0 < a_pad; a0 += TILE) {
            float h[TILE], c[TILE], s[TILE];
            for (int k = 0; k < TILE; k++) {
                int64_t a = a0 + k;
                h[k] = 0.0f;
                if (a >= a_pad) continue;
                if (a < p->agents_n) {
                    const float *box = base + a * p->agents_ns + t * p->agents_ts;
                    h[k] = box[4];
                    row[SC_X * a_pad + a] = box[0];
                    row[SC_Y * a_pad + a] = box[1];
                    row[SC_L * a_pad + a] = box[2];
                    row[SC_W * a_pad + a] = box[3];
                    row[SC_R * a_pad + a] = score_radius(box[2], box[3]);
                    int ok = !mask || mask[a * steps + t];
                    row[SC_OK * a_pad + a] = ok ? 1.0f : 0.0f;
                    row[SC_NX * a_pad + a] = ok ? box[0] : __builtin_inff();
                } else { /* padding: never valid */
                    for (int f = 0; f < SCORE_FIELDS; f++) row[f * a_pad + a] = 0.0f;
                    row[SC_NX * a_pad + a] = __builtin_inff();
                }
            }
            tile_axes(h, c, s);
            for (int k = 0; k < TILE && a0 + k < a_pad; k++) {
                row[SC_C * a_pad + a0 + k] = c[k];
                row[SC_S * a_pad + a0 + k] = s[k];
            }
        }
    }
}

/* First colliding step in [t0, t0 + nt) of the candidate with boxes e (T x 5 floats) and
 * step mask em (or NULL) in batch b; ca, sa: the axes of those nt steps. -1 if none. */
static inline int64_t score_steps(const score_t *p, int64_t b, const float *e,
                                  const uint8_t *em, int64_t t0, int64_t nt, const float *ca,
                                  const float *sa, const float *radius, int64_t *who) {
    int64_t a_pad = p->a_pad;
    for (int64_t j = 0; j < nt; j++) {
        int64_t t = t0 + j;
        if (em && !em[t]) continue;
        const float *box = e + t * p->ego_ts;
        float ex = box[0], ey = box[1], el = box[2], ew = box[3], ec = ca[j], es = sa[j];
        float er = radius[j];
        const float *row = p->table + (b * p->steps + t) * SCORE_FIELDS * a_pad;
        const float *ax = row + SC_X * a_pad, *ay = row + SC_Y * a_pad;
        const float *al = row + SC_L * a_pad, *aw = row + SC_W * a_pad;
        const float *ac = row + SC_C * a_pad, *as = row + SC_S * a_pad;
        const float *ar = row + SC_R * a_pad, *ok = row + SC_OK * a_pad;
        const float *nx = row + SC_NX * a_pad;
        int any = 0;
#pragma omp simd reduction(| : any)
        for (int64_t k = 0; k < a_pad; k++) {
            float dx = nx[k] - ex, dy = ay[k] - ey, r = ar[k] + er;
            any |= !(dx * dx + dy * dy > r * r);
        }
        if (!any) continue; /* most steps: no agent near */
        for (int64_t k0 = 0; k0 < a_pad; k0 += TILE) {
            int count = a_pad - k0 < TILE ? (int)(a_pad - k0) : TILE;
            uint8_t near[TILE] = {0};
#pragma omp simd
            for (int k = 0; k < count; k++) {
                float dx = nx[k0 + k] - ex, dy = ay[k0 + k] - ey, r = ar[k0 + k] + er;
                near[k] = !(dx * dx + dy * dy > r * r);
            }
            /* The near agents in index order (count is a multiple of 8): the separating-axis
             * test of each, the first overlap is the lowest colliding agent. */
            for (int w = 0; w < count; w += 8) {
                uint64_t word;
                memcpy(&word, near + w, sizeof word);
                while (word) {
                    int k = w + __builtin_ctzll(word) / 8;
                    word &= word - 1; /* each flag is one bit, the lowest of its byte */
                    int64_t a = k0 + k;
                    float sep = box_sep_dirs(ax[a] - ex, ay[a] - ey, el, ew, ec, es, al[a], aw[a],
                                             ac[a], as[a]);
                    if (ok[a] != 0.0f && sep <= 0.0f) {
                        *who = a;
                        return t;
                    }
                }
            }
        }
    }
    return -1;
}

CLONES static void score_range(const void *ctx, int64_t i0, int64_t i1) {
    const score_t *p = (const score_t *)ctx;
    int64_t steps = p->steps, num = p->num;
    float h[TILE], c[TILE], s[TILE], len[TILE], wid[TILE], rad[TILE];
    for (int64_t i = i0; i < i1;) {
        /* Candidates per tile of axes (1 when a candidate has more steps than a tile). */
        int64_t m = steps <= TILE ? TILE / steps : 1;
        if (m > i1 - i) m = i1 - i;
        for (int64_t t0 = 0; t0 < steps; t0 += TILE) {
            int64_t nt = steps - t0 < TILE ? steps - t0 : TILE;
            int64_t todo = 0; /* candidates of this tile still without a collision */
            int k = 0;
            for (int64_t j = 0; j < m; j++) {
                int64_t n = i + j;
                if (t0 > 0 && p->step[n] >= 0) continue;
                todo++;
                const float *e = p->ego + (n / num) * p->ego_bs + (n % num) * p->ego_ns;
                for (int64_t u = 0; u < nt; u++, k++) {
                    const float *box = e + (t0 + u) * p->ego_ts;
                    len[k] = box[2];
                    wid[k] = box[3];
                    h[k] = box[4];
                }
            }
            if (!todo) break;
            for (int u = k; u < TILE; u++) h[u] = len[u] = wid[u] = 0.0f;
            tile_axes(h, c, s);
#pragma omp simd
            for (int u = 0; u < TILE; u++) rad[u] = score_radius(len[u], wid[u]) + SCORE_ABS;
            k = 0;
            for (int64_t j = 0; j < m; j++) {
                int64_t n = i + j, b = n / num, who = -1;
                if (t0 > 0 && p->step[n] >= 0) continue;
                const float *e = p->ego + b * p->ego_bs + (n % num) * p->ego_ns;
                const uint8_t *em =
                    p->ego_mask ? p->ego_mask + b * p->ego_mask_bs + (n % num) * steps : NULL;
                int64_t st = score_steps(p, b, e, em, t0, nt, c + k, s + k, rad + k, &who);
                k += (int)nt;
                p->step[n] = st;
                p->agent[n] = who;
            }
        }
        i += m;
    }
}

/*
 * First collision of each candidate: ego (B, N, T, 5) and agents (B, A, T, 5) boxes, each
 * batch's (N, T, 5) / (A, T, 5) block contiguous, ego_bs / agents_bs floats apart (0: the
 * same block for every batch); ego_mask (B, N, T) and agent_mask (B, A, T) uint8 0/1 (or
 * NULL: all valid), blocks likewise ego_mask_bs / agent_mask_bs bytes apart. Out: step and
 * agent (B, N) int64: the first step where any valid agent's box overlaps the valid
 * candidate box (box_overlap: touching overlaps, NaN does not) and the lowest such agent,
 * -1 for both if none. Returns 0, or -2 if the agent table could not be allocated.
 */
int pgs_first_collision(const float *ego, const float *agents, const uint8_t *ego_mask,
                        const uint8_t *agent_mask, int64_t *step, int64_t *agent,
                        int64_t batch, int64_t num, int64_t agents_n, int64_t steps,
                        int64_t ego_bs, int64_t agents_bs, int64_t ego_mask_bs,
                        int64_t agent_mask_bs, int32_t threads) {
    int64_t total = batch * num;
    if (steps == 0 || agents_n == 0) {
        for (int64_t i = 0; i < total; i++) step[i] = agent[i] = -1;
        return 0;
    }
    if (total == 0) return 0;
    int64_t a_pad = (agents_n + SCORE_LANES - 1) / SCORE_LANES * SCORE_LANES;
    float *table = (float *)malloc((size_t)(batch * steps * SCORE_FIELDS * a_pad) * sizeof(float));
    if (!table) return -2;
    score_t p = {ego,       agents,     ego_mask,      agent_mask, table,       step,
                 agent,     NULL,       batch,         num,        agents_n,    a_pad,
                 steps,     ego_bs,     steps * 5,     5,          agents_bs,   steps * 5,
                 5,         ego_mask_bs, agent_mask_bs};
    score_table(&p, 0, batch * steps);
    parallel_for(score_range, &p, total, threads);
    free(table);
    return 0;
}

/* Rows r = b * num + n of pgs_box_outer: the overlap of box (b, n, t) of a with every box
 * (b, q, t) of b, each step t, into out[r][q][t] (zeroed first; the circle test skips the
 * steps where no box of b is near). */
CLONES static void outer_range(const void *ctx, int64_t i0, int64_t i1) {
    const score_t *p = (const score_t *)ctx;
    int64_t steps = p->steps, num = p->num, cols = p->agents_n, a_pad = p->a_pad;
    float h[TILE], c[TILE], s[TILE], len[TILE], wid[TILE], rad[TILE];
    for (int64_t i = i0; i < i1;) {
        int64_t m = steps <= TILE ? TILE / steps : 1;
        if (m > i1 - i) m = i1 - i;
        memset(p->out + i * cols * steps, 0, (size_t)(m * cols * steps));
        for (int64_t t0 = 0; t0 < steps; t0 += TILE) {
            int64_t nt = steps - t0 < TILE ? steps - t0 : TILE;
            int k = 0;
            for (int64_t j = 0; j < m; j++) {
                const float *e = p->ego + ((i + j) / num) * p->ego_bs + ((i + j) % num) * p->ego_ns;
                for (int64_t u = 0; u < nt; u++, k++) {
                    const float *box = e + (t0 + u) * p->ego_ts;
                    len[k] = box[2];
                    wid[k] = box[3];
                    h[k] = box[4];
                }
            }
            for (int u = k; u < TILE; u++) h[u] = len[u] = wid[u] = 0.0f;
            tile_axes(h, c, s);
#pragma omp simd
            for (int u = 0; u < TILE; u++) rad[u] = score_radius(len[u], wid[u]) + SCORE_ABS;
            k = 0;
            for (int64_t j = 0; j < m; j++) {
                int64_t n = i + j, b = n / num;
                const float *e = p->ego + b * p->ego_bs + (n % num) * p->ego_ns;
                uint8_t *o = p->out + n * cols * steps;
                for (int64_t u = 0; u < nt; u++, k++) {
                    int64_t t = t0 + u;
                    const float *box = e + t * p->ego_ts;
                    float ex = box[0], ey = box[1], el = box[2], ew = box[3], ec = c[k], es = s[k];
                    float er = rad[k];
                    const float *row = p->table + (b * steps + t) * SCORE_FIELDS * a_pad;
                    const float *ax = row + SC_X * a_pad, *ay = row + SC_Y * a_pad;
                    const float *al = row + SC_L * a_pad, *aw = row + SC_W * a_pad;
                    const float *ac = row + SC_C * a_pad, *as = row + SC_S * a_pad;
                    const float *ar = row + SC_R * a_pad, *nx = row + SC_NX * a_pad;
                    int any = 0;
#pragma omp simd reduction(| : any)
                    for (int64_t q = 0; q < a_pad; q++) {
                        float dx = nx[q] - ex, dy = ay[q] - ey, r = ar[q] + er;
                        any |= !(dx * dx + dy * dy > r * r);
                    }
                    if (!any) continue;
                    for (int64_t q0 = 0; q0 < a_pad; q0 += TILE) {
                        int count = a_pad - q0 < TILE ? (int)(a_pad - q0) : TILE;
                        uint8_t near[TILE] = {0};
#pragma omp simd
                        for (int q = 0; q < count; q++) {
                            float dx = nx[q0 + q] - ex, dy = ay[q0 + q] - ey;
                            float r = ar[q0 + q] + er;
                            near[q] = !(dx * dx + dy * dy > r * r);
                        }
                        for (int w = 0; w < count; w += 8) { /* the near columns only */
                            uint64_t word;
                            memcpy(&word, near + w, sizeof word);
                            while (word) {
                                int64_t a = q0 + w + __builtin_ctzll(word) / 8;
                                word &= word - 1;
                                if (a >= cols) break; /* padding */
                                float sep = box_sep_dirs(ax[a] - ex, ay[a] - ey, el, ew, ec, es,
                                                         al[a], aw[a], ac[a], as[a]);
                                o[a * steps + t] = sep <= 0.0f;
                            }
                        }
                    }
                }
            }
        }
        i += m;
    }
}

/*
 * Overlap masks of an outer product of boxes, as pgs_box_pairs(mask = 1) on the grid
 * (B, P, Q, R) where a does not depend on q and b does not depend on p (the broadcast
 * box_overlap(a[:, None], b[None]) of trajectory sets): a box (b, p, r) at a + b * sa_b +
 * p * sa_p + r * sa_r, b's box (b, q, r) at b + b * sb_b + q * sb_q + r * sb_r (floats),
 * out (B, P, Q, R) uint8 0/1, contiguous. The boxes of b get their table once (as the
 * agents of pgs_first_collision), each box of a its axes once, and the bounding-circle
 * test skips the steps (p, r) with no near box of b; the pair test is box_pairs_range's.
 * Returns 0, or -2 if the table could not be allocated.
 */
int pgs_box_outer(const float *a, const float *b, uint8_t *out, int64_t batch, int64_t rows,
                  int64_t cols, int64_t steps, int64_t sa_b, int64_t sa_p, int64_t sa_r,
                  int64_t sb_b, int64_t sb_q, int64_t sb_r, int32_t threads) {
    int64_t total = batch * rows;
    if (total == 0 || cols == 0 || steps == 0) return 0;
    int64_t a_pad = (cols + SCORE_LANES - 1) / SCORE_LANES * SCORE_LANES;
    float *table = (float *)malloc((size_t)(batch * steps * SCORE_FIELDS * a_pad) * sizeof(float));
    if (!table) return -2;
    score_t p = {a,    b,     NULL,  NULL, table, NULL, NULL, out,  batch, rows, cols, a_pad,
                 steps, sa_b, sa_p, sa_r, sb_b,  sb_q, sb_r, 0,    0};
    score_table(&p, 0, batch * steps);
    parallel_for(outer_range, &p, total, threads);
    free(table);
    return 0;
}

/* --------------------------------------------------------------------------- polygons */

#define MAX_VERTS 16

typedef struct {
    const float *a, *b;
    float *out;
    int64_t n, na, nb;
    int32_t ndim, mask;
    const int64_t *shape, *sa, *sb;
} polys_t;

/* Vertices of `count` polygons (nv vertices, 2 nv contiguous floats each) from flat grid
 * index i on, as x[v][t], y[v][t]; zeros after them. Returns 1 if all are finite. */
HOT int gather_polys(const float *p, int64_t i, int64_t count, int32_t ndim,
                        const int64_t *shape, const int64_t *stride, int64_t nv,
                        float x[MAX_VERTS][TILE], float y[MAX_VERTS][TILE]) {
    cursor_t c;
    int finite = 1;
    cursor_start(&c, i, ndim, shape, stride);
    for (int64_t t = 0; t < count; t++) {
        for (int64_t v = 0; v < nv; v++) {
            x[v][t] = p[c.offset + 2 * v];
            y[v][t] = p[c.offset + 2 * v + 1];
            finite &= is_finite(x[v][t]) & is_finite(y[v][t]);
        }
        cursor_next(&c, ndim, shape, stride);
    }
    for (int64_t v = 0; v < nv; v++)
        for (int64_t t = count; t < TILE; t++) x[v][t] = y[v][t] = 0.0f;
    return finite;
}

/* Mean, unit edge normals (valid: squared length > tiny) and degeneracy (zero area) of a
 * tile's polygons, from their own vertices only (as sat._poly_sep_core). */
HOT void poly_frame(int64_t nv, float x[MAX_VERTS][TILE], float y[MAX_VERTS][TILE],
                              float mx[TILE], float my[TILE], float nx[MAX_VERTS][TILE],
                              float ny[MAX_VERTS][TILE], uint8_t ok[MAX_VERTS][TILE],
                              uint8_t degenerate[TILE]) {
    const float tiny = 1.17549435e-38f, tol = 64.0f * 1.1920929e-7f;
    float inv_n = 1.0f / (float)nv;
#pragma omp simd
    for (int t = 0; t < TILE; t++) {
        float sx = 0.0f, sy = 0.0f;
        for (int64_t v = 0; v < nv; v++) {
            sx += x[v][t];
            sy += y[v][t];
        }
        mx[t] = sx * inv_n;
        my[t] = sy * inv_n;
    }
    float area[TILE], perim[TILE];
    for (int t = 0; t < TILE; t++) area[t] = perim[t] = 0.0f;
    for (int64_t v = 0; v < nv; v++) {
        int64_t w = v + 1 == nv ? 0 : v + 1;
#pragma omp simd
        for (int t = 0; t < TILE; t++) {
            float ex = x[w][t] - x[v][t], ey = y[w][t] - y[v][t];
            float len2 = ex * ex + ey * ey;
            float inv = 1.0f / sqrtf(len2 > tiny ? len2 : tiny);
            nx[v][t] = ey * inv;
            ny[v][t] = -ex * inv;
            ok[v][t] = len2 > tiny;
            float xv = x[v][t] - mx[t], yv = y[v][t] - my[t];
            float xw = x[w][t] - mx[t], yw = y[w][t] - my[t];
            area[t] += xv * yw - xw * yv;
            float px = xw - xv, py = yw - yv;
            perim[t] += sqrtf(px * px + py * py);
        }
    }
    for (int t = 0; t < TILE; t++)
        degenerate[t] = __builtin_fabsf(area[t]) <= tol * perim[t] * perim[t];
}

/* The largest gap of a tile's pairs over one axis per pair (ux, uy), vertices centred on
 * a's mean (ox, oy); where `valid` is 0 the axis is skipped. */
HOT void poly_axis(int64_t na, int64_t nb, float ax[MAX_VERTS][TILE],
                             float ay[MAX_VERTS][TILE], float bx[MAX_VERTS][TILE],
                             float by[MAX_VERTS][TILE], const float *ox, const float *oy,
                             const float *ux, const float *uy, const uint8_t *valid,
                             float *sep) {
    /* Vertex loops outside, pair loops inside: each inner loop vectorises over the tile. */
    float lo_a[TILE], hi_a[TILE], lo_b[TILE], hi_b[TILE];
    for (int t = 0; t < TILE; t++) {
        lo_a[t] = lo_b[t] = INFINITY;
        hi_a[t] = hi_b[t] = -INFINITY;
    }
    for (int64_t v = 0; v < na; v++) {
#pragma omp simd
        for (int t = 0; t < TILE; t++) {
            float q = ux[t] * (ax[v][t] - ox[t]) + uy[t] * (ay[v][t] - oy[t]);
            lo_a[t] = q < lo_a[t] ? q : lo_a[t];
            hi_a[t] = q > hi_a[t] ? q : hi_a[t];
        }
    }
    for (int64_t v = 0; v < nb; v++) {
#pragma omp simd
        for (int t = 0; t < TILE; t++) {
            float q = ux[t] * (bx[v][t] - ox[t]) + uy[t] * (by[v][t] - oy[t]);
            lo_b[t] = q < lo_b[t] ? q : lo_b[t];
            hi_b[t] = q > hi_b[t] ? q : hi_b[t];
        }
    }
#pragma omp simd
    for (int t = 0; t < TILE; t++) {
        float g1 = lo_b[t] - hi_a[t], g2 = lo_a[t] - hi_b[t], gap = g1 > g2 ? g1 : g2;
        sep[t] = valid[t] && gap > sep[t] ? gap : sep[t];
    }
}

CLONES static void poly_range(const void *ctx, int64_t q0, int64_t q1) {
    const polys_t *p = (const polys_t *)ctx;
    const float tiny = 1.17549435e-38f;
    for (int64_t q = q0; q < q1; q++) {
        float ax[MAX_VERTS][TILE], ay[MAX_VERTS][TILE], bx[MAX_VERTS][TILE], by[MAX_VERTS][TILE];
        float anx[MAX_VERTS][TILE], any_[MAX_VERTS][TILE], bnx[MAX_VERTS][TILE],
            bny[MAX_VERTS][TILE];
        uint8_t aok[MAX_VERTS][TILE], bok[MAX_VERTS][TILE], adeg[TILE], bdeg[TILE], vd[TILE];
        float amx[TILE], amy[TILE], bmx[TILE], bmy[TILE], ux[TILE], uy[TILE], sep[TILE];
        int64_t i = q * TILE;
        int64_t count = p->n - i < TILE ? p->n - i : TILE;
        int finite = gather_polys(p->a, i, count, p->ndim, p->shape, p->sa, p->na, ax, ay);
        finite &= gather_polys(p->b, i, count, p->ndim, p->shape, p->sb, p->nb, bx, by);
        poly_frame(p->na, ax, ay, amx, amy, anx, any_, aok, adeg);
        poly_frame(p->nb, bx, by, bmx, bmy, bnx, bny, bok, bdeg);
        for (int t = 0; t < TILE; t++) {
            float dx = bmx[t] - amx[t], dy = bmy[t] - amy[t], d2 = dx * dx + dy * dy;
            float inv = 1.0f / sqrtf(d2 > tiny ? d2 : tiny);
            ux[t] = dx * inv;
            uy[t] = dy * inv;
            vd[t] = (adeg[t] | bdeg[t]) & (d2 > tiny);
            sep[t] = -INFINITY;
        }
        for (int64_t v = 0; v < p->na; v++)
            poly_axis(p->na, p->nb, ax, ay, bx, by, amx, amy, anx[v], any_[v], aok[v], sep);
        for (int64_t v = 0; v < p->nb; v++)
            poly_axis(p->na, p->nb, ax, ay, bx, by, amx, amy, bnx[v], bny[v], bok[v], sep);
        poly_axis(p->na, p->nb, ax, ay, bx, by, amx, amy, ux, uy, vd, sep);
        for (int t = 0; t < TILE; t++) { /* no axis at all: coincident points, which touch */
            sep[t] = sep[t] == -INFINITY ? 0.0f : sep[t];
            if (!finite) sep[t] = __builtin_nanf(""); /* the caller recomputes these tiles */
        }
        if (p->mask) {
            uint8_t *o = (uint8_t *)p->out + i;
            for (int64_t t = 0; t < count; t++) o[t] = sep[t] <= 0.0f ? 1 : (sep[t] != sep[t] ? 2 : 0);
        } else {
            memcpy((float *)p->out + i, sep, (size_t)count * sizeof(float));
        }
    }
}

/*
 * Signed SAT separations (mask = 0: float out) or overlap masks (mask = 1: uint8 out, 1
 * overlapping, 0 apart, 2 not computed) of a grid of convex-polygon pairs, as
 * sat._poly_sep_core: polygon a has na vertices (2 na contiguous floats) at a + sum_d i_d
 * sa[d], b likewise. A tile of TILE pairs with any non-finite coordinate is written as NaN
 * (mask: 2) for the caller to recompute. Returns 0, or -1 for more than MAX_VERTS
 * vertices or a bad ndim.
 */
int pgs_poly_pairs(const float *a, const float *b, void *out, int64_t na, int64_t nb,
                   int32_t ndim, const int64_t *shape, const int64_t *sa, const int64_t *sb,
                   int32_t mask, int32_t threads) {
    if (ndim < 1 || ndim > MAX_DIMS || na < 1 || nb < 1 || na > MAX_VERTS || nb > MAX_VERTS)
        return -1;
    int64_t n = 1;
    for (int32_t d = 0; d < ndim; d++) n *= shape[d];
    polys_t p = {a, b, out, n, na, nb, ndim, mask, shape, sa, sb};
    parallel_for(poly_range, &p, (n + TILE - 1) / TILE, threads);
    return 0;
}
