/*
 * Memory floors of the box kernels on this machine: C loops that move the bytes the kernels
 * move, and nothing else (one thread).
 *
 *   gcc -O2 -march=native -o /tmp/memory_floors benchmarks/memory_floors.c
 *   taskset -c 1 /tmp/memory_floors 1e6 1e7
 *
 * Per size N (box pairs; 20 bytes per box, so 40 bytes of inputs per pair):
 *   read       stream the two N x 5 float inputs (a sum, vectorised): the forward's reads;
 *              box_overlap also writes 1 byte per pair (41 bytes per pair in all)
 *   fresh4k    first write of a fresh mmap of N x 20 bytes in 4 KiB pages (one gradient);
 *              the page faults and the kernel's zeroing included
 *   fresh2m    the same with MADV_HUGEPAGE (2 MiB pages where the kernel finds them)
 *   reused     a write of N x 20 bytes into memory already written before (plain stores)
 * Each is the median of REPS runs; GB/s counts the bytes read or written.
 */
#define _GNU_SOURCE
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <time.h>

#define REPS 15

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

static int cmp(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}

static double median(double *t, int n) {
    qsort(t, (size_t)n, sizeof *t, cmp);
    return t[n / 2];
}

static volatile float sink;

/* Sum of n floats, 8 accumulators so the compiler vectorises without -ffast-math. */
static float stream_sum(const float *p, size_t n) {
    float acc[16] = {0};
    size_t i = 0;
    for (; i + 16 <= n; i += 16)
        for (int k = 0; k < 16; k++) acc[k] += p[i + k];
    for (; i < n; i++) acc[0] += p[i];
    float s = 0;
    for (int k = 0; k < 16; k++) s += acc[k];
    return s;
}

static double fresh_write(size_t bytes, int huge) {
    char *p = mmap(NULL, bytes, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (p == MAP_FAILED) return -1;
    if (huge) (void)madvise(p, bytes, MADV_HUGEPAGE);
    double t = now();
    memset(p, 1, bytes);
    t = now() - t;
    munmap(p, bytes);
    return t;
}

int main(int argc, char **argv) {
    printf("| pairs | read inputs (40 B/pair) | fresh gradient, 4 KiB pages | fresh, MADV_HUGEPAGE "
           "| rewrite of written memory |\n|---:|---:|---:|---:|---:|\n");
    for (int k = 1; k < argc; k++) {
        size_t n = (size_t)atof(argv[k]), floats = n * 5, bytes = floats * sizeof(float);
        float *a = aligned_alloc(64, bytes), *b = aligned_alloc(64, bytes);
        for (size_t i = 0; i < floats; i++) a[i] = b[i] = (float)(i & 1023);
        double t[REPS];
        for (int r = 0; r < REPS; r++) {
            double s = now();
            sink = stream_sum(a, floats) + stream_sum(b, floats);
            t[r] = now() - s;
        }
        double read = median(t, REPS);
        for (int r = 0; r < REPS; r++) t[r] = fresh_write(bytes, 0);
        double f4 = median(t, REPS);
        for (int r = 0; r < REPS; r++) t[r] = fresh_write(bytes, 1);
        double f2 = median(t, REPS);
        for (int r = 0; r < REPS; r++) {
            double s = now();
            memset(a, r, bytes);
            t[r] = now() - s;
        }
        double re = median(t, REPS);
        printf("| %.0e | %.2f ms (%.1f GB/s, %.0f M pairs/s at 41 B) | %.2f ms (%.1f GB/s) | "
               "%.2f ms (%.1f GB/s) | %.2f ms (%.1f GB/s) |\n",
               (double)n, read * 1e3, 2 * bytes / read / 1e9, n / (read * 41.0 / 40.0) / 1e6,
               f4 * 1e3, bytes / f4 / 1e9, f2 * 1e3, bytes / f2 / 1e9, re * 1e3, bytes / re / 1e9);
        free(a);
        free(b);
    }
    return 0;
}
