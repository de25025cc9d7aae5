"""The API's request and response models, shared by the server (REST and zenoh) and the client.

Array-bearing answers (voxels, semantic clouds, layers, line of sight) are wire trees of
`tcsm.schemas.codec`: in JSON every array is `{dtype, shape, data}` with base64 data
(`WireArray`); in msgpack `data` is raw bytes. The models here describe the JSON form.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from tcsm.schemas.frame import MAX_AGENT_SEQ
from tcsm.schemas.ids import ID_PATTERN, ID_RULE, is_valid_id
from tcsm.schemas.voxels import (
    DEFAULT_DEPTH_EDGE_RATIO,
    DEFAULT_FREE_SPACE,
    DEFAULT_GAMMA,
    DEFAULT_MAX_CLASSES,
    DEFAULT_RULE,
    DEFAULT_VOXEL_SIZE_M,
    FREE_SPACE_MODES,
    MAX_CLASSES_LIMIT,
    MAX_DEPTH_EDGE_RATIO,
    MAX_VOXEL_SIZE_M,
    MIN_VOXEL_SIZE_M,
    RULES,
)


def check_id(value: str, what: str = "map id") -> str:
    """Return `value` if it is a valid map or agent id; ValueError saying the rule otherwise."""
    if not is_valid_id(value):
        raise ValueError(f"{what} {value!r} is invalid: use {ID_RULE}")
    return value


MapId = Annotated[
    str,
    AfterValidator(check_id),
    Field(description=f"map id: {ID_RULE}", json_schema_extra={"pattern": ID_PATTERN}),
]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class WireArray(_Model):
    """A numpy array on the wire (JSON form): little-endian C-order bytes in base64."""

    dtype: str
    shape: list[int]
    data: str


class IntrinsicsWire(_Model):
    """Pinhole intrinsics in pixels, (cx, cy) in OpenCV pixel-centre coordinates."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


Pose = Annotated[
    list[list[float]],
    Field(
        min_length=4,
        max_length=4,
        description="T_W_S, a 4x4 rigid transform "
        "(row-major), or {translation: [x, y, z], quaternion_xyzw: [...]}",
    ),
]


class _ObservationWire(_Model):
    """What every observation says of its agent: who, its own sequence number (a retry with the
    same pair is a duplicate), and its own clock."""

    agent_id: str
    agent_seq: int = Field(ge=0, le=MAX_AGENT_SEQ)
    stamp_s: float | None = None


class FrameObservation(_ObservationWire):
    """`POST .../observations` with a frame: depth (H, W) float32 metres or uint16 millimetres,
    labels (H, W) uint16 class ids (65535: no class), confidences (H, W) float32 in [0, 1]. Arrays
    are {dtype, shape, data}: data is raw bytes in msgpack and base64 in JSON."""

    kind: Literal["frame"]
    depth: WireArray
    labels: WireArray
    confidences: WireArray
    intrinsics: IntrinsicsWire
    T_W_S: Pose
    min_depth_m: float | None = None
    max_depth_m: float | None = None


class VoxelsObservation(_ObservationWire):
    """`POST .../observations` with a frame already reduced to voxels (tcsm.schemas.voxels):
    voxel_index (N, 3) int32, class_id (N,) uint16, n (N,) uint32 pixels per voxel and class,
    first_confidence (N,) float64, rest_weighted (N,) float64; for free-space decay also
    free_depth_mm and intrinsics, and for cross-class free space free_structure with the
    structure_class_ids it was made with; depth_edge_ratio as the map's
    (`VoxelObservation.from_frame`)."""

    kind: Literal["voxels"]
    voxel_index: WireArray
    class_id: WireArray
    n: WireArray
    first_confidence: WireArray
    rest_weighted: WireArray
    voxel_size_m: float
    rule: str
    gamma: float
    T_W_S: Pose | None = None
    free_depth_mm: WireArray | None = None
    intrinsics: IntrinsicsWire | None = None
    free_structure: WireArray | None = Field(
        None,
        description="(rows, columns) uint8 of free_depth_mm's cells: 1 "
        "where every pixel saw a structure class",
    )
    structure_class_ids: WireArray | None = Field(
        None, description="uint16: the map's structure class ids free_structure was made with"
    )
    depth_edge_ratio: float = Field(
        0.0,
        description="the depth_edge_ratio the frame was reduced with (its "
        "labels dropped at depth edges); the map's own, or refused",
    )


class ErrorPublic(BaseModel):
    """Every error: what was wrong and what is allowed."""

    detail: str


class MapCreate(_Model):
    """A new map's id and settings (fixed for the map's life)."""

    id: MapId
    voxel_size_m: float = Field(
        DEFAULT_VOXEL_SIZE_M,
        ge=MIN_VOXEL_SIZE_M,
        le=MAX_VOXEL_SIZE_M,
        description="voxel edge length in metres",
    )
    rule: Literal[RULES] = Field(  # type: ignore[valid-type]
        DEFAULT_RULE, description="update rule: weighted (Eq. 2) or replace"
    )
    gamma: float = Field(DEFAULT_GAMMA, gt=0, le=1, description="the weighted rule's gamma")
    max_classes: int = Field(
        DEFAULT_MAX_CLASSES, ge=1, le=MAX_CLASSES_LIMIT, description="classes kept per voxel"
    )
    free_space: Literal[FREE_SPACE_MODES] = Field(  # type: ignore[valid-type]
        DEFAULT_FREE_SPACE,
        description="off: the paper's update (voxels are only added); decay: voxels an "
        "observation sees through lose confidence and are removed",
    )
    depth_edge_ratio: float = Field(
        DEFAULT_DEPTH_EDGE_RATIO,
        ge=0,
        le=MAX_DEPTH_EDGE_RATIO,
        description="a pixel whose 5 x 5 neighbourhood's depth spans more than this share of its "
        "depth (a depth "
        "edge, where a segmenter's mask bleeds onto what lies behind) adds its geometry but not "
        "its label; 0 keeps every label (the paper's update)",
    )


class MapPublic(_Model):
    """A map's settings and statistics at `seq`."""

    id: str
    voxel_size_m: float
    rule: str
    gamma: float
    max_classes: int
    free_space: str
    depth_edge_ratio: float
    seq: int
    checkpoint_seq: int
    voxels: int
    blocks: int
    memory_bytes: int
    labels: int
    agents: int
    observations: int
    queue_depth: int
    per_class: dict[str, int] = Field(description="voxels per label (name, or id if unnamed)")


class MapDeleted(_Model):
    id: str


class MapList(_Model):
    maps: list[MapPublic]


class ObservationAck(_Model):
    """An observation is durable: its seq, and whether it was a retry of one logged before."""

    map_id: str
    seq: int
    duplicate: bool
    voxels_updated: int
    agent_id: str
    agent_seq: int


class LabelsCreate(_Model):
    """Label names to register (open vocabulary); returns their class ids."""

    names: list[str] = Field(min_length=1, max_length=4096)


class RetireLabelQuery(_Model):
    """A label to retire: no voxel may hold it as its label; its class id is never given again."""

    name: str = Field(min_length=1, max_length=200)


class LabelsPublic(_Model):
    seq: int
    labels: dict[str, str] = Field(description="class id (as a string) -> name")
    colours: dict[str, list[int]] = Field(
        default_factory=dict,
        description=(
            "class id (as a string) -> its sRGB colour [r, g, b] (tcsm.schemas.palette: greys for "
            "floor, wall and "
            "ceiling, perceptually spaced colours for the others in the order the map first used "
            "them)"
        ),
    )


class VoxelPublic(_Model):
    """One voxel's full class -> confidence dictionary."""

    seq: int
    index: list[int]
    center_W: list[float]
    label: int
    label_name: str | None
    classes: dict[str, float] = Field(description="class id (as a string) -> confidence")
    names: dict[str, str | None] = Field(description="class id (as a string) -> name")
    hits: int
    last_seq: int


VOXEL_FIELDS = ("index", "label", "confidence", "hits", "last_seq")
DEFAULT_VOXEL_FIELDS = ("index", "label", "confidence")


class SnapshotPublic(_Model):
    """A map's every voxel at `seq` (what a replica starts from)."""

    seq: int
    voxel_size_m: float
    count: int
    index: WireArray
    label: WireArray
    confidence: WireArray


class VoxelsPublic(_Model):
    """Voxels (N rows), with the fields asked for; a voxel's centre is (index + 0.5) *
    voxel_size_m."""

    seq: int
    voxel_size_m: float
    count: int
    index: WireArray | None = Field(None, description="(N, 3) int32")
    label: WireArray | None = Field(None, description="(N,) uint16, 65535 = unlabelled")
    confidence: WireArray | None = Field(None, description="(N,) float32, the label's confidence")
    hits: WireArray | None = Field(None, description="(N,) uint32 pixel hits")
    last_seq: WireArray | None = Field(
        None, description="(N,) uint32, the last seq that saw the voxel"
    )
    removed: WireArray | None = Field(
        None,
        description="(M, 3) int32: with since_seq > 0, the voxels removed "
        "after it (free space), in the box if one is given",
    )


class SemanticPublic(_Model):
    """The semantic point cloud of one class: voxel centres and confidences."""

    seq: int
    label: int
    label_name: str | None
    count: int
    points_W: WireArray = Field(description="(N, 3) float32 voxel centres")
    confidence: WireArray = Field(description="(N,) float32")
    index: WireArray = Field(description="(N, 3) int32")


class ObjectPublic(_Model):
    object_id: int | None
    label: int
    label_name: str | None
    centroid_W: list[float]
    bbox_min_W: list[float]
    bbox_max_W: list[float]
    mean_confidence: float
    max_confidence: float
    voxels: int
    first_seen_seq: int
    last_seen_seq: int
    agents: list[str]
    distance_m: float | None = None


class ObjectsPublic(_Model):
    seq: int
    objects: list[ObjectPublic]


class NearestObjectPublic(ObjectPublic):
    distance_by: Literal["path", "straight"] = Field(
        description="path: distance_m is the walk over the navigable layer to a cell within "
        "reach_m of the object; "
        "straight: no such walk in the layers, distance_m is the straight line to its centroid"
    )


class NearestPublic(_Model):
    seq: int
    near_W: list[float]
    objects: list[NearestObjectPublic]


class GridPublic(_Model):
    """A bird's-eye grid: cell [i, j] covers x in [x0 + i r, x0 + (i+1) r), y likewise."""

    origin_W: list[float] = Field(description="(x0, y0): the minimum corner of cell [0, 0]")
    resolution_m: float
    shape: list[int]


class LayersPublic(_Model):
    """The planner's layers, each (nx, ny) bool, and per requested class its best confidence."""

    seq: int
    grid: GridPublic
    navigable: WireArray
    obstacle: WireArray
    wall: WireArray
    frontier: WireArray
    explored: WireArray
    floor: WireArray
    best_confidence: dict[str, WireArray] = Field(description="label name -> (nx, ny) float32")


Point = Annotated[list[float], Field(min_length=2, max_length=3)]


DEFAULT_WALL_LABELS = ("wall",)


class HeightProfile(_Model):
    """How the wall layer used by 2-D line of sight is derived (see the layers route); the defaults
    are Habitat's ObjectNav agent, and every other statement of them (the layers query, the
    server's LayerParams, MapClient) is read from here."""

    floor_z_m: float = 0.0
    step_height_m: float = 0.2
    agent_height_m: float = 0.88
    wall_min_height_m: float = 1.5
    wall_labels: list[str] = Field(default_factory=lambda: list(DEFAULT_WALL_LABELS))


DEFAULT_PROFILE = HeightProfile()


class LosRequest(HeightProfile):
    """Pairwise: `origins` x `targets` -> clear or not. Viewshed: the cells of `box` (default: the
    targets' extent grown by range_m) that see at least one target within `range_m`."""

    form: Literal["pairwise", "viewshed"] = "pairwise"
    dims: Literal["2d", "3d"] = Field(
        "2d", description="2d: walls in the x-y plane; 3d: occupied voxels"
    )
    origins: list[Point] | None = Field(None, max_length=100_000)
    targets: list[Point] = Field(min_length=1, max_length=100_000)
    range_m: float | None = Field(None, gt=0)
    box: list[float] | None = Field(
        None, min_length=4, max_length=4, description="x_min, y_min, x_max, y_max"
    )


class PairwisePublic(_Model):
    seq: int
    clear: WireArray = Field(description="(N origins, M targets) bool")


class ViewshedPublic(_Model):
    seq: int
    grid: GridPublic
    visible: WireArray = Field(description="(nx, ny) bool")


class PoseCreate(_Model):
    """An agent's pose T_W_S: a 4x4 matrix, or a translation with a quaternion (x, y, z, w)."""

    T_W_S: list[list[float]] | None = None
    translation: list[float] | None = Field(None, min_length=3, max_length=3)
    quaternion_xyzw: list[float] | None = Field(None, min_length=4, max_length=4)
    stamp_s: float | None = None


class AgentPublic(_Model):
    agent_id: str
    observations: int
    last_seq: int
    last_stamp_s: float | None
    last_seen_s: float | None
    T_W_S: list[list[float]] | None
    pose_stamp_s: float | None
    online: bool = Field(False, description="the agent holds a zenoh liveliness token on this map")
    trail_W: list[list[float]] = Field(
        default_factory=list,
        description="its last positions (x, y, z), oldest first, from frames and "
        "poses, kept with its pose at checkpoints: a restart keeps them",
    )
    colour: list[int] = Field(
        default_factory=lambda: [0, 0, 0],
        description="its sRGB colour [r, g, b], never a class colour (tcsm.schemas.palette)",
    )


TOP_K_NONE = -(2**31)  # top_k of a column with no voxel in the slice


class TopDownPublic(_Model):
    """The map from above: `labels` (nx, ny) uint16 holds each column's highest label in the height
    slice (65535: none) and `top_k` (nx, ny) int32 that voxel's z index (TOP_K_NONE: none); cell
    [i, j] is the voxel column at grid origin + (i, j) voxels."""

    seq: int
    grid: GridPublic
    labels: WireArray
    top_k: WireArray


class MapHealthPublic(_Model):
    """How a map's service is doing: its size, its traffic and the latency of recent requests."""

    seq: int
    voxels: int
    blocks: int
    observations: int
    queue_depth: int
    observations_per_s: float = Field(description="acknowledged over the last 10 s")
    ingest_ms_p50: float | None = Field(
        description="of the last 200 observations (decode to acknowledgement)"
    )
    ingest_ms_p90: float | None
    query_ms_p50: float | None = Field(description="of the last 200 GET requests on the map")
    query_ms_p90: float | None


class AgentsPublic(_Model):
    seq: int
    agents: list[AgentPublic]


class Health(_Model):
    status: Literal["ok"]
    maps: int
    version: str
    server_key: str = Field(
        description="the public key that signs the server's zenoh replies and deltas "
        "(give it to MapClient.zenoh / MapReplica as server_key)"
    )


# ---------------------------------------------------------------------- query parameters
# One model per operation with query parameters (tcsm.schemas.operations): REST reads them from
# the query string, the bus from the selector's parameters (strings either way), and each
# parameter's default and limits are stated here only.
class _Query(BaseModel):
    """Query parameters; unknown ones are ignored (as REST always has)."""


Box6 = Annotated[str | None, Field(description="x_min,y_min,z_min,x_max,y_max,z_max in metres")]
LabelRef = Field(description="a label name or class id")
Confidence = Annotated[float, Field(ge=0, le=1)]


class VoxelsQuery(_Query):
    box: Box6 = None
    label: Annotated[str | None, LabelRef] = None
    min_confidence: Confidence = 0.0
    since_seq: int = Field(0, ge=0)
    fields: str = Field(
        ",".join(DEFAULT_VOXEL_FIELDS), description="comma-separated: " + ", ".join(VOXEL_FIELDS)
    )

    def field_names(self) -> tuple[str, ...]:
        return tuple(f.strip() for f in self.fields.split(",") if f.strip())


class VoxelQuery(_Query):
    x: float
    y: float
    z: float


class SemanticQuery(_Query):
    label: Annotated[str, LabelRef]
    min_confidence: Confidence = 0.0
    box: Box6 = None


# The confidence an agent trusts (pixels, voxels, objects) and the size it takes for an object of
# the inventory: the navigator's defaults, and the dashboard's object list unless told to show all.
AGENT_MIN_CONFIDENCE = 0.5
AGENT_OBJECT_MIN_VOXELS = 30


class ObjectsQuery(_Query):
    label: str | None = None
    near: str | None = Field(None, description="x,y,z: sort by distance to this point")
    radius_m: float | None = Field(None, gt=0)
    min_confidence: Confidence = 0.3  # also the confidence of the inventory kept at checkpoints
    seen_since_seq: int = Field(
        0,
        ge=0,
        description="only objects confirmed after this seq: one of their voxels "
        "hit by a later observation (last_seen_seq > it)",
    )
    min_voxels: int = Field(1, ge=1, description="only objects of at least this many voxels")
    structure: bool = Field(
        False,
        description="also the structure classes (labels named wall, floor or ceiling), "
        "which are not objects unless asked for (or named by `label`)",
    )


class NearestQuery(_Query):
    label: str = Field(description="the class wanted (a name or a class id)")
    near: str = Field(description="x,y (or x,y,z) in metres: the robot or point asked from")
    limit: int = Field(5, ge=1, le=100, description="at most this many objects, nearest first")
    reach_m: float = Field(
        1.0,
        gt=0,
        le=5.0,
        description="an object is reached from a navigable cell within this "
        "of its box from above (ObjectNav's 1 m)",
    )
    detour_m: float = Field(
        10.0,
        ge=0,
        le=100.0,
        description="the walk may leave the box around the start and the "
        "objects by this much (its layers' box)",
    )
    min_confidence: Confidence = AGENT_MIN_CONFIDENCE
    min_voxels: int = Field(AGENT_OBJECT_MIN_VOXELS, ge=1)
    floor_z_m: float = DEFAULT_PROFILE.floor_z_m
    step_height_m: float = Field(DEFAULT_PROFILE.step_height_m, ge=0)
    agent_height_m: float = Field(DEFAULT_PROFILE.agent_height_m, gt=0)
    wall_min_height_m: float = DEFAULT_PROFILE.wall_min_height_m
    seed_radius_m: float = Field(
        1.5, ge=0, description="the walk starts on navigable floor within this of `near`"
    )
    wall_labels: str = Field(
        ",".join(DEFAULT_WALL_LABELS), description="comma-separated wall class names"
    )

    def profile(self) -> HeightProfile:
        return HeightProfile(
            floor_z_m=self.floor_z_m,
            step_height_m=self.step_height_m,
            agent_height_m=self.agent_height_m,
            wall_min_height_m=self.wall_min_height_m,
            wall_labels=[w for w in self.wall_labels.split(",") if w],
        )


class LayersQuery(_Query):
    box: str = Field(description="x_min,y_min,x_max,y_max in metres")
    floor_z_m: float = DEFAULT_PROFILE.floor_z_m
    step_height_m: float = Field(DEFAULT_PROFILE.step_height_m, ge=0)
    agent_height_m: float = Field(DEFAULT_PROFILE.agent_height_m, gt=0)
    wall_min_height_m: float = DEFAULT_PROFILE.wall_min_height_m
    agent: str | None = Field(
        None, description="x,y of the agent: navigable only where it can reach"
    )
    seed_radius_m: float = Field(1.5, ge=0)
    classes: str | None = Field(None, description="comma-separated labels for best_confidence")
    wall_labels: str = Field(
        ",".join(DEFAULT_WALL_LABELS), description="comma-separated wall class names"
    )

    def profile(self) -> HeightProfile:
        return HeightProfile(
            floor_z_m=self.floor_z_m,
            step_height_m=self.step_height_m,
            agent_height_m=self.agent_height_m,
            wall_min_height_m=self.wall_min_height_m,
            wall_labels=[w for w in self.wall_labels.split(",") if w],
        )

    def class_names(self) -> list[str]:
        return [c for c in (self.classes or "").split(",") if c]


class ExportQuery(_Query):
    format: Literal["ply", "sqlite"] = "ply"


class TopDownQuery(_Query):
    z_min_m: float = Field(-0.1, description="the slice's lowest voxel centre, m")
    z_max_m: float = Field(
        2.0, description="the slice's highest voxel centre, m (below the ceiling: 2.0)"
    )
    min_confidence: Confidence = Field(
        0.0, description="only voxels whose label has at least this confidence"
    )
    hide: str = Field(
        "",
        max_length=4096,
        description="comma-separated labels (names or class ids) left out: "
        "a column shows what lies below them (65535: the voxels without a class)",
    )

    def hidden(self) -> list[str]:
        return [c.strip() for c in self.hide.split(",") if c.strip()]


def defaults(model: type[BaseModel]) -> dict[str, Any]:
    """The defaults of a model's optional fields, by name (for signatures that restate none)."""
    return {
        name: field.get_default(call_default_factory=True)
        for name, field in model.model_fields.items()
        if not field.is_required()
    }
