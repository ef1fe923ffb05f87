"""Simulated range sensors on the scooter: ultrasonic-like beams cast with one PyBullet ``rayTestBatch`` per step.

Each beam points at ``angles_deg`` from the heading (+ = left), horizontal at ``mount_height_m``, from the front of
the deck. A beam is a cone of ``cone_deg`` sampled by ``rays_per_beam`` rays and reports its nearest echo, as an
ultrasonic transducer reports the first echo in its cone. A reading is the distance plus Gaussian noise
(``sigma_m + sigma_rel * d``), clipped up to ``min_m`` (the blind zone still says "very close"); beyond ``max_m``,
nothing hit, or a dropout (probability ``dropout_prob`` per beam and frame) it is ``inf``. The noise and the
dropouts come from the episode's own generator, with a fixed number of draws per frame, so runs repeat exactly.

Rays see every body in the world (buildings, obstacles, actors) but the scooter itself and the ground: they are
cast from the true planar pose and stay horizontal, and a hit on either is dropped.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from .scooter import ScooterSpec


@dataclass(frozen=True)
class RangeSensorSpec:
    """A ring of range beams (SI units, angles in degrees)."""

    angles_deg: tuple[float, ...] = (-60.0, -25.0, 0.0, 25.0, 60.0)
    min_m: float = 0.2
    max_m: float = 4.0
    cone_deg: float = 15.0
    rays_per_beam: int = 3
    sigma_m: float = 0.01
    sigma_rel: float = 0.01
    dropout_prob: float = 0.02
    mount_height_m: float = 0.4
    mount_ahead_m: float = 0.02  # ahead of the deck's front edge

    def __post_init__(self):
        object.__setattr__(self, "angles_deg", tuple(float(a) for a in self.angles_deg))
        if not self.angles_deg:
            raise ValueError("angles_deg needs at least one beam")
        if not 0 < self.min_m < self.max_m:
            raise ValueError(f"need 0 < min_m < max_m, got {self.min_m}, {self.max_m}")
        for k in ("cone_deg", "sigma_m", "sigma_rel", "mount_height_m", "mount_ahead_m"):
            if not getattr(self, k) >= 0:
                raise ValueError(f"{k} must be >= 0, got {getattr(self, k)}")
        if not 0 <= self.dropout_prob < 1:
            raise ValueError(f"dropout_prob must be in [0, 1), got {self.dropout_prob}")
        if self.rays_per_beam < 1:
            raise ValueError(f"rays_per_beam must be >= 1, got {self.rays_per_beam}")

    def to_dict(self) -> dict:
        return asdict(self) | {"angles_deg": list(self.angles_deg)}


#: ``ultrasonic``: five automotive-style transducers (0.2-4 m, ~15 degree cones, 1 cm + 1 % noise, 2 % lost
#: echoes); ``ideal``: the same beams as single exact rays that never drop.
RANGE_SENSOR_PRESETS: dict[str, RangeSensorSpec] = {
    "ultrasonic": RangeSensorSpec(),
    "ideal": RangeSensorSpec(cone_deg=0.0, rays_per_beam=1, sigma_m=0.0, sigma_rel=0.0, dropout_prob=0.0),
}


class RangeSensors:
    """The beams of ``spec`` on a scooter of ``scooter`` geometry. ``reset(rng)`` per episode, then ``read``."""

    def __init__(self, spec: RangeSensorSpec = RangeSensorSpec(), scooter: ScooterSpec = ScooterSpec()):
        self.spec = spec
        s = spec
        n = s.rays_per_beam
        offsets = [0.0] if n == 1 else [s.cone_deg * (k / (n - 1) - 0.5) for k in range(n)]
        self._angles = np.radians([a + o for a in s.angles_deg for o in offsets])  # beam-major
        self._front = scooter.deck_length / 2 + s.mount_ahead_m
        self.n = len(s.angles_deg)
        self.rng = np.random.default_rng(0)

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def true_distances(self, world, x: float, y: float, yaw: float) -> np.ndarray:
        """Noise-free nearest echo per beam (inf when nothing within ``max_m``): one ``rayTestBatch``."""
        s, p = self.spec, world.p
        c, si = math.cos(yaw), math.sin(yaw)
        ox, oy = x + self._front * c, y + self._front * si
        a = self._angles + yaw
        dx, dy = np.cos(a), np.sin(a)
        z = s.mount_height_m
        frm = [[ox, oy, z]] * len(a)
        to = np.column_stack([ox + s.max_m * dx, oy + s.max_m * dy, np.full(len(a), z)]).tolist()
        hits = p.rayTestBatch(frm, to, numThreads=1, physicsClientId=world.client)
        own = (world.scooter.body, world.ground)
        d = np.array([h[2] * s.max_m if h[0] >= 0 and h[0] not in own else math.inf for h in hits])
        return d.reshape(self.n, -1).min(axis=1)

    def read(self, world, x: float, y: float, yaw: float) -> list[float]:
        """This frame's readings (m), one per beam in ``angles_deg`` order; ``inf`` for no echo or a dropout."""
        s = self.spec
        d = self.true_distances(world, x, y, yaw)
        noise = self.rng.standard_normal(self.n)  # drawn every frame, hit or not: the stream never shifts
        lost = self.rng.random(self.n) < s.dropout_prob
        with np.errstate(invalid="ignore"):
            r = d + noise * (s.sigma_m + s.sigma_rel * d)
        r = np.where(np.isfinite(d) & ~lost, np.maximum(r, s.min_m), math.inf)
        r[r > s.max_m] = math.inf
        return [float(v) for v in r]
