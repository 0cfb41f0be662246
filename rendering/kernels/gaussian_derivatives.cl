/* First and second Gaussian derivatives of a volume at scattered points.
 *
 * The definition (derivatives.py, gaussian_derivatives_at_points_reference): filter the
 * whole volume with separable, moment-corrected Gaussian derivative kernels (scipy's
 * "reflect" boundary: d c b a | a b c d), then interpolate the filtered volume trilinearly
 * at the point (coordinates clamped to the grid). Both steps are linear and separable, so
 * per point and axis the two corner kernels merge into one of 2 R + 2 taps,
 *     K_o[j] = (1 - f) k_o[j] + f k_o[j - 1],
 * and the point's value is one separable sum over a (2 RZ + 2) (2 RY + 2) (2 RX + 2) window:
 * nothing is filtered that no point needs.
 *
 * Output per point: the nine derivatives with 1 <= order sum <= 2, orders (z, y, x) in
 * numpy.ndindex order: x, xx, y, xy, yy, z, xz, yz, zz.
 *
 * Compile-time options: VOXEL_T, and RZ, RY, RX (kernel radii in voxels).
 */

#include "common.cl"

#define TZ (2 * RZ + 2)
#define TY (2 * RY + 2)
#define TX (2 * RX + 2)

/* scipy.ndimage's "reflect" extension of an axis of n voxels (n >= 1). */
ALWAYS_INLINE int reflect_index(int i, int n)
{
    int period = 2 * n;
    int m = i % period;
    if (m < 0) m += period;
    return (m >= n) ? period - 1 - m : m;
}

/* One axis: the corner below the point (clamped so that it and the next voxel lie in the
 * grid) and the merged kernels K_0, K_1, K_2 of taps = 2 r + 2 entries, from the 2 r + 1
 * taps of each order in k (order-major). Window voxel j is corner - r + j (reflected). */
ALWAYS_INLINE int merged_kernels(float c, int n, int r, __constant const float *k, float *merged, int taps)
{
    float hi = (float)(n - 1);
    c = MINF(MAXF(c, 0.0f), hi);
    int c0 = MINF(ifloor(c), MAXF(n - 2, 0));
    float f = c - (float)c0;
    int width = 2 * r + 1;
    for (int o = 0; o < 3; ++o) {
        for (int j = 0; j < taps; ++j) {
            float below = (j < width) ? k[o * width + j] : 0.0f;
            float above = (j >= 1) ? k[o * width + j - 1] : 0.0f;
            merged[o * taps + j] = (1.0f - f) * below + f * above;
        }
    }
    return c0 - r;
}

__kernel void gaussian_derivatives_at_points(__global const VOXEL_T *vol, int nx, int ny, int nz,
                                             __global const float *points, int n_points,
                                             __constant const float *kz, __constant const float *ky,
                                             __constant const float *kx, __global float *out)
{
    int p = get_global_id(0);
    if (p >= n_points) return;
    float Kz[3 * TZ], Ky[3 * TY], Kx[3 * TX];
    int z_first = merged_kernels(points[3 * p], nz, RZ, kz, Kz, TZ);
    int y_first = merged_kernels(points[3 * p + 1], ny, RY, ky, Ky, TY);
    int x_first = merged_kernels(points[3 * p + 2], nx, RX, kx, Kx, TX);
    int xs[TX];
    for (int j = 0; j < TX; ++j) xs[j] = reflect_index(x_first + j, nx);
    /* u: the nine outputs; t[b][c]: y-order b, x-order c sums of one z-plane (b + c <= 2). */
    float u_x = 0, u_xx = 0, u_y = 0, u_xy = 0, u_yy = 0, u_z = 0, u_xz = 0, u_yz = 0, u_zz = 0;
    for (int iz = 0; iz < TZ; ++iz) {
        long plane = (long)reflect_index(z_first + iz, nz) * (long)ny;
        float t00 = 0, t01 = 0, t02 = 0, t10 = 0, t11 = 0, t20 = 0;
        for (int iy = 0; iy < TY; ++iy) {
            __global const VOXEL_T *row = vol + (plane + reflect_index(y_first + iy, ny)) * (long)nx;
            float s0 = 0, s1 = 0, s2 = 0;
            for (int ix = 0; ix < TX; ++ix) {
                float v = (float)row[xs[ix]];
                s0 += v * Kx[ix];
                s1 += v * Kx[TX + ix];
                s2 += v * Kx[2 * TX + ix];
            }
            float w0 = Ky[iy], w1 = Ky[TY + iy], w2 = Ky[2 * TY + iy];
            t00 += w0 * s0;
            t01 += w0 * s1;
            t02 += w0 * s2;
            t10 += w1 * s0;
            t11 += w1 * s1;
            t20 += w2 * s0;
        }
        float w0 = Kz[iz], w1 = Kz[TZ + iz], w2 = Kz[2 * TZ + iz];
        u_x += w0 * t01;
        u_xx += w0 * t02;
        u_y += w0 * t10;
        u_xy += w0 * t11;
        u_yy += w0 * t20;
        u_z += w1 * t00;
        u_xz += w1 * t01;
        u_yz += w1 * t10;
        u_zz += w2 * t00;
    }
    __global float *o = out + 9 * (long)p;
    o[0] = u_x;
    o[1] = u_xx;
    o[2] = u_y;
    o[3] = u_xy;
    o[4] = u_yy;
    o[5] = u_z;
    o[6] = u_xz;
    o[7] = u_yz;
    o[8] = u_zz;
}
