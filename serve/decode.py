"""Request bodies -> path images: PNG/JPEG, raw grayscale bytes with a declared shape, or base64 in JSON.

Every refusal is a ``RequestError`` carrying the HTTP status a client should see, so the
endpoints stay a few lines and the error mapping lives in one place.
"""
from __future__ import annotations

import base64
import binascii
import io
import re
import struct

import numpy as np

from edgebc.runtime.errors import EdgeBCError
from edgebc.runtime.imagespec import as_gray

#: Content types /act and /demonstrations accept as an image body.
IMAGE_TYPES = ("image/png", "image/jpeg")
RAW_TYPE = "application/octet-stream"
JSON_TYPE = "application/json"
BODY_TYPES = (*IMAGE_TYPES, RAW_TYPE, JSON_TYPE)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_SHAPE = re.compile(r"^\s*(\d{1,6})\s*[xX,]\s*(\d{1,6})(?:\s*[xX,]\s*(\d{1,2}))?\s*$")


class RequestError(EdgeBCError):
    """A request the server refuses: ``status`` is the HTTP status, ``code`` a stable machine-readable name."""

    def __init__(self, status: int, code: str, message: str, **extra):
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.extra = extra


def media_type(content_type: str | None) -> str:
    """``'image/png; charset=x'`` -> ``'image/png'``; '' when absent."""
    return (content_type or "").split(";", 1)[0].strip().lower()


def parse_shape(text: str) -> tuple[int, ...]:
    """``'64x64'`` / ``'64x64x3'`` / ``'64,64'`` -> (64, 64) / (64, 64, 3); 400 when malformed."""
    m = _SHAPE.match(text or "")
    if not m:
        raise RequestError(400, "bad_shape", f"image shape {text!r} is not HxW or HxWxC (e.g. 64x64)")
    return tuple(int(g) for g in m.groups() if g is not None)


def image_header_size(data: bytes, mtype: str) -> tuple[int, int]:
    """(height, width) from a PNG/JPEG header without decoding the pixels (so a tiny body cannot
    declare a gigapixel image and make us allocate it); 400 when it is not that kind of image."""
    if mtype == "image/png" and len(data) >= 24 and data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])  # IHDR is the first chunk; reading it is ~50x quicker than Pillow
        return h, w
    from PIL import Image, UnidentifiedImageError

    want = {"image/png": "PNG", "image/jpeg": "JPEG"}[mtype]
    try:
        with Image.open(io.BytesIO(data), formats=[want]) as im:
            w, h = im.size
    except Image.DecompressionBombError:  # Pillow's own guard, far above ours: a header claiming ~180+ Mpx
        raise RequestError(
            413, "image_too_large", "image header declares an absurd size (decompression bomb)"
        ) from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
        raise RequestError(400, "not_an_image", f"body is not a readable {want} image") from None
    return h, w


class ImageDecoder:
    """Turns request bodies into the policy's H x W uint8 input, enforcing size and pixel limits."""

    def __init__(self, shape: tuple[int, int], max_image_pixels: int = 2048 * 2048):
        self.shape = tuple(shape)
        self.max_image_pixels = int(max_image_pixels)

    # -- checks shared by every encoding -------------------------------------------------
    def _check_dims(self, h: int, w: int, resize: bool) -> None:
        if h < 1 or w < 1:
            raise RequestError(400, "empty_image", f"image has no pixels ({h}x{w})")
        if (h, w) == self.shape:
            return
        if h * w > self.max_image_pixels:
            raise RequestError(
                413,
                "image_too_large",
                f"image is {h}x{w} = {h * w} pixels, the limit is {self.max_image_pixels}",
                expected_shape=list(self.shape),
            )
        if not resize:
            raise RequestError(
                422,
                "wrong_size",
                f"image is {h}x{w}, the policy expects {self.shape[0]}x{self.shape[1]} "
                "(send that size, or add ?resize=true)",
                expected_shape=list(self.shape),
            )

    def _finish(self, img: np.ndarray, resize: bool, bgr: bool) -> np.ndarray:
        if img.dtype != np.uint8:
            raise RequestError(
                422, "wrong_dtype", f"image must be 8-bit, got {img.dtype}", expected_shape=list(self.shape)
            )
        if img.ndim == 3 and img.shape[2] not in (1, 3):
            raise RequestError(
                422,
                "wrong_channels",
                f"image has {img.shape[2]} channels; send grayscale (1) or RGB (3), no alpha",
                expected_shape=list(self.shape),
            )
        if bgr and img.ndim == 3 and img.shape[2] == 3:
            import cv2

            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)  # OpenCV decodes to BGR; as_gray assumes RGB
        self._check_dims(img.shape[0], img.shape[1], resize)
        return as_gray(img, self.shape, resize=resize)

    # -- encodings ---------------------------------------------------------------------
    def encoded(self, data: bytes, mtype: str, *, resize: bool = False) -> np.ndarray:
        """A PNG or JPEG file's bytes."""
        import cv2

        if not data:
            raise RequestError(400, "empty_body", "request body is empty; send the image")
        self._check_dims(*image_header_size(data, mtype), resize)
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RequestError(400, "corrupt_image", "image is truncated or corrupt (OpenCV cannot decode it)")
        return self._finish(img, resize, bgr=True)

    def raw(self, data: bytes, shape_text: str | None, *, resize: bool = False) -> np.ndarray:
        """Raw uint8 pixels, row-major, with the shape given as ``HxW`` or ``HxWxC``."""
        if not data:
            raise RequestError(400, "empty_body", "request body is empty; send the image")
        if not shape_text:
            raise RequestError(
                400, "missing_shape", "raw pixels need their shape: an X-Image-Shape header or ?shape=HxW (e.g. 64x64)"
            )
        shape = parse_shape(shape_text)
        need = int(np.prod(shape))
        if len(data) != need:
            raise RequestError(
                400, "truncated_body", f"body has {len(data)} bytes, shape {'x'.join(map(str, shape))} needs {need}"
            )
        return self._finish(np.frombuffer(data, np.uint8).reshape(shape), resize, bgr=False)

    def base64(self, text: str, shape_text: str | None, *, resize: bool = False) -> np.ndarray:
        """Base64 of a PNG/JPEG file, or of raw pixels when ``shape_text`` is given."""
        try:
            data = base64.b64decode(text, validate=True)
        except (binascii.Error, ValueError):
            raise RequestError(400, "bad_base64", "image_b64 is not valid base64") from None
        if shape_text:
            return self.raw(data, shape_text, resize=resize)
        if data[:8] == PNG_SIGNATURE:
            return self.encoded(data, "image/png", resize=resize)
        if data[:3] == b"\xff\xd8\xff":
            return self.encoded(data, "image/jpeg", resize=resize)
        if not data:
            raise RequestError(400, "empty_body", "image_b64 is empty; send the image")
        raise RequestError(400, "not_an_image", "image_b64 is neither a PNG nor a JPEG (for raw pixels give 'shape')")
