"""Recorders of what a live node receives, decides and commands, written as they come: a ROS 1 bag
(:class:`Ros1BagRecorder`, raw rospy messages) and a ROS 2 bag in MCAP (:class:`Ros2BagRecorder`, CDR bytes as
they went on the wire). Both are read back by ``torquewatch replay`` / ``calibrate`` / ``info``."""

from __future__ import annotations

import io
import threading
from pathlib import Path
from typing import Any

__all__ = ["Ros1BagRecorder", "Ros2BagRecorder"]


def _serialize_ros1(message) -> bytes:
    buffer = io.BytesIO()
    message.serialize(buffer)
    return buffer.getvalue()


class _Recorder:
    """A bag writer used from several callback threads: one lock; :meth:`close` writes the index once."""

    _writer = None

    def close(self) -> None:
        with self._lock:
            if self._writer is not None:
                self._writer.close()
                self._writer = None


class Ros1BagRecorder(_Recorder):
    """Writes raw ROS 1 messages to a bag as they come, in small chunks flushed to disk (an interrupted
    recording keeps what was written; the index is written on close)."""

    def __init__(self, path: Path, chunk_bytes: int = 64 * 1024) -> None:
        from rosbags.rosbag1 import Writer

        self.path = Path(path)
        if self.path.exists():
            self.path.unlink()
        self._writer = Writer(self.path)
        self._writer.chunk_threshold = chunk_bytes
        self._writer.open()
        self._connections: dict[Any, Any] = {}
        self._lock = threading.Lock()
        self.messages = 0

    def write(self, topic: str, message, stamp_s: float, callerid: str | None = None) -> None:
        with self._lock:
            if self._writer is None:
                return
            connection = self._connections.get((topic, callerid))
            if connection is None:
                package, name = message._type.split("/")
                connection = self._writer.add_connection(topic, f"{package}/msg/{name}", msgdef=message._full_text,
                                                         md5sum=message._md5sum, callerid=callerid)
                self._connections[(topic, callerid)] = connection
            chunks_before = len(self._writer.chunks)
            self._writer.write(connection, int(round(stamp_s * 1e9)), _serialize_ros1(message))
            if len(self._writer.chunks) != chunks_before:
                self._writer.bio.flush()
            self.messages += 1


class Ros2BagRecorder(_Recorder):
    """Writes CDR messages (with their 4-byte encapsulation, as on the wire) to a ROS 2 bag: a folder with
    ``metadata.yaml`` and one MCAP file (rosbags' writer; the message definitions of ``distro``'s type store
    are embedded, so any MCAP or ROS 2 tool reads it). The metadata is written on close: a recording that was
    killed keeps its MCAP file, which ``rosbags`` reads only with its metadata: stop the node with SIGINT/SIGTERM."""

    def __init__(self, path: Path, distro: str = "jazzy") -> None:
        import shutil

        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        if self.path.suffix == ".mcap":  # a FILE.mcap asks for the bag folder FILE holding FILE/FILE.mcap
            self.path = self.path.with_suffix("")
        if self.path.exists():
            if not (self.path / "metadata.yaml").exists() and any(self.path.iterdir()):
                raise FileExistsError(f"record: {self.path} exists and is not a ROS 2 bag")
            shutil.rmtree(self.path)
        self._typestore = get_typestore(Stores.ROS2_JAZZY if distro == "jazzy" else Stores.ROS2_HUMBLE)
        self._writer = Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.messages = 0

    def write(self, topic: str, typename: str, cdr: bytes, stamp_s: float) -> None:
        """``typename`` as ``pkg/msg/Name``; ``cdr`` the serialized message with its encapsulation header."""
        with self._lock:
            if self._writer is None:
                return
            connection = self._connections.get(topic)
            if connection is None:
                connection = self._writer.add_connection(topic, typename, typestore=self._typestore)
                self._connections[topic] = connection
            self._writer.write(connection, int(round(stamp_s * 1e9)), bytes(cdr))
            self.messages += 1
