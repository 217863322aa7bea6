"""The batched simulated world: crazyflow drones, pads, obstacles, pedestrians, contacts."""

from safeswarm.world.world import KINDS, World, WorldState

__all__ = ["World", "WorldState", "KINDS"]
