"""The path-image spec: the policy's only input, shared by renderer, dataset, models and runtime."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Annotated, Literal

import msgspec
import numpy as np

from .errors import InputError

#: Pixel values of a path image.
BACKGROUND = 0
PATH_VALUE = 255
STOP_VALUE = 128
#: Footprints of moving actors, drawn under the path only when the spec asks for them (``actors``).
ACTOR_VALUE = 64
#: The perceived-tracks layer (``tracks``): each track's footprint at TRACK_VALUE and, under it, where its
#: tracked velocity puts it after each quarter of the spec's ``track_horizon_s``, fading by TRACK_TRAIL_VALUES.
#: Every value lies in TRACK_RANGE, apart from the disc (128) and the path (255), so the layer splits into its
#: own plane.
TRACK_VALUE = 96
TRACK_TRAIL_VALUES = (80, 64, 48, 32)
#: How far ahead the trail reaches (s). A rider-limited stop from 20 km/h takes 2.9 s; with a 1.2 s trail (the
#: first layer, and what a spec without the field means) a walker 2 m from the path was drawn clear of it in the
#: very frames the expert stopped for it, and the policy trained on them hit 10-11 of 20 crossing walkers.
TRACK_HORIZON_S = 2.4
LEGACY_TRACK_HORIZON_S = 1.2
TRACK_HORIZON_RANGE = (0.4, 6.0)
TRACK_RANGE = (32, 96)
#: What the trail shows. ``absolute``: where the track's velocity takes it over the ground (what a spec without
#: the field means). ``relative``: where it goes relative to the scooter running straight on at its present
#: speed, the closing motion a collision depends on. One absolute frame cannot tell a scooter standing 16 m behind
#: a standing car from one closing on it at 2.8 m/s (the car has no trail in both); the teacher stops for the
#: second and goes for the first, and the camera bundle trained on absolute trails stood behind such a car for
#: good. In a relative frame the closing scooter draws the car's trail 6.7 m towards itself, the standing one none.
TRACK_MOTIONS = ("absolute", "relative")
#: What the stop disc marks. ``oracle``: every stop, an actor conflict the planner predicted from the true
#: state included (a planner with perfect perception). ``perceived``: only the map's stops (lights, stop
#: signs); a policy must yield to actors from what the image shows of them (the tracks layer, if any).
YIELD_CUES = ("oracle", "perceived")
VIEWS = ("camera", "bev")
#: Side lengths a path image may have, in pixels. Below 8 a polyline is no longer readable; above 1024
#: one frame alone is 1 MB of uint8 and a batch buffer grows into gigabytes (100000 x 100000 asked for 37 GiB).
MIN_SIDE, MAX_SIDE = 8, 1024
MAX_WAYPOINTS = 256

Side = Annotated[int, msgspec.Meta(ge=MIN_SIDE, le=MAX_SIDE)]


class ImageSpecSchema(msgspec.Struct, forbid_unknown_fields=True):
    """An image spec as it is written in JSON (manifest, checkpoint, dataset meta): integer sizes within
    MIN_SIDE..MAX_SIDE, a known view, and the fixed pixel encoding this edgebc renders."""

    height: Side = 64
    width: Side = 64
    view: Literal["camera", "bev"] = "camera"
    n_waypoints: Annotated[int, msgspec.Meta(ge=1, le=MAX_WAYPOINTS)] = 10
    dtype: Literal["uint8"] = "uint8"
    background: Literal[0] = 0
    path_value: Literal[255] = 255
    stop_value: Literal[128] = 128
    actors: bool = False
    tracks: bool = False
    yield_cue: Literal["oracle", "perceived"] = "oracle"  # absent (every spec before it): oracle
    track_horizon_s: Annotated[float, msgspec.Meta(ge=TRACK_HORIZON_RANGE[0], le=TRACK_HORIZON_RANGE[1])] = (
        LEGACY_TRACK_HORIZON_S)  # absent (the first tracks layer): 1.2 s
    track_motion: Literal["absolute", "relative"] = "absolute"  # absent (every spec before it): absolute

    def to_spec(self) -> "ImageSpec":
        return ImageSpec(self.height, self.width, self.view, self.n_waypoints, self.actors, self.tracks,
                         self.yield_cue, float(self.track_horizon_s), self.track_motion)


@dataclass(frozen=True)
class ImageSpec:
    """Shape and encoding of a path image: grayscale uint8, black background,
    the next waypoints as a white polyline, a filled disc of 128 where the scooter must stop."""

    height: int = 64
    width: int = 64
    view: str = "camera"
    n_waypoints: int = 10
    #: Also draw moving actors' true footprints (ACTOR_VALUE) under the path; off keeps the reference format.
    actors: bool = False
    #: Also draw the perceived tracks with their predicted motion (TRACK_* values) under the path.
    tracks: bool = False
    #: What the stop disc marks (YIELD_CUES).
    yield_cue: str = "oracle"
    #: How far ahead the tracks' trail reaches (s), with ``tracks``.
    track_horizon_s: float = TRACK_HORIZON_S
    #: What the trail shows (TRACK_MOTIONS), with ``tracks``.
    track_motion: str = "absolute"

    def __post_init__(self) -> None:
        for name in ("height", "width", "n_waypoints"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"image {name} must be an integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        if not (MIN_SIDE <= self.height <= MAX_SIDE and MIN_SIDE <= self.width <= MAX_SIDE):
            raise ValueError(
                f"image size {self.height}x{self.width} is outside {MIN_SIDE}..{MAX_SIDE} pixels per side"
            )
        if not isinstance(self.actors, (bool, np.bool_)):
            raise ValueError(f"image actors must be true or false, got {self.actors!r}")
        object.__setattr__(self, "actors", bool(self.actors))
        if not isinstance(self.tracks, (bool, np.bool_)):
            raise ValueError(f"image tracks must be true or false, got {self.tracks!r}")
        object.__setattr__(self, "tracks", bool(self.tracks))
        if self.actors and self.tracks:
            raise ValueError("draw the true actors or the perceived tracks, not both (their pixel values overlap)")
        if self.yield_cue not in YIELD_CUES:
            raise ValueError(f"unknown yield_cue {self.yield_cue!r} (expected one of {', '.join(YIELD_CUES)})")
        h = self.track_horizon_s
        if isinstance(h, bool) or not isinstance(h, (int, float, np.floating)) or not (
                TRACK_HORIZON_RANGE[0] <= h <= TRACK_HORIZON_RANGE[1]):
            raise ValueError(f"track_horizon_s must be a number of seconds in {TRACK_HORIZON_RANGE[0]}.."
                             f"{TRACK_HORIZON_RANGE[1]}, got {h!r}")
        # without the layer the horizon means nothing: one value, so specs read from files compare equal
        object.__setattr__(self, "track_horizon_s", float(h) if self.tracks else TRACK_HORIZON_S)
        if self.track_motion not in TRACK_MOTIONS:
            raise ValueError(f"unknown track_motion {self.track_motion!r} (expected one of {', '.join(TRACK_MOTIONS)})")
        if not self.tracks:
            object.__setattr__(self, "track_motion", "absolute")
        if not 1 <= self.n_waypoints <= MAX_WAYPOINTS:
            raise ValueError(f"n_waypoints {self.n_waypoints} is outside 1..{MAX_WAYPOINTS}")
        if self.view not in VIEWS:
            raise ValueError(f"unknown view {self.view!r} (expected one of {', '.join(VIEWS)})")

    @property
    def track_trail_s(self) -> tuple[float, ...]:
        """The seconds ahead at which each trail step (TRACK_TRAIL_VALUES) is drawn."""
        n = len(TRACK_TRAIL_VALUES)
        return tuple(self.track_horizon_s * (k + 1) / n for k in range(n))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def to_dict(self) -> dict:
        d = asdict(self)
        # written only when not the default, so older specs read exactly as before
        for k, default in (("actors", False), ("tracks", False), ("yield_cue", "oracle"),
                           ("track_motion", "absolute")):
            if d[k] == default:
                d.pop(k)
        if not self.tracks:
            d.pop("track_horizon_s")  # it means nothing without the layer
        return d | {
            "dtype": "uint8",
            "background": BACKGROUND,
            "path_value": PATH_VALUE,
            "stop_value": STOP_VALUE,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "ImageSpec":
        """Validate a JSON image spec (see ImageSpecSchema); anything else is a one-line ValueError."""
        from .versioned import describe_validation_error

        try:
            return msgspec.convert(d, ImageSpecSchema).to_spec()
        except msgspec.ValidationError as e:
            raise ValueError(describe_validation_error(e, root="image_spec")) from None


def without_tracks(image: np.ndarray) -> np.ndarray:
    """A copy of a path image with its perceived-tracks layer erased (every pixel in TRACK_RANGE to BACKGROUND): the
    frame as it would be with no actor about. The path and the stop disc stay."""
    lo, hi = TRACK_RANGE
    return np.where((image >= lo) & (image <= hi), BACKGROUND, image).astype(image.dtype, copy=False)


def rgb_to_gray(image: np.ndarray) -> np.ndarray:
    """H x W x 3 uint8 RGB -> H x W gray, bit-exact with OpenCV's COLOR_RGB2GRAY (its 15-bit fixed-point weights).

    In numpy so that the runtime needs no OpenCV to take colour arrays.
    """
    rgb = image.astype(np.uint32)
    y = rgb[..., 0] * 9798 + rgb[..., 1] * 19235 + rgb[..., 2] * 3735 + (1 << 14)
    return (y >> 15).astype(np.uint8)


def as_gray(image: np.ndarray, shape: tuple[int, int], *, resize: bool = False) -> np.ndarray:
    """Return ``image`` as a C-contiguous uint8 H x W array of ``shape``.

    Accepts H x W, H x W x 1 and H x W x 3 (converted to gray). A wrong size is an
    InputError unless ``resize`` is true; a float or int array that is not uint8 is refused
    rather than silently rescaled.
    """
    if not isinstance(image, np.ndarray):
        raise InputError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise InputError(f"image dtype must be uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    elif image.ndim == 3 and image.shape[2] == 3:
        image = rgb_to_gray(image)
    elif image.ndim != 2:
        raise InputError(f"image must be HxW, HxWx1 or HxWx3, got shape {image.shape}")
    if image.shape != tuple(shape):
        if not resize:
            raise InputError(
                f"image is {image.shape[0]}x{image.shape[1]}, the policy expects {shape[0]}x{shape[1]} "
                "(pass resize=True to resize)"
            )
        from .extras import require

        cv2 = require("cv2", "images")
        image = cv2.resize(image, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(image)
