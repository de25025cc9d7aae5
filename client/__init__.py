"""The Python client of tcsm: `MapClient` over HTTP or zenoh, and `MapReplica`, a local copy of a
map fed by the delta stream; recordings read as frames in `tcsm.client.recordings`, and posted by
`tcsm ingest` (`tcsm.client.ingest`); ROS 2 in and out in `tcsm.client.ros`. It imports only
`tcsm.schemas` of tcsm (never the server)."""

from tcsm.client.map_client import MapClient
from tcsm.client.replica import MapReplica
from tcsm.client.transports import NoReplyError, NoServerError, TcsmError

__all__ = ["MapClient", "MapReplica", "NoReplyError", "NoServerError", "TcsmError"]
