"""The DOF experiment command runs both experiments over the real processes and writes a CSV and
a PNG per experiment; the figures show what a locked joint costs."""

import csv
import subprocess
import sys

import pytest

pytestmark = pytest.mark.process


def _rows(path):
    with open(path) as f:
        return {row["configuration"]: {k: float(v) for k, v in row.items() if k != "configuration"}
                for row in csv.DictReader(f)}


@pytest.mark.slow
def test_dof_experiments_write_their_figures_and_plots(tmp_path):
    out = subprocess.run([sys.executable, "-m", "whleaper.cli", "experiment", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]
    for name in ("twist", "stability"):
        png = tmp_path / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    twist = _rows(tmp_path / "twist_figures.csv")
    assert set(twist) == {"10 DOF", "8 DOF"}
    # 10 DOF makes the ±4° twist on its hips, wheels nearly still; 8 DOF, by wheel differential,
    # reaches less than half of it.
    assert twist["10 DOF"]["yaw_max_deg"] >= 4.0 and twist["10 DOF"]["yaw_min_deg"] <= -4.0
    assert twist["10 DOF"]["wheel_travel_m"] < 0.05
    range_8 = twist["8 DOF"]["yaw_max_deg"] - twist["8 DOF"]["yaw_min_deg"]
    range_10 = twist["10 DOF"]["yaw_max_deg"] - twist["10 DOF"]["yaw_min_deg"]
    assert range_8 < 0.5 * range_10
    stability = _rows(tmp_path / "stability_figures.csv")
    assert set(stability) == {"10 DOF", "8 DOF", "6 DOF"}
    for config, row in stability.items():
        assert row["fell"] == 0.0 and row["max_x_m"] > 3.5, config  # every robot got past the box
        assert 0.0 < row["pitch_rms_deg"] < 10.0 and row["roll_rms_deg"] < 5.0, config
    assert stability["10 DOF"]["obstacle_contacts"] == 0 and stability["6 DOF"]["obstacle_contacts"] == 0
    assert len(list(tmp_path.glob("*dof.csv"))) == 5  # the ground truth of every run


def test_the_walking_variant_needs_a_policy_and_says_which_configurations_it_leaves_out(tmp_path):
    out = subprocess.run([sys.executable, "-m", "whleaper.cli", "experiment", "--only", "stability", "--gait", "walk",
                          "--policy-dir", str(tmp_path), "--out", str(tmp_path / "out")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "needs a walking policy" in out.stderr + out.stdout
    from clients.experiment import walk_stability_runs
    (tmp_path / "walk_10dof.npz").write_bytes(b"")
    runs = walk_stability_runs(tmp_path)  # 10 DOF only; the 8- and 6-DOF walks are left out
    assert set(runs) == {"10 DOF"} and all(e.lock in (None, ()) for e in runs["10 DOF"].entries)


def test_a_run_whose_recording_has_a_gap_is_played_again_and_two_such_runs_fail_saying_so():
    """A client that stalls or loses the ground truth for 10 s (seen once: every check of the
    6-DOF detour judged the robot still on its support) gets its run played again, not judged."""
    from clients.experiment import _play
    from clients.teleop import Played
    from whleaper.analysis.scenario import Run
    good, bad = Run([], [], 0.0), Run([], [], 0.0)
    outcomes = [Played(0, run=bad, gaps=[("truth", 2.3, 10.2)]), Played(0, run=good)]
    calls = []

    def play(client, timeline, client_id, limits):
        calls.append(timeline)
        return outcomes.pop(0)

    class Timeline:
        name = "obstacle detour"

    assert _play(None, Timeline(), None, play=play) is good and len(calls) == 2
    outcomes[:] = [Played(0, run=bad, gaps=[("truth", 2.3, 10.2)])] * 2
    with pytest.raises(RuntimeError, match="every one of 2 recordings had gaps.*no truth for 10.20 s from t=2.30 s"):
        _play(None, Timeline(), None, play=play)
