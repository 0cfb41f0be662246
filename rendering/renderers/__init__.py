"""The renderers of the lattice core, each an OpenCL kernel with a float64 numpy reference it is tested against.

- :func:`render`, :class:`OpenCLRayCaster`: front-to-back ray casting of a CC volume
  (trilinear, optional Blinn-Phong shading, empty-space skipping by min-max bricks);
  ``OpenCLRayCaster.render(..., ray_determination="host")``: the host finds between which depths each
  tile's rays can meet anything to show, the device casts there (§2.2, first part; ``_hybrid``);
- :func:`render_reference`: the same image in float64 numpy, the definition (``rendering/_scene.py``);
- :class:`Particles`, :func:`render_particles`: Gaussian particles with self-shadows by half-angle
  slicing (§3.1.2), numpy splats; :func:`render_particles_reference`, its float64 definition;
- :func:`step_for_error`: the largest step whose image stays within an error target, measured on
  a preview of the view;
- :class:`BiopsyRenderer`, :class:`BiopsySettings`: constrained rays from given points in given
  directions, stopping where they re-enter a mask (the electronic biopsy, §5.3);
  :func:`field_gradient_directions` gives rays along a field's gradient.

They share the core's device volume (:func:`~latticecad.rendering._backend.upload_volume`), the
camera, settings and transfer functions. The rendering face re-exports these names.
"""

from ._particles import Particles, render_particles, render_particles_reference
from ._constrained_rays import BiopsyRenderer, BiopsySettings, field_gradient_directions
from ._raycaster import OpenCLRayCaster, render
from ._reference import render_reference
from ._step_choice import StepChoice, step_for_error

__all__ = ["render", "OpenCLRayCaster", "render_reference", "step_for_error", "StepChoice", "BiopsyRenderer",
           "BiopsySettings", "field_gradient_directions", "Particles", "render_particles", "render_particles_reference"]
