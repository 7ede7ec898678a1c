"""The calibration's solves in a process of their own (no ROS).

A solve is mostly Python and numpy; in a worker thread it shares the interpreter lock with
whatever else runs in the node's process. That is harmless in the calibration node's own
process, but when every node of the suite runs in one process (``crosshead run
--single-process``) the solves slow the control loop down. :class:`PipelineProcess` keeps
the :class:`~crosshead_calibration.pipeline.CalibrationPipeline` in a child process
instead and offers the same ``process(batch)`` and ``configure``: the batch goes to the
child, the calling thread waits for the outcome without holding the lock. The child holds
the pipeline's whole state (samples, warm start, monitor) and solves one batch after the
other in the order they were sent, so the outcomes are those of the pipeline run in place.

The child is ``python -m crosshead_calibration.solver_process`` (a fresh interpreter, never a
fork of a process with middleware threads), with this process's ``sys.path``. It reads
pickled jobs from its stdin and writes pickled answers to its stdout, each frame prefixed
with its length; it ends at the end of its input, when :meth:`PipelineProcess.close` says
so, or when its parent dies (Linux parent-death signal).
"""
from __future__ import annotations

import pickle
import signal
import struct
import subprocess
import sys
import threading
from typing import Any, BinaryIO

from crosshead_ros.processes import module_command, parent_death_signal

#: Longest wait for the child to leave after close() before it is killed [s].
CLOSE_TIMEOUT = 5.0
_LENGTH = struct.Struct("<Q")


class SolverProcessError(RuntimeError):
    """The child failed to start, died, or failed on a batch (its message says which)."""


def _send(stream: BinaryIO, value: Any) -> None:
    data = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_LENGTH.pack(len(data)) + data)
    stream.flush()


def _receive(stream: BinaryIO) -> Any:
    """The next frame's value; EOFError at the end of the stream."""
    head = stream.read(_LENGTH.size)
    if len(head) < _LENGTH.size:
        raise EOFError
    size = _LENGTH.unpack(head)[0]
    data = stream.read(size)
    if len(data) < size:
        raise EOFError
    return pickle.loads(data)


class PipelineProcess:
    """A CalibrationPipeline run in a child process (see the module docstring).

    Args:
        pipeline: the pipeline as built, before its first batch; the child gets a copy.
    """

    def __init__(self, pipeline):
        argv, env = module_command("crosshead_calibration.solver_process")
        try:
            self._process = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        except OSError as exc:
            raise SolverProcessError(f"the solver process did not start: {exc}") from None
        self._lock = threading.Lock()
        self._settings = pipeline.settings()
        self._pending: dict[str, float] = {}
        try:
            _send(self._process.stdin, pipeline)
        except OSError as exc:
            self.close()
            raise SolverProcessError(f"the solver process did not take the pipeline: {exc}") from None

    @property
    def pid(self) -> int:
        return self._process.pid

    def configure(self, **settings: float) -> None:
        """As ``CalibrationPipeline.configure``: sent with the next batch."""
        with self._lock:
            self._pending.update(settings)

    def settings(self) -> dict[str, float]:
        """As ``CalibrationPipeline.settings``: the pipeline's as built, with every change
        sent or still to be sent."""
        with self._lock:
            return {**self._settings, **self._pending}

    def process(self, batch):
        """The pipeline's ``process(batch)``, solved in the child.

        Raises:
            SolverProcessError: the child is gone, or failed on this batch (its message).
        """
        with self._lock:
            settings, self._pending = self._pending, {}
            self._settings.update(settings)
            try:
                _send(self._process.stdin, (batch, settings))
                kind, value = _receive(self._process.stdout)
            except (EOFError, OSError, pickle.UnpicklingError) as exc:
                raise SolverProcessError(f"the solver process is gone (exit code {self._process.poll()}): "
                                         f"{type(exc).__name__}") from None
        if kind == "error":
            raise SolverProcessError(value)
        return value

    def close(self) -> None:
        """End the child (killed if it does not leave within CLOSE_TIMEOUT)."""
        try:
            self._process.stdin.close()         # the end of its input: it leaves
        except OSError:
            pass
        try:
            self._process.wait(CLOSE_TIMEOUT)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
        self._process.stdout.close()


def main() -> int:
    """The child: the pipeline first, then each (batch, settings) solved and answered."""
    die_with_parent = parent_death_signal()
    if die_with_parent is not None:
        die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # a Ctrl-C is for the parent, which ends the child
    jobs, answers = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr                          # nothing else may write to the answer stream
    try:
        pipeline = _receive(jobs)
        while True:
            batch, settings = _receive(jobs)
            try:
                pipeline.configure(**settings)
                answer = ("ok", pipeline.process(batch))
            except Exception as exc:  # noqa: BLE001 - a solver failure goes back to the session
                answer = ("error", f"{type(exc).__name__}: {exc}")
            _send(answers, answer)
    except (EOFError, BrokenPipeError):
        return 0


if __name__ == "__main__":
    sys.exit(main())
