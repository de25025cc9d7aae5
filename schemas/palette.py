"""The project's one palette: class colours for the dashboard, the PLY export, the simulator's
pictures and the plots, and agent colours that no class ever gets.

Class colours are assigned per map in the order its labels were first used (their class ids,
which never change), so a map looks the same on every reload and on every machine; the
structure classes (floor, wall, ceiling) are greys and take no colour from the others. The
colours are perceptually spaced: each is the sRGB colour farthest, in CIELAB, from those already
chosen (greedy farthest-point sampling over a 17^3 grid of sRGB colours, starting from a fixed
blue), leaving out greys and colours too dark or too light to tell apart on a map. Agent colours
are chosen the same way, after the class colours, so each is far from every class colour.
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


def _srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """CIELAB (D65) of sRGB colours (N, 3) in 0-255."""
    c = rgb / 255.0
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = linear @ np.array([[0.4124564, 0.3575761, 0.1804375],
                             [0.2126729, 0.7151522, 0.0721750],
                             [0.0193339, 0.1191920, 0.9503041]]).T
    xyz /= np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])], axis=1)


def _farthest_points() -> tuple[np.ndarray, np.ndarray]:
    levels = np.linspace(0, 255, 17)
    grid = np.stack(np.meshgrid(levels, levels, levels, indexing="ij"), axis=-1).reshape(-1, 3)
    lab = _srgb_to_lab(grid)
    chroma = np.hypot(lab[:, 1], lab[:, 2])
    usable = (chroma > 25) & (lab[:, 0] > 30) & (lab[:, 0] < 90)  # no greys, nothing near black or white
    grid, lab = grid[usable], lab[usable]
    # Start far from the greys too: the greys are "chosen" first, and not returned.
    chosen_lab = [_srgb_to_lab(np.array(list(STRUCTURE_GREYS.values()), float))]
    nearest = np.min(np.linalg.norm(lab[:, None, :] - chosen_lab[0][None], axis=2), axis=1)
    first = int(np.argmin(np.linalg.norm(grid - np.array([31.875, 95.625, 223.125]), axis=1)))  # a clear blue
    picks = [first]
    nearest = np.minimum(nearest, np.linalg.norm(lab - lab[first], axis=1))
    while len(picks) < CLASS_COLOURS_N + AGENT_COLOURS_N:
        k = int(np.argmax(nearest))
        picks.append(k)
        nearest = np.minimum(nearest, np.linalg.norm(lab - lab[k], axis=1))
    colours = np.round(grid[picks]).astype(np.uint8)
    return colours[:CLASS_COLOURS_N], colours[CLASS_COLOURS_N:]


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


def colour_table(names_by_id: Mapping[int, str], missing: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """(max id + 1, 3) uint8: row k is class k's colour (`missing` for ids with no name)."""
    colours = class_colours(names_by_id)
    table = np.tile(np.array(missing, np.uint8), (max(colours, default=-1) + 1, 1))
    for class_id, rgb in colours.items():
        table[class_id] = rgb
    return table


def agent_colour(index: int) -> tuple[int, int, int]:
    """The colour of the index-th agent (in the order a map lists them)."""
    return tuple(int(c) for c in AGENT_PALETTE[index % AGENT_COLOURS_N])
