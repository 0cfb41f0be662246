/* Front-to-back ray casting of a CC volume (see rendering/_scene.py for the image
 * definition; renderers/_reference.py is the float64 version this kernel is tested against).
 *
 * Compile-time options (set by renderers/_raycaster.py):
 *   VOXEL_T   voxel type in the buffer: uchar, char, ushort, short or float
 *   SHADING   defined: Blinn-Phong with gradients by central differences
 *   GRADIENT_VOLUME  defined (with SHADING): the central differences come from the packed
 *             gradient volume (gradients.cl, built once per volume) instead of six more samples
 *   PREINTEGRATED  defined: each segment's colour and opacity from the scalars at its two ends,
 *             read bilinearly from the pre-integrated (front, back) table (rendering/_preintegration.py);
 *             otherwise the transfer function at the segment's midpoint (post-classification)
 *   ESS       defined: skip min-max bricks classified empty for this transfer function;
 *             brick_skip holds each brick's chessboard distance (in bricks, capped at 255)
 *             to the nearest non-empty brick, 0 for the non-empty ones
 *   TILE_START defined: each 16x16 tile of the image casts its rays over tile_span[tile] only (mm
 *             along the ray; inf: the tile shows nothing): the depths outside which the host found
 *             nothing to show (renderers/_hybrid.py); segments outside are not sampled (never with ESS)
 *   SHADOWS   defined: each sample is lit through the lighting volume `light` (lighting.cl, built
 *             by its kernel light_rays): unshaded, its colour scaled by ambient + (1 - ambient) T;
 *             with SHADING, Blinn-Phong with that one light, its diffuse and specular terms times T
 *   LATTICE   defined: the buffer holds a CC, BCC or FCC lattice volume as LATTICE_SUBGRIDS (1 or 2)
 *             rectangular sub-grids back to back (rendering/_lattice_volume.py); index space is the
 *             grid frame in lattice units. The field is the mean of trilinear interpolation on the
 *             sub-grids, with GAUSSIAN the normalised exp(-2 r^2) over the sites within two
 *             neighbour distances (ch. 4.3), or with BOX (BCC) the linear box spline, 4 sites a sample,
 *             or with DELAUNAY (FCC) linear interpolation on its tetrahedra and octahedra, 7 sites
 *
 * Sampling is trilinear by hand from a plain buffer with 64-bit indices (common.cl), so
 * volumes of more than 2^31 voxels address correctly.
 */

#include "common.cl"
#ifdef GRADIENT_VOLUME
#include "gradients.cl"
#endif

/* The __constant float parameter block's offsets P_EYE, P_F_IDX, ... P_COUNT come as -D options from
 * its one declaration, _PARAMETER_BLOCK in renderers/_raycaster.py (names, sizes and meanings). */
#ifndef P_COUNT
#error "build raycast.cl through OpenCLRayCaster: the parameter offsets (-D P_*) are missing"
#endif


/* Entry and exit of the ray o + t d through the box [lo, hi], t >= t_min; axis-parallel rays without
 * NaN. Returns t1 < t0 on a miss. */
ALWAYS_INLINE float2 box_span(const float *o, const float *d, __constant float *box_lo, __constant float *box_hi,
                              float t_min)
{
    float t0 = t_min, t1 = FAR_T;
    for (int a = 0; a < 3; ++a) {
        float lo = box_lo[a], hi = box_hi[a];
        if (ABSF(d[a]) < 1e-30f) {
            if (o[a] < lo || o[a] > hi) return (float2)(1.0f, 0.0f);
        } else {
            float ta = (lo - o[a]) / d[a], tb = (hi - o[a]) / d[a];
            t0 = MAXF(t0, MINF(ta, tb));
            t1 = MINF(t1, MAXF(ta, tb));
        }
    }
    return (float2)(t0, t1);
}

/* The volume's box [P_LO, P_HI] from t = 0 on. */
ALWAYS_INLINE float2 box_interval(const float *o, const float *d, __constant float *P)
{
    return box_span(o, d, P + P_LO, P + P_HI, 0.0f);
}

#ifdef LATTICE
/* The lattice's field at index-space point (x, y, z). Sub-grid 0 is (nz, ny, nx) at the origin;
 * sub-grid 1 follows it in the buffer, P_LAT_N1 (x, y, z) sites from P_LAT_OFF1; both have the site
 * spacing P_LAT_STEP (x, y, z), all in lattice units. */
#ifdef GAUSSIAN
/* Accumulate exp(-2 r^2) (r in neighbour distances, P_LAT_NN units) over one sub-grid's sites
 * within 2 neighbour distances, as lattice_volume.reconstruct does. */
ALWAYS_INLINE void gaussian_subgrid(__global const VOXEL_T *g, int nx, int ny, int nz, float ox, float oy, float oz,
                                    float x, float y, float z, __constant float *P, float *acc, float *wsum)
{
    float sx = P[P_LAT_STEP], sy = P[P_LAT_STEP + 1], sz = P[P_LAT_STEP + 2];
    float inv_nn2 = 1.0f / (P[P_LAT_NN] * P[P_LAT_NN]);
    int rx = iceil(2.0f * P[P_LAT_NN] / sx), ry = iceil(2.0f * P[P_LAT_NN] / sy), rz = iceil(2.0f * P[P_LAT_NN] / sz);
    int bx = ifloor((x - ox) / sx), by = ifloor((y - oy) / sy), bz = ifloor((z - oz) / sz);
    for (int k = MAXF(bz - rz + 1, 0); k <= MINF(bz + rz, nz - 1); ++k) {
        float dz = oz + (float)k * sz - z;
        for (int j = MAXF(by - ry + 1, 0); j <= MINF(by + ry, ny - 1); ++j) {
            float dy = oy + (float)j * sy - y;
            __global const VOXEL_T *row = g + ((long)k * ny + j) * nx;
            for (int i = MAXF(bx - rx + 1, 0); i <= MINF(bx + rx, nx - 1); ++i) {
                float dx = ox + (float)i * sx - x;
                float r2 = (dx * dx + dy * dy + dz * dz) * inv_nn2;
                if (r2 <= 4.0f) {
                    float w = exp(-2.0f * r2);
                    *acc += w * (float)row[i];
                    *wsum += w;
                }
            }
        }
    }
}
#endif

#ifdef BOX
/* The BCC linear box spline (lattice_volume.bcc_box_tetrahedron): in half cells, t is the point
 * from the odd site c at the centre of its even cube; the tetrahedron is the odd edge c, c + 2 sa e_a
 * and the even edge c + sa e_a + sb e_b -+ e_c, with a the axis of the largest |t| (ties: the first),
 * c that of the smallest (ties: the last), b the third. Written per axis without indexing by a, b
 * or c, so the compiler keeps it in registers and vectorises it across work-items.
 *
 * The two sub-grids come padded by BOX_PAD sites of their edge values on every side (the host's
 * _box_buffer): nx, ny, nz and P_LAT_N1 are the padded sizes. The point is held within one unit of
 * the box, where every site it reads lies in the padding at worst, so no site is clamped: the edge
 * copies are what clamping each site to its sub-grid reads. Each sub-grid's two sites share one
 * index computation; the second is a stride away. BOX_INDEX_T is int where the padded buffer has
 * fewer than 2^31 sites (the host decides): per-lane 64-bit arithmetic costs twice the lanes. */
ALWAYS_INLINE float bcc_box(__global const VOXEL_T *vol, int nx, int ny, int nz, float x, float y, float z,
                            __constant float *P)
{
    x = MINF(MAXF(x, P[P_LO] - 1.0f), P[P_HI] + 1.0f);
    y = MINF(MAXF(y, P[P_LO + 1] - 1.0f), P[P_HI + 1] + 1.0f);
    z = MINF(MAXF(z, P[P_LO + 2] - 1.0f), P[P_HI + 2] + 1.0f);
    /* The odd site at the centre of the point's even cube: half-cell coordinate 2 f + 1, index f. */
    int fx = ifloor(x), fy = ifloor(y), fz = ifloor(z);
    float tx = 2.0f * (x - (float)fx) - 1.0f, ty = 2.0f * (y - (float)fy) - 1.0f, tz = 2.0f * (z - (float)fz) - 1.0f;
    float mx = ABSF(tx), my = ABSF(ty), mz = ABSF(tz);
    bool ax = (mx >= my) && (mx >= mz), ay = !ax && (my >= mz), az = !ax && !ay;
    bool kz = (mz <= mx) && (mz <= my), ky = !kz && (my <= mx), kx = !kz && !ky;
    bool px = tx >= 0.0f, py = ty >= 0.0f, pz = tz >= 0.0f;
    float xa = MAXF(mx, MAXF(my, mz));
    float zc = kx ? tx : (ky ? ty : tz);
    float yb = mx + my + mz - xa - ABSF(zc);
    float w1 = 1.0f - 0.5f * (xa + yb), w2 = 0.5f * (xa - yb), w3 = 0.5f * (yb - zc), w4 = 0.5f * (yb + zc);
    /* Odd sites (sub-grid 1): o1 at f, o2 a step along a towards t. */
    BOX_INDEX_T ox = (BOX_INDEX_T)P[P_LAT_N1], oxy = ox * (BOX_INDEX_T)P[P_LAT_N1 + 1];
    __global const VOXEL_T *odd = vol + (long)nx * ny * nz;
    BOX_INDEX_T o1 = ((BOX_INDEX_T)(fz + BOX_PAD) * (BOX_INDEX_T)P[P_LAT_N1 + 1] + (fy + BOX_PAD)) * ox + (fx + BOX_PAD);
    BOX_INDEX_T o2 = o1 + (ax ? (px ? 1 : -1) : 0) + (ay ? (py ? ox : -ox) : 0) + (az ? (pz ? oxy : -oxy) : 0);
    /* Even sites (sub-grid 0): the corner f + [t >= 0] on the axes other than c, f on c; then f + 1 on c. */
    BOX_INDEX_T sx = 1, sy = (BOX_INDEX_T)nx, sz = (BOX_INDEX_T)nx * ny;
    BOX_INDEX_T e1 = ((BOX_INDEX_T)(fz + BOX_PAD + ((!kz && pz) ? 1 : 0)) * ny + (fy + BOX_PAD + ((!ky && py) ? 1 : 0))) * nx +
              (fx + BOX_PAD + ((!kx && px) ? 1 : 0));
    BOX_INDEX_T e2 = e1 + (kx ? sx : 0) + (ky ? sy : 0) + (kz ? sz : 0);
    return w1 * (float)odd[o1] + w2 * (float)odd[o2] + w3 * (float)vol[e1] + w4 * (float)vol[e2];
}
#endif

#ifdef DELAUNAY
/* The FCC lattice's linear interpolation on its Delaunay cells (lattice_volume.fcc_delaunay_cell), in
 * the cubic frame (a, b, c) = (x + y, x - y, sqrt(2) z) of the layered lattice, where the sites are the
 * integer points of even sum. The point's unit cube is mirrored (g = 1 - f where its first corner is
 * not a site) so that its sites are S1 (0,1,1), S2 (1,0,1), S3 (1,1,0), S4 (0,0,0) and its other
 * corners, H1 (1,0,0), H2 (0,1,0), H3 (0,0,1), H4 (1,1,1), the centres of octahedra. With d_j the L1
 * distance to H_j (opposite S_j), m the nearest and D = max(1 - d_m, 0) (0 in the tetrahedron):
 * S_j weighs (d_j - 1)/2 - D/3, S_m 5D/6 more, and the octahedron's three vertices beyond the cube,
 * H_m + (2 H_m,a - 1) e_a, D/6 each: the tetrahedron's barycentric weights, or the octahedron's
 * max(+-d_a, 0) + (1 - |d|_1)/6, in one expression. 7 sites a sample, no branch. */
ALWAYS_INLINE float fcc_delaunay(__global const VOXEL_T *vol, int nx, int ny, int nz, float x, float y, float z,
                                 __constant float *P)
{
    x = MINF(MAXF(x, P[P_LO] - 1.0f), P[P_HI] + 1.0f);
    y = MINF(MAXF(y, P[P_LO + 1] - 1.0f), P[P_HI + 1] + 1.0f);
    z = MINF(MAXF(z, P[P_LO + 2] - 1.0f), P[P_HI + 2] + 1.0f);
    float a = x + y, b = x - y, c = 1.41421356f * z;
    int ia = ifloor(a), ib = ifloor(b), ic = ifloor(c);
    bool flip = ((ia + ib + ic) & 1) != 0;
    float gx = a - (float)ia, gy = b - (float)ib, gz = c - (float)ic;
    gx = flip ? 1.0f - gx : gx;
    gy = flip ? 1.0f - gy : gy;
    gz = flip ? 1.0f - gz : gz;
    float s = gx + gy + gz;
    float d1 = s + 1.0f - 2.0f * gx, d2 = s + 1.0f - 2.0f * gy, d3 = s + 1.0f - 2.0f * gz, d4 = 3.0f - s;
    /* Any two of the d_j sum to 2 or more, so at most one is below 1: the octahedron's m, with
     * D = 1 - d_m; in a tetrahedron none is and D = 0. D_j = max(1 - d_j, 0) is D at j = m and 0
     * elsewhere, so the weights need no m. */
    float D1 = MAXF(1.0f - d1, 0.0f), D2 = MAXF(1.0f - d2, 0.0f), D3 = MAXF(1.0f - d3, 0.0f), D4 = MAXF(1.0f - d4, 0.0f);
    float D = D1 + D2 + D3 + D4, c0 = -0.5f - D / 3.0f;
    float w1 = 0.5f * d1 + c0 + (5.0f / 6.0f) * D1;
    float w2 = 0.5f * d2 + c0 + (5.0f / 6.0f) * D2;
    float w3 = 0.5f * d3 + c0 + (5.0f / 6.0f) * D3;
    float w4 = 0.5f * d4 + c0 + (5.0f / 6.0f) * D4;
    /* Cube offsets back in the unmirrored frame: o -> 1 - o where flipped. The cube's corner S4 is a
     * site: the others are steps from it. The layers come padded by 2 BOX_PAD layers and BOX_PAD sites
     * of copies on every side (the host's _padded_box_volume), so no index is clamped: the copies are
     * what clamping each index to its own sub-grid (the layers of its parity) reads. */
    int fl = flip ? 1 : 0, sg = flip ? -1 : 1;
    int A = ia + fl, B = ib + fl, C = ic + fl, q = 1 - 2 * (C & 1);
    __global const VOXEL_T *s4 = vol + ((BOX_INDEX_T)(C + 2 * BOX_PAD) * ny + (BOX_INDEX_T)(((A - B - (C & 1)) >> 1) + BOX_PAD)) *
                                          nx + (BOX_INDEX_T)(((A + B - (C & 1)) >> 1) + BOX_PAD);
    /* S1 (0, 1, 1), S2 (1, 0, 1) and S3 (1, 1, 0) as offsets from S4. The layered storage
     * (lattice_volume._fcc_sites) puts site (a, b, c) at layer c, row (a - b - p) / 2, column
     * (a + b - p) / 2 with p = c & 1, so a step (da, db, dc) changes the row and column by halves of
     * da -+ db - dp, dp the change of parity: q (+-1, from C's parity) where dc is odd. */
    int h = (sg - q) >> 1;
    BOX_INDEX_T layer = (BOX_INDEX_T)sg * ny;
    BOX_INDEX_T k1 = (layer + ((-sg - q) >> 1)) * nx + h, k2 = (layer + h) * nx + h, k3 = sg;
    float v = w1 * (float)s4[k1] + w2 * (float)s4[k2] + w3 * (float)s4[k3] + w4 * (float)s4[0];
    /* The octahedron's vertex beyond the cube along axis a, H_m + (2 H_m,a - 1) e_a, is the site
     * H_m with a toggled (a corner of the cube) stepped by twice e_a, away from H_m: steps of two
     * along one axis are the same in every layer (E_a below, sign by sg). H_m is (1,0,0), (0,1,0),
     * (0,0,1) or (1,1,1); in a tetrahedron (weight 0) H4's, so that every site read is one. */
    int o1 = D1 > 0.0f, o2 = D2 > 0.0f, o3 = D3 > 0.0f;
    BOX_INDEX_T ex = (BOX_INDEX_T)sg * (nx + 1), ey = (BOX_INDEX_T)sg * (1 - nx), ez = (BOX_INDEX_T)sg * 2 * nx * ny;
    BOX_INDEX_T kx = o1 ? ex : (o2 ? k3 - ex : (o3 ? k2 - ex : k1 + ex));
    BOX_INDEX_T ky = o1 ? k3 - ey : (o2 ? ey : (o3 ? k1 - ey : k2 + ey));
    BOX_INDEX_T kz = o1 ? k2 - ez : (o2 ? k1 - ez : (o3 ? ez : k3 + ez));
    float outer = (float)s4[kx] + (float)s4[ky] + (float)s4[kz];
    return v + (D / 6.0f) * outer;
}
#endif

ALWAYS_INLINE float field_sample(__global const VOXEL_T *vol, int nx, int ny, int nz, float x, float y, float z,
                                 __constant float *P)
{
#ifdef BOX
    return bcc_box(vol, nx, ny, nz, x, y, z, P);
#elif defined(DELAUNAY)
    return fcc_delaunay(vol, nx, ny, nz, x, y, z, P);
#elif defined(GAUSSIAN)
    float acc = 0.0f, wsum = 0.0f;
    gaussian_subgrid(vol, nx, ny, nz, 0.0f, 0.0f, 0.0f, x, y, z, P, &acc, &wsum);
#if LATTICE_SUBGRIDS == 2
    gaussian_subgrid(vol + (long)nx * ny * nz, (int)P[P_LAT_N1], (int)P[P_LAT_N1 + 1], (int)P[P_LAT_N1 + 2],
                     P[P_LAT_OFF1], P[P_LAT_OFF1 + 1], P[P_LAT_OFF1 + 2], x, y, z, P, &acc, &wsum);
#endif
    return acc / wsum; /* no site within reach: NaN, which shows nothing */
#else
    float isx = 1.0f / P[P_LAT_STEP], isy = 1.0f / P[P_LAT_STEP + 1], isz = 1.0f / P[P_LAT_STEP + 2];
    float v = sample_trilinear(vol, nx, ny, nz, x * isx, y * isy, z * isz);
#if LATTICE_SUBGRIDS == 2
    v = 0.5f * (v + sample_trilinear(vol + (long)nx * ny * nz, (int)P[P_LAT_N1], (int)P[P_LAT_N1 + 1], (int)P[P_LAT_N1 + 2],
                                     (x - P[P_LAT_OFF1]) * isx, (y - P[P_LAT_OFF1 + 1]) * isy, (z - P[P_LAT_OFF1 + 2]) * isz));
#endif
    return v;
#endif
}

/* Central differences one lattice unit either side: twice the gradient in index space. */
ALWAYS_INLINE float3 field_gradient_x2(__global const VOXEL_T *vol, int nx, int ny, int nz, float x, float y, float z,
                                       __constant float *P)
{
    return (float3)(field_sample(vol, nx, ny, nz, x + 1.0f, y, z, P) - field_sample(vol, nx, ny, nz, x - 1.0f, y, z, P),
                    field_sample(vol, nx, ny, nz, x, y + 1.0f, z, P) - field_sample(vol, nx, ny, nz, x, y - 1.0f, z, P),
                    field_sample(vol, nx, ny, nz, x, y, z + 1.0f, P) - field_sample(vol, nx, ny, nz, x, y, z - 1.0f, P));
}
#else
#define field_sample(vol, nx, ny, nz, x, y, z, P) sample_trilinear(vol, nx, ny, nz, x, y, z)
#define field_gradient_x2(vol, nx, ny, nz, x, y, z, P) index_gradient_x2(vol, nx, ny, nz, x, y, z)
#endif

#ifdef SHADOWS
#include "lighting.cl"
#endif

#ifdef SHADING
/* c^shininess for a cosine c in [0, 1]. pow is a library call on CPU devices and was half of a
 * shaded sample's cost. With SPECULAR_TABLE (shininess up to 64): linear interpolation in the table
 * the host filled (P_SPECULAR: P_SPECULAR_N entries at c = k / (P_SPECULAR_N - 1)), within 5e-4 of
 * pow; above, where the table's error grows with the square of the shininess, exp2 and log2. */
ALWAYS_INLINE float power_of_cosine(float c, __constant float *P)
{
#ifdef SPECULAR_TABLE
    float s = MINF(MAXF(c, 0.0f), 1.0f) * (float)(P_SPECULAR_N - 1);
    int k = MINF((int)s, P_SPECULAR_N - 2);
    float fr = s - (float)k;
    return P[P_SPECULAR + k] + fr * (P[P_SPECULAR + k + 1] - P[P_SPECULAR + k]);
#else
    float shine = P[P_SHINE];
    return (c > 0.0f) ? exp2(shine * log2(c)) : ((shine > 0.0f) ? 0.0f : 1.0f); /* 0^0 = 1 as pow */
#endif
}
#endif

/* What a ray has gathered so far: premultiplied colour, opacity, samples taken; with
 * PREINTEGRATED also the scalar at the front of segment front_i (the last segment's back), so a
 * run of segments that continues the previous one does not sample its front again. */
typedef struct {
    float r, g, b, a;
    int taken;
    int front_i;
    float front;
} Accumulated;

/* The ray's constants: origin and direction in index space, segments of length `step` from
 * t_enter to t_exit, the transfer function's table, and (with SHADING) the lights in LPS. */
typedef struct {
    float o[3], d[3];
    float t_enter, t_exit, step, inv_step, ert;
    float tf_lo, tf_scale, tf_top;
#ifdef SHADING
    float3 to_eye, second, h2, a0, a1, a2;
#endif
#ifdef SHADOWS
    __global const ushort *light; /* the lighting volume */
#endif
} Ray;

#ifdef PREINTEGRATED
/* The pre-integrated segment of a full step from scalar `front` to `back`: premultiplied colour and
 * opacity, bilinear in the (front, back) table of pre_n x pre_n entries over the transfer function's
 * range (front along the rows). */
ALWAYS_INLINE float4 preintegrated_segment(float front, float back, __global const float4 *pre, int pre_n,
                                           float lo, float scale)
{
    float top = (float)(pre_n - 1);
    float u = MINF(MAXF((front - lo) * scale, 0.0f), top), v = MINF(MAXF((back - lo) * scale, 0.0f), top);
    int i = MINF((int)u, pre_n - 2), j = MINF((int)v, pre_n - 2);
    float fu = u - (float)i, fv = v - (float)j;
    __global const float4 *row = pre + (long)i * pre_n + j;
    float4 r0 = row[0] + fv * (row[1] - row[0]);
    float4 r1 = row[pre_n] + fv * (row[pre_n + 1] - row[pre_n]);
    return r0 + fu * (r1 - r0);
}
#endif

/* Composite segments i .. i_end - 1 front to back (each classified at its midpoint, or with
 * PREINTEGRATED from its two ends; the last one shortened to t_exit with its opacity corrected).
 * Returns the segment to go on from: i_end, or n_seg when the ray became opaque (early ray
 * termination). */
ALWAYS_INLINE int composite_segments(const Ray *ray, int i, int i_end, int n_seg, Accumulated *acc,
                                     __global const VOXEL_T *vol, int nx, int ny, int nz,
                                     __global const char4 *gradients,
                                     __global const float4 *tf, int tf_n,
                                     __global const float4 *pre, int pre_n, __constant float *P)
{
#ifdef PREINTEGRATED
    /* The scalar at the first segment's front (kept from the run before when it ended there);
     * each segment's back is the next one's front. */
    if (i >= i_end) return i_end;
    float front = acc->front;
    if (acc->front_i != i) {
        float t0 = ray->t_enter + (float)i * ray->step;
        front = field_sample(vol, nx, ny, nz, ray->o[0] + t0 * ray->d[0], ray->o[1] + t0 * ray->d[1],
                             ray->o[2] + t0 * ray->d[2], P);
        ++acc->taken;
    }
#endif
    for (; i < i_end; ++i) {
        float ta = ray->t_enter + (float)i * ray->step;
        float tb = MINF(ta + ray->step, ray->t_exit);
        float tm = 0.5f * (ta + tb);
        float px_ = ray->o[0] + tm * ray->d[0], py_ = ray->o[1] + tm * ray->d[1], pz_ = ray->o[2] + tm * ray->d[2];
#ifdef PREINTEGRATED
        float back = field_sample(vol, nx, ny, nz, ray->o[0] + tb * ray->d[0], ray->o[1] + tb * ray->d[1],
                                  ray->o[2] + tb * ray->d[2], P);
        ++acc->taken;
        float4 seg = preintegrated_segment(front, back, pre, pre_n, ray->tf_lo, P[P_PRE_SCALE]);
        front = back;
        acc->front = back;
        acc->front_i = i + 1;
        float a = seg.w;
        if (!(a > 0.0f)) continue; /* (NaN opacity shows nothing) */
        /* The colour per unit opacity, so that a shortened last segment and shading treat it as a sample's. */
        float inv_a = 1.0f / a;
        float cr = seg.x * inv_a, cg = seg.y * inv_a, cb = seg.z * inv_a;
#else
        float value = field_sample(vol, nx, ny, nz, px_, py_, pz_, P);
        ++acc->taken;
        /* Opacity first; the colour is fetched only for samples that show. */
        float fr;
        int k = tf_entry(value, ray->tf_lo, ray->tf_scale, ray->tf_top, tf_n, &fr);
        float4 e0 = tf[k], e1 = tf[k + 1];
        float a = e0.w + fr * (e1.w - e0.w);
        if (!(a > 0.0f)) continue; /* (NaN opacity shows nothing) */
        float cr = e0.x + fr * (e1.x - e0.x);
        float cg = e0.y + fr * (e1.y - e0.y);
        float cb = e0.z + fr * (e1.z - e0.z);
#endif
        /* The last, shorter segment: its opacity corrected to its length (the colour stays). */
        if (tb - ta < ray->step) a = 1.0f - pow(1.0f - a, (tb - ta) * ray->inv_step);
#ifdef SHADOWS
        float3 to_light;
        float lt = light_transmittance(ray->light, px_, py_, pz_, P, &to_light);
#endif
#ifdef SHADING
#ifdef GRADIENT_VOLUME
        float3 gi = sample_gradient_volume(gradients, nx, ny, nz, px_, py_, pz_);
#else
        float3 gi = field_gradient_x2(vol, nx, ny, nz, px_, py_, pz_, P);
#endif
        /* LPS gradient = A^-T g_index: rows a0..a2 of A^-1 weighted by g. */
        float3 g = 0.5f * (gi.x * ray->a0 + gi.y * ray->a1 + gi.z * ray->a2);
        float gl2 = g.x * g.x + g.y * g.y + g.z * g.z;
        float3 n = (gl2 > 1e-24f) ? g * rsqrt(gl2) : ray->to_eye;
#ifdef SHADOWS
        /* The one light, reaching the sample through the volume. */
        float3 hv = ray->to_eye + to_light;
        float hl2 = hv.x * hv.x + hv.y * hv.y + hv.z * hv.z;
        hv = (hl2 > 1e-24f) ? hv * rsqrt(hl2) : ray->to_eye;
        float ndl = ABSF(n.x * to_light.x + n.y * to_light.y + n.z * to_light.z);
        float ndh = ABSF(n.x * hv.x + n.y * hv.y + n.z * hv.z);
        float lit = P[P_KA] + P[P_KD] * lt * ndl;
        float spec = P[P_KS] * lt * power_of_cosine(ndh, P);
#else
        float ndl1 = ABSF(n.x * ray->to_eye.x + n.y * ray->to_eye.y + n.z * ray->to_eye.z);
        float ndl2 = ABSF(n.x * ray->second.x + n.y * ray->second.y + n.z * ray->second.z);
        float ndh2 = ABSF(n.x * ray->h2.x + n.y * ray->h2.y + n.z * ray->h2.z);
        float w2 = P[P_W2];
        float lit = P[P_KA] + P[P_KD] * (ndl1 + w2 * ndl2);
        float spec = P[P_KS] * (power_of_cosine(ndl1, P) + w2 * power_of_cosine(ndh2, P));
#endif
        cr = cr * lit + spec;
        cg = cg * lit + spec;
        cb = cb * lit + spec;
#elif defined(SHADOWS)
        float lit = unshaded_light(lt, P);
        cr *= lit;
        cg *= lit;
        cb *= lit;
#endif
        float w = (1.0f - acc->a) * a;
        acc->r += w * cr;
        acc->g += w * cg;
        acc->b += w * cb;
        acc->a += w;
        if (acc->a >= ray->ert) return n_seg;
    }
    return i_end;
}

#ifdef ESS
/* Composite the ray's segments i_start .. i_stop - 1 brick by brick: walk the brick grid with a 3-D
 * DDA (Amanatides-Woo); per brick, sample every segment whose midpoint lies inside it, or pass it
 * when it is empty; from an empty brick at skip distance k > 1, jump out of the whole empty
 * cube of bricks within k - 1 and re-enter the grid there. */
ALWAYS_INLINE void composite_skipping_empty_bricks(const Ray *ray, int i_start, int i_stop, int n_seg, Accumulated *acc,
                                                   __global const VOXEL_T *vol, int nx, int ny, int nz,
                                                   __global const char4 *gradients,
                                                   __global const float4 *tf, int tf_n,
                                                   __global const float4 *pre, int pre_n, __constant float *P,
                                                   __global const uchar *brick_skip, int bnx, int bny, int bnz,
                                                   int brick)
{
    const float *o = ray->o, *d = ray->d;
    float fb = (float)brick;
    float inv_brick = 1.0f / fb;
    int bn[3] = {bnx, bny, bnz};
    float inv_d[3], t_delta[3], t_max[3];
    int b[3], sgn[3];
    for (int a = 0; a < 3; ++a) {
        inv_d[a] = (ABSF(d[a]) > 1e-30f) ? 1.0f / d[a] : 0.0f;
        sgn[a] = (inv_d[a] > 0.0f) ? 1 : ((inv_d[a] < 0.0f) ? -1 : 0);
        t_delta[a] = (sgn[a] != 0) ? fb * ABSF(inv_d[a]) : FAR_T;
    }
    float last = (float)(n_seg - 1);
    bool seed = true;
    int i = i_start;
    while (i < i_stop) {
        if (seed) {
            /* Find the brick of segment i's midpoint and its faces along the ray. */
            float ta0 = ray->t_enter + (float)i * ray->step;
            float tm = 0.5f * (ta0 + MINF(ta0 + ray->step, ray->t_exit));
            for (int a = 0; a < 3; ++a) {
                int bi = ifloor((o[a] + tm * d[a]) * inv_brick);
                b[a] = (bi < 0) ? 0 : ((bi > bn[a] - 1) ? bn[a] - 1 : bi);
                t_max[a] = (sgn[a] != 0) ? ((float)(b[a] + (sgn[a] > 0)) * fb - o[a]) * inv_d[a] : FAR_T;
            }
            seed = false;
        }
        int skip = brick_skip[(b[2] * bny + b[1]) * bnx + b[0]];
        if (skip > 1) {
            int r = skip - 1;
            float t_out = FAR_T;
            for (int a = 0; a < 3; ++a)
                if (sgn[a] != 0) t_out = MINF(t_out, ((float)(b[a] + ((sgn[a] > 0) ? r + 1 : -r)) * fb - o[a]) * inv_d[a]);
            float next = (t_out - ray->t_enter) * ray->inv_step - 0.5f; /* first midpoint past it: ceil(next) */
            if (next > (float)i) {
                i = (next > last) ? i_stop : MINF(iceil(next), i_stop);
                seed = true;
                continue;
            }
            /* No segment midpoint got past: treat it as one plain empty brick. */
        }
        /* Walk on through the bricks of this kind (a run of bricks to sample, or of empty
         * ones next to a non-empty one), then composite or pass the run's segments in one go:
         * a call per brick cost more than the samples when a step spans a brick. Beyond the grid
         * the edge brick stands for the outside (sampling clamps there too). */
        float t_leave;
        bool run_on;
        do {
            t_leave = MINF(t_max[0], MINF(t_max[1], t_max[2]));
            int ax = (t_max[0] <= t_max[1]) ? ((t_max[0] <= t_max[2]) ? 0 : 2) : ((t_max[1] <= t_max[2]) ? 1 : 2);
            int nb = b[ax] + sgn[ax];
            run_on = false;
            if (nb >= 0 && nb < bn[ax]) {
                b[ax] = nb;
                t_max[ax] += t_delta[ax];
                int next_skip = brick_skip[(b[2] * bny + b[1]) * bnx + b[0]];
                run_on = (skip == 0) ? (next_skip == 0) : (next_skip == 1);
            } else {
                t_max[ax] = FAR_T;
            }
        } while (run_on && t_leave < ray->t_exit);
        float next = (t_leave - ray->t_enter) * ray->inv_step - 0.5f;
        int i_end = (next > last) ? i_stop : MINF(MAXF(i, iceil(next)), i_stop);
        i = (skip == 0) ? composite_segments(ray, i, i_end, n_seg, acc, vol, nx, ny, nz, gradients, tf, tf_n, pre, pre_n, P)
                          : i_end;
        if (i >= n_seg) return; /* opaque: early ray termination */
    }
}
#endif

/* Pixel (px, py)'s ray: origin and direction in index space, its span through the volume's box
 * (t_exit <= t_enter on a miss) and the constants of its segments and transfer function. */
ALWAYS_INLINE void setup_ray(int px, int py, int width, int height, int tf_n, __constant float *P, Ray *ray)
{
    float u = ((float)px + 0.5f) / (float)width * 2.0f - 1.0f;
    float v = 1.0f - ((float)py + 0.5f) / (float)height * 2.0f;

    /* Ray in voxel index space: o + t d, t in mm; dw is its unit direction in LPS. */
    float *o = ray->o, *d = ray->d;
    float dw[3];
    if (P[P_ORTHO] > 0.5f) {
        for (int a = 0; a < 3; ++a) {
            o[a] = P[P_EYE + a] + u * P[P_R_IDX + a] + v * P[P_U_IDX + a];
            d[a] = P[P_F_IDX + a];
            dw[a] = P[P_F_W + a];
        }
    } else {
        for (int a = 0; a < 3; ++a) dw[a] = P[P_F_W + a] + u * P[P_R_W + a] + v * P[P_U_W + a];
        float inv = rsqrt(dw[0] * dw[0] + dw[1] * dw[1] + dw[2] * dw[2]);
        for (int a = 0; a < 3; ++a) {
            dw[a] *= inv;
            o[a] = P[P_EYE + a];
            d[a] = (P[P_F_IDX + a] + u * P[P_R_IDX + a] + v * P[P_U_IDX + a]) * inv;
        }
    }
    float2 span = box_interval(o, d, P);
    ray->t_enter = span.x;
    ray->t_exit = span.y;
    ray->step = P[P_STEP];
    ray->inv_step = 1.0f / ray->step;
    ray->ert = P[P_ERT];
    ray->tf_lo = P[P_TF_LO];
    ray->tf_scale = P[P_TF_SCALE];
    ray->tf_top = (float)(tf_n - 1);
#ifdef SHADING
    ray->to_eye = -(float3)(dw[0], dw[1], dw[2]);
    ray->second = -(float3)(P[P_CAM_UP], P[P_CAM_UP + 1], P[P_CAM_UP + 2]);
    ray->h2 = normalize(ray->to_eye + ray->second);
    ray->a0 = (float3)(P[P_AINV], P[P_AINV + 1], P[P_AINV + 2]);
    ray->a1 = (float3)(P[P_AINV + 3], P[P_AINV + 4], P[P_AINV + 5]);
    ray->a2 = (float3)(P[P_AINV + 6], P[P_AINV + 7], P[P_AINV + 8]);
#endif
}

#define TILE_PIXELS 16

/* The segments [x, y) a ray of pixel (px, py) samples: all of them, or with TILE_START from the first
 * whose midpoint may lie past its tile's start depth to the last whose midpoint may lie before its
 * end depth (one segment more each way against rounding); none where the tile shows nothing. Every
 * segment left out has its midpoint in empty bricks: it adds nothing. */
ALWAYS_INLINE int2 segment_range(const Ray *ray, int n_seg, int px, int py, __global const float2 *tile_span, int tiles_x)
{
#ifdef TILE_START
    float2 span = tile_span[(py / TILE_PIXELS) * tiles_x + px / TILE_PIXELS];
    if (!(span.x < FAR_T)) return (int2)(n_seg, n_seg);
    float a = MINF(MAXF((span.x - ray->t_enter) * ray->inv_step - 0.5f, -1.0f), (float)n_seg);
    float b = MINF(MAXF((span.y - ray->t_enter) * ray->inv_step - 0.5f, -1.0f), (float)n_seg);
    int first = MINF(MAXF(ifloor(a) - 1, 0), n_seg);
    return (int2)(first, MAXF(first, MINF(iceil(b) + 2, n_seg)));
#else
    return (int2)(0, n_seg);
#endif
}

/* The arguments of both kernels, declared once (the host sets them by name). */
#define RAYCAST_ARGS                                                                                  \
    __global const VOXEL_T *vol, int nx, int ny, int nz, __global const char4 *gradients,             \
        __global const float4 *tf, int tf_n, __global const float4 *pre, int pre_n,                   \
        __global const uchar *brick_skip, int bnx, int bny, int bnz, int brick, __constant float *P, \
        __global const float2 *tile_span, int tiles_x, __global const ushort *light, int width, int height, \
        __global float4 *image, __global int *sample_count

__kernel void raycast(RAYCAST_ARGS)
{
    int px = get_global_id(0), py = get_global_id(1);
    if (px >= width || py >= height) return;
    Ray ray;
    setup_ray(px, py, width, height, tf_n, P, &ray);
#ifdef SHADOWS
    ray.light = light;
#endif
    Accumulated acc = {0.0f, 0.0f, 0.0f, 0.0f, 0, -1, 0.0f};
    if (ray.t_exit > ray.t_enter) {
        int n_seg = iceil((ray.t_exit - ray.t_enter) / ray.step);
#ifdef ESS
        composite_skipping_empty_bricks(&ray, 0, n_seg, n_seg, &acc, vol, nx, ny, nz, gradients, tf, tf_n, pre, pre_n, P,
                                        brick_skip, bnx, bny, bnz, brick);
#else
        int2 range = segment_range(&ray, n_seg, px, py, tile_span, tiles_x);
        composite_segments(&ray, range.x, range.y, n_seg, &acc, vol, nx, ny, nz, gradients, tf, tf_n, pre, pre_n, P);
#endif
    }
    image[(long)py * width + px] = (float4)(acc.r, acc.g, acc.b, acc.a);
    sample_count[(long)py * width + px] = acc.taken;
}

#if !defined(LATTICE) && !defined(SHADING) && !defined(PREINTEGRATED) && !defined(ESS)
/* 16 neighbouring rays of a row per work-item in float16 lanes (CPU devices): the plain path only
 * (a Cartesian volume, unshaded, post-classified, no skipping; shadows read lane by lane), the same operations lane by lane,
 * so the same sample counts and the same image as raycast to float rounding (the two compile to
 * different instruction sequences: identical on most views, within 1.3e-6 on some; FP_CONTRACT OFF
 * did not make them identical). A lane goes on until its ray is done or opaque; the work-item until
 * all are. Indices are int: the host uses this kernel only for volumes under 2^31 voxels. */
__kernel void raycast_lanes(RAYCAST_ARGS)
{
    int first = get_global_id(0) * 16, py = get_global_id(1);
    if (py >= height || first >= width) return;
    float o_[3][16], d_[3][16], enter_[16], exit_[16];
    int n_seg_[16], first_[16];
    int n_max = 0, i_min = 1 << 30;
    Ray ray;
    for (int l = 0; l < 16; ++l) {
        int px = MINF(first + l, width - 1);
        setup_ray(px, py, width, height, tf_n, P, &ray);
        int n = (first + l < width && ray.t_exit > ray.t_enter) ? iceil((ray.t_exit - ray.t_enter) / ray.step) : 0;
        for (int a = 0; a < 3; ++a) {
            o_[a][l] = ray.o[a];
            d_[a][l] = ray.d[a];
        }
        enter_[l] = ray.t_enter;
        exit_[l] = ray.t_exit;
        int2 range = segment_range(&ray, n, px, py, tile_span, tiles_x);
        first_[l] = range.x;
        n_seg_[l] = range.y; /* the lane stops after its last segment that may show */
        n_max = MAXF(n_max, range.y);
        if (range.x < range.y) i_min = MINF(i_min, range.x);
    }
    float16 ox = vload16(0, o_[0]), oy = vload16(0, o_[1]), oz = vload16(0, o_[2]);
    float16 dx = vload16(0, d_[0]), dy = vload16(0, d_[1]), dz = vload16(0, d_[2]);
    float16 t_enter = vload16(0, enter_), t_exit = vload16(0, exit_);
    int16 n_seg = vload16(0, n_seg_), first_seg = vload16(0, first_);
    float step = ray.step, inv_step = ray.inv_step, ert = ray.ert;
    float tf_lo = ray.tf_lo, tf_scale = ray.tf_scale, tf_top = ray.tf_top;
    /* live: the lane's ray has segments left and is not opaque; alive: it samples segment i. */
    int16 live = n_seg > first_seg, taken = (int16)(0);
    float16 r_acc = (float16)(0.0f), g_acc = r_acc, b_acc = r_acc, acc = r_acc;
    for (int i = i_min; i < n_max; ++i) {
        live &= (int16)(i) < n_seg;
        if (!any16(live)) break;
        int16 alive = live & ((int16)(i) >= first_seg);
        if (!any16(alive)) continue;
        /* composite_segments' segment i, lane-wise. */
        float16 ta = t_enter + (float)i * step;
        float16 tb = MINV(ta + step, t_exit);
        float16 tm = 0.5f * (ta + tb);
        float16 x = ox + tm * dx, y = oy + tm * dy, z = oz + tm * dz;
        float16 value = sample_trilinear16(vol, nx, ny, nz, x, y, z, alive);
        taken -= alive; /* a true comparison is -1 per lane */
        Rgba16 col = classify16(tf, tf_n, value, tf_lo, tf_scale, tf_top, alive);
        float16 a = col.a;
        int16 hit = alive & (a > 0.0f);
        if (!any16(hit)) continue;
        /* The last, shorter segment: its opacity corrected to its length, lane by lane (once a ray). */
        int16 short_seg = hit & ((tb - ta) < step);
        if (any16(short_seg)) {
            float a_[16], len_[16];
            int m_[16];
            vstore16(a, 0, a_);
            vstore16(tb - ta, 0, len_);
            vstore16(short_seg, 0, m_);
            for (int l = 0; l < 16; ++l)
                if (m_[l]) a_[l] = 1.0f - pow(1.0f - a_[l], len_[l] * inv_step);
            a = vload16(0, a_);
        }
#ifdef SHADOWS
        {
            /* The light at each showing sample, lane by lane from the lighting volume. */
            float x_[16], y_[16], z_[16], lit_[16];
            int h_[16];
            vstore16(x, 0, x_);
            vstore16(y, 0, y_);
            vstore16(z, 0, z_);
            vstore16(hit, 0, h_);
            for (int l = 0; l < 16; ++l) {
                float3 to_light;
                lit_[l] = h_[l] ? unshaded_light(light_transmittance(light, x_[l], y_[l], z_[l], P, &to_light), P) : 0.0f;
            }
            float16 lit = vload16(0, lit_);
            col.r *= lit;
            col.g *= lit;
            col.b *= lit;
        }
#endif
        float16 w = hit ? (1.0f - acc) * a : (float16)(0.0f);
        r_acc += w * col.r;
        g_acc += w * col.g;
        b_acc += w * col.b;
        acc += w;
        live &= ~(hit & (acc >= ert));
    }
    float out_[4][16];
    int count_[16];
    vstore16(r_acc, 0, out_[0]);
    vstore16(g_acc, 0, out_[1]);
    vstore16(b_acc, 0, out_[2]);
    vstore16(acc, 0, out_[3]);
    vstore16(taken, 0, count_);
    long row = (long)py * width;
    for (int l = 0; l < 16 && first + l < width; ++l) {
        image[row + first + l] = (float4)(out_[0][l], out_[1][l], out_[2][l], out_[3][l]);
        sample_count[row + first + l] = count_[l];
    }
}
#endif

#ifdef CELLS
/* One cell of a volume store (renderers/_bricked.py; render_cells_reference is its float64 definition):
 * the rays of its footprint rectangle take the segments whose midpoints lie in the cell,
 * sampling the cell's buffer (its voxels and ghost voxels, `first` the volume index of its first
 * one; it sits in slot `slot` of the device's pool of cells), and composite them onto what the layers
 * before left in `image` (premultiplied RGBA).
 *
 * A segment belongs to the cell whose half-open box [cell_lo, cell_hi) holds its midpoint (the
 * outer faces at +-FAR_T). The first and last of a ray's segments in the cell come from where the
 * ray enters and leaves that box, computed in the volume's index space from the same planes a
 * neighbour computes them from, so that each segment is taken by exactly one cell; the last,
 * shorter segment of the ray (its midpoint short of the full step's) is placed by its own midpoint. */
/* One pixel's ray through one cell (the body of raycast_cells). */
ALWAYS_INLINE void cast_cell_ray(int px, int py, __global const VOXEL_T *slots, int slot, int slot_voxels, int nx, int ny,
                                 int nz, float first_x, float first_y, float first_z, float lo_x, float lo_y, float lo_z,
                                 float hi_x, float hi_y, float hi_z, __global const float4 *tf, int tf_n,
                                 __constant float *P, int width, int height, __global float4 *image,
                                 __global int *sample_count, __global const uchar *brick_skip, int bricks, int brick)
{
    if (px >= width || py >= height) return;
    long pixel = (long)py * width + px;
    Ray ray;
    setup_ray(px, py, width, height, tf_n, P, &ray);
    if (!(ray.t_exit > ray.t_enter)) return;
    float4 before = image[pixel];
    if (before.w >= ray.ert) return;
    int n_seg = iceil((ray.t_exit - ray.t_enter) / ray.step);
    /* The ray's interval in the cell's box, in volume index space. */
    float lo[3] = {lo_x, lo_y, lo_z}, hi[3] = {hi_x, hi_y, hi_z};
    float t_in = -FAR_T, t_out = FAR_T;
    for (int a = 0; a < 3; ++a) {
        if (ABSF(ray.d[a]) < 1e-30f) {
            if (ray.o[a] < lo[a] || ray.o[a] >= hi[a]) return;
        } else {
            float ta = (lo[a] - ray.o[a]) / ray.d[a], tb = (hi[a] - ray.o[a]) / ray.d[a];
            t_in = MAXF(t_in, MINF(ta, tb));
            t_out = MINF(t_out, MAXF(ta, tb));
        }
    }
    /* Nothing of the ray's span in the volume inside the box (an outer cell's box runs to infinity,
     * also behind the eye): no write at all, for the cells of a layer share a launch, and another cell
     * of the layer may be compositing this pixel right now. */
    if (!(t_out > t_in) || t_out <= ray.t_enter || t_in >= ray.t_exit) return;
    /* Segments i0 .. i1 - 1 of the full ones (0 .. n_seg - 2): nominal midpoints t_enter + (i + 1/2) step. */
    float last = (float)(n_seg - 1);
    float a_ = (t_in - ray.t_enter) * ray.inv_step - 0.5f, b_ = (t_out - ray.t_enter) * ray.inv_step - 0.5f;
    int i0 = (a_ <= 0.0f) ? 0 : ((a_ > last) ? n_seg - 1 : iceil(a_));
    int i1 = (b_ <= 0.0f) ? 0 : ((b_ > last) ? n_seg - 1 : iceil(b_));
    /* The last segment, by its own midpoint. */
    float ta_last = ray.t_enter + last * ray.step;
    float tm_last = 0.5f * (ta_last + ray.t_exit);
    bool owns_last = true;
    for (int a = 0; a < 3; ++a) {
        float m = ray.o[a] + tm_last * ray.d[a];
        owns_last = owns_last && (m >= lo[a]) && (m < hi[a]);
    }
    /* Sample the cell's buffer: the ray in its index space. */
    ray.o[0] -= first_x;
    ray.o[1] -= first_y;
    ray.o[2] -= first_z;
    Accumulated acc = {before.x, before.y, before.z, before.w, 0, -1, 0.0f};
    __global const VOXEL_T *cell = slots + (long)slot * slot_voxels; /* this cell's slot of the device pool */
#ifdef ESS
    /* The cell's own bricks (`bricks` a side of `brick` voxels over its buffer; slot `slot` of brick_skip):
     * empty ones passed, as the in-core caster passes the volume's. */
    composite_skipping_empty_bricks(&ray, i0, MAXF(i0, i1), n_seg, &acc, cell, nx, ny, nz, 0, tf, tf_n, 0, 2, P,
                                    brick_skip + (long)slot * bricks * bricks * bricks, bricks, bricks, bricks, brick);
    int next = (acc.a >= ray.ert) ? n_seg : i1;
#else
    int next = composite_segments(&ray, i0, MAXF(i0, i1), n_seg, &acc, cell, nx, ny, nz, 0, tf, tf_n, 0, 2, P);
#endif
    if (owns_last && next < n_seg) composite_segments(&ray, n_seg - 1, n_seg, n_seg, &acc, cell, nx, ny, nz, 0, tf, tf_n, 0, 2, P);
    /* Only the cell that took a segment of this ray writes it: no two cells of a layer hold a segment
     * of one ray (their Manhattan distances rise along it), so the writes of a launch never collide. */
    if (acc.taken > 0) {
        image[pixel] = (float4)(acc.r, acc.g, acc.b, acc.a);
        sample_count[pixel] += acc.taken;
    }
}

/* All cells of a layer in one launch (a launch costs about as much as a small cell's rays on a CPU
 * device): work-item (x, y, k) is pixel (x, y) of cell k's footprint; each cell's parameters come from
 * the `cells` table, CELL_FIELDS ints a cell: slot, first (x, y, z), footprint x0, y0, x1, y1 (inclusive),
 * and the box's faces as float bits, lo (x, y, z), hi (x, y, z). */
#define CELL_FIELDS 14
#define RAYCAST_CELLS_ARGS                                                                                 \
    __global const VOXEL_T *slots, int slot_voxels, int nx, int ny, int nz, __global const int *cells,        \
        __global const float4 *tf, int tf_n, __constant float *P, int width, int height,                      \
        __global float4 *image, __global int *sample_count, __global const uchar *brick_skip, int bricks,      \
        int brick

__kernel void raycast_cells(RAYCAST_CELLS_ARGS)
{
    __global const int *c = cells + (long)get_global_id(2) * CELL_FIELDS;
    int px = c[4] + get_global_id(0), py = c[5] + get_global_id(1);
    if (px > c[6] || py > c[7]) return;
    cast_cell_ray(px, py, slots, c[0], slot_voxels, nx, ny, nz, (float)c[1], (float)c[2], (float)c[3],
                  as_float(c[8]), as_float(c[9]), as_float(c[10]), as_float(c[11]), as_float(c[12]), as_float(c[13]),
                  tf, tf_n, P, width, height, image, sample_count, brick_skip, bricks, brick);
}

/* Empty-space skipping inside the cells, on the device where the cells are: a slot's min-max bricks
 * (build_minmax_bricks's definition: brick b covers voxels b*brick .. (b+1)*brick inclusive, clamped to
 * the buffer) when a cell is copied in, and their classes for the frame's transfer function. A brick is
 * empty when no table entry over [floor(lo), ceil(hi)] has opacity (`nonzero`: the table's running count
 * of entries with opacity > 0, tf_n + 1 long), taken one entry wider each side than the host's float64
 * classify_bricks so that float32 rounding can only sample a brick, never skip a non-empty one. */
ALWAYS_INLINE uchar brick_is_empty(float2 range, float table_lo, float table_scale, int tf_n, __global const int *nonzero)
{
    /* Clamped as floats before the conversion: a float past int's range (a huge value, or the +-FAR_T of
     * a brick of NaN voxels) has no defined int. A NaN range is never empty. */
    if (isnan(range.x) || isnan(range.y)) return 0;
    float top = (float)(tf_n - 1);
    int i_lo = (int)clamp(floor((range.x - table_lo) * table_scale) - 1.0f, 0.0f, top);
    int i_hi = (int)clamp(ceil((range.y - table_lo) * table_scale) + 1.0f, 0.0f, top);
    return (uchar)(i_lo <= i_hi && nonzero[i_hi + 1] - nonzero[i_lo] == 0);
}

/* Work-item (b, k): brick b of slot fresh[k], filled just now. */
__kernel void cell_brick_ranges(__global const VOXEL_T *slots, int slot_voxels, int nx, int ny, int nz,
                                __global const int *fresh, int bricks, int brick, float table_lo, float table_scale,
                                int tf_n, __global const int *nonzero, __global float2 *ranges, __global uchar *brick_skip)
{
    int b = get_global_id(0), per_slot = bricks * bricks * bricks;
    if (b >= per_slot) return;
    long slot = fresh[get_global_id(1)];
    int bx = b % bricks, by = (b / bricks) % bricks, bz = b / (bricks * bricks);
    __global const VOXEL_T *cell = slots + slot * slot_voxels;
    float lo = FAR_T, hi = -FAR_T;
    for (int z = bz * brick; z <= min(bz * brick + brick, nz - 1); ++z)
        for (int y = by * brick; y <= min(by * brick + brick, ny - 1); ++y) {
            __global const VOXEL_T *row = cell + ((long)z * ny + y) * nx;
            for (int x = bx * brick; x <= min(bx * brick + brick, nx - 1); ++x) {
                float v = (float)row[x];
                lo = MINF(lo, v);
                hi = MAXF(hi, v);
            }
        }
    float2 range = (float2)(lo, hi);
    ranges[slot * per_slot + b] = range;
    brick_skip[slot * per_slot + b] = brick_is_empty(range, table_lo, table_scale, tf_n, nonzero);
}

/* Work-item (b, k): brick b of slot held[k] classified again (another transfer function or step). */
__kernel void classify_cell_bricks(__global const int *held, int bricks, float table_lo, float table_scale, int tf_n,
                                   __global const int *nonzero, __global const float2 *ranges, __global uchar *brick_skip)
{
    int b = get_global_id(0), per_slot = bricks * bricks * bricks;
    if (b >= per_slot) return;
    long i = (long)held[get_global_id(1)] * per_slot + b;
    brick_skip[i] = brick_is_empty(ranges[i], table_lo, table_scale, tf_n, nonzero);
}

#endif
