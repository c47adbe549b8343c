"""A small OSC 1.0 encoder (and the decoder the tests and listeners use): messages of int32,
float32 and string arguments, big-endian, every part padded to a multiple of 4 bytes."""
from __future__ import annotations

import struct
from typing import List, Sequence, Tuple, Union

Arg = Union[int, float, str]


def _string(text: str) -> bytes:
    raw = text.encode("utf-8") + b"\0"
    return raw + b"\0" * (-len(raw) % 4)


def message(address: str, args: Sequence[Arg]) -> bytes:
    """One OSC message: address pattern, type tags (i int32, f float32, s string), arguments."""
    if not address.startswith("/"):
        raise ValueError(f"OSC address {address!r} must start with '/'")
    tags = ","
    body = []
    for a in args:
        if isinstance(a, bool) or isinstance(a, int):
            tags += "i"
            body.append(struct.pack(">i", int(a)))
        elif isinstance(a, float):
            tags += "f"
            body.append(struct.pack(">f", a))
        elif isinstance(a, str):
            tags += "s"
            body.append(_string(a))
        else:
            raise TypeError(f"OSC argument {a!r}: int, float or str expected")
    return _string(address) + _string(tags) + b"".join(body)


def floats(address: str, values: Sequence[float]) -> bytes:
    """A message of float32 arguments only (the joints: 66 of them), packed in one go."""
    return _string(address) + _string("," + "f" * len(values)) + struct.pack(f">{len(values)}f", *values)


def parse(data: bytes) -> Tuple[str, List[Arg]]:
    """(address, arguments) of one OSC message; ValueError if it is not one."""

    def read_string(pos: int) -> Tuple[str, int]:
        end = data.index(b"\0", pos)
        return data[pos:end].decode("utf-8"), end + 1 + (-(end + 1 - pos) % 4)

    address, pos = read_string(0)
    tags, pos = read_string(pos)
    if not address.startswith("/") or not tags.startswith(","):
        raise ValueError("not an OSC message")
    args: List[Arg] = []
    for tag in tags[1:]:
        if tag == "i":
            args.append(struct.unpack_from(">i", data, pos)[0])
            pos += 4
        elif tag == "f":
            args.append(struct.unpack_from(">f", data, pos)[0])
            pos += 4
        elif tag == "s":
            text, pos = read_string(pos)
            args.append(text)
        else:
            raise ValueError(f"OSC type tag {tag!r} not supported")
    if pos != len(data):
        raise ValueError("OSC message has trailing bytes")
    return address, args
