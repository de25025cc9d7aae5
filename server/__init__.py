"""The tcsm server: the semantic map, its store, the queries, and the REST and zenoh transports."""

from tcsm.server.map import SemanticMap
from tcsm.server.map_types import MapSettings

__all__ = ["MapSettings", "SemanticMap"]
