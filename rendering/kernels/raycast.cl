/* Front-to-back ray casting of a CC volume (see latticecad/rendering/scene.py for the
 * image definition; reference.py is the float64 version this kernel is tested against).
 *
 * Compile-time options (set by raycaster.py):
 *   VOXEL_T   voxel type in the buffer: uchar, char, ushort, short or float
 *   SHADING   defined: Blinn-Phong with gradients by central differences
 *   ESS       defined: skip min-max bricks classified empty for this transfer function
 *
 * Sampling is trilinear by hand from a plain buffer with 64-bit indices, so volumes of
 * more than 2^31 voxels address correctly.
 */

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
    p = clamp(p, (float3)(0.0f), (float3)((float)(nx - 1), (float)(ny - 1), (float)(nz - 1)));
    int x0 = min((int)p.x, max(nx - 2, 0));
    int y0 = min((int)p.y, max(ny - 2, 0));
    int z0 = min((int)p.z, max(nz - 2, 0));
    float fx = p.x - (float)x0, fy = p.y - (float)y0, fz = p.z - (float)z0;
    long dx = (nx > 1) ? 1 : 0;
    long dy = (ny > 1) ? (long)nx : 0;
    long dz = (nz > 1) ? (long)nx * (long)ny : 0;
    long b = ((long)z0 * (long)ny + (long)y0) * (long)nx + (long)x0;
    float c000 = voxel(vol, b), c100 = voxel(vol, b + dx);
    float c010 = voxel(vol, b + dy), c110 = voxel(vol, b + dy + dx);
    float c001 = voxel(vol, b + dz), c101 = voxel(vol, b + dz + dx);
    float c011 = voxel(vol, b + dz + dy), c111 = voxel(vol, b + dz + dy + dx);
    float c00 = mix(c000, c100, fx), c10 = mix(c010, c110, fx);
    float c01 = mix(c001, c101, fx), c11 = mix(c011, c111, fx);
    return mix(mix(c00, c10, fy), mix(c01, c11, fy), fz);
}

inline float4 classify(__global const float4 *tf, int tf_n, float lo, float scale, float v)
{
    float x = clamp((v - lo) * scale, 0.0f, (float)(tf_n - 1));
    int i0 = min((int)x, tf_n - 2);
    return mix(tf[i0], tf[i0 + 1], x - (float)i0);
}

inline float3 vec3_at(__constant float *P, int i) { return (float3)(P[i], P[i + 1], P[i + 2]); }

/* Entry and exit of the box, t >= 0; axis-parallel rays without NaN. */
inline float2 box_interval(float3 o, float3 d, float3 lo, float3 hi)
{
    float t0 = 0.0f, t1 = INFINITY;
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
                      __global const uchar *brick_class, int bnx, int bny, int bnz, int brick,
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
        for (int i = 0; i < n_seg;) {
            float ta = t_enter + (float)i * step;
            float tb = fmin(ta + step, t_exit);
            float3 p = o + (0.5f * (ta + tb)) * d;
#ifdef ESS
            int bx = clamp((int)floor(p.x / (float)brick), 0, bnx - 1);
            int by = clamp((int)floor(p.y / (float)brick), 0, bny - 1);
            int bz = clamp((int)floor(p.z / (float)brick), 0, bnz - 1);
            if (brick_class[((long)bz * bny + by) * bnx + bx] == 0) {
                /* Leave the brick: jump to the first segment whose midpoint lies beyond it. */
                float t_out = INFINITY;
                if (fabs(d.x) > 1e-30f) t_out = fmin(t_out, ((float)((d.x > 0.0f) ? bx + 1 : bx) * brick - o.x) / d.x);
                if (fabs(d.y) > 1e-30f) t_out = fmin(t_out, ((float)((d.y > 0.0f) ? by + 1 : by) * brick - o.y) / d.y);
                if (fabs(d.z) > 1e-30f) t_out = fmin(t_out, ((float)((d.z > 0.0f) ? bz + 1 : bz) * brick - o.z) / d.z);
                float next = ceil((t_out - t_enter) / step - 0.5f);
                i = (next > (float)n_seg) ? n_seg : max(i + 1, (int)next);
                continue;
            }
#endif
            float value = sample_trilinear(vol, nx, ny, nz, p);
            ++taken;
            float4 c = classify(tf, tf_n, tf_lo, tf_scale, value);
            float a = c.w;
            if (a > 0.0f) {
                if (tb - ta < step) a = 1.0f - pow(1.0f - a, (tb - ta) / step);
                float3 col = c.xyz;
#ifdef SHADING
                float gx = sample_trilinear(vol, nx, ny, nz, p + (float3)(1.0f, 0.0f, 0.0f)) -
                           sample_trilinear(vol, nx, ny, nz, p - (float3)(1.0f, 0.0f, 0.0f));
                float gy = sample_trilinear(vol, nx, ny, nz, p + (float3)(0.0f, 1.0f, 0.0f)) -
                           sample_trilinear(vol, nx, ny, nz, p - (float3)(0.0f, 1.0f, 0.0f));
                float gz = sample_trilinear(vol, nx, ny, nz, p + (float3)(0.0f, 0.0f, 1.0f)) -
                           sample_trilinear(vol, nx, ny, nz, p - (float3)(0.0f, 0.0f, 1.0f));
                /* LPS gradient = A^-T g_index: row vectors a0..a2 of A^-1 weighted by g. */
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
                if (acc >= ert) break;
            }
            ++i;
        }
    }
    image[(long)py * width + px] = (float4)(rgb, acc);
    sample_count[(long)py * width + px] = taken;
}
