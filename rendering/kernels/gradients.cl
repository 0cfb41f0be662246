/* The gradient volume: each voxel's central differences, computed once per volume on the device
 * and stored in four bytes (a shared exponent and three signed mantissas), so a shaded render
 * reads 8 packed corners per sample instead of sampling the volume six more times.
 *
 * The differences are those of the trilinear field one voxel either side, clamped at the
 * border: f[i + 1] - f[i - 1] with the index clamped into the grid (twice the gradient in
 * index space). Interpolating them trilinearly gives exactly index_gradient_x2 of common.cl
 * at any point (trilinear interpolation is linear in the voxels); only the packing rounds.
 *
 * Packing (renderers/_gradients.py has the float64 version the tests compare against):
 * e = the smallest exponent with max|g| / 2^e <= 127, clamped to [-126, 127]; the mantissas
 * are round(g / 2^e) in [-127, 127]; e = -128 marks a zero gradient. Decoding is
 * mantissa * 2^e: the largest component keeps at least 6 significant bits (0.8 %).
 */

#include "common.cl"

ALWAYS_INLINE long clamp_index(long i, long n) { return (i < 0) ? 0 : ((i > n - 1) ? n - 1 : i); }

__kernel void encode_gradients(__global const VOXEL_T *vol, int nx, int ny, int nz, __global char4 *out)
{
    long x = get_global_id(0), y = get_global_id(1), z = get_global_id(2);
    if (x >= nx || y >= ny || z >= nz) return;
    long sx = 1, sy = nx, sz = (long)nx * (long)ny;
    __global const VOXEL_T *row = vol + z * sz + y * sy;
    float gx = voxel(row, clamp_index(x + 1, nx)) - voxel(row, clamp_index(x - 1, nx));
    __global const VOXEL_T *col = vol + z * sz + x;
    float gy = voxel(col, clamp_index(y + 1, ny) * sy) - voxel(col, clamp_index(y - 1, ny) * sy);
    __global const VOXEL_T *pil = vol + y * sy + x;
    float gz = voxel(pil, clamp_index(z + 1, nz) * sz) - voxel(pil, clamp_index(z - 1, nz) * sz);
    float m = MAXF(ABSF(gx), MAXF(ABSF(gy), ABSF(gz)));
    char4 packed = (char4)(0, 0, 0, -128);
    if (m > 0.0f) {
        /* frexp: m = f 2^k with f in [0.5, 1); m / 2^(k - 7) = 128 f lies in [64, 128). */
        int k;
        frexp(m, &k);
        int e = k - 7;
        if (m / ldexp(1.0f, e) > 127.0f) e += 1; /* 127.5 .. 128 would round to 128 */
        e = (e < -126) ? -126 : ((e > 127) ? 127 : e);
        float inv = ldexp(1.0f, -e);
        float3 q = rint((float3)(gx, gy, gz) * inv);
        q = clamp(q, -127.0f, 127.0f);
        packed = (char4)((char)q.x, (char)q.y, (char)q.z, (char)e);
    }
    out[(z * ny + y) * (long)nx + x] = packed;
}

/* One packed gradient, decoded: mantissas times 2^e (the zero marker's mantissas are 0). */
ALWAYS_INLINE float3 decode_gradient(char4 c)
{
    int e = MAXF((int)c.w, -126);
    float scale = as_float((e + 127) << 23); /* 2^e, exact for a normal exponent */
    return (float3)((float)c.x, (float)c.y, (float)c.z) * scale;
}

/* The gradient volume interpolated trilinearly at voxel coordinates (x, y, z), clamped as
 * sample_trilinear clamps: twice the index-space gradient, as index_gradient_x2. */
ALWAYS_INLINE float3 sample_gradient_volume(__global const char4 *g, int nx, int ny, int nz, float x, float y, float z)
{
    TrilinearCell k = trilinear_cell(nx, ny, nz, x, y, z);
    __global const char4 *c = g + k.base;
    long dx = k.dx, dy = k.dy, dz = k.dz;
    float3 c000 = decode_gradient(c[0]), c100 = decode_gradient(c[dx]);
    float3 c010 = decode_gradient(c[dy]), c110 = decode_gradient(c[dy + dx]);
    float3 c001 = decode_gradient(c[dz]), c101 = decode_gradient(c[dz + dx]);
    float3 c011 = decode_gradient(c[dz + dy]), c111 = decode_gradient(c[dz + dy + dx]);
    float3 c00 = c000 + k.fx * (c100 - c000), c10 = c010 + k.fx * (c110 - c010);
    float3 c01 = c001 + k.fx * (c101 - c001), c11 = c011 + k.fx * (c111 - c011);
    float3 c0 = c00 + k.fy * (c10 - c00), c1 = c01 + k.fy * (c11 - c01);
    return c0 + k.fz * (c1 - c0);
}
