"""`--behavior=scripted` on PushT: a greedy pusher that plans from the env's state and succeeds sometimes.

PushT has no scripted expert of its own (its demonstrations are human). This one repeats: pick the point of
the T's outline whose inward push best moves the block toward the goal pose (translation along the push,
rotation by its torque about the block's centre of mass), walk round the block to a stand-off point outside
that face, push a short way in, pick again. Pushes get shallower as the block nears the goal. It gets the T
most of the way to the goal and only sometimes over gym-pusht's 95% coverage bar: mixed-quality data, as
SODP's and the fine-tuning demo's sub-optimal datasets are meant to be.
"""

from __future__ import annotations

import numpy as np
import shapely.geometry as sg

from lerobot_sodp.envs.pusht import GOAL_POSE

AGENT_RADIUS = 15.0
# gym-pusht's T in the block's frame: the bar, then the stem (pixels); its centre of mass is their mean.
BAR = ((-60.0, 0.0), (60.0, 0.0), (60.0, 30.0), (-60.0, 30.0))
STEM = ((-15.0, 30.0), (15.0, 30.0), (15.0, 120.0), (-15.0, 120.0))
CENTER_OF_MASS = np.array([0.0, 45.0])
# Outline faces that can be pushed: (start, end, outward normal), in the block's frame.
FACES = (
    ((-60, 0), (60, 0), (0, -1)),
    ((60, 0), (60, 30), (1, 0)),
    ((60, 30), (15, 30), (0, 1)),
    ((-15, 30), (-60, 30), (0, 1)),
    ((-60, 30), (-60, 0), (-1, 0)),
    ((15, 30), (15, 120), (1, 0)),
    ((15, 120), (-15, 120), (0, 1)),
    ((-15, 120), (-15, 30), (-1, 0)),
)
ARENA = (10.0, 502.0)  # targets stay inside the walls
STANDOFF = 35.0  # distance of the approach point from the pushed face
DETOUR_RADIUS = 120.0  # walking round the block keeps this far from its centre of mass
DETOUR_STEP = 0.4  # radians of the detour circle per step
MAX_STEP = 25.0  # pixels the target may lead the agent by: a fast agent would fling the T
PUSH_STEPS = 6  # steps of one push before the next face is picked
APPROACH_STEPS = 40  # a face not reached in this many steps is given up
DEPTH_PER_PIXEL, DEPTH_PER_RADIAN, MIN_DEPTH, MAX_DEPTH = 0.4, 60.0, 2.0, 25.0


def _face_samples() -> tuple[np.ndarray, np.ndarray]:
    points, normals = [], []
    for start, end, normal in FACES:
        a, b = np.array(start, float), np.array(end, float)
        for t in np.linspace(0.1, 0.9, max(2, int(np.linalg.norm(b - a) // 10))):
            points.append(a + t * (b - a))
            normals.append(normal)
    return np.array(points), np.array(normals, float)


FACE_POINTS, FACE_NORMALS = _face_samples()


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def tee_polygon(x: float, y: float, angle: float) -> sg.MultiPolygon:
    """The T at pose (x, y, angle), as gym-pusht places its two boxes."""
    rot, pos = _rotation(angle), np.array([x, y])
    return sg.MultiPolygon([sg.Polygon([pos + rot @ np.array(v) for v in box]) for box in (BAR, STEM)])


class ScriptedPusher:
    """Maps PushT's state vector [agent xy, block xy, block angle] to a target position (the action)."""

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.face: int | None = None
        self.pushing, self.push_left, self.approach_steps = False, 0, 0

    def __call__(self, state: np.ndarray) -> np.ndarray:
        agent = np.asarray(state[:2], float)
        target = self._target(agent, np.asarray(state[2:4], float), float(state[4]))
        lead = target - agent
        if np.linalg.norm(lead) > MAX_STEP:
            target = agent + lead / np.linalg.norm(lead) * MAX_STEP
        return np.clip(target, *ARENA)

    def _target(self, agent: np.ndarray, block: np.ndarray, angle: float) -> np.ndarray:
        rot = _rotation(angle)
        com = block + rot @ CENTER_OF_MASS
        points, normals = block + FACE_POINTS @ rot.T, FACE_NORMALS @ rot.T
        to_goal = np.array(GOAL_POSE[:2]) - block
        turn = (GOAL_POSE[2] - angle + np.pi) % (2 * np.pi) - np.pi
        keep_out = tee_polygon(*block, angle).buffer(AGENT_RADIUS + 3)
        pushed = self.pushing and self.push_left <= 0
        if self.face is None or pushed or self.approach_steps > APPROACH_STEPS:
            self.face = self._pick_face(points, normals, com, to_goal, turn, keep_out)
            self.pushing, self.push_left, self.approach_steps = False, PUSH_STEPS, 0
        point, normal = points[self.face], normals[self.face]
        if not self.pushing:
            approach = point + normal * STANDOFF
            if np.linalg.norm(agent - approach) < 8:
                self.pushing = True
            else:
                self.approach_steps += 1
                return self._walk_to(agent, approach, com, keep_out)
        self.push_left -= 1
        depth = np.clip(
            np.linalg.norm(to_goal) * DEPTH_PER_PIXEL + abs(turn) * DEPTH_PER_RADIAN, MIN_DEPTH, MAX_DEPTH
        )
        return point + normal * (AGENT_RADIUS - depth)  # the agent's edge `depth` pixels past the face

    @staticmethod
    def _pick_face(points, normals, com, to_goal, turn, keep_out) -> int:
        push = -normals
        r = points - com
        torque = (r[:, 0] * push[:, 1] - r[:, 1] * push[:, 0]) / 60.0
        distance = np.linalg.norm(to_goal)
        want_move = to_goal / (distance + 1e-6) * min(1.0, distance / 30.0)
        score = push @ want_move + np.clip(turn / 0.5, -1.0, 1.0) * torque
        approach = points + normals * STANDOFF
        unreachable = ((approach < ARENA[0]) | (approach > ARENA[1])).any(axis=1)
        unreachable |= np.array([keep_out.contains(sg.Point(p)) for p in approach])
        score[unreachable] = -np.inf
        return int(np.argmax(score))

    @staticmethod
    def _walk_to(agent, approach, com, keep_out) -> np.ndarray:
        """Straight to `approach`, or round the block when the straight path would touch it."""
        if keep_out.contains(sg.Point(agent)) or not keep_out.intersects(sg.LineString([agent, approach])):
            return approach
        there = np.arctan2(*(approach - com)[::-1])
        here = np.arctan2(*(agent - com)[::-1])
        step = np.clip((there - here + np.pi) % (2 * np.pi) - np.pi, -DETOUR_STEP, DETOUR_STEP)
        return com + DETOUR_RADIUS * np.array([np.cos(here + step), np.sin(here + step)])
