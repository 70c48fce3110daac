"""Training of the walking policy (PPO, stable-baselines3 on PyTorch's CPU build): the gymnasium
environment over the simulator's robot, the training command, and the export of the policy to the
numpy file the controller runs (:mod:`whleaper.walking.policy`). Needs the ``train`` extra."""
