"""
Recover the messages of a bag whose recorder was killed before it closed the bag.

Such a bag has no metadata.yaml, and its mcap file no summary or footer: rosbag2's
readers and rosbags' refuse it. What the recorder had put on disk (its checkpoints,
``BagWriter.checkpoint``) is read here record by record, up to where the crash cut
the file, and written to a new, complete bag (the damaged one is left as it is). The
sqlite3 storage is read from a copy, where SQLite rolls back the unfinished
transaction.

  itrs_cli recover-bag runs/ep1 [--out runs/ep1_recovered]

No ROS: ``rosbags`` and the mcap record layout (https://mcap.dev/spec) only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
import shutil
import sqlite3
import struct
import tempfile
from typing import Iterator

MCAP_MAGIC = b'\x89MCAP0\r\n'
SCHEMA, CHANNEL, MESSAGE, CHUNK = 0x03, 0x04, 0x05, 0x06


@dataclass
class _Topic:
    name: str
    msgtype: str
    qos: str                         # offered_qos_profiles, as the bag serialised them


@dataclass
class _Scan:
    topics: dict[int, _Topic] = field(default_factory=dict)
    messages: list[tuple[int, int, bytes]] = field(default_factory=list)  # (topic id, ns, cdr)
    cut: bool = False                # the file ends inside a record


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from('<I', buf, pos)
    return buf[pos + 4:pos + 4 + n].decode(), pos + 4 + n


def _records(buf: bytes, pos: int, scan: _Scan) -> Iterator[tuple[int, bytes]]:
    """Yield (opcode, content) from ``pos`` until the end, or until a record is cut."""
    while pos < len(buf):
        if pos + 9 > len(buf):
            scan.cut = True
            return
        op = buf[pos]
        (length,) = struct.unpack_from('<Q', buf, pos + 1)
        end = pos + 9 + length
        if end > len(buf):
            scan.cut = True
            return
        yield op, buf[pos + 9:end]
        pos = end


def _read(records: Iterator[tuple[int, bytes]], scan: _Scan, schemas: dict[int, str]) -> None:
    for op, rec in records:
        if op == SCHEMA:
            (sid,) = struct.unpack_from('<H', rec, 0)
            schemas[sid], _ = _string(rec, 2)
        elif op == CHANNEL:
            cid, sid = struct.unpack_from('<HH', rec, 0)
            topic, pos = _string(rec, 4)
            _, pos = _string(rec, pos)                      # message encoding (cdr)
            (size,) = struct.unpack_from('<I', rec, pos)
            pos, end, meta = pos + 4, pos + 4 + size, {}
            while pos < end:
                key, pos = _string(rec, pos)
                meta[key], pos = _string(rec, pos)
            scan.topics[cid] = _Topic(topic, schemas[sid], meta.get('offered_qos_profiles', ''))
        elif op == MESSAGE:
            cid, _seq, log_time, _publish_time = struct.unpack_from('<HIQQ', rec, 0)
            scan.messages.append((cid, log_time, rec[22:]))
        elif op == CHUNK:
            _start, _end, _size, _crc = struct.unpack_from('<QQQI', rec, 0)
            compression, pos = _string(rec, 28)
            if compression:
                raise ValueError(f'compressed chunks ({compression}) are not supported: the '
                                 'recorder writes none')
            (length,) = struct.unpack_from('<Q', rec, pos)
            inner = rec[pos + 8:pos + 8 + length]
            _read(_records(inner, 0, scan), scan, schemas)


def scan_mcap(path: Path) -> _Scan:
    """Return the topics and every complete message of an mcap file, summary or not."""
    buf = path.read_bytes()
    if not buf.startswith(MCAP_MAGIC):
        raise ValueError(f'{path} is not an mcap file (no magic)' if buf else
                         f'{path} is empty: the recorder wrote nothing before it stopped')
    scan = _Scan()
    _read(_records(buf, len(MCAP_MAGIC), scan), scan, {})
    return scan


def scan_sqlite(path: Path) -> _Scan:
    """Return the topics and committed messages of a .db3 file (read from a copy)."""
    scan = _Scan()
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / path.name
        shutil.copy2(path, copy)
        journal = path.with_name(path.name + '-journal')
        if journal.exists():
            shutil.copy2(journal, copy.with_name(copy.name + '-journal'))
        conn = sqlite3.connect(copy)
        try:
            for tid, name, msgtype, qos in conn.execute(
                    'SELECT id, name, type, offered_qos_profiles FROM topics'):
                scan.topics[tid] = _Topic(name, msgtype, qos)
            scan.messages = [(t, ts, bytes(d)) for t, ts, d in conn.execute(
                'SELECT topic_id, timestamp, data FROM messages ORDER BY id')]
        except sqlite3.DatabaseError as exc:
            raise ValueError(f'{path}: {exc}') from None
        finally:
            conn.close()
    return scan


def recover(path: str | Path, out: str | Path | None = None) -> dict:
    """
    Write what a damaged bag at ``path`` holds to a new bag ``out``; return a summary.

    ``out`` defaults to ``<path>_recovered``. Raises ValueError when the bag is complete
    (it has metadata.yaml) or has no storage file to read.
    """
    from itrs_ros.nodes.bag_writer import BagWriter
    from rosbags.rosbag2.metadata import parse_qos

    path = Path(path)
    if (path / 'metadata.yaml').exists():
        raise ValueError(f'{path} has its metadata.yaml: it was closed, nothing to recover')
    files = sorted(path.glob('*.mcap')) + sorted(path.glob('*.db3'))
    if len(files) != 1:
        raise ValueError(f'{path}: expected one .mcap or .db3 file, found {len(files)}')
    storage = 'mcap' if files[0].suffix == '.mcap' else 'sqlite3'
    scan = scan_mcap(files[0]) if storage == 'mcap' else scan_sqlite(files[0])
    out = Path(out) if out else path.with_name(path.name + '_recovered')
    writer = BagWriter(out, storage)
    used = {tid for tid, _, _ in scan.messages}
    try:
        for tid, topic in scan.topics.items():
            if tid in used:
                writer.add_topic(topic.name, topic.msgtype,
                                 parse_qos(topic.qos) if topic.qos else ())
        for tid, timestamp, cdr in scan.messages:
            topic = scan.topics[tid]
            writer.write(topic.name, topic.msgtype, timestamp, cdr)
    finally:
        writer.close()
    return {'bag': str(out), 'storage': storage, 'counts': dict(writer.counts),
            'cut': scan.cut}
