"""MJCF scene builder: table, lights, the floating parallel-jaw gripper and task objects.

Scenes are composed as MJCF text by ``SceneBuilder`` and compiled by MuJoCo; physics then runs on
MJX's pure-JAX backend (``impl='jax'``). MJX-JAX's collision table has gaps (no cylinder-box,
cylinder-mesh, ellipsoid-box/mesh/hfield, nothing with SDFs), and ``mjx.put_model`` raises on such
pairs with a message that names neither geom. ``check_collision_pairs`` is the one place that
knows the supported pairs: it enumerates every pair MuJoCo would test (the contype/conaffinity rule,
parent filtering, welded-to-world pairs and explicit excludes) and raises a ``ValueError`` naming
both geoms *before* anything is compiled. ``build`` always runs it.

Collision categories (contype / conaffinity bits) used by every scene:
    TABLE    (1): the table-top plane; collides with everything that has bit 1 in conaffinity.
    OBJECT   (2): movable task objects; collide with the table, other objects, the gripper, fixtures.
    GRIPPER  (4): palm and finger pads; collide with the table, objects and fixtures, not each other.
    FIXTURE  (8): static scene furniture (grill, phone base, jar bases' stands, tap body).
Visual-only geoms have contype = conaffinity = 0; collision-only geoms sit in group 3 (hidden by
MuJoCo's renderer and skipped by our ray caster) with alpha 0.

The gripper has Franka-hand proportions (palm 0.2 m wide, 0-0.04 m travel per finger, 8 cm
maximum opening). Its body frame is the *tool centre point* (TCP): origin between the finger pads,
+z pointing from the palm towards the fingertips (the approach direction), +y the opening axis.
A top-down grasp therefore has the gripper's z axis along world -z (quaternion (0, 1, 0, 0)).
The hand is a free body welded to the mocap body ``gripper_target``; keyframe actions move that
target. Nothing but friction ever holds an object.
"""

from __future__ import annotations

import dataclasses
import io
import itertools
import textwrap

import mujoco
import numpy as np

from envs import workspace

TABLE, OBJECT, GRIPPER, FIXTURE = 1, 2, 4, 8

# MJX-JAX (mujoco-mjx 3.17.0, ``_src/collision_driver.py``) collision functions, as unordered type pairs.
_G = mujoco.mjtGeom
SUPPORTED_COLLISION_PAIRS: frozenset[frozenset[int]] = frozenset(
    frozenset(p)
    for p in [
        (_G.mjGEOM_PLANE, _G.mjGEOM_SPHERE),
        (_G.mjGEOM_PLANE, _G.mjGEOM_CAPSULE),
        (_G.mjGEOM_PLANE, _G.mjGEOM_BOX),
        (_G.mjGEOM_PLANE, _G.mjGEOM_ELLIPSOID),
        (_G.mjGEOM_PLANE, _G.mjGEOM_CYLINDER),
        (_G.mjGEOM_PLANE, _G.mjGEOM_MESH),
        (_G.mjGEOM_HFIELD, _G.mjGEOM_SPHERE),
        (_G.mjGEOM_HFIELD, _G.mjGEOM_CAPSULE),
        (_G.mjGEOM_HFIELD, _G.mjGEOM_BOX),
        (_G.mjGEOM_HFIELD, _G.mjGEOM_MESH),
        (_G.mjGEOM_SPHERE, _G.mjGEOM_SPHERE),
        (_G.mjGEOM_SPHERE, _G.mjGEOM_CAPSULE),
        (_G.mjGEOM_SPHERE, _G.mjGEOM_CYLINDER),
        (_G.mjGEOM_SPHERE, _G.mjGEOM_ELLIPSOID),
        (_G.mjGEOM_SPHERE, _G.mjGEOM_BOX),
        (_G.mjGEOM_SPHERE, _G.mjGEOM_MESH),
        (_G.mjGEOM_CAPSULE, _G.mjGEOM_CAPSULE),
        (_G.mjGEOM_CAPSULE, _G.mjGEOM_BOX),
        (_G.mjGEOM_CAPSULE, _G.mjGEOM_ELLIPSOID),
        (_G.mjGEOM_CAPSULE, _G.mjGEOM_CYLINDER),
        (_G.mjGEOM_CAPSULE, _G.mjGEOM_MESH),
        (_G.mjGEOM_ELLIPSOID, _G.mjGEOM_ELLIPSOID),
        (_G.mjGEOM_ELLIPSOID, _G.mjGEOM_CYLINDER),
        (_G.mjGEOM_CYLINDER, _G.mjGEOM_CYLINDER),
        (_G.mjGEOM_BOX, _G.mjGEOM_BOX),
        (_G.mjGEOM_BOX, _G.mjGEOM_MESH),
        (_G.mjGEOM_MESH, _G.mjGEOM_MESH),
    ]
)

_TYPE_NAMES = {int(v): k.removeprefix("mjGEOM_").lower() for k, v in _G.__members__.items()}


def geom_type_name(t: int) -> str:
    return _TYPE_NAMES.get(int(t), str(t))


def _geom_label(m: mujoco.MjModel, g: int) -> str:
    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}"
    body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[g])) or f"body#{m.geom_bodyid[g]}"
    return f"geom '{name}' ({geom_type_name(m.geom_type[g])}, body '{body}')"


def colliding_pairs(m: mujoco.MjModel) -> list[tuple[int, int]]:
    """Geom pairs MuJoCo's collision pipeline would test (the same filter as mj_collision's broadphase).

    A pair is tested when the geoms sit on different bodies that are not both welded to the world, the
    bodies are not parent and child (with the parent filter on, and the parent not the world), the pair
    is not excluded, and (contype1 & conaffinity2) | (contype2 & conaffinity1) != 0; plus explicit <pair>s.
    """
    filterparent = not (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    excluded = set()
    for i in range(m.nexclude):
        sig = int(m.exclude_signature[i])
        excluded.add((sig >> 16, sig & 0xFFFF))
    pairs = []
    for g1, g2 in itertools.combinations(range(m.ngeom), 2):
        b1, b2 = int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])
        if b1 == b2:
            continue
        w1, w2 = int(m.body_weldid[b1]), int(m.body_weldid[b2])
        if w1 == w2:  # both welded to the same body (e.g. both static)
            continue
        if filterparent and w1 != 0 and w2 != 0:
            p1, p2 = int(m.body_weldid[m.body_parentid[w1]]), int(m.body_weldid[m.body_parentid[w2]])
            if p1 == w2 or p2 == w1:
                continue
        if (min(b1, b2), max(b1, b2)) in excluded:
            continue
        if (m.geom_contype[g1] & m.geom_conaffinity[g2]) or (m.geom_contype[g2] & m.geom_conaffinity[g1]):
            pairs.append((g1, g2))
    for i in range(m.npair):
        pairs.append((int(m.pair_geom1[i]), int(m.pair_geom2[i])))
    return pairs


def check_collision_pairs(m: mujoco.MjModel) -> list[tuple[int, int]]:
    """Raises ValueError naming the first colliding geom pair that MJX-JAX cannot collide; returns all pairs."""
    pairs = colliding_pairs(m)
    bad = [(a, b) for a, b in pairs if frozenset((int(m.geom_type[a]), int(m.geom_type[b]))) not in SUPPORTED_COLLISION_PAIRS]
    if bad:
        a, b = bad[0]
        more = f" (and {len(bad) - 1} more pairs)" if len(bad) > 1 else ""
        raise ValueError(
            f"MJX-JAX cannot collide {_geom_label(m, a)} with {_geom_label(m, b)}{more}: the pair "
            f"({geom_type_name(m.geom_type[a])}, {geom_type_name(m.geom_type[b])}) is not in its collision table. "
            "Build the colliding part from a supported pair (e.g. a convex mesh instead of a cylinder against boxes) "
            "or make one geom visual-only (contype=conaffinity=0)."
        )
    return pairs


# ----------------------------------------------------------------------------------------------
# MJCF composition
# ----------------------------------------------------------------------------------------------


def _fmt(v) -> str:
    if isinstance(v, str):
        return v
    a = np.atleast_1d(np.asarray(v, np.float64))
    return " ".join(f"{x:.6g}" for x in a)


def _attrs(**kw) -> str:
    parts = []
    for k, v in kw.items():
        if v is None:
            continue
        k = k.rstrip("_")  # allow class_, type_
        parts.append(f'{k}="{_fmt(v)}"')
    return " ".join(parts)


def geom(
    name: str,
    type: str,
    size,
    *,
    pos=(0, 0, 0),
    quat=None,
    rgba=(0.7, 0.7, 0.7, 1),
    category: int | None = OBJECT,
    collide_with: int | None = None,
    mass: float | None = None,
    friction=None,
    mesh: str | None = None,
    group: int = 0,
    condim: int | None = None,
    solref=None,
    solimp=None,
    priority: int | None = None,
) -> str:
    """One <geom>. ``category=None``: visual only. ``collide_with`` defaults by category (see module doc)."""
    if category is None:
        contype = conaffinity = 0
    else:
        contype = category
        if collide_with is None:
            collide_with = {
                TABLE: 0,
                OBJECT: TABLE | OBJECT | GRIPPER | FIXTURE,
                GRIPPER: TABLE | OBJECT | FIXTURE,
                FIXTURE: 0,
            }[category]
        conaffinity = collide_with
    return "<geom " + _attrs(
        name=name,
        type=type,
        size=None if type == "mesh" else size,
        mesh=mesh,
        pos=pos,
        quat=quat,
        rgba=rgba,
        contype=contype,
        conaffinity=conaffinity,
        mass=mass,
        friction=friction,
        group=group,
        condim=condim,
        solref=solref,
        solimp=solimp,
        priority=priority,
        material="nospec",
    ) + "/>"


def collision_twin(name: str, type: str, size, **kw) -> str:
    """A collision-only geom (group 3, invisible) standing in for a visual one MJX cannot collide."""
    kw.setdefault("rgba", (0, 0, 0, 0))
    kw["group"] = 3
    return geom(name, type, size, **kw)


def visual(name: str, type: str, size, **kw) -> str:
    """A visual-only geom (no collisions)."""
    kw["category"] = None
    kw.pop("mass", None)
    return geom(name, type, size, mass=0, **kw)


def prism_vertices(radius: float, half_height: float, sides: int = 12) -> np.ndarray:
    """(2*sides, 3) vertices of a regular prism about z: the convex-mesh stand-in for a cylinder."""
    ang = np.arange(sides) * 2 * np.pi / sides
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang)], -1)
    lo = np.concatenate([ring, np.full((sides, 1), -half_height)], -1)
    hi = np.concatenate([ring, np.full((sides, 1), half_height)], -1)
    return np.concatenate([lo, hi], 0)


@dataclasses.dataclass
class SceneBuilder:
    """Accumulates MJCF fragments; ``build()`` returns a checked ``mujoco.MjModel``.

    impratio: MuJoCo's friction-to-normal impedance ratio (``<option impratio>``; MuJoCo's default 1 is left out of
    the MJCF). custom_numerics: ``<custom><numeric name data/></custom>`` entries, e.g. MJX-JAX's contact budget
    ``max_contact_points`` / ``max_geom_pairs`` (``envs.tasks.base.TaskEnv``).
    """

    timestep: float = 0.005
    iterations: int = 4
    ls_iterations: int = 8
    impratio: float = 1.0
    custom_numerics: dict[str, int] = dataclasses.field(default_factory=dict)
    bodies: list[str] = dataclasses.field(default_factory=list)
    assets: list[str] = dataclasses.field(default_factory=list)
    equalities: list[str] = dataclasses.field(default_factory=list)
    actuators: list[str] = dataclasses.field(default_factory=list)
    excludes: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    sensors: list[str] = dataclasses.field(default_factory=list)

    def add_mesh(self, name: str, vertices: np.ndarray) -> None:
        """A convex mesh asset (MuJoCo takes the convex hull of the vertices)."""
        v = np.asarray(vertices, np.float64).reshape(-1)
        self.assets.append(f'<mesh name="{name}" vertex="{_fmt(v)}"/>')

    def add_body(self, xml: str) -> None:
        self.bodies.append(textwrap.dedent(xml).strip())

    def exclude(self, body1: str, body2: str) -> None:
        self.excludes.append((body1, body2))

    def xml(self) -> str:
        out = io.StringIO()
        impratio = "" if self.impratio == 1.0 else f' impratio="{self.impratio:g}"'
        custom = "".join(f'<numeric name="{k}" data="{int(v)}"/>' for k, v in self.custom_numerics.items())
        custom = f"  <custom>{custom}</custom>\n" if custom else ""
        hx, hy = workspace.TABLE_HALF_EXTENTS
        th = workspace.TABLE_THICKNESS
        out.write(
            f"""<mujoco model="tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{self.timestep}" iterations="{self.iterations}" ls_iterations="{self.ls_iterations}"
          integrator="implicitfast" cone="pyramidal"{impratio}>
    <flag eulerdamp="disable"/>
  </option>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <global offwidth="1024" offheight="1024"/>
    <map znear="0.01" zfar="20"/>
  </visual>
  <asset>
    <material name="nospec" specular="0" shininess="0" reflectance="0"/>
    {chr(10).join('    ' + a for a in self.assets).strip()}
  </asset>
  <worldbody>
    <light name="key" directional="true" pos="0.3 -0.4 2" dir="-0.15 0.2 -1" diffuse="0.55 0.55 0.55"
           ambient="0.1 0.1 0.1" specular="0 0 0" castshadow="false"/>
    <light name="fill" directional="true" pos="-0.5 0.5 2" dir="0.3 -0.3 -1" diffuse="0.2 0.2 0.2"
           ambient="0 0 0" specular="0 0 0" castshadow="false"/>
    {geom("table_top", "plane", (hx, hy, 0.05), rgba=(0, 0, 0, 0), category=TABLE, group=3, friction=(1.0, 0.005, 0.0001))}
    {visual("table", "box", (hx, hy, th / 2), pos=(0, 0, -th / 2), rgba=(0.62, 0.52, 0.42, 1))}
    {visual("floor", "plane", (3, 3, 0.05), pos=(0, 0, -0.75), rgba=(0.3, 0.3, 0.32, 1))}
{textwrap.indent(gripper_xml(), '    ')}
{textwrap.indent(chr(10).join(self.bodies), '    ')}
  </worldbody>
  <contact>
    {chr(10).join(f'    <exclude body1="{a}" body2="{b}"/>' for a, b in self.excludes).strip()}
  </contact>
  <equality>
    <weld name="hand_to_target" body1="hand" body2="gripper_target" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    {chr(10).join('    ' + e for e in self.equalities).strip()}
  </equality>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="{FINGER_KP}" kv="{FINGER_KV}" ctrlrange="0 {FINGER_TRAVEL}" forcerange="-{FINGER_FORCE} {FINGER_FORCE}"/>
    <position name="finger_right" joint="finger_right" kp="{FINGER_KP}" kv="{FINGER_KV}" ctrlrange="0 {FINGER_TRAVEL}" forcerange="-{FINGER_FORCE} {FINGER_FORCE}"/>
    {chr(10).join('    ' + a for a in self.actuators).strip()}
  </actuator>
{custom}</mujoco>
"""
        )
        return out.getvalue()

    def build(self) -> mujoco.MjModel:
        xml = self.xml()
        try:
            m = mujoco.MjModel.from_xml_string(xml)
        except ValueError as e:
            raise ValueError(f"MuJoCo rejected the scene: {e}") from e
        check_collision_pairs(m)
        return m


# ----------------------------------------------------------------------------------------------
# The floating gripper
# ----------------------------------------------------------------------------------------------

FINGER_TRAVEL = 0.04  # metres per finger (Franka hand: 0-0.04, 8 cm maximum opening)
FINGER_KP = 400.0
FINGER_KV = 8.0
FINGER_FORCE = 20.0  # N per finger, at most
PAD_HALF = (0.008, 0.006, 0.02)  # finger pad half extents (x, y along opening, z along approach)
PAD_Z = -0.01  # pad centre on the approach axis: pads span z in [-0.03, 0.01], fingertips 1 cm past the TCP
PALM_HALF = (0.025, 0.1, 0.02)
PALM_Z = -0.05  # palm centre: the palm spans z in [-0.07, -0.03], flush with the pads' base
HOME_POS = (0.0, 0.0, 0.35)
DOWN_QUAT = (0.0, 1.0, 0.0, 0.0)  # gripper z axis along world -z (top-down)


def gripper_xml() -> str:
    """The floating Franka-like hand. Body frame = TCP (see module docstring).

    Pads span z in [PAD_Z - PAD_HALF[2], PAD_Z + PAD_HALF[2]] = [-0.03, 0.01]: the fingertips reach 1 cm past
    the TCP, so an object grasped at the TCP is held by 3 cm of pad above and 1 cm below its centre line.
    """
    px, py, pz = PAD_HALF
    hx, hy, hz = PALM_HALF
    grip_fr = (1.5, 0.01, 0.0002)
    return f"""<body name="gripper_target" mocap="true" pos="{_fmt(HOME_POS)}" quat="{_fmt(DOWN_QUAT)}"/>
<body name="hand" pos="{_fmt(HOME_POS)}" quat="{_fmt(DOWN_QUAT)}" gravcomp="1">
  <freejoint name="hand_free"/>
  <inertial pos="0 0 -0.05" mass="0.7" diaginertia="0.003 0.003 0.002"/>
  {geom("palm", "box", PALM_HALF, pos=(0, 0, PALM_Z), rgba=(0.92, 0.92, 0.94, 1), category=GRIPPER, mass=0)}
  {visual("flange", "cylinder", (0.035, 0.02), pos=(0, 0, PALM_Z - hz - 0.02), rgba=(0.3, 0.3, 0.32, 1))}
  <body name="finger_left_body" gravcomp="1">
    <joint name="finger_left" type="slide" axis="0 1 0" range="0 {FINGER_TRAVEL}" damping="2" armature="0.01"/>
    {geom("finger_left_pad", "box", PAD_HALF, pos=(0, py, PAD_Z), rgba=(0.2, 0.2, 0.22, 1), category=GRIPPER,
          mass=0.03, friction=grip_fr, condim=4)}
  </body>
  <body name="finger_right_body" gravcomp="1">
    <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {FINGER_TRAVEL}" damping="2" armature="0.01"/>
    {geom("finger_right_pad", "box", PAD_HALF, pos=(0, -py, PAD_Z), rgba=(0.2, 0.2, 0.22, 1), category=GRIPPER,
          mass=0.03, friction=grip_fr, condim=4)}
  </body>
</body>"""
