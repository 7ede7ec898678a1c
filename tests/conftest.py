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


# -- no test leaves a process of the suite behind -------------------------------------------
#: Environment variable every process a test starts inherits (children copy os.environ), so
#: that what a test leaves running can be told from other tests' and other users' processes.
LEAK_TAG = 'CROSSHEAD_TEST_TAG'
#: How long a test's processes may take to end by themselves after it (a node finishing its
#: shutdown, a child that got its parent-death signal).
LEAK_GRACE_SEC = 10.0


def _tagged_processes(tag, since):
    import psutil
    own = os.getpid()
    found = []
    for proc in psutil.process_iter(['pid', 'create_time']):
        try:
            if proc.info['pid'] == own or proc.info['create_time'] < since - 1.0:
                continue
            if proc.environ().get(LEAK_TAG) == tag:
                found.append(proc)
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return found


@pytest.fixture(autouse=True)
def no_process_left_behind(request):
    """Fail a test that leaves a process it started running (a node, a `crosshead run`)."""
    import time

    import psutil
    tag = f'{os.getpid()}:{request.node.nodeid}'
    previous = os.environ.get(LEAK_TAG)
    os.environ[LEAK_TAG] = tag
    started = time.time()
    yield
    if previous is None:
        os.environ.pop(LEAK_TAG, None)
    else:
        os.environ[LEAK_TAG] = previous
    left = _tagged_processes(tag, started)
    if not left:
        return
    _, alive = psutil.wait_procs(left, timeout=LEAK_GRACE_SEC)
    alive = [p for p in alive if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    if not alive:
        return
    described = []
    for proc in alive:
        try:
            described.append(f"pid {proc.pid}: {' '.join(proc.cmdline())[:200]}")
            proc.kill()
        except psutil.NoSuchProcess:
            pass
    pytest.fail(f"the test left {len(described)} process(es) running {LEAK_GRACE_SEC:.0f} s after it ended "
                f"(killed now):\n" + "\n".join(described), pytrace=False)
