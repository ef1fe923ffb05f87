"""Request bodies -> path images: PNG/JPEG, raw grayscale bytes with a declared shape, or base64 in JSON.

Reading is two steps. ``ImageDecoder.check_*`` reads only what an image *declares* (its header,
or the shape given with raw pixels) and refuses a wrong size, bit depth or channel count there,
before any pixel is decoded; it returns an ``ImageBody`` whose ``pixels`` says what decoding will
cost. ``ImageDecoder.decode`` then turns it into the policy's H x W uint8 input. Every refusal is a
``RequestError`` carrying the HTTP status a client should see, so the endpoints stay a few lines
and the error mapping lives in one place.
"""
from __future__ import annotations

import base64
import binascii
import io
import re
import struct
from dataclasses import dataclass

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
#: PNG colour type -> channels as decoded (palette: 3, or 4 with a tRNS chunk, which only decoding shows).
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}


class RequestError(EdgeBCError):
    """A request the server refuses: ``status`` is the HTTP status, ``code`` a stable machine-readable name."""

    def __init__(self, status: int, code: str, message: str, **extra):
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.extra = extra


@dataclass(frozen=True)
class ImageHeader:
    """What an image declares before decoding: size, bits per sample, channels (None: unknown)."""

    height: int
    width: int
    bits: int = 8
    channels: int | None = None


@dataclass(frozen=True)
class ImageBody:
    """A request's image, checked from its header and not yet decoded."""

    data: bytes
    kind: str  #: one of IMAGE_TYPES, or RAW_TYPE
    shape: tuple[int, ...]  #: (h, w) or (h, w, c) as declared
    resize: bool

    @property
    def pixels(self) -> int:
        """Declared height x width: what decoding and resizing this image will cost."""
        return self.shape[0] * self.shape[1]


def media_type(content_type: str | None) -> str:
    """``'image/png; charset=x'`` -> ``'image/png'``; '' when absent."""
    return (content_type or "").split(";", 1)[0].strip().lower()


def parse_shape(text: str) -> tuple[int, ...]:
    """``'64x64'`` / ``'64x64x3'`` / ``'64,64'`` -> (64, 64) / (64, 64, 3); 400 when malformed."""
    m = _SHAPE.match(text or "") if (text or "").isascii() else None
    if not m:
        raise RequestError(400, "bad_shape", f"image shape {text!r} is not HxW or HxWxC (e.g. 64x64)")
    return tuple(int(g) for g in m.groups() if g is not None)


def image_header(data: bytes, mtype: str) -> ImageHeader:
    """Size, bit depth and channels from a PNG/JPEG header without decoding the pixels (so a tiny body
    cannot declare a gigapixel image and make us allocate it); 400 when it is not that kind of image."""
    if mtype == "image/png" and len(data) >= 26 and data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR":
        # IHDR is the first chunk; reading it is ~50x quicker than Pillow.
        w, h, bits, colour = struct.unpack(">IIBB", data[16:26])
        return ImageHeader(h, w, bits, _PNG_CHANNELS.get(colour))
    from PIL import Image, UnidentifiedImageError

    want = {"image/png": "PNG", "image/jpeg": "JPEG"}[mtype]
    try:
        with Image.open(io.BytesIO(data), formats=[want]) as im:
            w, h = im.size
            bits = int(getattr(im, "bits", 8) or 8)
            # CMYK and YCCK JPEGs decode to 3 channels (OpenCV converts them); only L and RGB are 1 and 3.
            channels = {"L": 1, "RGB": 3, "CMYK": 3}.get(im.mode)
    except Image.DecompressionBombError:  # Pillow's own guard, far above ours: a header claiming ~180+ Mpx
        raise RequestError(
            413, "image_too_large", "image header declares an absurd size (decompression bomb)"
        ) from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
        raise RequestError(400, "not_an_image", f"body is not a readable {want} image") from None
    return ImageHeader(h, w, bits, channels)


def image_header_size(data: bytes, mtype: str) -> tuple[int, int]:
    """(height, width) from a PNG/JPEG header."""
    head = image_header(data, mtype)
    return head.height, head.width


class ImageDecoder:
    """Turns request bodies into the policy's H x W uint8 input, enforcing size, pixel and format limits."""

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

    def _check_format(self, bits: int, channels: int | None) -> None:
        if bits > 8:
            raise RequestError(
                422, "wrong_dtype", f"image must be 8-bit, got {bits}-bit", expected_shape=list(self.shape)
            )
        if channels is not None and channels not in (1, 3):
            raise RequestError(
                422,
                "wrong_channels",
                f"image has {channels} channels; send grayscale (1) or RGB (3), no alpha",
                expected_shape=list(self.shape),
            )

    # -- step 1: what the image declares ---------------------------------------------------
    def check_encoded(self, data: bytes, mtype: str, *, resize: bool = False) -> ImageBody:
        """A PNG or JPEG file's bytes, checked from its header."""
        if not data:
            raise RequestError(400, "empty_body", "request body is empty; send the image")
        head = image_header(data, mtype)
        self._check_dims(head.height, head.width, resize)
        self._check_format(head.bits, head.channels)
        return ImageBody(data, mtype, (head.height, head.width), resize)

    def check_raw(self, data: bytes, shape_text: str | None, *, resize: bool = False) -> ImageBody:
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
        self._check_dims(shape[0], shape[1], resize)
        self._check_format(8, shape[2] if len(shape) == 3 else None)
        return ImageBody(data, RAW_TYPE, shape, resize)

    def check_base64(self, text: str, shape_text: str | None, *, resize: bool = False) -> ImageBody:
        """Base64 of a PNG/JPEG file, or of raw pixels when ``shape_text`` is given."""
        try:
            data = base64.b64decode(text, validate=True)
        except (binascii.Error, ValueError):
            raise RequestError(400, "bad_base64", "image_b64 is not valid base64") from None
        if shape_text:
            return self.check_raw(data, shape_text, resize=resize)
        if data[:8] == PNG_SIGNATURE:
            return self.check_encoded(data, "image/png", resize=resize)
        if data[:3] == b"\xff\xd8\xff":
            return self.check_encoded(data, "image/jpeg", resize=resize)
        if not data:
            raise RequestError(400, "empty_body", "image_b64 is empty; send the image")
        raise RequestError(400, "not_an_image", "image_b64 is neither a PNG nor a JPEG (for raw pixels give 'shape')")

    # -- step 2: the pixels ----------------------------------------------------------------
    def decode(self, body: ImageBody) -> np.ndarray:
        """The checked image as the policy's H x W uint8 input."""
        if body.kind == RAW_TYPE:
            return self._finish(np.frombuffer(body.data, np.uint8).reshape(body.shape), body.resize, bgr=False)
        import cv2

        img = cv2.imdecode(np.frombuffer(body.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RequestError(400, "corrupt_image", "image is truncated or corrupt (OpenCV cannot decode it)")
        return self._finish(img, body.resize, bgr=True)

    def _finish(self, img: np.ndarray, resize: bool, bgr: bool) -> np.ndarray:
        # The header checks already held; these catch what only decoding shows (a palette with transparency).
        self._check_format(8 * img.dtype.itemsize, img.shape[2] if img.ndim == 3 else None)
        if bgr and img.ndim == 3 and img.shape[2] == 3:
            import cv2

            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)  # OpenCV decodes to BGR; as_gray assumes RGB
        self._check_dims(img.shape[0], img.shape[1], resize)
        return as_gray(img, self.shape, resize=resize)

    # -- both steps ------------------------------------------------------------------------
    def encoded(self, data: bytes, mtype: str, *, resize: bool = False) -> np.ndarray:
        return self.decode(self.check_encoded(data, mtype, resize=resize))

    def raw(self, data: bytes, shape_text: str | None, *, resize: bool = False) -> np.ndarray:
        return self.decode(self.check_raw(data, shape_text, resize=resize))

    def base64(self, text: str, shape_text: str | None, *, resize: bool = False) -> np.ndarray:
        return self.decode(self.check_base64(text, shape_text, resize=resize))
