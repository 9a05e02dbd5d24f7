"""A scripted pick-and-place expert for LIBERO's ``on`` and ``in`` goals, from privileged object poses.

LIBERO's human demonstrations are a hub download, so demonstrations here come from experts that read what a policy
may not: the simulator's object poses and the task's BDDL goal predicates (``env.env.parsed_problem["goal_state"]``,
e.g. ``['on', 'akita_black_bowl_1', 'plate_1']``). Each ``on``/``in`` predicate becomes one pick and place, in the
goal's order: move above the object, descend, close, lift clear of the scene, carry above the target (the object or
the region's site), lower, open, rise. The arm is driven through LIBERO's own OSC_POSE delta action, a proportional
step toward each waypoint with the hand's starting orientation held, so the actions are ones a policy can learn.

Grasps: a bowl-like object (its name has ``bowl``, ``ramekin`` or ``plate``) is wider than the open gripper, so it is
taken by its rim, with the fingers (which close along the world's y axis) straddling the wall; anything else is taken
from above at its centre. Object sizes come from the collision geometry in the simulator. Goals of other kinds (open,
close, turnon) have no primitive yet: :func:`supports` says which tasks it covers.
"""

from __future__ import annotations

import numpy as np

from fasa.errors import UsageError

PLACE_PREDICATES = ("on", "in")
RIM_OBJECTS = ("bowl", "ramekin", "plate")
POSITION_GAIN = 12.0
"""Action per metre of position error (OSC_POSE moves at most 5 cm a step at 1)."""
ROTATION_GAIN = 2.0
TOLERANCE = 0.01
CLOSE_STEPS = 16
OPEN_STEPS = 8
CLEARANCE = 0.08
"""Height (m) the carried object's bottom keeps above the target's top while it travels."""


def supports(goal_state: list[list[str]]) -> bool:
    """The expert has primitives for every predicate of ``goal_state`` (``on`` and ``in`` between two names)."""
    return all(len(p) == 3 and p[0].lower() in PLACE_PREDICATES for p in goal_state)


def object_extent(sim, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) world corners of the collision geoms of the bodies named ``name*`` (bounding spheres for
    primitives, vertices for meshes)."""
    model, data = sim.model._model, sim.data._data
    low, high = np.full(3, np.inf), np.full(3, -np.inf)
    for geom in range(model.ngeom):
        body = sim.model.body_id2name(model.geom_bodyid[geom]) or ""
        if not body.startswith(name) or (model.geom_contype[geom] == 0 and model.geom_conaffinity[geom] == 0):
            continue
        rotation, position = data.geom_xmat[geom].reshape(3, 3), data.geom_xpos[geom]
        if model.geom_type[geom] == 7:  # a mesh: its vertices
            mesh = model.geom_dataid[geom]
            start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
            points = model.mesh_vert[start : start + count] @ rotation.T + position
        else:
            radius = model.geom_rbound[geom]
            points = np.stack([position - radius, position + radius])
        low, high = np.minimum(low, points.min(0)), np.maximum(high, points.max(0))
    if not np.isfinite(low).all():
        raise UsageError(f"no collision geometry found for {name!r}")
    return low, high


class PickPlaceExpert:
    """The expert of one episode: call :meth:`act` with the adapter after each step (it reads the simulator)."""

    def __init__(self, adapter) -> None:
        if not supports(adapter.goal_state):
            raise UsageError(f"{adapter.task}: no scripted primitive for goal {adapter.goal_state}")
        self.adapter = adapter
        self.env = adapter.env.env
        self.places = [(p[1], p[2]) for p in adapter.goal_state]
        self.phase = 0
        self.place = 0
        self.counter = 0
        self.gripper = -1.0
        self.start_quat = np.array(adapter.raw_observation["robot0_eef_quat"], dtype=np.float64)
        self.plan: dict[str, np.ndarray] = {}

    def _pos(self, name: str) -> np.ndarray:
        return np.array(self.env.object_states_dict[name].get_geom_state()["pos"], dtype=np.float64)

    def _plan_pick(self) -> None:
        obj, target = self.places[self.place]
        sim = self.env.sim
        low, high = object_extent(sim, obj)
        centre = (low + high) / 2
        height = high[2] - low[2]
        if any(word in obj for word in RIM_OBJECTS):
            radius = (high[1] - low[1]) / 2
            grasp = np.array([centre[0], centre[1] + 0.7 * radius, high[2] - 0.04])
        else:
            grasp = np.array([centre[0], centre[1], high[2] - min(0.03, height / 2)])
        if target in self.env.objects_dict or target in self.env.fixtures_dict:
            t_low, t_high = object_extent(sim, target)
            place_xy, place_top = (t_low[:2] + t_high[:2]) / 2, t_high[2]
        else:  # a region: its site
            site = self._pos(target)
            place_xy, place_top = site[:2], site[2]
        self.plan = {
            "grasp": grasp,
            "grasp_offset": grasp - self._pos(obj),
            "below": np.array([grasp[2] - low[2]]),  # hand height over the object's bottom
            "place_xy": place_xy,
            "place_top": np.array([place_top]),
        }

    def _move(self, target: np.ndarray, speed: float = 1.0) -> tuple[np.ndarray, float]:
        from robosuite.utils import transform_utils as tu

        obs = self.adapter.raw_observation
        error = target - np.asarray(obs["robot0_eef_pos"])
        action = np.zeros(7)
        action[:3] = np.clip(POSITION_GAIN * error, -speed, speed)
        current = tu.quat2mat(np.asarray(obs["robot0_eef_quat"]))
        wanted = tu.quat2mat(self.start_quat)
        rotation = tu.quat2axisangle(tu.mat2quat(wanted @ current.T))
        action[3:6] = np.clip(ROTATION_GAIN * rotation, -1.0, 1.0)
        action[6] = self.gripper
        return action, float(np.linalg.norm(error))

    def act(self) -> np.ndarray:
        """The next action (7-D OSC_POSE delta, gripper -1 open / +1 close)."""
        if self.phase == 0:
            self._plan_pick()
            self.phase = 1
        plan = self.plan
        grasp = plan["grasp"]
        carry_z = max(grasp[2] + 0.12, plan["place_top"][0] + CLEARANCE + plan["below"][0])
        over_target = np.array([*plan["place_xy"] + plan["grasp_offset"][:2], carry_z])
        waypoints = {
            1: grasp + np.array([0, 0, 0.08]),  # above the object
            2: grasp,  # down to it
            4: np.array([grasp[0], grasp[1], carry_z]),  # lift
            5: over_target,  # carry
            6: np.array([*over_target[:2], plan["place_top"][0] + plan["below"][0] + 0.02]),  # lower
            8: np.array([*over_target[:2], carry_z]),  # rise
        }
        if self.phase in (3, 7):  # close / open in place
            self.gripper = 1.0 if self.phase == 3 else -1.0
            action, _ = self._move(self._hold)
            self.counter += 1
            if self.counter >= (CLOSE_STEPS if self.phase == 3 else OPEN_STEPS):
                self.phase, self.counter = self.phase + 1, 0
            return action
        # slower while holding the object, so that it does not slip out of the fingers
        action, distance = self._move(waypoints[self.phase], 0.5 if self.phase in (4, 5, 6) else 1.0)
        self.counter += 1
        if distance < TOLERANCE or self.counter > 60:
            self._hold = waypoints[self.phase]
            self.phase, self.counter = self.phase + 1, 0
            if self.phase == 9:  # this place is done: the next one, or hold
                self.place += 1
                self.phase = 0 if self.place < len(self.places) else 8
                self._hold = waypoints[8]
        return action


def expert_episode(adapter, seed: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """The expert's episode on ``seed``: frames (L+1, D), actions (L, 7), and whether it succeeded (it stops there)."""
    from fasa.data.scripted import record_episode

    first = adapter.reset(seed)
    expert = PickPlaceExpert(adapter)
    return record_episode(adapter, first, lambda: expert.act().astype(np.float32))


def expert_success(task: str, seeds: range | list[int]) -> list[bool]:
    """Whether the expert solves ``task`` from each seed's init state (the adapter's bundled states by default)."""
    from fasa.envs.registry import make_adapter

    with make_adapter(task) as adapter:
        return [expert_episode(adapter, seed)[2] for seed in seeds]


__all__ = ["PickPlaceExpert", "expert_episode", "expert_success", "object_extent", "supports"]
