"""A PLY file's header, read and checked against the file's size before any reader allocates.

A PLY header (ASCII text up to ``end_header``; Turk's format, as written by MeshLab,
Open3D, CloudCompare, COLMAP, PCL and trimesh) declares each element's count and
properties, so it promises how many bytes its data needs at least:

- ``binary_little_endian`` / ``binary_big_endian``: per element row, the sizes of its scalar
  properties plus the count field of each list property (a list may be empty);
- ``ascii``: two bytes per value (one digit and one separator), the count of each list
  included.

A file shorter than that is refused with one line before trimesh (or anything else)
allocates for the declared counts: a header claiming 10^12 vertices in a 1 kB file is corrupt
or crafted. Only the header is read here (at most :data:`MAX_HEADER_BYTES`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from hnf_cli.errors import HnfError
from hnf_cli.io.limits import check_regular_file

__all__ = ["MAX_HEADER_BYTES", "PLY_TYPE_BYTES", "PlyElement", "PlyHeader", "check_ply_file", "check_ply_lists",
           "parse_ply_header"]

MAX_HEADER_BYTES = 64 * 2**10
"""Longest header read (real headers are a few hundred bytes, with comments a few kB)."""
PLY_TYPE_BYTES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
                  "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8,
                  "int64": 8, "uint64": 8, "float16": 2}
"""Bytes of each PLY scalar type (the PLY 1.0 names, their sized aliases, and the 64-bit integer
and half types trimesh also reads)."""
FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


@dataclass(frozen=True)
class PlyElement:
    """One ``element NAME COUNT`` of a header and its properties."""

    name: str
    count: int
    scalars: tuple[tuple[str, str], ...]
    """(property name, PLY type) of each scalar property, in file order."""
    lists: tuple[tuple[str, str, str], ...]
    """(property name, count type, item type) of each list property, in file order."""
    list_flags: tuple[bool, ...] = ()
    """Whether each property, in file order, is a list (scalars and lists may interleave)."""

    @property
    def property_names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.scalars) + tuple(name for name, _, _ in self.lists)

    def min_bytes(self, ascii_format: bool) -> int:
        """The fewest data bytes ``count`` rows of this element can take."""
        if ascii_format:
            return self.count * 2 * (len(self.scalars) + len(self.lists))
        row = sum(PLY_TYPE_BYTES[t] for _, t in self.scalars) + sum(PLY_TYPE_BYTES[c] for _, c, _ in self.lists)
        return self.count * row


@dataclass(frozen=True)
class PlyHeader:
    """A parsed PLY header: its format, elements and where the data starts (bytes)."""

    format: str
    elements: tuple[PlyElement, ...]
    data_offset: int

    def element(self, name: str) -> PlyElement | None:
        return next((e for e in self.elements if e.name == name), None)

    def min_data_bytes(self) -> int:
        return sum(e.min_bytes(self.format == "ascii") for e in self.elements)


def parse_ply_header(head: bytes, what: str) -> PlyHeader:
    """The header at the start of ``head`` (the file's first bytes); :class:`HnfError` naming
    ``what`` when it is not a PLY header.

    >>> h = parse_ply_header(b"ply\\nformat ascii 1.0\\nelement vertex 2\\nproperty float x\\nend_header\\n", "f")
    >>> h.format, h.elements[0].count, h.min_data_bytes()
    ('ascii', 2, 4)
    """
    if not head.startswith(b"ply"):
        raise HnfError(f"cannot read {what}: it is not a PLY file (it does not start with 'ply')")
    lines: list[str] = []
    position, data_offset = 0, -1
    while data_offset < 0:
        newline = head.find(b"\n", position)
        stop = len(head) if newline < 0 else newline
        line = head[position:stop].decode("ascii", errors="replace").strip()
        if "end_header" in line.split():  # as trimesh reads it: the first line holding the word
            data_offset = stop if newline < 0 else newline + 1
        elif newline < 0:
            raise HnfError(f"{what} has no PLY end_header line in its first {MAX_HEADER_BYTES // 1024} kB "
                           "(truncated, or not a PLY file)")
        else:
            lines.append(line)
            position = newline + 1
    fmt: str | None = None
    elements: list[PlyElement] = []
    current: dict | None = None

    def close() -> None:
        if current is not None:
            elements.append(PlyElement(current["name"], current["count"], tuple(current["scalars"]),
                                       tuple(current["lists"]), tuple(current["flags"])))

    for number, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if len(words) < 2 or words[1] not in FORMATS:
                raise HnfError(f"{what}: PLY header line {number} names format {_short(line)!r}; hnf reads "
                               f"{', '.join(FORMATS)}")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit() or len(words[2]) > 19:
                raise HnfError(f"{what}: PLY header line {number} ({_short(line)!r}) is not 'element NAME COUNT' "
                               "with a non-negative integer count")
            close()
            current = {"name": words[1], "count": int(words[2]), "scalars": [], "lists": [], "flags": []}
        elif words[0] == "property":
            if current is None:
                raise HnfError(f"{what}: PLY header line {number} declares a property before any element")
            types = words[2:4] if len(words) == 5 and words[1] == "list" else words[1:2] if len(words) == 3 else None
            if types is None or any(t not in PLY_TYPE_BYTES for t in types):
                raise HnfError(f"{what}: PLY header line {number} ({_short(line)!r}) is not a property of a known "
                               f"type ({', '.join(sorted(PLY_TYPE_BYTES))})")
            current["flags"].append(words[1] == "list")
            if words[1] == "list":
                current["lists"].append((words[4], words[2], words[3]))
            else:
                current["scalars"].append((words[2], words[1]))
    close()
    if fmt is None:
        raise HnfError(f"{what}: its PLY header has no format line")
    return PlyHeader(fmt, tuple(elements), data_offset)


def check_ply_file(path: str | Path, what: str) -> PlyHeader:
    """Read ``path``'s PLY header and refuse (one line) a file shorter than its header promises.

    ``path`` must be a regular file (:func:`~hnf_cli.io.limits.check_regular_file`); ``what``
    names its role in messages (``"--reference"``, ``"mesh"``).
    """
    size = check_regular_file(path, what)
    what = f"{what} {path}"
    with open(path, "rb") as handle:
        head = handle.read(MAX_HEADER_BYTES)
    header = parse_ply_header(head, what)
    have = size - header.data_offset
    need = header.min_data_bytes()
    if need > have:
        counts = ", ".join(f"{e.count:,} {e.name}" for e in header.elements if e.count)
        raise HnfError(f"{what}: its PLY header declares {counts} ({header.format}), at least {need:,} bytes of "
                       f"data, but the file holds {max(have, 0):,} after the header (corrupt or crafted)")
    return header


def check_ply_lists(path: str | Path, loaded: object, what: str) -> None:
    """Refuse (one line) a PLY file whose list properties (face ``vertex_indices``) do not hold
    the counts they declare, after trimesh read it as ``loaded``: trimesh sizes a binary list by
    its first row and an ASCII one by its columns, so a row declaring 2^28 indices followed by
    three, or ``4000000000 0 1 2``, would otherwise be read as a triangle silently.

    Binary: every row's count against the list length trimesh read (its raw element data);
    ASCII: every row of an element with a list, scalars one value each, lists their count.
    """
    import numpy as np

    with open(path, "rb") as handle:
        header = parse_ply_header(handle.read(MAX_HEADER_BYTES), f"{what} {path}")
        if not any(element.lists and element.count for element in header.elements):
            return
        if header.format == "ascii":
            handle.seek(header.data_offset)
            _check_ascii_lists(header, handle.read().decode("utf-8", errors="replace").splitlines(), f"{what} {path}")
            return
    raw = (getattr(loaded, "metadata", None) or {}).get("_ply_raw") or {}
    for element in header.elements:
        data = (raw.get(element.name) or {}).get("data")
        names = getattr(getattr(data, "dtype", None), "names", None)
        if not element.lists or names is None:
            continue
        for name, _, _ in element.lists:
            column = data[name] if name in names else None
            fields = getattr(getattr(column, "dtype", None), "names", None)
            if fields is None or len(fields) != 2:
                continue
            counts, items = column[fields[0]], column[fields[1]]
            length = items.shape[1] if items.ndim == 2 else 1
            bad = np.flatnonzero(counts != length)
            if len(bad):
                raise HnfError(f"{what} {path}: {element.name} row {int(bad[0])} declares {int(counts[bad[0]]):,} "
                               f"{name} but the rows hold {length} (truncated, corrupt or crafted)")


def _check_ascii_lists(header: PlyHeader, lines: list[str], what: str) -> None:
    """The ASCII rows (one a line, elements in header order) hold exactly the values they declare."""
    row = 0
    for element in header.elements:
        rows = lines[row:row + element.count]
        row += element.count
        if not element.lists:
            continue
        # PLY rows are in property order; a list's count precedes its items
        order = element.list_flags or (False,) * len(element.scalars) + (True,) * len(element.lists)
        for number, line in enumerate(rows):
            values = line.split()
            at = 0
            for is_list in order:
                if not is_list:
                    at += 1
                    continue
                count = values[at] if at < len(values) else ""
                if not count.isdigit() or int(count) > len(values):
                    raise HnfError(f"{what}: {element.name} row {number} declares {_short(count, 20) or 'no'} list "
                                   f"items but holds {max(len(values) - at - 1, 0)} (truncated, corrupt or crafted)")
                at += 1 + int(count)
            if at != len(values):
                raise HnfError(f"{what}: {element.name} row {number} holds {len(values)} values, its header and "
                               f"list counts declare {at} (truncated, corrupt or crafted)")


def _short(text: str, limit: int = 60) -> str:
    return text if len(text) <= limit else text[:limit] + "..."
