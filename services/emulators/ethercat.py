"""A fake EtherCAT master holding the legs' process images, with each microcontroller's firmware
modelled behind it (there is no EtherCAT slave emulator: a real slave needs an ESC chip).

:class:`FakeMaster` has the part of ``pysoem.Master`` the driver uses (``open``, ``config_init``,
``config_map``, ``state``/``write_state``/``state_check``/``read_state``, ``send_processdata``/
``receive_processdata``, ``expected_wkc``, ``slaves``); each :class:`FakeSlave` has the part of
``pysoem.CdefSlave`` it uses (``input``/``output`` images, ``sdo_write``, ``set_watchdog``,
``config_func``, ``state``/``al_status``, ``recover``/``reconfig``) and plays the XMC4300 firmware
of ``docs/ethercat.md``:

- the AL state machine: INIT → PRE-OP (``config_init``) → SAFE-OP (``config_map``; refused with
  AL 0x0026 "inconsistent settings" unless the slots' CAN ids were written in PRE-OP) → OP (requested
  after one process-data exchange; refused with AL 0x0019 "no valid outputs" before one);
- in OP, each exchange: the frames of the slots in ``send_mask`` go to the leg's CAN bus, where
  emulated motors (one :class:`~services.emulators.motors.MotorEmulator` for the ring) answer; their replies appear in
  the next exchange's inputs with the slot's reply counter incremented (one cycle of CAN latency),
  once the frames have crossed the slot's CAN node (each node's wire time, worst-case stuffing:
  a node over its load delivers late);
- the process-data watchdog: no exchange for ``watchdog_ms`` → SAFE-OP+ERROR, AL 0x001B, status
  bit, and the firmware's damping command to its motors until OP is requested again.

Faults to inject: :meth:`FakeSlave.unplug` (the slave stops answering: the working counter drops,
``recover`` fails until :meth:`FakeSlave.plug` brings it back in INIT, unconfigured), :meth:`FakeSlave.bus_off`,
:meth:`FakeSlave.refuse`.
"""

from __future__ import annotations

import struct
import time

import can

from services.emulators.motors import MotorEmulator, _command
from whleaper.devices import ethercat_pdo as pdo
from whleaper.devices.can_timing import CanBus, frame_time_s
from whleaper.devices.hardware_config import CAN_NODES_SLOTS
from whleaper.devices.mit_can import MotorRange

INIT, PREOP, SAFEOP, OP, ERROR = 0x01, 0x02, 0x04, 0x08, 0x10
AL_NO_VALID_OUTPUTS, AL_SM_WATCHDOG, AL_INCONSISTENT_SETTINGS = 0x0019, 0x001B, 0x0026
FIRMWARE_DAMPING = (0.0, 0.0, 0.0, 1.0, 0.0)  # q, dq, kp, kd [N m s/rad], tau: on the watchdog


class _LegCan(can.BusABC):
    """The legs' CAN buses as the firmware sees them: what the motors send is collected."""

    def __init__(self):
        super().__init__(channel="legs-can")
        self.received: list[can.Message] = []

    def send(self, msg, timeout=None):
        self.received.append(msg)

    def _recv_internal(self, timeout):
        return None, False


class FakeSlave:
    def __init__(self, name: str, motors: dict[int, MotorRange], vendor_id: int = 0x0000_0001,
                 product_code: int = 0x5748_4C01, output_bytes: int = pdo.OUTPUT_BYTES,
                 input_bytes: int = pdo.INPUT_BYTES, can_timing: CanBus | None = None,
                 slot_nodes: tuple[int, ...] = (0,) * pdo.MOTORS_PER_SLAVE):
        """``can_timing``: the CAN nodes' bit rate, each exchange's frames then held for their time
        on the node's wire (a reply is in the inputs only once it has crossed); ``slot_nodes``: the
        CAN node of each slot."""
        self.name, self.man, self.id, self.rev = name, vendor_id, product_code, 1
        self._state = INIT  # the actual AL state; ``state =`` by the master is a request
        self._requested = INIT
        self.al_status = 0
        self.config_func = None
        self.models = dict(motors)  # CAN id → range; the motors themselves are the master's (one emulator)
        self.motors: dict = {}
        self._output = bytes(output_bytes)
        self._input = bytes(input_bytes)
        self._out_bytes, self._in_bytes = output_bytes, input_bytes
        self.objects: dict[tuple[int, int], bytes] = {}
        self.watchdog_ms = 100.0
        self.plugged = True
        self.can_bus_off = False
        self.refused: dict[int, int] = {}  # state → AL code the firmware refuses it with
        self.exchanges = 0
        self.watchdog_trips = 0  # times the process-data watchdog dropped it from OP
        self.frames_forwarded = 0
        self._counts = [0] * pdo.MOTORS_PER_SLAVE
        self._replies: list[bytes | None] = [None] * pdo.MOTORS_PER_SLAVE
        self._pending: list[tuple[int, bytes, float]] = []  # slot, reply, when it has crossed the wire
        self.can_timing, self.slot_nodes = can_timing, tuple(slot_nodes)
        self._node_free_at: dict[int, float] = {}  # each CAN node's wire idle again
        self._ready_at = [0.0] * pdo.MOTORS_PER_SLAVE  # the current exchange's replies, per slot
        self._sequence = 0
        self._last_exchange: float | None = None
        self._exchanged_in_safeop = False
        self.can_errors = 0

    # --- pysoem.CdefSlave ---------------------------------------------------------------------

    @property
    def state(self) -> int:
        return self._state

    @state.setter
    def state(self, requested: int) -> None:
        self._requested = requested

    @property
    def output(self) -> bytes:
        return self._output

    @output.setter
    def output(self, data: bytes) -> None:
        if len(data) != self._out_bytes:
            raise AttributeError(f"output: {len(data)} bytes, the slave maps {self._out_bytes}")
        self._output = bytes(data)

    @property
    def input(self) -> bytes:
        return self._input

    def sdo_write(self, index: int, subindex: int, data: bytes, ca: bool = False) -> None:
        if self._state not in (PREOP, SAFEOP, OP) or not self.plugged:
            raise ConnectionError(f"SDO 0x{index:04x}:{subindex}: slave not in PRE-OP or above")
        self.objects[(index, subindex)] = bytes(data)
        self._can_ids = None

    def set_watchdog(self, wd_type: str, wd_time_ms: float) -> None:
        if wd_type == "processdata":
            self.watchdog_ms = float(wd_time_ms)

    def write_state(self) -> None:
        self._request(self._requested)

    def state_check(self, expected: int, timeout: int = 2000) -> int:
        return self._state

    def recover(self, timeout: int = 0) -> int:
        return 1 if self.plugged and self._state != 0 else 0

    def reconfig(self, timeout: int = 0) -> int:
        if not self.plugged:
            return 0
        self._state = PREOP
        self.al_status = 0
        self._to_safeop()
        return 1

    @property
    def is_lost(self) -> bool:
        return not self.plugged

    # --- the firmware -------------------------------------------------------------------------

    @property
    def can_ids(self) -> list[int]:
        """Object 0x2000:1–5 as written (parsed again only after a write)."""
        if self._can_ids is None:
            self._can_ids = [struct.unpack("<H", self.objects.get((pdo.OBJ_CAN_IDS, k + 1), b"\0\0"))[0]
                             for k in range(pdo.MOTORS_PER_SLAVE)]
        return self._can_ids

    _can_ids: list[int] | None = None

    def _request(self, requested: int) -> None:
        """The master wrote ``requested`` into AL control (an ACK clears the error)."""
        if not self.plugged:
            return
        if requested & ERROR:  # acknowledge
            self._state &= ~ERROR
            self.al_status = 0
            requested &= ~ERROR
            if not requested or requested == self._state:
                return
        if self._state & ERROR:
            return  # an error state changes only on acknowledgement
        if requested in self.refused:
            self._state |= ERROR
            self.al_status = self.refused[requested]
            return
        if requested == INIT:
            self._state, self._exchanged_in_safeop = INIT, False
        elif requested == PREOP and self._state == INIT:
            self._state = PREOP
        elif requested == SAFEOP and self._state == PREOP:
            self._to_safeop()
        elif requested == OP and self._state in (SAFEOP, OP):
            if not self._exchanged_in_safeop:
                self._state, self.al_status = SAFEOP | ERROR, AL_NO_VALID_OUTPUTS
            else:
                self._state = OP
                self._last_exchange = time.monotonic()
        elif requested != self._state:
            self._state, self.al_status = self._state | ERROR, 0x0011  # invalid requested state change

    def _to_safeop(self) -> None:
        if self.config_func is not None and self._position is not None:
            self.config_func(self._position)
        if not any(self.can_ids):
            self._state, self.al_status = PREOP | ERROR, AL_INCONSISTENT_SETTINGS
            return
        self._state = SAFEOP
        self._exchanged_in_safeop = False

    _position: int | None = None

    def exchange(self, now: float) -> tuple[int, list]:
        """One process-data frame through this slave: its working-counter share (LRW: +1 inputs
        read, +2 outputs written, as the ESC counts them) and the CAN frames it forwards now."""
        if not self.plugged:
            return 0, []
        if self._state == OP and self._last_exchange is not None and now - self._last_exchange > 1e-3 * self.watchdog_ms:
            self._state, self.al_status = SAFEOP | ERROR, AL_SM_WATCHDOG
            self.watchdog_trips += 1
            for motor in self.motors.values():
                motor.advance(now)
                motor.last = FIRMWARE_DAMPING
        self._last_exchange = now
        self.exchanges += 1
        if self._state & 0x0F < SAFEOP:
            return 0, []
        status = pdo.STATUS_CAN_RUNNING if self._state == OP and not self.can_bus_off else 0
        if self.can_bus_off:
            status |= pdo.STATUS_CAN_BUS_OFF
        if self.al_status == AL_SM_WATCHDOG:
            status |= pdo.STATUS_WATCHDOG
        later = []
        for k, reply, ready in self._pending:  # the replies to earlier exchanges' frames that have crossed
            if ready > now:
                later.append((k, reply, ready))
                continue
            self._counts[k] = (self._counts[k] + 1) & 0xFF
            self._replies[k] = reply
        self._pending = later
        self._input = pdo.pack_inputs(self._sequence, status, self.can_errors, self._counts, self._replies)
        if self._state != OP:
            self._exchanged_in_safeop = True
            return 1, []  # SAFE-OP: inputs only
        outputs = pdo.unpack_outputs(self._output)
        if not (outputs.control & pdo.CONTROL_CAN_ENABLED and outputs.send_mask) or self.can_bus_off:
            return 3, []
        self._sequence = outputs.sequence
        ids = self.can_ids
        slots = [k for k in range(pdo.MOTORS_PER_SLAVE) if outputs.send_mask >> k & 1 and ids[k]]
        batch = [can.Message(arbitration_id=ids[k], data=outputs.frames[k], is_extended_id=False) for k in slots]
        self.frames_forwarded += len(batch)
        if self.can_timing is not None:  # a command and its reply per slot, on the slot's node, after what is queued
            frame = frame_time_s(8, self.can_timing)
            for node in {self.slot_nodes[k] for k in slots}:
                on = [k for k in slots if self.slot_nodes[k] == node]
                done = max(now, self._node_free_at.get(node, 0.0)) + 2 * len(on) * frame
                self._node_free_at[node] = done
                for k in on:
                    self._ready_at[k] = done
        return 3, batch

    def reply(self, data: bytes) -> None:
        """A reply from a motor on this leg's CAN bus: into its slot at the next exchange."""
        ids = self.can_ids
        if data[0] in ids:
            k = ids.index(data[0])
            self._pending.append((k, data, self._ready_at[k] if self.can_timing is not None else 0.0))

    # --- faults -------------------------------------------------------------------------------

    def unplug(self) -> None:
        self.plugged = False

    def plug(self) -> None:
        """Back on the ring, power-cycled: INIT, its PRE-OP objects gone."""
        self.plugged, self._state, self.al_status, self.objects, self._can_ids = True, INIT, 0, {}, None
        self._counts = [0] * pdo.MOTORS_PER_SLAVE
        self._replies, self._pending = [None] * pdo.MOTORS_PER_SLAVE, []

    def bus_off(self, off: bool = True) -> None:
        self.can_bus_off = off

    def refuse(self, state: int, al_code: int) -> None:
        self.refused[state] = al_code


class FakeMaster:
    """``pysoem.Master``'s surface over :class:`FakeSlave` objects on a fake ring. The motors of
    every leg are one :class:`MotorEmulator` (each exchange's frames decoded and answered at once)."""

    def __init__(self, slaves: list[FakeSlave], interface: str = "fake0"):
        self.ring = list(slaves)
        self._can = _LegCan()
        models = {i: m for s in self.ring for i, m in s.models.items()}
        self.emulator = MotorEmulator("legs-can", models, bus=self._can) if models else None  # (an empty ring: none)
        self._owner = {}
        for s in self.ring:
            s.motors = {i: self.emulator.motors[i] for i in s.models}
            self._owner.update({i: s for i in s.models})
        self.interface = interface
        self.slaves: list[FakeSlave] = []
        self._state = 0
        self.expected_wkc = 0
        self.opened = False
        self.closed = False
        self.sent = 0
        #: CPU time [s] the emulated slaves and motors took in the exchanges (they run in the
        #: bridge's process: a bench takes it out of the bridge's share, as on the robot the slaves
        #: are microcontrollers of their own)
        self.cpu_s = 0.0

    def open(self, ifname: str) -> None:
        if ifname != self.interface:
            raise ConnectionError(f"could not open interface {ifname}")
        self.opened = True

    def config_init(self, usetable: bool = False) -> int:
        self.slaves = [s for s in self.ring if s.plugged]
        for pos, s in enumerate(self.slaves):
            s._position = pos
            s._state, s.al_status = INIT, 0
            s._request(PREOP)
        return len(self.slaves)

    def config_map(self) -> int:
        for s in self.slaves:
            s._request(SAFEOP)
        self.expected_wkc = 3 * len(self.slaves)
        return sum(pdo.OUTPUT_BYTES + pdo.INPUT_BYTES for _ in self.slaves)

    def config_dc(self) -> bool:
        return False

    def write_state(self) -> None:
        for s in self.slaves:
            s._request(self.state)

    def read_state(self) -> int:
        for s in self.slaves:
            if not s.plugged:
                s._state = 0
        return min((s.state & 0x0F for s in self.slaves), default=0)  # SOEM's lowest: without the error bit

    def state_check(self, expected: int, timeout: int = 50_000) -> int:
        return self.read_state()

    def send_processdata(self) -> int:
        self.sent += 1
        return 1

    def receive_processdata(self, timeout: int = 2000) -> int:
        cpu0 = time.thread_time()
        try:
            return self._exchange()
        finally:
            self.cpu_s += time.thread_time() - cpu0

    def _exchange(self) -> int:
        now = time.monotonic()
        wkc, batch = 0, []
        for s in self.slaves:
            w, frames = s.exchange(now)
            wkc += w
            batch += frames
        if batch:  # the legs' CAN buses: the motors answer
            self._can.received = []
            self.emulator.handle_batch(batch, now)
            for msg in self._can.received:
                data = bytes(msg.data)
                if data[0] in self._owner:
                    self._owner[data[0]].reply(data)
        return wkc

    def close(self) -> None:
        self.closed = True
        self._can.shutdown()

    # --- the emulated motors, by CAN id (the bridge's ``emulate`` op) -------------------------

    def command(self, words: list[str]) -> str | None:
        """A motor emulator line (``silent ID 1``, ``temperature ID °C``, ``fault ID FLAGS``,
        ``stats``) for the motor of that CAN id, or the whole ring for ``stats``."""
        return _command(self.emulator, words)


def fake_ring(hw, interface: str = "fake0", wire_time: bool = True) -> FakeMaster:
    """The robot's two legs as configured in a :class:`~whleaper.devices.hardware_config.HardwareConfig`;
    ``wire_time``: each microcontroller's CAN nodes hold the frames for their time on the wire."""
    models = dict(zip(hw.joint_names, zip(hw.can_ids, hw.models)))
    timing = CanBus(int(hw.ethercat_options.get("can_bitrate", 1_000_000))) if wire_time else None
    nodes = tuple(0 if k in CAN_NODES_SLOTS[0] else 1 for k in range(pdo.MOTORS_PER_SLAVE)) \
        if hw.ethercat_can_nodes == 2 else (0,) * pdo.MOTORS_PER_SLAVE
    slaves = [FakeSlave(f"XMC4300 leg {i + 1}", {models[j][0]: models[j][1] for j in joints}, can_timing=timing,
                        slot_nodes=nodes) for i, joints in enumerate(hw.ethercat_slaves)]
    return FakeMaster(slaves, interface)


__all__ = ["FakeMaster", "FakeSlave", "fake_ring"]
