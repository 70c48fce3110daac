"""The motor bus through the legs' EtherCAT microcontrollers (pysoem, SOEM's master).

Each XMC4300 is one EtherCAT slave holding five motors on its CAN bus; the process data carries the
motors' own MIT frames (layout: :mod:`whleaper.devices.ethercat_pdo`, ``docs/ethercat.md``). Same interface as
:class:`~services.hardware.motors.CanMotorBus`, so the bridge picks the transport by configuration:

    bus = EthercatMotorBus(motors, interface="enp2s0", slaves=[["left_hip_roll", …], ["right_hip_roll", …]])
    bus.enable(); bus.send_all(q, dq, kp, kd, tau); bus.poll(); bus.link_faults()

Bring-up, in :meth:`EthercatMotorBus.__init__` (a missing interface or slave, a wrong identity or
layout, a slave refusing a state: a typed error naming the slave and its AL status):

1. ``open`` the network interface; ``config_init`` finds the slaves (INIT → PRE-OP);
2. check their number, identity (when configured) and, once mapped, their process-data sizes;
3. in PRE-OP (the ``config_func`` hook of ``config_map``, so a reconfigured slave gets it again):
   write each slot's CAN id (object 0x2000) and the CAN bit rate (0x2001), set the process-data
   watchdog;
4. ``config_map`` → SAFE-OP. Then :meth:`~EthercatMotorBus.start` (as the cycle begins): exchange
   process data once, request OP, wait for every slave in OP.

Every :meth:`poll` and every send is one process-data exchange (``send_processdata`` +
``receive_processdata``). A working counter short of the expected one is a lost exchange (counted);
after one, the slaves' states are read (at most every ``check_every_s``) and a slave out of OP is
brought back as SOEM's own check does: acknowledge an error, request OP again, recover a lost slave
and reconfigure it. While a slave is out of OP, or reports CAN bus-off or its watchdog, it is in
:meth:`~EthercatMotorBus.link_faults` (the bridge latches damping); its motors' replies stop, so they
also go silent.
"""

from __future__ import annotations

import struct
import time

import numpy as np

from services.hardware import DeviceNotFoundError
from services.hardware.motors import MotorBus
from whleaper.devices import ethercat_pdo as pdo
from whleaper.devices.mit_can import MotorRange
from whleaper.errors import NonFiniteInputError, WhleaperError


class EthercatError(WhleaperError):
    """An EtherCAT slave is missing, is not what the configuration says, or refuses a state."""


# The AL states (ETG.1000.6), as pysoem numbers them.
INIT, PREOP, SAFEOP, OP, ERROR, ACK, NONE = 0x01, 0x02, 0x04, 0x08, 0x10, 0x10, 0x00
_STATE_NAMES = {NONE: "NONE (lost)", INIT: "INIT", PREOP: "PRE-OP", 0x03: "BOOT", SAFEOP: "SAFE-OP", OP: "OP"}


def state_name(state: int) -> str:
    name = _STATE_NAMES.get(state & 0x0F, f"0x{state & 0x0F:02x}")
    return name + ("+ERROR" if state & ERROR else "")


def al_status_text(code: int) -> str:
    try:
        import pysoem
        return f"AL 0x{code:04x} {pysoem.al_status_code_to_string(code)}"
    except ImportError:
        return f"AL 0x{code:04x}"


class EthercatMotorBus(MotorBus):
    def __init__(self, motors: dict[str, tuple[int, MotorRange]], interface: str, slaves: list[list[str]],
                 reply_timeout_s: float = 0.01, *, vendor_id: int = 0, product_code: int = 0,
                 can_bitrate: int = 1_000_000, watchdog_ms: float = 50.0, exchange_timeout_us: int = 1000,
                 state_timeout_s: float = 2.0, check_every_s: float = 0.01, master=None, compiled: bool | None = None):
        """``slaves``: for each slave, in ring order, the joints on its slots 1–5 (at most five;
        every joint of ``motors`` on exactly one). ``vendor_id``/``product_code``: the slaves'
        identity to insist on (0: any). ``master``: a pysoem-compatible master (the tests' fake);
        default a real ``pysoem.Master``. ``compiled``: the process images built and read by the
        compiled module (None: where it is built; False: in Python)."""
        super().__init__(motors, reply_timeout_s)
        self._check_slots(slaves)
        self.interface = interface
        self.slave_joints = [list(s) for s in slaves]
        # (slave, slot) of each row, and the slots' CAN ids per slave
        self._where = {self.joints.index(j): (s, k) for s, joints in enumerate(slaves) for k, j in enumerate(joints)}
        self._slot_ids = [[self.motors[j][0] for j in joints] + [0] * (pdo.MOTORS_PER_SLAVE - len(joints))
                          for joints in slaves]
        self.vendor_id, self.product_code = vendor_id, product_code
        self.can_bitrate, self.watchdog_ms = can_bitrate, watchdog_ms
        self.exchange_timeout_us = exchange_timeout_us
        self.check_every_s = check_every_s
        n = len(slaves)
        self._frames: list[list[bytes | None]] = [[None] * pdo.MOTORS_PER_SLAVE for _ in range(n)]
        self._mask = [0] * n
        self._sequence = 0
        self._counts: list[tuple[int, ...] | None] = [None] * n  # reply counters last seen per slave
        self._replies: list[bytes] = []
        self.slave_status = [0] * n  # the status byte of each slave's last inputs
        self.slave_state = [NONE] * n  # as last read
        self.exchanges = 0
        self.lost_exchanges = 0
        self.recoveries = 0
        self._lost = False  # the last exchange was lost: check the states when they come back
        self._last_check = -np.inf
        self.state_timeout_s = state_timeout_s
        self._started = False
        #: the process images built and read by the compiled module (mit_codec.hpp ``PdoImages``)
        #: where it is built and ``compiled`` is not False: a tick's commands and replies without a
        #: Python object a frame; the special frames (motor mode) and the rest go the Python way
        self._images = None
        if compiled is False:
            self._codec = None
        elif self._codec is not None:
            from whleaper.control.native import compiled_class  # here: a driver's import stays light
            self._images = compiled_class("PdoImages")(
                self._codec, [[self.joints.index(j) for j in joints] for joints in slaves], self._row_lut)
        elif compiled:
            raise RuntimeError("the compiled codec: not built")
        self._block = None  # the tick's command frames (compiled path), until the exchange carries them
        self._decoded = 0 if self._images is not None else None
        self.master = master if master is not None else _pysoem_master()
        try:
            self._bring_up()
        except BaseException:
            self.master.close()
            raise

    def _check_slots(self, slaves) -> None:
        placed = [j for s in slaves for j in s]
        if any(len(s) > pdo.MOTORS_PER_SLAVE for s in slaves):
            raise EthercatError(f"a slave holds at most {pdo.MOTORS_PER_SLAVE} motors: {slaves}")
        if sorted(placed) != sorted(self.joints) or len(set(placed)) != len(placed):
            raise EthercatError(f"ethercat slaves {slaves}: every joint of {self.joints} on exactly one slot")

    # --- bring-up -----------------------------------------------------------------------------

    def _bring_up(self) -> None:
        m = self.master
        try:
            m.open(self.interface)
        except (ConnectionError, OSError) as exc:
            raise DeviceNotFoundError(f"EtherCAT interface {self.interface!r}: {exc}") from None
        found = m.config_init()
        if found <= 0:
            raise DeviceNotFoundError(f"EtherCAT on {self.interface!r}: no slave answers")
        if found != len(self.slave_joints):
            raise EthercatError(f"EtherCAT on {self.interface!r}: {found} slave(s), the configuration has "
                                f"{len(self.slave_joints)} ({self._describe()})")
        for pos, slave in enumerate(m.slaves):
            if (self.vendor_id and slave.man != self.vendor_id) or (self.product_code and slave.id != self.product_code):
                raise EthercatError(f"EtherCAT slave {pos + 1} ({slave.name!r}) is vendor 0x{slave.man:08x} product "
                                    f"0x{slave.id:08x}; expected 0x{self.vendor_id:08x} 0x{self.product_code:08x}")
            slave.config_func = self._configure_slave
        m.config_map()
        for pos, slave in enumerate(m.slaves):
            n_out, n_in = len(slave.output), len(slave.input)
            if (n_out, n_in) != (pdo.OUTPUT_BYTES, pdo.INPUT_BYTES):
                raise EthercatError(f"EtherCAT slave {pos + 1} ({slave.name!r}) maps {n_out} output and {n_in} input "
                                    f"bytes; the layout (docs/ethercat.md) has {pdo.OUTPUT_BYTES} and {pdo.INPUT_BYTES}")
        m.state_check(SAFEOP, 50_000)
        self._require(SAFEOP, "SAFE-OP")
        self.slave_state = [s.state for s in m.slaves]

    def start(self) -> None:
        """SAFE-OP → OP, as the cycle begins: in OP each slave's process-data watchdog runs, so the
        exchanges must follow without a gap (the bridge calls this as its loop starts; the first
        exchange does it otherwise). A slave that does not get there: :class:`EthercatError`."""
        if self._started:
            return
        m = self.master
        self._write_outputs()
        m.state = OP
        m.send_processdata()
        m.receive_processdata(self.exchange_timeout_us)
        m.write_state()
        deadline = time.monotonic() + self.state_timeout_s
        while time.monotonic() < deadline:
            m.send_processdata()
            m.receive_processdata(self.exchange_timeout_us)
            if m.state_check(OP, 5_000) == OP:
                break
        self._require(OP, "OP")
        self.slave_state = [s.state for s in m.slaves]
        self._started = True
        self._exchange()  # the first inputs in OP: each slave's status, its reply counters' baseline

    def _configure_slave(self, pos: int) -> None:
        """PRE-OP → SAFE-OP (pysoem's ``config_func``): the slots' CAN ids, bit rate, watchdog."""
        slave = self.master.slaves[pos]
        for k, can_id in enumerate(self._slot_ids[pos]):
            slave.sdo_write(pdo.OBJ_CAN_IDS, k + 1, struct.pack("<H", can_id))
        slave.sdo_write(pdo.OBJ_CAN_BITRATE, 0, struct.pack("<I", self.can_bitrate))
        slave.set_watchdog("processdata", self.watchdog_ms)

    def _require(self, wanted: int, name: str) -> None:
        """Every slave in ``wanted`` (each one checked: the lowest state drops the error bit)."""
        self.master.read_state()
        if all(s.state == wanted for s in self.master.slaves):
            return
        bad = [f"slave {pos + 1} ({s.name!r}, {', '.join(self.slave_joints[pos])}) in {state_name(s.state)}, "
               f"{al_status_text(s.al_status)}" for pos, s in enumerate(self.master.slaves) if s.state != wanted]
        raise EthercatError(f"EtherCAT: not every slave reached {name}: " + "; ".join(bad or ["(no detail)"]))

    def _describe(self) -> str:
        return "; ".join(f"slave {i + 1}: {', '.join(j)}" for i, j in enumerate(self.slave_joints))

    # --- the cycle ----------------------------------------------------------------------------

    def _transmit(self, row: int, data: bytes) -> bool:
        s, k = self._where[row]
        self._frames[s][k] = data
        self._mask[s] |= 1 << k
        return True

    def _encode_transmit(self, q, dq, kp, kd, tau) -> tuple[int, int]:
        if self._images is None:
            return super()._encode_transmit(q, dq, kp, kd, tau)
        block = self._codec.encode_commands(q, dq, kp, kd, tau, self._all_rows, self._id_array, 8)
        if block is None:
            raise NonFiniteInputError("CAN commands: a value is not finite")
        self._block = block
        n = len(self.joints)
        return n, n

    def _write_outputs(self) -> None:
        block, self._block = self._block, None
        carries = block is not None or any(self._mask)
        if carries:
            self._sequence = (self._sequence + 1) & 0xFFFF
        if self._images is not None and not any(self._mask):  # a tick's commands, or none
            for slave, image in zip(self.master.slaves, self._images.outputs(block, self._sequence)):
                slave.output = image
            return
        for slave, frames, mask in zip(self.master.slaves, self._frames, self._mask):
            slave.output = pdo.pack_outputs(self._sequence, mask, frames)

    def _exchange(self) -> None:
        """One process-data exchange: the queued frames out, every slave's inputs in."""
        if not self._started:
            self.start()
        m = self.master
        self._write_outputs()
        m.send_processdata()
        wkc = m.receive_processdata(self.exchange_timeout_us)
        self.exchanges += 1
        if any(self._mask):
            for s in range(len(self._mask)):
                self._mask[s] = 0
                self._frames[s] = [None] * pdo.MOTORS_PER_SLAVE
        if wkc < m.expected_wkc:
            self.lost_exchanges += 1
            self._lost = True
            self._check_states()
            return
        if self._lost or any(st != OP for st in self.slave_state):
            self._check_states()
        self._lost = False
        if self._images is not None:
            decoded, bad, statuses = self._images.inputs(
                [bytes(slave.input) for slave in m.slaves], self.position, self.velocity, self.torque, self.temperature,
                self.faults, self.replies, self.last_reply_t, self._unanswered_since)
            self._decoded += decoded
            self.bad_replies += bad
            for s, status in enumerate(statuses):
                if status is not None:
                    self.slave_status[s] = status
            return
        for s, slave in enumerate(m.slaves):
            try:
                inputs = pdo.unpack_inputs(bytes(slave.input))
            except WhleaperError:
                self.bad_replies += 1
                continue
            self.slave_status[s] = inputs.status
            before = self._counts[s]
            self._counts[s] = inputs.reply_counts
            if before is None:
                continue  # the first inputs: the counters' baseline, not new replies
            for k, (old, new) in enumerate(zip(before, inputs.reply_counts)):
                if new != old:
                    self._replies.append(inputs.replies[k])

    def _check_states(self) -> None:
        """SOEM's slave check: read the states; bring a slave out of OP back (rate-limited)."""
        now = time.monotonic()
        if now - self._last_check < self.check_every_s:
            return
        self._last_check = now
        m = self.master
        m.read_state()
        for pos, slave in enumerate(m.slaves):
            state = slave.state
            self.slave_state[pos] = state
            if state == OP:
                continue
            if state == SAFEOP | ERROR:
                slave.state = SAFEOP | ACK
                slave.write_state()
            elif state == SAFEOP:
                slave.state = OP
                slave.write_state()
            elif state == NONE:
                if slave.recover() > 0:
                    self.recoveries += 1
            elif slave.reconfig() > 0:  # back in INIT/PRE-OP (power-cycled): configure it again
                self.recoveries += 1
            self._counts[pos] = None  # its counters restart: a new baseline
            if self._images is not None:
                self._images.reset(pos)

    receive_before_send = False  # the commands' own exchange brings the replies: no extra one before it

    def _flush(self) -> None:
        self._exchange()

    def _receive(self) -> list[bytes]:
        self._exchange()
        return self._collected()

    def _collected(self) -> list[bytes]:
        out, self._replies = self._replies, []
        return out

    def link_faults(self) -> dict[str, str]:
        out = {}
        for s, (state, status) in enumerate(zip(self.slave_state, self.slave_status)):
            who = f"EtherCAT slave {s + 1} ({', '.join(self.slave_joints[s])})"
            if state != OP:
                out[f"ethercat:{s + 1}"] = f"{who} in {state_name(state)}"
            elif status & (pdo.STATUS_CAN_BUS_OFF | pdo.STATUS_WATCHDOG) or not status & pdo.STATUS_CAN_RUNNING:
                out[f"ethercat:{s + 1}"] = f"{who}: {', '.join(pdo.status_names(status))}"
        return out

    @property
    def counters(self) -> dict:
        return {"exchanges": self.exchanges, "lost_exchanges": self.lost_exchanges, "recoveries": self.recoveries,
                "slave_states": [state_name(s) for s in self.slave_state]}

    def close(self) -> None:
        """Back to INIT (the microcontrollers stop forwarding), then the interface closed."""
        m = self.master
        try:
            m.state = INIT
            m.write_state()
        finally:
            m.close()


def _pysoem_master():
    try:
        import pysoem
    except ImportError as exc:  # the wheel is a dependency; a broken install says so
        raise DeviceNotFoundError(f"EtherCAT needs pysoem: {exc}") from None
    return pysoem.Master()


__all__ = ["EthercatMotorBus", "EthercatError", "state_name"]
