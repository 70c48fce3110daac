"""The loop's processes wait without a core: the Waker blocks (no CPU) until a message lands in one
of its inboxes or the deadline passes, a message from zenoh's thread wakes it at once, and the
running stack's processes stay well under a core each while they wait (docs/design.md §2)."""

import threading
import time

import pytest

from whleaper.net.processes import CpuLatencyHold, CpuMeter, Stack
from whleaper.net.transport import Waker


def test_a_wait_with_nothing_coming_ends_at_its_deadline_and_uses_no_cpu():
    """50 ms without a message: the wait returns False at the deadline (not before), having used
    under 5 ms of this thread's CPU (a spin would use all 50)."""
    waker = Waker()
    waker.inbox(8)
    cpu0, t0 = time.thread_time(), time.perf_counter()
    assert waker.wait(t0 + 0.05) is False
    elapsed, cpu = time.perf_counter() - t0, time.thread_time() - cpu0
    assert 0.05 <= elapsed < 0.5 and cpu < 0.005, (elapsed, cpu)


def test_a_message_from_another_thread_wakes_the_waiting_loop_and_is_taken_in_order():
    """zenoh's thread calls the inbox with each sample: the blocked loop wakes (well before its
    1 s deadline) and takes the samples in order; one arriving while the loop is busy costs no
    wake-up (only a waiting loop is signalled) and is seen by the next wait at once."""
    waker = Waker()
    box = waker.inbox(8)

    def later():
        time.sleep(0.02)
        box("a")
        box("b")
    threading.Thread(target=later).start()
    t0 = time.perf_counter()
    assert waker.wait(t0 + 1.0) is True
    assert time.perf_counter() - t0 < 0.5
    time.sleep(0.01)  # the second sample lands too
    assert [box.try_recv(), box.try_recv(), box.try_recv()] == ["a", "b", None]
    wakeups = waker.wakeups
    box("c")  # nobody waiting: no signal
    assert waker.wakeups == wakeups and waker.wait(time.perf_counter() + 1.0) is True and box.try_recv() == "c"


def test_an_inbox_keeps_the_newest_samples_as_a_ring():
    waker = Waker()
    box = waker.inbox(3)
    for k in range(10):
        box(k)
    assert [box.try_recv() for _ in range(4)] == [7, 8, 9, None]


def test_the_cpu_latency_hold_refuses_a_negative_value_and_says_whether_it_holds():
    with pytest.raises(ValueError):
        CpuLatencyHold(-1)
    hold = CpuLatencyHold(0)
    try:
        assert hold.held in (True, False) and hold.us == 0
    finally:
        hold.close()
    assert not hold.held


@pytest.mark.process
def test_the_stacks_processes_do_not_burn_a_core_while_they_wait():
    """A controller with no robot side waits for states: under 5 % of a core over 2 s. The
    real-time simulator and the controller answering it in DAMP, each over 3 s: well under a core
    (their work, about 0.1–0.3 ms a tick; a yielding spin took 99–100 % each)."""
    with Stack(timing="realtime", simulator=False) as stack:
        meter = CpuMeter(stack.children)
        time.sleep(2.0)
        shares = meter.shares()
        assert shares["controller"] < 0.05, shares
    with Stack(timing="realtime") as stack:
        time.sleep(1.0)
        meter = CpuMeter(stack.children)
        time.sleep(3.0)
        shares = meter.shares()
        assert shares["controller"] < 0.6 and shares["simulator"] < 0.7 and shares["router"] < 0.1, shares
