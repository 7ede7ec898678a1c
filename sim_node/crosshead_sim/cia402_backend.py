"""``backend: cia402``: four CiA 402 servo drives on a CANopen bus, in cyclic synchronous torque.

Built on ``canopen`` and ``python-can``; the profile logic is :mod:`crosshead_sim.cia402`.

- configure: the bus budget of the loop at the node's period is checked first (refused above
  80 % with the figures); the bus is opened (``can_interface``, ``channel``, ``bitrate``; on
  ``virtual`` the emulated drives of :mod:`crosshead_sim.cia402_emulation` are started on
  it, with the plant behind them); NMT pre-operational, then by SDO for every drive: modes
  of operation 0x6060 = 10, the PDO mapping (RPDO1: controlword, target torque; TPDO1:
  statusword, position actual; TPDO2: velocity actual, torque actual; all on SYNC), the
  rated torque 0x6076 read back for the torque scaling, heartbeat producer time; NMT
  operational; a first sample read by SDO.
- activate: each drive through the state machine to "operation enabled" by SDO writes of
  the controlword, each step checked by reading the statusword (no transition waits on SYNC).
- every period: ``write`` sends each drive its RPDO (controlword, target torque), then SYNC;
  ``read`` waits for both TPDOs of every drive for that SYNC.
- deactivate: quick stop, then "switch on disabled" (disable voltage), by SDO.

A fault of one drive (its statusword in "fault", an EMCY from it, its heartbeat missing for
``heartbeat_timeout``), a TPDO that does not come, or the bus failing raises BackendError
naming the drive, its CiA 402 state and error code: the drive node then takes every drive to
zero torque.
"""
from __future__ import annotations

import struct
import threading
import time

import numpy as np

from . import cia402
from .backend import BackendError, BackendSettings, DriveBackend
from .cia402 import DriveScaling, State

_RPDO = struct.Struct("<Hh")
_TPDO1 = struct.Struct("<Hi")
_TPDO2 = struct.Struct("<ih")
#: PDO communication and mapping parameters the loop writes: (communication index,
#: mapping index, COB-ID base, mapping).
_PDOS = ((0x1400, 0x1600, 0x200, cia402.RPDO_MAPPING),
         (0x1800, 0x1A00, 0x180, cia402.TPDO_MAPPINGS[0]),
         (0x1801, 0x1A01, 0x280, cia402.TPDO_MAPPINGS[1]))
SYNC_TRANSMISSION = 1          # transmission type: on every SYNC


def _option(options, name: str, default: str) -> str:
    value = options.get(name, "")
    return str(value) if value not in (None, "") else default


class Cia402Backend(DriveBackend):
    """See the module docstring."""

    OPTIONS = {
        "can_interface": ("virtual", "python-can interface: virtual (emulated drives in this process), socketcan, ..."),
        "channel": ("crosshead", "bus channel, e.g. can0"),
        "bitrate": ("1000000", "bus bit rate [bit/s]"),
        "node_ids": ("1,2,3,4", "CANopen node ids of drive_1..drive_4"),
        "eds_file": ("", "EDS file of the drives ('' = the emulated drive's, data/cia402_drive.eds)"),
        "counts_per_revolution": ("", "encoder counts per revolution, one for all drives or four "
                                      "(drive_1..drive_4); '' = the plant's encoder resolution"),
        "torque_limit": ("15.0", "torque limit of every drive [N m]"),
        "heartbeat_ms": ("100", "heartbeat producer time set on the drives [ms]"),
        "heartbeat_timeout": ("0.3", "a drive whose heartbeat is this old is lost [s]"),
        "tpdo_timeout": ("0.05", "longest wait for the TPDOs of one SYNC [s]"),
        "sdo_timeout": ("0.5", "SDO response timeout [s]"),
    }

    def __init__(self) -> None:
        self.network = None
        self.emulation = None
        self.nodes = []
        self.scalings: list[DriveScaling] = []
        self._limit = np.full(4, 15.0)
        self._active = False
        self._cycle_lock = threading.Condition()
        self._tpdo: dict[int, tuple] = {}
        self._heard: dict[int, float] = {}
        self._emcy: dict[int, int] = {}
        self._sample = (np.zeros(4), np.zeros(4), np.zeros(4))
        self._states = [State.SWITCH_ON_DISABLED] * 4
        self._awaiting = False

    # -- settings ---------------------------------------------------------------------------
    def _settings(self, settings: BackendSettings) -> dict:
        o = settings.options
        try:
            node_ids = [int(v) for v in _option(o, "node_ids", "1,2,3,4").split(",")]
            values = {
                "interface": _option(o, "can_interface", "virtual"), "channel": _option(o, "channel", "crosshead"),
                "bitrate": int(_option(o, "bitrate", "1000000")), "node_ids": node_ids,
                "eds_file": _option(o, "eds_file", ""),
                "cpr": _option(o, "counts_per_revolution", "").replace(" ", ""),
                "torque_limit": float(_option(o, "torque_limit", "15.0")),
                "heartbeat_ms": int(_option(o, "heartbeat_ms", "100")),
                "heartbeat_timeout": float(_option(o, "heartbeat_timeout", "0.3")),
                "tpdo_timeout": float(_option(o, "tpdo_timeout", "0.05")),
                "sdo_timeout": float(_option(o, "sdo_timeout", "0.5")),
            }
        except ValueError as exc:
            raise BackendError(f"backend_options: {exc}", "backend_options") from None
        if len(node_ids) != 4 or len(set(node_ids)) != 4 or not all(1 <= n <= 127 for n in node_ids):
            raise BackendError(f"backend_options.node_ids must be four distinct ids in 1..127, got {node_ids}",
                               "backend_options.node_ids")
        if values["bitrate"] <= 0 or values["torque_limit"] <= 0 or values["tpdo_timeout"] <= 0:
            raise BackendError("backend_options: bitrate, torque_limit and tpdo_timeout must be positive",
                               "backend_options")
        return values

    # -- life cycle -------------------------------------------------------------------------
    def configure(self, settings: BackendSettings) -> None:
        import can
        import canopen

        from .cia402_emulation import EDS_FILE, EmulatedDriveSet

        if settings.mechanism not in ("", "crosshead"):
            # its scaling (counts per revolution, rated torque) and emulation are the Crosshead's
            raise BackendError(f"the cia402 backend drives the Crosshead's four rotary drives; the "
                               f"{settings.mechanism} needs a backend for its own drives", "backend")
        v = self._settings(settings)
        load = cia402.bus_load(4, float(settings.period), float(v["bitrate"]))
        try:
            cia402.check_bus_load(load)
        except cia402.BusLoadError as exc:
            raise BackendError(str(exc), "backend_options.bitrate") from None
        self.load = load
        self._v = v
        self._limit = np.full(4, v["torque_limit"])
        if v["cpr"]:
            counts = [int(c) for c in v["cpr"].split(",")]
            if len(counts) == 1:
                counts *= 4
            if len(counts) != 4 or min(counts) <= 0:
                raise BackendError(f"backend_options.counts_per_revolution must be one positive count or four, "
                                   f"got {v['cpr']!r}", "backend_options.counts_per_revolution")
        else:
            from crosshead_model.plant import load_plant
            counts = [round(2 * np.pi / load_plant(settings.plant_file or None).model.encoder_resolution)] * 4
        try:
            self.network = canopen.Network()
            self.network.connect(interface=v["interface"], channel=v["channel"], bitrate=v["bitrate"])
            if v["interface"] == "virtual":
                drives_side = canopen.Network()
                drives_side.connect(interface="virtual", channel=v["channel"], bitrate=v["bitrate"])
                self.emulation = EmulatedDriveSet(drives_side, v["node_ids"], settings,
                                                  counts_per_revolution=counts, heartbeat_ms=0)
            eds = v["eds_file"] or str(EDS_FILE)
            self.nodes = [self.network.add_node(node_id, eds) for node_id in v["node_ids"]]
            for i, node in enumerate(self.nodes):
                node.sdo.RESPONSE_TIMEOUT = v["sdo_timeout"]
                node.emcy.add_callback(lambda error, i=i: self._on_emcy(i, error))
                self.network.subscribe(0x700 + node.id, lambda can_id, data, ts, i=i: self._on_heartbeat(i))
                self.network.subscribe(0x180 + node.id, lambda can_id, data, ts, i=i: self._on_tpdo(i, 0, data))
                self.network.subscribe(0x280 + node.id, lambda can_id, data, ts, i=i: self._on_tpdo(i, 1, data))
            self.network.nmt.send_command(0x80)            # all: pre-operational
            self.scalings = [self._set_up(node, cpr, v["heartbeat_ms"]) for node, cpr in zip(self.nodes, counts)]
            self.network.nmt.send_command(0x01)            # all: operational
            self._sample = self._read_by_sdo()
        except (can.CanError, canopen.SdoError, OSError, ValueError) as exc:
            self.close()
            raise BackendError(f"CANopen set-up on {v['interface']}:{v['channel']} failed: {exc}",
                               "backend_options.can_interface") from None

    def _set_up(self, node, cpr: int, heartbeat_ms: int) -> DriveScaling:
        sdo = node.sdo
        sdo[cia402.MODES_OF_OPERATION].raw = cia402.CYCLIC_SYNCHRONOUS_TORQUE
        for comm, mapping_index, cob_base, mapping in _PDOS:
            sdo[comm][1].raw = (cob_base + node.id) | 0x80000000        # disabled while it changes
            sdo[mapping_index][0].raw = 0
            for k, (index, subindex, bits) in enumerate(mapping, start=1):
                sdo[mapping_index][k].raw = (index << 16) | (subindex << 8) | bits
            sdo[mapping_index][0].raw = len(mapping)
            sdo[comm][2].raw = SYNC_TRANSMISSION
            sdo[comm][1].raw = cob_base + node.id
        sdo[0x1017].raw = heartbeat_ms
        rated_mnm = int(sdo[cia402.RATED_TORQUE].raw)
        if rated_mnm <= 0:
            raise ValueError(f"node {node.id}: rated torque 0x6076 is {rated_mnm} mN m")
        return DriveScaling(cpr, rated_mnm / 1000.0)

    def _read_by_sdo(self):
        positions, velocities, efforts = np.zeros(4), np.zeros(4), np.zeros(4)
        for i, (node, scale) in enumerate(zip(self.nodes, self.scalings)):
            self._states[i] = cia402.state_of(int(node.sdo[cia402.STATUSWORD].raw))
            positions[i] = scale.angle(int(node.sdo[cia402.POSITION_ACTUAL].raw))
            velocities[i] = scale.rate(int(node.sdo[cia402.VELOCITY_ACTUAL].raw))
            efforts[i] = scale.torque(int(node.sdo[cia402.TORQUE_ACTUAL].raw))
        return positions, velocities, efforts

    def activate(self) -> None:
        self._heard = {i: time.monotonic() for i in range(4)}
        for i, node in enumerate(self.nodes):
            state = cia402.state_of(int(node.sdo[cia402.STATUSWORD].raw))
            for controlword in cia402.enable_sequence(state):
                node.sdo[cia402.CONTROLWORD].raw = controlword
            state = cia402.state_of(int(node.sdo[cia402.STATUSWORD].raw))
            if state is not State.OPERATION_ENABLED:
                raise BackendError(f"drive_{i + 1} (node {node.id}) did not enable: it is in '{state.value}'")
            self._states[i] = state
        self._emcy.clear()
        self._active = True

    def deactivate(self) -> None:
        """Quick stop, then switch on disabled, on every drive (tried on all even if one fails)."""
        self._active = False
        problems = []
        for i, node in enumerate(self.nodes):
            for command in (cia402.Command.QUICK_STOP, cia402.Command.DISABLE_VOLTAGE):
                try:
                    node.sdo[cia402.CONTROLWORD].raw = cia402.CONTROLWORDS[command]
                except Exception as exc:  # noqa: BLE001 - every drive gets its chance to stop
                    problems.append(f"drive_{i + 1}: {exc}")
                    break
        if problems:
            raise BackendError("disabling the drives: " + "; ".join(problems))

    def close(self) -> None:
        if self.emulation is not None:
            self.emulation.close()
        if self.network is not None:
            try:
                self.network.disconnect()
            except Exception:  # noqa: BLE001 - closing: nothing left to save
                pass
        self.network = None

    # -- the loop ---------------------------------------------------------------------------
    @property
    def torque_limit(self) -> np.ndarray:
        return self._limit.copy()

    def write(self, t: float, dt: float, torques: np.ndarray) -> np.ndarray:
        torques = np.asarray(torques, dtype=float)
        self._check_drives()
        controlword = cia402.CONTROLWORDS[cia402.Command.ENABLE_OPERATION] if self._active else 0
        applied = np.clip(torques, -self._limit, self._limit) if self._active else np.zeros(4)
        with self._cycle_lock:
            self._tpdo = {}
            self._awaiting = True
        for node, scale, u in zip(self.nodes, self.scalings, applied):
            self.network.send_message(0x200 + node.id, _RPDO.pack(controlword, scale.target(float(u))))
        self.network.send_message(0x80, b"")
        return np.abs(torques) > self._limit

    def read(self, t: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self._awaiting:                 # no SYNC since the last sample (the first one)
            return tuple(a.copy() for a in self._sample)
        deadline = time.monotonic() + self._v["tpdo_timeout"]
        with self._cycle_lock:
            while len(self._tpdo) < 8:
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted({f"drive_{i + 1}" for i in range(4) for k in (0, 1) if (i, k) not in self._tpdo})
                    raise BackendError(f"no TPDO from {', '.join(missing)} within "
                                       f"{self._v['tpdo_timeout'] * 1e3:.0f} ms of SYNC (bus or drive lost)")
                self._cycle_lock.wait(left)
            frames = dict(self._tpdo)
            self._awaiting = False
        positions, velocities, efforts = np.zeros(4), np.zeros(4), np.zeros(4)
        for i, scale in enumerate(self.scalings):
            statusword, counts = frames[(i, 0)]
            rate, torque = frames[(i, 1)]
            self._states[i] = cia402.state_of(statusword)
            positions[i], velocities[i], efforts[i] = scale.angle(counts), scale.rate(rate), scale.torque(torque)
        self._sample = (positions, velocities, efforts)
        self._check_drives()
        return positions.copy(), velocities.copy(), efforts.copy()

    # -- supervision ------------------------------------------------------------------------
    def _on_tpdo(self, drive: int, which: int, data) -> None:
        layout = _TPDO1 if which == 0 else _TPDO2
        if len(data) != layout.size:
            return
        with self._cycle_lock:
            self._tpdo[(drive, which)] = layout.unpack(bytes(data))
            if len(self._tpdo) == 8:
                self._cycle_lock.notify_all()

    def _on_heartbeat(self, drive: int) -> None:
        self._heard[drive] = time.monotonic()

    def _on_emcy(self, drive: int, error) -> None:
        if error.code:                       # 0: error reset
            self._emcy[drive] = int(error.code)

    def _check_drives(self) -> None:
        """While the drives are enabled: a drive in fault, one that sent an EMCY, one that
        left "operation enabled", or one whose heartbeat stopped is a fault of that drive."""
        if not self._active:
            return
        now = time.monotonic()
        for i, node in enumerate(self.nodes):
            state = self._states[i]
            if i in self._emcy or state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                code = self._emcy.get(i)
                raise BackendError(f"drive_{i + 1} (node {node.id}) fault: state '{state.value}'"
                                   + (f", error code 0x{code:04X}" if code is not None else ""))
            if state is not State.OPERATION_ENABLED:
                raise BackendError(f"drive_{i + 1} (node {node.id}) left operation enabled: it is in "
                                   f"'{state.value}'")
            if self._v["heartbeat_ms"] > 0 and now - self._heard.get(i, now) > self._v["heartbeat_timeout"]:
                raise BackendError(f"drive_{i + 1} (node {node.id}) lost: no heartbeat for "
                                   f"{now - self._heard[i]:.2f} s (state '{state.value}')")

    def status(self) -> dict[str, str]:
        """Per drive: its CiA 402 state, the last EMCY error code, the age of its heartbeat."""
        now = time.monotonic()
        values = {}
        for i, node in enumerate(self.nodes):
            values[f"drive_{i + 1}.state"] = self._states[i].value
            values[f"drive_{i + 1}.node_id"] = str(node.id)
            code = self._emcy.get(i)
            values[f"drive_{i + 1}.error_code"] = "" if code is None else f"0x{code:04X}"
            if i in self._heard:
                values[f"drive_{i + 1}.heartbeat_age_ms"] = f"{(now - self._heard[i]) * 1e3:.0f}"
        if self.network is not None:
            values["bus_load"] = self.load.describe()
        return values

    # -- a simulation knows more -------------------------------------------------------------
    def ground_truth(self):
        return self.emulation.plant.ground_truth() if self.emulation is not None else None

    def leg_points(self):
        return self.emulation.plant.leg_points() if self.emulation is not None else None
