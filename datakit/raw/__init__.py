"""Raw: reading the datasets' own on-disk encodings into arrays, and the contract each decoded array must meet.

Owns ``codecs`` (PNG / JPEG / EXR / JSON readers and the fixture writers), ``jpeg`` (JPEG decoding that
raises on libjpeg warnings), ``arrayfiles`` (HDF5, MATLAB,
npy containers), ``codec_base`` (the error that names the file, missing-file checks) and ``arrayspec`` (each
converter's expected dtype, shape and plausible range, checked after every decode).
May import: numpy, OpenCV, OpenEXR, h5py, simplejpeg; of datakit only ``datakit.exports`` (this face). Used by
``datakit.sources`` and ``datakit.synth``.
"""

from __future__ import annotations

from datakit.exports import lazy_exports

_EXPORTS: dict[str, tuple[str, str]] = {
    "CodecError": ("datakit.raw.codecs", "CodecError"),
    "require_file": ("datakit.raw.codecs", "require_file"),
    "read_image_rgb": ("datakit.raw.codecs", "read_image_rgb"),
    "read_png_rgb": ("datakit.raw.codecs", "read_png_rgb"),
    "read_png_u8": ("datakit.raw.codecs", "read_png_u8"),
    "read_png_u16": ("datakit.raw.codecs", "read_png_u16"),
    "read_exr_channel": ("datakit.raw.codecs", "read_exr_channel"),
    "read_hdf5": ("datakit.raw.codecs", "read_hdf5"),
    "read_npy": ("datakit.raw.codecs", "read_npy"),
    "read_mat": ("datakit.raw.codecs", "read_mat"),
    "read_json": ("datakit.raw.codecs", "read_json"),
    "ArraySpec": ("datakit.raw.arrayspec", "ArraySpec"),
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
