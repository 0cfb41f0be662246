/* Front-to-back ray casting of a CC volume (see latticecad/rendering/scene.py for the
 * image definition; reference.py is the float64 version this kernel is tested against).
 *
 * Compile-time options (set by raycaster.py):
 *   VOXEL_T   voxel type in the buffer: uchar, char, ushort, short or float
 *   SHADING   defined: Blinn-Phong with gradients by central differences
 *   ESS       defined: skip min-max bricks classified empty for this transfer function;
 *             brick_skip holds each brick's chessboard distance (in bricks, capped at 255)
 *             to the nearest non-empty brick, 0 for the non-empty ones
 *
 * Sampling is trilinear by hand from a plain buffer with 64-bit indices, so volumes of
 * more than 2^31 voxels address correctly.
 */

/* Stands for "no limit" in ray parameters; finite so fast-math builds keep it. */
#define FAR_T 3.0e38f

#ifndef VOXEL_T
#define VOXEL_T float
#endif

/* Layout of the __constant float parameter block; keep in step with raycaster.py. */
#define P_EYE 0       /* 3: eye (perspective) or view centre (orthographic), voxel index space */
#define P_F_IDX 3     /* 3: forward, index space (per mm) */
#define P_R_IDX 6     /* 3: half-width vector of the image plane, index space */
#define P_U_IDX 9     /* 3: half-height vector, index space */
#define P_F_W 12      /* 3: forward, LPS */
#define P_R_W 15      /* 3: half-width vector, LPS */
#define P_U_W 18      /* 3: half-height vector, LPS */
#define P_AINV 21     /* 9: inverse of the index-to-LPS matrix, row major */
#define P_LO 30       /* 3: box low corner, index space */
#define P_HI 33       /* 3: box high corner */
#define P_STEP 36     /* step in mm */
#define P_ERT 37      /* early ray termination threshold */
#define P_ORTHO 38    /* 1: orthographic */
#define P_TF_LO 39    /* scalar at table entry 0 */
#define P_TF_SCALE 40 /* (n - 1) / (hi - lo) */
#define P_KA 41
#define P_KD 42
#define P_KS 43
#define P_SHINE 44
#define P_W2 45       /* intensity of the second light */
#define P_CAM_UP 46   /* 3: unit view-up, LPS */
#define P_COUNT 49

inline float voxel(__global const VOXEL_T *vol, long i) { return (float)vol[i]; }

inline float sample_trilinear(__global const VOXEL_T *vol, int nx, int ny, int nz, float3 p)
{
    /* Scalar code on purpose: PoCL vectorises float3 arithmetic poorly here. */
    float x = clamp(p.x, 0.0f, (float)(nx - 1));
    float y = clamp(p.y, 0.0f, (float)(ny - 1));
    float z = clamp(p.z, 0.0f, (float)(nz - 1));
    int x0 = min((int)x, max(nx - 2, 0));
    int y0 = min((int)y, max(ny - 2, 0));
    int z0 = min((int)z, max(nz - 2, 0));
    float fx = x - (float)x0, fy = y - (float)y0, fz = z - (float)z0;
    long dx = (nx > 1) ? 1 : 0;
    long dy = (ny > 1) ? (long)nx : 0;
    long dz = (nz > 1) ? (long)nx * (long)ny : 0;
    __global const VOXEL_T *c = vol + ((long)z0 * (long)ny + (long)y0) * (long)nx + (long)x0;
    float c00 = voxel(c, 0) + fx * (voxel(c, dx) - voxel(c, 0));
    float c10 = voxel(c, dy) + fx * (voxel(c, dy + dx) - voxel(c, dy));
    float c01 = voxel(c, dz) + fx * (voxel(c, dz + dx) - voxel(c, dz));
    float c11 = voxel(c, dz + dy) + fx * (voxel(c, dz + dy + dx) - voxel(c, dz + dy));
    float c0 = c00 + fy * (c10 - c00), c1 = c01 + fy * (c11 - c01);
    return c0 + fz * (c1 - c0);
}

inline float3 vec3_at(__constant float *P, int i) { return (float3)(P[i], P[i + 1], P[i + 2]); }

/* Entry and exit of the box, t >= 0; axis-parallel rays without NaN. */
inline float2 box_interval(float3 o, float3 d, float3 lo, float3 hi)
{
    float t0 = 0.0f, t1 = FAR_T;
    float oa[3] = {o.x, o.y, o.z}, da[3] = {d.x, d.y, d.z};
    float la[3] = {lo.x, lo.y, lo.z}, ha[3] = {hi.x, hi.y, hi.z};
    for (int a = 0; a < 3; ++a) {
        if (fabs(da[a]) < 1e-30f) {
            if (oa[a] < la[a] || oa[a] > ha[a]) return (float2)(1.0f, 0.0f);
        } else {
            float ta = (la[a] - oa[a]) / da[a], tb = (ha[a] - oa[a]) / da[a];
            t0 = fmax(t0, fmin(ta, tb));
            t1 = fmin(t1, fmax(ta, tb));
        }
    }
    return (float2)(t0, t1);
}

__kernel void raycast(__global const VOXEL_T *vol, int nx, int ny, int nz,
                      __global const float4 *tf, int tf_n,
                      __global const uchar *brick_skip, int bnx, int bny, int bnz, int brick,
                      __constant float *P, int width, int height,
                      __global float4 *image, __global int *sample_count)
{
    int px = get_global_id(0), py = get_global_id(1);
    if (px >= width || py >= height) return;
    float u = ((float)px + 0.5f) / (float)width * 2.0f - 1.0f;
    float v = 1.0f - ((float)py + 0.5f) / (float)height * 2.0f;

    float3 o, d, dw;
    if (P[P_ORTHO] > 0.5f) {
        o = vec3_at(P, P_EYE) + u * vec3_at(P, P_R_IDX) + v * vec3_at(P, P_U_IDX);
        d = vec3_at(P, P_F_IDX);
        dw = vec3_at(P, P_F_W);
    } else {
        dw = vec3_at(P, P_F_W) + u * vec3_at(P, P_R_W) + v * vec3_at(P, P_U_W);
        float inv = 1.0f / length(dw);
        dw *= inv;
        o = vec3_at(P, P_EYE);
        d = (vec3_at(P, P_F_IDX) + u * vec3_at(P, P_R_IDX) + v * vec3_at(P, P_U_IDX)) * inv;
    }
    float2 span = box_interval(o, d, vec3_at(P, P_LO), vec3_at(P, P_HI));
    float t_enter = span.x, t_exit = span.y;
    float step = P[P_STEP], ert = P[P_ERT];
    float tf_lo = P[P_TF_LO], tf_scale = P[P_TF_SCALE];
    float3 rgb = (float3)(0.0f);
    float acc = 0.0f;
    int taken = 0;
    if (t_exit > t_enter) {
        int n_seg = (int)ceil((t_exit - t_enter) / step);
#ifdef SHADING
        float3 to_eye = -dw;
        float3 second = -vec3_at(P, P_CAM_UP);
        float3 h2 = normalize(to_eye + second);
        float3 a0 = vec3_at(P, P_AINV), a1 = vec3_at(P, P_AINV + 3), a2 = vec3_at(P, P_AINV + 6);
#endif
        int i = 0;
#ifdef ESS
        /* Walk the brick grid with a 3-D DDA (Amanatides-Woo): per brick, sample every
         * segment whose midpoint lies inside it, or pass it when it is empty; from an
         * empty brick at skip distance k > 1, jump out of the whole empty cube of
         * bricks within k - 1 and re-enter the grid there. */
        float fb = (float)brick;
        float inv_brick = 1.0f / fb, inv_step = 1.0f / step;
        float od[3] = {o.x, o.y, o.z}, dd[3] = {d.x, d.y, d.z};
        int bn[3] = {bnx, bny, bnz};
        float inv_d[3], t_delta[3], t_max[3];
        int b[3], sgn[3];
        for (int a = 0; a < 3; ++a) {
            inv_d[a] = (fabs(dd[a]) > 1e-30f) ? 1.0f / dd[a] : 0.0f;
            sgn[a] = (inv_d[a] > 0.0f) ? 1 : ((inv_d[a] < 0.0f) ? -1 : 0);
            t_delta[a] = (sgn[a] != 0) ? fb * fabs(inv_d[a]) : FAR_T;
        }
        bool seed = true;
        while (i < n_seg) {
            if (seed) {
                /* Find the brick of segment i's midpoint and its faces along the ray. */
                float ta0 = t_enter + (float)i * step;
                float tm = 0.5f * (ta0 + fmin(ta0 + step, t_exit));
                for (int a = 0; a < 3; ++a) {
                    b[a] = clamp((int)floor((od[a] + tm * dd[a]) * inv_brick), 0, bn[a] - 1);
                    t_max[a] = (sgn[a] != 0) ? ((float)(b[a] + (sgn[a] > 0)) * fb - od[a]) * inv_d[a] : FAR_T;
                }
                seed = false;
            }
            int skip = brick_skip[(b[2] * bny + b[1]) * bnx + b[0]];
            if (skip > 1) {
                int r = skip - 1;
                float t_out = FAR_T;
                for (int a = 0; a < 3; ++a)
                    if (sgn[a] != 0) t_out = fmin(t_out, ((float)(b[a] + ((sgn[a] > 0) ? r + 1 : -r)) * fb - od[a]) * inv_d[a]);
                float next = ceil((t_out - t_enter) * inv_step - 0.5f);
                if (next > (float)i) {
                    i = (next >= (float)n_seg) ? n_seg : (int)next;
                    seed = true;
                    continue;
                }
                /* No segment midpoint got past: treat it as one plain empty brick. */
            }
            float t_leave = fmin(t_max[0], fmin(t_max[1], t_max[2]));
            float next = ceil((t_leave - t_enter) * inv_step - 0.5f);
            int i_end = (next >= (float)n_seg) ? n_seg : max(i, (int)next);
            if (skip == 0) {
#else
        {
            int i_end = n_seg;
            {
#endif
            for (; i < i_end; ++i) {
                float ta = t_enter + (float)i * step;
                float tb = fmin(ta + step, t_exit);
                float3 p = o + (0.5f * (ta + tb)) * d;
                float value = sample_trilinear(vol, nx, ny, nz, p);
                ++taken;
                /* Opacity first; the colour is fetched only for samples that show. */
                float x = clamp((value - tf_lo) * tf_scale, 0.0f, (float)(tf_n - 1));
                int k = min((int)x, tf_n - 2);
                float fr = x - (float)k;
                float a = tf[k].w + fr * (tf[k + 1].w - tf[k].w);
                if (a > 0.0f) {
                    if (tb - ta < step) a = 1.0f - pow(1.0f - a, (tb - ta) / step);
                    float3 col = mix(tf[k].xyz, tf[k + 1].xyz, fr);
#ifdef SHADING
                    float gx = sample_trilinear(vol, nx, ny, nz, p + (float3)(1.0f, 0.0f, 0.0f)) -
                               sample_trilinear(vol, nx, ny, nz, p - (float3)(1.0f, 0.0f, 0.0f));
                    float gy = sample_trilinear(vol, nx, ny, nz, p + (float3)(0.0f, 1.0f, 0.0f)) -
                               sample_trilinear(vol, nx, ny, nz, p - (float3)(0.0f, 1.0f, 0.0f));
                    float gz = sample_trilinear(vol, nx, ny, nz, p + (float3)(0.0f, 0.0f, 1.0f)) -
                               sample_trilinear(vol, nx, ny, nz, p - (float3)(0.0f, 0.0f, 1.0f));
                    /* LPS gradient = A^-T g_index: rows a0..a2 of A^-1 weighted by g. */
                    float3 g = 0.5f * (gx * a0 + gy * a1 + gz * a2);
                    float gl = length(g);
                    float3 n = (gl > 1e-12f) ? g / gl : to_eye;
                    float ndl1 = fabs(dot(n, to_eye)), ndl2 = fabs(dot(n, second)), ndh2 = fabs(dot(n, h2));
                    float w2 = P[P_W2], shine = P[P_SHINE];
                    col = col * (P[P_KA] + P[P_KD] * (ndl1 + w2 * ndl2)) +
                          P[P_KS] * (pow(ndl1, shine) + w2 * pow(ndh2, shine));
#endif
                    float w = (1.0f - acc) * a;
                    rgb += w * col;
                    acc += w;
                    if (acc >= ert) {
                        i = n_seg;
                        break;
                    }
                }
            }
            }
            i = max(i, i_end);
#ifdef ESS
            /* Step to the neighbouring brick through the nearest face; beyond the grid the
             * edge brick stands for the outside (sampling clamps there too). */
            int a = (t_max[0] <= t_max[1]) ? ((t_max[0] <= t_max[2]) ? 0 : 2) : ((t_max[1] <= t_max[2]) ? 1 : 2);
            int nb = b[a] + sgn[a];
            if (nb >= 0 && nb < bn[a]) {
                b[a] = nb;
                t_max[a] += t_delta[a];
            } else {
                t_max[a] = FAR_T;
            }
#endif
        }
    }
    image[(long)py * width + px] = (float4)(rgb, acc);
    sample_count[(long)py * width + px] = taken;
}
