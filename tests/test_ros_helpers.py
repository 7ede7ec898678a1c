"""The shared ROS test helpers: domain ids really separate tests, spinning really waits."""

import time

import rclpy
from std_msgs.msg import String

import ros_helpers


def test_domain_ids_cover_the_range_without_repeats():
    span = ros_helpers.DOMAIN_ID_MAX - ros_helpers.DOMAIN_ID_MIN + 1
    ids = [ros_helpers.next_domain_id() for _ in range(span)]
    assert len(set(ids)) == span
    assert min(ids) == ros_helpers.DOMAIN_ID_MIN
    assert max(ids) == ros_helpers.DOMAIN_ID_MAX


def test_ros_env_sets_domain_and_localhost_without_touching_base():
    base = {'ROS_DOMAIN_ID': '7', 'PATH': '/bin'}
    env = ros_helpers.ros_env(42, base)
    assert env['ROS_DOMAIN_ID'] == '42'
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert env['PATH'] == '/bin'
    assert base == {'ROS_DOMAIN_ID': '7', 'PATH': '/bin'}


def test_spin_until_returns_false_after_the_timeout(ros_context):
    node = rclpy.create_node('idle', context=ros_context)
    with ros_helpers.executor_for(ros_context, node) as executor:
        start = time.monotonic()
        assert ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.3) is False
        assert time.monotonic() - start >= 0.3


def test_messages_cross_within_a_domain_and_not_between_domains():
    domain = ros_helpers.next_domain_id()
    other = ros_helpers.next_domain_id()
    assert domain != other
    with ros_helpers.ros_context(domain) as ctx_pub, \
            ros_helpers.ros_context(domain) as ctx_same, \
            ros_helpers.ros_context(other) as ctx_other:
        talker = rclpy.create_node('talker', context=ctx_pub)
        same = rclpy.create_node('listener_same', context=ctx_same)
        apart = rclpy.create_node('listener_other', context=ctx_other)
        got_same, got_other = [], []
        publisher = talker.create_publisher(String, 'chatter', 10)
        same.create_subscription(String, 'chatter', got_same.append, 10)
        apart.create_subscription(String, 'chatter', got_other.append, 10)
        with ros_helpers.executor_for(ctx_same, same) as ex_same, \
                ros_helpers.executor_for(ctx_other, apart) as ex_other:
            def delivered():
                publisher.publish(String(data='hello'))
                ex_other.spin_once(timeout_sec=0.0)
                return len(got_same) >= 3

            assert ros_helpers.spin_until(ex_same, delivered, timeout_sec=10.0)
            # Give the other domain as long again to (wrongly) receive something.
            ros_helpers.spin_until(ex_other, lambda: bool(got_other), timeout_sec=1.0)
        talker.destroy_node()
    assert got_same[0].data == 'hello'
    assert got_other == []
