"""A vectorized protobuf wire-format decoder for flat messages (scalars and packed numbers).

Decoding 52k ``Transition`` messages one by one with the protobuf runtime costs ~0.42 s, most
of it in turning each packed ``repeated float`` into Python floats. Here all messages of a
block are parsed together: each iteration reads the next field of every message still open
with a few numpy operations, so there are as many iterations as the longest message has
fields (13 here), whatever the number of messages (52k in ~0.12 s). It implements the wire
rules that matter for such messages: fields in any order, unknown fields skipped, a singular
field seen twice keeps the last value. Anything
it does not handle (groups, an unpacked repeated field, a packed field split in two) makes
``decode_flat`` return None, and the caller falls back to the protobuf runtime.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

Kind = Literal["uint", "sint", "bool", "double", "float", "packed_float", "packed_double"]
_WIRE_TYPE: dict[str, int] = {
    "uint": 0,
    "sint": 0,
    "bool": 0,
    "double": 1,
    "float": 5,
    "packed_float": 2,
    "packed_double": 2,
}
_MAX_VARINT = 10


class WireError(ValueError):
    """The bytes are not valid protobuf."""


@dataclass(frozen=True, slots=True)
class Packed:
    """A packed field of K messages: all values in message order, and how many per message."""

    values: NDArray[np.float64] | NDArray[np.float32]
    counts: NDArray[np.int64]


def _read_varints(buf: NDArray[np.uint8], pos: NDArray[np.int64]) -> tuple[NDArray[np.uint64], NDArray[np.int64]]:
    """Varints starting at ``pos`` (M,) → values (M,) uint64 and the positions after them."""
    if len(pos) and int(pos.max()) >= len(buf):
        raise WireError("varint past the end of the buffer")
    first = buf[pos]
    values = first.astype(np.uint64)
    after = pos + 1
    long = np.flatnonzero(first >= 0x80)  # tags and short lengths are one byte: the common case
    if long.size:
        window = np.arange(_MAX_VARINT)
        index = np.minimum(pos[long, None] + window, len(buf) - 1)  # (L, 10); reads past the end are masked
        raw = buf[index].astype(np.uint64)
        ends = raw < 0x80
        if not ends.any(axis=1).all():
            raise WireError("unterminated varint")
        length = ends.argmax(axis=1) + 1  # (L,) bytes in each varint
        shifted = (raw & np.uint64(0x7F)) << (np.uint64(7) * window.astype(np.uint64))
        values[long] = np.bitwise_or.reduce(np.where(window[None, :] < length[:, None], shifted, np.uint64(0)), axis=1)
        after[long] = pos[long] + length
    return values, after


def _gather(buf: NDArray[np.uint8], pos: NDArray[np.int64], width: int, dtype: str) -> NDArray[np.generic]:
    """Little-endian fixed-width values at byte positions ``pos``."""
    if len(pos) and int(pos.max()) + width > len(buf):
        raise WireError("fixed-width field past the end of the buffer")
    return np.ascontiguousarray(buf[pos[:, None] + np.arange(width)]).view(dtype).ravel()


def decode_flat(
    data: bytes, starts: NDArray[np.int64], ends: NDArray[np.int64], fields: dict[int, Kind]
) -> dict[int, NDArray[np.generic] | Packed] | None:
    """Decode K messages laid out in ``data`` at [starts[k], ends[k]).

    Args:
        data: the bytes of all messages.
        starts, ends: (K,) byte range of each message.
        fields: field number → kind; other field numbers are skipped.

    Returns:
        Field number → (K,) values (absent fields: 0 / False), or ``Packed`` for packed
        fields; None if the messages use an encoding this decoder leaves to the runtime.

    Raises:
        WireError: the bytes are not valid protobuf.
    """
    buf = np.frombuffer(data, dtype=np.uint8)
    count = len(starts)
    if count and (int(ends.max()) > len(buf) or (starts > ends).any()):
        raise WireError("message ranges outside the buffer")
    out: dict[int, NDArray[np.generic]] = {}
    for number, field_kind in fields.items():
        dtype = {"uint": np.uint64, "sint": np.int64, "bool": np.bool_, "double": np.float64, "float": np.float32}.get(field_kind)
        if dtype is not None:
            out[number] = np.zeros(count, dtype=dtype)
    packed: dict[int, list[tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]]] = {
        n: [] for n, k in fields.items() if k.startswith("packed")
    }
    seen_packed = {n: np.zeros(count, dtype=bool) for n in packed}
    pos = starts.astype(np.int64).copy()
    open_ = np.flatnonzero(pos < ends)
    while open_.size:
        tags, after = _read_varints(buf, pos[open_])
        numbers, wire = (tags >> np.uint64(3)).astype(np.int64), (tags & np.uint64(7)).astype(np.int64)
        if (numbers == 0).any() or np.isin(wire, (3, 4, 6, 7)).any():
            if np.isin(wire, (3, 4)).any():
                return None  # groups: legal but never written for proto3 messages
            raise WireError("invalid tag")
        new_pos = np.empty_like(after)
        for wt in np.unique(wire).tolist():
            sel = wire == wt
            msgs, numbers_wt, at = open_[sel], numbers[sel], after[sel]
            if wt == 0:
                values, nxt = _read_varints(buf, at)
                for number in np.unique(numbers_wt).tolist():
                    kind = fields.get(number)
                    if kind is None:
                        continue
                    if _WIRE_TYPE[kind] != 0:
                        return None
                    hit = numbers_wt == number
                    raw = values[hit]
                    if kind == "sint":  # zigzag
                        out[number][msgs[hit]] = (raw >> np.uint64(1)).astype(np.int64) ^ -(raw & np.uint64(1)).astype(np.int64)
                    elif kind == "bool":
                        out[number][msgs[hit]] = raw != 0
                    else:
                        out[number][msgs[hit]] = raw
            elif wt in (1, 5):
                width = 8 if wt == 1 else 4
                nxt = at + width
                for number in np.unique(numbers_wt).tolist():
                    kind = fields.get(number)
                    if kind is None:
                        continue
                    if _WIRE_TYPE[kind] != wt:
                        return None  # e.g. an unpacked repeated float
                    hit = numbers_wt == number
                    out[number][msgs[hit]] = _gather(buf, at[hit], width, "<f8" if wt == 1 else "<f4")
            else:  # wt == 2, length-delimited
                lengths, data_at = _read_varints(buf, at)
                lengths = lengths.astype(np.int64)
                nxt = data_at + lengths
                for number in np.unique(numbers_wt).tolist():
                    kind = fields.get(number)
                    if kind is None:
                        continue
                    if _WIRE_TYPE[kind] != 2:
                        return None
                    hit = numbers_wt == number
                    if seen_packed[number][msgs[hit]].any():
                        return None  # a packed field split over several records
                    seen_packed[number][msgs[hit]] = True
                    packed[number].append((msgs[hit], data_at[hit], lengths[hit]))
            new_pos[sel] = nxt
        pos[open_] = new_pos
        if (pos[open_] > ends[open_]).any():
            raise WireError("field runs past the end of its message")
        open_ = open_[pos[open_] < ends[open_]]
    result: dict[int, NDArray[np.generic] | Packed] = dict(out)
    for number, records in packed.items():
        width = 4 if fields[number] == "packed_float" else 8
        result[number] = _collect_packed(data, records, count, width)
    return result


def _collect_packed(
    data: bytes,
    records: list[tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]],
    count: int,
    width: int,
) -> Packed:
    """Concatenate each message's packed bytes in message order and view them as numbers."""
    dtype = "<f4" if width == 4 else "<f8"
    if not records:
        return Packed(values=np.zeros(0, dtype=dtype), counts=np.zeros(count, dtype=np.int64))
    msgs, at, lengths = (np.concatenate(parts) for parts in zip(*records, strict=True))
    if (lengths % width).any():
        raise WireError("packed field length is not a multiple of its element size")
    order = np.argsort(msgs, kind="stable")
    msgs, at, lengths = msgs[order], at[order], lengths[order]
    counts = np.zeros(count, dtype=np.int64)
    counts[msgs] = lengths // width
    view = memoryview(data)
    # A join of memoryview slices copies each range once; numpy fancy indexing needed a
    # per-byte index array (8 bytes of index per byte of data) and was 10× slower.
    joined = b"".join([view[a:b] for a, b in zip(at.tolist(), (at + lengths).tolist(), strict=True)])
    return Packed(values=np.frombuffer(joined, dtype=dtype), counts=counts)
