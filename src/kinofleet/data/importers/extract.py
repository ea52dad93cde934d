"""Bulk extraction of numeric fields from serialised ROS messages (the speed path of bag import).

An importer needs a dozen numbers from each message, and within one topic nearly every message
has the same layout (the only variable-length parts are strings such as ``frame_id``).
:class:`FieldReader` therefore walks the type definition once on the first message to find the
byte offset of every wanted field, and for each later message only checks that the layout is the same — the CDR
encapsulation header and every string length before the wanted fields match the first
message's — before keeping the bytes. Kept messages are decoded in blocks with numpy views.
A message whose layout differs is deserialised with ``rosbags`` instead, so the result is always
what ``rosbags`` would give; only the speed differs (why: docs/decisions.md, 'Importing real logs
(issue 7)', "Reading speed", and 'Data modules: notes moved from their docstrings (issue 21)').

Offsets follow the two wire formats: ROS 1 (packed little-endian, ``uint32`` length before every
string) and CDR as used by ROS 2 (4-byte encapsulation header; every primitive
aligned to its size, at most 8, counted from the end of that header; strings carry a NUL).

    >>> reader = FieldReader(typestore, "nav_msgs/msg/Odometry", ["pose.pose.position.x"], cdr=True)  # doctest: +SKIP
    >>> for raw in raws:                                                                          # doctest: +SKIP
    ...     reader.add(raw)
    >>> x = reader.result()["pose.pose.position.x"]          # (M,) float64                      # doctest: +SKIP
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np

# Wire size and little-endian numpy dtype of the numeric ROS base types.
_NUMERIC: dict[str, tuple[int, str]] = {
    "bool": (1, "u1"),
    "byte": (1, "u1"),
    "char": (1, "u1"),
    "int8": (1, "i1"),
    "uint8": (1, "u1"),
    "int16": (2, "<i2"),
    "uint16": (2, "<u2"),
    "int32": (4, "<i4"),
    "uint32": (4, "<u4"),
    "int64": (8, "<i8"),
    "uint64": (8, "<u8"),
    "float32": (4, "<f4"),
    "float64": (8, "<f8"),
}
_CDR_LE = b"\x00\x01"  # encapsulation header of little-endian CDR
_BLOCK = 8192  # messages decoded per numpy block


def _nodetype():
    from rosbags.interfaces import Nodetype

    return Nodetype


def numeric_fields(typestore, typename: str, prefix: str = "") -> list[str]:
    """Dotted paths of every numeric scalar field of ``typename`` (nested messages expanded)."""
    nt = _nodetype()
    out = []
    for name, desc in typestore.fielddefs[typename][1]:
        if desc[0] == nt.NAME:
            out += numeric_fields(typestore, desc[1], f"{prefix}{name}.")
        elif desc[0] == nt.BASE and desc[1][0] in _NUMERIC:
            out.append(prefix + name)
    return out


def field_type(typestore, typename: str, path: str) -> str | None:
    """The base type of the numeric scalar field at dotted ``path``, or None if there is none."""
    nt = _nodetype()
    typ = typename
    parts = path.split(".")
    for i, part in enumerate(parts):
        fields = dict(typestore.fielddefs.get(typ, ((), ()))[1])
        desc = fields.get(part)
        if desc is None:
            return None
        last = i == len(parts) - 1
        if desc[0] == nt.NAME and not last:
            typ = desc[1]
        elif desc[0] == nt.BASE and last and desc[1][0] in _NUMERIC:
            return desc[1][0]
        else:
            return None
    return None


class _Unsupported(Exception):
    """A layout the fast path does not handle (the slow path takes over)."""


class _Layout:
    """Byte offsets of the wanted fields in one message, and the bytes that pin that layout."""

    def __init__(self, typestore, typename: str, paths: Sequence[str], raw: bytes, cdr: bool) -> None:
        self.offsets: dict[str, tuple[int, str]] = {}
        self.checks: list[tuple[int, bytes]] = [(0, bytes(raw[:2]))] if cdr else []
        self._ts, self._raw, self._cdr = typestore, raw, cdr
        self._base = 4 if cdr else 0
        self._pos = 0  # relative to self._base
        self._want = set(paths)
        self._visit(typename, "")
        if self._want:
            raise _Unsupported(f"fields {sorted(self._want)} not reached")
        self.end = max(off + _NUMERIC[bt][0] for off, bt in self.offsets.values())
        if self.end > len(raw):
            raise _Unsupported("message shorter than its fields")

    def _align(self, n: int) -> None:
        if self._cdr:
            self._pos = (self._pos + n - 1) & -n

    def _length(self) -> int:
        """Read a uint32 length prefix at the current position and pin it as a layout check."""
        self._align(4)
        at = self._base + self._pos
        if at + 4 > len(self._raw):
            raise _Unsupported("truncated")
        chunk = bytes(self._raw[at : at + 4])
        self.checks.append((at, chunk))
        self._pos += 4
        return struct.unpack("<I", chunk)[0]

    def _visit(self, typename: str, prefix: str) -> bool:
        """Walk the fields of ``typename`` from the current position; True once every wanted field is found."""
        nt = _nodetype()
        for name, desc in self._ts.fielddefs[typename][1]:
            path = prefix + name
            if desc[0] == nt.NAME:
                if self._visit(desc[1], path + "."):
                    return True
            elif desc[0] == nt.BASE:
                base = desc[1][0]
                if base == "string":
                    n = self._length()  # CDR lengths count the NUL, ROS 1 has none
                    self._pos += n
                elif base in _NUMERIC:
                    size = _NUMERIC[base][0]
                    self._align(min(size, 8))
                    if path in self._want:
                        self.offsets[path] = (self._base + self._pos, base)
                        self._want.discard(path)
                        if not self._want:
                            return True
                    self._pos += size
                else:
                    raise _Unsupported(base)
            elif desc[0] == nt.ARRAY:
                sub, count = desc[1]
                self._skip_elements(sub, count)
            else:  # sequences (none in the supported types) and anything newer: the rosbags path
                raise _Unsupported(str(desc[0]))
        return False

    def _skip_elements(self, sub, count: int) -> None:
        """Skip a fixed-size array of ``count`` numeric elements."""
        nt = _nodetype()
        if sub[0] == nt.BASE and sub[1][0] in _NUMERIC:
            size = _NUMERIC[sub[1][0]][0]
            self._align(min(size, 8))
            self._pos += size * count
        else:
            raise _Unsupported("array of non-numeric elements")


class FieldReader:
    """Collects wanted numeric fields of a stream of serialised messages of one type.

    ``paths`` are dotted numeric scalar fields (``"header.stamp.sec"``, ``"pose.pose.position.x"``);
    ``cdr`` selects ROS 2 CDR, else ROS 1 serialisation. :meth:`result` returns one array per path
    in the field's own dtype, in message order. ``slow_count`` tells how many messages needed a
    full deserialisation.
    """

    def __init__(self, typestore, typename: str, paths: Sequence[str], cdr: bool) -> None:
        for p in paths:
            if field_type(typestore, typename, p) is None:
                raise ValueError(f"{typename} has no numeric field {p!r}")
        self.typestore, self.typename, self.paths, self.cdr = typestore, typename, list(paths), cdr
        self._layout: _Layout | None = None
        self._tried = False
        self._buf: list[bytes] = []
        self._blocks: list[dict[str, np.ndarray]] = []
        self._slow_idx: list[int] = []
        self._slow_vals: list[tuple] = []
        self._n = 0
        self._end = 0
        self._checks: tuple[tuple[int, int, bytes], ...] = ()

    @property
    def slow_count(self) -> int:
        return len(self._slow_idx)

    def __len__(self) -> int:
        return self._n

    def add(self, raw: bytes) -> None:
        """Take one serialised message (raises what ``rosbags`` raises for an undecodable one)."""
        if not self._tried:
            self._tried = True
            try:
                self._layout = _Layout(self.typestore, self.typename, self.paths, raw, self.cdr)
            except (_Unsupported, struct.error):
                self._layout = None
            if self._layout is not None and (not self.cdr or self._layout.checks[0][1] == _CDR_LE):
                self._end = self._layout.end
                self._checks = tuple((a, a + len(b), b) for a, b in self._layout.checks)
            else:
                self._layout = None
        if self._layout is not None and len(raw) >= self._end:
            for a, b, expect in self._checks:
                if raw[a:b] != expect:
                    break
            else:
                self._buf.append(raw[: self._end])
                self._n += 1
                if len(self._buf) >= _BLOCK:
                    self._flush()
                return
        self._slow_idx.append(self._n)
        self._slow_vals.append(self._deserialize(raw))
        self._n += 1

    def _deserialize(self, raw: bytes) -> tuple:
        ts = self.typestore
        msg = ts.deserialize_cdr(raw, self.typename) if self.cdr else ts.deserialize_ros1(raw, self.typename)
        vals = []
        for p in self.paths:
            obj = msg
            for part in p.split("."):
                obj = getattr(obj, part)
            vals.append(obj)
        return tuple(vals)

    def _flush(self) -> None:
        if not self._buf:
            return
        assert self._layout is not None
        block = np.frombuffer(b"".join(self._buf), dtype=np.uint8).reshape(len(self._buf), self._end)  # (B, end)
        out = {}
        for p in self.paths:
            off, base = self._layout.offsets[p]
            size, dtype = _NUMERIC[base]
            out[p] = np.ascontiguousarray(block[:, off : off + size]).view(dtype)[:, 0]  # (B,)
        self._blocks.append(out)
        self._buf = []

    def result(self) -> dict[str, np.ndarray]:
        """One (M,) array per path, M the number of messages added."""
        self._flush()
        out = {}
        mask = np.ones(self._n, dtype=bool)
        mask[self._slow_idx] = False
        for j, p in enumerate(self.paths):
            dtype = np.dtype(_NUMERIC[field_type(self.typestore, self.typename, p)][1])
            col = np.empty(self._n, dtype=dtype)
            if self._blocks:
                col[mask] = np.concatenate([b[p] for b in self._blocks])
            if self._slow_idx:
                col[~mask] = np.array([v[j] for v in self._slow_vals], dtype=dtype)
            out[p] = col
        return out
