"""The designs of `tcsm eval`'s experiments: their sizes (`Size`, `SIZES`) and their units.

A *unit* is what must run in order against one map server: a sequence of tasks in one scene under
one condition (a memory mode, an update rule and gamma, a strategy, a number of agents, a
perception preset, a free-space update, a changing house). `units(experiment, size)` lists an
experiment's units; `tcsm.agent.eval.cli` runs them.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass

from tcsm.schemas.voxels import DEFAULT_GAMMA, DEFAULT_RULE, FREE_SPACE_MODES

EXPERIMENTS = ("psm", "memory-size", "multi-agent", "ablation", "gamma", "dynamic", "blos")


@dataclass(frozen=True)
class Size:
    """How big each experiment is."""

    scenes: tuple[str, ...]
    seeds: tuple[int, ...]
    tasks: int  # tasks per sequence (psm, ablation, gamma) and per agent count (multi-agent)
    max_steps: int
    memory_sizes: tuple[int, ...]
    held_out: int
    agent_counts: tuple[int, ...]
    gammas: tuple[float, ...]
    presets: tuple[str, ...]
    factorial_scenes: int = 1
    perception: str = "good"
    dynamic_tasks: int = 8  # tasks per sequence in a changing house (dynamic)
    # objects moved, removed, added between two tasks (dynamic)
    changes: tuple[int, int, int] = (2, 1, 1)
    # dynamic's step budget, when not max_steps (smoke: CI's time)
    dynamic_max_steps: int | None = None
    # perception presets the ablation runs under besides `perception`
    ablation_presets: tuple[str, ...] = ()
    dynamic_scenes: tuple[str, ...] | None = None  # dynamic's houses, when not scenes
    blos_tasks: int = 4  # BLOS scenarios per house (blos: `tcsm.agent.sim.episodes.blos_episodes`)


SIZES = {
    # CI's smoke run: every experiment, a few short episodes.
    "smoke": Size(
        scenes=("seed:3",),
        seeds=(0,),
        tasks=1,
        max_steps=25,
        memory_sizes=(0, 1),
        held_out=1,
        agent_counts=(1, 2),
        gammas=(0.2, 0.8),
        presets=("good",),
        dynamic_tasks=2,
        dynamic_max_steps=15,
        blos_tasks=1,
    ),
    # `--quick`: the paper's regime at a size this machine runs (issue 33, docs/RESULTS.md "The
    # HM3D regime"): large homes (HM3D's scale) furnished as HM3D's are (clutter, sizes, goals
    # hidden behind tall furniture: `seed:N:hm3d`), HM3D's episode rules (500 steps, a stop within
    # 1 m of a viewpoint), hm3d-like perception, calibrated on the stateless agent alone to HM3D's
    # stateless SR. The ablation under noisy perception too is `--full`'s (its failures run the
    # whole 500 steps: within the hour, the quick set cannot hold it). `dynamic` stays in the
    # apartments it was measured in (issue 17).
    "quick": Size(
        scenes=("seed:0:hm3d", "seed:1:hm3d", "seed:2:hm3d", "seed:3:hm3d"),
        seeds=(0,),
        tasks=6,
        max_steps=500,
        memory_sizes=(0, 1, 3, 6),
        held_out=3,
        agent_counts=(1, 2, 4),
        gammas=(0.2, 0.8),
        presets=("hm3d-like", "noisy"),
        perception="hm3d-like",
        factorial_scenes=1,
        dynamic_tasks=8,
        dynamic_scenes=("seed:3", "seed:1"),
        dynamic_max_steps=300,
    ),
    # `--full`: the paper's grid, for a bigger machine (hours on 2 cores).
    "full": Size(
        scenes=tuple(f"seed:{k}:hm3d" for k in range(8)),
        seeds=(0, 1, 2),
        tasks=10,
        max_steps=500,
        memory_sizes=(0, 1, 5, 10, 20, 40),
        held_out=10,
        agent_counts=(1, 2, 4),
        gammas=(0.2, 0.4, 0.6, 0.8),
        presets=("good", "glee-like", "hm3d-like", "noisy"),
        perception="hm3d-like",
        ablation_presets=("noisy",),
        factorial_scenes=5,
        dynamic_tasks=12,
        dynamic_scenes=("seed:1", "seed:3", "seed:4", "seed:5", "seed:6"),
    ),
}


@dataclass(frozen=True)
class Unit:
    experiment: str
    condition: str  # the row of the experiment's table
    scene: str
    seed: int
    memory: str = "persistent"
    rule: str = DEFAULT_RULE
    gamma: float = DEFAULT_GAMMA
    blos: bool = True
    agents: int = 1
    perception: str = "good"
    tasks: int = 4  # per agent
    max_steps: int = 300
    memory_sizes: tuple[int, ...] = ()
    held_out: int = 0
    assets: str | None = None  # ProcTHOR's asset database, for a ProcTHOR house
    free_space: str = "off"  # the map's free-space update (FREE_SPACE_MODES)
    # (moved, removed, added) between two tasks: a changing house (dynamic)
    changes: tuple[int, ...] = ()
    # "tasks": task sequences; "blos": BLOS scenarios (blos_episodes), a map each
    episode_set: str = "tasks"

    @property
    def key(self) -> str:
        """Names the unit and its every parameter: a unit run with other settings is another
        unit."""
        # Parameters added after results were first recorded enter the key only when set, so the
        # units of earlier runs keep their keys and a rerun in their --out resumes them.
        parameters = {k: v for k, v in asdict(self).items() if not (k in _LATER and v == _LATER[k])}
        digest = hashlib.sha1(json.dumps(parameters, sort_keys=True).encode()).hexdigest()[:8]
        return f"{self.experiment}|{self.condition}|{self.scene}|{self.seed}|{digest}"

    @property
    def run_key(self) -> str:
        """What the unit runs, whatever experiment and row it stands for: two units with the same
        run key (psm's persistent row and the ablation's weighted / BLOS / persistent in the same
        house, say) are run once and recorded under both."""
        parameters = {k: v for k, v in asdict(self).items() if k not in ("experiment", "condition")}
        return json.dumps(parameters, sort_keys=True)

    @property
    def map_prefix(self) -> str:
        return "eval-" + hashlib.sha1(self.key.encode()).hexdigest()[:12]

    @property
    def episodes(self) -> int:
        if self.experiment == "memory-size":
            return max(self.memory_sizes) + self.held_out * len(self.memory_sizes)
        return self.tasks * self.agents


_LATER = {"free_space": "off", "changes": (), "episode_set": "tasks"}


def units(
    experiment: str, size: Size, perception: str | None = None, assets: str | None = None
) -> list[Unit]:
    """The units of one experiment at one size. `psm` runs in every scene; memory-size and the
    factorial designs (multi-agent, ablation, gamma) in the first `factorial_scenes`; `dynamic` in
    `dynamic_scenes` (default: every scene); `blos` in every scene."""
    preset = perception or size.perception
    scenes = size.scenes if experiment in ("psm", "blos") else size.scenes[: size.factorial_scenes]
    if experiment == "dynamic":
        scenes = size.dynamic_scenes or size.scenes
    base = [
        dict(
            scene=scene,
            seed=seed,
            tasks=size.tasks,
            max_steps=size.max_steps,
            perception=preset,
            assets=assets,
        )
        for scene in scenes
        for seed in size.seeds
    ]
    out: list[Unit] = []
    for b in base:
        if experiment == "psm":
            out += [
                Unit("psm", memory, memory=memory, **b) for memory in ("stateless", "persistent")
            ]
            # Forgetting in a house that does not change must cost nothing beyond noise (issue 17).
            out.append(Unit("psm", "persistent / decay", free_space="decay", **b))
        elif experiment == "memory-size":
            out.append(
                Unit(
                    "memory-size",
                    "memory-size",
                    memory_sizes=size.memory_sizes,
                    held_out=size.held_out,
                    **b,
                )
            )
        elif experiment == "multi-agent":
            out.append(Unit("multi-agent", "stateless", memory="stateless", **b))
            out += [
                Unit("multi-agent", f"{n} agent{'s' if n > 1 else ''}", agents=n, **b)
                for n in size.agent_counts
            ]
        elif experiment == "ablation":
            for memory in ("stateless", "persistent"):
                for rule in ("replace", "weighted"):
                    for blos in (False, True):
                        # The size's perception, and `ablation_presets` beyond it (the update rule
                        # should matter where perception is noisy).
                        for p in dict.fromkeys(
                            (preset, *(() if perception else size.ablation_presets))
                        ):
                            name = f"{rule} / {'BLOS' if blos else 'base'} / {memory}"
                            name += f" / {p}" if p != preset else ""
                            out.append(
                                Unit(
                                    "ablation",
                                    name,
                                    memory=memory,
                                    rule=rule,
                                    blos=blos,
                                    **{**b, "perception": p},
                                )
                            )
        elif experiment == "gamma":
            for p in size.presets:
                for gamma in size.gammas:
                    out.append(
                        Unit(
                            "gamma", f"gamma {gamma:g} / {p}", gamma=gamma, **{**b, "perception": p}
                        )
                    )
        elif experiment == "blos":
            # Scenarios built for BLOS (a remembered goal in view 7-14 m away, its floor not
            # mapped), each on a map of its own: BLOS against the base strategy where the paper says
            # it matters.
            scenarios = {**b, "tasks": size.blos_tasks, "episode_set": "blos"}
            out += [
                Unit("blos", name, memory="stateless", blos=name == "BLOS", **scenarios)
                for name in ("base", "BLOS")
            ]
        elif experiment == "dynamic":
            changing = {
                **b,
                "tasks": size.dynamic_tasks,
                "changes": tuple(size.changes),
                "max_steps": size.dynamic_max_steps or size.max_steps,
            }
            out.append(Unit("dynamic", "stateless", memory="stateless", **changing))
            out += [
                Unit("dynamic", f"persistent / {mode}", free_space=mode, **changing)
                for mode in FREE_SPACE_MODES
            ]
        else:
            raise ValueError(
                f"unknown experiment {experiment!r}; experiments: {', '.join(EXPERIMENTS)}, all"
            )
    return out
