"""crosshead_ros: the node plumbing every Crosshead node shares (one place for each piece).

- :mod:`.errors`: the input and start-up errors, with reasons a node can count;
- :mod:`.conversions`: messages <-> arrays (JointState, JointTrajectory, poses, stamps), used
  by the nodes and by the bag reader alike, with the checks that refuse malformed input;
- :mod:`.parameters`: ParameterSpec tables -> declared ROS parameters, one error format;
- :mod:`.diagnostics`: DiagnosticStatus with one naming rule and one value format;
- :mod:`.drive_health`: the controller's per-drive statuses read back (faults, drives in use);
- :mod:`.throttle`, :mod:`.guard`: throttled warnings; the last resort around callbacks;
- :mod:`.qos`: the suite's QoS profiles;
- :mod:`.main`: one ``main`` for every node, with one set of exit codes;
- :mod:`.processes`: child processes that end with their parent and run a suite module.

Nothing here is a node; the algorithms stay in their ROS-free packages.
"""
