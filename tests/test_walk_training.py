"""The training command (training/train_walk.py; PyTorch and stable-baselines3: the 'train'
extra): the curriculum, training with its export to the numpy policy file, resuming, and the
curriculum stages' exploration kick."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from walking_helpers import ROOT

from whleaper.walking.policy import OBS_SIZE, SWING_LIFT_M, MlpPolicy


def test_the_curriculum_first_balances_then_steps_then_raises_the_reference_gait_and_overrides_hold():
    from training.train_walk import CURRICULUM, stage_weights
    assert stage_weights(0, {}) == (0, {}, 0.0, False)
    start = CURRICULUM[1][0]
    index, weights, lift, stride = stage_weights(start + 1, {"alive": 2.0})
    assert index == 1 and weights["gait"] > 0 and weights["swing_height"] > 0 and weights["foot_slip"] < 0
    assert (lift, stride) == (0.0, False) and weights["alive"] == 2.0
    assert stage_weights(5, {"alive": 2.0}) == (0, {"alive": 2.0}, 0.0, False)
    lifts = [stage_weights(s, {})[2] for s, *_ in CURRICULUM]
    assert lifts == sorted(lifts) and 0.03 <= lifts[-1] <= SWING_LIFT_M  # the lift only grows, to 3–6 cm
    assert stage_weights(CURRICULUM[-1][0], {})[3]  # the last stage strides
    first_reference = next(st for st in CURRICULUM if st.lift > 0)
    # entering the reference gait re-opens exploration (the spread had collapsed) and keeps it open
    assert first_reference.log_std is not None and math.exp(first_reference.log_std) >= 0.05
    assert first_reference.ent_coef > 0


@pytest.mark.slow
@pytest.mark.process
def test_training_command_trains_exports_a_numpy_policy_equal_to_its_actor_and_resumes(tmp_path):
    run, out = tmp_path / "run", tmp_path / "walk.npz"
    cmd = [sys.executable, "-m", "training.train_walk", "--steps", "1024", "--envs", "1", "--run-dir", str(run),
           "--policy-out", str(out), "--no-progress-bar"]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert first.returncode == 0, first.stderr[-3000:]
    assert (run / "model.zip").is_file() and (run / "vecnormalize.pkl").is_file() and (run / "reward_curve.png").is_file()
    assert json.loads(first.stdout.strip().splitlines()[-1])["steps"] == 1024
    # The exported numpy actor is the trained network: equal to stable-baselines3's deterministic action.
    import pickle

    from stable_baselines3 import PPO
    model = PPO.load(str(run / "model.zip"), device="cpu")
    norm = pickle.loads((run / "vecnormalize.pkl").read_bytes())
    policy = MlpPolicy.load(out)
    rng = np.random.default_rng(4)
    for _ in range(5):
        obs = rng.standard_normal(OBS_SIZE)
        normalized = np.clip((obs - norm.obs_rms.mean) / np.sqrt(norm.obs_rms.var + norm.epsilon), -10, 10)
        action, _ = model.predict(normalized.astype(np.float32), deterministic=True)
        assert np.clip(policy(obs), -1, 1) == pytest.approx(action, abs=1e-5)
    # Resumed as a sideways policy with a stiffer hip roll: its file says so, for the controller.
    again = subprocess.run(cmd + ["--resume", "--reset-log-std", "-2.3", "--role", "sideways", "--lateral-share", "1",
                                  "--leg-kp", "150,30,40,60", "--keep-policies", "--save-every", "1024",
                                  "--lateral-speed", "0.1,0.15", "--lateral-side", "left", "--lateral-stride-gain", "1.6",
                                  "--mean-kernel-m-s", "0.05", "--gait-period", "0.52"],
                           capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert again.returncode == 0, again.stderr[-3000:]
    assert json.loads(again.stdout.strip().splitlines()[-1])["steps"] == 2048  # went on from the checkpoint
    meta = MlpPolicy.load(out).meta
    assert meta["role"] == "sideways" and meta["leg_kp"] == [150.0, 30.0, 40.0, 60.0] and "leg_kd" not in meta
    assert meta["lateral_speed_m_s"] == [0.1, 0.15] and meta["lateral_stride_gain"] == 1.6
    assert meta["mean_kernel_m_s"] == 0.05 and meta["gait_period_s"] == 0.52  # the walker runs its clock at that
    assert meta["lateral_side"] == "left" and meta["mirrored_side"] == "right"  # the controller mirrors it to the right
    assert (run / "policies" / "walk_2048.npz").is_file()
    bad = subprocess.run(cmd + ["--leg-kp", "150,30"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert bad.returncode == 2 and "four positive kp" in bad.stderr
    too_wide = subprocess.run(cmd + ["--lateral-stride-gain", "5"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert too_wide.returncode == 2 and "--lateral-stride-gain 5.0" in too_wide.stderr
    too_fast = subprocess.run(cmd + ["--lateral-speed", "0.1,0.3"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert too_fast.returncode == 2 and "command range" in too_fast.stderr
    too_narrow = subprocess.run(cmd + ["--mean-kernel-m-s", "0.01"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert too_narrow.returncode == 2 and "--mean-kernel-m-s: mean_kernel_m_s 0.01" in too_narrow.stderr
    negative = subprocess.run(cmd + ["--seed", "-1"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert negative.returncode == 2 and "--seed -1: a seed is a non-negative integer" in negative.stderr
    uneven = subprocess.run(cmd + ["--gait-period", "0.5"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert uneven.returncode == 2 and "--gait-period: gait_period_s 0.5" in uneven.stderr  # 12.5 steps a half
    # Exploration reset to a standard deviation of e^-2.3 ≈ 0.10 (from the initial e^-1.5 ≈ 0.22),
    # then one update of 1024 steps: it stays near 0.10.
    std = PPO.load(str(run / "model.zip"), device="cpu").policy.log_std.exp().detach().numpy()
    assert np.all(np.abs(std - math.exp(-2.3)) < 0.02), std
    rows = (run / "progress.csv").read_text().splitlines()
    assert rows[0] == "steps,ep_reward,ep_len_s,wall_s" and int(rows[-1].split(",")[0]) == 2048


@pytest.mark.slow
@pytest.mark.process
def test_a_resumed_training_run_takes_the_seed_it_is_given_not_its_checkpoints(tmp_path):
    """``--resume --seed S``: stable-baselines3's PPO.load reseeds PyTorch and every environment
    with the seed saved in the checkpoint, so without passing the seed on, two fine-tunes of one
    checkpoint with different seeds would train the same episodes to the same weights. Resumed
    from one checkpoint for 1024 steps: seeds 5 and 6 train different actors, seed 5 twice the
    same one, and the checkpoint then holds the seed it was given."""
    import shutil

    from stable_baselines3 import PPO
    base = [sys.executable, "-m", "training.train_walk", "--steps", "1024", "--envs", "2", "--no-progress-bar"]
    start = tmp_path / "start"
    first = subprocess.run(base + ["--run-dir", str(start), "--policy-out", str(tmp_path / "start.npz")],
                           capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert first.returncode == 0, first.stderr[-3000:]
    actors = {}
    for name, seed in (("a", 5), ("b", 6), ("c", 5)):
        shutil.copytree(start, tmp_path / name)
        out = tmp_path / f"{name}.npz"
        run = subprocess.run(base + ["--resume", "--seed", str(seed), "--run-dir", str(tmp_path / name), "--policy-out", str(out)],
                             capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert run.returncode == 0, run.stderr[-3000:]
        actors[name] = np.concatenate([w.ravel() for pair in MlpPolicy.load(out).weights for w in pair])
    assert PPO.load(str(tmp_path / "a" / "model.zip"), device="cpu").seed == 5
    assert np.array_equal(actors["a"], actors["c"])  # the seed decides the run
    assert np.max(np.abs(actors["a"] - actors["b"])) > 1e-4  # and a different one trains differently


@pytest.mark.slow
def test_entering_a_curriculum_stage_resets_exploration_and_sets_the_entropy_bonus_and_step_size(tmp_path, monkeypatch, capsys):
    """A stage with ``log_std`` / ``ent_coef`` (the reference gait's first) kicks PPO's action
    spread back up when training enters it: a run from scratch gets the same kick that
    ``--resume --reset-log-std`` gives by hand."""
    from stable_baselines3 import PPO

    import training.train_walk as tw
    monkeypatch.setattr(tw, "CURRICULUM", [tw.Stage(0, {}, 0.0, False),
                                           tw.Stage(300, tw._GAIT, 0.02, False, log_std=-0.5, ent_coef=0.01,
                                                    learning_rate=1e-4)])
    run = tmp_path / "run"
    assert tw.main(["--steps", "1024", "--envs", "1", "--run-dir", str(run), "--policy-out", str(tmp_path / "p.npz"),
                    "--no-progress-bar"]) == 0
    printed = capsys.readouterr().out
    assert "curriculum stage 1: actions' log std reset to -0.5" in printed
    model = PPO.load(str(run / "model.zip"), device="cpu")
    # from e^-1.5 ≈ 0.22 up to e^-0.5 ≈ 0.61 at 512 steps, then two updates that barely move it
    assert np.all(np.abs(model.policy.log_std.detach().numpy() + 0.5) < 0.05)
    assert model.ent_coef == pytest.approx(0.01) and model.lr_schedule(1.0) == pytest.approx(1e-4)
    assert json.loads(printed.strip().splitlines()[-1])["swing_lift_m"] == 0.02  # the stage's reference
