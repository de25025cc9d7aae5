"""The frames every benchmark fuses: the simulator's procedural apartment, toured by its camera.

The house is the simulator's generator's (`tcsm.agent.sim.generator.generate_house`, `BENCH_ROOMS`
rooms: about 110-140 m² of floor, near the house behind the paper's voxel counts); the camera is
the simulator's (`tcsm.agent.sim.simulator`: 640x480, HFOV 79 deg, 0.88 m above the floor, depth
0.1-10 m);
the camera walks `tcsm.agent.nav.tour.camera_tour` (a 360 deg sweep in every room, 0.25 m steps and
30 deg turns between them); the labels and confidences are the simulator's segmentation noise
model's (`tcsm.agent.sim.noise`, preset `NOISE_PRESET`). The stream goes through tour 0, then tour 1
(other sweep spots, first room and heading), and so on for ever; the same seed gives the same
frames.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from tcsm.agent.nav.tour import camera_tour
from tcsm.agent.sim.generator import generate_house
from tcsm.agent.sim.noise import SegmentationNoise
from tcsm.agent.sim.simulator import CAMERA, MAX_DEPTH_M, MIN_DEPTH_M, Simulator, camera_pose
from tcsm.schemas.frame import Frame

BENCH_ROOMS = 10  # the generator's largest apartments
NOISE_PRESET = "glee-like"  # roughly what the paper's segmenter does
# The map's world is the simulator's shifted by a few millimetres: the generator puts floors and
# walls on multiples of 5 cm, many of which are voxel boundaries (at 2, 5, 8 and 10 cm alike),
# where float rounding alone would double their voxel count.
MAP_OFFSET_FROM_SIM_M = np.array([0.013, 0.007, 0.003])
FRAME_INTERVAL_S = 0.1


@dataclass(frozen=True, eq=False)
class BenchHouse:
    """The benchmarks' apartment, ready to render, and the seed of its house and its noise."""

    simulator: Simulator
    seed: int


def bench_house(seed: int = 0) -> BenchHouse:
    """The seeded apartment."""
    return BenchHouse(Simulator(generate_house(seed, BENCH_ROOMS)), seed)


def frame_stream(house: BenchHouse) -> Iterator[Frame]:
    """Endless frames of `house`, agent "bench", `agent_seq` counting from 0 along the stream."""
    simulator = house.simulator
    noise = SegmentationNoise(NOISE_PRESET, seed=house.seed)
    agent_seq = 0
    for tour in itertools.count():
        for x, y, yaw_rad in camera_tour(simulator.scene, simulator.grid, seed=tour):
            view = simulator.render(camera_pose(x, y, yaw_rad))
            labels, confidences = noise(view.instance, view.class_id, view.depth_m)
            T_W_S = view.T_W_S.copy()
            T_W_S[:3, 3] += MAP_OFFSET_FROM_SIM_M
            yield Frame(
                depth=view.depth_m,
                labels=labels,
                confidences=confidences,
                intrinsics=CAMERA,
                T_W_S=T_W_S,
                agent_id="bench",
                agent_seq=agent_seq,
                stamp_s=agent_seq * FRAME_INTERVAL_S,
                min_depth_m=MIN_DEPTH_M,
                max_depth_m=MAX_DEPTH_M,
            )
            agent_seq += 1
