"""Walking by a trained policy: the policy's observation and action (shared with training), the
exported MLP run with numpy, and the WALK mode's walker with its heading, speed and wheel holds.
No I/O (docs/design.md §3, docs/walking.md)."""

from whleaper.walking.policy import MlpPolicy, PolicyFileError, load_walk_policies, policy_key
from whleaper.walking.walker import Walker, WalkPhase, WalkSettings, walk_settings

__all__ = ["MlpPolicy", "PolicyFileError", "WalkPhase", "WalkSettings", "Walker", "load_walk_policies", "policy_key",
           "walk_settings"]
