"""crosshead_sim: the simulated Crosshead plant, its drive backends and the sim node.

The plant simulators themselves live with their mechanisms in ``crosshead_model``
(``Mechanism.create_plant_simulator``).

Modules (import what you need; nothing here is imported eagerly, so that plain-Python users
of the plant do not load rclpy):

- ``backend``: the drive backend interface (DESIGN §6), SimulatedBackend, BACKENDS registry.
- ``settings``: the node's parameter table and its checks (no ROS).
- ``lockstep``: command checks, lockstep gate, watchdog (no ROS).
- ``messages``: message conversion; ``sim_node``: the node (``main`` is the console script).
- ``torque_driver``: a scripted lockstep driver for tests, benchmarks and demonstrations.
"""
