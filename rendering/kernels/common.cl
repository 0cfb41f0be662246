/* Helpers shared by the ray-casting kernels (included textually by backend.build_program).
 *
 * The hot paths use the macros and helpers below instead of the builtins min, max,
 * clamp, fmin, fmax, fabs, floor and ceil: PoCL's CPU device compiles those builtins as
 * out-of-line calls, which made the sampling loop 1.6x slower than the same C code.
 */

/* Stands for "no limit" in ray parameters; finite so fast-math builds keep it. */
#define FAR_T 3.0e38f

#ifndef VOXEL_T
#define VOXEL_T float
#endif

#define ALWAYS_INLINE inline __attribute__((always_inline))
#define MINF(a, b) ((a) < (b) ? (a) : (b))
#define MAXF(a, b) ((a) > (b) ? (a) : (b))
#define ABSF(a) ((a) < 0.0f ? -(a) : (a))

/* floor and ceil of a float of moderate size (|x| < 2^31), as int. */
ALWAYS_INLINE int ifloor(float x)
{
    int i = (int)x;
    return i - (((float)i > x) ? 1 : 0);
}

ALWAYS_INLINE int iceil(float x)
{
    int i = (int)x;
    return i + (((float)i < x) ? 1 : 0);
}

ALWAYS_INLINE float voxel(__global const VOXEL_T *c, long i) { return (float)c[i]; }

/* The grid cell a trilinear sample at voxel coordinates (x, y, z) reads, clamped to the grid: the
 * flat index of its first corner, the strides to the +1 neighbours (0 on an axis of one voxel,
 * which is then constant) and the fractions along x, y and z. Shared by every trilinear sampler. */
typedef struct {
    long base, dx, dy, dz;
    float fx, fy, fz;
} TrilinearCell;

ALWAYS_INLINE TrilinearCell trilinear_cell(int nx, int ny, int nz, float x, float y, float z)
{
    float hx = (float)(nx - 1), hy = (float)(ny - 1), hz = (float)(nz - 1);
    x = MINF(MAXF(x, 0.0f), hx);
    y = MINF(MAXF(y, 0.0f), hy);
    z = MINF(MAXF(z, 0.0f), hz);
    int lx = MAXF(nx - 2, 0), ly = MAXF(ny - 2, 0), lz = MAXF(nz - 2, 0);
    int x0 = MINF((int)x, lx), y0 = MINF((int)y, ly), z0 = MINF((int)z, lz);
    TrilinearCell cell;
    cell.fx = x - (float)x0;
    cell.fy = y - (float)y0;
    cell.fz = z - (float)z0;
    cell.dx = (nx > 1) ? 1 : 0;
    cell.dy = (ny > 1) ? (long)nx : 0;
    cell.dz = (nz > 1) ? (long)nx * (long)ny : 0;
    cell.base = ((long)z0 * (long)ny + (long)y0) * (long)nx + (long)x0;
    return cell;
}

/* Trilinear interpolation at voxel coordinates (x, y, z), clamped to the grid; an axis of
 * one voxel is constant. */
ALWAYS_INLINE float sample_trilinear(__global const VOXEL_T *vol, int nx, int ny, int nz, float x, float y, float z)
{
    TrilinearCell k = trilinear_cell(nx, ny, nz, x, y, z);
    __global const VOXEL_T *c = vol + k.base;
    long dx = k.dx, dy = k.dy, dz = k.dz;
    float fx = k.fx;
    float c00 = voxel(c, 0) + fx * (voxel(c, dx) - voxel(c, 0));
    float c10 = voxel(c, dy) + fx * (voxel(c, dy + dx) - voxel(c, dy));
    float c01 = voxel(c, dz) + fx * (voxel(c, dz + dx) - voxel(c, dz));
    float c11 = voxel(c, dz + dy) + fx * (voxel(c, dz + dy + dx) - voxel(c, dz + dy));
    float c0 = c00 + k.fy * (c10 - c00), c1 = c01 + k.fy * (c11 - c01);
    return c0 + k.fz * (c1 - c0);
}

/* Where a value falls in the transfer-function table: its entry k (0 .. tf_n - 2) and the
 * fraction fr towards entry k + 1 (the table is linear between its entries). */
ALWAYS_INLINE int tf_entry(float value, float tf_lo, float tf_scale, float tf_top, int tf_n, float *fr)
{
    float s = MINF(MAXF((value - tf_lo) * tf_scale, 0.0f), tf_top);
    int k = MINF((int)s, tf_n - 2);
    *fr = s - (float)k;
    return k;
}

/* Central differences of the trilinear field one voxel either side along x, y, z: twice the
 * gradient in index space (shading only). */
ALWAYS_INLINE float3 index_gradient_x2(__global const VOXEL_T *vol, int nx, int ny, int nz, float x, float y, float z)
{
    return (float3)(sample_trilinear(vol, nx, ny, nz, x + 1.0f, y, z) - sample_trilinear(vol, nx, ny, nz, x - 1.0f, y, z),
                    sample_trilinear(vol, nx, ny, nz, x, y + 1.0f, z) - sample_trilinear(vol, nx, ny, nz, x, y - 1.0f, z),
                    sample_trilinear(vol, nx, ny, nz, x, y, z + 1.0f) - sample_trilinear(vol, nx, ny, nz, x, y, z - 1.0f));
}

/* ---- 16 rays per work-item in float16 lanes (the CPU devices' kernels: biopsy_lanes, raycast_lanes) ----
 * PoCL runs one ray per work-item as scalar code where a ray loop has data-dependent control
 * flow; these helpers write the lanes out. */

/* The 16 values of p at the lanes' indices i, as floats. */
#define GATHER16(p, i)                                                                                       \
    (float16)((float)(p)[(i).s0], (float)(p)[(i).s1], (float)(p)[(i).s2], (float)(p)[(i).s3], (float)(p)[(i).s4], \
              (float)(p)[(i).s5], (float)(p)[(i).s6], (float)(p)[(i).s7], (float)(p)[(i).s8], (float)(p)[(i).s9], \
              (float)(p)[(i).sa], (float)(p)[(i).sb], (float)(p)[(i).sc], (float)(p)[(i).sd], (float)(p)[(i).se], \
              (float)(p)[(i).sf])
/* Component-wise min and max (vector comparisons select per lane; the builtins are calls in PoCL). */
#define MINV(a, b) ((a) < (b) ? (a) : (b))
#define MAXV(a, b) ((a) > (b) ? (a) : (b))

ALWAYS_INLINE int16 ifloor16(float16 x)
{
    int16 i = convert_int16(x);
    return i + (convert_float16(i) > x); /* a true comparison is -1 per lane */
}

ALWAYS_INLINE bool any16(int16 m)
{
    int8 a = m.lo | m.hi;
    int4 b = a.lo | a.hi;
    int2 c = b.lo | b.hi;
    return (c.x | c.y) != 0;
}

/* Lane-wise: entry e's channel (x, y, z or w) of the 16 lanes' table entries t0..tf. */
#define CHANNEL16(t, c)                                                                                              \
    (float16)(t[0].c, t[1].c, t[2].c, t[3].c, t[4].c, t[5].c, t[6].c, t[7].c, t[8].c, t[9].c, t[10].c, t[11].c, t[12].c, \
              t[13].c, t[14].c, t[15].c)

/* sample_trilinear (trilinear_cell), lane-wise; lanes off in `on` read voxel 0. int indices: the
 * lanes kernels serve volumes under 2^31 voxels. */
ALWAYS_INLINE float16 sample_trilinear16(__global const VOXEL_T *vol, int nx, int ny, int nz, float16 x, float16 y,
                                         float16 z, int16 on)
{
    float hx = (float)(nx - 1), hy = (float)(ny - 1), hz = (float)(nz - 1);
    int lx = MAXF(nx - 2, 0), ly = MAXF(ny - 2, 0), lz = MAXF(nz - 2, 0);
    int sx = (nx > 1) ? 1 : 0, sy = (ny > 1) ? nx : 0, sz = (nz > 1) ? nx * ny : 0;
    float16 xc = MINV(MAXV(x, 0.0f), hx), yc = MINV(MAXV(y, 0.0f), hy), zc = MINV(MAXV(z, 0.0f), hz);
    int16 x0 = MINV(convert_int16(xc), lx), y0 = MINV(convert_int16(yc), ly), z0 = MINV(convert_int16(zc), lz);
    float16 fx = xc - convert_float16(x0), fy = yc - convert_float16(y0), fz = zc - convert_float16(z0);
    int16 c = on ? (z0 * ny + y0) * nx + x0 : (int16)(0);
    float16 v0 = GATHER16(vol, c), v1 = GATHER16(vol, c + sx);
    float16 c00 = v0 + fx * (v1 - v0);
    v0 = GATHER16(vol, c + sy);
    v1 = GATHER16(vol, c + sy + sx);
    float16 c10 = v0 + fx * (v1 - v0);
    v0 = GATHER16(vol, c + sz);
    v1 = GATHER16(vol, c + sz + sx);
    float16 c01 = v0 + fx * (v1 - v0);
    v0 = GATHER16(vol, c + sz + sy);
    v1 = GATHER16(vol, c + sz + sy + sx);
    float16 c11 = v0 + fx * (v1 - v0);
    float16 c0 = c00 + fy * (c10 - c00), c1 = c01 + fy * (c11 - c01);
    return c0 + fz * (c1 - c0);
}

/* The transfer function's colour and opacity at 16 values (tf_entry and the table's linear
 * interpolation, lane-wise); lanes off in `on` read entry 0. */
typedef struct {
    float16 r, g, b, a;
} Rgba16;

ALWAYS_INLINE Rgba16 classify16(__global const float4 *tf, int tf_n, float16 value, float tf_lo, float tf_scale,
                                float tf_top, int16 on)
{
    float16 s = MINV(MAXV((value - tf_lo) * tf_scale, 0.0f), tf_top);
    int16 e = MINV(convert_int16(s), tf_n - 2);
    float16 fr = s - convert_float16(e);
    e = on ? e : (int16)(0);
    float4 lo_[16], hi_[16];
    int e_[16];
    vstore16(e, 0, e_);
    for (int l = 0; l < 16; ++l) {
        lo_[l] = tf[e_[l]];
        hi_[l] = tf[e_[l] + 1];
    }
    Rgba16 out;
    float16 a0 = CHANNEL16(lo_, w), r0 = CHANNEL16(lo_, x), g0 = CHANNEL16(lo_, y), b0 = CHANNEL16(lo_, z);
    out.a = a0 + fr * (CHANNEL16(hi_, w) - a0);
    out.r = r0 + fr * (CHANNEL16(hi_, x) - r0);
    out.g = g0 + fr * (CHANNEL16(hi_, y) - g0);
    out.b = b0 + fr * (CHANNEL16(hi_, z) - b0);
    return out;
}
