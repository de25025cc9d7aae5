"""The project's palette (tcsm.schemas.palette)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from tcsm.schemas.palette import (
    AGENT_PALETTE,
    CLASS_PALETTE,
    STRUCTURE_GREYS,
    _srgb_to_lab,
    agent_colour,
    class_colours,
    colour_table,
)


def delta_e(a, b) -> float:
    return float(
        np.linalg.norm(_srgb_to_lab(np.array([a], float)) - _srgb_to_lab(np.array([b], float)))
    )


def test_lab_of_known_colours():
    lab = _srgb_to_lab(np.array([[255, 255, 255], [0, 0, 0], [255, 0, 0]], float))
    np.testing.assert_allclose(lab[0], [100, 0, 0], atol=0.05)
    np.testing.assert_allclose(lab[1], [0, 0, 0], atol=0.05)
    np.testing.assert_allclose(lab[2], [53.24, 80.09, 67.20], atol=0.05)


def test_class_colours_are_far_apart_and_no_agent_colour_is_near_one():
    colours = [tuple(c) for c in CLASS_PALETTE]
    assert len(set(colours)) == len(colours)
    first = min(delta_e(a, b) for i, a in enumerate(colours[:12]) for b in colours[i + 1 : 12])
    assert first > 40  # the first dozen (a house's classes) are very different
    nearest_agent = min(delta_e(a, c) for a in AGENT_PALETTE for c in colours)
    assert nearest_agent > 20
    greys = list(STRUCTURE_GREYS.values())
    assert (
        min(delta_e(g, c) for g in greys for c in colours + [tuple(a) for a in AGENT_PALETTE]) > 20
    )


@given(
    st.lists(
        st.sampled_from(["chair", "floor", "sofa", "wall", "bed", "tv", "ceiling", "plant"]),
        min_size=1,
        max_size=8,
        unique=True,
    ),
    st.integers(0, 5),
)
def test_a_map_gets_colours_in_its_order_of_first_use_and_greys_for_structure(names, first_id):
    by_id = {first_id + k: name for k, name in enumerate(names)}
    colours = class_colours(by_id)
    objects = [class_id for class_id in sorted(by_id) if by_id[class_id] not in STRUCTURE_GREYS]
    for rank, class_id in enumerate(objects):
        assert colours[class_id] == tuple(int(c) for c in CLASS_PALETTE[rank])
    for class_id, name in by_id.items():
        if name in STRUCTURE_GREYS:
            assert colours[class_id] == STRUCTURE_GREYS[name]
    # Registering another label later changes no earlier colour.
    later = class_colours({**by_id, max(by_id) + 1: "lamp"})
    assert all(later[k] == v for k, v in colours.items())
    table = colour_table(by_id)
    assert table.shape == (max(by_id) + 1, 3) and all(
        tuple(table[k]) == v for k, v in colours.items()
    )


def test_agents_take_their_own_colours_in_turn():
    assert [agent_colour(k) for k in range(3)] == [
        tuple(int(c) for c in a) for a in AGENT_PALETTE[:3]
    ]
    assert agent_colour(len(AGENT_PALETTE)) == agent_colour(0)
