"""Weights messages taken apart and put back together, as `common.protocol.wire` documents."""

from __future__ import annotations

import math

import msgpack

from common.protocol import wire


def split_weights(data: bytes) -> tuple[dict, list[bytes]]:
    """A weights message's header map and each tensor's data, read as the wire docstring says
    (msgpack header, zero padding to a multiple of 16, the data in order)."""
    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(data)
    head = unpacker.unpack()
    offset = unpacker.tell()
    offset += -offset % 16
    datas = []
    for t in head["tensors"]:
        size = 4 * math.prod(t["shape"])
        datas.append(data[offset:offset + size])
        offset += size
    assert offset == len(data)
    return head, datas


def join_weights(head: dict, datas: list[bytes], *, fix_checksum: bool = False) -> bytes:
    """The weights message of `head` and `datas` (what `split_weights` took apart), its
    checksum recomputed when asked (a consistent message with a bad value in it)."""
    if fix_checksum:
        head = {**head, "checksum": wire._checksum(
            [(t["name"], tuple(t["shape"]), d) for t, d in zip(head["tensors"], datas,
                                                               strict=True)])}
    return wire.frame_weights(head, datas)
