"""Test helpers: small scenarios and surgery on world states."""

from __future__ import annotations

from dataclasses import replace

import jax.numpy as jnp

from safeswarm.scenario import load
from safeswarm.scenario.spec import Obstacles, Pads, Scenario


def still(sc: Scenario) -> Scenario:
    """The scenario without per-episode mass changes."""
    return replace(sc, drones=replace(sc.drones, mass_jitter=0.0))


def fixed(n: int = 1, starts=((0.0, 0.0, 1.0),), pads=((1.5, 1.5),), cylinders=(), boxes=(),
          pads_spec: Pads | None = None, pedestrians: int = 0, **kw) -> Scenario:
    base = load("single")
    sc = replace(
        base,
        drones=replace(base.drones, count=n, starts=tuple(starts), mass_jitter=0.0),
        pads=pads_spec or replace(base.pads, positions=tuple(pads)),
        obstacles=Obstacles(cylinders=len(cylinders), boxes=len(boxes), fixed_cylinders=tuple(cylinders),
                            fixed_boxes=tuple(boxes)),
        pedestrians=replace(base.pedestrians, count=pedestrians),
        **kw,
    )
    return sc.validate()


def place_drone(world, s, i: int, xyz):
    """Move drone i (scenario order) of every world to `xyz`, at rest."""
    st = s.sim.states
    st = st.replace(pos=st.pos.at[:, i].set(jnp.asarray(xyz)), vel=st.vel.at[:, i].set(0.0))
    return s.replace(sim=s.sim.replace(states=st), ref=s.ref.at[:, i, :3].set(jnp.asarray(xyz)).at[:, i, 3:].set(0.0))
