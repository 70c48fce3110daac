"""Joint names and order of Whleaper: the one source of truth.

The order of :data:`JOINT_NAMES` (left leg then right leg, each from the base outward: hip roll,
hip yaw, hip pitch, knee, wheel) is the order of every joint array in the library and on the wire.
"""

SIDES: tuple[str, str] = ("left", "right")

#: Joint kinds of one leg, from the base outward.
LEG_JOINT_KINDS: tuple[str, ...] = ("hip_roll", "hip_yaw", "hip_pitch", "knee", "wheel")

#: The four position-controlled joints of a leg (the wheel is torque controlled).
POSE_JOINT_KINDS: tuple[str, ...] = LEG_JOINT_KINDS[:4]

#: All ten actuated joints, in wire order.
JOINT_NAMES: tuple[str, ...] = tuple(f"{side}_{kind}" for side in SIDES for kind in LEG_JOINT_KINDS)

#: The wheel joints, left then right.
WHEEL_JOINT_NAMES: tuple[str, str] = ("left_wheel", "right_wheel")

#: Leg pose joints per side, from the base outward.
LEG_POSE_JOINT_NAMES: dict[str, tuple[str, ...]] = {
    side: tuple(f"{side}_{kind}" for kind in POSE_JOINT_KINDS) for side in SIDES
}

NUM_JOINTS: int = len(JOINT_NAMES)
