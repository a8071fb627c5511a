"""CDR bytes the node writes by hand, in a module that imports nothing heavy (no torch, no numpy), so that the
candidate process (:mod:`.candidate_process`) starts fast and small."""
from __future__ import annotations

import math


def multiarray_header(shape: tuple, labels: list[str]) -> bytes:
    """The serialized ``std_msgs/msg/Float32MultiArray`` (XCDR1 little endian, the layout
    :class:`.convert.RawMultiArray` reads) of an array of ``shape`` with one labelled dim per axis, up to its
    data: this header followed by the array's float32 bytes (row-major) is the message
    :func:`.convert.multiarray_out` gives, byte for byte (alignment padding zero)."""
    head = bytearray(b"\x00\x01\x00\x00")
    head += len(shape).to_bytes(4, "little")
    stride = count = math.prod(int(s) for s in shape)
    for label, size in zip(labels, shape):
        text = label.encode() + b"\x00"
        head += len(text).to_bytes(4, "little") + text
        head += b"\x00" * (-(len(head) - 4) % 4)
        head += int(size).to_bytes(4, "little") + int(stride).to_bytes(4, "little")
        stride //= max(int(size), 1)
    head += (0).to_bytes(4, "little") + count.to_bytes(4, "little")
    return bytes(head)
