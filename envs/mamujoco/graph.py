"""Joint graphs and per-agent observation index tables, built by name through a MuJoCo model.

This module owns the MaMuJoCo bookkeeping that does not touch physics:
- `Joint` and `actuator_for_joint`: a joint's qpos/qvel addresses, body and actuator, looked up by name
  (`mujoco.mj_name2id`, `jnt_qposadr`, `jnt_dofadr`, `actuator_trnid`), never by hard-coded offsets;
- `kinematic_edges` and `joints_by_depth`: the agent graph and the joints an agent sees at each graph
  distance (Gymnasium-Robotics `get_joints_at_kdist` convention: nodes at each depth sorted by label);
- `StateLayout` and `index_table`: the global state as an ordered concatenation of named feature rows, and
  each agent's observation as indices into it, so that observations are gathers of the global state.

An observation item is a triple (feature, row, column): e.g. ("qpos", 3, 0) is qpos[3] and ("cinert", 2, 7)
is cinert[2, 7]. Vector features use column 0.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

Item = tuple[str, int, int]


@dataclass(frozen=True)
class Joint:
    """One joint of a compiled MjModel, found by name."""

    name: str
    id: int
    qpos: int  # first qpos address
    dof: int  # first dof (qvel) address
    nqpos: int
    ndof: int
    body: int  # body the joint moves


_JOINT_SIZES = {
    mujoco.mjtJoint.mjJNT_FREE: (7, 6),
    mujoco.mjtJoint.mjJNT_BALL: (4, 3),
    mujoco.mjtJoint.mjJNT_SLIDE: (1, 1),
    mujoco.mjtJoint.mjJNT_HINGE: (1, 1),
}


def joint(model: mujoco.MjModel, name: str) -> Joint:
    """Look a joint up by name; ValueError when the model has none of that name."""
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
    if jid < 0:
        raise ValueError(f"model has no joint named {name!r}")
    nqpos, ndof = _JOINT_SIZES[mujoco.mjtJoint(model.jnt_type[jid])]
    return Joint(
        name,
        jid,
        int(model.jnt_qposadr[jid]),
        int(model.jnt_dofadr[jid]),
        nqpos,
        ndof,
        int(model.jnt_bodyid[jid]),
    )


def body_id(model: mujoco.MjModel, name: str) -> int:
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if bid < 0:
        raise ValueError(f"model has no body named {name!r}")
    return bid


def actuator_for_joint(model: mujoco.MjModel, name: str) -> int:
    """Id of the one actuator whose transmission is joint `name` (many models leave motors unnamed)."""
    jid = joint(model, name).id
    matches = [
        a
        for a in range(model.nu)
        if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT and model.actuator_trnid[a, 0] == jid
    ]
    if len(matches) != 1:
        raise ValueError(f"joint {name!r} is driven by {len(matches)} actuators, expected exactly 1")
    return matches[0]


def actuator_table(model: mujoco.MjModel, partition: Sequence[Sequence[str]]) -> np.ndarray:
    """[n_agents, max actions] actuator ids (-1 where padded); every actuator must be driven exactly once."""
    width = max(len(part) for part in partition)
    table = np.full((len(partition), width), -1, np.int32)
    for i, part in enumerate(partition):
        for j, name in enumerate(part):
            table[i, j] = actuator_for_joint(model, name)
    used = np.sort(table[table >= 0])
    if not np.array_equal(used, np.arange(model.nu)):
        raise ValueError(f"partition {partition} must drive each of the {model.nu} actuators exactly once")
    return table


def kinematic_edges(model: mujoco.MjModel, joint_names: Sequence[str]) -> tuple[tuple[str, str], ...]:
    """Edges between joints that sit on the same body or on a parent/child pair of bodies."""
    bodies = {name: joint(model, name).body for name in joint_names}
    edges = []
    for a_index, a in enumerate(joint_names):
        for b in joint_names[a_index + 1 :]:
            ba, bb = bodies[a], bodies[b]
            if ba == bb or model.body_parentid[ba] == bb or model.body_parentid[bb] == ba:
                edges.append((a, b))
    return tuple(edges)


def joints_by_depth(
    agent_joints: Iterable[str], edges: Iterable[tuple[str, str]], depth: int
) -> tuple[tuple[str, ...], ...]:
    """Joints at graph distance 0..depth from the agent's own joints, each level sorted by name."""
    neighbours: dict[str, set[str]] = {}
    for a, b in edges:
        neighbours.setdefault(a, set()).add(b)
        neighbours.setdefault(b, set()).add(a)
    seen = set(agent_joints)
    frontier = set(agent_joints)
    levels = [tuple(sorted(frontier))]
    for _ in range(depth):
        frontier = set().union(*(neighbours.get(j, set()) for j in frontier)) - seen
        seen |= frontier
        levels.append(tuple(sorted(frontier)))
    return tuple(levels)


def local_items(
    levels: Sequence[Sequence[str]],
    categories: Sequence[Sequence[str]],
    expand: Callable[[str, str], list[Item]],
) -> list[Item]:
    """MaMuJoCo's local part of an observation: for each depth, each joint, each category of that depth.

    `expand(joint_name, category)` lists the items a category contributes for a joint. Repeated items (the
    same body reached through two joints) are kept once, as MaMuJoCo does for body categories.
    """
    items: list[Item] = []
    for level, level_categories in zip(levels, categories, strict=True):
        for name in level:
            for category in level_categories:
                items.extend(item for item in expand(name, category) if item not in items)
    return items


@dataclass(frozen=True)
class Segment:
    """Rows `rows` of the feature `feature` (each row `width` wide), flattened row-major into the state."""

    feature: str
    rows: tuple[int, ...]
    width: int = 1


class StateLayout:
    """The global state as an ordered concatenation of feature segments."""

    def __init__(self, segments: Sequence[Segment]):
        self.segments = tuple(segments)
        self._position: dict[Item, int] = {}
        offset = 0
        for seg in self.segments:
            for r, row in enumerate(seg.rows):
                for col in range(seg.width):
                    key = (seg.feature, int(row), col)
                    if key in self._position:
                        raise ValueError(f"state layout holds {key} twice")
                    self._position[key] = offset + r * seg.width + col
            offset += len(seg.rows) * seg.width
        self.size = offset

    def position(self, item: Item) -> int:
        if item not in self._position:
            raise ValueError(f"observation item {item} is not part of the global state")
        return self._position[item]

    def assemble(self, features: dict, xp=np):
        """Concatenate the segments of `features` (feature name -> array of rows) into the flat state."""
        parts = []
        for seg in self.segments:
            rows = np.asarray(seg.rows, np.int32)
            values = features[seg.feature][rows]
            parts.append(values.reshape(-1))
        return xp.concatenate(parts)


def index_table(layout: StateLayout, items_per_agent: Sequence[Sequence[Item]]) -> np.ndarray:
    """[n_agents, max obs size] int32 positions in the global state, -1 where padded."""
    width = max(len(items) for items in items_per_agent)
    table = np.full((len(items_per_agent), width), -1, np.int32)
    for i, items in enumerate(items_per_agent):
        table[i, : len(items)] = [layout.position(item) for item in items]
    return table
