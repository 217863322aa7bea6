"""The second physics engine: the same Scenario flown in PyBullet (the paper's simulator).

Only the drones' physics changes: PyBullet integrates each Crazyflie as a rigid body (our own
URDF, `urdf.py`) under the rotor forces and torques of crazyflow's Mellinger controller run in
numpy (`control.py`), and reports contacts from its own collision detection (`engine.py`).
Everything else — the episode's layout, pads, pedestrians, landing rules, metrics — is the JAX
world's, so an episode seed means the same episode on both engines; the policy runs in numpy
and the safety filter is its numpy twin (`episodes.py`). `parallel.py` spreads episodes over Ray.
"""
