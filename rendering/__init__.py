"""The lattice rendering core: volumes, lattices, cameras, transfer functions, renderers.

It depends on no other latticecad package; every stage builds on it. The face:

- :class:`Volume`: a CT (or any scalar field) on a Cartesian grid, in mm and LPS;
- :data:`CC`, :data:`BCC`, :data:`FCC`: the lattices; :func:`resample_volume` puts a volume on one,
  :func:`reconstruct` samples it back;
- :class:`Camera`, :func:`orbit_camera`; :class:`TransferFunction`, :func:`transfer_function_preset`,
  :func:`transfer_function_from_points`, :data:`TRANSFER_FUNCTION_PRESETS`;
- :func:`render` (OpenCL), :func:`render_reference` (float64 numpy), :class:`OpenCLRayCaster`
  (its rays determined on the device or, the hybrid's way, on the host; the renderers live in
  :mod:`.renderers`),
  :class:`RenderSettings`, :class:`ShadingModel`, :class:`Shadows` (single scattering from a
  directional or point light, by a lighting volume); :class:`Particles`, :func:`render_particles`
  (self-shadowed particles by half-angle slicing); :func:`step_for_error`: the ray step from an
  image-error target;
- :class:`BiopsyRenderer`, :class:`BiopsySettings`: constrained rays from given points in given
  directions (the electronic biopsy, §5.3); :func:`field_gradient_directions`;
- :func:`gaussian_derivatives_at_points` (:data:`DERIVATIVE_ORDERS`): derivatives of the
  Gaussian-smoothed field at points, never a smoothed copy;
- :func:`opencl_backend`: the one device choice (a renderer's ``backend="auto"|"opencl"|"reference"``);
- :func:`save_png`, :func:`png_bytes`.

Plumbing every package may import without the renderers: :mod:`.errors` (:class:`LatticeCADError`,
the base of every error latticecad raises on purpose), :mod:`.files` (atomic writes),
:mod:`.lazy`, :mod:`.store` (volumes larger than memory as OME-Zarr stores of cells). The names
load on first use.
"""

import logging

from .lazy import lazy_face

# The library logs under "latticecad.*" and configures nothing: an application that sets up no
# logging sees no "no handlers" noise (every package imports this core first).
logging.getLogger("latticecad").addHandler(logging.NullHandler())

# name -> the module that defines it
_FACE = {
    "LatticeCADError": "errors",
    "Volume": "_volume",
    "CC": "_lattice",
    "BCC": "_lattice",
    "FCC": "_lattice",
    "resample_volume": "_lattice_volume",
    "reconstruct": "_lattice_volume",
    "Camera": "_camera",
    "orbit_camera": "_camera",
    "TRANSFER_FUNCTION_PRESETS": "_transfer",
    "TransferFunction": "_transfer",
    "transfer_function_from_points": "_transfer",
    "transfer_function_preset": "_transfer",
    "RenderSettings": "_scene",
    "ShadingModel": "_scene",
    "Shadows": "_lighting",
    "Particles": "renderers._particles",
    "render_particles": "renderers._particles",
    "OpenCLRayCaster": "renderers._raycaster",
    "render": "renderers._raycaster",
    "render_reference": "renderers._reference",
    "step_for_error": "renderers._step_choice",
    "BiopsyRenderer": "renderers._constrained_rays",
    "BiopsySettings": "renderers._constrained_rays",
    "field_gradient_directions": "renderers._constrained_rays",
    "DERIVATIVE_ORDERS": "_derivatives",
    "gaussian_derivatives_at_points": "_derivatives",
    "opencl_backend": "_backend",
    "png_bytes": "_image_io",
    "save_png": "_image_io",
}
__all__, __getattr__, __dir__ = lazy_face(__name__, _FACE)
