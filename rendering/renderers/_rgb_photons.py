"""Chromatic media for the photon renderers (dissertation §4.6, eq. 4.18): absorption and scattering per
RGB channel, photons of three colours.

A chromatic medium is three grey ones on one FCC lattice (:class:`RGBMedium`), one a channel: the
coefficients' scaling factors per channel (eq. 4.17 with ``sigma_a(x, lambda)`` and
``sigma_s(x, lambda)``). The dissertation's photons "can be red, green or blue randomly" and each is
traced with its channel's coefficients; here a third of the photons is red, a third green and a third
blue (the same expectation, without the noise of drawing the colour), each channel's from its own
seed (a hash of the study's seed and the channel), so one seed still gives the same bytes. A white light
of irradiance (intensity, radiance) 1 in every channel.

Where the three channels are one medium (a grey transfer function's colours), the scene needs no
colour: all the photons are traced once, through it, and stand for every channel (no colour noise, a
third of the memory), the image grey.

The image is each channel's image through its own extinction: the transmittance is per channel, where
eq. 4.18 composites with the channels' mean extinction (exact only where the three are equal, as for a
transfer function's medium: :func:`photon_medium_from_transfer_rgb`). Specular photons carry their
channel in the O-buffer's channel byte.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._lattice_volume import LatticeVolume
from ..errors import RenderError
from ._photons import (
    PhotonImage,
    PhotonMedium,
    _fcc_values,
    _mix32,
    check_photon_count,
    photon_medium,
    render_diffuse_photons,
    render_diffuse_photons_reference,
    trace_diffuse_photons,
    trace_diffuse_photons_reference,
)
from ._specular_photons import (
    SpecularPhotons,
    render_specular_photons,
    render_specular_photons_reference,
    trace_specular_photons,
    trace_specular_photons_reference,
)

__all__ = [
    "RGBMedium",
    "photon_medium_rgb",
    "photon_medium_from_transfer_rgb",
    "RGBPhotons",
    "trace_rgb_photons",
    "render_rgb_photons",
    "render_rgb_photons_reference",
    "trace_rgb_photons_reference",
    "channel_seed",
]

CHANNELS = ("red", "green", "blue")


@dataclass(frozen=True, eq=False)
class RGBMedium:
    """Three grey media (red, green, blue) on one FCC lattice: the same shape, link, origin and direction."""

    channels: tuple[PhotonMedium, PhotonMedium, PhotonMedium]

    def __post_init__(self) -> None:
        channels = tuple(self.channels)
        if len(channels) != 3 or not all(isinstance(c, PhotonMedium) for c in channels):
            raise RenderError("an RGBMedium is three PhotonMedium, red, green and blue")
        first = channels[0]
        for name, c in zip(CHANNELS[1:], channels[1:], strict=True):
            if (c.shape != first.shape or c.unit_mm != first.unit_mm or tuple(c.origin_lps_mm) != tuple(first.origin_lps_mm)
                    or not np.array_equal(c.direction, first.direction)):  # fmt: skip
                raise RenderError(f"the {name} medium's lattice (shape {c.shape}, link {c.unit_mm} mm) is not the red one's "
                                  f"(shape {first.shape}, link {first.unit_mm} mm): the channels share one lattice")  # fmt: skip
        object.__setattr__(self, "channels", channels)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.channels[0].shape

    @property
    def unit_mm(self) -> float:
        return self.channels[0].unit_mm

    @property
    def is_grey(self) -> bool:
        """The three channels are one medium: the same absorption and scattering at every site."""
        r = self.channels[0]
        return all(np.array_equal(r.sigma_a_per_mm, c.sigma_a_per_mm) and np.array_equal(r.sigma_s_per_mm, c.sigma_s_per_mm)
                   for c in self.channels[1:])  # fmt: skip


def _triple(name: str, value) -> tuple[float, float, float]:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.size == 1:
        v = np.repeat(v, 3)
    if v.size != 3 or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise RenderError(f"{name} must be one value or three (red, green, blue), finite and >= 0, got {value!r}")
    return tuple(float(x) for x in v)


def photon_medium_rgb(lattice_volume: LatticeVolume, *, absorption_per_mm, scattering_per_mm,
                      density_scale: float = 1.0) -> RGBMedium:  # fmt: skip
    """A chromatic medium of an FCC lattice of densities: eq. 4.17 per channel, ``sigma_c = coefficient_c x
    density_scale x rho`` (``absorption_per_mm``, ``scattering_per_mm``: one value or three, red, green, blue)."""
    a, s = _triple("absorption_per_mm", absorption_per_mm), _triple("scattering_per_mm", scattering_per_mm)
    return RGBMedium(tuple(photon_medium(lattice_volume, absorption_per_mm=a[c], scattering_per_mm=s[c],
                                         density_scale=density_scale) for c in range(3)))  # fmt: skip


def photon_medium_from_transfer_rgb(lattice_volume: LatticeVolume, transfer_function, *, albedo: float) -> RGBMedium:
    """The chromatic medium a 1-D transfer function gives an FCC lattice of CT values (§4.6): in every
    channel the extinction of its opacity (as :func:`~._photons.photon_medium_from_transfer`), of which
    ``albedo`` x the transfer function's colour in that channel scatters and the rest is absorbed: a red
    colour scatters red light and absorbs the rest."""
    values = _fcc_values(lattice_volume, "lattice's values")
    if not (np.isfinite(albedo) and 0.0 <= albedo <= 1.0):
        raise RenderError(f"albedo must lie in [0, 1], got {albedo!r}")
    rgba = np.asarray(transfer_function(values), dtype=np.float64)
    alpha = np.clip(rgba[..., 3], 0.0, 1.0 - 1e-6)
    sigma_t = -np.log1p(-alpha) / transfer_function.unit_length_mm
    media = []
    for c in range(3):
        share = albedo * np.clip(rgba[..., c], 0.0, 1.0)
        media.append(PhotonMedium((1.0 - share) * sigma_t, share * sigma_t, float(lattice_volume.unit_mm),
                                  lattice_volume.origin_lps_mm, lattice_volume.direction))  # fmt: skip
    return RGBMedium(tuple(media))


@dataclass(frozen=True, eq=False)
class RGBPhotons:
    """The three channels' photons (:class:`DiffusePhotons` or :class:`SpecularPhotons`, red, green, blue)
    and what they add up to."""

    channels: tuple

    @property
    def kind(self) -> str:
        return "specular" if isinstance(self.channels[0], SpecularPhotons) else "diffuse"

    @property
    def grey(self) -> bool:
        """One set of photons for every channel (the medium's three channels were one)."""
        return self.channels[0] is self.channels[1] is self.channels[2]

    def _sum(self, name: str):
        return sum(getattr(c, name) for c in ({id(c): c for c in self.channels}.values()))

    @property
    def emitted(self) -> int:
        return int(self._sum("emitted"))

    @property
    def entered(self) -> int:
        return int(self._sum("entered"))

    @property
    def absorbed(self) -> int:
        return int(self._sum("absorbed"))

    @property
    def scattered(self) -> int:
        return int(self._sum("scattered"))

    @property
    def seconds(self) -> float:
        return float(self._sum("seconds"))

    @property
    def nbytes(self) -> int:
        return int(self._sum("nbytes"))

    @property
    def backend(self) -> str:
        return self.channels[0].backend


def channel_seed(seed: int, channel: int) -> int:
    """The seed of one channel's photons: a hash of the study's seed and the channel (0 red, 1 green, 2 blue)."""
    return int(_mix32(np.uint32((int(seed) ^ (0x9E3779B9 * (channel + 1))) & 0xFFFFFFFF)))


def _channel_counts(n_photons: int) -> list[int]:
    return [n_photons // 3 + (1 if c < n_photons % 3 else 0) for c in range(3)]


def _trace(medium: RGBMedium, light, n_photons: int, specular: bool, reference: bool, seed: int, **options) -> RGBPhotons:
    if not isinstance(medium, RGBMedium):
        raise RenderError(f"medium must be an RGBMedium (photon_medium_rgb(...)), got {type(medium).__name__}")
    check_photon_count(n_photons)  # before it is split between the channels
    if specular:
        trace = trace_specular_photons_reference if reference else trace_specular_photons
    else:
        trace = trace_diffuse_photons_reference if reference else trace_diffuse_photons
    if medium.is_grey:  # one medium in the three channels: no colour to trace
        photons = trace(medium.channels[0], light, int(n_photons), seed=channel_seed(seed, 0), **options)
        return RGBPhotons((photons, photons, photons))
    traced = []
    for c, (channel, n) in enumerate(zip(medium.channels, _channel_counts(int(n_photons)), strict=True)):
        photons = trace(channel, light, n, seed=channel_seed(seed, c), **options)
        if specular:  # the O-buffer's channel byte
            photons.records["channel"] = c
        traced.append(photons)
    return RGBPhotons(tuple(traced))


def trace_rgb_photons(medium: RGBMedium, light, n_photons: int, *, specular: bool = False, seed: int = 0,
                      **options) -> RGBPhotons:  # fmt: skip
    """Trace ``n_photons`` through a chromatic medium, a third in each channel (see the module).

    Parameters
    ----------
    medium : RGBMedium
    light : DirectionalLight, PointLight or AreaLight
        White: irradiance (intensity, radiance) 1 in every channel.
    n_photons : int
    specular : bool
        Specular photons (:func:`~._specular_photons.trace_specular_photons`) instead of diffuse ones.
    seed : int
        Each channel's seed is :func:`channel_seed` of it.
    **options
        The tracer's: ``eccentricity``, ``max_steps``, ``backend``, and ``phase`` (diffuse) or
        ``step_links`` (specular).
    """
    return _trace(medium, light, n_photons, specular, False, seed, **options)


def trace_rgb_photons_reference(medium: RGBMedium, light, n_photons: int, *, specular: bool = False, seed: int = 0,
                                **options) -> RGBPhotons:  # fmt: skip
    """:func:`trace_rgb_photons` by the float64 references of the tracers."""
    return _trace(medium, light, n_photons, specular, True, seed, **options)


def _check_photons(photons) -> None:
    if not isinstance(photons, RGBPhotons):
        raise RenderError(f"photons must come from trace_rgb_photons, got {type(photons).__name__}")


def render_rgb_photons(photons: RGBPhotons, camera, *, step_links: float = 0.5, background=0.0,
                       min_transmittance: float = 1e-3, backend: str = "auto") -> PhotonImage:  # fmt: skip
    """The chromatic image: each channel's photons through that channel's medium (its own extinction), as
    the grey renderers draw them; ``radiance`` (H, W, 3). ``background``: one value or three."""
    _check_photons(photons)
    back = _triple("background", background)
    images, drawn = [], {}
    for c, channel in enumerate(photons.channels):
        key = (id(channel), back[c])  # grey photons are drawn once for every channel of one background
        if key not in drawn:
            render = render_specular_photons if isinstance(channel, SpecularPhotons) else render_diffuse_photons
            drawn[key] = render(channel, camera, step_links=step_links, background=back[c],
                                min_transmittance=min_transmittance, backend=backend)  # fmt: skip
            images.append(drawn[key])
    radiance = np.stack([drawn[(id(channel), back[c])].radiance for c, channel in enumerate(photons.channels)], axis=-1)
    return PhotonImage(radiance, sum(im.fluence_seconds for im in images), sum(im.render_seconds for im in images),
                       images[0].backend)  # fmt: skip


def render_rgb_photons_reference(photons: RGBPhotons, camera, *, step_links: float = 0.5, background=0.0,
                                 min_transmittance: float = 1e-3) -> np.ndarray:  # fmt: skip
    """The float64 definition of :func:`render_rgb_photons`: (H, W, 3) radiance."""
    _check_photons(photons)
    back = _triple("background", background)
    out = []
    for c, channel in enumerate(photons.channels):
        render = (render_specular_photons_reference if isinstance(channel, SpecularPhotons)
                  else render_diffuse_photons_reference)  # fmt: skip
        out.append(render(channel, camera, step_links=step_links, background=back[c], min_transmittance=min_transmittance))
    return np.stack(out, axis=-1)

