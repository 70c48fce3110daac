"""The evaluations between training runs: training/evaluate_walk.py (in the training
environment) and training/evaluate_controller.py (through the controller in one process), on the
committed policies."""

import math

import numpy as np
import pytest

from whleaper.model.robot import load_whleaper
from whleaper.resources import POLICIES_DIR
from whleaper.walking.policy import GAIT_PERIOD_S


@pytest.fixture(scope="module")
def robot():
    return load_whleaper()


def test_the_evaluation_measures_the_heading_change_of_a_commanded_turn():
    """training.evaluate_walk's ``turned_deg``: the committed policy asked to turn left at
    0.5 rad/s for 4 s in its training environment turns left by about what was asked (115°;
    40-160° passes), without falling."""
    from training.evaluate_walk import evaluate
    from whleaper.walking.policy import MlpPolicy
    got = evaluate(MlpPolicy.load(POLICIES_DIR / "walk_10dof.npz"), np.array([0.0, 0.0, 0.5]), seed=0, seconds=4.0)
    assert got["survived_s"] == 4.0 and 40.0 <= got["turned_deg"] <= 160.0, got


def test_the_controller_level_evaluation_walks_the_committed_policy_forward(robot):
    """training/evaluate_controller.py (the check between training runs, through the controller
    in one process): 4 s at 0.3 m/s after 0.5 s stepping in place, the committed policies: no
    fall, the walking policy acting, at least 0.35 m forward (0.3 m/s makes 1.2) and under
    1.5 m, less than 0.3 m sideways."""
    from training.evaluate_controller import evaluate
    from whleaper.walking import load_walk_policies
    run = evaluate(robot, load_walk_policies(None, POLICIES_DIR), (0.3, 0.0, 0.0), seed=0, seconds=4.0, stand_s=0.5)
    assert not run["fell"] and run["policy"] == "walk"
    assert 0.35 <= run["forward_m"] <= 1.5 and abs(run["lateral_m"]) < 0.3, run


@pytest.mark.slow
def test_with_its_wheels_assisting_the_walking_policy_keeps_its_heading_and_walks_farther_forward(robot):
    """In one process (training/evaluate_controller.py), 20 s at 0.3 m/s after 1 s stepping in
    place, seed 5 (ground friction 1.2): with the wheels braked, as the policy was trained, it
    drifts off its heading; with them holding its heading and rolling forward where it is slow
    (``assist``, the default) it keeps it and goes farther. Bounds: under 35° and at least 5 m
    assisting, over 60° braked; no fall either way."""
    from training.evaluate_controller import evaluate
    from whleaper.walking import load_walk_policies
    policies = load_walk_policies(None, POLICIES_DIR)
    runs = {mode: evaluate(robot, policies, (0.3, 0.0, 0.0), seed=5, seconds=20.0, stand_s=1.0, walk_wheels=mode)
            for mode in ("assist", "braked")}
    assert not runs["assist"]["fell"] and not runs["braked"]["fell"], runs
    assert abs(runs["assist"]["turned_deg"]) < 35.0 and runs["assist"]["forward_m"] >= 5.0, runs
    assert abs(runs["braked"]["turned_deg"]) > 60.0, runs


def test_the_controller_level_evaluation_refuses_a_run_count_below_one(capsys):
    """``--seeds 0`` would run nothing and print NaN medians: it exits 2 and says why, before
    loading the robot; a negative first seed likewise."""
    from training.evaluate_controller import main
    for argv, said in ((["--seeds", "0"], "--seeds must be at least 1, got 0"),
                       (["--first-seed", "-1"], "--first-seed must be at least 0, got -1")):
        with pytest.raises(SystemExit) as exited:
            main(argv)
        assert exited.value.code == 2 and said in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("lateral", [0.1, -0.1], ids=["left", "right"])
def test_the_committed_sideways_policy_walks_sideways_either_way_holding_its_heading(robot, lateral):
    """The committed sideways policy (whleaper/policies/walk_10dof_sideways.npz) beside the committed
    walking policy, through the controller in one process (the handover from the walking policy,
    the wheels' heading hold, the lateral command ramped in over 1 s; IMU noise): 10 s at 0.1 m/s
    after 3 s stepping in place: no fall, the sideways policy acting, at least 0.6 m the asked way
    (the command makes 0.95 m with the ramp), the heading within 45° of where the command started,
    and under 0.6 m forward or back (the stack test's bound: the sideways gait creeps, mostly by
    skidding).

    A 10 s walk is chaotic in its floating-point detail (one seed goes differently on another
    host, the same code), so a second seed runs when the first misses: the test fails when both
    do. The policy was trained to the left only; its file asks for the right as the mirror image
    of its left (``mirrored_side``)."""
    from training.evaluate_controller import evaluate
    from whleaper.walking import load_walk_policies
    policies = load_walk_policies(None, POLICIES_DIR)
    assert policies["10dof/sideways"].meta["role"] == "sideways"
    assert policies["10dof/sideways"].meta["mirrored_side"] == "right"
    runs = []
    for seed in (0, 1):
        run = evaluate(robot, policies, (0.0, lateral, 0.0), seed=seed, seconds=10.0)
        runs.append(run)
        # one handover, said by the controller with its time: within a gait period of the command
        # (the next double support once the rate-limited command is sideways)
        handovers = run["handovers_after_s"]
        ok = (not run["fell"] and run["fell_after_s"] is None and run["policy"] == "sideways"
              and len(handovers) == 1 and handovers[0][1] == "sideways" and 0.0 < handovers[0][0] <= GAIT_PERIOD_S
              and math.copysign(1.0, lateral) * run["lateral_m"] >= 0.6
              and abs(run["turned_deg"]) <= 45.0 and abs(run["forward_m"]) < 0.6)
        if ok:
            break
    assert ok, runs
