"""SafeSwarm: decentralised safe RL for a swarm of Crazyflie drones landing among crowds.

The data path of one step, by folder: ``scenario`` (what the world looks like) → ``world``
(batched physics, pads, crowd, contacts) → ``env`` (observations, the paper's reward, episode
metrics) → ``policies`` (what flies the drones) → ``evaluation`` (episodes → tables).
"""

__version__ = "0.1.0"
