"""Protobuf wire-format primitives for the hot paths (Insert requests, Sample responses).

The generated classes copy every bytes field at least twice (into the message, out of
it); for ~10 MB batches that costs more than gRPC's own transport. Encoding straight
from numpy buffers and decoding to views of the received bytes keeps one copy per side.
The result is ordinary protobuf: any client built from replay.proto interoperates.
"""
from __future__ import annotations

VARINT, I64, LEN, I32 = 0, 1, 2, 5


class WireError(ValueError):
    """Bytes that are not a well-formed message of the expected type."""


def varint(value: int) -> bytes:
    if value < 0:
        value += 1 << 64  # int64: two's complement in ten bytes
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def tag(field: int, wire_type: int) -> bytes:
    return varint(field << 3 | wire_type)


def len_prefix(field: int, length: int) -> bytes:
    return tag(field, LEN) + varint(length)


def read_varint(buf, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= end or shift > 63:
            raise WireError("truncated or overlong varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7


def fields(buf, start: int, end: int):
    """Yield (field number, wire type, value, payload end) for each field in buf[start:end]:
    for VARINT the value, for LEN the payload start, for fixed types their start."""
    pos = start
    while pos < end:
        key, pos = read_varint(buf, pos, end)
        number, wire_type = key >> 3, key & 7
        if number == 0:
            raise WireError("field number 0")
        if wire_type == VARINT:
            value, pos = read_varint(buf, pos, end)
            yield number, wire_type, value, pos
        elif wire_type == LEN:
            length, pos = read_varint(buf, pos, end)
            if pos + length > end:
                raise WireError(f"field {number}: length {length} runs past the end of the message")
            yield number, wire_type, pos, pos + length
            pos += length
        elif wire_type in (I64, I32):
            size = 8 if wire_type == I64 else 4
            if pos + size > end:
                raise WireError(f"field {number}: truncated fixed-size value")
            yield number, wire_type, pos, pos + size
            pos += size
        else:
            raise WireError(f"field {number}: unsupported wire type {wire_type}")


def expect(number: int, wire_type: int, want: int, what: str) -> None:
    if wire_type != want:
        raise WireError(f"{what} (field {number}) has wire type {wire_type}, expected {want}")


def read_int64s(buf, wire_type: int, value: int, end: int, signed: bool = True) -> list[int]:
    """A repeated integer field occurrence, packed (LEN) or not (VARINT)."""
    if wire_type == VARINT:
        values = [value]
    elif wire_type == LEN:
        values, pos = [], value
        while pos < end:
            v, pos = read_varint(buf, pos, end)
            values.append(v)
    else:
        raise WireError(f"repeated integer with wire type {wire_type}")
    if signed:
        values = [v - (1 << 64) if v >= 1 << 63 else v for v in values]
    return values


def read_str(buf, start: int, end: int, what: str) -> str:
    try:
        return bytes(buf[start:end]).decode("utf-8")
    except UnicodeDecodeError as err:
        raise WireError(f"{what} is not UTF-8") from err
