// Diffuse photon tracing on the FCC lattice's links (dissertation §4.4); the definition is
// rendering/renderers/_photons.py (trace_diffuse_photons_reference), which this follows step for step.
//
// One work-item per photon: its start on the light's rectangle, the site nearest to where it meets
// the lattice's box (eq. 4.2-4.8), its entry link from the light direction's barycentric weights
// (eq. 4.10, the same for every photon of a directional light: entry_cdf), then from site to site
// along the links (Table 4.1): counted at each site with its link, Russian roulette (eq. 4.11),
// a new link from the phase table's row on scattering (eq. 4.13: phase_cdf).
//
// Draws are counter-based (uniform(seed, photon, counter)), the same hash as the reference's.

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

inline float uniform(uint seed_hash, uint photon, uint counter) {  // [0, 1) on a 2^-24 grid
    return (float)(mix32(mix32(seed_hash ^ photon) ^ counter) >> 8) * 5.9604645e-8f;
}

inline int sample_cdf(__constant const float *cdf, float xi) {  // the first entry above xi (12 of them)
    int k = 0;
    for (int t = 0; t < 11; ++t) k += (xi >= cdf[t]);
    return k;
}

__kernel void trace_photons(
    __global const float *sigma_a,     // (nk, nj, ni) 1/mm
    __global const float *sigma_t,     // sigma_a + sigma_s
    __global volatile uint *counts,    // (nk, nj, ni, 12)
    __global uchar *outcome,           // per photon: MISSED, ABSORBED, ESCAPED, STOPPED
    __global uint *scattered,          // per photon: scattering events
    __global uint *visited,            // per photon: sites counted
    __constant const float *phase_cdf, // (12, 12) cumulative rows
    __constant const float *entry_cdf, // (12,) the light direction's link weights, cumulative
    int ni, int nj, int nk,
    float unit_mm,
    float box_lo_x, float box_lo_y, float box_lo_z,
    float box_hi_x, float box_hi_y, float box_hi_z,
    float corner_x, float corner_y, float corner_z,
    float u_x, float u_y, float u_z,
    float w_x, float w_y, float w_z,
    float dir_x, float dir_y, float dir_z,
    uint seed_hash,                    // mix32(seed)
    uint first_photon,                 // this launch's first photon number
    uint n_photons,
    uint max_steps)
{
    const uint g = get_global_id(0);
    if (g >= n_photons) return;
    const uint photon = first_photon + g;

    // Start on the rectangle, into the box.
    const float xu = uniform(seed_hash, photon, 0u), xw = uniform(seed_hash, photon, 1u);
    const float3 d = (float3)(dir_x, dir_y, dir_z);
    const float3 o = (float3)(corner_x, corner_y, corner_z) + xu * (float3)(u_x, u_y, u_z) + xw * (float3)(w_x, w_y, w_z);
    const float3 lo = (float3)(box_lo_x, box_lo_y, box_lo_z), hi = (float3)(box_hi_x, box_hi_y, box_hi_z);
    const float3 inv = 1.0f / d;  // an axis-parallel light gives +-inf: its slabs are all or nothing
    const float3 t0 = (lo - o) * inv, t1 = (hi - o) * inv;
    const float3 tmin = fmin(t0, t1), tmax = fmax(t0, t1);
    const float near = fmax(fmax(tmin.x, tmin.y), tmin.z), far = fmin(fmin(tmax.x, tmax.y), tmax.z);
    scattered[g] = 0u;
    visited[g] = 0u;
    if (!(far > fmax(near, 0.0f))) {
        outcome[g] = MISSED;
        return;
    }
    const float3 p = (o + fmax(near, 0.0f) * d) / unit_mm;

    // The nearest site (eq. 4.2-4.8): the closer of the two layers' rounded sites (ties: the upper).
    const float kz = p.z / LAYER_HEIGHT;
    const int k0 = (int)floor(kz);
    int best_i = 0, best_j = 0, best_k = 0;
    float best_d2 = INFINITY;
    for (int layer = 0; layer < 2; ++layer) {
        const int k = k0 + layer;
        const float shift = (k & 1) ? 0.5f : 0.0f;
        const float xl = p.x - shift, yl = p.y - shift;
        const int i = (int)floor(xl + 0.5f), j = (int)floor(yl + 0.5f);
        const float dz = (kz - (float)k) * LAYER_HEIGHT;
        const float d2 = (xl - i) * (xl - i) + (yl - j) * (yl - j) + dz * dz;
        if (!(best_d2 < d2)) { best_i = i; best_j = j; best_k = k; best_d2 = d2; }
    }
    int i = clamp(best_i, 0, ni - 1), j = clamp(best_j, 0, nj - 1), k = clamp(best_k, 0, nk - 1);
    int link = sample_cdf(entry_cdf, uniform(seed_hash, photon, 2u));

    // Table 4.1: (di, dj, dk) and whether the layer's parity adds to di and dj.
    const int DI[12] = {1, 0, 0, -1, 0, -1, 0, -1, 0, -1, 0, -1};
    const int DJ[12] = {0, 1, 0, 0, -1, -1, 0, 0, -1, -1, -1, 0};
    const int DK[12] = {0, 0, 1, 1, 1, 1, -1, -1, -1, -1, 0, 0};

    uint n_scattered = 0u, step = 0u;
    uchar end = STOPPED;
    while (step < max_steps) {
        const size_t site = ((size_t)k * nj + j) * ni + i;
        atomic_inc(&counts[site * 12 + link]);
        const uint counter = 3u + 2u * step;
        const float xi = uniform(seed_hash, photon, counter);
        const float st = sigma_t[site];
        const float interact = -expm1(-st * unit_mm);
        const float p_absorb = st > 0.0f ? interact * sigma_a[site] / st : 0.0f;
        ++step;
        if (xi < p_absorb) { end = ABSORBED; break; }
        if (xi < interact) {
            link = sample_cdf(phase_cdf + 12 * link, uniform(seed_hash, photon, counter + 1u));
            ++n_scattered;
        }
        const int parity = k & 1;
        const int diagonal = DK[link] != 0;
        i += DI[link] + (diagonal ? parity : 0);
        j += DJ[link] + (diagonal ? parity : 0);
        k += DK[link];
        if (i < 0 || i >= ni || j < 0 || j >= nj || k < 0 || k >= nk) { end = ESCAPED; break; }
    }
    outcome[g] = end;
    scattered[g] = n_scattered;
    visited[g] = step;
}
