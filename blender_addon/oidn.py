"""Open Image Denoise, called in this process on the library that ships inside ``bpy``.

Cycles (5.0.1, CPU) creates a new OIDN device for every denoise call, and the device's start costs about 20 ms,
a large share of a crop's denoising. :class:`Denoiser` keeps one device for the session and gives each image
exactly what Cycles gives it (``intern/cycles/integrator/denoiser_oidn.cpp``): the Combined pass as the sum of
its samples (the mean when adaptive sampling varies the count per pixel), the denoising albedo and normal passes
as means, rows bottom to top, ``hdr`` on, ``cleanAux`` unless the guide prefilter is ``fast``, the guides
denoised first with the ``accurate`` prefilter, and the same quality. The result is Cycles' denoised image
bit for bit (``tests/test_denoise.py``), so nothing downstream can tell which of the two denoised it.

The binding is ``ctypes`` on the very library file Cycles loaded: a second OIDN build beside it (a wheel of its
own) would share its soname and could bind to either. Where the library is not found, :func:`open_denoiser`
returns None and the renderer leaves denoising to Cycles.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

# OIDN's C API constants (include/OpenImageDenoise/oidn.h).
_DEVICE_TYPE_CPU = 1
_FORMAT_FLOAT3 = 3
_ERROR_NONE = 0
_QUALITY = {"fast": 4, "balanced": 5, "high": 6}
_MIN_VERSION = 20300  # the "fast" quality, and the API used here

_V = ctypes.c_void_p
_S = ctypes.c_char_p
_SIGNATURES = {
    "oidnNewDevice": (_V, [ctypes.c_int]),
    "oidnSetDeviceBool": (None, [_V, _S, ctypes.c_bool]),
    "oidnSetDeviceInt": (None, [_V, _S, ctypes.c_int]),
    "oidnGetDeviceInt": (ctypes.c_int, [_V, _S]),
    "oidnCommitDevice": (None, [_V]),
    "oidnGetDeviceError": (ctypes.c_int, [_V, ctypes.POINTER(_S)]),
    "oidnReleaseDevice": (None, [_V]),
    "oidnNewFilter": (_V, [_V, _S]),
    "oidnSetSharedFilterImage": (None, [_V, _S, _V, ctypes.c_int] + [ctypes.c_size_t] * 5),
    "oidnSetFilterBool": (None, [_V, _S, ctypes.c_bool]),
    "oidnSetFilterInt": (None, [_V, _S, ctypes.c_int]),
    "oidnCommitFilter": (None, [_V]),
    "oidnExecuteFilter": (None, [_V]),
    "oidnReleaseFilter": (None, [_V]),
}


def _malloc_trim():
    """The C library's ``malloc_trim`` (glibc), or a no-op where it has none."""
    try:
        return ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return lambda _pad: 0


_MALLOC_TRIM = _malloc_trim()


class DenoiseError(RuntimeError):
    """OIDN reported an error (its message is in the text)."""


def library_path() -> Path | None:
    """The OIDN library inside the installed ``bpy`` package, or None where this build has none beside it."""
    import bpy

    # bpy.__file__ is its scripts module (bpy/5.0/scripts/modules/bpy/__init__.py); the libraries lie in a
    # folder of the package above it.
    for root in Path(bpy.__file__).resolve().parents:
        for pattern in ("lib/libOpenImageDenoise.so.*", "lib/libOpenImageDenoise.*.dylib", "OpenImageDenoise.dll",
                        "lib/OpenImageDenoise.dll"):
            found = sorted(p for p in root.glob(pattern) if "_core" not in p.name and "_device" not in p.name)
            if found:
                return found[0]
        if root.name == "site-packages":
            break
    return None


def open_denoiser(threads: int | None = None) -> Denoiser | None:
    """A :class:`Denoiser` on ``bpy``'s own OIDN, or None where it is missing or older than 2.3."""
    path = library_path()
    if path is None:
        return None
    try:
        denoiser = Denoiser(ctypes.CDLL(str(path)), threads)
    except (OSError, AttributeError, DenoiseError):
        return None
    if denoiser.version < _MIN_VERSION:
        denoiser.close()
        return None
    return denoiser


class Denoiser:
    """One OIDN CPU device for the session; :meth:`denoise` filters one image with a new filter on it."""

    def __init__(self, lib: ctypes.CDLL, threads: int | None = None):
        for name, (restype, argtypes) in _SIGNATURES.items():
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = restype, argtypes
        self._lib = lib
        self._device = lib.oidnNewDevice(_DEVICE_TYPE_CPU)
        if not self._device:
            raise DenoiseError("oidnNewDevice returned no CPU device")
        lib.oidnSetDeviceBool(self._device, b"setAffinity", False)  # as Cycles: Blender's threads stay where they are
        if threads:
            lib.oidnSetDeviceInt(self._device, b"numThreads", int(threads))
        lib.oidnCommitDevice(self._device)
        self._check("creating the device")
        self.version = lib.oidnGetDeviceInt(self._device, b"version")

    def close(self) -> None:
        """Release the device (the session's end)."""
        if self._device:
            self._lib.oidnReleaseDevice(self._device)
            self._device = None

    def _check(self, doing: str) -> None:
        message = _S()
        code = self._lib.oidnGetDeviceError(self._device, ctypes.byref(message))
        if code != _ERROR_NONE:
            text = message.value.decode(errors="replace") if message.value else "no message"
            raise DenoiseError(f"Open Image Denoise error {code} while {doing}: {text}")

    def _filter(self, images: dict[str, np.ndarray], quality: str, clean_aux: bool | None) -> None:
        """Run one "RT" filter over ``images`` ({"color"|"albedo"|"normal"|"output": (h, w, 3) float32})."""
        lib = self._lib
        flt = lib.oidnNewFilter(self._device, b"RT")
        self._check("creating a filter")
        try:
            for name, image in images.items():
                h, w = image.shape[:2]
                lib.oidnSetSharedFilterImage(flt, name.encode(), image.ctypes.data, _FORMAT_FLOAT3, w, h, 0, 0, 0)
            if "color" in images:
                lib.oidnSetFilterBool(flt, b"hdr", True)
                lib.oidnSetFilterBool(flt, b"srgb", False)
                if clean_aux:
                    lib.oidnSetFilterBool(flt, b"cleanAux", True)
            lib.oidnSetFilterInt(flt, b"quality", _QUALITY[quality])
            lib.oidnCommitFilter(flt)
            self._check("committing a filter")
            lib.oidnExecuteFilter(flt)
            self._check("denoising")
        finally:
            lib.oidnReleaseFilter(flt)

    def denoise(self, color: np.ndarray, albedo: np.ndarray | None = None, normal: np.ndarray | None = None,
                quality: str = "high", prefilter: str = "none") -> np.ndarray:
        """Denoised ``color``, as Cycles' denoiser makes it from the same passes.

        ``color``: (h, w, 3) float32 linear RGB in Cycles' units (see the module docstring), row 0 at the top;
        ``albedo``, ``normal``: (h, w, 3) float32 guide passes (means) or None; ``quality``: high | balanced |
        fast; ``prefilter``: none | fast | accurate (the guides' treatment). Returns (h, w, 3) float32, row 0 at
        the top.
        """
        if quality not in _QUALITY:
            raise ValueError(f"quality {quality!r}: one of {', '.join(_QUALITY)}")
        if prefilter not in ("none", "fast", "accurate"):
            raise ValueError(f"prefilter {prefilter!r}: one of none, fast, accurate")
        if normal is not None and albedo is None:
            raise ValueError("a normal guide needs an albedo guide (OIDN's RT filter)")

        def bottom_up(a: np.ndarray) -> np.ndarray:  # Cycles' buffers run bottom to top; the CNN sees them so
            return np.ascontiguousarray(a[::-1], dtype=np.float32)

        images = {"color": bottom_up(color)}
        for name, guide in (("albedo", albedo), ("normal", normal)):
            if guide is None:
                continue
            images[name] = bottom_up(guide)
            if prefilter == "accurate":
                self._filter({name: images[name], "output": images[name]}, quality, None)
        images["output"] = np.empty_like(images["color"])
        self._filter(images, quality, clean_aux=prefilter in ("none", "accurate"))
        # The filter's scratch memory (megabytes, a new size every crop) is freed into the heap, where freed
        # blocks of varying sizes fragmented it: RSS grew 75-115 MiB over 600-1,000 views without this.
        _MALLOC_TRIM(0)
        return images["output"][::-1]
