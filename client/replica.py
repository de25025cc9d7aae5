"""`MapReplica`: a local copy of one map, kept current by the server's delta stream over zenoh.

It subscribes to `tcsm/<map>/delta` first, then fetches a snapshot, so no change falls between
the two. A delta carries the current state of the voxels changed in `seq_from..seq_to`, so one
that overlaps what the replica has is applied as it is; one that starts after `seq + 1` means
deltas were missed (the replica was paused, the network dropped some, the server restarted) and
the replica fetches a fresh snapshot before it applies more (`resyncs` counts those). A delta's
`removed` names the voxels the server removed in that range (a map with free space `decay`):
the replica drops them. A delta that claims a seq beyond what the server answers it has (a
stats query) is refused and counted (`deltas_refused`): on a bus without tokens anyone can put
on the delta key (with tokens the router lets only the server publish there). Given the server's
key (`server_key`), the replica takes only deltas and snapshots the server signed
(`tcsm.schemas.signing`), and counts the others in `deltas_refused`. A server
that comes up (its liveliness token appears: a restart, or this session reconnecting) makes it
fetch one too: the deltas published while its session was away are not followed by a gap it
could see if the load stopped meanwhile.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np

from tcsm.client.transports import ZenohTransport
from tcsm.schemas import keys
from tcsm.schemas.codec import CodecError, unpackb
from tcsm.schemas.voxels import pack_keys, unpack_keys

log = logging.getLogger("tcsm.replica")


class MapReplica:
    """The voxels (index, label, confidence) of one map, as of `seq`."""

    def __init__(
        self,
        map_id: str,
        *,
        session=None,
        connect: list[str] | None = None,
        token: str | None = None,
        server_key: str | list[str] | None = None,
        timeout_s: float = 30.0,
    ):
        self.map_id = map_id
        # With the server's key (its `ed25519:...`, from `tcsm serve`'s start lines or /healthz),
        # only deltas and snapshots the server signed are taken: nobody else on the bus can forge
        # them.
        self.transport = ZenohTransport(
            session=session,
            connect=connect,
            token=token,
            server_key=server_key,
            timeout_s=timeout_s,
        )
        self.seq = 0
        self.resyncs = 0
        self.deltas_applied = 0
        self.deltas_refused = 0  # claimed a seq the server does not have: not the server's
        self._server_seq = 0  # the last seq the server itself said it has (a snapshot, stats)
        self._keys = np.zeros(0, np.int64)  # sorted packed voxel keys
        self._label = np.zeros(0, np.uint16)
        self._confidence = np.zeros(0, np.float32)
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._inbox: queue.Queue = queue.Queue()
        self._subscriber = None
        self._servers = self.transport.session.liveliness().declare_subscriber(
            keys.SERVERS, self._on_server
        )
        self._stopped = False
        self._thread = threading.Thread(
            target=self._run, name=f"tcsm-replica-{map_id}", daemon=True
        )
        self.resume()
        self._thread.start()

    # ------------------------------------------------------------------ API
    def voxels(self) -> dict[str, np.ndarray | int]:
        """index (N, 3) int32, label, confidence, sorted by voxel key, and the seq they reflect."""
        with self._lock:
            return {
                "seq": self.seq,
                "index": unpack_keys(self._keys),
                "label": self._label.copy(),
                "confidence": self._confidence.copy(),
            }

    def wait_for(self, seq: int, timeout_s: float = 30.0) -> bool:
        """Block until the replica reflects `seq` (True) or the timeout passes (False)."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while self.seq < seq:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(left)
        return True

    def pause(self) -> None:
        """Stop listening (deltas sent meanwhile are missed; `resume` catches up)."""
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None

    def resume(self) -> None:
        """Listen again; the next delta shows the gap and triggers a resync."""
        if self._subscriber is None:
            self._subscriber = self.transport.session.declare_subscriber(
                keys.delta(self.map_id), self._inbox.put
            )
            self._inbox.put("snapshot" if self.seq == 0 else "check")

    def close(self) -> None:
        self.pause()
        self._servers.undeclare()
        self._stopped = True
        self._inbox.put(None)
        self._thread.join(timeout=10)
        self.transport.close()

    def __enter__(self) -> MapReplica:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _on_server(self, sample) -> None:
        if sample.kind == self.transport._zenoh.SampleKind.PUT:  # a zenoh callback: enqueue only
            self._inbox.put("check")

    # ------------------------------------------------------------------ the applying thread
    def _run(self) -> None:
        while True:
            item = self._inbox.get()
            if item is None:
                return
            try:
                if item == "snapshot":
                    self._resync(first=True)
                elif item == "check":
                    self._resync()
                else:
                    payload = item.payload.to_bytes()
                    if self._signed_by_the_server(payload, item.attachment):
                        self._apply(unpackb(payload))
            except CodecError as error:
                log.warning("a delta of map %s did not decode: %s", self.map_id, error)
            except Exception:  # noqa: BLE001 - keep following; the next gap resyncs
                log.exception("replica of map %s", self.map_id)
                if not self._stopped:
                    time.sleep(0.5)
                    self._inbox.put("check")

    def _signed_by_the_server(self, payload: bytes, attachment) -> bool:
        verifier = self.transport.verifier
        if verifier is None:
            return True  # no key given: the seq check below is all a replica can do
        if verifier.verify(
            keys.delta(self.map_id), payload, None if attachment is None else attachment.to_bytes()
        ):
            return True
        self.deltas_refused += 1
        log.warning("map %s: refused a delta not signed by the server's key", self.map_id)
        return False

    def _resync(self, first: bool = False) -> None:
        snapshot = self.transport.call("snapshot", self.map_id)
        order = np.argsort(pack_keys(snapshot["index"]))
        with self._changed:
            if snapshot["seq"] >= self.seq:
                self._keys = pack_keys(snapshot["index"])[order]
                self._label = snapshot["label"][order].copy()
                self._confidence = snapshot["confidence"][order].copy()
                self.seq = int(snapshot["seq"])
                self._server_seq = max(self._server_seq, self.seq)
                if not first:
                    self.resyncs += 1
            self._changed.notify_all()

    def _apply(self, delta: dict) -> None:
        seq_from, seq_to = int(delta["seq_from"]), int(delta["seq_to"])
        if seq_to <= self.seq:
            return  # already in the snapshot
        if seq_to > self._server_seq:
            # Anyone on an open bus can put on the delta key: a delta is taken only up to the seq
            # the server answers that it has (one stats query per delta that goes beyond the last).
            self._server_seq = max(
                self._server_seq, int(self.transport.call("stats", self.map_id)["seq"])
            )
            if seq_to > self._server_seq:
                self.deltas_refused += 1
                log.warning(
                    "map %s: refused a delta claiming seq %d..%d, beyond the server's %d: not the "
                    "server's",
                    self.map_id,
                    seq_from,
                    seq_to,
                    self._server_seq,
                )
                return
        if seq_from > self.seq + 1:
            log.info(
                "map %s: deltas %d..%d missed; resyncing", self.map_id, self.seq + 1, seq_from - 1
            )
            self._resync()
            if seq_to <= self.seq:
                return
        incoming = pack_keys(delta["index"])
        removed = pack_keys(delta["removed"]) if "removed" in delta else np.zeros(0, np.int64)
        with self._changed:
            if len(removed):  # voxels the server's free space removed: this copy forgets them too
                keep = ~np.isin(self._keys, removed)
                self._keys, self._label, self._confidence = (
                    self._keys[keep],
                    self._label[keep],
                    self._confidence[keep],
                )
            position = np.searchsorted(self._keys, incoming)
            known = position < len(self._keys)
            known[known] = self._keys[position[known]] == incoming[known]
            self._label[position[known]] = delta["label"][known]
            self._confidence[position[known]] = delta["confidence"][known]
            new = ~known
            if new.any():
                keys_all = np.concatenate([self._keys, incoming[new]])
                order = np.argsort(keys_all, kind="stable")
                self._keys = keys_all[order]
                self._label = np.concatenate([self._label, delta["label"][new]])[order]
                self._confidence = np.concatenate([self._confidence, delta["confidence"][new]])[
                    order
                ]
            self.seq = seq_to
            self.deltas_applied += 1
            self._changed.notify_all()
