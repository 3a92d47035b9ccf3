"""JPEG decoding that treats every libjpeg warning as an error.

libjpeg-turbo recovers from damaged entropy-coded data ("Corrupt JPEG data: bad Huffman code", "N extraneous
bytes before marker", "premature end of data segment") and returns an image whose pixels are wrong by up to 255.
OpenCV prints that warning on the C stderr and returns the image as if nothing happened; Pillow swallows it.
Neither can be caught from Python, so a flipped byte would be converted into a shard. simplejpeg wraps the same
libjpeg-turbo and, with ``strict=True``, raises on any warning; with accurate DCT and fancy upsampling (the
defaults below) it returns the same pixels as ``cv2.imdecode`` for a sound file. Chosen over capturing file
descriptor 2 around ``cv2.imdecode`` (process-wide, races with every other thread that writes to stderr).

A flip that keeps the Huffman stream decodable cannot be seen by any decoder; only a checksum of the file could.
"""

from __future__ import annotations

import numpy as np
import simplejpeg

from datakit.raw.codec_base import CodecError, PathLike

__all__ = ["decode_jpeg_bgr"]


def decode_jpeg_bgr(path: PathLike, data: bytes) -> np.ndarray:
    """``data`` as ``cv2.imdecode(..., IMREAD_UNCHANGED)`` would return it (uint8 (H, W) for a greyscale file,
    (H, W, 3) BGR otherwise; EXIF orientation ignored), or a :class:`CodecError` naming ``path`` when libjpeg
    reports anything, a warning included."""
    try:
        _, _, colorspace, _ = simplejpeg.decode_jpeg_header(data)
        grey = colorspace.lower() == "gray"
        img = simplejpeg.decode_jpeg(
            data, colorspace="GRAY" if grey else "BGR", fastdct=False, fastupsample=False, strict=True
        )
    except (
        ValueError,
        RuntimeError,
    ) as e:  # simplejpeg reports libjpeg's errors and (strict) warnings as ValueError
        raise CodecError(path, f"corrupt JPEG ({e}); libjpeg's warnings are errors here") from None
    return np.ascontiguousarray(img[..., 0]) if grey else img
