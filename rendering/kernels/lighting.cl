/* The lighting volume (dissertation §3.2): the light's transmittance on a grid aligned with the
 * light, built by one kernel with one work-item per light ray, and read back by the view rays.
 * Included by raycast.cl with SHADOWS defined (its parameter block, sampling and table helpers);
 * rendering/_lighting.py defines the grid (light_grid) and the float64 reference.
 *
 * Grid coordinates (s, t, r) of a point with light-frame coordinates q (mm, P_LIGHT_M / P_LIGHT_C):
 * directional light (P_LIGHT_MODE 0): q itself, the light travelling along +q_z; point light at the
 * frame's origin: r = |q|, (s, t) = (q_b, q_c) / q_a on the cube face of axis a (frustum, mode 1: the
 * +z face only; cube, mode 2: faces 2a (+) and 2a + 1 (-)). Cell (face, k, j, i), at
 * lo + (i, j, k) * spacing, holds the transmittance from the light to that point as a half float,
 * i fastest.
 *
 *   LIGHT_ESS defined: brick_skip (the view's min-max bricks for the same transfer function) marks
 *             empty bricks, where a light ray takes no sample.
 */

/* A light ray ends when less than this share of its light is left (under a quarter of an 8-bit level
 * of any colour it lights): the cells beyond are in full shadow. */
#define LIGHT_DARK 1e-3f

/* Face a's axes: (a, a + 1, a + 2) mod 3 hold (major, s, t). */
ALWAYS_INLINE void face_direction(int face, int faces, float s, float t, float *v)
{
    int a = (faces == 1) ? 2 : face >> 1;
    float sign = (faces == 1 || (face & 1) == 0) ? 1.0f : -1.0f;
    v[a] = sign;
    v[(a + 1) % 3] = s;
    v[(a + 2) % 3] = t;
}

#ifdef LIGHT_ESS
/* brick_skip at index-space point (x, y, z): 0 in a brick with something to show, else the
 * chessboard distance in bricks to the nearest such brick (clamped to the brick grid). */
ALWAYS_INLINE int brick_skip_at(__global const uchar *brick_skip, int bnx, int bny, int bnz, float inv_brick, float x,
                                float y, float z)
{
    int bx = MINF(MAXF(ifloor(x * inv_brick), 0), bnx - 1);
    int by = MINF(MAXF(ifloor(y * inv_brick), 0), bny - 1);
    int bz = MINF(MAXF(ifloor(z * inv_brick), 0), bnz - 1);
    return brick_skip[((long)bz * bny + by) * bnx + bx];
}
#endif

#define LIGHT_RAYS_ARGS                                                                               \
    __global const VOXEL_T *vol, int nx, int ny, int nz, __global const float4 *light_tf, int tf_n,   \
        __global const uchar *brick_skip, int bnx, int bny, int bnz, int brick, __constant float *P, \
        __global ushort *light

/* One light ray per work-item (i, j, face): from the light (or the grid's first slice) through
 * every slice, storing the transmittance at each; the segments between slices are sampled at their
 * midpoints with the table's opacity for their length (light_tf). */
__kernel void light_rays(LIGHT_RAYS_ARGS)
{
    int i = get_global_id(0), j = get_global_id(1), face = get_global_id(2);
    int ns = (int)P[P_LIGHT_N], nt = (int)P[P_LIGHT_N + 1], nr = (int)P[P_LIGHT_N + 2];
    int faces = (int)P[P_LIGHT_N + 3];
    if (i >= ns || j >= nt || face >= faces) return;
    float s = P[P_LIGHT_LO] + (float)i * P[P_LIGHT_D];
    float t = P[P_LIGHT_LO + 1] + (float)j * P[P_LIGHT_D + 1];
    float r_lo = P[P_LIGHT_LO + 2], dr = P[P_LIGHT_D + 2];
    /* The ray in the light frame, q(r) = q0 + r dq, then in index space. */
    float q0[3], dq[3];
    if (P[P_LIGHT_MODE] < 0.5f) {
        q0[0] = s; q0[1] = t; q0[2] = 0.0f;
        dq[0] = 0.0f; dq[1] = 0.0f; dq[2] = 1.0f;
    } else {
        face_direction(face, faces, s, t, dq);
        float inv = rsqrt(dq[0] * dq[0] + dq[1] * dq[1] + dq[2] * dq[2]);
        for (int a = 0; a < 3; ++a) {
            dq[a] *= inv;
            q0[a] = 0.0f;
        }
    }
    float p0[3], dp[3];
    for (int a = 0; a < 3; ++a) {
        __constant float *row = P + P_LIGHT_MINV + 3 * a;
        p0[a] = P[P_LIGHT_O_IDX + a] + row[0] * q0[0] + row[1] * q0[1] + row[2] * q0[2];
        dp[a] = row[0] * dq[0] + row[1] * dq[1] + row[2] * dq[2];
    }
    long stride = (long)ns * nt;
    __global ushort *cell = light + (long)face * nr * stride + (long)j * ns + i; /* cell k at cell[k * stride] */
    float tf_lo = P[P_TF_LO], tf_scale = P[P_TF_SCALE], tf_top = (float)(tf_n - 1);
    float transmittance = 1.0f;
    /* Between two cells, P_LIGHT_SUB segments of dr / P_LIGHT_SUB (at most a voxel: a coarse grid
     * still sees a thin wall), each sampled at its midpoint. */
    int sub = (int)P[P_LIGHT_SUB];
    float h = dr / (float)sub;
    float inv_brick = 1.0f / (float)brick;
    /* Where the ray crosses the box that holds every sample with opacity (P_LIGHT_BOX_LO/HI, within
     * the volume's box): outside it the light passes unattenuated, and no sample is taken. */
    float2 span = box_span(p0, dp, P + P_LIGHT_BOX_LO, P + P_LIGHT_BOX_HI, -FAR_T);
    float r_in = (span.y >= span.x) ? span.x : FAR_T, r_out = (span.y >= span.x) ? span.y : -FAR_T;
    /* Cells before the ray reaches that box keep all the light; from the cell past it on, the light
     * left is stored unchanged. */
    int k_in = (r_in < FAR_T) ? (int)MINF(MAXF(floor((r_in - r_lo) / dr) - 1.0f, 0.0f), (float)nr) : nr;
    int k_out = (r_in < FAR_T) ? (int)MINF(MAXF(ceil((r_out - r_lo) / dr) + 1.0f, 0.0f), (float)nr) : 0;
    int k = 0;
    for (; k < k_in; ++k) vstore_half(1.0f, k * stride, cell);
#ifdef LIGHT_ESS
    /* An empty brick at chessboard distance d from the nearest non-empty one (brick_skip) leaves the
     * ray (d - 1) bricks of empty space at least, whichever way it goes: that many mm over the
     * fastest axis's index rate, whole cells of it passed without a sample. */
    float fastest = MAXF(ABSF(dp[0]), MAXF(ABSF(dp[1]), ABSF(dp[2])));
    float leap_cells_per_brick = (float)brick / MAXF(fastest * dr, 1e-30f);
#endif
    while (k < nr) {
        vstore_half(transmittance, k * stride, cell);
        if (!(transmittance > LIGHT_DARK) || k >= k_out) {
            /* In full shadow, or past the box: the rest of the ray holds what is left. */
            float rest = (transmittance > LIGHT_DARK) ? transmittance : 0.0f;
            for (++k; k < nr; ++k) vstore_half(rest, k * stride, cell);
            break;
        }
        float r_k = r_lo + (float)k * dr;
#ifdef LIGHT_ESS
        {
            int d = brick_skip_at(brick_skip, bnx, bny, bnz, inv_brick, p0[0] + r_k * dp[0], p0[1] + r_k * dp[1],
                                  p0[2] + r_k * dp[2]);
            int leap = (d > 1) ? (int)((float)(d - 1) * leap_cells_per_brick) : 0;
            if (leap > 0) {
                /* Cells k .. k + leap - 1 cross only empty bricks: the light is unchanged up to k + leap. */
                int last = MINF(k + leap, nr);
                for (int j = k + 1; j < last; ++j) vstore_half(transmittance, j * stride, cell);
                k = last;
                continue;
            }
        }
#endif
        for (int m = 0; m < sub; ++m) {
            float rm = r_k + ((float)m + 0.5f) * h;
            if (rm < r_in || rm > r_out) continue; /* outside the box: nothing attenuates */
            float x = p0[0] + rm * dp[0], y = p0[1] + rm * dp[1], z = p0[2] + rm * dp[2];
#ifdef LIGHT_ESS
            if (brick_skip_at(brick_skip, bnx, bny, bnz, inv_brick, x, y, z) > 0) continue; /* empty: no opacity */
#endif
            float value = field_sample(vol, nx, ny, nz, x, y, z, P);
            float fr;
            int e = tf_entry(value, tf_lo, tf_scale, tf_top, tf_n, &fr);
            float a = light_tf[e].w + fr * (light_tf[e + 1].w - light_tf[e].w);
            if (a > 0.0f) transmittance *= 1.0f - a;
        }
        ++k;
    }
}

/* The light's transmittance at index-space point (x, y, z), trilinear in the lighting volume; and
 * (to_light) the unit direction towards the light in LPS, for shading. */
ALWAYS_INLINE float light_transmittance(__global const ushort *light, float x, float y, float z, __constant float *P,
                                        float3 *to_light)
{
    float q[3];
    for (int a = 0; a < 3; ++a) {
        __constant float *row = P + P_LIGHT_M + 3 * a;
        q[a] = P[P_LIGHT_C + a] + row[0] * x + row[1] * y + row[2] * z;
    }
    int faces = (int)P[P_LIGHT_N + 3];
    float g[3];
    int face = 0;
    __constant float *rot = P + P_LIGHT_ROT;
    if (P[P_LIGHT_MODE] < 0.5f) {
        g[0] = q[0]; g[1] = q[1]; g[2] = q[2];
        *to_light = -(float3)(rot[6], rot[7], rot[8]);
    } else {
        float len = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]);
        int a = 2;
        if (faces > 1) {
            float ax = ABSF(q[0]), ay = ABSF(q[1]), az = ABSF(q[2]);
            a = (ax >= ay && ax >= az) ? 0 : ((ay >= az) ? 1 : 2);
            face = 2 * a + ((q[a] < 0.0f) ? 1 : 0);
        }
        float major = MAXF(ABSF(q[a]), 1e-30f);
        g[0] = q[(a + 1) % 3] / major;
        g[1] = q[(a + 2) % 3] / major;
        g[2] = len;
        float inv = (len > 0.0f) ? -1.0f / len : 0.0f; /* towards the light: -q / |q|, in LPS */
        *to_light = inv * (float3)(rot[0] * q[0] + rot[3] * q[1] + rot[6] * q[2],
                                   rot[1] * q[0] + rot[4] * q[1] + rot[7] * q[2],
                                   rot[2] * q[0] + rot[5] * q[1] + rot[8] * q[2]);
    }
    int n[3] = {(int)P[P_LIGHT_N], (int)P[P_LIGHT_N + 1], (int)P[P_LIGHT_N + 2]};
    int c0[3];
    float f[3];
    for (int a = 0; a < 3; ++a) {
        float u = MINF(MAXF((g[a] - P[P_LIGHT_LO + a]) * P[P_LIGHT_INV_D + a], 0.0f), (float)(n[a] - 1));
        c0[a] = MINF((int)u, MAXF(n[a] - 2, 0));
        f[a] = u - (float)c0[a];
    }
    long di = (n[0] > 1) ? 1 : 0, dj = (n[1] > 1) ? (long)n[0] : 0, dk = (n[2] > 1) ? (long)n[0] * n[1] : 0;
    long base = (((long)face * n[2] + c0[2]) * n[1] + c0[1]) * n[0] + c0[0];
    float v000 = vload_half(base, light), v100 = vload_half(base + di, light);
    float v010 = vload_half(base + dj, light), v110 = vload_half(base + dj + di, light);
    float v001 = vload_half(base + dk, light), v101 = vload_half(base + dk + di, light);
    float v011 = vload_half(base + dk + dj, light), v111 = vload_half(base + dk + dj + di, light);
    float a00 = v000 + f[0] * (v100 - v000), a10 = v010 + f[0] * (v110 - v010);
    float a01 = v001 + f[0] * (v101 - v001), a11 = v011 + f[0] * (v111 - v011);
    float b0 = a00 + f[1] * (a10 - a00), b1 = a01 + f[1] * (a11 - a01);
    return b0 + f[2] * (b1 - b0);
}

/* An unshaded sample's share of its colour under light T: ambient + (1 - ambient) T. */
ALWAYS_INLINE float unshaded_light(float transmittance, __constant float *P)
{
    return P[P_LIGHT_AMBIENT] + (1.0f - P[P_LIGHT_AMBIENT]) * transmittance;
}

/* T at n index-space points (x, y, z) (tests and tools: OpenCLRayCaster.light_transmittance). */
__kernel void light_at_points(__global const float *points, int n, __constant float *P, __global const ushort *light,
                              __global float *out)
{
    int i = get_global_id(0);
    if (i >= n) return;
    float3 to_light;
    out[i] = light_transmittance(light, points[3 * i], points[3 * i + 1], points[3 * i + 2], P, &to_light);
}
