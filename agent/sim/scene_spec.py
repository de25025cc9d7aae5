"""Scene specs: the one place a `SCENE` argument (`tcsm sim`, `tcsm agent`, `tcsm eval`) becomes a
`Scene`. A spec is `seed:N` (the procedural apartment of seed N, `tcsm.agent.sim.generator`),
`seed:N:large` (the large home of seed N: HM3D's scale, 12-20 rooms off a corridor),
`seed:N:hm3d` (that home furnished as HM3D's homes are: clutter, sizes, hidden goals), a tcsm
scene file (`tcsm.agent.sim.scene`), or a ProcTHOR house JSON with ProcTHOR's asset database
(`tcsm.agent.sim.procthor`).
"""

from __future__ import annotations

import json
from pathlib import Path

from tcsm.agent.sim.generator import HOUSE_KINDS
from tcsm.agent.sim.procthor import load_house
from tcsm.agent.sim.scene import Scene


def load_scene(spec: str, assets: str | None) -> Scene:
    """The scene a spec names; ValueError saying what is wrong."""
    if spec.startswith("seed:"):
        seed, _, kind = spec[5:].partition(":")
        make = HOUSE_KINDS.get(kind or "apartment")
        if make is None:
            raise ValueError(
                f"{spec!r}: the kinds of procedural house are {', '.join(HOUSE_KINDS)} "
                "(seed:N is an apartment, seed:N:large a large home, seed:N:hm3d one furnished as "
                "HM3D's)"
            )
        try:
            number = int(seed)
        except ValueError:
            raise ValueError(
                f"{spec!r}: a seed is a whole number, e.g. seed:3 or seed:3:large"
            ) from None
        return make(number)
    path = Path(spec)
    if not path.is_file():
        raise ValueError(
            f"{path} does not exist (a SCENE is a scene file, a ProcTHOR house or seed:N)"
        )
    data = json.loads(path.read_text())
    if isinstance(data, dict) and "format" in data:
        return Scene.from_json(data)
    if assets is None:
        raise ValueError(
            f"{path} looks like a ProcTHOR house: give --assets, ProcTHOR's asset-database.json"
        )
    return load_house(path, assets)
