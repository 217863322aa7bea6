"""Flying a policy on real Crazyflies (or rehearsing it): the ground station.

swarm.py (the lab's swarm file, validated like a scenario), mocap.py (motion capture in its own
thread, frames stamped on arrival), links.py (a drone as the station sees it: cflib radio, or
the simulator), mirror.py (each drone's observation built by the simulator's own code from
measured poses), supervisor.py (the interlocks: which fault asks for which safe action),
station.py (the loops: mocap → extpos, policy → filter → setpoints, takeoff and landing
sequences), flightlog.py (what every flight writes).
"""
