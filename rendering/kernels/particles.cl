/* Half-angle slicing of Gaussian particles (dissertation §3.1.2): per slab, the light reaching each
 * particle, its splat onto the image, and its splat onto the light map. rendering/renderers/_particles.py
 * drives them slab by slab, from the light's side; render_particles_reference is the float64 definition.
 *
 * A splat is (col, row, 1 / radius^2, peak optical depth) in pixels of its grid; it adds
 * peak * exp(-u^2 / radius^2) within SPLAT_REACH radii. The host bins every slab's splats by 16x16
 * tile of the grid (a splat in each tile its reach touches): tile t of slab k holds splats
 * range[k * tiles + t] .. range[k * tiles + t + 1] - 1.
 */

#include "common.cl"

#define TILE 16
#define REACH2 9.0f /* SPLAT_REACH^2 in radii^2 */

/* Bilinear in a (rows, cols) grid of T at continuous (col, row), clamped: bilinear1 (float), bilinear2 (float2). */
#define DEFINE_BILINEAR(name, T)                                                                         \
    ALWAYS_INLINE T name(__global const T *grid, int cols, int rows, float c, float r)                  \
    {                                                                                                    \
        c = MINF(MAXF(c, 0.0f), (float)(cols - 1));                                                      \
        r = MINF(MAXF(r, 0.0f), (float)(rows - 1));                                                      \
        int c0 = MINF((int)c, MAXF(cols - 2, 0)), r0 = MINF((int)r, MAXF(rows - 2, 0));                  \
        int c1 = MINF(c0 + 1, cols - 1), r1 = MINF(r0 + 1, rows - 1);                                    \
        float fc = c - (float)c0, fr = r - (float)r0;                                                    \
        T top = grid[r0 * cols + c0] + fc * (grid[r0 * cols + c1] - grid[r0 * cols + c0]);              \
        T bottom = grid[r1 * cols + c0] + fc * (grid[r1 * cols + c1] - grid[r1 * cols + c0]);           \
        return top + fr * (bottom - top);                                                                \
    }
DEFINE_BILINEAR(bilinear1, float)
DEFINE_BILINEAR(bilinear2, float2)

/* The light each of a slab's particles scatters: ambient + (1 - ambient) * T * exp(-peak / 4), T the
 * light map at its place on the light's plane, exp(-peak / 4) what its own matter takes on the way in
 * (the extinction-weighted mean of its optical depth towards the light). */
__kernel void light_at_particles(__global const float *transmittance, int light_cols, int light_rows,
                                 __global const float4 *light_splats, int first, int count, float ambient,
                                 __global float *lit)
{
    int i = get_global_id(0);
    if (i >= count) return;
    float4 s = light_splats[first + i];
    float t = bilinear1(transmittance, light_cols, light_rows, s.x, s.y);
    lit[first + i] = ambient + (1.0f - ambient) * t * exp(-0.25f * s.w);
}

/* One slab's splats of one pyramid level onto that level's grid: per cell, the optical depth and the
 * light-weighted optical depth (lit: each particle's light; NULL-free: the light map's pass gives
 * weights of 1 and reads only .x). Every cell is written, 0 where nothing reaches. */
__kernel void splat_level(__global const float4 *splats, __global const int *splat_particle, __global const float *lit,
                          __global const int *range, int slab, int tiles_x, int tiles, int cols, int rows,
                          int weighted, __global float2 *accum)
{
    int c = get_global_id(0), r = get_global_id(1);
    if (c >= cols || r >= rows) return;
    int tile = (r / TILE) * tiles_x + c / TILE;
    int a = range[slab * tiles + tile], b = range[slab * tiles + tile + 1];
    float tau = 0.0f, light = 0.0f, fx = (float)c, fy = (float)r;
    for (int i = a; i < b; ++i) {
        float4 s = splats[i];
        float du = fx - s.x, dv = fy - s.y;
        float e = (du * du + dv * dv) * s.z;
        if (e < REACH2) {
            float t = s.w * exp(-e);
            tau += t;
            if (weighted) light += t * lit[splat_particle[i]];
        }
    }
    accum[(long)r * cols + c] = (float2)(tau, light);
}

/* A level's value at a full-resolution cell: bilinear at ((c + 0.5) / 2^level - 0.5, ...). */
ALWAYS_INLINE float2 level_value(__global const float2 *accum, int cols, int rows, int factor, int c, int r)
{
    return bilinear2(accum, cols, rows, ((float)c + 0.5f) / (float)factor - 0.5f, ((float)r + 0.5f) / (float)factor - 0.5f);
}

/* The pyramid's levels (up to 4; factor 1, 2, 4, 8) summed at a full-resolution cell. */
#define LEVEL_ARGS                                                                                             \
    int levels, __global const float2 *level0, int cols0, int rows0, __global const float2 *level1, int cols1, \
        int rows1, __global const float2 *level2, int cols2, int rows2, __global const float2 *level3, int cols3, int rows3

ALWAYS_INLINE float2 pyramid_value(int c, int r, LEVEL_ARGS)
{
    float2 v = level_value(level0, cols0, rows0, 1, c, r);
    if (levels > 1) v += level_value(level1, cols1, rows1, 2, c, r);
    if (levels > 2) v += level_value(level2, cols2, rows2, 4, c, r);
    if (levels > 3) v += level_value(level3, cols3, rows3, 8, c, r);
    return v;
}

/* One slab onto the image: its optical depth and light from the pyramid, composited front to back
 * (under) or back to front (over). */
__kernel void compose_image(int width, int height, int front_to_back, float albedo_r, float albedo_g, float albedo_b,
                            __global float4 *image, LEVEL_ARGS)
{
    int px = get_global_id(0), py = get_global_id(1);
    if (px >= width || py >= height) return;
    float2 v = pyramid_value(px, py, levels, level0, cols0, rows0, level1, cols1, rows1, level2, cols2, rows2, level3,
                             cols3, rows3);
    float tau = v.x;
    if (!(tau > 1e-12f)) return;
    float alpha = 1.0f - exp(-tau);
    float shade = MAXF(v.y, 0.0f) / tau * alpha;
    float4 slab_rgba = (float4)(shade * albedo_r, shade * albedo_g, shade * albedo_b, alpha);
    long k = (long)py * width + px;
    float4 acc = image[k];
    image[k] = front_to_back ? acc + (1.0f - acc.w) * slab_rgba : slab_rgba + (1.0f - alpha) * acc;
}

/* One slab onto the light map: the light left is attenuated by the slab's optical depth. */
__kernel void attenuate_light(int cols, int rows, __global float *transmittance, LEVEL_ARGS)
{
    int c = get_global_id(0), r = get_global_id(1);
    if (c >= cols || r >= rows) return;
    float tau = pyramid_value(c, r, levels, level0, cols0, rows0, level1, cols1, rows1, level2, cols2, rows2, level3,
                              cols3, rows3).x;
    if (tau > 0.0f) transmittance[(long)r * cols + c] *= exp(-tau);
}
