"""The tcsm server: the semantic map (TCSM update and queries), and later persistence and transports."""

from tcsm.server.map import MapSettings, SemanticMap

__all__ = ["MapSettings", "SemanticMap"]
