"""Shared test setup: DDS stays on this machine, and each ROS test gets its own domain.

Fixtures:
    ros_domain_id: a domain id no earlier test of this run used (see ros_helpers).
    ros_context: an initialised rclpy Context on that domain, shut down after the test.

Shared helpers (contexts, executors, spinning with a deadline) are in ros_helpers.py.
"""

import os

# Set before any test imports rclpy or numpy: discovery on loopback only (never the
# network), and one BLAS thread so runs compare and 2 cores are not oversubscribed.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import pytest  # noqa: E402

import ros_helpers  # noqa: E402


@pytest.fixture
def ros_domain_id():
    """A ROS domain id for this test alone, in 0..101."""
    return ros_helpers.next_domain_id()


@pytest.fixture
def ros_context(ros_domain_id):
    """An initialised rclpy Context on ros_domain_id; shut down when the test ends."""
    with ros_helpers.ros_context(ros_domain_id) as context:
        yield context
