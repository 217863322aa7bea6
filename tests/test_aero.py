"""Ground effect and downwash: the published models' forces, and the physics feeling them."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import fixed, place_drone
from safeswarm.errors import SafeSwarmError
from safeswarm.scenario import with_fields
from safeswarm.scenario.spec import Aerodynamics
from safeswarm.world.world import World

# gym-pybullet-drones' cf2x.urdf: gnd_eff_coeff, prop_radius, dw_coeff_1..3 (written out here
# from the published file, independently of world.aero's constants).
C_GE, R_PROP, DW = 11.36859, 2.31348e-2, (2267.18, 0.16, -0.11)


def _world(n=1, starts=((0.0, 0.0, 1.0),), pads=((1.5, 1.5),), **aero):
    sc = fixed(n=n, starts=starts, pads=pads, aerodynamics=Aerodynamics(**aero))
    world = World(sc, 1)
    return world, world.reset(jax.random.key(0))


def _force(world, s):
    return np.asarray(world._aerodynamics(s, s.sim).states.force)[0]


def _weight(world, s):
    return float(np.asarray(world.masses(s))[0, 0]) * 9.81


@pytest.mark.parametrize("height", [0.03, 0.06, 0.2, 1.0])
def test_ground_effect_raises_thrust_near_the_floor_by_the_models_factor(height):
    world, s = _world(ground_effect=True)
    s = place_drone(world, s, 0, (0.0, 0.0, height))
    h = max(height, 0.25 * R_PROP * np.sqrt(15 * C_GE / 4))  # the model's clip height
    expected = _weight(world, s) * C_GE * (R_PROP / (4 * h)) ** 2  # hovering: thrust = weight
    fz = _force(world, s)[0]
    np.testing.assert_allclose(fz, [0.0, 0.0, expected], rtol=2e-3, atol=1e-7)


def test_over_a_pad_the_ground_effect_counts_from_the_pads_top():
    world, s = _world(ground_effect=True, pads=((0.0, 0.0),))
    top = float(np.asarray(s.pad_pos)[0, 0, 2])
    above_pad = _force(world, place_drone(world, s, 0, (0.0, 0.0, top + 0.06)))[0, 2]
    world2, s2 = _world(ground_effect=True)
    above_floor = _force(world2, place_drone(world2, s2, 0, (0.0, 0.0, 0.06)))[0, 2]
    np.testing.assert_allclose(above_pad, above_floor, rtol=1e-3)


def test_the_physics_feels_the_ground_effect_and_is_unchanged_without_it():
    """Five centimetres up, the same zero command: with the ground effect the drone is pushed up
    within a policy step; without, nothing changes (the option off is the world as before)."""
    moved = {}
    for on in (False, True):
        world, s = _world(ground_effect=on)
        s = place_drone(world, s, 0, (0.0, 0.0, 0.05))
        s, _ = world.step(s, jnp.zeros((1, 1, 3)))
        moved[on] = float(np.asarray(world.drone_vel(s))[0, 0, 2])
    assert moved[True] > moved[False] + 0.01


def test_downwash_pushes_the_lower_drone_down_by_the_published_model():
    dz, dxy = 0.9, 0.03
    world, s = _world(n=2, starts=((0.0, 0.0, 1.0), (1.0, 0.0, 1.0)), pads=((1.5, 1.5), (-1.5, 1.5)), downwash=True)
    s = place_drone(world, s, 0, (0.0, 0.0, 1.0))
    s = place_drone(world, s, 1, (dxy, 0.0, 1.0 + dz))
    f = _force(world, s)
    alpha = DW[0] * (R_PROP / (4 * dz)) ** 2
    beta = DW[1] * dz + DW[2]
    np.testing.assert_allclose(f[0], [0.0, 0.0, -alpha * np.exp(-0.5 * (dxy / beta) ** 2)], rtol=2e-3)
    np.testing.assert_array_equal(f[1], 0.0)  # nothing above the upper one
    # Near each other in height, the fit's push would be hundreds of newtons: capped at the
    # upper drone's thrust (its weight, hovering).
    s = place_drone(world, s, 1, (0.0, 0.0, 1.02))
    np.testing.assert_allclose(_force(world, s)[0, 2], -_weight(world, s), rtol=2e-3)


def test_aerodynamics_switches_come_from_a_scenario_file_and_bad_values_are_one_line():
    sc = with_fields(fixed(), ["aerodynamics.ground_effect=true"])
    assert sc.aerodynamics == Aerodynamics(ground_effect=True, downwash=False)
    with pytest.raises(SafeSwarmError, match="aerodynamics.downwash: expected true or false"):
        with_fields(fixed(), ["aerodynamics.downwash=3"])
    with pytest.raises(SafeSwarmError, match="no field .aerodynamics.lift."):
        with_fields(fixed(), ["aerodynamics.lift=true"])
    assert replace(fixed(), aerodynamics=Aerodynamics()).validate().aerodynamics.ground_effect is False


def test_the_pybullet_engine_refuses_aerodynamics_it_does_not_model():
    from safeswarm.pybullet.episodes import PybulletEpisodes

    with pytest.raises(SafeSwarmError, match="PyBullet engine does not model them"):
        PybulletEpisodes(fixed(aerodynamics=Aerodynamics(downwash=True)), None, None)


def test_without_rotors_a_drones_thrust_is_its_own_episode_weight():
    from safeswarm.world.drones import rotor_thrust

    sc = fixed(n=2, starts=((0.0, 0.0, 1.0), (1.0, 0.0, 1.0)), pads=((1.5, 1.5), (-1.5, 1.5)))
    sc = replace(sc, drones=replace(sc.drones, dynamics="so_rpy", mass_jitter=0.2)).validate()
    world = World(sc, 3)
    s = world.reset(jax.random.key(1))
    thrust = rotor_thrust(s.sim)
    masses = np.asarray(world.masses(s))
    assert np.unique(masses).size > 1  # the episode masses differ: the check can tell them apart
    np.testing.assert_allclose(np.asarray(thrust), masses * 9.81, rtol=1e-6)
