"""The one place where OpenCL is set up: device choice, context, queue, program builds.

pyopencl finds the platforms installed on the machine: PoCL on the CPU here
and in CI (the ``pocl-binary-distribution`` wheel), a GPU vendor's driver
where one exists. ``LATTICECAD_OPENCL_DEVICE`` picks a device: ``gpu``,
``cpu``, or a substring of the device name; by default a GPU is preferred.
A device is used only once its compiler has built a one-line kernel: a PoCL
whose LLVM predates the CPU (it reports ``unknown target CPU 'generic'``,
as the PoCL inside the PyOpenCL wheel does on AMD Zen 5) is passed over for
the next device, such as a distribution's PoCL (Debian: ``pocl-opencl-icd``).
Kernels are the ``.cl`` files in ``rendering/kernels/``; builds are cached
per source and compile options.
"""

from __future__ import annotations

import logging
import os
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .errors import OpenCLUnavailableError, RenderError

__all__ = ["OpenCLBackend", "opencl_backend", "build_program", "set_kernel_arguments", "KERNEL_DIR"]

log = logging.getLogger("latticecad.rendering")
KERNEL_DIR = Path(__file__).resolve().parent / "kernels"


@dataclass(frozen=True, eq=False)
class OpenCLBackend:
    context: object
    queue: object
    device: object

    @property
    def description(self) -> str:
        d = self.device
        return f"{d.name.strip()} ({d.platform.name.strip()}, OpenCL {d.version.strip()})"

    @property
    def max_alloc_bytes(self) -> int:
        return int(self.device.max_mem_alloc_size)

    @property
    def global_mem_bytes(self) -> int:
        return int(self.device.global_mem_size)

    @property
    def host_memory(self) -> bool:
        """True for a CPU device: buffers can use host arrays in place (no copy), and should."""
        return bool(self.device.type & _cl().device_type.CPU)

    def read_only_buffer(self, host: np.ndarray):
        """A read-only device buffer of ``host`` (C-contiguous): in place on a CPU device, copied to a GPU.

        In place, the buffer reads ``host`` for as long as it lives: keep ``host`` alive and unchanged.
        """
        cl = _cl()
        flags = cl.mem_flags.READ_ONLY | (cl.mem_flags.USE_HOST_PTR if self.host_memory else cl.mem_flags.COPY_HOST_PTR)
        return cl.Buffer(self.context, flags, hostbuf=host)


def _cl():
    try:
        import pyopencl as cl
    except ImportError as exc:  # pragma: no cover - pyopencl is a dependency
        raise OpenCLUnavailableError(
            "pyopencl is not installed; install it with `pip install pyopencl pocl-binary-distribution` "
            "(PoCL gives a CPU OpenCL device), or use backend='reference'"
        ) from exc
    return cl


@lru_cache(maxsize=None)
def opencl_backend(preference: str | None = None) -> OpenCLBackend:
    """The shared OpenCL context and queue (created once per device preference)."""
    cl = _cl()
    preference = (preference or os.environ.get("LATTICECAD_OPENCL_DEVICE") or "").strip().lower()
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        platforms = []
        reason = str(exc)
    else:
        reason = "no platform reported any device"
    devices = []
    for platform in platforms:
        try:
            devices.extend(platform.get_devices())
        except cl.Error:
            continue
    if not devices:
        raise OpenCLUnavailableError(
            f"no OpenCL device found ({reason}); install an OpenCL driver (on a CPU: "
            "`pip install pocl-binary-distribution`) or use backend='reference'"
        )
    if preference in ("gpu", "cpu"):
        kind = cl.device_type.GPU if preference == "gpu" else cl.device_type.CPU
        chosen = [d for d in devices if d.type & kind]
    elif preference:
        chosen = [d for d in devices if preference in d.name.lower()]
    else:
        chosen = [d for d in devices if d.type & cl.device_type.GPU] or devices
    if not chosen:
        names = ", ".join(d.name.strip() for d in devices)
        raise OpenCLUnavailableError(f"LATTICECAD_OPENCL_DEVICE={preference!r} matches no device; found: {names}")
    failures = []
    for device in chosen:
        context = cl.Context([device])
        problem = _build_problem(cl, context)
        if problem is None:
            backend = OpenCLBackend(context, cl.CommandQueue(context), device)
            log.info("OpenCL device: %s", backend.description)
            return backend
        failures.append(f"{device.name.strip()} ({device.platform.version.strip()}): {problem}")
        log.warning("OpenCL device %s cannot build kernels, passed over: %s", device.name.strip(), problem)
    raise OpenCLUnavailableError(
        "no OpenCL device can build a kernel: " + "; ".join(failures) + ". Where the error is \"unknown "
        "target CPU\", the PoCL's LLVM predates this CPU: install a newer PoCL (Debian and Ubuntu: "
        "`apt install pocl-opencl-icd`), or use backend='reference'"
    )


_PROBE_SOURCE = "__kernel void probe(__global float *a) { a[get_global_id(0)] *= 2.0f; }"


def _build_problem(cl, context) -> str | None:
    """None if the context's device builds a one-line kernel, else the first line of its build log."""
    try:
        cl.Program(context, _PROBE_SOURCE).build()
    except cl.Error as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if "error" in ln.lower() and ln.strip()]
        detail = [ln for ln in lines if not ln.lower().startswith("clbuildprogram")]
        return (detail or lines or [str(exc).strip()])[0][:300]
    return None


# Voxel types the kernels read as they are (VOXEL_T); any other is converted to float32.
VOXEL_TYPES = {
    np.dtype(np.uint8): "uchar",
    np.dtype(np.int8): "char",
    np.dtype(np.uint16): "ushort",
    np.dtype(np.int16): "short",
    np.dtype(np.float32): "float",
}


@dataclass(frozen=True, eq=False)
class DeviceVolume:
    """A voxel array on an OpenCL device, shared by the renderers that sample it.

    Attributes
    ----------
    host : (z, y, x) ndarray
        C-contiguous, of a :data:`VOXEL_TYPES` dtype; on a CPU device the buffer reads it in
        place, so it lives as long as this object.
    voxel_type : str
        The OpenCL C type the kernels read (``VOXEL_T``).
    buffer : pyopencl.Buffer
    backend : OpenCLBackend
    """

    host: np.ndarray
    voxel_type: str
    buffer: object
    backend: OpenCLBackend

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.host.shape)


def device_dtype(dtype) -> np.dtype:
    """The type a voxel array has on the device: its own where the kernels read it (:data:`VOXEL_TYPES`), else float32."""
    dtype = np.dtype(dtype)
    return dtype if dtype in VOXEL_TYPES else np.dtype(np.float32)


def upload_volume(data: np.ndarray, backend: OpenCLBackend) -> DeviceVolume:
    """Hand ``data`` to the device (a finite, size-checked array: the caller's checks) as its kernels read it."""
    host = np.ascontiguousarray(data, dtype=device_dtype(data.dtype))
    return DeviceVolume(host, VOXEL_TYPES[host.dtype], backend.read_only_buffer(host), backend)


BACKENDS = ("auto", "opencl", "reference")


def resolve_backend(backend: str) -> str:
    """The one place a renderer's backend is chosen: ``"opencl"``, ``"reference"`` (float64 numpy), or
    ``"auto"`` (OpenCL where a device exists, else the reference, said once in the log).

    Raises
    ------
    RenderError
        For a name that is none of :data:`BACKENDS`; ``OpenCLUnavailableError`` for ``"opencl"``
        without a device (when the renderer first asks for it).
    """
    if backend not in BACKENDS:
        raise RenderError(f"backend must be one of {', '.join(map(repr, BACKENDS))}, got {backend!r}")
    if backend != "auto":
        return backend
    try:
        opencl_backend()
    except OpenCLUnavailableError as exc:
        _say_fallback_once(str(exc))
        return "reference"
    return "opencl"


@lru_cache(maxsize=1)
def _say_fallback_once(reason: str) -> None:
    log.warning("no OpenCL device (%s): rendering with the float64 reference (slow)", reason)


def _with_includes(source_name: str) -> str:
    """The kernel source with each ``#include "name.cl"`` line replaced by that file (once)."""
    import re

    seen: set[str] = set()

    def expand(name: str) -> str:
        if name in seen:
            return ""
        seen.add(name)
        text = (KERNEL_DIR / name).read_text()
        return re.sub(r'^#include "([\w.]+\.cl)"\s*$', lambda m: expand(m[1]), text, flags=re.MULTILINE)

    return expand(source_name)


@lru_cache(maxsize=64)
def _build(context, source_name: str, options: tuple[str, ...]):
    cl = _cl()
    source = _with_includes(source_name)
    with warnings.catch_warnings():
        # Compiler chatter is not an error; keep it in the debug log.
        warnings.simplefilter("ignore", cl.CompilerWarning)
        try:
            program = cl.Program(context, source).build(options=list(options))
        except cl.RuntimeError as exc:
            raise RenderError(f"OpenCL build of {source_name} with {list(options)} failed:\n{exc}") from exc
    return program


def build_program(backend: OpenCLBackend, source_name: str, defines: dict[str, str | None]):
    """Build ``kernels/<source_name>`` with ``-D`` defines (None: a bare ``-D NAME``).

    Built with the kernels' argument names and types kept, so that :func:`set_kernel_arguments`
    fills them by name from the one declaration, the kernel's OpenCL C signature.
    """
    options = ["-cl-mad-enable", "-cl-kernel-arg-info"]
    for key, value in sorted(defines.items()):
        options.append(f"-D{key}" if value is None else f"-D{key}={value}")
    return _build(backend.context, source_name, tuple(options))


#: The scalar argument types the kernels use, as the host must pass them.
_SCALAR_TYPES = {"int": np.int32, "uint": np.uint32, "float": np.float32, "long": np.int64}


@lru_cache(maxsize=64)
def _kernel_signature(program, function_name: str) -> tuple[tuple[str, object | None], ...]:
    """``(name, numpy scalar type or None for a buffer)`` of each argument of a built kernel, in order.

    Keyed by program and name: the renderers make a new kernel object per render of one program.
    """
    cl = _cl()
    kernel = cl.Kernel(program, function_name)
    private = cl.kernel_arg_address_qualifier.PRIVATE
    signature = []
    for i in range(kernel.num_args):
        name = kernel.get_arg_info(i, cl.kernel_arg_info.NAME)
        type_name = kernel.get_arg_info(i, cl.kernel_arg_info.TYPE_NAME).strip()
        if kernel.get_arg_info(i, cl.kernel_arg_info.ADDRESS_QUALIFIER) != private:
            signature.append((name, None))
        elif type_name in _SCALAR_TYPES:
            signature.append((name, _SCALAR_TYPES[type_name]))
        else:
            raise RenderError(f"kernel {kernel.function_name}: argument {name!r} of type {type_name!r} has no host type")
    return tuple(signature)


def set_kernel_arguments(kernel, **values) -> None:
    """Set ``kernel``'s arguments by name, in the order and with the scalar types of its OpenCL C signature.

    The signature is the one declaration of an argument block: the host names each argument
    (buffers as buffers, scalars as Python numbers) and never repeats the list or its order.

    Raises
    ------
    RenderError
        Naming the arguments missing or not in the signature (a misspelt name).
    """
    signature = _kernel_signature(kernel.program, kernel.function_name)
    names = [name for name, _ in signature]
    missing, unknown = [n for n in names if n not in values], sorted(set(values) - set(names))
    if missing or unknown:
        raise RenderError(f"kernel {kernel.function_name}: arguments missing {missing}, not in its signature {unknown}")
    kernel.set_args(*(values[name] if kind is None else kind(values[name]) for name, kind in signature))
