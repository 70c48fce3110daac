"""The simulated robot: the pybullet world with the motors' impedance law and the IMU's noise,
used by the simulator service and by training, and an in-process loop of controller and world
for tests and evaluation."""

from whleaper.sim.world import ImuNoise, Sensors, SimWorld

__all__ = ["ImuNoise", "Sensors", "SimWorld"]
