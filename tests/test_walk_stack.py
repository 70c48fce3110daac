"""Walking through the real processes (simulator and controller over zenoh, lockstep): the
committed policy (policies/walk_10dof.npz) run by the controller's WALK mode on the simulator's
robot. Seeded runs with IMU noise (gyro 0.005 rad/s, accelerometer 0.05 m/s² std).

Forward and lateral walking (scenarios/walk_forward.toml, walk_sideways.toml) are not tested
here yet: the committed policy balances on its feet but does not step (see the README)."""

import pytest

from services.processes import Stack
from test_scenarios import run_scenario

NOISE = ["--gyro-noise", "0.005", "--accel-noise", "0.05"]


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
