"""Design of the shipped 7-axis arm ``data/lwr7.urdf`` (run to regenerate it).

    python -m robot_model._lwr7_design      # rewrites data/lwr7.urdf

Kinematics follow the DLR/KUKA LWR: axis 1 vertical (z), 2 pitch (y),
3 roll along the arm (z), 4 pitch, 5 roll, 6 pitch, 7 roll; q = 0 is the arm
straight up and every joint axis passes through the arm's centre line.

Why the arm is longer and carries a tool: Table 1 of the paper (axis 2 of the
second DLR robot) gives m22_max = 10.277 kg m^2 and |g_2|_max = 105.1 N m.
With the arm straight and horizontal both are set by the same masses,

    |g_2|_max / 9.81 = sum_i m_i r_i            = 10.714 kg m
    m22_max          = sum_i (m_i r_i^2 + I_yy,i) = 10.277 kg m^2

(r_i = distance of link i's centre of mass from axis 2), so the mass-weighted
radius m22_max / (sum m_i r_i) is 0.96 m.  The LWR4's 0.40 m + 0.39 m arm
cannot reach that with its own mass spread along it, so this arm has a 0.50 m
upper arm and a 0.50 m forearm (25 % longer) and carries a tool (gripper) at
the flange.  The link masses are an LWR-like distribution times one scale
factor; that factor and the tool mass are the two unknowns of the two linear
equations above, solved exactly below.

Axial (roll) inertias set the other end of Fig. 7: with the arm vertical, axis
1 sees only the links' own axial inertias, which sum to 0.1 kg m^2.  They are
split so that no link body between two collinear roll springs is so light that
its local mode exceeds ~140 Hz (the plant's sub-step depends on it;
the fastest coupled mode is 137 Hz, RobotModel.fastest_joint_mode_rad_per_s).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

GRAVITY_M_PER_S2 = 9.81
M22_MAX_KGM2 = 10.277  # Table 1
G2_MAX_NM = 105.1  # Table 1
M11_VERTICAL_KGM2 = 0.1  # Fig. 7 text

# Joint origins: offset along z of the parent frame (m), axis, limits (rad).
_DEG = np.pi / 180.0
JOINTS = [
    # name, parent, child, z offset from parent frame, axis, limit
    ("a1", "base_link", "link1", 0.11, "0 0 1", 170 * _DEG),
    ("a2", "link1", "link2", 0.20, "0 1 0", 120 * _DEG),
    ("a3", "link2", "link3", 0.20, "0 0 1", 170 * _DEG),
    ("a4", "link3", "link4", 0.30, "0 1 0", 120 * _DEG),  # upper arm a2->a4 = 0.50
    ("a5", "link4", "link5", 0.20, "0 0 1", 170 * _DEG),
    ("a6", "link5", "link6", 0.30, "0 1 0", 120 * _DEG),  # forearm a4->a6 = 0.50
    ("a7", "link6", "link7", 0.06, "0 0 1", 170 * _DEG),
]
FLANGE_Z_M = 0.06  # a7 -> flange
TORQUE_LIMITS_NM = [176.0, 176.0, 100.0, 100.0, 38.0, 38.0, 38.0]
VELOCITY_LIMITS_RAD_PER_S = [1.96, 1.96, 2.36, 2.36, 3.93, 3.93, 3.93]

# Bodies: base mass (kg, before scaling), COM z in own frame (m), segment
# length for the transverse inertia (m), axial inertia I_zz (kg m^2).
BODIES = {
    "link1": (4.0, -0.08, 0.20, 0.025),
    "link2": (4.0, 0.06, 0.20, 0.020),
    "link3": (3.5, 0.10, 0.30, 0.016),
    "link4": (3.0, 0.05, 0.20, 0.011),
    "link5": (2.5, 0.15, 0.30, 0.008),
    "link6": (1.5, 0.02, 0.12, 0.006),
    "link7": (0.8, 0.03, 0.06, 0.003),
}
TOOL_COM_Z_M = 0.06  # beyond the flange
TOOL_LENGTH_M = 0.12
TOOL_IZZ_KGM2 = 0.011  # a gripper, wider than the flange


def _com_distance_from_a2() -> dict[str, float]:
    """Distance of each body's COM from axis 2 along the straight arm (m)."""
    z_frame = {"link2": 0.0}
    order = ["link2", "link3", "link4", "link5", "link6", "link7"]
    offsets = {j[2]: j[3] for j in JOINTS}
    for parent, child in zip(order[:-1], order[1:]):
        z_frame[child] = z_frame[parent] + offsets[child]
    r = {name: z_frame[name] + BODIES[name][1] for name in order}
    r["tool"] = z_frame["link7"] + FLANGE_Z_M + TOOL_COM_Z_M
    return r


def _transverse(mass: float, length: float, izz: float) -> float:
    # Solid-cylinder relation I_xx = I_zz / 2 + m L^2 / 12.
    return izz / 2.0 + mass * length**2 / 12.0


def solve_mass_scale_and_tool() -> tuple[float, float]:
    """Solve the two Table 1 equations for (link mass scale, tool mass kg)."""
    r = _com_distance_from_a2()
    arm = [n for n in r if n != "tool"]
    a_mr = sum(BODIES[n][0] * r[n] for n in arm)
    a_m22 = sum(BODIES[n][0] * (r[n] ** 2 + BODIES[n][2] ** 2 / 12.0) for n in arm)
    fixed_m22 = sum(BODIES[n][3] / 2.0 for n in arm) + TOOL_IZZ_KGM2 / 2.0
    t_mr = r["tool"]
    t_m22 = r["tool"] ** 2 + TOOL_LENGTH_M**2 / 12.0
    lhs = np.array([[a_mr, t_mr], [a_m22, t_m22]])
    rhs = np.array([G2_MAX_NM / GRAVITY_M_PER_S2, M22_MAX_KGM2 - fixed_m22])
    scale, tool_mass = np.linalg.solve(lhs, rhs)
    return float(scale), float(tool_mass)


def _inertial(mass: float, com_z: float, length: float, izz: float) -> str:
    ixx = _transverse(mass, length, izz)
    return (
        f'    <inertial>\n      <origin xyz="0 0 {com_z:.6f}" rpy="0 0 0"/>\n'
        f'      <mass value="{mass:.6f}"/>\n'
        f'      <inertia ixx="{ixx:.6f}" ixy="0" ixz="0" iyy="{ixx:.6f}" iyz="0" izz="{izz:.6f}"/>\n'
        f"    </inertial>\n"
    )


def urdf_text() -> str:
    scale, tool_mass = solve_mass_scale_and_tool()
    out = [
        '<?xml version="1.0"?>\n',
        "<!-- Generated by robot_model/_lwr7_design.py: do not edit by hand.\n",
        f"     LWR-style 7-axis arm, 0.50 m upper arm, 0.50 m forearm, link masses x {scale:.4f},\n",
        f"     tool {tool_mass:.4f} kg at the flange; tuned to Table 1 of Albu-Schaeffer & Hirzinger 2001. -->\n",
        '<robot name="lwr7">\n',
        '  <link name="base_link">\n'
        + _inertial(5.0, 0.05, 0.11, 0.02)
        + "  </link>\n",
    ]
    for name, (mass, com_z, length, izz) in BODIES.items():
        out.append(f'  <link name="{name}">\n' + _inertial(mass * scale, com_z, length, izz) + "  </link>\n")
    out.append('  <link name="tool">\n' + _inertial(tool_mass, TOOL_COM_Z_M, TOOL_LENGTH_M, TOOL_IZZ_KGM2) + "  </link>\n")
    for i, (name, parent, child, z, axis, lim) in enumerate(JOINTS):
        out.append(
            f'  <joint name="{name}" type="revolute">\n'
            f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
            f'    <origin xyz="0 0 {z:.6f}" rpy="0 0 0"/>\n    <axis xyz="{axis}"/>\n'
            f'    <limit lower="{-lim:.6f}" upper="{lim:.6f}" effort="{TORQUE_LIMITS_NM[i]:.1f}" '
            f'velocity="{VELOCITY_LIMITS_RAD_PER_S[i]:.2f}"/>\n'
            "  </joint>\n"
        )
    out.append(
        '  <joint name="flange" type="fixed">\n    <parent link="link7"/>\n    <child link="tool"/>\n'
        f'    <origin xyz="0 0 {FLANGE_Z_M:.6f}" rpy="0 0 0"/>\n  </joint>\n'
    )
    out.append("</robot>\n")
    return "".join(out)


def main() -> None:
    path = Path(__file__).with_name("data") / "lwr7.urdf"
    path.parent.mkdir(exist_ok=True)
    path.write_text(urdf_text())
    scale, tool_mass = solve_mass_scale_and_tool()
    print(f"wrote {path}: mass scale {scale:.4f}, tool mass {tool_mass:.4f} kg")


if __name__ == "__main__":
    main()
