"""Trains the walking policy with PPO (stable-baselines3, PyTorch on the CPU), resumable, and
exports it for the controller.

    python -m training.train_walk --steps 3e6 --envs 2            # from scratch
    python -m training.train_walk --steps 2e6 --resume            # on from the last checkpoint
    python -m training.train_walk --export-only                   # checkpoint → policy .npz

A run lives in ``--run-dir`` (default ``training/runs/walk_<config>``): ``model.zip`` and
``vecnormalize.pkl`` (the checkpoint, saved every ``--save-every`` steps and at the end),
``progress.csv`` (per update: steps, mean episode reward and length, wall time) and
``reward_curve.png``. The policy goes to ``whleaper/policies/walk_<config>.npz`` (numpy only, see
:class:`whleaper.walking.policy.MlpPolicy`). ``--lock hip_roll --lock hip_yaw`` trains the 6-DOF robot,
``--lock hip_yaw`` the 8-DOF one: one policy per configuration.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple

from whleaper.resources import POLICIES_DIR

ROOT = Path(__file__).resolve().parents[1]
POLICIES = POLICIES_DIR
DEFAULT_LR = 3e-4  # Adam's step size where no stage and no --learning-rate says otherwise
_STEP = {"gait": 1.0, "air_time": 1.0, "foot_slip": -5.0, "swing_height": 2.0}
_GAIT = {**_STEP, "gait": 2.0, "air_time": 2.0, "swing_height": 4.0}


class Stage(NamedTuple):
    """A curriculum stage: from ``start`` environment steps, reward ``weights`` over
    training.walk_env.WEIGHTS, the reference gait's swing ``lift`` [m] and whether it ``stride``s
    with the command; ``log_std``: the actions' log standard deviation reset to this when training
    enters the stage (more exploration for a new task); ``ent_coef``: PPO's entropy bonus from
    the stage on; ``learning_rate``: Adam's step size from the stage on (smaller to fine-tune)."""

    start: int
    weights: dict
    lift: float
    stride: bool
    log_std: float | None = None
    ent_coef: float | None = None
    learning_rate: float | None = None


#: The curriculum. First balance and track the command (a robot that cannot stand yet falls when
#: made to step); then step: the gait and air-time rewards up, the swing foot rewarded for
#: following its clearance profile (a dense signal: a little lift earns a little), and a foot
#: that rolls or slides on the ground penalised (a balancing policy shuffles itself along on its
#: braked wheels, feet down). The stepping rewards alone stop the shuffle but need not lift a
#: foot, so then the actions become residuals about a reference gait that steps in place
#: (:func:`whleaper.walking.policy.reference_offsets`), its lift raised in steps so that the
#: balancing policy is never far from what it can recover, with the gait rewards doubled and an
#: exploration kick: without an entropy bonus PPO's action spread collapses, so the stage resets
#: it to e^-2.3 = 0.1 and keeps a small entropy bonus. Then the reference also strides (the feet
#: placed ahead and behind by the commanded speed). The last stage weighs command tracking more
#: (the stepping policy walks slower than commanded), with smaller steps and no entropy bonus.
CURRICULUM = [
    Stage(0, {}, 0.0, False),
    Stage(2_000_000, _STEP, 0.0, False),
    Stage(4_500_000, _GAIT, 0.02, False, log_std=-2.3, ent_coef=0.003),
    Stage(5_500_000, _GAIT, 0.04, False),
    Stage(6_500_000, _GAIT, 0.04, True),
    Stage(9_000_000, {**_GAIT, "track_lin": 4.0}, 0.04, True, ent_coef=0.0, learning_rate=1e-4),
]


def stage_weights(steps: int, overrides: dict) -> tuple[int, dict, float, bool]:
    """(stage index, reward weights, reference lift [m], reference stride) in force at ``steps``."""
    index = max(i for i, stage in enumerate(CURRICULUM) if steps >= stage.start)
    stage = CURRICULUM[index]
    return index, {**stage.weights, **overrides}, stage.lift, stage.stride


def stage_setting(index: int, name: str, default: float) -> float:
    """A PPO setting (``ent_coef``, ``learning_rate``) in force in stage ``index``: the latest
    stage up to it that sets one, else ``default``."""
    return next((getattr(st, name) for st in reversed(CURRICULUM[:index + 1]) if getattr(st, name) is not None), default)


def make_env(rank: int, seed: int, locked, physics_dt: float, weights: dict, lateral_share: float = 0.0,
             lateral_yaw_rad_s: float = 0.0, leg_gains: dict | None = None, wheel_heading_hold: bool = False,
             wheel_speed_hold: bool = False, lateral_speed_m_s: tuple[float, float] | None = None,
             lateral_side: str = "both", lateral_stride_gain: float = 1.0, swing_kernel_m: float | None = None,
             mean_kernel_m_s: float | None = None, gait_period_s: float | None = None):
    """A picklable factory of the ``rank``-th environment (worker processes build their own);
    ``lateral_speed_m_s`` None: the environment's default range."""
    from functools import partial

    from training.walk_env import monitored_env
    extra = {} if lateral_speed_m_s is None else {"lateral_speed_m_s": lateral_speed_m_s}
    if swing_kernel_m is not None:
        extra["swing_kernel_m"] = swing_kernel_m
    if mean_kernel_m_s is not None:
        extra["mean_kernel_m_s"] = mean_kernel_m_s
    if gait_period_s is not None:
        extra["gait_period_s"] = gait_period_s
    return partial(monitored_env, seed + 1000 * rank, tuple(locked), physics_dt, weights, lateral_share=lateral_share,
                   lateral_yaw_rad_s=lateral_yaw_rad_s, leg_gains=leg_gains, wheel_heading_hold=wheel_heading_hold,
                   wheel_speed_hold=wheel_speed_hold, lateral_side=lateral_side,
                   lateral_stride_gain=lateral_stride_gain, **extra)


def export(model, vecnorm, path: Path, meta: dict) -> Path:
    """The deterministic actor (mlp_extractor.policy_net + action_net) and the observation
    normalisation, as a numpy archive."""
    import torch.nn as nn

    from whleaper.walking.policy import MlpPolicy
    layers = [m for m in model.policy.mlp_extractor.policy_net if isinstance(m, nn.Linear)] + [model.policy.action_net]
    weights = [(m.weight.detach().cpu().numpy().astype(float), m.bias.detach().cpu().numpy().astype(float)) for m in layers]
    rms = vecnorm.obs_rms
    policy = MlpPolicy(weights, rms.mean, rms.var, vecnorm.clip_obs, meta)
    path.parent.mkdir(parents=True, exist_ok=True)
    policy.save(path)
    return path


def plot_curve(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if not rows:
        return
    steps = [float(r["steps"]) / 1e6 for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    ax[0].plot(steps, [float(r["ep_reward"]) for r in rows])
    ax[0].set_xlabel("environment steps [M]"), ax[0].set_ylabel("mean episode reward"), ax[0].grid(alpha=0.3)
    ax[1].plot(steps, [float(r["ep_len_s"]) for r in rows])
    ax[1].set_xlabel("environment steps [M]"), ax[1].set_ylabel("mean episode length [s] (limit 20)"), ax[1].grid(alpha=0.3)
    for a in ax:
        for start, *_ in CURRICULUM[1:]:
            a.axvline(start / 1e6, color="0.5", ls="--", lw=1)
    for stage in CURRICULUM[1:]:
        label = f" lift {stage.lift * 100:.0f} cm" if stage.lift else " step"
        ax[0].text(stage.start / 1e6, ax[0].get_ylim()[1], label + (", stride" if stage.stride else ""), va="top",
                   fontsize=7, color="0.35", rotation=90)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=float, default=3e6, help="environment steps to train (this call)")
    p.add_argument("--envs", type=int, default=8, help="environments stepped together (one batch for the network)")
    p.add_argument("--subproc", action="store_true",
                   help="each environment in its own worker process (slower than all in this process, "
                        "where the network's evaluation is batched and no pipe is crossed)")
    p.add_argument("--lock", action="append", default=[], choices=["hip_roll", "hip_yaw"])
    p.add_argument("--physics-dt", type=float, default=0.005)
    p.add_argument("--seed", type=int,
                   help="the environments' and PyTorch's random seed (default 0; on --resume the checkpoint's "
                        "own, which stable-baselines3 restores over the environments' seeds unless one is given)")
    p.add_argument("--run-dir", type=Path)
    p.add_argument("--resume", action="store_true", help="continue from the run's checkpoint")
    p.add_argument("--save-every", type=float, default=2e5)
    p.add_argument("--export-only", action="store_true")
    p.add_argument("--keep-policies", action="store_true",
                   help="also keep each save's policy as RUN/policies/walk_<steps>.npz (to pick the best of a fine-tune)")
    p.add_argument("--policy-out", type=Path)
    p.add_argument("--no-progress-bar", action="store_true")
    p.add_argument("--n-steps", type=int, default=256, help="steps per environment between two updates")
    p.add_argument("--epochs", type=int, default=10, help="passes over each rollout")
    p.add_argument("--batch", type=int, default=512, help="minibatch size")
    p.add_argument("--log-std-init", type=float, default=-1.5, help="initial log standard deviation of the actions")
    p.add_argument("--reset-log-std", type=float, metavar="LOG_STD",
                   help="with --resume: set the actions' log standard deviation (more exploration for a new stage)")
    p.add_argument("--learning-rate", type=float, help="Adam's step size (default the curriculum stage's, else 3e-4; "
                   "also on --resume: a smaller one to fine-tune)")
    p.add_argument("--ent-coef", type=float, help="entropy bonus (PPO's ent_coef; 0 from scratch), also on --resume: "
                   "without one the actions' spread collapses")
    p.add_argument("--lateral-share", type=float, default=0.0, metavar="P",
                   help="share of the drawn commands that are pure sideways walking (--lateral-speed, no turning; default 0)")
    p.add_argument("--lateral-speed", metavar="LOW,HIGH",
                   help="the sideways commands' speed range [m/s], either way (default 0.05,0.15)")
    p.add_argument("--lateral-side", choices=["both", "left", "right"], default="both",
                   help="the way the sideways commands go (default both); a policy trained one way walks the other "
                        "on the robot's mirror image (its metadata's mirrored_side)")
    p.add_argument("--lateral-stride-gain", type=float, default=1.0, metavar="G",
                   help="the reference gait's sideways stride scaled by G (in [0.5, 3]; default 1: the stride that "
                        "moves the base at the commanded speed over a standing wheel that does not slip); kept in "
                        "the policy's metadata")
    p.add_argument("--swing-kernel-m", type=float, metavar="M",
                   help="the width of the swing_height reward's kernel [m] (default training.walk_env.SWING_KERNEL_M, "
                        "5 cm; narrower pays a wheel left on the ground less); kept in the policy's metadata")
    p.add_argument("--mean-kernel-m-s", type=float, metavar="M_S",
                   help="the width of the track_mean reward's kernel [m/s] (default training.walk_env.MEAN_KERNEL_M_S, "
                        "0.1; narrower pays the last of the commanded speed more, and costs a creep more); kept in "
                        "the policy's metadata")
    p.add_argument("--gait-period", type=float, metavar="S",
                   help="the gait clock's period [s] (default whleaper.walking.policy.GAIT_PERIOD_S, 0.6; a multiple of 0.04 "
                        "in [0.4, 1]): the phase the policy sees and its reference gait's; kept in the policy's metadata "
                        "(gait_period_s), which the controller runs it with")
    p.add_argument("--lateral-yaw", type=float, default=0.0, metavar="RAD_S",
                   help="the sideways commands also turn, at a yaw rate within ± this (default 0: they do not)")
    p.add_argument("--leg-kp", metavar="ROLL,YAW,PITCH,KNEE",
                   help="the legs' PD stiffness [N m/rad] (default whleaper.walking.policy.WALK_KP: 40,30,40,60); kept in "
                        "the policy's metadata, which the controller runs it with")
    p.add_argument("--leg-kd", metavar="ROLL,YAW,PITCH,KNEE", help="the legs' PD damping [N m s/rad] (default 1,0.8,1,1.5)")
    p.add_argument("--wheel-heading-hold", action="store_true",
                   help="hold the heading with the braked wheels outside the policy (whleaper.walking.policy.WheelHeadingHold), "
                        "in training and, through the policy's metadata, in the controller")
    p.add_argument("--wheel-speed-hold", action="store_true",
                   help="hold the forward speed with the braked wheels too (whleaper.walking.policy.WheelSpeedHold on the leg "
                        "odometry), in training and in the controller")
    p.add_argument("--role", choices=["walk", "sideways"], default="walk",
                   help="what the policy is for (in its metadata): the configuration's walking policy, or its "
                        "sideways policy, which the controller hands pure sideways commands to (train it with "
                        "--lateral-share 1 from the walking policy's checkpoint)")
    p.add_argument("--weight", action="append", default=[], metavar="TERM=VALUE",
                   help="a reward weight other than training.walk_env.WEIGHTS' (repeatable)")
    args = p.parse_args(argv)
    if args.seed is not None and args.seed < 0:
        p.error(f"--seed {args.seed}: a seed is a non-negative integer")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import numpy as np
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize
    torch.set_num_threads(1)

    from whleaper.walking.policy import robot_config
    name = robot_config(args.lock)
    run = args.run_dir or ROOT / "training" / "runs" / f"walk_{name}"
    run.mkdir(parents=True, exist_ok=True)
    policy_out = args.policy_out or POLICIES / f"walk_{name}.npz"
    ckpt, norm_file, progress = run / "model.zip", run / "vecnormalize.pkl", run / "progress.csv"
    weights = {}
    for item in args.weight:
        term, _, value = item.partition("=")
        from training.walk_env import WEIGHTS
        if term not in WEIGHTS:
            p.error(f"--weight {item}: unknown term; terms are {sorted(WEIGHTS)}")
        weights[term] = float(value)
    if not 0.0 <= args.lateral_share <= 1.0:
        p.error(f"--lateral-share {args.lateral_share}: expected a share in [0, 1]")
    lateral_speed = None
    if args.lateral_speed:
        from training.walk_env import check_lateral_speed
        try:
            lateral_speed = check_lateral_speed(args.lateral_speed.split(","))
        except ValueError as exc:
            p.error(f"--lateral-speed {args.lateral_speed}: {exc}")
    from whleaper.walking.policy import PolicyFileError, lateral_stride_gain
    try:
        lateral_stride_gain({"lateral_stride_gain": args.lateral_stride_gain})
    except PolicyFileError as exc:
        p.error(f"--lateral-stride-gain {args.lateral_stride_gain}: {exc}")
    if args.swing_kernel_m is not None:
        from training.walk_env import check_swing_kernel
        try:
            check_swing_kernel(args.swing_kernel_m)
        except ValueError as exc:
            p.error(f"--swing-kernel-m: {exc}")
    if args.mean_kernel_m_s is not None:
        from training.walk_env import check_mean_kernel
        try:
            check_mean_kernel(args.mean_kernel_m_s)
        except ValueError as exc:
            p.error(f"--mean-kernel-m-s: {exc}")
    if args.gait_period is not None:
        from whleaper.walking.policy import gait_period
        try:
            gait_period({"gait_period_s": args.gait_period})
        except PolicyFileError as exc:
            p.error(f"--gait-period: {exc}")
    leg_gains = {}
    for key, text in (("leg_kp", args.leg_kp), ("leg_kd", args.leg_kd)):
        if text:
            try:
                leg_gains[key] = [float(v) for v in text.split(",")]
            except ValueError:
                p.error(f"--{key.replace('_', '-')} {text}: expected four numbers")
    if leg_gains:
        from whleaper.walking.policy import leg_gains as check_leg_gains
        try:
            check_leg_gains(leg_gains)
        except PolicyFileError as exc:
            p.error(str(exc))
    seed = 0 if args.seed is None else args.seed
    fns = [make_env(i, seed, tuple(args.lock), args.physics_dt, weights, args.lateral_share, args.lateral_yaw,
                    leg_gains or None, args.wheel_heading_hold, args.wheel_speed_hold, lateral_speed, args.lateral_side,
                    args.lateral_stride_gain, args.swing_kernel_m, args.mean_kernel_m_s, args.gait_period)
           for i in range(args.envs)]
    overrides = weights
    venv = SubprocVecEnv(fns) if args.subproc else DummyVecEnv(fns)
    if args.resume or args.export_only:
        if not ckpt.is_file():
            print(f"no checkpoint in {run} to resume from", file=sys.stderr)
            return 2
        venv = VecNormalize.load(str(norm_file), venv)
        # PPO.load reseeds PyTorch and every environment (seed + index) with the seed saved in
        # the checkpoint: a --seed given here has to go in that way, or every resumed run of
        # one checkpoint replays the same episodes whatever --seed says.
        model = PPO.load(str(ckpt), env=venv, device="cpu", **({} if args.seed is None else {"seed": args.seed}))
        if args.reset_log_std is not None:
            with torch.no_grad():
                model.policy.log_std.fill_(args.reset_log_std)
    else:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=0.99)
        model = PPO("MlpPolicy", venv, learning_rate=args.learning_rate or DEFAULT_LR, n_steps=args.n_steps, batch_size=args.batch,
                    n_epochs=args.epochs, gamma=0.99,
                    gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, max_grad_norm=1.0, seed=seed, device="cpu",
                    policy_kwargs=dict(net_arch=dict(pi=[128, 128], vf=[128, 128]), log_std_init=args.log_std_init),
                    verbose=0)
        progress.unlink(missing_ok=True)
    meta = {"config": name, "locked": sorted(args.lock), "physics_dt": args.physics_dt, "algorithm": "PPO (stable-baselines3)"}
    if args.lateral_share:
        meta["lateral_share"] = args.lateral_share
    if args.lateral_stride_gain != 1.0:
        meta["lateral_stride_gain"] = args.lateral_stride_gain
    if args.swing_kernel_m is not None:
        meta["swing_kernel_m"] = args.swing_kernel_m
    if args.mean_kernel_m_s is not None:
        meta["mean_kernel_m_s"] = args.mean_kernel_m_s
    if args.gait_period is not None:
        meta["gait_period_s"] = args.gait_period
    if args.lateral_yaw:
        meta["lateral_yaw_rad_s"] = args.lateral_yaw
    if lateral_speed:
        meta["lateral_speed_m_s"] = list(lateral_speed)
    if args.lateral_side != "both":
        meta["lateral_side"] = args.lateral_side
        meta["mirrored_side"] = "right" if args.lateral_side == "left" else "left"
    meta.update(leg_gains)
    if args.wheel_heading_hold:
        meta["wheel_heading_hold"] = True
    if args.wheel_speed_hold:
        meta["wheel_speed_hold"] = True
    if args.role != "walk":
        meta["role"] = args.role
    stage = [-1]

    def apply_stage(entering: bool = True) -> None:
        index, w, lift, stride = stage_weights(model.num_timesteps, overrides)
        if index != stage[0]:
            stage[0] = index
            kick = CURRICULUM[index]
            if entering and kick.log_std is not None and args.reset_log_std is None:
                with torch.no_grad():
                    model.policy.log_std.fill_(kick.log_std)
                print(f"curriculum stage {index}: actions' log std reset to {kick.log_std}", flush=True)
            # the stage's entropy bonus and step size, unless the command line gives them
            model.ent_coef = args.ent_coef if args.ent_coef is not None else stage_setting(index, "ent_coef", 0.0)
            lr = args.learning_rate or stage_setting(index, "learning_rate", DEFAULT_LR)
            model.learning_rate, model.lr_schedule = lr, (lambda _: lr)
            venv.env_method("set_stage", w, lift, stride)
            meta.update(stage=index, weights=w, swing_lift_m=lift, stride=stride)
            print(f"curriculum stage {index} from {model.num_timesteps} steps: weights {w or 'as WEIGHTS'}, "
                  f"reference lift {lift * 100:.0f} cm{', striding' if stride else ''}", flush=True)

    def save() -> None:
        model.save(str(ckpt))
        venv.save(str(norm_file))
        rows = list(csv.DictReader(progress.open())) if progress.is_file() else []
        meta.update(steps=int(model.num_timesteps), ep_reward=float(rows[-1]["ep_reward"]) if rows else None)
        export(model, venv, policy_out, meta)
        if args.keep_policies:
            export(model, venv, run / "policies" / f"walk_{int(model.num_timesteps)}.npz", meta)
        plot_curve(rows, run / "reward_curve.png", f"PPO walking, {name}")

    class Progress(BaseCallback):
        def __init__(self):
            super().__init__()
            self.t0, self.last_save = time.time(), model.num_timesteps
            self.start = model.num_timesteps
            self.new_file = not progress.is_file()

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            buf = self.model.ep_info_buffer
            if not buf:
                return
            rew = float(np.mean([e["r"] for e in buf]))
            length = float(np.mean([e["l"] for e in buf])) * 0.02
            with progress.open("a", newline="") as f:
                w = csv.writer(f)
                if self.new_file:
                    w.writerow(["steps", "ep_reward", "ep_len_s", "wall_s"])
                    self.new_file = False
                w.writerow([self.model.num_timesteps, round(rew, 3), round(length, 3), round(time.time() - self.t0, 1)])
            if args.no_progress_bar:
                print(f"steps {self.model.num_timesteps:>9d}  reward {rew:8.2f}  episode {length:5.1f} s  "
                      f"{(self.model.num_timesteps - self.start) / max(1e-9, time.time() - self.t0):.0f} steps/s (this call)", flush=True)
            apply_stage()
            if self.model.num_timesteps - self.last_save >= args.save_every:
                self.last_save = self.model.num_timesteps
                save()

    apply_stage(entering=False)  # a run resumed inside a stage does not redo its exploration kick
    if not args.export_only:
        print(f"training {name}: {args.steps:.3g} steps, {args.envs} environments "
              f"({'in worker processes' if args.subproc else 'in this process'}), run {run}", flush=True)
        model.learn(total_timesteps=int(args.steps), callback=Progress(), reset_num_timesteps=not args.resume,
                    progress_bar=not args.no_progress_bar)
    save()
    print(json.dumps({"run": str(run), "policy": str(policy_out), **meta}))
    venv.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
