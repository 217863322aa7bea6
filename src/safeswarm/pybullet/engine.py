"""One episode's scene in PyBullet: the drones as rigid bodies, everything else kinematic.

Built from the JAX world's state after reset, so the layout, pads, pedestrians and start poses
are the fast simulator's own for that episode seed. Obstacles are static bodies; pads and
pedestrians are massless bodies moved along with the JAX world's crowd model and pad paths;
drones are loaded from our URDF with their episode's mass and flown by `SwarmControl`'s forces.
PyBullet's damping is turned off: the fast simulator has none beyond the model's drag.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from safeswarm.pybullet.urdf import model_inertia, urdf_path

GRAVITY = 9.81  # crazyflow's gravity vector is (0, 0, −9.81)


class Touched(NamedTuple):
    """Which kinds of body each drone touched during a physics step, (N,) bool each."""

    drone: np.ndarray
    obstacle: np.ndarray
    pedestrian: np.ndarray
    floor: np.ndarray
    other_pad: np.ndarray
    own_pad: np.ndarray

    def __or__(self, other: "Touched") -> "Touched":
        return Touched(*(a | b for a, b in zip(self, other)))

    @classmethod
    def none(cls, n: int) -> "Touched":
        return cls(*(np.zeros(n, bool) for _ in range(6)))


def connect(gui: bool = False) -> int:
    import pybullet as p

    if gui:
        client = p.connect(p.GUI)
        if client < 0:
            from safeswarm.errors import SafeSwarmError

            raise SafeSwarmError("--gui: PyBullet could not open its viewer (no display?); run without --gui")
        return client
    return p.connect(p.DIRECT)


class Scene:
    """The bodies of one episode in PyBullet client `client`; `fly` advances one physics step."""

    def __init__(self, client: int, scenario, models: list[str], layout, pad_pos: np.ndarray,
                 crowd_pos: np.ndarray, drone_pos: np.ndarray, masses: np.ndarray):
        import pybullet as p

        self.p, self.c = p, client
        sc = scenario
        self.sc = sc
        c = client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -GRAVITY, physicsClientId=c)
        p.setTimeStep(1.0 / sc.physics_hz, physicsClientId=c)
        self.floor = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c),
                                       physicsClientId=c)
        self.obstacles = []
        for x, y, r, h in np.asarray(layout.cyl, np.float64):
            self.obstacles.append(self._static(p.createCollisionShape(p.GEOM_CYLINDER, radius=r, height=h,
                                                                      physicsClientId=c), (x, y, h / 2)))
        for x, y, hx, hy, h in np.asarray(layout.box, np.float64):
            self.obstacles.append(self._static(p.createCollisionShape(p.GEOM_BOX, halfExtents=(hx, hy, h / 2),
                                                                      physicsClientId=c), (x, y, h / 2)))
        ped = p.createCollisionShape(p.GEOM_CYLINDER, radius=sc.pedestrians.radius, height=sc.pedestrians.height,
                                     physicsClientId=c)
        self.pedestrians = [self._static(ped, (x, y, sc.pedestrians.height / 2)) for x, y in crowd_pos]
        pad = p.createCollisionShape(p.GEOM_CYLINDER, radius=sc.pads.radius, height=sc.pads.height, physicsClientId=c)
        self.pads = [self._static(pad, (x, y, sc.pads.height / 2)) for x, y, _ in pad_pos]
        self.drones = []
        for i, model in enumerate(models):
            body = p.loadURDF(str(urdf_path(model, sc.drones.radius, sc.drones.height)), drone_pos[i].tolist(),
                              flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
            # Bullet recomputes the inertia from the collision shape when the mass changes (the
            # cylinder gave 2-3x the model's): the model's own is passed again, unscaled, as the
            # fast simulator keeps it under the episode's mass jitter.
            inertia = np.diag(model_inertia(model)[1]).tolist()
            p.changeDynamics(body, -1, mass=float(masses[i]), localInertiaDiagonal=inertia, linearDamping=0.0,
                             angularDamping=0.0, physicsClientId=c)
            self.drones.append(body)
        n = len(models)
        self.kind = {self.floor: "floor"}
        self.kind.update({b: "obstacle" for b in self.obstacles})
        self.kind.update({b: "pedestrian" for b in self.pedestrians})
        self.pad_index = {b: j for j, b in enumerate(self.pads)}
        self.drone_index = {b: j for j, b in enumerate(self.drones)}
        self.n = n

    def _static(self, shape: int, pos) -> int:
        return self.p.createMultiBody(0, shape, basePosition=[float(v) for v in pos], physicsClientId=self.c)

    def state(self, out: np.ndarray | None = None) -> np.ndarray:
        """(N, 13) per drone: position, quaternion (xyzw), velocity and angular velocity (world
        frame); written into `out` when given (a slice of the group's array)."""
        p, c = self.p, self.c
        rows = []
        for b in self.drones:
            x, q = p.getBasePositionAndOrientation(b, physicsClientId=c)
            v, w = p.getBaseVelocity(b, physicsClientId=c)
            rows.append(x + q + v + w)
        if out is None:
            return np.array(rows)
        out[:] = rows
        return out

    def place(self, pad_pos: np.ndarray, crowd_pos: np.ndarray):
        """Move the kinematic bodies: pad tops (N, 3) and pedestrians (P, 2)."""
        p, c = self.p, self.c
        for b, (x, y, _) in zip(self.pads, pad_pos):
            p.resetBasePositionAndOrientation(b, (float(x), float(y), self.sc.pads.height / 2), (0, 0, 0, 1),
                                              physicsClientId=c)
        for b, (x, y) in zip(self.pedestrians, crowd_pos):
            p.resetBasePositionAndOrientation(b, (float(x), float(y), self.sc.pedestrians.height / 2), (0, 0, 0, 1),
                                              physicsClientId=c)

    def hold(self, frozen: np.ndarray, pos: np.ndarray, vel: np.ndarray):
        """Drones that no longer fly sit where the world put them (on their pad, or where they
        stopped), level and with the pad's velocity."""
        p, c = self.p, self.c
        for i in np.flatnonzero(frozen):
            p.resetBasePositionAndOrientation(self.drones[i], pos[i].tolist(), (0, 0, 0, 1), physicsClientId=c)
            p.resetBaseVelocity(self.drones[i], vel[i].tolist(), (0, 0, 0), physicsClientId=c)

    def fly(self, flying: list[int], rotor_pos: list, wrench: list, pos: list, into: Touched) -> None:
        """Apply each flying drone's (indices `flying`) rotor thrusts at its rotors (`rotor_pos`
        (N, 4, 3) as lists, body frame), its torque and drag (`wrench`: per drone the 10 numbers
        of `control.wrench_rows`; the drones at `pos`, world frame); step the physics once; mark in
        `into` what each flying drone touched (PyBullet's contact points). Plain lists: this runs
        at every physics step of every episode."""
        p, c = self.p, self.c
        for i in flying:
            b, w, arms = self.drones[i], wrench[i], rotor_pos[i]
            for k in range(4):
                p.applyExternalForce(b, -1, (0.0, 0.0, w[k]), arms[k], p.LINK_FRAME, physicsClientId=c)
            # World frame for the centre's force and the torque: PyBullet's LINK_FRAME torque on a
            # base is not reliably in the body frame across versions.
            p.applyExternalForce(b, -1, w[7:10], pos[i], p.WORLD_FRAME, physicsClientId=c)
            p.applyExternalTorque(b, -1, w[4:7], p.WORLD_FRAME, physicsClientId=c)
        p.stepSimulation(physicsClientId=c)
        self.contacts(flying, into)

    def contacts(self, flying, into: Touched | None = None) -> Touched:
        """What each flying drone touches now (`flying`: indices or an (N,) mask), marked in
        `into` (or a fresh Touched). One query for the whole scene: Bullet makes no contacts
        between two static bodies, so every point found involves a drone."""
        p, c = self.p, self.c
        t = Touched.none(self.n) if into is None else into
        flying = set(np.flatnonzero(flying).tolist() if isinstance(flying, np.ndarray) else flying)
        if not flying:
            return t
        for pt in p.getContactPoints(physicsClientId=c):
            if pt[8] > 0.0:  # a point of the manifold not (yet) in contact
                continue
            for body, other in ((pt[1], pt[2]), (pt[2], pt[1])):
                i = self.drone_index.get(body)
                if i is None or i not in flying:
                    continue
                if other in self.drone_index:
                    t.drone[i] = True
                elif other in self.pad_index:
                    (t.own_pad if self.pad_index[other] == i else t.other_pad)[i] = True
                else:
                    getattr(t, self.kind.get(other, "obstacle"))[i] = True
        return t
