"""Read (and extend) the few parts of an ONNX file the segmenter needs, straight from the protobuf.

OpenCV DNN does not expose an ONNX model's `metadata_props`, and the `onnx` package is not a
dependency, so this module walks the protobuf wire format itself: ModelProto's ir_version (1),
producer (2, 3), graph (7: its inputs 11, outputs 12 and initializer names 5), opset_import (8) and
metadata_props (14, StringStringEntryProto {1: key, 2: value}). Everything else is skipped by length,
so a 100 MB model costs one read and a walk over its top-level fields and graph nodes' headers.

Field numbers are from onnx/onnx.proto3 (ModelProto, GraphProto, ValueInfoProto, TypeProto,
TensorShapeProto). A file that is not well-formed protobuf, or has no graph, is refused with
BadInput naming the byte offset where reading failed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..errors import BadInput, require_file, unreadable

# ModelProto
_IR_VERSION, _PRODUCER_NAME, _PRODUCER_VERSION, _GRAPH, _OPSET_IMPORT, _METADATA_PROPS = 1, 2, 3, 7, 8, 14
# GraphProto
_GRAPH_NODE, _GRAPH_INITIALIZER, _GRAPH_INPUT, _GRAPH_OUTPUT = 1, 5, 11, 12
_TENSOR_NAME = 8  # TensorProto.name
_NODE_OP_TYPE = 4  # NodeProto.op_type

_VARINT, _I64, _LEN, _I32 = 0, 1, 2, 5

ELEM_TYPES = {1: "float32", 2: "uint8", 3: "int8", 5: "int16", 6: "int32", 7: "int64", 9: "bool",
              10: "float16", 11: "float64", 16: "bfloat16"}


class _Malformed(Exception):
    """Internal: the bytes are not valid protobuf at `offset`."""

    def __init__(self, offset: int, what: str) -> None:
        super().__init__(what)
        self.offset, self.what = offset, what


@dataclass(frozen=True)
class TensorInfo:
    """One graph input or output: name, element type and shape (an int, or a name for a dynamic axis)."""

    name: str
    elem_type: str
    shape: tuple[int | str, ...] | None  # None: the file does not say


@dataclass(frozen=True)
class OnnxModel:
    """What an ONNX file says about itself, without its weights."""

    ir_version: int
    producer: str
    opsets: dict[str, int]  # domain ("" = ai.onnx) -> version
    inputs: tuple[TensorInfo, ...]  # graph inputs that are not initializers
    outputs: tuple[TensorInfo, ...]
    metadata: dict[str, str]
    op_types: frozenset[str] = frozenset()  # operator types used by the graph's nodes


def read_onnx(path: str | os.PathLike[str]) -> OnnxModel:
    """Parse an ONNX file's header, graph signature and metadata. Raises InputMissing or BadInput."""
    path = Path(path)
    require_file(path, "ONNX model")  # not a device or a FIFO, which would be read without end
    try:
        data = path.read_bytes()
    except OSError as e:
        raise unreadable(e, path, "ONNX model") from None
    return parse_onnx(data, where=str(path))


def parse_onnx(data: bytes, where: str = "model") -> OnnxModel:
    if not data:
        raise BadInput(f"{where} is empty, not an ONNX model")
    buf = memoryview(data)
    try:
        ir_version = 0
        producer = ""
        producer_version = ""
        graph: tuple[int, int] | None = None
        opsets: dict[str, int] = {}
        metadata: dict[str, str] = {}
        for num, wt, val in _fields(buf, 0, len(buf)):
            if num == _IR_VERSION and wt == _VARINT:
                ir_version = val
            elif num == _PRODUCER_NAME and wt == _LEN:
                producer = _text(buf, val)
            elif num == _PRODUCER_VERSION and wt == _LEN:
                producer_version = _text(buf, val)
            elif num == _GRAPH and wt == _LEN:
                graph = val
            elif num == _OPSET_IMPORT and wt == _LEN:
                sub = dict(_scalars(buf, val))
                opsets[_str_field(buf, sub, 1)] = sub[2] if isinstance(sub.get(2), int) else 0
            elif num == _METADATA_PROPS and wt == _LEN:
                sub = dict(_scalars(buf, val))
                metadata[_str_field(buf, sub, 1)] = _str_field(buf, sub, 2)
        if graph is None:
            raise _Malformed(len(buf), "no graph (ModelProto field 7)")
        if not 1 <= ir_version <= 64:
            raise _Malformed(0, f"implausible ir_version {ir_version}")
        inputs, outputs, op_types = _graph_signature(buf, graph)
    except _Malformed as e:
        raise BadInput(f"{where} is not a valid ONNX model: {e.what} at byte {e.offset}",
                       "is the file truncated, or not an .onnx export?") from None
    version = f"{producer} {producer_version}".strip()
    return OnnxModel(ir_version, version, opsets, inputs, outputs, metadata, frozenset(op_types))


def with_metadata(data: bytes, metadata: dict[str, str]) -> bytes:
    """The same ONNX file with `metadata` added as metadata_props (keys must not be there yet).

    Repeated protobuf fields may appear anywhere in a message, so appending encoded entries to the
    serialized ModelProto is a valid edit (it is what `onnx` would write, give or take field order).
    """
    present = parse_onnx(data).metadata
    clash = sorted(set(present) & set(metadata))
    if clash:
        raise BadInput(f"metadata keys already present: {', '.join(clash)}")
    out = bytearray(data)
    for key, value in metadata.items():
        entry = _len_field(1, key.encode()) + _len_field(2, value.encode())
        out += _len_field(_METADATA_PROPS, entry)
    return bytes(out)


# --- wire format -------------------------------------------------------------------------------------


def _varint(buf: memoryview, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    start = pos
    while True:
        if pos >= end:
            raise _Malformed(start, "varint runs past the end of its message")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            raise _Malformed(start, "varint longer than 10 bytes")


def _fields(buf: memoryview, pos: int, end: int):  # -> Iterator[tuple[int, int, int | tuple[int, int]]]
    """(field number, wire type, value) for each field of the message in buf[pos:end]; a LEN value
    is the (start, end) of its bytes."""
    while pos < end:
        at = pos
        key, pos = _varint(buf, pos, end)
        num, wt = key >> 3, key & 7
        if num == 0:
            raise _Malformed(at, "field number 0")
        if wt == _VARINT:
            val, pos = _varint(buf, pos, end)
            yield num, wt, val
        elif wt == _LEN:
            n, pos = _varint(buf, pos, end)
            if pos + n > end:
                raise _Malformed(at, f"field {num} claims {n} bytes, only {end - pos} left")
            yield num, wt, (pos, pos + n)
            pos += n
        elif wt in (_I64, _I32):
            n = 8 if wt == _I64 else 4
            if pos + n > end:
                raise _Malformed(at, f"field {num} is cut off")
            yield num, wt, int.from_bytes(buf[pos:pos + n], "little")
            pos += n
        else:
            raise _Malformed(at, f"unsupported wire type {wt} (field {num})")


def _scalars(buf: memoryview, span: tuple[int, int]):
    for num, _, val in _fields(buf, *span):
        yield num, val


def _str_field(buf: memoryview, sub: dict[int, int | tuple[int, int]], num: int) -> str:
    span = sub.get(num)
    return _text(buf, span) if isinstance(span, tuple) else ""


def _text(buf: memoryview, span: tuple[int, int]) -> str:
    try:
        return bytes(buf[span[0]:span[1]]).decode("utf-8")
    except UnicodeDecodeError:
        raise _Malformed(span[0], "a string field is not UTF-8") from None


def _graph_signature(buf: memoryview, span: tuple[int, int]
                     ) -> tuple[tuple[TensorInfo, ...], tuple[TensorInfo, ...], set[str]]:
    inputs: list[TensorInfo] = []
    outputs: list[TensorInfo] = []
    initializers: set[str] = set()
    op_types: set[str] = set()
    for num, wt, val in _fields(buf, *span):
        if wt != _LEN:
            continue
        if num == _GRAPH_INPUT:
            inputs.append(_value_info(buf, val))
        elif num == _GRAPH_OUTPUT:
            outputs.append(_value_info(buf, val))
        elif num == _GRAPH_INITIALIZER:
            for n, w, v in _fields(buf, *val):
                if n == _TENSOR_NAME and w == _LEN:
                    initializers.add(_text(buf, v))
        elif num == _GRAPH_NODE:
            for n, w, v in _fields(buf, *val):
                if n == _NODE_OP_TYPE and w == _LEN:
                    op_types.add(_text(buf, v))
    # IR < 4 lists initializers among the inputs too; they are weights, not inputs to feed.
    return tuple(i for i in inputs if i.name not in initializers), tuple(outputs), op_types


def _value_info(buf: memoryview, span: tuple[int, int]) -> TensorInfo:
    name, elem, shape = "", "unknown", None
    for num, wt, val in _fields(buf, *span):
        if num == 1 and wt == _LEN:
            name = _text(buf, val)
        elif num == 2 and wt == _LEN:  # TypeProto
            for tn, tw, tv in _fields(buf, *val):
                if tn == 1 and tw == _LEN:  # TypeProto.Tensor
                    for n, w, v in _fields(buf, *tv):
                        if n == 1 and w == _VARINT:
                            elem = ELEM_TYPES.get(v, f"type {v}")
                        elif n == 2 and w == _LEN:
                            shape = _shape(buf, v)
    return TensorInfo(name, elem, shape)


def _shape(buf: memoryview, span: tuple[int, int]) -> tuple[int | str, ...]:
    dims: list[int | str] = []
    for num, wt, val in _fields(buf, *span):
        if num == 1 and wt == _LEN:  # Dimension
            dim: int | str = "?"
            for n, w, v in _fields(buf, *val):
                if n == 1 and w == _VARINT:
                    dim = v
                elif n == 2 and w == _LEN:
                    dim = _text(buf, v) or "?"
            dims.append(dim)
    return tuple(dims)


def _encode_varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _len_field(num: int, payload: bytes) -> bytes:
    return _encode_varint(num << 3 | _LEN) + _encode_varint(len(payload)) + payload
