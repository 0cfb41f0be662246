"""Multiple scattering by photons traced on the FCC lattice (dissertation ch. 4.4-4.5).

The face of the photon renderers (``renderers/_photons.py``, ``renderers/_specular_photons.py``,
``kernels/photons.cl``), public beside the
core's face as :mod:`.store` is for volumes larger than memory. In order of use:

- a medium: :func:`photon_medium` (an FCC lattice of densities, eq. 4.17),
  :func:`photon_medium_from_transfer` (a transfer function's extinction split by an albedo), or
  :func:`voxelize_mesh` (a closed triangle mesh by eq. 4.16's box filter) -> :class:`PhotonMedium`;
- a light: :class:`DirectionalLight` (irradiance 1), :class:`PointLight` (intensity 1),
  :class:`AreaLight` (radiance 1);
- pass 1, :func:`trace_diffuse_photons` -> :class:`DiffusePhotons` (counts per site and link);
  :func:`fcc_phase_table`, the Schlick phase function on the 12 links;
  or :func:`trace_specular_photons` -> :class:`SpecularPhotons` (exact directions, stored at their
  scatterings in an FCC O-buffer of 6 bytes a photon, §4.5);
- pass 2, :func:`render_diffuse_photons` / :func:`render_specular_photons` -> :class:`PhotonImage`
  (the radiance estimates of eq. 4.14 / 4.15 through FCC's Delaunay cells: one image definition);
- chromatic media (§4.6): :func:`photon_medium_rgb` / :func:`photon_medium_from_transfer_rgb` ->
  :class:`RGBMedium`, :func:`trace_rgb_photons` -> :class:`RGBPhotons`, :func:`render_rgb_photons`
  (radiance per channel).

The float64 references the kernels are tested against are :func:`trace_diffuse_photons_reference`,
:func:`render_diffuse_photons_reference`, :func:`trace_specular_photons_reference` and
:func:`render_specular_photons_reference`.
"""

from ._lattice_volume import voxelize_mesh
from ._lighting import AreaLight, DirectionalLight, PointLight
from .renderers._photons import (
    DiffusePhotons,
    PhotonImage,
    PhotonMedium,
    fcc_phase_table,
    photon_medium,
    photon_medium_from_transfer,
    render_diffuse_photons,
    render_diffuse_photons_reference,
    trace_diffuse_photons,
    trace_diffuse_photons_reference,
)
from .renderers._rgb_photons import (
    RGBMedium,
    RGBPhotons,
    photon_medium_from_transfer_rgb,
    photon_medium_rgb,
    render_rgb_photons,
    render_rgb_photons_reference,
    trace_rgb_photons,
    trace_rgb_photons_reference,
)
from .renderers._specular_photons import (
    SpecularPhotons,
    render_specular_photons,
    render_specular_photons_reference,
    trace_specular_photons,
    trace_specular_photons_reference,
)

__all__ = [
    "PhotonMedium",
    "photon_medium",
    "photon_medium_from_transfer",
    "voxelize_mesh",
    "DirectionalLight",
    "PointLight",
    "AreaLight",
    "fcc_phase_table",
    "trace_diffuse_photons",
    "trace_diffuse_photons_reference",
    "DiffusePhotons",
    "render_diffuse_photons",
    "render_diffuse_photons_reference",
    "PhotonImage",
    "trace_specular_photons",
    "trace_specular_photons_reference",
    "SpecularPhotons",
    "render_specular_photons",
    "render_specular_photons_reference",
    "RGBMedium",
    "photon_medium_rgb",
    "photon_medium_from_transfer_rgb",
    "trace_rgb_photons",
    "trace_rgb_photons_reference",
    "RGBPhotons",
    "render_rgb_photons",
    "render_rgb_photons_reference",
]
