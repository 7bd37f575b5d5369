"""sim_bridge: the MAVLink point-mass swarm simulator and the mission launcher.

- :mod:`sim_bridge.physics`: vectorised point-mass model (first-order velocity tracking with an
  acceleration limit, seeded disturbance, brake-and-hold).
- :mod:`sim_bridge.autopilot`: the emulated autopilot's arming and mode logic (PX4, ArduPilot).
- :mod:`sim_bridge.mavlink_endpoint`: one MAVLink 2 UDP endpoint per vehicle (all pymavlink use).
- :mod:`sim_bridge.referee`: collisions, separations, clearance, control effort.
- :mod:`sim_bridge.simulator`: :class:`~sim_bridge.simulator.Simulator`, real-time and lockstep.
- :mod:`sim_bridge.cli`: ``swarm-sim run`` and ``swarm-sim launch``.
"""
