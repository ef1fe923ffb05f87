"""The PyBullet world of one town: a DIRECT client with the ground, buildings, obstacles and the scooter.

Static bodies have mass 0 and are rigid bodies in maximal coordinates (``useMaximalCoordinates``), not
fixed-base multibodies: PyBullet runs every multibody through its articulated-body pass each substep,
fixed or not, which measured ~0.8 us a body a substep (30 parked capsules: +25 us on ~80), while a
static rigid body costs nothing until something touches it. Contacts with them are the same contacts.
Buildings and obstacles are compound boxes, 16 per body (PyBullet's compound-shape limit), so a town is
a handful of bodies; ``batchPositions`` would need one shape size for all. Nothing is rendered by
PyBullet. Collisions come from contact points.
"""
from __future__ import annotations

import math

from .layout import TownLayout
from .scooter import Scooter, ScooterSpec, import_pybullet

#: Physics rate. 240 Hz (24 substeps per 10 Hz control step) measured ~350-750 control steps/s for
#: physics alone on the shared 2-core machine, leaving no room for planner, renderer and expert
#: within the 500 steps/s target; 120 Hz measured ~850-1250 and brakes, accelerates and turns the
#: same to within centimetres (see bench/bench_sim.py).
PHYSICS_HZ = 120.0
#: Measured: with friction 1.0 x 1.0 the sphere wheels saturate at 4.9 m/s^2 in a straight-line
#: brake; 1.5 lets the 6 m/s^2 hard brake through with margin (dry asphalt grip).
GROUND_FRICTION = 1.5
_COMPOUND_MAX = 16


class World:
    """One town in its own PyBullet client. ``rebuild()`` resets it exactly (for deterministic episodes)."""

    def __init__(self, layout: TownLayout, *, physics_hz: float = PHYSICS_HZ, scooter: ScooterSpec = ScooterSpec(),
                 ground_friction: float = GROUND_FRICTION):
        p = import_pybullet()
        self.ground_friction = float(ground_friction)  # read by rebuild(): a caller may change it between episodes

        self.p = p
        self.layout = layout
        self.physics_hz = float(physics_hz)
        self.spec = scooter
        self.client = p.connect(p.DIRECT)
        self.kind_of: dict[int, str] = {}
        self.rebuild()

    def rebuild(self) -> None:
        """Reset the simulation and create every body again: same calls, same state, same results."""
        p, c = self.p, self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(1.0 / self.physics_hz, physicsClientId=c)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=c)
        self.ground = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c),
                                        useMaximalCoordinates=1, physicsClientId=c)
        p.changeDynamics(self.ground, -1, lateralFriction=self.ground_friction, physicsClientId=c)
        self.kind_of = {}
        boxes = [(b.x, b.y, b.sx, b.sy, b.height, b.yaw) for b in self.layout.buildings]
        for body in self._static_boxes(boxes):
            self.kind_of[body] = "building"
        obs = [(o.x, o.y, o.length, o.width, o.height, o.yaw) for o in self.layout.obstacles]
        for body in self._static_boxes(obs):
            self.kind_of[body] = "obstacle"
        self.scooter = Scooter(c, self.spec)

    def _static_boxes(self, boxes: list[tuple]) -> list[int]:
        p, c = self.p, self.client
        bodies = []
        for i in range(0, len(boxes), _COMPOUND_MAX):
            chunk = boxes[i:i + _COMPOUND_MAX]
            shape = p.createCollisionShapeArray(
                [p.GEOM_BOX] * len(chunk),
                halfExtents=[[sx / 2, sy / 2, h / 2] for _, _, sx, sy, h, _ in chunk],
                collisionFramePositions=[[x, y, h / 2] for x, y, _, _, h, _ in chunk],
                collisionFrameOrientations=[p.getQuaternionFromEuler([0, 0, yaw]) for *_, yaw in chunk],
                physicsClientId=c)
            bodies.append(p.createMultiBody(0, shape, useMaximalCoordinates=1, physicsClientId=c))
        return bodies

    def add_body_kind(self, body: int, kind: str) -> None:
        """Register a body added by a caller (a vehicle, a pedestrian) so its contacts are reported."""
        self.kind_of[body] = kind

    def step_physics(self) -> None:
        self.p.stepSimulation(physicsClientId=self.client)

    def touching(self) -> dict[int, str]:
        """Bodies (other than the ground) the scooter touches now: body id -> kind."""
        out = {}
        for cp in self.p.getContactPoints(bodyA=self.scooter.body, physicsClientId=self.client):
            b = cp[2]
            if b != self.ground:
                out[b] = self.kind_of.get(b, "object")
        return out

    def tilt(self) -> float:
        """Angle (rad) between the deck's up axis and the vertical: a fallen scooter is near pi/2."""
        _, q = self.p.getBasePositionAndOrientation(self.scooter.body, physicsClientId=self.client)
        qx, qy, _, _ = q
        return math.acos(max(-1.0, min(1.0, 1 - 2 * (qx * qx + qy * qy))))

    def close(self) -> None:
        if self.client is not None and self.client >= 0:
            try:
                self.p.disconnect(physicsClientId=self.client)
            except Exception:  # already disconnected
                pass
            self.client = -1
