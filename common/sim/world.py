"""The floating-finger world in PyBullet DIRECT mode, with the authors' conventions."""

from __future__ import annotations

import math

from common.config.schema import WorldConfig

# The reference finger (../shared/reference/finger/stats.txt): a 5 cm cylinder ending in a
# half-sphere of 3.75 cm diameter, loaded upside down so that the half-sphere points down.
FINGER_CYLINDER_LENGTH = 0.05
FINGER_TIP_RADIUS = 0.0375 / 2


def contact_radius(world: WorldConfig) -> float:
    """Horizontal distance from the finger's axis within which an extruded object touches it.

    The widest cross-section of the finger that reaches into the object is the half-sphere's
    slice at the object's top face (the half-sphere's equator sits above the top), so contact with
    an extruded polygon happens exactly when the polygon comes within this radius of the axis.
    Used by geometry that must agree with PyBullet's contact test (ICP models, tests).

    PyBullet's URDF loader grows every mesh by a fixed collision margin (1 mm) that a URDF cannot
    change; the finger and the object are both meshes, so contact starts 2 mm earlier than the
    exact geometry says. The authors' simulation had the same margins, so we keep PyBullet's
    behaviour (faithful to their grids) and report the radius PyBullet actually realises.
    """
    # common.sim.object_files loads trimesh (seconds): imported when needed, not by the agents that
    # import this module for contact_radius alone.
    from common.sim.object_files import PYBULLET_MESH_MARGIN

    equator_height = world.finger_height - FINGER_CYLINDER_LENGTH
    depth_below_equator = equator_height - world.object_height
    if depth_below_equator <= 0:
        exact = FINGER_TIP_RADIUS
    else:
        exact = math.sqrt(max(FINGER_TIP_RADIUS**2 - depth_below_equator**2, 0.0))
    return exact + 2 * PYBULLET_MESH_MARGIN


# --- PyBullet world ------------------------------------------------------------------------------
import numpy as np  # noqa: E402
import pybullet  # noqa: E402

from common.sim.grid import GRID_SIZE  # noqa: E402

# Where unused object bodies wait, far from the workspace. getClosestPoints only ever looks at the
# finger and one named body, so parked bodies cannot be touched anyway; parking just keeps the
# scene readable when debugging with a GUI client.
_PARK_POSITION = (-1.0, -1.0, 0.0)


class FingerWorld:
    """One PyBullet DIRECT client holding the finger and a pool of object bodies.

    Several episodes (a vectorised env's slots) share one world: each slot owns its own body per
    object label, and the contact test only ever asks about the finger and that slot's body, so
    bodies of different slots may overlap in space without interfering.
    """

    def __init__(self, object_set, config: WorldConfig | None = None, cache_dir=None, reference_dir=None):
        from common.sim.object_files import finger_urdf_path  # trimesh: see contact_radius

        self.config = config or WorldConfig()
        self.object_set = object_set
        self._urdfs = object_set.urdf_paths(cache_dir)
        self.client = pybullet.connect(pybullet.DIRECT)
        # The finger hangs upside down (roll = pi) so its half-sphere tip points at the table.
        self._finger_orientation = pybullet.getQuaternionFromEuler((np.pi, 0.0, 0.0))
        self.finger = pybullet.loadURDF(
            str(finger_urdf_path(cache_dir, reference_dir)),
            basePosition=(0.0, 0.0, self.config.finger_height),
            baseOrientation=self._finger_orientation,
            useFixedBase=True,
            physicsClientId=self.client,
        )
        self._bodies: dict[tuple[int, int], int] = {}

    def body(self, slot: int, label: int) -> int:
        """The body of object `label` owned by `slot`, loaded on first use."""
        key = (slot, label)
        if key not in self._bodies:
            self._bodies[key] = pybullet.loadURDF(
                str(self._urdfs[label]),
                basePosition=_PARK_POSITION,
                useFixedBase=True,
                physicsClientId=self.client,
            )
        return self._bodies[key]

    def place(self, body: int, x: float, y: float, yaw_deg: float) -> None:
        orientation = pybullet.getQuaternionFromEuler((0.0, 0.0, np.radians(yaw_deg)))
        pybullet.resetBasePositionAndOrientation(body, (x, y, 0.0), orientation, physicsClientId=self.client)

    def park(self, body: int) -> None:
        pybullet.resetBasePositionAndOrientation(body, _PARK_POSITION, (0, 0, 0, 1), physicsClientId=self.client)

    def touches(self, body: int, row: int, col: int, bias: tuple[float, float] = (0.0, 0.0),
                contact_offset: float = 0.0) -> bool:
        """The reference contact test: the finger at cell (row, col) has a closest point at distance 0.

        A sensor-error model (common.sim.sensors) may move the finger by `bias` (metres) from its
        cell, and report contact from `contact_offset` metres away (> 0: before touching) or only
        once the finger presses that far in (< 0), by PyBullet's signed contact distance."""
        step = self.config.step
        pybullet.resetBasePositionAndOrientation(
            self.finger,
            (row * step + bias[0], col * step + bias[1], self.config.finger_height),
            self._finger_orientation,
            physicsClientId=self.client,
        )
        points = pybullet.getClosestPoints(self.finger, body, max(contact_offset, 0.0), physicsClientId=self.client)
        if contact_offset >= 0.0:
            return len(points) > 0
        return any(point[8] <= contact_offset for point in points)  # point[8]: contactDistance, < 0 inside

    def contact_map(self, body: int) -> np.ndarray:
        """(60, 60) bool true contact of every cell for a placed body (ground truth, ~0.1 s)."""
        out = np.zeros((GRID_SIZE, GRID_SIZE), dtype=bool)
        for row in range(GRID_SIZE):
            for col in range(GRID_SIZE):
                out[row, col] = self.touches(body, row, col)
        return out

    def close(self) -> None:
        if self.client is not None and pybullet.isConnected(self.client):
            pybullet.disconnect(self.client)
        self.client = None

    def __del__(self):  # a world dropped without close() must not leak its client
        try:
            self.close()
        except Exception:
            pass
