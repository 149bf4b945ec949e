/*
 * Box kernels of the CPU fast path of pgs_supervision.sat (float32).
 *
 * Built at first use by pgs_supervision._native with the system C compiler and loaded
 * with ctypes; no Python or torch headers. The arithmetic is that of the reference
 * (sat._box_sep_dirs, with sat._box_axis for cos/sin): keep the two equal.
 *
 * Layout: boxes are (x, y, length, width, heading), 5 contiguous floats. A call covers
 * a grid of pairs of `ndim` (<= MAX_DIMS) dims `shape`; the box of operand a at grid index
 * (i_0, ..., i_{ndim-1}) starts at a + sum_d i_d * sa[d] (strides in floats; 0 for a
 * broadcast dim), likewise b. Output: one value per grid index, row-major.
 *
 * Per tile of TILE pairs the boxes are transposed into field-major rows on the stack
 * (in registers, 16 boxes at a time, where the compiler has 16-float vector shuffles;
 * element by element otherwise), then one vectorised loop computes the separations of
 * the tile, so memory streams while the arithmetic runs. Tiles are split over
 * `threads` OpenMP threads.
 */
#include <stdint.h>
#include <string.h>

#define TILE 64

/* Cody-Waite split of pi / 2 and the Cephes sinf/cosf coefficients (as sat._box_axis). */
#define PIO2_A 1.5703125f
#define PIO2_B 4.837512969970703125e-4f
#define PIO2_C 7.54978995489188216e-8f
#define SIN_0 -1.6666654611e-1f
#define SIN_1 8.3321608736e-3f
#define SIN_2 -1.9515295891e-4f
#define COS_0 4.166664568298827e-2f
#define COS_1 -1.388731625493765e-3f
#define COS_2 2.443315711809948e-5f
#define TWO_OVER_PI 0.636619772367581343f

/* (cos h, sin h) up to a common sign: quarter turns k = rint(2 h / pi), odd k swaps. */
static inline void box_axis(float h, float *c, float *s) {
    float k = __builtin_rintf(h * TWO_OVER_PI);
    float r = h - k * PIO2_A - k * PIO2_B - k * PIO2_C;
    float r2 = r * r;
    float sin_r = r + r * r2 * (SIN_0 + r2 * (SIN_1 + r2 * SIN_2));
    float cos_r = 1.0f - 0.5f * r2 + r2 * r2 * (COS_0 + r2 * (COS_1 + r2 * COS_2));
    float half = 0.5f * k;
    int odd = __builtin_rintf(half) != half; /* k - 2 floor(k / 2) != 0, NaN included */
    *c = odd ? -sin_r : cos_r;
    *s = odd ? cos_r : sin_r;
}

/* Separation of box a (centre offset dx, dy to b; unit axis ca, sa) and box b, over the
 * four box axes (NaN if any gap is NaN); as sat._box_sep_dirs. */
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

/* Signed separation of two (x, y, length, width, heading) boxes. */
static inline float box_sep(float xa, float ya, float la, float wa, float ha, float xb,
                            float yb, float lb, float wb, float hb) {
    float ca, sa, cb, sb;
    box_axis(ha, &ca, &sa);
    box_axis(hb, &cb, &sb);
    return box_sep_dirs(xb - xa, yb - ya, la, wa, ca, sa, lb, wb, cb, sb);
}

typedef float rows_t[5][TILE];

#define MAX_DIMS 8

/* Rows of the `count` boxes from flat grid index i on, zeros after them. */
static void gather(const float *p, int64_t i, int64_t count, int32_t ndim,
                   const int64_t *shape, const int64_t *stride, rows_t rows) {
    int64_t index[MAX_DIMS];
    int64_t offset = 0;
    for (int32_t d = ndim - 1; d >= 0; d--) {
        index[d] = i % shape[d];
        i /= shape[d];
        offset += index[d] * stride[d];
    }
    for (int64_t t = 0; t < count; t++) {
        for (int f = 0; f < 5; f++) rows[f][t] = p[offset + f];
        for (int32_t d = ndim - 1; d >= 0; d--) { /* next index, odometer order */
            offset += stride[d];
            if (++index[d] < shape[d]) break;
            offset -= index[d] * stride[d];
            index[d] = 0;
        }
    }
    for (int f = 0; f < 5; f++)
        for (int64_t t = count; t < TILE; t++) rows[f][t] = 0.0f;
}

#if defined(__AVX512F__) && (defined(__clang__) || __GNUC__ >= 12)
#define VECTOR_TRANSPOSE 1
typedef float v16 __attribute__((vector_size(64)));

static inline v16 load16(const float *p) {
    v16 v;
    memcpy(&v, p, sizeof v);
    return v;
}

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

/* Rows of TILE consecutive interleaved boxes, 16 at a time in registers. */
static void transpose(const float *p, rows_t rows) {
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
#else
#define VECTOR_TRANSPOSE 0

static void transpose(const float *p, rows_t rows) {
    for (int t = 0; t < TILE; t++)
        for (int f = 0; f < 5; f++) rows[f][t] = p[5 * t + f];
}
#endif

/* 1 if built with the register transposition (reported to Python for the docs/tests). */
int pgs_vector_transpose(void) { return VECTOR_TRANSPOSE; }

static void tile_sep(const rows_t ra, const rows_t rb, float *sep) {
#pragma omp simd
    for (int t = 0; t < TILE; t++)
        sep[t] = box_sep(ra[0][t], ra[1][t], ra[2][t], ra[3][t], ra[4][t], rb[0][t], rb[1][t],
                         rb[2][t], rb[3][t], rb[4][t]);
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
    int64_t tiles = (n + TILE - 1) / TILE;
    int dense_a = ndim == 1 && sa[0] == 5;
    int dense_b = ndim == 1 && sb[0] == 5;
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static)
    for (int64_t q = 0; q < tiles; q++) {
        rows_t ra __attribute__((aligned(64)));
        rows_t rb __attribute__((aligned(64)));
        float sep[TILE] __attribute__((aligned(64)));
        int64_t i = q * TILE;
        int64_t count = n - i < TILE ? n - i : TILE;
        if (dense_a && count == TILE)
            transpose(a + 5 * i, ra);
        else
            gather(a, i, count, ndim, shape, sa, ra);
        if (dense_b && count == TILE)
            transpose(b + 5 * i, rb);
        else
            gather(b, i, count, ndim, shape, sb, rb);
        tile_sep((const float(*)[TILE])ra, (const float(*)[TILE])rb, sep);
        if (mask) {
            uint8_t *o = (uint8_t *)out + i;
            for (int64_t t = 0; t < count; t++) o[t] = sep[t] <= 0.0f;
        } else {
            memcpy((float *)out + i, sep, (size_t)count * sizeof(float));
        }
    }
    return 0;
}

/* x is finite (no NaN, no infinity), without -ffinite-math-only folding it away. */
static inline int is_finite(float x) { return (x - x) == 0.0f; }

/* c ? a : b, through the bits. A ternary that may keep a stored value becomes a
 * conditional store, which GCC vectorises only with masked stores (AVX-512), not AVX2. */
static inline float pick(int c, float a, float b) {
    uint32_t m = 0u - (uint32_t)(c != 0), ua, ub;
    memcpy(&ua, &a, sizeof ua);
    memcpy(&ub, &b, sizeof ub);
    ua = (ua & m) | (ub & ~m);
    memcpy(&a, &ua, sizeof a);
    return a;
}

/* torch.nan_to_num: NaN -> 0, +-inf -> +-FLT_MAX. */
static inline float nan_to_num(float x) {
    float big = 3.40282346638528859812e+38f;
    float y = x > big ? big : x;
    y = y < -big ? -big : y;
    return x != x ? 0.0f : y;
}

/*
 * Step-wise overlap of the ego's and the agents' trajectory boxes, time-major, as
 * sat._trajectory_overlap_eager (see there for the rules): ax, ay (T, B, M, A) agent
 * centres; ex, ey (T, B) ego centres; a_start (3, B, M, A) and e_start (3, B) start x, y,
 * heading; a_size (2, B, A) and e_size (2, B) length, width; out (T, B, M, A) uint8 0/1.
 * All contiguous. Each step's heading is its offset from the previous position when at
 * least min_step long (and finite), else the previous heading, from the start heading on.
 * Agents run in tiles of TILE along A, their heading state in registers, the steps in
 * order. Returns 0.
 */
int pgs_trajectory_overlap(const float *ax, const float *ay, const float *ex,
                           const float *ey, const float *a_start, const float *e_start,
                           const float *a_size, const float *e_size, uint8_t *out,
                           int64_t steps, int64_t batch, int64_t modes, int64_t agents,
                           float min_step, int32_t threads) {
    int64_t rows = batch * modes; /* (b, m) */
    int64_t per_row = (agents + TILE - 1) / TILE;
    int64_t plane = rows * agents; /* one step of (B, M, A) */
    float min2 = min_step * min_step;
#pragma omp parallel for if (threads > 1) num_threads(threads) schedule(static)
    for (int64_t q = 0; q < rows * per_row; q++) {
        int64_t row = q / per_row, a0 = (q % per_row) * TILE, b = row / modes;
        int count = (int)(agents - a0 < TILE ? agents - a0 : TILE);
        float pc[TILE], ps[TILE], px[TILE], py[TILE], al[TILE], aw[TILE], gap[TILE];
        const float *as = a_start + row * agents + a0;
        for (int k = 0; k < count; k++) {
            px[k] = as[k];
            py[k] = as[plane + k];
            box_axis(as[2 * plane + k], &pc[k], &ps[k]);
            al[k] = a_size[b * agents + a0 + k];
            aw[k] = a_size[(batch + b) * agents + a0 + k];
        }
        float epx = e_start[b], epy = e_start[batch + b], ec, es;
        box_axis(e_start[2 * batch + b], &ec, &es);
        float el = e_size[b], ew = e_size[batch + b];
        for (int64_t t = 0; t < steps; t++) {
            float exr = ex[t * batch + b], eyr = ey[t * batch + b];
            int ego_ok = is_finite(exr) & is_finite(eyr);
            float ex0 = nan_to_num(exr), ey0 = nan_to_num(eyr);
            float eox = ex0 - epx, eoy = ey0 - epy, elen2 = eox * eox + eoy * eoy;
            if (is_finite(elen2) && elen2 >= min2 && elen2 > 0.0f) {
                float inv = 1.0f / __builtin_sqrtf(elen2);
                ec = eox * inv;
                es = eoy * inv;
            }
            epx = ex0;
            epy = ey0;
            const float *xt = ax + t * plane + row * agents + a0;
            const float *yt = ay + t * plane + row * agents + a0;
            uint8_t *o = out + t * plane + row * agents + a0;
#pragma omp simd
            for (int k = 0; k < count; k++) {
                float x = xt[k], y = yt[k];
                float ox = x - px[k], oy = y - py[k], len2 = ox * ox + oy * oy;
                int valid = is_finite(len2) & (len2 >= min2) & (len2 > 0.0f);
                float inv = 1.0f / __builtin_sqrtf(len2); /* used only where valid */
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
    return 0;
}
