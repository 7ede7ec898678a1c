"""One ``main`` for every node of the suite, with one set of exit codes.

    def main(args=None) -> int:
        return run_node(SimNode, "sim_node", args)

Exit codes (README "Exit codes"):

- ``EXIT_OK`` (0): stopped by SIGINT or SIGTERM, or finished its work (the sim at its
  ``duration``);
- ``EXIT_FAULT`` (1): stopped on a fault it could not recover from (the message says which);
- ``EXIT_STARTUP`` (2): could not start; the message names the parameter or file at fault.

SIGINT and SIGTERM set a flag that the spin loop checks every 0.1 s at most, so that the
node shuts down in order from the main thread: ``drain(executor)`` if the node has one
(the recorder takes what is still queued), then ``close()`` (drives to zero torque, final
estimates, bags closed), then the node and the context are destroyed. rclpy's own signal
handlers are not installed: shutting the context down under a spinning events executor
raised errors from inside rclpy 7.1.

Once the node is shut down the process leaves at once (``leave_process``): the interpreter's
own teardown of numpy, scipy and numba adds 0.2-0.4 s to every exit, and a run stops its
nodes one after another.
"""
from __future__ import annotations

import os
import signal
import sys
import traceback
from collections.abc import Callable
from typing import NoReturn

EXIT_OK, EXIT_FAULT, EXIT_STARTUP = 0, 1, 2


def make_executor(context=None):
    """The executor a node spins in: rclpy's EventsExecutor where available, else the
    SingleThreadedExecutor (CROSSHEAD_EXECUTOR=single forces it).

    The events executor dispatches a callback in a few microseconds, where the Python
    SingleThreadedExecutor rebuilds its wait set on every spin (about 100 us); in lockstep
    that is a large share of a step.
    """
    from rclpy.executors import SingleThreadedExecutor
    if os.environ.get("CROSSHEAD_EXECUTOR", "events") != "single":
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except ImportError:
            pass
    return SingleThreadedExecutor(context=context)


def leave_process(code: int) -> NoReturn:
    """Exit with ``code`` now, skipping the interpreter's teardown: only for a process whose
    work is shut down and saved (files closed, ROS context shut down). Python's buffered
    streams and logging handlers are flushed first."""
    import logging
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):     # closed or gone: nothing left to lose
            pass
    os._exit(code)


def run_node(factory: Callable[[], object], name: str, args=None, *,
             executor_factory: Callable = make_executor, leave: bool = True) -> int:
    """Create the node, spin it until a stop signal or until it is done, shut it down in order.

    Args:
        factory: makes the node (after rclpy.init); raises StartupError when it cannot start.
        name: the executable's name, for messages.
        args: command-line arguments for rclpy.init (None: sys.argv).
        executor_factory: makes the executor.
        leave: end the process with the exit code once the node is shut down
            (``leave_process``) instead of returning it.

    A node may have ``done`` (an rclpy Future): when it completes, its result (EXIT_OK or
    EXIT_FAULT) is the exit code; ``drain(executor)`` and ``close()`` are called when present.

    Returns:
        The exit code.
    """
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    from .errors import StartupError

    stop: list[int] = []

    def on_signal(signum, _frame):
        stop.append(signum)

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = executor = None
    code = EXIT_OK
    try:
        try:
            node = factory()
        except ParameterException as exc:
            # one of rclpy's own parameters (use_sim_time) refused before the node's table
            raise StartupError("", str(exc)) from None
        executor = executor_factory()
        executor.add_node(node)
        done = getattr(node, "done", None)
        # spin_once in a loop rather than spin_until_future_complete: with the events
        # executor of rclpy 7.1 the latter stopped dispatching after the first callback
        while not stop and not (done is not None and done.done()):
            executor.spin_once(timeout_sec=0.1)
        if done is not None and done.done():
            code = int(done.result())
    except StartupError as exc:
        print(f"{name}: cannot start: {exc}", file=sys.stderr)
        code = EXIT_STARTUP
    except (KeyboardInterrupt, ExternalShutdownException):
        code = EXIT_OK
    except Exception:           # a bug: say where, and leave with a fault
        traceback.print_exc()
        code = EXIT_FAULT
    finally:
        try:
            if node is not None:
                drain = getattr(node, "drain", None)
                if callable(drain) and executor is not None:
                    drain(executor)
                close = getattr(node, "close", None)
                if callable(close):
                    close()
        finally:
            if executor is not None:
                executor.shutdown()
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    if leave:
        leave_process(code)
    return code
