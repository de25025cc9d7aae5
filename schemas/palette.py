"""The project's one palette: class colours for the dashboard, the PLY export, the simulator's
pictures and the plots, and agent colours that no class ever gets.

Class colours are assigned per map in the order its labels were first used (their class ids,
which never change), so a map looks the same on every reload and on every machine; the
structure classes (floor, wall, ceiling) are greys and take no colour from the others. The
colours are perceptually spaced: each is the sRGB colour farthest, in CIELAB, from those already
chosen (greedy farthest-point sampling over a 17^3 grid of sRGB colours, starting from a fixed
blue), leaving out greys and colours too dark or too light to tell apart on a map. Agent colours
are chosen the same way before the class colours (from a vivid magenta), so they are the most
distinct of all and each class colour is far from every agent's.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

# The house's structure, by label name (any case): grey in the palette, and not objects in the
# objects answer unless asked for (`structure=true`, or named by `label`).
STRUCTURE_CLASSES = ("floor", "wall", "ceiling")
STRUCTURE_GREYS = {"floor": (88, 88, 88), "wall": (168, 168, 168), "ceiling": (208, 208, 208)}


def structure_ids(labels: Mapping[int, str]) -> tuple[int, ...]:
    """The class ids of a label table (class id -> name) whose names are structure classes."""
    return tuple(sorted(c for c, name in labels.items() if name.lower() in STRUCTURE_CLASSES))


UNLABELED_GREY = (64, 64, 64)  # geometry without a class (label 65535)
CLASS_COLOURS_N = 40  # distinct class colours; a map with more cycles through them
AGENT_COLOURS_N = 8
AGENT_CLEARANCE = 30.0  # CIELAB distance every class colour keeps from every agent colour


def _srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """CIELAB (D65) of sRGB colours (N, 3) in 0-255."""
    c = rgb / 255.0
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = (
        linear
        @ np.array(
            [
                [0.4124564, 0.3575761, 0.1804375],
                [0.2126729, 0.7151522, 0.0721750],
                [0.0193339, 0.1191920, 0.9503041],
            ]
        ).T
    )
    xyz /= np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack(
        [116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])], axis=1
    )


def _farthest_points() -> tuple[np.ndarray, np.ndarray]:
    levels = np.linspace(0, 255, 17)
    grid = np.stack(np.meshgrid(levels, levels, levels, indexing="ij"), axis=-1).reshape(-1, 3)
    lab = _srgb_to_lab(grid)
    chroma = np.hypot(lab[:, 1], lab[:, 2])
    # no greys, nothing near black or white
    usable = (chroma > 25) & (lab[:, 0] > 30) & (lab[:, 0] < 90)
    grid, lab = grid[usable], lab[usable]
    # Start far from the greys too: the greys are "chosen" first, and not returned.
    chosen_lab = [_srgb_to_lab(np.array(list(STRUCTURE_GREYS.values()), float))]
    nearest = np.min(np.linalg.norm(lab[:, None, :] - chosen_lab[0][None], axis=2), axis=1)
    # The agents first, from a vivid magenta: they get the most distinct colours (the first picks of
    # farthest-point sampling), so a robot never looks like the sofa under it; then the classes,
    # from a clear blue, each far from the agents' colours and the classes' before it.
    picks = []
    for start, count in (
        ((255.0, 0.0, 191.25), AGENT_COLOURS_N),
        ((31.875, 95.625, 223.125), CLASS_COLOURS_N),
    ):
        if picks:  # the classes keep AGENT_CLEARANCE from every agent colour
            to_agents = np.min(np.linalg.norm(lab[:, None, :] - lab[picks][None], axis=2), axis=1)
            nearest = np.where(to_agents < AGENT_CLEARANCE, -np.inf, nearest)
        first = int(
            np.argmin(
                np.linalg.norm(grid - np.array(start), axis=1) + np.where(np.isinf(nearest), 1e9, 0)
            )
        )
        picks.append(first)
        nearest = np.minimum(nearest, np.linalg.norm(lab - lab[first], axis=1))
        for _ in range(count - 1):
            k = int(np.argmax(nearest))
            picks.append(k)
            nearest = np.minimum(nearest, np.linalg.norm(lab - lab[k], axis=1))
    colours = np.round(grid[picks]).astype(np.uint8)
    return colours[AGENT_COLOURS_N:], colours[:AGENT_COLOURS_N]


CLASS_PALETTE, AGENT_PALETTE = _farthest_points()


def class_colours(names_by_id: Mapping[int, str]) -> dict[int, tuple[int, int, int]]:
    """Each class id's sRGB colour: greys for the structure classes, the palette in class-id order
    (the order of first use in a map) for the others."""
    colours: dict[int, tuple[int, int, int]] = {}
    rank = 0
    for class_id in sorted(names_by_id):
        name = names_by_id[class_id]
        if name in STRUCTURE_GREYS:
            colours[class_id] = STRUCTURE_GREYS[name]
        else:
            colours[class_id] = tuple(int(c) for c in CLASS_PALETTE[rank % CLASS_COLOURS_N])
            rank += 1
    return colours


def colour_table(
    names_by_id: Mapping[int, str], missing: tuple[int, int, int] = (0, 0, 0)
) -> np.ndarray:
    """(max id + 1, 3) uint8: row k is class k's colour (`missing` for ids with no name)."""
    colours = class_colours(names_by_id)
    table = np.tile(np.array(missing, np.uint8), (max(colours, default=-1) + 1, 1))
    for class_id, rgb in colours.items():
        table[class_id] = rgb
    return table


def agent_colour(index: int) -> tuple[int, int, int]:
    """The colour of the index-th agent (in the order a map lists them)."""
    return tuple(int(c) for c in AGENT_PALETTE[index % AGENT_COLOURS_N])
