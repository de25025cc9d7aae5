"""The tcsm server: the semantic map, its store, the queries, and the REST and zenoh transports."""

from tcsm.server.map import MapSettings, SemanticMap

__all__ = ["MapSettings", "SemanticMap"]
