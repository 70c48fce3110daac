"""A PI controller with its output clipped and the integral kept from winding up, the one used by
the walker's speed, heading and position loops and by the braked wheels' holds."""

from __future__ import annotations


class PI:
    """``base + kp e + ki ∫e``, clipped to ``[lo, hi]``.

    Two ways to keep the integral from winding up while the output saturates:

    - ``windup="hold"``: the integral holds while the output saturates the way the error pushes
      it, and integrates again as soon as the error pushes back (the walker's loops, whose output
      is a command with a ``base`` under it);
    - ``windup="clamp"``: the integral is clamped to ``[lo / ki, hi / ki]``, the bounds narrowed
      for a call by its ``lo``/``hi`` (the wheels' holds, whose range shrinks as the wheels near
      their limits).
    """

    def __init__(self, kp: float, ki: float, lo: float, hi: float, windup: str = "hold"):
        if windup not in ("hold", "clamp"):
            raise ValueError(f"windup {windup!r}: expected hold or clamp")
        self.kp, self.ki, self.lo, self.hi = float(kp), float(ki), float(lo), float(hi)
        self.windup = windup
        self.integral = 0.0

    def reset(self) -> None:
        self.integral = 0.0

    def __call__(self, error: float, dt: float, base: float = 0.0, lo: float | None = None,
                 hi: float | None = None) -> float:
        """The output for ``error`` over ``dt`` [s]; ``lo``/``hi`` narrow the bounds for this call."""
        lo = self.lo if lo is None else max(self.lo, lo)
        hi = self.hi if hi is None else min(self.hi, hi)
        if self.windup == "clamp":
            if self.ki > 0.0:
                self.integral = min(hi / self.ki, max(lo / self.ki, self.integral + error * dt))
            else:
                self.integral = 0.0
            return min(hi, max(lo, base + self.kp * error + self.ki * self.integral))
        integral = self.integral + error * dt
        out = base + self.kp * error + self.ki * integral
        if lo < out < hi or out * error < 0.0:
            self.integral = integral
        return float(min(hi, max(lo, base + self.kp * error + self.ki * self.integral)))


__all__ = ["PI"]
