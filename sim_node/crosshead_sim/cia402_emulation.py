"""Four emulated CiA 402 drives on a CANopen bus, with the simulated plant behind them.

Each drive is a canopen ``LocalNode`` with the object dictionary of ``data/cia402_drive.eds``
(rated torque 1 N m, so target torque 0x6071 steps by 1 mN m). The set shares one
:class:`~crosshead_sim.backend.SimulatedBackend`: on SYNC (COB-ID 0x80) it applies the last
target torque of every drive that is in "operation enabled" (zero for the others), steps the
plant one period, and sends each drive's two TPDOs itself (canopen's local node neither sends
TPDOs on SYNC nor writes received RPDOs into its dictionary): statusword and position actual,
velocity actual and torque actual. Controlwords arrive in the RPDO (with the target torque)
or by SDO; both go through the profile's state machine (:mod:`crosshead_sim.cia402`).
Readings of the dictionary by SDO (statusword, positions, mode display, error code) give the
drive's live values. A drive can be put into fault (:meth:`EmulatedDriveSet.fault`: fault
state and an EMCY) or made to stop its heartbeat (:meth:`EmulatedDriveSet.silence`).

The plant file's faults act in the plant behind the drives, so the drives report them as a
real drive would: the torque actual of a drive that lost its torque follows the plant's
``failed_effort``, a frozen, jumping or noisy encoder is what the drive counts. A drive can
send no "no reading" (the objects are integers): when its encoder drops out it goes into
fault with an EMCY (error code ``ENCODER_LOST``, as a drive that lost its encoder signal) and
keeps showing its last position and velocity.

python-can's ``virtual`` bus lives in one process: the drive node starts these drives in its
own process (``can_interface: virtual``); on a real bus they are absent.
"""
from __future__ import annotations

import struct
import threading
from pathlib import Path

import numpy as np

from . import cia402
from .backend import BackendSettings, SimulatedBackend
from .cia402 import DriveScaling, State

EDS_FILE = Path(__file__).resolve().parent / "data" / "cia402_drive.eds"
SYNC_COB_ID = 0x80
_RPDO = struct.Struct("<Hh")           # controlword, target torque
_TPDO1 = struct.Struct("<Hi")          # statusword, position actual
_TPDO2 = struct.Struct("<ih")          # velocity actual, torque actual
#: EMCY error code of a drive whose encoder signal is lost (CiA 402: incremental sensor 1 fault).
ENCODER_LOST = 0x7305


class _Drive:
    def __init__(self, node, scaling: DriveScaling):
        self.node = node
        self.scaling = scaling
        self.state = State.SWITCH_ON_DISABLED        # after boot-up (transition 1)
        self.controlword = 0
        self.target = 0                              # per mille of rated torque
        self.mode = 0
        self.error_code = 0
        self.heartbeat = True

    def command(self, controlword: int) -> None:
        command = cia402.command_of(controlword, self.controlword)
        self.controlword = controlword
        self.state = cia402.next_state(self.state, command)


class EmulatedDriveSet:
    """The emulated drives (see the module docstring).

    Args:
        network: a connected canopen Network on the bus the drives are on.
        node_ids: one per drive, in drive order.
        settings: the drive node's backend settings (plant file, seed, period, initial pose).
        counts_per_revolution: encoder counts per revolution the drives report, one per drive.
        heartbeat_ms: heartbeat producer time of every drive [ms] (0: none).
    """

    def __init__(self, network, node_ids, settings: BackendSettings, *, counts_per_revolution,
                 heartbeat_ms: int = 100):
        import canopen

        self.plant = SimulatedBackend()
        self.plant.configure(settings)
        self.plant.activate()          # what reaches the plant is decided per drive, on SYNC
        self.period = float(settings.period)
        self._lock = threading.Lock()
        self._network = network
        self.time = 0.0
        self.drives: list[_Drive] = []
        for node_id, counts in zip(node_ids, counts_per_revolution, strict=True):
            node = canopen.LocalNode(node_id, canopen.import_od(str(EDS_FILE), node_id))
            network.add_node(node)
            rated_mnm = node.object_dictionary[cia402.RATED_TORQUE].default
            drive = _Drive(node, DriveScaling(int(counts), rated_mnm / 1000.0))
            node.add_read_callback(lambda drive=drive, **kw: self._on_read(drive, **kw))
            node.add_write_callback(lambda drive=drive, **kw: self._on_write(drive, **kw))
            network.subscribe(0x200 + node_id, lambda can_id, data, ts, drive=drive: self._on_rpdo(drive, data))
            if heartbeat_ms > 0:
                node.nmt.start_heartbeat(heartbeat_ms)
            self.drives.append(drive)
        network.subscribe(SYNC_COB_ID, self._on_sync)
        n = len(self.drives)
        self._readings = (np.zeros(n), np.zeros(n), np.zeros(n))
        with self._lock:
            lost = self._take_readings(0.0)
        self._send_emcy(lost)

    # -- the dictionary -------------------------------------------------------------------------
    def _on_read(self, drive: _Drive, index: int, subindex: int, od):
        with self._lock:
            i = self.drives.index(drive)
            positions, velocities, efforts = self._readings
            live = {cia402.STATUSWORD: cia402.STATUSWORDS[drive.state],
                    cia402.MODES_OF_OPERATION_DISPLAY: drive.mode,
                    cia402.POSITION_ACTUAL: drive.scaling.counts(positions[i]),
                    cia402.VELOCITY_ACTUAL: drive.scaling.counts_per_second(velocities[i]),
                    cia402.TORQUE_ACTUAL: drive.scaling.target(efforts[i]),
                    cia402.CONTROLWORD: drive.controlword, cia402.TARGET_TORQUE: drive.target,
                    0x603F: drive.error_code}
            return live.get(index)

    def _on_write(self, drive: _Drive, index: int, subindex: int, od, data: bytes):
        with self._lock:
            if index == cia402.CONTROLWORD:
                drive.command(od.decode_raw(data))
            elif index == cia402.MODES_OF_OPERATION:
                drive.mode = od.decode_raw(data)
            elif index == cia402.TARGET_TORQUE:
                drive.target = od.decode_raw(data)

    # -- the loop -------------------------------------------------------------------------------
    def _on_rpdo(self, drive: _Drive, data: bytes) -> None:
        if len(data) != _RPDO.size:
            return                                  # not this mapping: ignored, as a drive would
        controlword, target = _RPDO.unpack(bytes(data))
        with self._lock:
            drive.command(controlword)
            drive.target = target

    def _on_sync(self, can_id, data, timestamp) -> None:
        with self._lock:
            torques = np.array([d.scaling.torque(d.target) if cia402.delivers_torque(d.state) and
                                d.mode == cia402.CYCLIC_SYNCHRONOUS_TORQUE else 0.0 for d in self.drives])
            self.plant.write(self.time, self.period, torques)
            self.time += self.period
            lost = self._take_readings(self.time)
            frames = self._frames()
        self._send_emcy(lost)
        for can_id, payload in frames:
            self._network.send_message(can_id, payload)

    def _take_readings(self, t: float) -> list[int]:
        """The plant's sample at t as the drives count it (with the lock held): a drive without
        a reading keeps its last one and goes into fault. Returns the drives that just did."""
        positions, velocities, efforts = self.plant.read(t, self.period)
        last_positions, last_velocities, _ = self._readings
        lost = []
        for i, d in enumerate(self.drives):
            if np.isfinite(positions[i]) and np.isfinite(velocities[i]):
                continue
            positions[i], velocities[i] = last_positions[i], last_velocities[i]
            if d.state is not State.FAULT:
                self._enter_fault(d, ENCODER_LOST)
                lost.append(i)
        self._readings = (positions, velocities, efforts)
        return lost

    def _send_emcy(self, drives: list[int]) -> None:
        for i in drives:
            d = self.drives[i]
            d.node.emcy.send(d.error_code, register=0x01)

    def _frames(self) -> list[tuple[int, bytes]]:
        positions, velocities, efforts = self._readings
        frames = []
        for i, d in enumerate(self.drives):
            frames.append((0x180 + d.node.id, _TPDO1.pack(cia402.STATUSWORDS[d.state], d.scaling.counts(positions[i]))))
            torque = d.scaling.target(efforts[i]) if cia402.delivers_torque(d.state) else 0
            frames.append((0x280 + d.node.id, _TPDO2.pack(d.scaling.counts_per_second(velocities[i]), torque)))
        return frames

    # -- faults ---------------------------------------------------------------------------------
    def fault(self, drive: int, error_code: int = 0x2310) -> None:
        """Put drive ``drive`` (0-based) into fault with this error code (default: overcurrent)
        and send its EMCY."""
        d = self.drives[drive]
        with self._lock:
            self._enter_fault(d, error_code)
        d.node.emcy.send(error_code, register=0x01)

    @staticmethod
    def _enter_fault(d: _Drive, error_code: int) -> None:
        d.state = State.FAULT
        d.error_code = error_code

    def silence(self, drive: int) -> None:
        """Stop drive ``drive``'s heartbeat (as a drive that lost power would)."""
        self.drives[drive].node.nmt.stop_heartbeat()

    def close(self) -> None:
        for d in self.drives:
            d.node.nmt.stop_heartbeat()
