"""Helpers for tests that talk ROS: domain ids, contexts, executors, spinning with a deadline.

rclpy is imported inside the functions, so test modules that only need the allocator (or
nothing ROS at all) do not pay for it.

Typical use in a node test::

    def test_echo(ros_context):                      # fixture from conftest.py
        node = rclpy.create_node('probe', context=ros_context)
        with executor_for(ros_context, node) as executor:
            ...
            assert spin_until(executor, lambda: len(received) >= 3, timeout_sec=5.0)

and for a test that starts nodes as processes::

    env = ros_env(next_domain_id())
    subprocess.Popen([str(VENV_BIN / 'sim_node'), ...], env=env)
"""

import contextlib
import itertools
import os
import time

# Fast DDS derives its UDP ports from the domain id; above 101 they overflow the valid
# range for the default number of participants on Linux.
DOMAIN_ID_MIN = 0
DOMAIN_ID_MAX = 101

_issued = itertools.count()


def next_domain_id():
    """Return a ROS domain id for one test, distinct from the previous ones of this process.

    Ids cycle through DOMAIN_ID_MIN..DOMAIN_ID_MAX from a start derived from the process
    id, so two pytest processes running at once (two developers, or test.sh beside a
    bench) most likely start far apart. 47 is coprime with the 102 ids, so neighbouring
    pids start 47 ids apart.

    Returns:
        int in [DOMAIN_ID_MIN, DOMAIN_ID_MAX].
    """
    span = DOMAIN_ID_MAX - DOMAIN_ID_MIN + 1
    return DOMAIN_ID_MIN + (os.getpid() * 47 + next(_issued)) % span


def ros_env(domain_id, base=None):
    """Return an environment for a ROS subprocess on domain_id, discovery on localhost only.

    Args:
        domain_id: the ROS_DOMAIN_ID for the child.
        base: environment to start from; os.environ when None.

    Returns:
        A new dict; base is not modified.
    """
    env = dict(os.environ if base is None else base)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('OPENBLAS_NUM_THREADS', '1')
    return env


@contextlib.contextmanager
def ros_context(domain_id):
    """Create and initialise an rclpy Context on domain_id; shut it down on exit.

    Args:
        domain_id: ROS domain id, e.g. from next_domain_id().

    Yields:
        rclpy.context.Context, initialised. Nodes made with context=... of it are
        invalid after the block; destroy them inside it.
    """
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)


@contextlib.contextmanager
def executor_for(context, *nodes):
    """A SingleThreadedExecutor on context holding nodes; shuts it and destroys them on exit.

    Args:
        context: an initialised rclpy Context.
        *nodes: nodes created on that context.

    Yields:
        rclpy.executors.SingleThreadedExecutor with the nodes added.
    """
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=context)
    for node in nodes:
        executor.add_node(node)
    try:
        yield executor
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()


def spin_until(executor, predicate, timeout_sec=5.0, *, step_sec=0.01):
    """Spin executor until predicate() is true or timeout_sec of wall time have passed.

    The deadline only bounds how long a test waits for messages; it is no claim about
    speed, so slow machines just wait longer before a failure.

    Args:
        executor: an rclpy executor with the nodes to serve.
        predicate: callable without arguments, checked before every spin step.
        timeout_sec: longest wait [s].
        step_sec: longest single spin_once wait [s].

    Returns:
        True when predicate() became true, False on timeout.
    """
    deadline = time.monotonic() + timeout_sec
    while not predicate():
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return bool(predicate())
        executor.spin_once(timeout_sec=min(step_sec, remaining))
    return True


def crosshead_cli(*args, timeout=300):
    """Run the ``crosshead`` CLI of this venv (or its module) with the given arguments; the
    completed process, output captured as text."""
    import subprocess
    import sys
    from pathlib import Path
    exe = Path(sys.executable).parent / "crosshead"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "crosshead_bringup.cli"]
    env = dict(os.environ)
    env["AMENT_PREFIX_PATH"] = str(Path(sys.prefix))
    return subprocess.run(cmd + list(args), capture_output=True, text=True, timeout=timeout, env=env)


def joint_state_msg(stamp, reading, names=None):
    """A joint_states message of a plant simulator's reading (``DriveReadings``) stamped
    ``stamp`` [s], efforts as the drives report them: what the drive node publishes."""
    from sensor_msgs.msg import JointState

    from crosshead_model.geometry import DRIVE_NAMES
    from crosshead_ros.conversions import time_msg
    msg = JointState()
    msg.header.stamp = time_msg(stamp)
    msg.name = list(DRIVE_NAMES if names is None else names)
    msg.position = [float(v) for v in reading.positions]
    msg.velocity = [float(v) for v in reading.velocities]
    msg.effort = [float(v) for v in reading.reported_efforts]
    return msg
