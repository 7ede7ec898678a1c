"""From checked input messages to solve batches, on sim time (no ROS).

The calibration must not depend on when messages arrive, only on what they carry. So
everything here is decided by the stamps:

- A *sample* is one stamp's encoder readings (in external mode: the readings and the
  measured pose of the same stamp, paired whichever comes first). Each input stream comes
  in stamp order, so samples complete in stamp order; a repeated stamp is a re-publish and
  is ignored.
- A sample with a missing reading (NaN) cannot enter the redundant encoder equation: it is
  counted (``missing_readings``) and skipped, but its stamp still counts as sim time.
- A sample is kept when some drive moved at least ``min_step`` since the last kept one
  and, from the encoders alone, when its readings are not those of a sample kept before
  (``DistinctSampleFilter``; a repeated motion reads the same counts again, which would
  only make the estimate overconfident). With a measured pose a repeat still tells
  something new and is kept.
- Solves are due every ``estimate_period_ns`` of sim time: the first at the first stamp plus
  one period, then on that grid. The first sample whose stamp reaches the next due time
  *closes* a batch: the samples kept since the previous batch, that one included. The
  closing stamp is what the apply time of the batch's estimate is counted from.
- With ``final_time_ns`` > 0, the sample whose stamp reaches it closes the final batch, and
  every later input is ignored (``ignored_after_final``). ``close()`` makes the final batch
  early (at shutdown).
- ``stop_from(t_ns)`` (an encoder fault: its readings are wrong from about then on): the
  samples kept since the last batch and stamped at or after t_ns are dropped
  (``dropped_at_fault``, moved out of ``kept``), and so is every later sample
  (``after_fault``); the counts are ``fault_counters``. The batches still
  close on their grid, so the solves and the final batch come as before, with the samples
  from before t_ns only. Samples at or after t_ns that went into a batch closed before the
  call are counted (``solved_before_stop``); they cannot be taken back.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from crosshead_model.geometry import NUM_DRIVES

from .inputs import StampClock
from .sampling import DistinctSampleFilter

#: Readings or poses waiting for their partner of the same stamp (external mode), at most.
MAX_UNMATCHED = 500

COUNTERS = ("samples", "kept", "duplicates_skipped", "repeats_skipped", "missing_readings", "repeated_stamps",
            "unmatched_dropped", "ignored_after_final")
#: What ``stop_from`` counts (``fault_counters``).
FAULT_COUNTERS = ("dropped_at_fault", "after_fault", "solved_before_stop")
#: Closed batches whose stamps ``stop_from`` still looks at (the newest ones).
RECENT_BATCHES = 16


@dataclass(frozen=True)
class Batch:
    """The samples one solve adds.

    Attributes:
        index: 0, 1, ... in order of closing.
        angles: kept encoder readings (n, drives) [rad or m], in stamp order.
        poses: measured poses (n, task coordinates) in external mode, else None.
        stamps: their stamps (n,) [ns].
        close_ns: stamp of the sample that closed the batch [ns] (of the last sample taken
            for a batch closed by ``close()``; 0 when there was none).
        final: the last batch; its solve is the final estimate.
    """

    index: int
    angles: np.ndarray
    poses: np.ndarray | None
    stamps: np.ndarray
    close_ns: int
    final: bool


class SampleCollector:
    """Pairs, filters and batches samples by their stamps (see the module docstring).

    Args:
        estimate_period_ns: sim time between solves [ns], > 0.
        min_step: least drive motion between kept samples [rad or m].
        external: samples need a measured pose of the same stamp.
        max_stamp_jump_ns: largest step between successive stamps of one stream [ns].
        final_time_ns: stamp from which the final batch closes [ns]; 0 = none.
        num_drives, pose_size: readings and measured pose per sample (the Crosshead's 4, 3).

    Attributes:
        counters: samples (completed, stamped samples), kept, duplicates_skipped (too
            close to the last kept one), repeats_skipped (readings kept before),
            missing_readings, repeated_stamps, unmatched_dropped, ignored_after_final.
        fault_counters: dropped_at_fault, after_fault, solved_before_stop (``stop_from``).
        finished: the final batch was made; further input is ignored.
        stop_ns: the stamp from which no sample is used (``stop_from``), None: none.
        gaps: [start, end) stamp ranges of stops that ended (``resume_from``).
    """

    def __init__(self, *, estimate_period_ns: int, min_step: float, external: bool = False,
                 max_stamp_jump_ns: int = 10_000_000_000, final_time_ns: int = 0, num_drives: int = NUM_DRIVES,
                 pose_size: int = 3):
        if estimate_period_ns <= 0:
            raise ValueError(f"estimate_period_ns must be > 0, got {estimate_period_ns}")
        self.estimate_period_ns = int(estimate_period_ns)
        self.final_time_ns = int(final_time_ns)
        self.external = bool(external)
        self.num_drives, self.pose_size = int(num_drives), int(pose_size)
        self.filter = DistinctSampleFilter(min_step, drop_repeats=not self.external)
        self.state_clock = StampClock("joint_states", max_stamp_jump_ns)
        self.pose_clock = StampClock("ground_truth/pose", max_stamp_jump_ns)
        self.counters = dict.fromkeys(COUNTERS, 0)
        self.fault_counters = dict.fromkeys(FAULT_COUNTERS, 0)
        self.finished = False
        self.last_sample_ns: int | None = None
        self.stop_ns: int | None = None
        self.gaps: list[tuple[int, int]] = []
        self._recent: collections.deque[np.ndarray] = collections.deque(maxlen=RECENT_BATCHES)
        self._next_due_ns: int | None = None
        self._batches = 0
        self._angles: list[np.ndarray] = []
        self._poses: list[np.ndarray] = []
        self._stamps: list[int] = []
        self._unmatched_states: dict[int, np.ndarray] = {}
        self._unmatched_poses: dict[int, np.ndarray] = {}

    @property
    def pending(self) -> int:
        """Samples kept since the last batch."""
        return len(self._angles)

    def earliest_close_ns(self) -> int | None:
        """The earliest stamp at which the next batch can close (None once the final one has):
        its due time, or, before the first sample, one period after stamp 0 at the soonest."""
        if self.finished:
            return None
        due = self.estimate_period_ns if self._next_due_ns is None else self._next_due_ns
        return min(due, self.final_time_ns) if self.final_time_ns > 0 else due

    def add_state(self, t_ns: int, angles: np.ndarray) -> Batch | None:
        """Take the readings (num_drives,) (NaN = missing) stamped t_ns; the batch they close, if any.

        Raises:
            InputError: bad_stamp (see StampClock); nothing is changed then.
        """
        if self.finished:
            self.counters["ignored_after_final"] += 1
            return None
        if self.state_clock.advance(t_ns):
            self.counters["repeated_stamps"] += 1
            return None
        if not self.external:
            return self._sample(t_ns, angles, None)
        pose = self._unmatched_poses.pop(t_ns, None)
        if pose is None:
            self._remember(self._unmatched_states, t_ns, angles)
            return None
        return self._sample(t_ns, angles, pose)

    def add_pose(self, t_ns: int, pose: np.ndarray) -> Batch | None:
        """External mode: take the measured pose (pose_size,) stamped t_ns; the batch it closes, if any.

        Raises:
            InputError: bad_stamp (see StampClock); nothing is changed then.
        """
        if self.finished:
            self.counters["ignored_after_final"] += 1
            return None
        if self.pose_clock.advance(t_ns):
            self.counters["repeated_stamps"] += 1
            return None
        angles = self._unmatched_states.pop(t_ns, None)
        if angles is None:
            self._remember(self._unmatched_poses, t_ns, pose)
            return None
        return self._sample(t_ns, angles, pose)

    def stop_from(self, t_ns: int) -> int:
        """Use no sample stamped at or after t_ns (an earlier stop than one made before wins);
        the pending samples from t_ns on are dropped. Returns how many were dropped now."""
        t_ns = int(t_ns)
        if self.stop_ns is not None and t_ns >= self.stop_ns:
            return 0
        previous, self.stop_ns = self.stop_ns, t_ns
        # batches already closed: what of [t_ns, previous stop) went into a solve
        upper = np.iinfo(np.int64).max if previous is None else previous
        self.fault_counters["solved_before_stop"] += sum(int(np.count_nonzero((s >= t_ns) & (s < upper)))
                                                   for s in self._recent)
        keep = [k for k, stamp in enumerate(self._stamps) if stamp < t_ns]
        dropped = len(self._stamps) - len(keep)
        if dropped:
            self._angles = [self._angles[k] for k in keep]
            self._stamps = [self._stamps[k] for k in keep]
            if self._poses:
                self._poses = [self._poses[k] for k in keep]
            self.counters["kept"] -= dropped
            self.fault_counters["dropped_at_fault"] += dropped
        return dropped

    def resume_from(self, t_ns: int) -> bool:
        """Use samples again from t_ns on (the controller trusts every encoder again); those
        from the stop up to t_ns stay unused. False when nothing was stopped."""
        if self.stop_ns is None:
            return False
        self.gaps.append((self.stop_ns, max(int(t_ns), self.stop_ns)))
        self.stop_ns = None
        return True

    def close(self) -> Batch | None:
        """The final batch now, with what is pending (None when the final batch was made already)."""
        if self.finished:
            return None
        return self._close(self.last_sample_ns or 0, final=True)

    # -- internals ---------------------------------------------------------------------------
    def _remember(self, table: dict[int, np.ndarray], t_ns: int, value: np.ndarray) -> None:
        table[t_ns] = value
        if len(table) > MAX_UNMATCHED:          # the partner never came: forget the oldest
            del table[min(table)]
            self.counters["unmatched_dropped"] += 1

    def _forget_older(self, t_ns: int) -> None:
        """Entries older than a completed sample can no longer be paired (streams are ordered)."""
        for table in (self._unmatched_states, self._unmatched_poses):
            old = [k for k in table if k < t_ns]
            for k in old:
                del table[k]
            self.counters["unmatched_dropped"] += len(old)

    def _sample(self, t_ns: int, angles: np.ndarray, pose: np.ndarray | None) -> Batch | None:
        if self.external:
            self._forget_older(t_ns)
        self.counters["samples"] += 1
        self.last_sample_ns = t_ns
        # stamps only grow: a new sample can lie in the last gap only
        if (self.stop_ns is not None and t_ns >= self.stop_ns) or (self.gaps and t_ns < self.gaps[-1][1]):
            self.fault_counters["after_fault"] += 1
        elif np.isnan(angles).any():
            self.counters["missing_readings"] += 1
        elif self._keep(angles):
            self.counters["kept"] += 1
            self._angles.append(np.asarray(angles, dtype=float))
            self._stamps.append(t_ns)
            if pose is not None:
                self._poses.append(np.asarray(pose, dtype=float))
        if self.final_time_ns > 0 and t_ns >= self.final_time_ns:
            return self._close(t_ns, final=True)
        if self._next_due_ns is None:
            self._next_due_ns = t_ns + self.estimate_period_ns
            return None
        if t_ns < self._next_due_ns:
            return None
        # the next due time on the grid strictly after this stamp (a gap skips due times)
        periods = (t_ns - self._next_due_ns) // self.estimate_period_ns + 1
        self._next_due_ns += periods * self.estimate_period_ns
        return self._close(t_ns, final=False)

    def _keep(self, angles: np.ndarray) -> bool:
        """The filter's verdict on a complete sample, counted when it is skipped."""
        repeats = self.filter.repeats
        if self.filter.accept(angles):
            return True
        self.counters["repeats_skipped" if self.filter.repeats > repeats else "duplicates_skipped"] += 1
        return False

    def _close(self, t_ns: int, *, final: bool) -> Batch:
        angles = np.array(self._angles, dtype=float).reshape(-1, self.num_drives)
        poses = np.array(self._poses, dtype=float).reshape(-1, self.pose_size) if self.external else None
        batch = Batch(index=self._batches, angles=angles, poses=poses,
                      stamps=np.array(self._stamps, dtype=np.int64), close_ns=int(t_ns), final=final)
        self._batches += 1
        self._recent.append(batch.stamps)
        self._angles, self._poses, self._stamps = [], [], []
        if final:
            self.finished = True
            self._unmatched_states.clear()
            self._unmatched_poses.clear()
        return batch
