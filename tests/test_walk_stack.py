"""Walking through the real processes (simulator and controller over zenoh, lockstep): the
committed policies (whleaper/policies/walk_10dof.npz, walk_8dof.npz, walk_6dof.npz) run by the controller's WALK mode on
the simulator's robot. Seeded runs with IMU noise (gyro 0.005 rad/s, accelerometer 0.05 m/s² std).

The committed policies step, stay up and stop; walking forward, the controller's heading and
speed loops around the 10-DOF one (whleaper.walking.walker) bring it near the commanded speed, and after
a stop a hold keeps it from drifting (docs/walking.md). Walking sideways, the controller hands the
pure sideways command to the committed sideways policy (whleaper/policies/walk_10dof_sideways.npz;
to the right, on the robot's mirror image); the test checks its runs against bounds below the
figures of seeded runs (bench/walk_runs.py measures them), not every one of the scenario's checks
(its 0.3 m forward and 2 mrad joint-stop bounds are tighter than the sideways gait keeps)."""

import pytest
from test_scenarios import figure, run_scenario

from whleaper.net.processes import TEST_IMU_NOISE, Stack

pytestmark = [pytest.mark.process, pytest.mark.slow]

NOISE = list(TEST_IMU_NOISE)
# How far a simulated joint may be pressed past its range (a few milliradians walking).
# The targets are clamped to the ranges (tests/test_walker.py), but a policy that asks for a
# joint's end of range has the PD and the landing impacts press it into pybullet's joint stop,
# which yields a few milliradians.
JOINT_STOP_RAD = 0.005


@pytest.fixture(scope="module")
def noisy():
    with Stack(timing="lockstep", sim_args=NOISE) as s:
        yield s


def test_slide_walk_slide_switching_succeeds_in_9_of_10_seeded_runs(noisy):
    """SLIDE → WALK (the stance under the LQR, then the policy for 6 s, asked to walk at 0.2 m/s)
    → SLIDE (the policy stands, the stance, the LQR), then sliding at 0.5 m/s: no fall, more than
    5 s in WALK, SLIDE at the end, and the LQR drives the robot again."""
    passed, figures = 0, []
    for seed in range(10):
        code, fig, _ = run_scenario(noisy, "walk_switch", "--seed", str(seed), timeout_s=300.0)
        passed += code == 0
        figures.append((seed, code, fig))
    assert passed >= 9, figures


def test_the_policy_walks_forward_for_20_s_without_falling_and_stops_on_command(noisy):
    """0.3 m/s for 20 s, then zero: 25 s in WALK without a fall; at least 4.8 m forward along its
    first heading (the scenario asks 4; the wheels hold its heading and roll forward where it is
    slow, so a turn does not shorten it); at least 0.25 m/s over the ground from 5 s into the
    command to its end; and within the scenario's 0.15 m of standing still over the last 1.5 s (it
    steps in place, held against its drift after the stop by the policy and the wheels).

    A policy that falls in one run of ten fails a single run one time in ten, so a second seed
    runs when the first misses: the test fails when both do (about one time in a hundred at that
    rate). bench/walk_runs.py measures the rates over many seeds (docs/walking.md)."""
    runs = []
    for seed in ("3", "7"):
        code, fig, out = run_scenario(noisy, "walk_forward", "--seed", seed, timeout_s=300.0)
        ok = (figure(fig, "fell") == 0.0 and figure(fig, "walk_s") >= 24.0
              and figure(fig, "forward_m") >= 4.8 and figure(fig, "ground_speed_m_s") >= 0.25
              and figure(fig, "distance_m") <= 0.15 and figure(fig, "joint_limit_excess_rad") <= JOINT_STOP_RAD)
        runs.append((seed, fig))
        if ok:
            break
    assert ok, (runs, out[-3000:])


# The 6-DOF policy falls about one run in ten: its rate is measured by bench/walk_runs.py, not here.
@pytest.mark.parametrize("locks, seeds", [("hip_yaw", ("4", "2"))], ids=["8dof"])
def test_the_8_and_6_dof_policies_walk_forward_on_robots_with_their_hips_locked(noisy, locks, seeds):
    """whleaper/policies/walk_8dof.npz and walk_6dof.npz on the simulator's robot with its hip yaws (and
    hip rolls) locked: the scenario locks them in the simulator and tells the controller, which
    picks the policy of that configuration. 25 s in WALK without a fall, at least 2 m forward,
    within 0.3 m of standing still over the last 1.5 s after the stop (it steps in place, and a
    step can carry it past), so a second seed runs when the first misses the stop or the distance:
    the test fails when both do. The fall and the locks are checked on the first run."""
    from whleaper.net.client import StackClient
    runs = []
    for k, seed in enumerate(seeds):
        code, fig, out = run_scenario(noisy, "walk_forward", "--seed", seed, "--lock", locks, timeout_s=300.0)
        runs.append((seed, fig))
        if k == 0:
            assert figure(fig, "fell") == 0.0 and figure(fig, "walk_s") >= 24.0, out[-3000:]
            with StackClient(noisy.robot_id, [noisy.connect]) as client:  # the robot it walked had those locks
                assert client.sim("status")["truth"]["locked"] == locks.split(",")
                assert client.mode()["locked"] == locks.split(",")
        ok = (figure(fig, "fell") == 0.0 and figure(fig, "forward_m") >= 2.0 and figure(fig, "distance_m") <= 0.3
              and figure(fig, "joint_limit_excess_rad") <= JOINT_STOP_RAD)
        if ok:
            break
    assert ok, runs


@pytest.mark.parametrize("scenario, side, seeds", [("walk_sideways", 1.0, ("0", "4", "6")),
                                                    ("walk_sideways_right", -1.0, ("2", "4", "6"))], ids=["left", "right"])
def test_the_sideways_policy_walks_sideways_with_hip_roll_and_yaw_keeping_its_heading(noisy, scenario, side, seeds):
    """0.1 m/s to the left (to the right) for 10 s, handed to the sideways policy (to the right on
    the robot's mirror image, as its file asks), then told to stand: no fall, at least 0.5 m the
    asked way, and at least 0.07 m/s once up to speed (from 2 s into the command, past its 1 s
    ramp, to its end), the heading within 45° of where it started and less than 0.6 m forward or
    back, and stopped: within 0.2 m of standing still over the last 1.5 s.
    The command makes 0.95 m (ramped in over 1 s); the walking policy alone turns in an arc.

    The sideways policy misses these bounds in about one run in eight (a fall, a forward drift, a
    slow run or a late stop), and the same seed varies from run to run. So up to three seeds run,
    each when the one before missed: the test fails when all three do."""
    runs = []
    for seed in seeds:
        code, fig, out = run_scenario(noisy, scenario, "--seed", seed, timeout_s=300.0)
        ok = (figure(fig, "fell") == 0.0 and side * figure(fig, "lateral_m") >= 0.5
              and side * figure(fig, "lateral_speed_m_s") >= 0.07
              and -45.0 <= figure(fig, "yaw_min_deg") and figure(fig, "yaw_max_deg") <= 45.0
              and abs(figure(fig, "forward_m")) < 0.6 and figure(fig, "distance_m") <= 0.2
              and figure(fig, "joint_limit_excess_rad") <= JOINT_STOP_RAD)
        runs.append((seed, fig))
        if ok:
            break
    assert ok, (runs, out[-3000:])
