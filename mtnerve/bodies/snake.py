"""Snake-N: a chain of N one-metre capsules swimming in a viscous fluid, as MJCF text.

The swimmer of NerveNet's size-transfer experiment (ICLR 2018, §4.2), written from its description:
the head (the root) slides in the plane (x and y) and turns about z, all unactuated; each further
segment hangs 1 m behind its parent on a hinge about z (±100°, gear 150): ``N − 1`` actuated hinges.
Swimmer physics: MuJoCo's fluid model at viscosity 0.1 and density 4000, contacts disabled, RK4 at
0.01 s; the task runs at frame skip 4.
"""

from __future__ import annotations

from mtnerve.bodies import scene

SEGMENT_LENGTH = 1.0
SEGMENT_RADIUS = 0.1
HINGE_RANGE = (-100, 100)
GEAR = 150


def check_segments(n: int) -> None:
    """Raise ``ValueError`` unless ``n`` is a Snake segment count: at least 3."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 3:
        raise ValueError(f"a Snake has N >= 3 segments; got N={n!r}")


def joint_names(n: int) -> list[str]:
    """The actuated hinges, head to tail: ``spine_1 … spine_{N-1}``."""
    check_segments(n)
    return [f"spine_{k}" for k in range(1, n)]


def _segment(k: int, n: int, indent: str) -> str:
    inner = indent + "  "
    half = SEGMENT_LENGTH / 2
    if k == 0:  # the head, centred on its root joints
        head = [f'{indent}<body name="head" pos="0 0 0">\n',
                f'{inner}<joint name="slide_x" type="slide" axis="1 0 0"/>\n',
                f'{inner}<joint name="slide_y" type="slide" axis="0 1 0"/>\n',
                f'{inner}<joint name="rot_z" type="hinge" axis="0 0 1"/>\n',
                f"{inner}{scene.SPOT}\n",  # the light that follows the body (a render's look alone)
                f'{inner}<geom name="head" type="capsule" fromto="{half} 0 0 {-half} 0 0" size="{SEGMENT_RADIUS}"/>\n']  # fmt: skip
        body = "".join(head)
    else:  # segment 1 hangs from the head's rear end, each later one from its parent's
        body = (
            f'{indent}<body name="segment_{k}" pos="{-SEGMENT_LENGTH if k > 1 else -half} 0 0">\n'
            f'{inner}<joint name="spine_{k}" type="hinge" axis="0 0 1" limited="true" range="{HINGE_RANGE[0]} {HINGE_RANGE[1]}"/>\n'
            f'{inner}<geom name="segment_{k}" type="capsule" fromto="0 0 0 {-SEGMENT_LENGTH} 0 0" size="{SEGMENT_RADIUS}"/>\n'
        )
    if k + 1 < n:
        body += _segment(k + 1, n, inner)
    return body + f"{indent}</body>\n"


def snake_xml(n: int) -> str:
    """The MJCF text of Snake-``n``."""
    names = joint_names(n)
    motors = "".join(f'    <motor joint="{j}" gear="{GEAR}" ctrllimited="true" ctrlrange="-1 1"/>\n' for j in names)
    return (
        f'<mujoco model="Snake-{n}">\n'
        '  <compiler angle="degree" inertiafromgeom="true"/>\n'
        '  <option integrator="RK4" timestep="0.01" density="4000" viscosity="0.1">\n'
        '    <flag contact="disable"/>\n'
        "  </option>\n"
        f"{scene.VISUAL_AND_ASSETS}"  # the look of the scene (visual alone)
        "  <default>\n"
        '    <joint armature="0.1"/>\n'
        '    <geom density="1000" contype="0" conaffinity="0" rgba="0.8 0.6 0.4 1"/>\n'
        "  </default>\n"
        "  <worldbody>\n"
        f"    {scene.SUN}\n"
        f'    <geom name="floor" type="plane" pos="0 0 -0.1" size="100 100 0.1" {scene.FLOOR_MATERIAL}/>\n'
        + _segment(0, n, "    ")
        + "  </worldbody>\n"
        "  <actuator>\n" + motors + "  </actuator>\n"
        "</mujoco>\n"
    )
