/* Constrained ray casting for the electronic biopsy image (dissertation ch. 5.2).
 *
 * One ray per pixel, from a point on the colon wall along a given direction into the
 * wall: fixed steps (0.5 mm in the dissertation), at most max_steps of them (40: a 20 mm
 * layer), front-to-back compositing of a transfer function's colour and opacity, early
 * ray termination. With a lumen mask, a ray that has left the lumen stops when it enters
 * it again (the wall protrudes into the lumen at folds and polyps); samples in the lumen
 * before the ray first leaves it are skipped. Unshaded: the biopsy colours density.
 *
 * biopsy.py holds the float64 reference this kernel is tested against.
 *
 * Compile-time options: VOXEL_T (voxel type), LUMEN (defined: use the lumen mask),
 * SHADING (defined: two-sided Blinn-Phong with a headlight along each ray, on central-
 * difference gradients; for the opaque endoscopic view, where shape is all there is),
 * FIELD_T (defined: each ray's direction is not given but the unit gradient of the
 * field at its origin, the exact gradient of the field's trilinear interpolant, written
 * to direction_out; the wall's "constrained" rays along the tissue-fraction gradient).
 */

#include "common.cl"

/* Nearest voxel of (x, y, z), or -1 outside the grid. */
ALWAYS_INLINE long nearest_voxel(int nx, int ny, int nz, float x, float y, float z)
{
    int i = ifloor(x + 0.5f), j = ifloor(y + 0.5f), k = ifloor(z + 0.5f);
    if (i < 0 || j < 0 || k < 0 || i >= nx || j >= ny || k >= nz) return -1;
    return ((long)k * (long)ny + (long)j) * (long)nx + (long)i;
}

#ifdef FIELD_T
/* The gradient of the trilinear interpolant of field at index point (x, y, z), from the 8
 * voxels around it (the cell's corners; a one-voxel axis has no gradient), or false outside
 * [0, n - 1] on any axis. */
ALWAYS_INLINE bool trilinear_gradient(__global const FIELD_T *f, int nx, int ny, int nz, float x, float y, float z,
                                      float *gx, float *gy, float *gz)
{
    if (!(x >= 0.0f && y >= 0.0f && z >= 0.0f && x <= (float)(nx - 1) && y <= (float)(ny - 1) && z <= (float)(nz - 1)))
        return false;
    int x0 = MINF(ifloor(x), MAXF(nx - 2, 0)), y0 = MINF(ifloor(y), MAXF(ny - 2, 0)), z0 = MINF(ifloor(z), MAXF(nz - 2, 0));
    float fx = x - (float)x0, fy = y - (float)y0, fz = z - (float)z0;
    long dx = (nx > 1) ? 1 : 0;
    long dy = (ny > 1) ? (long)nx : 0;
    long dz = (nz > 1) ? (long)nx * (long)ny : 0;
    __global const FIELD_T *c = f + ((long)z0 * (long)ny + (long)y0) * (long)nx + (long)x0;
    float c000 = (float)c[0], c100 = (float)c[dx], c010 = (float)c[dy], c110 = (float)c[dy + dx];
    float c001 = (float)c[dz], c101 = (float)c[dz + dx], c011 = (float)c[dz + dy], c111 = (float)c[dz + dy + dx];
    float ex = 1.0f - fx, ey = 1.0f - fy, ez = 1.0f - fz;
    *gx = ((c100 - c000) * ey + (c110 - c010) * fy) * ez + ((c101 - c001) * ey + (c111 - c011) * fy) * fz;
    *gy = ((c010 - c000) * ex + (c110 - c100) * fx) * ez + ((c011 - c001) * ex + (c111 - c101) * fx) * fz;
    *gz = ((c001 - c000) * ex + (c101 - c100) * fx) * ey + ((c011 - c010) * ex + (c111 - c110) * fx) * fy;
    return true;
}
#endif

__kernel void biopsy(__global const VOXEL_T *vol, int nx, int ny, int nz,
                     __global const float4 *tf, int tf_n, float tf_lo, float tf_scale,
                     __global const uchar *lumen,
                     __global const float *origin, __global const float *direction, int n_rays,
                     __constant float *frame, float step_mm, int max_steps, float ert,
                     float ka, float kd, float ks, float shine, float start_offset_mm,
#ifdef FIELD_T
                     __global const FIELD_T *field, __global float *direction_out,
#endif
                     __global float4 *image, __global int *sample_count)
{
    int r = get_global_id(0);
    if (r >= n_rays) return;
    /* Origin and direction in LPS mm; frame = (origin of the grid (3), A^-1 row major (9))
     * takes them to voxel index space (x, y, z), the direction normalised to 1 mm. */
    __constant float *m = frame + 3;
    float px = origin[3 * r] - frame[0], py = origin[3 * r + 1] - frame[1], pz = origin[3 * r + 2] - frame[2];
    float ox = m[0] * px + m[1] * py + m[2] * pz, oy = m[3] * px + m[4] * py + m[5] * pz, oz = m[6] * px + m[7] * py + m[8] * pz;
#ifdef FIELD_T
    /* LPS gradient = A^-T g_index: rows of A^-1 weighted by g. NaN outside the grid. */
    float gx = NAN, gy = NAN, gz = NAN, wx = NAN, wy = NAN, wz = NAN;
    if (trilinear_gradient(field, nx, ny, nz, ox, oy, oz, &gx, &gy, &gz)) {
        wx = gx * m[0] + gy * m[3] + gz * m[6];
        wy = gx * m[1] + gy * m[4] + gz * m[7];
        wz = gx * m[2] + gy * m[5] + gz * m[8];
    }
#else
    float wx = direction[3 * r], wy = direction[3 * r + 1], wz = direction[3 * r + 2];
#endif
    float wl2 = wx * wx + wy * wy + wz * wz;
    float r_acc = 0.0f, g_acc = 0.0f, b_acc = 0.0f, acc = 0.0f;
    int taken = 0;
    /* NaN (an uncovered pixel) or a zero direction: an empty ray, counted as -1 samples. */
#ifdef FIELD_T
    bool valid = (px == px) && (py == py) && (pz == pz) && (wl2 == wl2) && (wl2 > 1e-24f); /* |g| > 1e-12: not flat */
#else
    bool valid = (px == px) && (py == py) && (pz == pz) && (wl2 == wl2) && (wl2 > 0.0f);
#endif
    float inv = valid ? rsqrt(wl2) : 0.0f;
    wx *= inv;
    wy *= inv;
    wz *= inv;
#ifdef FIELD_T
    direction_out[3 * r] = valid ? wx : NAN;
    direction_out[3 * r + 1] = valid ? wy : NAN;
    direction_out[3 * r + 2] = valid ? wz : NAN;
#endif
    float dx = m[0] * wx + m[1] * wy + m[2] * wz, dy = m[3] * wx + m[4] * wy + m[5] * wz, dz = m[6] * wx + m[7] * wy + m[8] * wz;
    /* Start the ray start_offset_mm before its point, back along it. */
    ox -= start_offset_mm * dx;
    oy -= start_offset_mm * dy;
    oz -= start_offset_mm * dz;
    float tf_top = (float)(tf_n - 1);
    bool left_lumen = false;
    for (int k = 0; valid && k < max_steps; ++k) {
        float t = ((float)k + 0.5f) * step_mm;
        float x = ox + t * dx, y = oy + t * dy, z = oz + t * dz;
        long at = nearest_voxel(nx, ny, nz, x, y, z);
        if (at < 0) break; /* left the volume */
#ifdef LUMEN
        if (lumen[at]) {
            if (left_lumen) break; /* re-entered the lumen */
            continue;
        }
        left_lumen = true;
#endif
        float value = sample_trilinear(vol, nx, ny, nz, x, y, z);
        ++taken;
        float fr;
        int e = tf_entry(value, tf_lo, tf_scale, tf_top, tf_n, &fr);
        float4 e0 = tf[e], e1 = tf[e + 1];
        float a = e0.w + fr * (e1.w - e0.w);
        if (a > 0.0f) {
            float w = (1.0f - acc) * a;
            float cr = e0.x + fr * (e1.x - e0.x), cg = e0.y + fr * (e1.y - e0.y), cb = e0.z + fr * (e1.z - e0.z);
#ifdef SHADING
            float3 gi = index_gradient_x2(vol, nx, ny, nz, x, y, z);
            float gx = gi.x, gy = gi.y, gz = gi.z;
            /* LPS gradient = A^-T g_index: rows of A^-1 weighted by g. */
            float nlx = 0.5f * (gx * m[0] + gy * m[3] + gz * m[6]);
            float nly = 0.5f * (gx * m[1] + gy * m[4] + gz * m[7]);
            float nlz = 0.5f * (gx * m[2] + gy * m[5] + gz * m[8]);
            float gl2 = nlx * nlx + nly * nly + nlz * nlz;
            /* The headlight looks along the ray: n . l = -n . w; a flat field faces the light. */
            float ndl = (gl2 > 1e-24f) ? ABSF(nlx * wx + nly * wy + nlz * wz) * rsqrt(gl2) : 1.0f;
            float lit = ka + kd * ndl, spec = ks * pow(ndl, shine);
            cr = cr * lit + spec;
            cg = cg * lit + spec;
            cb = cb * lit + spec;
#endif
            r_acc += w * cr;
            g_acc += w * cg;
            b_acc += w * cb;
            acc += w;
            if (acc >= ert) break;
        }
    }
    image[r] = (float4)(r_acc, g_acc, b_acc, acc);
    sample_count[r] = valid ? taken : -1;
}
