"""Centipede-N and CpCentipede-N: a chain of sphere torsos, two legs on each, as MJCF text.

The body of NerveNet's size-transfer experiment (ICLR 2018, §4.2), written from its description:
``N / 2`` torsos (spheres of radius 0.25, density 100), each 0.5 m further along +x than its parent,
the first (the rear one) on a free joint; from the second on, each joins its parent through a yaw
hinge (±20°) and a pitch hinge (−10…30°) 0.25 m behind its centre, gear 100. Each torso carries a
leg on either side: a thigh capsule 0.28 m along ±y on a yaw hip (±40°) and a foot capsule 0.6 m on
an ankle about ∓x (30…100° down), gear 150. ``3N − 2`` actuated hinges. RK4 at 0.01 s; the task runs
at frame skip 5. Joints default to damping 1 and armature 1, geoms to friction 1.5 (density 25 for
the legs); only the floor collides with the body, and the body never with itself.

The crippled body (``CpCentipede-N``) is the same file without the four motors of the rear torso's
legs: their joints stay, passive, and the file names them in its ``mtnerve_passive_joints`` custom
text so that :class:`mtnerve.morphology.Morphology` observes them as joint nodes without an actuator.

An accelerometer on the rear torso makes MuJoCo compute ``cfrc_ext`` at every step (``mj_step``
skips ``mj_rnePostConstraint`` otherwise, leaving the contact forces the reward penalises at zero);
it adds nothing to the observation.
"""

from __future__ import annotations

from mtnerve.bodies import scene
from mtnerve.morphology import PASSIVE_JOINTS_TEXT  # the custom text that names passive joints

TORSO_RADIUS = 0.25
TORSO_SPACING = 0.5
START_HEIGHT = 0.75
THIGH_LENGTH = 0.28
FOOT_LENGTH = 0.6
LIMB_RADIUS = 0.08
HIP_RANGE = (-40, 40)
ANKLE_RANGE = (30, 100)
BODY_YAW_RANGE = (-20, 20)
BODY_PITCH_RANGE = (-10, 30)
LEG_GEAR = 150
BODY_GEAR = 100


def check_legs(n: int) -> None:
    """Raise ``ValueError`` unless ``n`` is a Centipede leg count: even and at least 4."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 4 or n % 2:
        raise ValueError(
            f"a Centipede has an even number of legs N >= 4 (two per torso, at least two torsos); got N={n!r}"
        )


def torso_names(n: int) -> list[str]:
    """The torso bodies, rear (the root) to front: ``torso_0 … torso_{N/2 - 1}``."""
    check_legs(n)
    return [f"torso_{k}" for k in range(n // 2)]


def leg_joints(k: int) -> list[str]:
    """The four joints of torso ``k``'s two legs, in tree order."""
    return [f"{side}_{part}_{k}" for side in ("right", "left") for part in ("hip", "ankle")]


def joint_names(n: int) -> list[str]:
    """Every hinge in MuJoCo's depth-first order (torso 0's legs, then torso 1's yaw, pitch, legs, …):
    ``3N − 2`` names; the actuators of a whole body follow the same order."""
    names: list[str] = []
    for k in range(len(torso_names(n))):
        if k > 0:
            names += [f"body_yaw_{k}", f"body_pitch_{k}"]
        names += leg_joints(k)
    return names


def _leg(k: int, side: str, indent: str) -> str:
    # +y is the body's left when it walks along +x; the ankle's axis points so that positive angles
    # swing the foot down on either side.
    s = 1 if side == "left" else -1
    return (
        f'{indent}<body name="{side}_thigh_{k}" pos="0 {s * THIGH_LENGTH} 0">\n'
        f'{indent}  <joint name="{side}_hip_{k}" type="hinge" axis="0 0 1" range="{HIP_RANGE[0]} {HIP_RANGE[1]}"/>\n'
        f'{indent}  <geom name="{side}_thigh_{k}" type="capsule" fromto="0 0 0 0 {s * THIGH_LENGTH} 0" size="{LIMB_RADIUS}" rgba=".1 .5 .3 1"/>\n'
        f'{indent}  <body name="{side}_foot_{k}" pos="0 {s * THIGH_LENGTH} 0">\n'
        f'{indent}    <joint name="{side}_ankle_{k}" type="hinge" axis="{-s} 0 0" range="{ANKLE_RANGE[0]} {ANKLE_RANGE[1]}"/>\n'
        f'{indent}    <geom name="{side}_foot_{k}" type="capsule" fromto="0 0 0 0 {s * FOOT_LENGTH} 0" size="{LIMB_RADIUS}" rgba=".1 .5 .3 1"/>\n'
        f"{indent}  </body>\n"
        f"{indent}</body>\n"
    )


def _torso(k: int, torsos: int, indent: str) -> str:
    lines = [
        f'{indent}<body name="torso_{k}" pos="{0 if k == 0 else TORSO_SPACING} 0 {START_HEIGHT if k == 0 else 0}">\n'
    ]
    inner = indent + "  "
    if k == 0:
        # The free root carries no damping or armature (the defaults are for the hinges).
        lines.append(f'{inner}<joint name="root" type="free" limited="false" damping="0" armature="0"/>\n')
        lines.append(f'{inner}<site name="imu" size="0.02"/>\n')
        lines.append(f"{inner}{scene.SPOT}\n")  # the light that follows the body (a render's look alone)
    else:
        hinge = f'type="hinge" pos="{-TORSO_RADIUS} 0 0"'
        lines.append(
            f'{inner}<joint name="body_yaw_{k}" {hinge} axis="0 0 1" range="{BODY_YAW_RANGE[0]} {BODY_YAW_RANGE[1]}"/>\n'
        )
        lines.append(
            f'{inner}<joint name="body_pitch_{k}" {hinge} axis="0 1 0" range="{BODY_PITCH_RANGE[0]} {BODY_PITCH_RANGE[1]}"/>\n'
        )
    lines.append(f'{inner}<geom name="torso_{k}" type="sphere" size="{TORSO_RADIUS}" density="100"/>\n')
    lines += [_leg(k, "right", inner), _leg(k, "left", inner)]
    if k + 1 < torsos:
        lines.append(_torso(k + 1, torsos, inner))
    lines.append(f"{indent}</body>\n")
    return "".join(lines)


def centipede_xml(n: int, crippled: bool = False) -> str:
    """The MJCF text of Centipede-``n`` (or CpCentipede-``n``: the rear torso's legs unpowered)."""
    torsos = len(torso_names(n))
    name = f"{'Cp' if crippled else ''}Centipede-{n}"
    passive = leg_joints(0) if crippled else []
    motors = "".join(
        f'    <motor joint="{j}" gear="{BODY_GEAR if j.startswith("body_") else LEG_GEAR}"/>\n'
        for j in joint_names(n)
        if j not in passive
    )
    custom = (
        f'  <custom>\n    <text name="{PASSIVE_JOINTS_TEXT}" data="{" ".join(passive)}"/>\n  </custom>\n'
        if passive
        else ""
    )
    return (
        f'<mujoco model="{name}">\n'
        '  <compiler angle="degree" inertiafromgeom="true"/>\n'
        '  <option integrator="RK4" timestep="0.01"/>\n'
        f"{scene.VISUAL_AND_ASSETS}"  # the look of the scene (visual alone)
        "  <default>\n"
        '    <joint damping="1" armature="1" limited="true"/>\n'
        '    <geom conaffinity="0" condim="3" density="25" friction="1.5 0.1 0.1" margin="0.01" rgba="0.8 0.6 0.4 1"/>\n'
        '    <motor ctrllimited="true" ctrlrange="-1 1"/>\n'
        "  </default>\n"
        "  <worldbody>\n"
        f"    {scene.SUN}\n"
        f'    <geom name="floor" type="plane" size="100 100 1" conaffinity="1" {scene.FLOOR_MATERIAL}/>\n'
        + _torso(0, torsos, "    ")
        + "  </worldbody>\n"
        "  <actuator>\n" + motors + "  </actuator>\n"
        '  <sensor>\n    <accelerometer name="imu" site="imu"/>\n  </sensor>\n' + custom + "</mujoco>\n"
    )
