/* Plain C + OpenMP port of the sampling loop of rendering/kernels/raycast.cl
 * (emission-absorption, no shading, no empty-space skipping): the peer that tells how many
 * trilinear samples per second these cores give when gcc compiles the same loop. The
 * benchmark runs it beside the OpenCL kernel on the same rays and compares samples per second.
 *
 * Build: gcc -O3 -march=native -fopenmp -DVOXEL_T="unsigned char" raycast_omp.c -o raycast_omp -lm
 * Run:   raycast_omp INPUT OUTPUT REPEATS
 * INPUT holds, in order: int32 nx ny nz tf_n width height; float32 P[49] (the kernel's
 * parameter block); float32 tf[tf_n*4]; VOXEL_T vol[nx*ny*nz].
 * OUTPUT gets: float64 median seconds; int64 samples; float32 image[height*width*4].
 */
#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#ifndef VOXEL_T
#define VOXEL_T unsigned char
#endif
#define FAR_T 3.0e38f

static inline float lerp(float a, float b, float t) { return a + (b - a) * t; }
static inline float clampf(float v, float lo, float hi) { return v < lo ? lo : (v > hi ? hi : v); }
static inline int clampi(int v, int lo, int hi) { return v < lo ? lo : (v > hi ? hi : v); }

static float sample(const VOXEL_T *vol, int nx, int ny, int nz, float x, float y, float z)
{
    x = clampf(x, 0.0f, (float)(nx - 1));
    y = clampf(y, 0.0f, (float)(ny - 1));
    z = clampf(z, 0.0f, (float)(nz - 1));
    int x0 = (int)x, y0 = (int)y, z0 = (int)z;
    if (x0 > nx - 2) x0 = nx - 2 > 0 ? nx - 2 : 0;
    if (y0 > ny - 2) y0 = ny - 2 > 0 ? ny - 2 : 0;
    if (z0 > nz - 2) z0 = nz - 2 > 0 ? nz - 2 : 0;
    float fx = x - x0, fy = y - y0, fz = z - z0;
    long dx = nx > 1, dy = ny > 1 ? nx : 0, dz = nz > 1 ? (long)nx * ny : 0;
    long b = ((long)z0 * ny + y0) * (long)nx + x0;
    float c00 = lerp(vol[b], vol[b + dx], fx), c10 = lerp(vol[b + dy], vol[b + dy + dx], fx);
    float c01 = lerp(vol[b + dz], vol[b + dz + dx], fx), c11 = lerp(vol[b + dz + dy], vol[b + dz + dy + dx], fx);
    return lerp(lerp(c00, c10, fy), lerp(c01, c11, fy), fz);
}

int main(int argc, char **argv)
{
    if (argc != 4) { fprintf(stderr, "usage: %s INPUT OUTPUT REPEATS\n", argv[0]); return 2; }
    FILE *f = fopen(argv[1], "rb");
    if (!f) { perror(argv[1]); return 1; }
    int32_t h[6];
    float P[49];
    if (fread(h, 4, 6, f) != 6 || fread(P, 4, 49, f) != 49) { fprintf(stderr, "short header\n"); return 1; }
    int nx = h[0], ny = h[1], nz = h[2], tf_n = h[3], width = h[4], height = h[5];
    float *tf = malloc(sizeof(float) * 4 * tf_n);
    size_t nvox = (size_t)nx * ny * nz;
    VOXEL_T *vol = malloc(sizeof(VOXEL_T) * nvox);
    if (fread(tf, 4, 4 * tf_n, f) != (size_t)4 * tf_n || fread(vol, sizeof(VOXEL_T), nvox, f) != nvox) {
        fprintf(stderr, "short input\n");
        return 1;
    }
    fclose(f);
    float *image = calloc((size_t)width * height * 4, sizeof(float));
    int repeats = atoi(argv[3]);
    double *times = malloc(sizeof(double) * repeats);
    long long samples = 0;
    for (int rep = 0; rep < repeats; ++rep) {
        samples = 0;
        double t0 = omp_get_wtime();
#pragma omp parallel for schedule(dynamic, 8) reduction(+ : samples)
        for (int py = 0; py < height; ++py) {
            for (int px = 0; px < width; ++px) {
                float u = ((float)px + 0.5f) / width * 2.0f - 1.0f, v = 1.0f - ((float)py + 0.5f) / height * 2.0f;
                float o[3], d[3];
                float dw[3];
                for (int a = 0; a < 3; ++a) dw[a] = P[12 + a] + u * P[15 + a] + v * P[18 + a];
                float inv = 1.0f / sqrtf(dw[0] * dw[0] + dw[1] * dw[1] + dw[2] * dw[2]);
                for (int a = 0; a < 3; ++a) {
                    o[a] = P[a];
                    d[a] = (P[3 + a] + u * P[6 + a] + v * P[9 + a]) * inv;
                }
                float te = 0.0f, tx = FAR_T;
                int miss = 0;
                for (int a = 0; a < 3; ++a) {
                    if (fabsf(d[a]) < 1e-30f) {
                        if (o[a] < P[30 + a] || o[a] > P[33 + a]) miss = 1;
                    } else {
                        float ta = (P[30 + a] - o[a]) / d[a], tb = (P[33 + a] - o[a]) / d[a];
                        te = fmaxf(te, fminf(ta, tb));
                        tx = fminf(tx, fmaxf(ta, tb));
                    }
                }
                float rgb[3] = {0, 0, 0}, acc = 0.0f;
                float step = P[36], ert = P[37], lo = P[39], scale = P[40];
                if (!miss && tx > te) {
                    int n_seg = (int)ceilf((tx - te) / step);
                    int i = 0;
                    while (i < n_seg) {
                        int i_end = n_seg;
                        for (; i < i_end; ++i) {
                            float ta = te + i * step, tb = fminf(ta + step, tx), tm = 0.5f * (ta + tb);
                            float val = sample(vol, nx, ny, nz, o[0] + tm * d[0], o[1] + tm * d[1], o[2] + tm * d[2]);
                            ++samples;
                            float x = clampf((val - lo) * scale, 0.0f, (float)(tf_n - 1));
                            int k = (int)x;
                            if (k > tf_n - 2) k = tf_n - 2;
                            float fr = x - k;
                            const float *c0 = tf + 4 * k, *c1 = c0 + 4;
                            float a = lerp(c0[3], c1[3], fr);
                            if (a > 0.0f) {
                                if (tb - ta < step) a = 1.0f - powf(1.0f - a, (tb - ta) / step);
                                float w = (1.0f - acc) * a;
                                for (int c = 0; c < 3; ++c) rgb[c] += w * lerp(c0[c], c1[c], fr);
                                acc += w;
                                if (acc >= ert) { i = n_seg; break; }
                            }
                        }
                    }
                }
                float *out = image + ((size_t)py * width + px) * 4;
                out[0] = rgb[0]; out[1] = rgb[1]; out[2] = rgb[2]; out[3] = acc;
            }
        }
        times[rep] = omp_get_wtime() - t0;
    }
    /* median */
    for (int a = 0; a < repeats; ++a)
        for (int b = a + 1; b < repeats; ++b)
            if (times[b] < times[a]) { double t = times[a]; times[a] = times[b]; times[b] = t; }
    double med = times[repeats / 2];
    FILE *g = fopen(argv[2], "wb");
    if (!g) { perror(argv[2]); return 1; }
    int64_t s64 = samples;
    fwrite(&med, 8, 1, g);
    fwrite(&s64, 8, 1, g);
    fwrite(image, sizeof(float), (size_t)width * height * 4, g);
    fclose(g);
    return 0;
}
