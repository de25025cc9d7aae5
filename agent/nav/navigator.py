"""The ObjectNav agent (the paper's section 3.4), stateless across tasks: all it knows of the
environment comes from the map server; per task it keeps only its trajectory trace and its plan.

Per task: a 360 deg sweep (12 turns of 30 deg, posting every frame), then plan and act until it
stops: fetch the layers around it (and around the goal objects the map is sure of) and the
goal's semantic points; the reasoner says `Explore` or `Approach` (and a landmark).
- Approach: among the remembered instances of the goal class, the one of least path length
  (Dijkstra over the planning grid, from the agent) over mean confidence; one not reachable in
  the layers yet by its straight-line distance times `detour_factor`. The choice is kept unless
  another is clearly better (`goal_switch_ratio`), and the step log says which and why. The
  value map (Eq. 3-5, `tcsm.agent.nav.planning`) picks a cell near it, or, when no navigable cell
  near it can be reached, BLOS (Eq. 7-9) picks a cell of the viewshed's proxy region.
- Explore: frontier clusters (reachable navigable cells next to open unexplored space, away from
  the trace) are ranked by expected gain (unexplored m² within `frontier_gain_radius_m`) over
  path length (plus `frontier_path_offset_m`), raised up to 1.5x towards the reasoner's landmark;
  the agent walks to the nearest cell of the best cluster and keeps it until there.
A* plans to the target; the agent walks a few steps posting each observation, then plans again.
It stops when it sees the goal close (goal pixels within `stop_distance_m`) *and confirms it*:
a look away and back (two turns, no distance) gives a second frame from the same place, and
only when that frame's own labels show the goal close too does it call stop; otherwise it counts
an unconfirmed sighting and searches on (one frame's mislabelled patch is no goal).
Arriving where memory put its goal (within `stop_distance_m - approach_margin_m`, facing it)
and not seeing it close in the current frame's own labels, it looks again (away and back); not
seeing it in that frame either, it records a *stale goal visit* (in
the step log's decisions and `TaskResult.stale_goal_visits`), leaves that object aside for the
rest of the task and searches on: the goal moved, was removed, or was a false detection.
It detects being stuck (no progress over several moves) and recovers by turning away and
blacklisting the cell it was heading for.

Memory modes: `persistent` (one map shared by every task and agent), `stateless` (the caller
gives each task a fresh map), `read-only` (query a map, never post).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from tcsm.agent.nav.body import Body, Observation, Perception
from tcsm.agent.nav.planning import (
    Grid,
    astar,
    best_cell,
    blos_value,
    cells_of,
    clearance_cost,
    distance_to_cells,
    fuse_blos,
    path_lengths,
    planning_mask,
    value_map,
)
from tcsm.agent.nav.reasoner import COMPANIONS, Decision, RuleReasoner
from tcsm.client import MapClient, TcsmError
from tcsm.schemas.api import AGENT_MIN_CONFIDENCE, AGENT_OBJECT_MIN_VOXELS
from tcsm.schemas.frame import UNLABELED, Frame

MEMORY_MODES = ("persistent", "stateless", "read-only")
SWEEP_TURNS = 12
# Metres: a remembered goal point counts as in view when the frame's depth at its pixel reaches
# to within this of it (or beyond: nothing stands in front of it).
OCCLUSION_TOLERANCE_M = 0.15
# Pixels: goal pixels this close to where a remembered goal point projects count as the goal there.
GOAL_PIXEL_SLACK_PX = 3


def perceived_frame(
    depth_m: np.ndarray,
    labels: np.ndarray,
    confidences: np.ndarray,
    label_ids: np.ndarray,
    intrinsics,
    T_W_S: np.ndarray,
    agent_id: str,
    agent_seq: int,
    stamp_s: float,
) -> Frame:
    """The frame an agent posts of what it perceived: depth in whole millimetres, the perception's
    labels (indices into its classes) as the map's ids (`label_ids`, per class), confidences as
    bytes. `tcsm eval fidelity` posts its tours through this too, so it measures what agents send.
    """
    ids = np.where(
        labels == UNLABELED, UNLABELED, label_ids[np.minimum(labels, len(label_ids) - 1)]
    ).astype(np.uint16)
    depth_mm = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)
    return Frame(
        depth=depth_mm,
        labels=ids,
        confidences=np.round(confidences * 255).astype(np.uint8),
        intrinsics=intrinsics,
        T_W_S=T_W_S,
        agent_id=agent_id,
        agent_seq=agent_seq,
        stamp_s=stamp_s,
    )


@dataclass
class TaskResult:
    goal: str
    map_id: str
    steps: int
    path_length_m: float
    stopped: bool
    goal_known_at_start: bool
    used_blos: bool
    # who had seen the goal objects known at the start
    goal_seen_by: list[str] = field(default_factory=list)
    decisions: list[str] = field(default_factory=list)
    posted: int = 0
    # Where memory put the goal and the agent, there, did not see it (x, y of each visit).
    stale_goal_visits: list[tuple[float, float]] = field(default_factory=list)
    # Remembered goals set aside from afar: their place was in view, unhidden, in frames that
    # showed no goal there, enough of them that a goal there would have been reported
    # (`check_miss_chance`) (x, y of each), so the agent did not walk to them.
    set_aside_from_afar: list[tuple[float, float]] = field(default_factory=list)
    blos_plans: int = 0  # plans whose target BLOS chose
    # Frames that showed the goal close whose confirming look (the next frame from the same
    # place) did not: the agent did not stop there.
    unconfirmed_sightings: int = 0


@dataclass
class AgentSettings:
    """How an agent senses, plans and walks (docs/SETTINGS.md lists these, from the docstrings)."""

    memory: str = "persistent"
    """`persistent`, `stateless` or `read-only` (docs/SIMULATION.md, "The agent")."""
    max_steps: int = 500
    """Step budget per task, `stop` included (Habitat's)."""
    layer_radius_m: float = 10.0
    """Half-width of the layers box fetched around the agent per plan."""
    steps_per_plan: int = 8
    """Forward steps walked before planning again (turns do not count)."""
    min_confidence: float = AGENT_MIN_CONFIDENCE
    """The confidence a goal must have in the map to be approached, and in view to stop."""
    stop_distance_m: float = 0.9
    """Stop when the goal's nearest pixels (10th percentile of horizontal range) are this close."""
    stop_pixels: int = 300
    """Goal pixels in view needed to stop."""
    approach_margin_m: float = 0.1
    """The approach aims this far inside `stop_distance_m` of the goal; standing that close, facing
    it and not seeing it close in two frames (a look away and back between them) is a *stale goal
    visit* (the goal moved, was removed, or was a false detection): recorded in the step log and the
    task's result, that object set aside for the task, the search goes on."""
    face_margin_m: float = 0.3
    """Within `stop_distance_m` plus this of a known goal point the agent turns to face it instead
    of planning."""
    face_tolerance_deg: float = 20.0
    """A goal point within this angle of the heading is faced."""
    blos: bool = True
    """Beyond-line-of-sight planning; `False` is the paper's base strategy."""
    blos_range_m: float = 3.0
    """The viewshed's range for BLOS's proxy region."""
    blos_target_points: int = 400
    """The goal's points are thinned to every (count // this)-th as the viewshed's targets."""
    lookahead_m: float = 1.0
    """Pure pursuit: aim at the farthest path cell within this, in straight free sight."""
    blind_radius_m: float = 1.4
    """Floor within this of the trace counts as free (the camera cannot see its own feet)."""
    plan_margin_m: float = 0.18
    """A*'s margin from obstacles (the body's radius); clearance costs rise within 0.3 m beyond it.
    """
    body_free_radius_m: float = 0.15
    """Planning counts this disc around the body as free, even within `plan_margin_m` of an
    obstacle."""
    frontier_opening_cells: int = 3
    """Iterations of the binary opening of unexplored space: pockets narrower than about twice this
    many cells (sparse far floor's pinholes) are no frontier."""
    explore_target_reached_m: float = 0.5
    """A frontier target chosen before is kept until the agent is this close to it."""
    explore_trace_clearance_m: float = 0.5
    """A new exploration target lies farther than this from where the agent has been."""
    blacklist_radius_m: float = 0.6
    """No target is chosen within this of a target given up on (stuck, or no path)."""
    min_object_voxels: int = AGENT_OBJECT_MIN_VOXELS
    """A goal or landmark object needs this many voxels (one-frame false detections have fewer)."""
    landmark_reached_m: float = 2.0
    """A landmark closer than this no longer pulls exploration."""
    detour_factor: float = 1.5
    """A remembered goal with no path in the layers yet ranks by its straight-line distance times
    this."""
    goal_switch_ratio: float = 0.8
    """The goal object chosen before is kept unless another's path-over-confidence is below this
    fraction of its."""
    frontier_gain_radius_m: float = 1.5
    """A frontier's expected gain counts the unexplored floor within this of it."""
    frontier_path_offset_m: float = 1.0
    """Added to a frontier's path length when ranking (a frontier at the agent's feet is not free).
    """
    min_frontier_cells: int = 6
    """Frontier clusters of fewer cells are no target."""
    check_from_afar_m: float = 3.0
    """A remembered goal whose place is in view within this range (unhidden, large in the frame) is
    checked from afar: frames with no goal pixels where it projects set it aside without walking to
    it, once a goal there would have been missed in all of them with at most `check_miss_chance`;
    `0`: off."""
    check_miss_chance: float = 0.05
    """How unlikely it must be that the perception missed a goal that is there in every look: each
    look's chance to miss is 1 - the perception's recall at that distance and size
    (`Perception.recall`), so a segmenter that misses much needs many looks (a look that shows it
    there keeps that goal from being set aside from afar for the task)."""
    assumed_recall: float = 0.63
    """The recall assumed of a perception that does not report its own (`HttpPerception`): three
    looks."""
    check_min_share: float = 0.5
    """The share of the goal's remembered points that must be in view and unhidden for a frame to
    count as a look."""
    check_min_points: int = 20
    """And at least this many of them."""
    check_min_pixels: int = 2000
    """The pixels (their box) those points must spread over: a small view may miss what is there."""


class NavAgent:
    """One agent: a body, a perception, a client to the map server."""

    def __init__(
        self,
        client: MapClient,
        body: Body,
        perception: Perception,
        *,
        agent_id: str = "robot-1",
        reasoner=None,
        settings: AgentSettings | None = None,
        on_step: Callable[[str, Observation, str], None] | None = None,
    ) -> None:
        self.client = client
        self.body = body
        self.perception = perception
        self.agent_id = agent_id
        self.reasoner = reasoner or RuleReasoner()
        self.settings = settings or AgentSettings()
        if self.settings.memory not in MEMORY_MODES:
            raise ValueError(
                f"memory must be one of {', '.join(MEMORY_MODES)}, got {self.settings.memory!r}"
            )
        self.on_step = on_step
        # unique across runs: a retry is the only repeat
        self.agent_seq = int(time.time() * 1000) * 100
        self._label_ids: dict[str, np.ndarray] = {}
        self._segmented: tuple = (None, None, None)

    # ------------------------------------------------------------------ one task
    def run_task(self, goal: str, map_id: str) -> TaskResult:
        s = self.settings
        if goal not in self.perception.classes:
            raise ValueError(f"the goal {goal!r} is not a class the perception knows")
        self._map_id = map_id
        self._goal = goal
        self._trace: list[np.ndarray] = []
        self._blacklist: list[np.ndarray] = []
        # goal objects that were not there when the agent looked
        self._rejected: list[np.ndarray] = []
        self._explore_target: np.ndarray | None = None
        self._goal_choice_xy: np.ndarray | None = None  # the remembered goal object headed for
        self._heading_for: GoalChoice | None = None  # its choice, checked from afar on the way
        self._missed_chance = 1.0  # the chance a goal there was missed in every look since
        # remembered goals a look from afar showed: never set aside
        self._seen_there: list[np.ndarray] = []
        self._checked: Observation | None = None  # the last frame checked (a frame counts once)
        start_steps = self._start_steps = self.body.steps
        known = self._confident_objects(goal)
        result = TaskResult(
            goal,
            map_id,
            0,
            0.0,
            False,
            bool(known),
            False,
            goal_seen_by=sorted({a for o in known for a in o.agents}),
        )
        start_length = self.body.path_length_m
        observation = self._observe(result)
        for _ in range(SWEEP_TURNS):
            if self._sees_goal_close(observation):
                break
            observation = self._step("turn_left", result)
        while self.body.steps - start_steps < s.max_steps - 1:
            if self._sees_goal_close(observation):
                observation, confirmed = self._confirm(observation, result)
                if confirmed:
                    self.body.act("stop")
                    result.stopped = True
                    break
                continue
            observation = self._plan_and_walk(observation, result, start_steps)
        result.steps = self.body.steps - start_steps
        result.path_length_m = self.body.path_length_m - start_length
        return result

    # ------------------------------------------------------------------ sensing and posting
    def _observe(self, result: TaskResult) -> Observation:
        observation = self.body.observe()
        self._trace.append(observation.xy.copy())
        self._last = observation
        if self.settings.memory != "read-only":
            self._post(observation, *self._segment(observation))
            result.posted += 1
        return observation

    def _segment(self, observation: Observation) -> tuple[np.ndarray, np.ndarray]:
        """The perception's labels of an observation, once per observation (posting and the stop
        check share them: segmenting costs tens of ms, and a noisy segmenter would disagree)."""
        if self._segmented[0] is not observation:
            self._segmented = (observation, *self.perception.segment(observation))
        return self._segmented[1], self._segmented[2]

    def _step(self, action: str, result: TaskResult) -> Observation:
        """Act and observe; within the step budget only (one step is kept for `stop`)."""
        if self.body.steps - self._start_steps >= self.settings.max_steps - 1:
            return self._last
        self.body.act(action)
        observation = self._observe(result)
        if self.on_step:
            self.on_step(action, observation, result.decisions[-1] if result.decisions else "sweep")
        return observation

    def _post(self, observation: Observation, labels: np.ndarray, confidences: np.ndarray) -> None:
        frame = perceived_frame(
            observation.depth_m,
            labels,
            confidences,
            self._label_table(),
            observation.intrinsics,
            observation.T_W_S,
            self.agent_id,
            self.agent_seq,
            time.time(),
        )
        self.agent_seq += 1
        self.client.post_frame(self._map_id, frame)

    def _label_table(self) -> np.ndarray:
        """The map's class ids of the perception's classes (registered once per map)."""
        table = self._label_ids.get(self._map_id)
        if table is None:
            ids = self.client.register_labels(self._map_id, list(self.perception.classes))
            table = np.array([ids[c] for c in self.perception.classes], np.uint16)
            self._label_ids[self._map_id] = table
        return table

    def _sees_goal_close(self, observation: Observation) -> bool:
        labels, confidences = self._segment(observation)
        goal = self.perception.classes.index(self._goal)
        mask = (
            (labels == goal)
            & (confidences >= self.settings.min_confidence)
            & (observation.depth_m > 0)
        )
        if mask.sum() < self.settings.stop_pixels:
            return False
        # Horizontal range, not z-depth: seen at an angle, a thing is farther than its depth.
        k = observation.intrinsics
        _, u = np.nonzero(mask)
        ranges = observation.depth_m[mask] * np.sqrt(1.0 + ((u - k.cx) / k.fx) ** 2)
        return float(np.percentile(ranges, 10)) <= self.settings.stop_distance_m

    def _confirm(self, observation: Observation, result: TaskResult) -> tuple[Observation, bool]:
        """The goal was seen close: look away and back (two turns, no distance walked) and say
        whether the frame from the same place shows it close too, with its own labels."""
        result.decisions.append("confirm")
        again = self._look_away_and_back(observation, result)
        if again is None:  # out of budget: no second look, no stop
            return self._last, False
        if self._sees_goal_close(again):
            return again, True
        result.unconfirmed_sightings += 1
        result.decisions.append("unconfirmed sighting")
        return again, False

    def _look_away_and_back(
        self, observation: Observation, result: TaskResult
    ) -> Observation | None:
        """A second frame from the same place: a turn away and one back (two steps, no distance);
        None when the step budget has no room for it."""
        looked = self._step("turn_left", result)
        again = self._step("turn_right", result)
        return None if looked is observation or again is looked else again

    def _set_aside_from_afar(self, observation: Observation, result: TaskResult) -> bool:
        """Check the remembered goal headed for in this frame; True when it is set aside now:
        its place was in view in frames with no goal pixels there, as many as it takes that a goal
        there would have been missed in all with at most `check_miss_chance`. Most of a
        persistent agent's loss is walking to a remembered goal that is not there (moved,
        removed, a false detection); seen from afar, it costs no walk. The frames posted meanwhile
        are what let a map with free-space decay forget it."""
        s = self.settings
        if not s.check_from_afar_m or observation is self._checked:
            return False
        self._checked = observation
        where = self._heading_for.centroid_xy
        if any(np.linalg.norm(where - seen) <= 0.5 for seen in self._seen_there):
            return False
        look = self._goal_absent_in_view(observation, self._heading_for.points)
        if look is None:
            return False  # not a look: out of view, hidden, too small or too far
        absent, recall = look
        if not absent:
            # Seen there once: misses after are the segmenter's (it misses a share of what it
            # sees, so a run of misses comes along any long approach); the walk decides.
            self._seen_there.append(where)
            self._missed_chance = 1.0
            return False
        self._missed_chance *= 1.0 - recall
        if self._missed_chance > s.check_miss_chance:
            return False
        self._rejected.append(where)
        self._goal_choice_xy = self._heading_for = None
        self._missed_chance = 1.0
        result.set_aside_from_afar.append((float(where[0]), float(where[1])))
        result.decisions.append("set aside from afar")
        return True

    def _goal_absent_in_view(
        self, observation: Observation, points_W: np.ndarray
    ) -> tuple[bool, float] | None:
        """Whether this frame shows the remembered goal points' place without the goal (True, ...),
        with it (False, ...), or is no look at it (None): fewer than `check_min_share` of them (or
        `check_min_points`) in view beyond `stop_distance_m` and within `check_from_afar_m`,
        unhidden (the frame's depth reaches them), or spread over fewer than `check_min_pixels`.
        With it, the perception's recall of a goal there, at that distance and size."""
        s, k, T_W_S = self.settings, observation.intrinsics, observation.T_W_S
        p_S = (np.asarray(points_W, float) - T_W_S[:3, 3]) @ T_W_S[:3, :3]  # R^T (p_W - t)
        z = p_S[:, 2]
        ahead = (z > s.stop_distance_m) & (z <= s.check_from_afar_m)
        enough = max(s.check_min_points, int(np.ceil(s.check_min_share * len(points_W))))
        if ahead.sum() < enough:
            return None
        p_S, z = p_S[ahead], z[ahead]
        u = np.round(k.fx * p_S[:, 0] / z + k.cx).astype(np.int64)
        v = np.round(k.fy * p_S[:, 1] / z + k.cy).astype(np.int64)
        inside = (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        u, v, z = u[inside], v[inside], z[inside]
        depth = observation.depth_m[v, u]
        unhidden = np.isfinite(depth) & (depth > 0) & (depth >= z - OCCLUSION_TOLERANCE_M)
        if unhidden.sum() < enough:
            return None
        u, v = u[unhidden], v[unhidden]
        pixels = (int(u.max() - u.min()) + 1) * (int(v.max() - v.min()) + 1)
        if pixels < s.check_min_pixels:
            return None
        labels, confidences = self._segment(observation)
        goal = self.perception.classes.index(self._goal)
        near_goal = ndimage.binary_dilation(
            (labels == goal) & (confidences >= s.min_confidence), iterations=GOAL_PIXEL_SLACK_PX
        )
        known = getattr(self.perception, "recall", None)
        recall = (
            known(self._goal, float(np.median(z[unhidden])), pixels) if known is not None else None
        )
        return not bool(near_goal[v, u].any()), s.assumed_recall if recall is None else recall

    def _semantic_points(self, label: str) -> tuple[np.ndarray, float]:
        """A class's semantic points in the map and their best confidence (0 when none)."""
        try:
            cloud = self.client.semantic(
                self._map_id, label, min_confidence=self.settings.min_confidence
            )
        except TcsmError as error:
            if error.status == 404:  # the label is not registered yet: nothing known
                return np.zeros((0, 3)), 0.0
            raise
        points = cloud["points_W"]
        return points, float(cloud["confidence"].max()) if len(points) else 0.0

    # ------------------------------------------------------------------ planning
    def _plan_and_walk(
        self, observation: Observation, result: TaskResult, start_steps: int
    ) -> Observation:
        """One plan: the map around the body, the goal to head for (or a frontier to explore), the
        path there, and the walk along it (or a turn next to the goal, or a recovery)."""
        xy = observation.xy
        objects = self._goal_objects()
        around = self._surroundings(xy, objects)
        points, goal_confidence = self._semantic_points(self._goal)
        classes = self._classes_in_map(goal_confidence)
        decision: Decision = self.reasoner.decide(self._goal, classes)
        choice = self._head_for(decision, objects, points, around, xy)
        if choice is not None and self._set_aside_from_afar(observation, result):
            return observation  # plan again without it
        target = None
        if choice is not None:
            acted, step = self._next_to_goal(choice, observation, result)
            if acted:
                return step
            target = self._goal_target(choice, around, result)
        if target is None:
            target = self._exploration_target(decision, classes, around, xy, result)
        if target is None:
            return self._recover(result, "no target")
        grid = around.grid
        margin_m = self.settings.plan_margin_m
        cost = clearance_cost(around.obstacle, grid.resolution_m, margin_m=margin_m)
        path = astar(around.walkable, around.here, target, cost=cost)
        if path is None or len(path) < 2:
            self._blacklist.append(grid.center(target))
            return self._recover(result, "no path")
        return self._walk(grid, around.walkable, path, result, start_steps, grid.center(target))

    def _goal_objects(self) -> list:
        """The goal objects the map is sure of (not found missing before): the layers cover them
        too, so that their path lengths can be compared."""
        return [
            o
            for o in self._confident_objects(self._goal)
            if all(np.linalg.norm(np.asarray(o.centroid_W[:2]) - r) > 1.0 for r in self._rejected)
        ]

    def _surroundings(self, xy: np.ndarray, objects: list) -> Surroundings:
        """The map's layers around the body (and the given objects), and what planning makes of
        them."""
        s = self.settings
        box = _layers_box(xy, s.layer_radius_m, objects)
        layers = self.client.layers(self._map_id, box)
        grid = Grid.from_answer(layers)
        obstacle = layers["obstacle"] | layers["wall"]
        here = grid.cell(xy)
        trace = cells_of(np.array(self._trace), grid)
        # The camera cannot see the floor within about 1.4 m of itself: around where the body has
        # been, what holds no obstacle is taken as floor (collisions and the stuck check catch the
        # rest).
        assumed = (distance_to_cells(trace, grid.resolution_m) <= s.blind_radius_m) & ~obstacle
        navigable = layers["navigable"] | assumed
        # Sparse far floor leaves pinholes that are not worth a trip: only open unexplored space
        # counts.
        unexplored = ndimage.binary_opening(
            ~layers["explored"] & ~assumed, iterations=s.frontier_opening_cells
        )
        frontier = navigable & ndimage.binary_dilation(unexplored)
        # A* keeps the body's radius and a little from obstacles; the value map's mask is th_obs.
        free = planning_mask(navigable, obstacle, grid.resolution_m, s.plan_margin_m) | _disc(
            grid, xy, s.body_free_radius_m
        )
        # 4-connected: every cell of the component is then reachable by A*, which cuts no corners.
        components, _ = ndimage.label(free)
        reachable = (
            components == components[here] if grid.contains(here) and components[here] else free
        )
        walkable = reachable | _disc(grid, xy, s.body_free_radius_m)
        path_m = path_lengths(walkable, here, grid.resolution_m)
        # Cells given up on (stuck or unreachable before) are no target, but paths may cross them.
        wanted = reachable.copy()
        for bad in self._blacklist:
            wanted &= ~_disc(grid, bad, s.blacklist_radius_m)
        return Surroundings(
            box,
            grid,
            here,
            obstacle,
            trace,
            unexplored,
            frontier,
            reachable,
            walkable,
            path_m,
            wanted,
        )

    def _head_for(
        self,
        decision: Decision,
        objects: list,
        points: np.ndarray,
        around: Surroundings,
        xy: np.ndarray,
    ) -> GoalChoice | None:
        """The remembered goal to head for, if the reasoner says approach and the map has one."""
        choice = None
        if decision.action == "Approach" and len(points):
            choice = self._choose_goal(
                objects, points, around.grid, around.path_m, around.wanted, xy
            )
        if (
            choice is None
            or self._heading_for is None
            or np.linalg.norm(choice.centroid_xy - self._heading_for.centroid_xy) > 0.5
        ):
            self._missed_chance = 1.0  # a new goal to check (or none)
        self._heading_for = choice
        return choice

    def _next_to_goal(
        self, choice: GoalChoice, observation: Observation, result: TaskResult
    ) -> tuple[bool, Observation | None]:
        """Next to the chosen goal: face it, or look again where it does not show close; whether
        it acted, and the observation after. Not next to it (or facing it, close): no action."""
        s, xy = self.settings, observation.xy
        points = choice.points
        nearest = points[np.argmin(np.linalg.norm(points[:, :2] - xy, axis=1))]
        if np.linalg.norm(nearest[:2] - xy) > s.stop_distance_m + s.face_margin_m:
            return False, None
        # Next to it: face it, and the stop check decides; facing it and not seeing it
        # close means the map's goal there was a false detection: look elsewhere.
        heading = math.atan2(nearest[1] - xy[1], nearest[0] - xy[0])
        turn = (heading - observation.yaw_rad + math.pi) % (2 * math.pi) - math.pi
        if abs(turn) > math.radians(s.face_tolerance_deg):
            result.decisions.append("face")
            return True, self._step("turn_left" if turn > 0 else "turn_right", result)
        if np.linalg.norm(
            nearest[:2] - xy
        ) > s.stop_distance_m - s.approach_margin_m or self._sees_goal_close(observation):
            return False, None
        # Where memory put the goal, facing it, and this frame's own labels do not show
        # it close. One frame can miss what is there: look again from here first.
        result.decisions.append("look again")
        again = self._look_away_and_back(observation, result)
        if again is None or self._sees_goal_close(again):
            return True, again or self._last  # there after all: the stop check confirms it
        # Twice not there: the goal moved, was removed, or was a false detection.
        # Record the visit and search on; the frames posted from here are what let a
        # map with free-space decay forget it.
        where = points[:, :2].mean(axis=0)
        self._rejected.append(where)
        self._goal_choice_xy = None
        result.stale_goal_visits.append((float(where[0]), float(where[1])))
        result.decisions.append("stale goal visit")
        return True, self._step("turn_left", result)

    def _goal_target(
        self, choice: GoalChoice, around: Surroundings, result: TaskResult
    ) -> tuple[int, int] | None:
        """The cell to walk to for the chosen goal: near it (Eq. 3-5), or, when no reachable cell
        is near it, in its viewshed (BLOS, Eq. 7-9; the base strategy explores on instead)."""
        s, grid, points = self.settings, around.grid, choice.points
        if choice.near.any():
            values = value_map(
                grid, around.obstacle, semantic=cells_of(points, grid), trajectory=None
            )
            result.decisions.append(f"approach ({choice.why()})")
            return best_cell(values, choice.near)
        if not s.blos:
            return None
        targets = points[:: max(1, len(points) // s.blos_target_points)]
        shed = self.client.viewshed(self._map_id, targets, s.blos_range_m, box=around.box)
        proxy = shed["visible"] & around.wanted
        if not proxy.any():
            return None
        v_blos = blos_value(grid, proxy, points[:, :2].mean(axis=0), choice.confidence)
        values = fuse_blos(v_blos, grid, around.obstacle, trajectory=around.trace)
        result.used_blos = True
        result.blos_plans += 1
        result.decisions.append(f"blos ({choice.why()})")
        return best_cell(values, proxy)

    def _exploration_target(
        self,
        decision: Decision,
        classes: dict[str, float],
        around: Surroundings,
        xy: np.ndarray,
        result: TaskResult,
    ) -> tuple[int, int] | None:
        """The cell to explore towards: the frontier chosen before while it still is one, else a
        new frontier, else the value map's best cell (Eq. 3-5)."""
        s, grid = self.settings, around.grid
        intuition = self._intuition(decision, classes, xy)
        kept = self._explore_target
        if (
            kept is not None
            and np.linalg.norm(kept - xy) > s.explore_target_reached_m
            and grid.contains(grid.cell(kept))
            and around.wanted[grid.cell(kept)]
            and around.frontier[grid.cell(kept)]
        ):
            result.decisions.append("explore (the frontier chosen before)")
            return grid.cell(kept)  # keep walking to the frontier chosen before: no dithering
        away = distance_to_cells(around.trace, grid.resolution_m) > s.explore_trace_clearance_m
        target, why = self._choose_frontier(
            grid,
            around.frontier & around.wanted & away,
            around.unexplored,
            around.path_m,
            xy,
            intuition,
        )
        if target is None:  # no frontier left to walk to: the value map's best cell (Eq. 3-5)
            values = value_map(
                grid,
                around.obstacle,
                frontier=around.frontier & around.reachable,
                trajectory=around.trace,
                intuition=intuition,
            )
            candidates = around.wanted & away
            target = best_cell(values, candidates if candidates.any() else around.wanted)
            why = "no frontier: the value map's best cell"
        self._explore_target = None if target is None else grid.center(target)
        result.decisions.append(f"explore ({why})")
        return target

    def _intuition(self, decision: Decision, classes: dict[str, float], xy: np.ndarray):
        """The reasoner's landmark as a direction from the body (Eq. 5's V_intu), or None."""
        landmark_label = decision.landmark
        if not (landmark_label and landmark_label in classes and landmark_label != self._goal):
            return None
        landmark = self._landmark_xy(decision.landmark, xy)
        if landmark is None:
            return None
        direction = landmark - xy
        return xy, direction / np.linalg.norm(direction)

    def _choose_goal(
        self,
        objects: list,
        points: np.ndarray,
        grid: Grid,
        path_m: np.ndarray,
        wanted: np.ndarray,
        xy: np.ndarray,
    ) -> GoalChoice | None:
        """The remembered goal object to head for: least path length over mean confidence (the
        one chosen before unless another is clearly better); None when the map is sure of none."""
        s = self.settings
        reach_m = s.stop_distance_m - s.approach_margin_m
        options = []
        for o in objects:
            low, high = np.asarray(o.bbox_min_W) - 0.05, np.asarray(o.bbox_max_W) + 0.05
            mine = points[np.all((points >= low) & (points <= high), axis=1)]
            if not len(mine):
                continue
            near = _within(cells_of(mine, grid), reach_m, grid.resolution_m) & wanted
            length = float(path_m[near].min()) if near.any() else math.inf
            centroid = np.asarray(o.centroid_W[:2], float)
            # Not reachable in the layers (yet): the straight line, with a detour, stands in.
            estimate = (
                length
                if math.isfinite(length)
                else s.detour_factor * float(np.linalg.norm(centroid - xy))
            )
            confidence = max(float(o.mean_confidence), 1e-3)
            options.append(
                GoalChoice(
                    mine, centroid, near, length, confidence, estimate / confidence, len(objects)
                )
            )
        if not options:
            return None
        best = min(options, key=lambda c: c.cost)
        if self._goal_choice_xy is not None:
            before = [
                c for c in options if np.linalg.norm(c.centroid_xy - self._goal_choice_xy) <= 0.5
            ]
            if before and best.cost >= s.goal_switch_ratio * before[0].cost:
                best = before[0]
        self._goal_choice_xy = best.centroid_xy
        return best

    def _choose_frontier(
        self,
        grid: Grid,
        frontier: np.ndarray,
        unexplored: np.ndarray,
        path_m: np.ndarray,
        xy: np.ndarray,
        intuition,
    ) -> tuple[tuple[int, int] | None, str]:
        """The nearest cell of the frontier cluster of best expected gain (unexplored m² near it)
        over path length, raised towards the intuition direction; (None, why) when there is none."""
        s = self.settings
        r = grid.resolution_m
        reached = frontier & np.isfinite(path_m)
        labels, count = ndimage.label(reached, structure=np.ones((3, 3), bool))
        if count == 0:
            return None, "no frontier"
        index = np.arange(1, count + 1)
        sizes = ndimage.sum_labels(reached, labels, index)
        width = 2 * int(round(s.frontier_gain_radius_m / r)) + 1
        # Per cell, the unexplored area in the square around it; a cluster's gain is their mean
        # times the cluster's length in cells (its cells' share of that area, roughly).
        around_m2 = (
            ndimage.uniform_filter(unexplored.astype(np.float32), size=width) * (width * r) ** 2
        )
        gain_m2 = ndimage.mean(around_m2, labels, index) * np.sqrt(sizes)
        length_m = ndimage.minimum(path_m, labels, index)
        positions = ndimage.minimum_position(path_m, labels, index)
        utility = gain_m2 / (np.asarray(length_m) + s.frontier_path_offset_m)
        if intuition is not None:
            origin, direction = intuition
            centres = grid.center(np.asarray(positions))
            offsets = centres - origin
            norms = np.maximum(np.linalg.norm(offsets, axis=1), 1e-9)
            utility *= 1.0 + 0.5 * np.clip(offsets @ direction / norms, 0.0, 1.0)
        utility[sizes < s.min_frontier_cells] = -np.inf
        k = int(np.argmax(utility))
        if not np.isfinite(utility[k]):
            return None, "no frontier"
        return tuple(
            int(v) for v in positions[k]
        ), f"frontier of {gain_m2[k]:.0f} m² at {length_m[k]:.1f} m"

    def _landmark_xy(self, label: str, xy: np.ndarray) -> np.ndarray | None:
        """Where the nearest landmark object the map is sure of lies, if it is farther than
        `landmark_reached_m`: a landmark is a direction to explore in until the agent is there
        (a false detection next to the agent would otherwise hold it circling)."""
        s = self.settings
        centres = [np.asarray(o.centroid_W[:2]) for o in self._confident_objects(label)]
        far = [c for c in centres if np.linalg.norm(c - xy) > s.landmark_reached_m]
        return min(far, key=lambda c: np.linalg.norm(c - xy)) if far else None

    def _confident_objects(self, label: str) -> list:
        """The map's objects of a class with `min_confidence` and `min_object_voxels` (none when
        the label is not registered yet)."""
        try:
            objects = self.client.objects(
                self._map_id, label, min_confidence=self.settings.min_confidence
            ).objects
        except TcsmError as error:
            if error.status == 404:
                return []
            raise
        return [o for o in objects if o.voxels >= self.settings.min_object_voxels]

    def _classes_in_map(self, goal_confidence: float) -> dict[str, float]:
        """The best confidence the map holds for the goal (asked already) and its usual
        companions (the classes the reasoner weighs), from their semantic clouds."""
        best = {self._goal: goal_confidence} if goal_confidence > 0 else {}
        per_class = self.client.stats(self._map_id).per_class
        for label in COMPANIONS.get(self._goal, ()):
            if per_class.get(label):
                _, confidence = self._semantic_points(label)
                if confidence > 0:
                    best[label] = confidence
        return best

    def _walk(
        self, grid: Grid, free: np.ndarray, path, result: TaskResult, start_steps: int, target_xy
    ) -> Observation:
        """Follow the path: aim at the farthest path cell within `lookahead_m` that a straight
        line over free cells reaches (pure pursuit), turn while that aim is more than half a turn
        off the heading, else step. Only steps count against `steps_per_plan`: a plan is not
        dropped halfway through turning to it."""
        s = self.settings
        observation = self._last
        moves = turns = moves_without_progress = 0
        steps_before = self.body.steps
        while moves < s.steps_per_plan and turns < SWEEP_TURNS:
            if self.body.steps - start_steps >= s.max_steps - 1 or self._sees_goal_close(
                observation
            ):
                return observation
            if self._heading_for is not None and self._set_aside_from_afar(observation, result):
                return observation  # plan again without it
            xy = observation.xy
            if np.linalg.norm(grid.center(path[-1]) - xy) < 0.2:
                break  # arrived
            aim = _lookahead(grid, free, path, xy, s.lookahead_m, s.body_free_radius_m)
            heading = math.atan2(aim[1] - xy[1], aim[0] - xy[0])
            turn = (heading - observation.yaw_rad + math.pi) % (2 * math.pi) - math.pi
            # Half a 30 deg turn plus a little: one turn more would leave the aim as far off on the
            # other side.
            if abs(turn) > math.radians(16):
                observation = self._step("turn_left" if turn > 0 else "turn_right", result)
                turns += 1
                continue
            before = observation.xy.copy()
            observation = self._step("move_forward", result)
            moves += 1
            if np.linalg.norm(observation.xy - before) < 0.05:
                moves_without_progress += 1
                if moves_without_progress >= 3:
                    self._blacklist.append(np.asarray(target_xy))
                    return self._recover(result, "stuck")
                # Blocked: side-step (turn one way, then the other next time, and move), then go on.
                side = "turn_left" if moves_without_progress % 2 else "turn_right"
                observation = self._step(side, result)
                observation = self._step("move_forward", result)
        if self.body.steps == steps_before:  # there already: never plan the same cell twice
            self._blacklist.append(np.asarray(target_xy))
            if not self._sees_goal_close(observation):
                return self._step("turn_left", result)
        return observation

    def _recover(self, result: TaskResult, why: str) -> Observation:
        """Stuck or nowhere to go: turn around and take a step."""
        result.decisions.append(f"recover ({why})")
        observation = self._last
        for action in ("turn_left",) * 3 + ("move_forward",) * 2:
            if self.body.steps - self._start_steps >= self.settings.max_steps - 1:
                break
            observation = self._step(action, result)
        return observation


def _lookahead(
    grid: Grid,
    free: np.ndarray,
    path,
    xy: np.ndarray,
    lookahead_m: float,
    body_free_radius_m: float,
) -> np.ndarray:
    """The farthest cell of the path, past the one nearest the body, within `lookahead_m` of xy
    that a straight line over free cells reaches from the body (the next path cell when none
    does). The first `body_free_radius_m` of the line are not checked: the body itself may stand
    within the planning margin."""
    centres = grid.center(np.asarray(path))
    nearest = int(np.argmin(np.linalg.norm(centres - xy, axis=1)))
    aim = centres[min(nearest + 1, len(path) - 1)]
    for centre in centres[nearest + 1 :]:
        length = float(np.linalg.norm(centre - xy))
        if length > lookahead_m:
            break
        if length <= body_free_radius_m:
            aim = centre
            continue
        t = np.linspace(
            body_free_radius_m / length, 1.0, max(2, int(length / (grid.resolution_m / 2)) + 1)
        )
        ij = np.floor((xy + t[:, None] * (centre - xy) - grid.origin) / grid.resolution_m).astype(
            int
        )
        inside = (
            (ij[:, 0] >= 0)
            & (ij[:, 0] < grid.shape[0])
            & (ij[:, 1] >= 0)
            & (ij[:, 1] < grid.shape[1])
        )
        if inside.all() and free[ij[:, 0], ij[:, 1]].all():
            aim = centre
    return aim


def _disc(grid: Grid, xy, radius_m: float) -> np.ndarray:
    gx, gy = grid.centres()
    return (gx - xy[0]) ** 2 + (gy - xy[1]) ** 2 <= radius_m**2


@dataclass
class GoalChoice:
    """A remembered goal object the agent may head for, and why."""

    points: np.ndarray  # its semantic points
    centroid_xy: np.ndarray
    near: np.ndarray  # wanted cells from which it can be reached (stop distance less the margin)
    path_m: float  # path length to the nearest of them (inf: none in the layers)
    confidence: float  # its mean confidence
    cost: float  # path length (or detoured straight line) over confidence: the least is chosen
    known: int  # goal objects the map is sure of

    def why(self) -> str:
        path = (
            f"path {self.path_m:.1f} m"
            if math.isfinite(self.path_m)
            else "no path in the layers yet"
        )
        return (
            f"the goal at ({self.centroid_xy[0]:.1f}, {self.centroid_xy[1]:.1f}): {path}, "
            f"confidence {self.confidence:.2f}, best of {self.known} known"
        )


@dataclass
class Surroundings:
    """The map around the body as one plan sees it: the layers' grid and the cell masks made from
    them."""

    box: tuple[float, float, float, float]  # the layers' box in x-y (world, metres)
    grid: Grid
    here: tuple[int, int]  # the body's cell
    obstacle: np.ndarray  # obstacle or wall
    trace: np.ndarray  # the cells the body has been in
    unexplored: np.ndarray  # open unexplored space (pinholes opened away)
    frontier: np.ndarray  # navigable cells next to unexplored space
    reachable: np.ndarray  # the free cells A* reaches from the body
    walkable: np.ndarray  # reachable, and the body's own disc
    path_m: np.ndarray  # path length from the body to every cell (inf: none)
    wanted: np.ndarray  # reachable cells not given up on: the targets allowed


def _layers_box(
    xy: np.ndarray, radius_m: float, objects: list
) -> tuple[float, float, float, float]:
    """The square of `radius_m` around the agent, grown to hold the given objects (1.5 m around
    each)."""
    low, high = xy - radius_m, xy + radius_m
    for o in objects:
        low = np.minimum(low, np.asarray(o.bbox_min_W[:2]) - 1.5)
        high = np.maximum(high, np.asarray(o.bbox_max_W[:2]) + 1.5)
    return float(low[0]), float(low[1]), float(high[0]), float(high[1])


def _within(mask: np.ndarray, radius_m: float, resolution_m: float) -> np.ndarray:
    """The cells within `radius_m` of a cell of `mask` (a distance transform of its window only)."""
    out = np.zeros(mask.shape, bool)
    cells = np.argwhere(mask)
    if not len(cells):
        return out
    pad = int(math.ceil(radius_m / resolution_m)) + 1
    lo = np.maximum(cells.min(axis=0) - pad, 0)
    hi = np.minimum(cells.max(axis=0) + pad + 1, mask.shape)
    window = mask[lo[0] : hi[0], lo[1] : hi[1]]
    out[lo[0] : hi[0], lo[1] : hi[1]] = (
        ndimage.distance_transform_edt(~window) * resolution_m <= radius_m
    )
    return out
