"""What the agent drives and how it sees: the `Body` and `Perception` interfaces.

A `Body` observes (an RGB-D view with its pose) and acts (`move_forward`, `turn_left`,
`turn_right`, `stop`); `SimulatedBody` is the simulator's, and a real robot or Habitat is another
implementation of the same four members. A `Perception` turns a view into labels and
confidences: `SimulatedPerception` applies the simulator's noise model to its ground truth;
`HttpPerception` asks an external segmentation service:

    POST <url>   content-type: application/msgpack   (tcsm.schemas.codec)
    request  {"rgb": uint8 (H, W, 3), "depth_m": float32 (H, W), "classes": [name, ...]}
    response {"labels": uint16 (H, W) indices into "classes" (65535: nothing),
              "confidences": float32 (H, W) in [0, 1]}
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from tcsm.schemas.camera import Intrinsics
from tcsm.schemas.codec import packb, unpackb
from tcsm.schemas.frame import UNLABELED


@dataclass
class Observation:
    """One camera view: depth (m), RGB, the pose T_W_S and the camera; `truth` is the simulator's
    ground truth (instance, class ids), None on a real robot."""

    depth_m: np.ndarray
    rgb: np.ndarray
    T_W_S: np.ndarray
    intrinsics: Intrinsics
    truth: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def xy(self) -> np.ndarray:
        return self.T_W_S[:2, 3]

    @property
    def yaw_rad(self) -> float:
        forward = self.T_W_S[:3, 2]
        return float(np.arctan2(forward[1], forward[0]))


class Body(Protocol):
    """Anything the agent can drive."""

    def observe(self) -> Observation: ...

    def act(self, action: str) -> bool: ...

    @property
    def steps(self) -> int: ...

    @property
    def path_length_m(self) -> float: ...


class Perception(Protocol):
    """Labels (uint16 class ids of `classes`' order, UNLABELED for nothing) and confidences, and
    what the segmenter is known to find: `recall(category, distance_m, pixels)`, the chance an
    object in view at that distance, that large in the frame, is reported as itself (None: not
    known; the agent then assumes `AgentSettings.assumed_recall`)."""

    classes: tuple[str, ...]

    def segment(self, observation: Observation) -> tuple[np.ndarray, np.ndarray]: ...

    def recall(self, category: str, distance_m: float, pixels: float) -> float | None: ...


class SimulatedBody:
    """A body in the simulator."""

    def __init__(self, simulator, state) -> None:
        self.simulator = simulator
        self.state = state

    def observe(self) -> Observation:
        from tcsm.agent.sim.simulator import CAMERA

        view = self.simulator.render(self.state)
        return Observation(
            view.depth_m, view.rgb, view.T_W_S, CAMERA, (view.instance, view.class_id)
        )

    def act(self, action: str) -> bool:
        return self.simulator.act(self.state, action)

    @property
    def steps(self) -> int:
        return self.state.steps

    @property
    def path_length_m(self) -> float:
        return self.state.path_length_m


class SimulatedPerception:
    """The simulator's segmentation noise model on its ground truth."""

    def __init__(self, preset: str = "glee-like", seed: int = 0) -> None:
        from tcsm.agent.sim.noise import SegmentationNoise
        from tcsm.agent.sim.scene import CATEGORIES

        self.classes = CATEGORIES
        self.noise = SegmentationNoise(preset, seed=seed)

    def segment(self, observation: Observation) -> tuple[np.ndarray, np.ndarray]:
        if observation.truth is None:
            raise ValueError("simulated perception needs the simulator's ground truth")
        instance, class_id = observation.truth
        return self.noise(instance, class_id, observation.depth_m)

    def recall(self, category: str, distance_m: float, pixels: float) -> float:
        """The noise model's own recall: what a deployment measures of its segmenter."""
        return self.noise.params.recall(category, distance_m, pixels)


class HttpPerception:
    """An external segmentation service (the protocol is in this module's docstring)."""

    def __init__(self, url: str, classes: tuple[str, ...], *, timeout_s: float = 10.0) -> None:
        import httpx

        self.classes = tuple(classes)
        self.url = url
        self.client = httpx.Client(timeout=timeout_s)

    def segment(self, observation: Observation) -> tuple[np.ndarray, np.ndarray]:
        body = packb(
            {
                "rgb": np.ascontiguousarray(observation.rgb, np.uint8),
                "depth_m": np.ascontiguousarray(observation.depth_m, np.float32),
                "classes": list(self.classes),
            }
        )
        response = self.client.post(
            self.url, content=body, headers={"content-type": "application/msgpack"}
        )
        response.raise_for_status()
        answer = unpackb(response.content)
        labels, confidences = (
            np.asarray(answer["labels"]),
            np.asarray(answer["confidences"], np.float32),
        )
        if labels.shape != observation.depth_m.shape or confidences.shape != labels.shape:
            raise ValueError(
                f"the segmentation service answered shapes {labels.shape} and {confidences.shape} "
                f"for an image of {observation.depth_m.shape}"
            )
        labels = labels.astype(np.uint16)
        if np.any((labels != UNLABELED) & (labels >= len(self.classes))):
            raise ValueError("the segmentation service answered a label index outside its classes")
        return labels, np.clip(confidences, 0.0, 1.0)

    def recall(self, category: str, distance_m: float, pixels: float) -> None:
        return None  # the service does not say
