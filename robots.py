"""The two robot descriptions: the Franka Panda (FER) and the Franka Research 3 (FR3).

Every robot number of the project lives here and nowhere else. Each description is a
``robot.RobotDescription``: its arm model (DH kinematics, link inertials, hand and TCP,
self-collision capsules), the limits its controller enforces, its ready pose and joint
names. Planner, solvers and judge take one explicitly; checkpoints, datasets, kernel
packages and logs record its ``name`` and ``fingerprint()``.

Sources (``../shared/SPEC.md``):
- Panda: section 1 (DH), 2 (limits; the Cartesian limit doubled as in the paper), 3 (Gaz et
  al.'s identified inertials, the Franka Hand), 4 (franka_ros capsules), 7 (ready pose).
- FR3: section 9. Kinematics identical to the Panda's (checked against the joint origins of
  franka_description's ``fr3.urdf`` in ``tests/test_robots.py``); limits of ``fr3.urdf`` and
  libfranka >= 0.10 (``rate_limiting.h``, ``joint_velocity_limits.cpp``); link inertials from the
  inertial blocks of ``fr3.urdf`` (franka-sim 1.1.7's copy); the same Franka Hand. The FR3 has
  no published capsule model here: the Panda's franka_ros capsules are used (its links have
  the same lengths), a decision of this project.

Run ``python robots.py`` to print both descriptions' key limits and fingerprints.
Units: rad, rad/s, rad/s^2, rad/s^3, N m, N m/s, m, m/s, kg.
"""

from __future__ import annotations

import math
import sys

from description import ArmModel, Limits, RobotDescription, TaskSpace

# --------------------------------------------------------------------------------------
# What both arms share: modified DH (SPEC section 1), the Franka Hand (section 3), the
# franka_ros capsules and MoveIt's checked pairs (section 4), the ready pose (section 7).
# --------------------------------------------------------------------------------------
_DH = dict(
    dh_a=(0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088),
    dh_d=(0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0),
    dh_alpha=(0.0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2),
    flange_d=0.107,
    hand_yaw=-math.pi / 4,
    tcp_d=0.1034,  # libfranka's default F_T_EE: the TCP of the Franka Hand
)
_HAND = dict(hand_mass=0.73, hand_com=(-0.01, 0.0, 0.03), hand_inertia=(0.001, 0.0, 0.0, 0.0025, 0.0, 0.0017))
_CAPSULES = (
    ("link0", "link0", 0.06, (-0.09, 0.0, 0.06), (-0.06, 0.0, 0.06)),
    ("link1", "link1", 0.06, (0.0, 0.0, -0.333), (0.0, 0.0, -0.05)),
    ("link2", "link2", 0.06, (0.0, 0.0, -0.06), (0.0, 0.0, 0.06)),
    ("link3", "link3", 0.06, (0.0, 0.0, -0.22), (0.0, 0.0, -0.07)),
    ("link4", "link4", 0.06, (0.0, 0.0, -0.06), (0.0, 0.0, 0.06)),
    ("link5a", "link5", 0.06, (0.0, 0.0, -0.31), (0.0, 0.0, -0.21)),
    ("link5b", "link5", 0.025, (0.0, 0.08, -0.20), (0.0, 0.08, -0.06)),
    ("link6", "link6", 0.05, (0.0, 0.0, -0.07), (0.0, 0.0, 0.01)),
    ("link7a", "link7", 0.04, (0.0, 0.0, -0.06), (0.0, 0.0, 0.08)),
    ("link7b", "link7", 0.03, (0.0389, 0.0389, 0.082), (0.0460, 0.0460, 0.082)),
    ("hand_a", "hand", 0.04, (0.0, -0.05, 0.04), (0.0, 0.05, 0.04)),
    ("hand_b", "hand", 0.02, (0.0, -0.05, 0.10), (0.0, 0.05, 0.10)),
)
_COLLISION = dict(
    capsules=_CAPSULES,
    checked_link_pairs=(("link0", "link5"), ("link0", "link6"), ("link0", "link7"),
                        ("link1", "link5"), ("link1", "link6"), ("link1", "link7"),
                        ("link2", "link5"), ("link2", "link6"), ("link2", "link7"),
                        ("link3", "link7"), ("hand", "link0"), ("hand", "link1"),
                        ("hand", "link2"), ("hand", "link3")),
    # Capsules that must stay above the floor z = 0 (SPEC section 5): link3 to the hand.
    floor_capsules=("link3", "link4", "link5a", "link5b", "link6", "link7a", "link7b", "hand_a", "hand_b"),
)
_READY = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)

# --------------------------------------------------------------------------------------
# Franka Panda (FER)
# --------------------------------------------------------------------------------------
PANDA = RobotDescription(
    name="panda",
    model=ArmModel(
        **_DH, **_HAND, **_COLLISION,
        # Gaz et al. (RA-L 2019) p-hat set, SPEC section 3.
        mass=(4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522),
        com=((3.875e-03, 2.081e-03, -4.762e-02), (-3.141e-03, -2.872e-02, 3.495e-03),
             (2.7518e-02, 3.9252e-02, -6.6502e-02), (-5.317e-02, 1.04419e-01, 2.7454e-02),
             (-1.1953e-02, 4.1065e-02, -3.8437e-02), (6.0149e-02, -1.4117e-02, -1.0517e-02),
             (1.0517e-02, -4.252e-03, 6.1597e-02)),
        inertia=((7.0337e-01, -1.3900e-04, 6.7720e-03, 7.0661e-01, 1.9169e-02, 9.1170e-03),
                 (7.9620e-03, -3.9250e-03, 1.0254e-02, 2.8110e-02, 7.0400e-04, 2.5995e-02),
                 (3.7242e-02, -4.7610e-03, -1.1396e-02, 3.6155e-02, -1.2805e-02, 1.0830e-02),
                 (2.5853e-02, 7.7960e-03, -1.3320e-03, 1.9552e-02, 8.6410e-03, 2.8323e-02),
                 (3.5549e-02, -2.1170e-03, -4.0370e-03, 2.9474e-02, 2.2900e-04, 8.6270e-03),
                 (1.9640e-03, 1.0900e-04, -1.1580e-03, 4.3540e-03, 3.4100e-04, 5.4330e-03),
                 (1.2516e-02, -4.2800e-04, -1.1960e-03, 1.0027e-02, -7.4100e-04, 4.8150e-03)),
    ),
    limits=Limits(
        q_min=(-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973),
        q_max=(2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973),
        dq_max=(2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100),
        ddq_max=(15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0),
        dddq_max=(7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0),
        torque_max=(87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0),
        # The paper's Cartesian limits: the datasheet's 1.7 m/s and 2.5 rad/s doubled. The
        # linear one applies at the wrist (origin of DH frame 7), SPEC section 2.
        v_max=3.4,
        w_max=5.0,
        cartesian_point="wrist",
    ),
    ready=_READY,
    joint_names=tuple(f"panda_joint{i}" for i in range(1, 8)),
    stock_tcp_speed=2.0,
    stock_tcp_speed_source=(
        "users' reports of the stock Panda's safety controller (JeanElsner/panda-py #6, "
        "frankarobotics/libfranka #22): hard limit near 2 m/s, aborting with "
        "cartesian_velocity_violation; no simulator here confirms it"),
    notes=(
        "The paper's doubled Cartesian limit (3.4 m/s at the wrist) is what reaches its 2 m task; "
        "a stock Panda's controller refuses end-effector speeds above about 2 m/s."),
)

# --------------------------------------------------------------------------------------
# Franka Research 3 (FR3), SPEC section 9
# --------------------------------------------------------------------------------------
FR3 = RobotDescription(
    name="fr3",
    model=ArmModel(
        **_DH, **_HAND, **_COLLISION,
        # The inertial blocks of franka_description's fr3.urdf (links 1-7).
        mass=(2.9274653454, 2.9355370338, 2.2449013699, 2.6155955791, 2.3271207594, 1.8170376524,
              0.6271432862),
        com=((0.0000004128, -0.0181251324, -0.0386035970), (0.0031828864, -0.0743221644, 0.0088146084),
             (0.0407015686, -0.0048200565, -0.0289730823), (-0.0459100965, 0.0630492960, -0.0085187868),
             (-0.0016039605, 0.0292536262, -0.0972965990), (0.0597131221, -0.0410294666, -0.0101692726),
             (0.0045225817, 0.0086261921, -0.0161633251)),
        inertia=((0.023927316485107913, 1.3317903455714081e-05, -0.00011404774918616684,
                  0.0224821613275756, -0.0019950320628240115, 0.006350098258530016),
                 (0.041938946257609425, 0.00020257331521090626, 0.004077784227179924,
                  0.02514514885014724, -0.0042252158006570156, 0.06170214472888839),
                 (0.02410142547240885, 0.002404694559042109, -0.002856269270114313,
                  0.01974053266708178, -0.002104212683891874, 0.019044494482244823),
                 (0.03452998321913202, 0.01322552265982813, 0.01015142998484113,
                  0.028881621933049058, -0.0009762833870704552, 0.04125471171146641),
                 (0.051610278463662895, -0.005715173387783472, -0.0035673167625872135,
                  0.04787729713371481, 0.010673985108535986, 0.016423625579357254),
                 (0.005412333594383447, 0.006193456360285834, 0.0014219289306117652,
                  0.014058329545509979, -0.0013140753741120031, 0.016080817924212554),
                 (0.00021092389150104718, -2.433299114461931e-05, 4.564480393778983e-05,
                  0.00017718568002411474, 8.744070223226438e-05, 5.993190599659971e-05)),
    ),
    limits=Limits(
        q_min=(-2.7501, -1.7918, -2.9065, -3.0481, -2.8101, 0.5409, -3.0196),
        q_max=(2.7501, 1.7918, 2.9065, -0.1458, 2.8101, 4.5205, 3.0196),
        dq_max=(2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26),
        dq_offset=(0.30, 0.20, 0.20, 0.30, 0.35, 0.35, 0.35),
        dq_decel=(6.0, 2.585, 3.5, 4.0, 17.0, 5.5, 17.0),
        ddq_max=(10.0,) * 7,
        dddq_max=(5000.0,) * 7,
        torque_max=(87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0),
        torque_rate_max=(1000.0,) * 7,
        # The safety controller's bound on the measured end-effector speed, in every control
        # mode: 3.0 m/s of translation at the EE frame, which with the Franka Hand is the TCP.
        # No angular bound binds joint position control.
        v_max=3.0,
        w_max=None,
        cartesian_point="tcp",
    ),
    ready=_READY,
    joint_names=tuple(f"fr3_joint{i}" for i in range(1, 8)),
    stock_tcp_speed=3.0,
    stock_tcp_speed_source=(
        "Franka's published FR3 bound on the measured end-effector speed (cartesian_velocity_violation), "
        "as franka-sim 1.1.7 reproduces it (MEASURED_CARTESIAN_VELOCITY_LIMIT)"),
    notes=("Every limit here is one the FR3's controller enforces; the cap on the measured TCP speed is "
           "planned as a constraint row."),
    # Where trajectory optimisation finds FR3 throws under every limit above (results/reach_fr3.md,
    # bench/reach.py: 20 starts x 2 initialisations per (r, h)). Under its joint limits alone the FR3
    # throws the whole 2 m; the cap on the measured TCP speed ends its reach here. Measured to 5 cm
    # the edge is 1.75 / 1.65 / 1.55 m; it is served to 1.75 / 1.6 / 1.5, the space the shipped
    # dataset and model cover (widening it adds the seen task (1.6, 0.2), not yet collected).
    task_space=TaskSpace(
        edge=((0.0, 1.75), (0.15, 1.6), (0.3, 1.5)),
        binding="the cap on the measured TCP speed (3.0 m/s, planned with a margin)",
        source="results/reach_fr3.md (bench/reach.py --robot fr3)"),
)

DESCRIPTIONS = {d.name: d for d in (PANDA, FR3)}


def get(name: str) -> RobotDescription:
    """The description called ``name`` (``"panda"`` or ``"fr3"``); ``ValueError`` naming those otherwise."""
    if name not in DESCRIPTIONS:
        raise ValueError(f"unknown robot {name!r}; accepted: {', '.join(DESCRIPTIONS)}")
    return DESCRIPTIONS[name]


def main(argv: list[str] | None = None) -> int:
    """Print each description's name, fingerprint and key limits."""
    del argv
    for d in DESCRIPTIONS.values():
        lim = d.limits
        print(f"{d.name}: fingerprint {d.fingerprint()}; dq_max {lim.dq_max} rad/s"
              f"{' (position-based rule)' if lim.position_based_velocity else ''}; ddq_max {lim.ddq_max}; "
              f"v_max {lim.v_max} m/s at the {lim.cartesian_point}; stock TCP speed {d.stock_tcp_speed} m/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
