"""How a map is drawn in rerun, for `tcsm export --format rrd` (tcsm.server.export) and `tcsm rerun`
(tcsm.client.rerun_live): one entity per class under `map/voxels/<class>` (so a class is one
click to hide in the viewer), named and coloured by the palette through an annotation context,
each point with its confidence. rerun (`pip install 'tcsm[rerun]'`) is imported inside the
functions only.
"""

from __future__ import annotations

import numpy as np

from tcsm.schemas.frame import UNLABELED
from tcsm.schemas.palette import UNLABELED_GREY, class_colours

UNLABELED_NAME = "geometry"  # voxels without a class, as the dashboard names them


def class_entity(name: str) -> str:
    """The entity path of a class's voxels (a name with a slash would make a deeper path)."""
    return "map/voxels/" + name.replace("/", "_")


def log_classes(recording, names: dict[int, str]) -> None:
    """The annotation context: every class id with its name and palette colour."""
    import rerun as rr

    colours = class_colours(names)
    classes = [
        rr.AnnotationInfo(id=k, label=name, color=colours[k]) for k, name in sorted(names.items())
    ]
    classes.append(rr.AnnotationInfo(id=UNLABELED, label=UNLABELED_NAME, color=UNLABELED_GREY))
    recording.log("map", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    recording.log("map", rr.AnnotationContext(classes), static=True)


def log_voxels(
    recording,
    centers_W: np.ndarray,
    label: np.ndarray,
    confidence: np.ndarray,
    names: dict[int, str],
    voxel_size_m: float,
    *,
    static: bool,
    previous: set[str] = frozenset(),
) -> set[str]:
    """The voxels, one entity per class; a class of `previous` with no voxels now is cleared.
    Returns the entities logged."""
    import rerun as rr

    logged = set()
    for class_id in np.unique(label).tolist():
        mine = label == class_id
        entity = class_entity(
            names.get(class_id, UNLABELED_NAME if class_id == UNLABELED else str(class_id))
        )
        recording.log(
            entity,
            rr.Points3D(centers_W[mine], class_ids=label[mine], radii=voxel_size_m / 2),
            rr.AnyValues(confidence=confidence[mine]),
            static=static,
        )
        logged.add(entity)
    for entity in previous - logged:
        recording.log(entity, rr.Clear(recursive=False), static=static)
    return logged
