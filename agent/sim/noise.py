"""A segmentation noise model standing in for an open-vocabulary segmenter (the paper used GLEE).

From a view's ground-truth instance and class ids it makes what a segmenter would report: a label
and a confidence per pixel (`UNLABELED` where nothing was detected). Per visible instance:
- it is detected with probability `detect_max * s(distance) * s(visible fraction)`, where
  `s(distance) = 1 / (1 + exp((d - detect_range_m) / detect_falloff_m))` falls with its median depth
  and the visibility factor `min(1, pixels / full_view_pixels)` with how little of it shows (below
  `min_pixels` it is never detected);
- a detected instance is confused, with probability `confusion`, with a similar class
  (`SIMILAR`: chair/sofa/armchair, tv_monitor/cabinet/picture, ...); with `confusion_frames` > 0 the
  confusion persists: the same instance is reported as the same wrong class in the next views that
  detect it, for a number of frames drawn from a geometric distribution with that mean (a real
  segmenter's mistake comes from how the object looks, so it repeats while the view is alike, which
  is what lets a false label gather confidence in a map; 0: each frame draws afresh);
- confidences are Beta-distributed, one draw per instance plus per-pixel jitter: right labels
  from `right_beta`, wrong ones from `wrong_beta` (lower);
- the labels bleed `bleed_px` pixels across instance boundaries;
- `false_positives` blobs per frame (Poisson mean) of a random object class, with wrong-label
  confidences, radius 10-40 px; with `false_positive_frames` > 0 a blob that falls on an object
  stays on it: the next views that show the object show the blob on it again (at the centre of its
  visible pixels, within them), for a number of frames drawn as a confusion's (a segmenter's
  hallucination comes from how a surface looks, so it repeats while the view is alike).
Floors and walls are segmented too (`floor`, `wall`), detected nearly always.

Presets (`PRESETS`): `perfect` (the ground truth, confidence 1), `good`, `glee-like` (what the
paper's segmenter does on HM3D, roughly), `hm3d-like` (the regime `tcsm eval --quick` runs in:
nearer reach, small objects missed, look-alike misreadings and false positives that persist over
views) and `noisy`; each changes the parameters in the same direction (less detection, more
confusion, more false positives, closer confidences)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from tcsm.agent.sim.scene import CATEGORIES, CLASS_ID, FIRST_OBJECT_ID, STRUCTURE
from tcsm.schemas.frame import UNLABELED

SIMILAR = {
    "chair": ("sofa", "armchair", "stool"),
    "sofa": ("chair", "armchair", "bed"),
    "armchair": ("chair", "sofa"),
    "bed": ("sofa",),
    "tv_monitor": ("cabinet", "picture"),
    "cabinet": ("tv_monitor", "dresser", "shelf"),
    "picture": ("tv_monitor",),
    "table": ("desk", "counter"),
    "desk": ("table",),
    "counter": ("table", "cabinet"),
    "dresser": ("cabinet", "nightstand"),
    "nightstand": ("dresser", "cabinet"),
    "shelf": ("cabinet",),
    "toilet": ("sink", "bathtub"),
    "sink": ("toilet", "counter"),
    "bathtub": ("toilet",),
    "plant": ("lamp",),
    "lamp": ("plant",),
    "refrigerator": ("cabinet",),
    "stove": ("counter",),
    "stool": ("chair",),
    "wardrobe": ("cabinet", "refrigerator"),
    "box": ("cabinet",),
    "basket": ("bin",),
    "bag": ("box",),
}
OBJECT_CLASSES = tuple(c for c in CATEGORIES if c not in STRUCTURE)


@dataclass(frozen=True)
class NoiseParams:
    detect_max: float = 0.95
    detect_range_m: float = 5.0
    detect_falloff_m: float = 1.0
    full_view_pixels: int = 2000
    min_pixels: int = 30
    confusion: float = 0.1
    right_beta: tuple[float, float] = (8.0, 2.0)
    wrong_beta: tuple[float, float] = (4.0, 4.0)
    pixel_jitter: float = 0.03
    bleed_px: int = 2
    false_positives: float = 0.3
    # mean further frames a confusion persists (0: drawn afresh each frame)
    confusion_frames: float = 0.0
    # mean further frames a false blob on an object persists (0: never)
    false_positive_frames: float = 0.0

    @property
    def confused_share(self) -> float:
        """The long-run share of a look-alike's detections reported as another class: a fresh
        detection starts a misreading with probability `confusion`, which then holds for
        1 + `confusion_frames` detections on average (so persistence raises the share too)."""
        c, k = self.confusion, self.confusion_frames
        return c * (1 + k) / (1 + c * k)

    def recall(self, category: str, distance_m: float, pixels: float) -> float:
        """The chance that an instance of `category` in view at `distance_m` (its median depth),
        showing `pixels` pixels, is reported as itself: detected, and not misread as a look-alike
        (its long-run share, `confused_share`)."""
        if pixels < self.min_pixels:
            return 0.0
        detected = (
            self.detect_max
            / (1 + math.exp((distance_m - self.detect_range_m) / self.detect_falloff_m))
            * min(1.0, pixels / self.full_view_pixels)
        )
        return detected * (1.0 - self.confused_share) if category in SIMILAR else detected


PRESETS = {
    "perfect": NoiseParams(
        detect_max=1.0,
        detect_range_m=1e9,
        full_view_pixels=1,
        min_pixels=1,
        confusion=0.0,
        right_beta=(1.0, 0.0),
        pixel_jitter=0.0,
        bleed_px=0,
        false_positives=0.0,
    ),
    "good": NoiseParams(
        detect_max=0.97,
        detect_range_m=7.0,
        confusion=0.04,
        right_beta=(12.0, 1.5),
        wrong_beta=(3.0, 5.0),
        bleed_px=1,
        false_positives=0.1,
    ),
    "glee-like": NoiseParams(),
    # The regime of `tcsm eval --quick` (issue 33; docs/RESULTS.md "The HM3D regime" gives the
    # reasons): an open-vocabulary segmenter on real indoor frames, calibrated on the stateless
    # agent alone to HM3D's stateless SR.
    "hm3d-like": NoiseParams(
        detect_max=0.8,
        detect_range_m=2.5,
        full_view_pixels=6000,
        min_pixels=100,
        confusion=0.1,
        confusion_frames=6.0,
        false_positives=0.5,
        false_positive_frames=3.0,
    ),
    "noisy": NoiseParams(
        detect_max=0.8,
        detect_range_m=3.5,
        confusion=0.25,
        right_beta=(5.0, 3.0),
        wrong_beta=(4.0, 3.0),
        bleed_px=4,
        false_positives=1.0,
    ),
}


class SegmentationNoise:
    """Seeded: the same seed and views give the same labels."""

    def __init__(self, preset: str | NoiseParams = "glee-like", seed: int = 0, **overrides) -> None:
        if isinstance(preset, str):
            if preset not in PRESETS:
                raise ValueError(f"unknown noise preset {preset!r}; presets: {', '.join(PRESETS)}")
            preset = PRESETS[preset]
        self.params = replace(preset, **overrides)
        for name in ("confusion_frames", "false_positive_frames"):
            if getattr(self.params, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self.params, name)}")
        self.rng = np.random.default_rng(seed)
        # instance id -> (its wrong label, frames it still holds)
        self._held: dict[int, tuple[str, int]] = {}
        # Object instance id -> (a false blob's class id, radius px, frames it still holds).
        self._false_held: dict[int, tuple[int, int, int]] = {}

    def __call__(
        self, instance: np.ndarray, class_id: np.ndarray, depth_m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(labels uint16, confidences float32), both (H, W)."""
        p, rng = self.params, self.rng
        labels = np.full(instance.shape, UNLABELED, np.uint16)
        confidences = np.zeros(instance.shape, np.float32)
        perfect = p.confusion == 0 and p.false_positives == 0 and p.right_beta == (1.0, 0.0)
        if perfect:
            seen = instance >= 0
            labels[seen] = class_id[seen]
            confidences[seen] = 1.0
            return labels, confidences
        # Per instance by counting, not sorting: ids are small integers (-1: nothing), shifted by
        # one.
        shifted = instance.reshape(-1).astype(np.intp) + 1
        counts = np.bincount(shifted)
        present = np.flatnonzero(counts)  # ascending ids, as the draws below have always gone
        class_of = np.zeros(len(counts), np.intp)
        class_of[shifted] = class_id.reshape(-1)  # an instance has one class
        is_structure = np.isin(class_of, [CLASS_ID[c] for c in STRUCTURE])
        # Only objects large enough to be detected need their median depth: sort just their pixels.
        needs_depth = np.zeros(len(counts), bool)
        needs_depth[present] = ~is_structure[present] & (counts[present] >= p.min_pixels)
        needs_depth[0] = False
        chosen = np.flatnonzero(needs_depth[shifted])
        chosen = chosen[np.argsort(shifted[chosen], kind="stable")]
        run_ends = np.cumsum(np.where(needs_depth, counts, 0))
        flat_depth = depth_m.reshape(-1)
        reported = np.full(len(counts), UNLABELED, np.uint16)
        confidence = np.zeros(len(counts), np.float32)
        for k in present.tolist():
            if k == 0:  # no instance
                continue
            truth = CATEGORIES[int(class_of[k])]
            if truth in STRUCTURE:
                chance = 0.99
            elif counts[k] < p.min_pixels:
                chance = 0.0
            else:
                distance = float(
                    np.median(flat_depth[chosen[run_ends[k] - counts[k] : run_ends[k]]])
                )
                chance = (
                    p.detect_max
                    / (1 + np.exp((distance - p.detect_range_m) / p.detect_falloff_m))
                    * min(1.0, counts[k] / p.full_view_pixels)
                )
            if rng.random() >= chance:
                continue
            label = truth
            held = self._held.pop(k - 1, None) if p.confusion_frames else None
            if held is not None:
                label, frames_left = held
                if frames_left > 1:
                    self._held[k - 1] = (label, frames_left - 1)
            elif truth in SIMILAR and rng.random() < p.confusion:
                label = str(rng.choice(SIMILAR[truth]))
                if p.confusion_frames:
                    # mean confusion_frames
                    frames = int(rng.geometric(1.0 / (1.0 + p.confusion_frames))) - 1
                    if frames:
                        self._held[k - 1] = (label, frames)
            a, b = p.right_beta if label == truth else p.wrong_beta
            reported[k] = CLASS_ID[label]
            confidence[k] = rng.beta(a, b) if b > 0 else 1.0
        labels = reported[shifted].reshape(instance.shape)
        confidences = confidence[shifted].reshape(instance.shape)
        if p.bleed_px:
            labels, confidences = self._bleed(instance, labels, confidences)
        self._held_blobs(instance, labels, confidences)
        for _ in range(rng.poisson(p.false_positives)):
            self._blob(instance, labels, confidences)
        if p.pixel_jitter:
            jitter = rng.normal(0.0, p.pixel_jitter, confidences.shape).astype(np.float32)
            confidences = np.where(
                labels != UNLABELED, np.clip(confidences + jitter, 0.01, 1.0), 0.0
            )
        return labels, confidences.astype(np.float32)

    def _bleed(self, instance, labels, confidences):
        """Labels spill across instance boundaries: near an edge, a pixel takes a shifted
        neighbour's."""
        p, rng = self.params, self.rng
        edge = boundaries(instance)
        near_edge = ndimage.binary_dilation(edge, iterations=p.bleed_px)
        dy, dx = rng.integers(-p.bleed_px, p.bleed_px + 1, size=2)
        shifted_labels = np.roll(labels, (int(dy), int(dx)), axis=(0, 1))
        shifted_conf = np.roll(confidences, (int(dy), int(dx)), axis=(0, 1))
        return np.where(near_edge, shifted_labels, labels), np.where(
            near_edge, shifted_conf, confidences
        )

    def _blob(self, instance, labels, confidences) -> None:
        rng = self.rng
        height, width = labels.shape
        cy, cx, radius = rng.integers(0, height), rng.integers(0, width), rng.integers(10, 41)
        yy, xx = np.ogrid[:height, :width]
        disc = (yy - cy) ** 2 + (xx - cx) ** 2 <= radius**2
        label = CLASS_ID[str(rng.choice(OBJECT_CLASSES))]
        labels[disc] = label
        confidences[disc] = rng.beta(*self.params.wrong_beta)
        on = int(instance[cy, cx])
        if (
            self.params.false_positive_frames
            and on >= FIRST_OBJECT_ID
            and on not in self._false_held
        ):
            frames = int(rng.geometric(1.0 / (1.0 + self.params.false_positive_frames))) - 1
            if frames:
                self._false_held[on] = (label, int(radius), frames)

    def _held_blobs(self, instance, labels, confidences) -> None:
        """The false blobs held on objects, drawn again on those of them this view shows."""
        if not self._false_held:
            return
        for on, (label, radius, frames) in list(self._false_held.items()):
            ys, xs = np.nonzero(instance == on)
            if len(ys) < self.params.min_pixels:
                continue  # not in view: the blob waits for the object
            cy, cx = int(ys.mean()), int(xs.mean())
            near = (ys - cy) ** 2 + (xs - cx) ** 2 <= radius**2
            labels[ys[near], xs[near]] = label
            confidences[ys[near], xs[near]] = self.rng.beta(*self.params.wrong_beta)
            if frames > 1:
                self._false_held[on] = (label, radius, frames - 1)
            else:
                del self._false_held[on]


def boundaries(instance: np.ndarray) -> np.ndarray:
    """Pixels with a 3x3 neighbour of another instance: where `morphological_gradient(instance,
    size=3)` is not 0, by eight shifted comparisons instead of two 3x3 filters."""
    edge = np.zeros(instance.shape, bool)
    for a, b in (
        (np.s_[1:, :], np.s_[:-1, :]),
        (np.s_[:, 1:], np.s_[:, :-1]),
        (np.s_[1:, 1:], np.s_[:-1, :-1]),
        (np.s_[1:, :-1], np.s_[:-1, 1:]),
    ):
        differs = instance[a] != instance[b]
        edge[a] |= differs
        edge[b] |= differs
    return edge
