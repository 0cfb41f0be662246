// Diffuse photon tracing on the FCC lattice's links (dissertation §4.4); the definition is
// rendering/renderers/_photons.py (trace_diffuse_photons_reference), which this follows step for step.
//
// One work-item per photon: its start on the light's rectangle or in a point light's cone, the site
// nearest to where it meets the medium (eq. 4.2-4.8), its entry link from its direction's barycentric
// weights on the cuboctahedron (eq. 4.10), then from site to site
// along the links (Table 4.1): counted at each site with its link, Russian roulette (eq. 4.11),
// a new link from the phase table's row on scattering (eq. 4.13: phase_cdf).
//
// Draws are counter-based (draw(mix32(seed_hash ^ photon), counter)), the same hash as the reference's
// uniform_draws(seed, photon, counter).

#define LAYER_HEIGHT 0.70710678f  // FCC's vz.z: sqrt(2)/2 (links one unit long)

enum { MISSED = 0, ABSORBED = 1, ESCAPED = 2, STOPPED = 3 };

inline uint mix32(uint x) {  // Wellons' lowbias32
    x ^= x >> 16;
    x *= 0x7feb352dU;
    x ^= x >> 15;
    x *= 0x846ca68bU;
    x ^= x >> 16;
    return x;
}

// A photon's draws: its stream mix32(seed_hash ^ photon), hashed once, then each counter's number.
inline float draw(uint stream, uint counter) {  // [0, 1) on a 2^-24 grid
    return (float)(mix32(stream ^ counter) >> 8) * 5.9604645e-8f;
}


inline int sample_cdf(__constant const float *cdf, float xi) {  // the first entry above xi (12 of them)
    int k = 0;
    for (int t = 0; t < 11; ++t) k += (xi >= cdf[t]);
    return k;
}

// Eq. 4.2-4.8: the site nearest to p (links, grid frame): the closer of the two layers' rounded sites
// (ties: the upper). It may lie outside the lattice: p is then outside the medium.
inline int3 nearest_site(float3 p) {
    const float kz = p.z / LAYER_HEIGHT;
    const int k0 = (int)floor(kz);
    int best_i = 0, best_j = 0, best_k = 0;
    float best_d2 = INFINITY;
    for (int layer = 0; layer < 2; ++layer) {
        const int kk = k0 + layer;
        const float shift = (kk & 1) ? 0.5f : 0.0f;
        const float xl = p.x - shift, yl = p.y - shift;
        const int ii = (int)floor(xl + 0.5f), jj = (int)floor(yl + 0.5f);
        const float dz = (kz - (float)kk) * LAYER_HEIGHT;
        const float d2 = (xl - ii) * (xl - ii) + (yl - jj) * (yl - jj) + dz * dz;
        if (!(best_d2 < d2)) { best_i = ii; best_j = jj; best_k = kk; best_d2 = d2; }
    }
    return (int3)(best_i, best_j, best_k);
}

inline bool in_lattice(int3 s, int ni, int nj, int nk) {
    return s.x >= 0 && s.x < ni && s.y >= 0 && s.y < nj && s.z >= 0 && s.z < nk;
}

// Where the ray o + t d enters and leaves the box [lo, hi] (t_near may be negative; a miss: far <= near).
// An axis-parallel ray gives +-inf on that axis: its slab is all or nothing (fmin/fmax drop a NaN).
inline float2 ray_box(float3 o, float3 d, float3 lo, float3 hi) {
    const float3 inv = 1.0f / d;
    const float3 t0 = (lo - o) * inv, t1 = (hi - o) * inv;
    const float3 tmin = fmin(t0, t1), tmax = fmax(t0, t1);
    return (float2)(fmax(fmax(tmin.x, tmin.y), tmin.z), fmin(fmin(tmax.x, tmax.y), tmax.z));
}

// Eq. 4.10: the entry link for direction d (unit) drawn by xi from the barycentric weights of the point
// where d leaves the cuboctahedron of the link vectors (the reference's fcc_link_weights).
inline int entry_link(float3 d, float xi, __constant const float *face_normal, __constant const float *face_offset,
                      __constant const int *face_links, __constant const float *link_vectors) {
    int face = 0;
    float best = -INFINITY;
    for (int f = 0; f < 14; ++f) {
        const float score = (face_normal[3 * f] * d.x + face_normal[3 * f + 1] * d.y + face_normal[3 * f + 2] * d.z)
                            / face_offset[f];
        if (score > best) { best = score; face = f; }
    }
    const float3 n = (float3)(face_normal[3 * face], face_normal[3 * face + 1], face_normal[3 * face + 2]);
    const float3 v = d * (face_offset[face] / dot(d, n));
    const int count = face_links[4 * face + 3] < 0 ? 3 : 4;
    float3 corner[4];
    for (int t = 0; t < count; ++t) {
        const int l = face_links[4 * face + t];
        corner[t] = (float3)(link_vectors[3 * l], link_vectors[3 * l + 1], link_vectors[3 * l + 2]);
    }
    float area[4], w[4], total = 0.0f;
    for (int t = 0; t < count; ++t) area[t] = 0.5f * length(cross(corner[t] - v, corner[(t + 1) % count] - v));
    for (int k = 0; k < count; ++k) {
        w[k] = 1.0f;
        for (int t = 0; t < count; ++t)
            if (t != (k + count - 1) % count && t != k) w[k] *= area[t];
        total += w[k];
    }
    // Drawn in the order of the links' numbers, as the reference's cumulative sum over all 12 runs.
    float cdf = 0.0f;
    for (int l = 0; l < 11; ++l) {
        for (int k = 0; k < count; ++k)
            if (face_links[4 * face + k] == l) cdf += w[k] / total;
        if (xi < cdf) return l;
    }
    return 11;
}

// The light's argument block, shared by both tracers (the host's _Emission, in the grid frame, mm).
#define LIGHT_ARGS                                                                                     \
    int light_kind, /* 0: a directional light's rectangle; 1: a point light's cone; 2: an area light */ \
        int ni, int nj, int nk, float unit_mm, float box_lo_x, float box_lo_y, float box_lo_z,          \
        float box_hi_x, float box_hi_y, float box_hi_z, float corner_x, float corner_y, float corner_z, \
        float u_x, float u_y, float u_z, float w_x, float w_y, float w_z, float dir_x, float dir_y,      \
        float dir_z, float pos_x, float pos_y, float pos_z, float axis_x, float axis_y, float axis_z,   \
        float e1_x, float e1_y, float e1_z, float e2_x, float e2_y, float e2_z, float cos_max,          \
        uint seed_hash, /* mix32(seed) */                                                               \
        __global const uint *order, /* the photons in the order work-items take them */                 \
        uint n_photons, uint max_steps, float entry_step_mm, float entry_min_depth

// A photon's start and direction (the reference's _Emission.start): on the directional light's
// rectangle, at the point light in its cone, or on the area light.
#define PHOTON_START(stream, o, d)                                                                     \
    do {                                                                                               \
        const float xu = draw(stream, 0u), xw = draw(stream, 1u);                                     \
        const float3 on_rectangle = (float3)(corner_x, corner_y, corner_z) + xu * (float3)(u_x, u_y, u_z) \
                                    + xw * (float3)(w_x, w_y, w_z);                                    \
        if (light_kind == 0) {                                                                         \
            d = (float3)(dir_x, dir_y, dir_z);                                                         \
            o = on_rectangle;                                                                          \
        } else {                                                                                       \
            /* About the axis: a point light's cone (cos uniform down to cos_max) or, on the area     \
             * light, cosine-weighted about its normal (sin^2 uniform). */                             \
            const bool area = light_kind == 2;                                                         \
            const float cos_t = area ? sqrt(fmax(1.0f - draw(stream, 0xFFFFFFF0u), 0.0f))           \
                                     : 1.0f - xu * (1.0f - cos_max);                                   \
            const float phi = 6.283185307f * (area ? draw(stream, 0xFFFFFFF1u) : xw);              \
            const float sin_t = sqrt(fmax(1.0f - cos_t * cos_t, 0.0f));                               \
            d = cos_t * (float3)(axis_x, axis_y, axis_z)                                               \
                + sin_t * (cos(phi) * (float3)(e1_x, e1_y, e1_z) + sin(phi) * (float3)(e2_x, e2_y, e2_z)); \
            o = area ? on_rectangle : (float3)(pos_x, pos_y, pos_z);                                   \
        }                                                                                              \
    } while (0)

// Follow the exact ray o + s d (mm) to the medium (the reference's _entry): the first sample, every
// entry_step_mm from where it enters the box, whose nearest site (eq. 4.2-4.8; ties: the upper layer)
// has an optical depth of entry_min_depth a link or more. Returns whether one was met; its site and s.
inline bool enter_medium(float3 o, float3 d, float3 box_lo, float3 box_hi, __global const float *sigma_t,
                         __global const float *empty_reach, int ni, int nj, int nk, float unit_mm,
                         float entry_step_mm, float entry_min_depth, int3 *site, float *s_entry) {
    const float2 span = ray_box(o, d, box_lo, box_hi);
    const float near = span.x, far = span.y;
    if (!(far > fmax(near, 0.0f))) return false;
    const float step_links = entry_step_mm / unit_mm;
    for (int m = 0;;) {
        const float s = fmax(near, 0.0f) + (m + 0.5f) * entry_step_mm;
        if (!(s < far)) return false;
        const int3 at = nearest_site((o + s * d) / unit_mm);
        if (!in_lattice(at, ni, nj, nk)) { ++m; continue; }  // outside the sites' cells
        const size_t flat = ((size_t)at.z * nj + at.y) * ni + at.x;
        if (sigma_t[flat] * unit_mm >= entry_min_depth) {
            *site = at;
            *s_entry = s;
            return true;
        }
        // Leap over the samples that cannot meet the medium (the reference visits each; none is a hit).
        m += max(1, (int)floor(empty_reach[flat] / step_links));
    }
}

// Table 4.1: each link's (di, dj, dk); on a diagonal link (dk != 0) the layer's parity adds to di and dj.
__constant int DI[12] = {1, 0, 0, -1, 0, -1, 0, -1, 0, -1, 0, -1};
__constant int DJ[12] = {0, 1, 0, 0, -1, -1, 0, 0, -1, -1, -1, 0};
__constant int DK[12] = {0, 0, 1, 1, 1, 1, -1, -1, -1, -1, 0, 0};

__kernel void trace_photons(
    __global const float2 *roulette,   // (nk, nj, ni): per site, the probabilities (absorbed, any event) a link
    __global const float *sigma_t,     // sigma_a + sigma_s, 1/mm (where the medium begins)
    __global const float *empty_reach, // per site: links the entry march may leap (PhotonMedium.empty_reach_links)
    __global volatile uint *counts,    // (nk, nj, ni, 12)
    __global uchar *outcome,           // per photon: MISSED, ABSORBED, ESCAPED, STOPPED
    __global uint *scattered,          // per photon: scattering events
    __global uint *visited,            // per photon: sites counted
    __constant const float *phase_cdf, // (12, 12) cumulative rows
    __constant const float *face_normal,   // the cuboctahedron's 14 faces: unit normals (14, 3),
    __constant const float *face_offset,   // their distances from the centre (14,),
    __constant const int *face_links,      // their links counter-clockwise (14, 4; -1 pads a triangle)
    __constant const float *link_vectors,  // (12, 3), Table 4.1
    LIGHT_ARGS)
{
    const uint g = get_global_id(0);
    if (g >= n_photons) return;
    const uint photon = order[g];
    const uint stream = mix32(seed_hash ^ photon);
    float3 o, d;
    PHOTON_START(stream, o, d);
    scattered[g] = 0u;
    visited[g] = 0u;
    int3 entry;
    float s_entry = 0.0f;
    if (!enter_medium(o, d, (float3)(box_lo_x, box_lo_y, box_lo_z), (float3)(box_hi_x, box_hi_y, box_hi_z), sigma_t,
                      empty_reach, ni, nj, nk, unit_mm, entry_step_mm, entry_min_depth, &entry, &s_entry)) {
        outcome[g] = MISSED;
        return;
    }
    int i = entry.x, j = entry.y, k = entry.z;
    int link = entry_link(d, draw(stream, 2u), face_normal, face_offset, face_links, link_vectors);

    // The first flight follows the exact ray, a link's length a step, to the first scattering.
    bool flying = true;
    const float3 q0 = o + s_entry * d;
    float flown = 0.0f;
    uint n_scattered = 0u, step = 0u;
    uchar end = STOPPED;
    while (step < max_steps) {
        const size_t site = ((size_t)k * nj + j) * ni + i;
        atomic_inc(&counts[site * 12 + link]);
        const uint counter = 3u + 2u * step;
        const float xi = draw(stream, counter);
        const float2 p = roulette[site];
        ++step;
        if (xi < p.x) { end = ABSORBED; break; }
        if (xi < p.y) {
            link = sample_cdf(phase_cdf + 12 * link, draw(stream, counter + 1u));
            ++n_scattered;
            flying = false;
        }
        if (flying) {
            flown += 1.0f;
            const int3 at = nearest_site((q0 + (flown * unit_mm) * d) / unit_mm);
            if (!in_lattice(at, ni, nj, nk)) { end = ESCAPED; break; }  // it left the medium
            i = at.x; j = at.y; k = at.z;
            continue;
        }
        const int parity = k & 1;
        const int diagonal = DK[link] != 0;
        i += DI[link] + (diagonal ? parity : 0);
        j += DJ[link] + (diagonal ? parity : 0);
        k += DK[link];
        if (!in_lattice((int3)(i, j, k), ni, nj, nk)) { end = ESCAPED; break; }
    }
    outcome[g] = end;
    scattered[g] = n_scattered;
    visited[g] = step;
}

// ---------------------------------------------------------------------------------------------------
// Specular photons (§4.5; the definition is _specular_photons.py's trace_specular_photons_reference):
// exact directions stepped by step_links, events placed exactly within a step, each scattering stored
// (site, photon, event, quantised offset) in keys and its incoming direction's 16-bit code in dirs.

inline float3 site_position(int3 s) {  // eq. 4.1, links
    const float shift = (s.z & 1) ? 0.5f : 0.0f;
    return (float3)((float)s.x + shift, (float)s.y + shift, (float)s.z * LAYER_HEIGHT);
}

inline uint offset_code(float v, float reach) {  // 256 levels over [-reach, reach]
    return (uint)clamp(rint((v / reach + 1.0f) * 127.5f), 0.0f, 255.0f);
}

inline ushort direction_code(float3 w) {  // the polar angle's 8 bits, then the azimuth's
    const float theta = acos(clamp(w.z, -1.0f, 1.0f));
    float phi = atan2(w.y, w.x);
    if (phi < 0.0f) phi += 6.283185307f;
    const uint t = (uint)clamp(rint(theta / 3.14159265f * 255.0f), 0.0f, 255.0f);
    const uint p = ((uint)rint(phi / 6.283185307f * 256.0f)) & 255u;
    return (ushort)((t << 8) | p);
}

// A direction at angle acos(cos_t) from w and azimuth phi about it (the reference's _turn).
inline float3 turn(float3 w, float cos_t, float phi) {
    const float3 helper = fabs(w.x) < 0.9f ? (float3)(1.0f, 0.0f, 0.0f) : (float3)(0.0f, 1.0f, 0.0f);
    const float3 e1 = normalize(cross(w, helper));
    const float3 e2 = cross(w, e1);
    const float sin_t = sqrt(fmax(1.0f - cos_t * cos_t, 0.0f));
    return normalize(cos_t * w + sin_t * (cos(phi) * e1 + sin(phi) * e2));
}

__kernel void trace_specular(
    __global const float *sigma_t,      // (nk, nj, ni) 1/mm
    __global const float *absorb_share, // sigma_a / sigma_t (0 where no medium)
    __global const float *empty_reach,  // links a step through an empty site may leap
    __global uint4 *keys,               // per stored photon: (site, photon, event, offset bytes x | y << 8 | z << 16)
    __global ushort *dirs,              // per stored photon: its incoming direction's code
    __global volatile uint *stored,     // photons stored so far (may pass capacity: the host runs the launch again)
    uint capacity,
    __global uchar *outcome,            // per photon: MISSED, ABSORBED, ESCAPED, STOPPED
    __global uint *visited,             // per photon: steps
    float eccentricity, float step_links,
    LIGHT_ARGS)
{
    const uint g = get_global_id(0);
    if (g >= n_photons) return;
    const uint photon = order[g];
    const uint stream = mix32(seed_hash ^ photon);
    float3 o, w;
    PHOTON_START(stream, o, w);
    visited[g] = 0u;
    int3 site;
    float s_entry = 0.0f;
    if (!enter_medium(o, w, (float3)(box_lo_x, box_lo_y, box_lo_z), (float3)(box_hi_x, box_hi_y, box_hi_z), sigma_t,
                      empty_reach, ni, nj, nk, unit_mm, entry_step_mm, entry_min_depth, &site, &s_entry)) {
        outcome[g] = MISSED;
        return;
    }
    float3 x = (o + s_entry * w) / unit_mm;  // links
    const float k = eccentricity;
    uint step = 0u, events = 0u;
    uchar end = STOPPED;
    while (step < max_steps) {
        const size_t flat = ((size_t)site.z * nj + site.y) * ni + site.x;
        const float st = sigma_t[flat] * unit_mm;  // per link
        const uint counter = 3u + 4u * step;
        const float xi = draw(stream, counter);
        const float event_at = st > 0.0f ? -log1p(-xi) / st : INFINITY;
        const bool event = event_at < step_links;
        const float advance = event ? event_at
                                    : (st > 0.0f ? step_links : fmax(1.0f, floor(empty_reach[flat] / step_links)) * step_links);
        x += advance * w;
        ++step;
        if (event && draw(stream, counter + 1u) < absorb_share[flat]) { end = ABSORBED; break; }
        const int3 at = nearest_site(x);
        const bool inside = in_lattice(at, ni, nj, nk);
        if (event) {
            if (inside) {
                const uint slot = atomic_inc(stored);
                if (slot < capacity) {
                    const float3 off = x - site_position(at);
                    const float reach = 0.70710678f;
                    keys[slot] = (uint4)((uint)(((size_t)at.z * nj + at.y) * ni + at.x), photon, events,
                                         offset_code(off.x, reach) | (offset_code(off.y, reach) << 8)
                                             | (offset_code(off.z, reach) << 16));
                    dirs[slot] = direction_code(w);
                }
                ++events;
            }
            const float xc = draw(stream, counter + 2u);
            const float cos_t = clamp((2.0f * xc - 1.0f + k) / (2.0f * k * xc + 1.0f - k), -1.0f, 1.0f);
            w = turn(w, cos_t, 6.283185307f * draw(stream, counter + 3u));
        }
        if (!inside) { end = ESCAPED; break; }
        site = at;
    }
    outcome[g] = end;
    visited[g] = step;
}

// Eq. 4.15 at every site towards the eye (the reference's specular_source_reference): one work-item a
// site, over the stored photons of the sites within radius + sqrt(2)/2 (stencil_*), those within the
// radius weighted by exp(-2 r^2) and the Schlick phase function between their direction and the eye's.
__kernel void specular_estimate(
    __global const uint *starts,          // (sites + 1): each site's first stored photon
    __global const uint *offsets,         // per stored photon: offset bytes x | y << 8 | z << 16
    __global const ushort *codes,         // per stored photon: direction code
    __global const float *direction_table,  // (65536, 3) unit directions of the codes
    __constant const int4 *stencil_even,  // (di, dj, dk, 0)
    __constant const int4 *stencil_odd,
    int stencil_size_even, int stencil_size_odd,
    __global float *source,               // (nk, nj, ni) power / mm^3 / sr
    int ni, int nj, int nk,
    float radius_links, float offset_reach, float eccentricity, float scale, int orthographic,
    float geye_x, float geye_y, float geye_z,  // the eye, grid frame, links
    float back_x, float back_y, float back_z)  // towards a parallel camera, grid frame
{
    const int i = get_global_id(0), j = get_global_id(1), kk0 = get_global_id(2);
    if (i >= ni || j >= nj || kk0 >= nk) return;
    const float3 here = site_position((int3)(i, j, kk0));
    float3 w_o = orthographic ? (float3)(back_x, back_y, back_z) : (float3)(geye_x, geye_y, geye_z) - here;
    w_o = w_o / fmax(length(w_o), 1e-30f);
    const bool odd = kk0 & 1;
    __constant const int4 *stencil = odd ? stencil_odd : stencil_even;
    const int n_stencil = odd ? stencil_size_odd : stencil_size_even;
    const float k = eccentricity, r2_max = radius_links * radius_links;
    const float level = offset_reach / 127.5f;
    float acc = 0.0f;
    for (int s = 0; s < n_stencil; ++s) {
        const int4 o = stencil[s];
        const int3 n = (int3)(i + o.x, j + o.y, kk0 + o.z);
        if (!in_lattice(n, ni, nj, nk)) continue;
        const size_t flat = ((size_t)n.z * nj + n.y) * ni + n.x;
        const float3 base = site_position(n) - here - (float3)(offset_reach, offset_reach, offset_reach);
        for (uint r = starts[flat]; r < starts[flat + 1]; ++r) {
            const uint c = offsets[r];
            const float3 dx = base + level * (float3)((float)(c & 255u), (float)((c >> 8) & 255u), (float)((c >> 16) & 255u));
            const float r2 = dot(dx, dx);
            if (r2 > r2_max) continue;
            __global const float *wp = direction_table + 3 * (uint)codes[r];
            const float den = 1.0f - k * (wp[0] * w_o.x + wp[1] * w_o.y + wp[2] * w_o.z);
            acc += exp(-2.0f * r2) * (1.0f - k * k) / (12.566370614f * den * den);
        }
    }
    source[((size_t)kk0 * nj + j) * ni + i] = acc * scale;
}

// ---------------------------------------------------------------------------------------------------
// Pass 2 (§4.4, eq. 4.14): the fluence per link cone at every site, smoothed by the normalised
// Gaussian over the sites within two links, then view rays through the FCC lattice.

// One work-item per site (i, j, k): phi[site, link] = scale * sum_s g_s counts[site + s, link] / sum_s g_s
// over the stencil sites inside the lattice (stencil_* for the site's layer parity: offsets and weights).
__kernel void fluence_estimate(
    __global const uint *counts,          // (nk, nj, ni, 12)
    __global float *phi,                  // (nk, nj, ni, 12)
    __constant const int4 *stencil_even,  // (di, dj, dk, 0)
    __constant const int4 *stencil_odd,
    __constant const float *weight_even,
    __constant const float *weight_odd,
    int stencil_size,
    int ni, int nj, int nk,
    float scale)                          // power per photon x link / site volume
{
    const int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    if (i >= ni || j >= nj || k >= nk) return;
    __constant const int4 *offsets = (k & 1) ? stencil_odd : stencil_even;
    __constant const float *weights = (k & 1) ? weight_odd : weight_even;
    float acc[12];
    for (int c = 0; c < 12; ++c) acc[c] = 0.0f;
    float norm = 0.0f;
    for (int s = 0; s < stencil_size; ++s) {
        const int4 o = offsets[s];
        const int ii = i + o.x, jj = j + o.y, kk = k + o.z;
        if (ii < 0 || ii >= ni || jj < 0 || jj >= nj || kk < 0 || kk >= nk) continue;
        const float w = weights[s];
        __global const uint *src = counts + (((size_t)kk * nj + jj) * ni + ii) * 12;
        for (int c = 0; c < 12; ++c) acc[c] += w * (float)src[c];
        norm += w;
    }
    __global float *dst = phi + (((size_t)k * nj + j) * ni + i) * 12;
    const float f = scale / norm;
    for (int c = 0; c < 12; ++c) dst[c] = acc[c] * f;
}

// The layered (k, j, i) index of FCC site (a, b, c) of the cubic frame (a = x + y, b = x - y, c = sqrt(2) z;
// a + b + c even), each index clamped to its own parity's layers (nk >= 2).
inline size_t fcc_site_index(int a, int b, int c, int ni, int nj, int nk) {
    const int p = c & 1;
    const int k = clamp((c - p) >> 1, 0, ((nk - p + 1) >> 1) - 1) * 2 + p;
    const int i = clamp((a + b - p) >> 1, 0, ni - 1);
    const int j = clamp((a - b - p) >> 1, 0, nj - 1);
    return ((size_t)k * nj + j) * ni + i;
}

// FCC linear interpolation on its Delaunay cells (the reference's fcc_delaunay_cell): the six sites
// (a tetrahedron's four and two at weight 0, or an octahedron's six) and their weights.
inline void fcc_delaunay(float3 p_links, int ni, int nj, int nk, size_t site[6], float weight[6]) {
    const float3 abc = (float3)(p_links.x + p_links.y, p_links.x - p_links.y, 1.41421356f * p_links.z);
    const float3 corner = floor(abc);
    const float3 f = abc - corner;
    const int ca = (int)corner.x, cb = (int)corner.y, cc = (int)corner.z;
    const int parity = (ca + cb + cc) & 1;
    // The cube's four corners that are not sites, and the L1 distance to each.
    int hole[4][3];
    float dist[4];
    int n = 0;
    for (int x = 0; x < 2; ++x)
        for (int y = 0; y < 2; ++y)
            for (int z = 0; z < 2; ++z)
                if (((x + y + z + parity) & 1) == 1) {
                    hole[n][0] = x; hole[n][1] = y; hole[n][2] = z;
                    dist[n] = fabs(f.x - x) + fabs(f.y - y) + fabs(f.z - z);
                    ++n;
                }
    int near = 0;
    for (int h = 1; h < 4; ++h) if (dist[h] < dist[near]) near = h;
    if (!(dist[near] < 1.0f)) {  // the tetrahedron: each site is the corner opposite a hole
        for (int h = 0; h < 4; ++h) {
            site[h] = fcc_site_index(ca + 1 - hole[h][0], cb + 1 - hole[h][1], cc + 1 - hole[h][2], ni, nj, nk);
            weight[h] = 0.5f * (dist[h] - 1.0f);
        }
        site[4] = site[5] = site[0];
        weight[4] = weight[5] = 0.0f;
        return;
    }
    const int qa = hole[near][0], qb = hole[near][1], qc = hole[near][2];
    const float3 d = f - (float3)(qa, qb, qc);
    const float rest = (1.0f - fabs(d.x) - fabs(d.y) - fabs(d.z)) / 6.0f;
    site[0] = fcc_site_index(ca + qa + 1, cb + qb, cc + qc, ni, nj, nk); weight[0] = fmax(d.x, 0.0f) + rest;
    site[1] = fcc_site_index(ca + qa - 1, cb + qb, cc + qc, ni, nj, nk); weight[1] = fmax(-d.x, 0.0f) + rest;
    site[2] = fcc_site_index(ca + qa, cb + qb + 1, cc + qc, ni, nj, nk); weight[2] = fmax(d.y, 0.0f) + rest;
    site[3] = fcc_site_index(ca + qa, cb + qb - 1, cc + qc, ni, nj, nk); weight[3] = fmax(-d.y, 0.0f) + rest;
    site[4] = fcc_site_index(ca + qa, cb + qb, cc + qc + 1, ni, nj, nk); weight[4] = fmax(d.z, 0.0f) + rest;
    site[5] = fcc_site_index(ca + qa, cb + qb, cc + qc - 1, ni, nj, nk); weight[5] = fmax(-d.z, 0.0f) + rest;
}

// One work-item per pixel: the reference's render_diffuse_photons_reference, in float32.
__kernel void render_photons(
    __global const float *sigma_t,    // (nk, nj, ni) 1/mm
    __global const float *sigma_s,
    __global const float *phi,        // (nk, nj, ni, 12) fluence per link cone (SOURCE_AT_SITES: (nk, nj, ni) source)
    __constant const float *links_lps,  // (12, 3) unit link directions in LPS
    __global float *radiance,         // (height, width)
    int width, int height,
    int ni, int nj, int nk,
    float unit_mm, float eccentricity, float step_links, float background, float min_transmittance,
    int orthographic,
    // The camera: LPS (for the phase) and the grid frame in links (for the samples).
    float eye_x, float eye_y, float eye_z, float fwd_x, float fwd_y, float fwd_z,
    float right_x, float right_y, float right_z, float up_x, float up_y, float up_z,
    float geye_x, float geye_y, float geye_z, float gfwd_x, float gfwd_y, float gfwd_z,
    float gright_x, float gright_y, float gright_z, float gup_x, float gup_y, float gup_z,
    float box_lo_x, float box_lo_y, float box_lo_z, float box_hi_x, float box_hi_y, float box_hi_z)
{
    const int px = get_global_id(0), py = get_global_id(1);
    if (px >= width || py >= height) return;
    const float u = ((float)px + 0.5f) / width * 2.0f - 1.0f;
    const float v = 1.0f - ((float)py + 0.5f) / height * 2.0f;
    const float3 fwd = (float3)(fwd_x, fwd_y, fwd_z), right = (float3)(right_x, right_y, right_z), up = (float3)(up_x, up_y, up_z);
    const float3 gfwd = (float3)(gfwd_x, gfwd_y, gfwd_z), gright = (float3)(gright_x, gright_y, gright_z), gup = (float3)(gup_x, gup_y, gup_z);
    float3 d_lps, o, d;
    if (orthographic) {
        d_lps = fwd;
        o = (float3)(geye_x, geye_y, geye_z) + u * gright + v * gup;
        d = gfwd;
    } else {
        d_lps = fwd + u * right + v * up;
        o = (float3)(geye_x, geye_y, geye_z);
        d = gfwd + u * gright + v * gup;
    }
    d_lps = normalize(d_lps);
    d = normalize(d);
    // The box, clipped to t >= 0 (an axis-parallel ray: its slab is all or nothing).
    const float2 span = ray_box(o, d, (float3)(box_lo_x, box_lo_y, box_lo_z), (float3)(box_hi_x, box_hi_y, box_hi_z));
    const float t0 = fmax(span.x, 0.0f), t1 = span.y;
    float colour = 0.0f, trans = 1.0f;
    if (t1 > t0) {
#ifndef SOURCE_AT_SITES
        // The eye sees light travelling against the ray: each link's phase weight, once per ray.
        float w[12];
        const float k = eccentricity;
        for (int c = 0; c < 12; ++c) {
            const float cs = -(links_lps[3 * c] * d_lps.x + links_lps[3 * c + 1] * d_lps.y + links_lps[3 * c + 2] * d_lps.z);
            const float den = 1.0f - k * cs;
            w[c] = (1.0f - k * k) / (12.566370614f * den * den);
        }
#endif
        const int n_steps = (int)ceil((t1 - t0) / step_links);
        for (int m = 0; m < n_steps && trans >= min_transmittance; ++m) {
            const float start = t0 + m * step_links;
            const float seg = fmin(step_links, t1 - start);
            const float3 p = o + (start + 0.5f * seg) * d;
            size_t site[6];
            float weight[6];
            fcc_delaunay(p, ni, nj, nk, site, weight);
            float st = 0.0f, ss = 0.0f, source = 0.0f;
            for (int s = 0; s < 6; ++s) {
                const float ws = weight[s];
                st += ws * sigma_t[site[s]];
#ifdef SOURCE_AT_SITES
                source += ws * phi[site[s]];  // the light scattered towards the eye, per site (specular photons)
#else
                ss += ws * sigma_s[site[s]];
                __global const float *f = phi + site[s] * 12;
                float lit = 0.0f;
                for (int c = 0; c < 12; ++c) lit += w[c] * f[c];
                source += ws * lit;
#endif
            }
#ifndef SOURCE_AT_SITES
            source *= ss;
#endif
            const float length = seg * unit_mm;
            const float absorbed = -expm1(-st * length);
            colour += trans * (st * length > 1e-12f ? source * absorbed / st : source * length);
            trans *= 1.0f - absorbed;
        }
    }
    radiance[py * width + px] = colour + trans * background;
}
