"""ONNX model files without the onnx package: the protobuf wire format of the messages a homing
model uses, so that the companion computer (no torch, no onnx) writes the same file as
homing-export (issue 20).

The messages are frozen dataclasses named and numbered as in onnx.proto (proto2). A field that
is None, or an empty tuple, is absent from the wire; any other value is present, even 0 or ""
(proto2's explicit presence, which onnx's helpers rely on: make_opsetid("", 18) writes the
empty domain). `encode` writes the fields in field-number order, as protobuf's serializers do,
so its bytes are onnx's `SerializeToString()` of the same message
(tests/export/test_onnx_proto.py). `decode` reads the same subset back and refuses any other
field by number, so a model another tool made (onnxruntime's static quantizer) can be edited
here and written again byte for byte.

The helpers mirror onnx.helper and onnx.numpy_helper: `make_node` sorts the attributes by
name, `from_array` stores raw_data little-endian.
"""

from __future__ import annotations

import numbers
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Final

import numpy as np
from numpy.typing import NDArray

_VARINT, _I64, _LEN, _I32 = 0, 1, 2, 5  # protobuf wire types
_U64: Final = (1 << 64) - 1


class ProtoError(ValueError):
    """Bytes that are not one of the messages here, or a value a field cannot hold; the message
    names the message and field."""


# --- the messages (onnx.proto's names; the field numbers are in _SCHEMA below) ----------------


@dataclass(frozen=True)
class StringStringEntryProto:
    key: str | None = None
    value: str | None = None


@dataclass(frozen=True)
class OperatorSetIdProto:
    domain: str | None = None
    version: int | None = None


@dataclass(frozen=True)
class TensorProto:
    FLOAT: ClassVar[int] = 1
    UINT8: ClassVar[int] = 2
    INT8: ClassVar[int] = 3
    INT32: ClassVar[int] = 6
    INT64: ClassVar[int] = 7
    BOOL: ClassVar[int] = 9

    dims: tuple[int, ...] = ()
    data_type: int | None = None
    float_data: tuple[float, ...] = ()
    int32_data: tuple[int, ...] = ()
    int64_data: tuple[int, ...] = ()
    name: str | None = None
    raw_data: bytes | None = None
    doc_string: str | None = None


@dataclass(frozen=True)
class Dimension:
    """TensorShapeProto.Dimension (dim_value and dim_param are a oneof: set one)."""

    dim_value: int | None = None
    dim_param: str | None = None
    denotation: str | None = None


@dataclass(frozen=True)
class TensorShapeProto:
    dim: tuple[Dimension, ...] = ()


@dataclass(frozen=True)
class TensorTypeProto:
    """TypeProto.Tensor."""

    elem_type: int | None = None
    shape: TensorShapeProto | None = None


@dataclass(frozen=True)
class TypeProto:
    tensor_type: TensorTypeProto | None = None
    denotation: str | None = None


@dataclass(frozen=True)
class ValueInfoProto:
    name: str | None = None
    type: TypeProto | None = None
    doc_string: str | None = None


@dataclass(frozen=True)
class AttributeProto:
    FLOAT: ClassVar[int] = 1
    INT: ClassVar[int] = 2
    STRING: ClassVar[int] = 3
    TENSOR: ClassVar[int] = 4
    GRAPH: ClassVar[int] = 5
    FLOATS: ClassVar[int] = 6
    INTS: ClassVar[int] = 7
    STRINGS: ClassVar[int] = 8

    name: str | None = None
    f: float | None = None
    i: int | None = None
    s: bytes | None = None
    t: TensorProto | None = None
    g: GraphProto | None = None
    floats: tuple[float, ...] = ()
    ints: tuple[int, ...] = ()
    strings: tuple[bytes, ...] = ()
    doc_string: str | None = None
    type: int | None = None


@dataclass(frozen=True)
class NodeProto:
    input: tuple[str, ...] = ()
    output: tuple[str, ...] = ()
    name: str | None = None
    op_type: str | None = None
    attribute: tuple[AttributeProto, ...] = ()
    doc_string: str | None = None
    domain: str | None = None


@dataclass(frozen=True)
class GraphProto:
    node: tuple[NodeProto, ...] = ()
    name: str | None = None
    initializer: tuple[TensorProto, ...] = ()
    doc_string: str | None = None
    input: tuple[ValueInfoProto, ...] = ()
    output: tuple[ValueInfoProto, ...] = ()
    value_info: tuple[ValueInfoProto, ...] = ()


@dataclass(frozen=True)
class ModelProto:
    ir_version: int | None = None
    producer_name: str | None = None
    producer_version: str | None = None
    domain: str | None = None
    model_version: int | None = None
    doc_string: str | None = None
    graph: GraphProto | None = None
    opset_import: tuple[OperatorSetIdProto, ...] = ()
    metadata_props: tuple[StringStringEntryProto, ...] = ()


Message = (StringStringEntryProto | OperatorSetIdProto | TensorProto | Dimension
           | TensorShapeProto | TensorTypeProto | TypeProto | ValueInfoProto | AttributeProto
           | NodeProto | GraphProto | ModelProto)


@dataclass(frozen=True)
class _Field:
    number: int
    kind: Any          # "int" (int32/int64/enum), "float", "str", "bytes" or a message class
    packed: bool = False


# Field numbers of onnx.proto (onnx-ml.proto, proto2); only the fields above.
_NUMBERS: Final[Mapping[type, Mapping[str, _Field]]] = {
    StringStringEntryProto: {"key": _Field(1, "str"), "value": _Field(2, "str")},
    OperatorSetIdProto: {"domain": _Field(1, "str"), "version": _Field(2, "int")},
    TensorProto: {"dims": _Field(1, "int"), "data_type": _Field(2, "int"),
                  "float_data": _Field(4, "float", packed=True),
                  "int32_data": _Field(5, "int", packed=True),
                  "int64_data": _Field(7, "int", packed=True), "name": _Field(8, "str"),
                  "raw_data": _Field(9, "bytes"), "doc_string": _Field(12, "str")},
    Dimension: {"dim_value": _Field(1, "int"), "dim_param": _Field(2, "str"),
                "denotation": _Field(3, "str")},
    TensorShapeProto: {"dim": _Field(1, Dimension)},
    TensorTypeProto: {"elem_type": _Field(1, "int"), "shape": _Field(2, TensorShapeProto)},
    TypeProto: {"tensor_type": _Field(1, TensorTypeProto), "denotation": _Field(6, "str")},
    ValueInfoProto: {"name": _Field(1, "str"), "type": _Field(2, TypeProto),
                     "doc_string": _Field(3, "str")},
    AttributeProto: {"name": _Field(1, "str"), "f": _Field(2, "float"), "i": _Field(3, "int"),
                     "s": _Field(4, "bytes"), "t": _Field(5, TensorProto),
                     "g": _Field(6, GraphProto), "floats": _Field(7, "float"),
                     "ints": _Field(8, "int"), "strings": _Field(9, "bytes"),
                     "doc_string": _Field(13, "str"), "type": _Field(20, "int")},
    NodeProto: {"input": _Field(1, "str"), "output": _Field(2, "str"), "name": _Field(3, "str"),
                "op_type": _Field(4, "str"), "attribute": _Field(5, AttributeProto),
                "doc_string": _Field(6, "str"), "domain": _Field(7, "str")},
    GraphProto: {"node": _Field(1, NodeProto), "name": _Field(2, "str"),
                 "initializer": _Field(5, TensorProto), "doc_string": _Field(10, "str"),
                 "input": _Field(11, ValueInfoProto), "output": _Field(12, ValueInfoProto),
                 "value_info": _Field(13, ValueInfoProto)},
    ModelProto: {"ir_version": _Field(1, "int"), "producer_name": _Field(2, "str"),
                 "producer_version": _Field(3, "str"), "domain": _Field(4, "str"),
                 "model_version": _Field(5, "int"), "doc_string": _Field(6, "str"),
                 "graph": _Field(7, GraphProto), "opset_import": _Field(8, OperatorSetIdProto),
                 "metadata_props": _Field(14, StringStringEntryProto)},
}


@dataclass(frozen=True)
class _Slot:
    name: str
    field: _Field
    repeated: bool


def _schema(cls: type) -> tuple[_Slot, ...]:
    """A message's fields in field-number order (the order of the wire), each with whether it
    is repeated (a tuple in the dataclass)."""
    numbers_of = _NUMBERS[cls]
    slots = [_Slot(f.name, numbers_of[f.name], f.default == ()) for f in fields(cls)]
    return tuple(sorted(slots, key=lambda s: s.field.number))


_SCHEMA: Final = {cls: _schema(cls) for cls in _NUMBERS}


# --- writing --------------------------------------------------------------------------------


def _varint(value: int) -> bytes:
    value &= _U64  # a negative int32/int64 is its 64-bit two's complement (10 bytes)
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _payload(kind: Any, value: Any, where: str) -> tuple[int, bytes]:
    """(wire type, bytes after the key) of one value."""
    if isinstance(kind, type):
        if not isinstance(value, kind):
            raise ProtoError(f"{where}: {value!r:.60} is not a {kind.__name__}")
        data = encode(value)
        return _LEN, _varint(len(data)) + data
    try:
        if kind == "int":
            return _VARINT, _varint(int(value))
        if kind == "float":
            return _I32, struct.pack("<f", value)
        data = value.encode("utf-8") if kind == "str" else bytes(value)
    except (TypeError, ValueError, OverflowError, AttributeError, struct.error) as e:
        raise ProtoError(f"{where}: {value!r:.60} is not a valid {kind} value ({e})") from None
    return _LEN, _varint(len(data)) + data


def encode(message: Message) -> bytes:
    """The message's protobuf bytes, fields in field-number order (onnx's SerializeToString)."""
    cls = type(message)
    if cls not in _SCHEMA:
        raise ProtoError(f"{cls.__name__} is not an ONNX message of this module")
    parts: list[bytes] = []
    for slot in _SCHEMA[cls]:
        value = getattr(message, slot.name)
        if value is None or (slot.repeated and len(value) == 0):
            continue
        where = f"{cls.__name__}.{slot.name}"
        number, kind = slot.field.number, slot.field.kind
        if slot.field.packed:
            data = b"".join(_payload(kind, v, where)[1] for v in value)
            parts += [_varint(number << 3 | _LEN), _varint(len(data)), data]
            continue
        if isinstance(value, str | bytes) and slot.repeated:
            raise ProtoError(f"{where}: a repeated field needs a sequence, got {value!r:.60}")
        for item in (value if slot.repeated else (value,)):
            wire, data = _payload(kind, item, where)
            parts += [_varint(number << 3 | wire), data]
    return b"".join(parts)


# --- reading --------------------------------------------------------------------------------


def _read_varint(data: memoryview, pos: int, where: str) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(data) or shift > 63:
            raise ProtoError(f"{where}: truncated or overlong varint")
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, pos


def _signed(value: int) -> int:
    return value - (1 << 64) if value >> 63 else value


def _read_value(kind: Any, wire: int, data: memoryview, pos: int, where: str
                ) -> tuple[list[Any], int]:
    """The value(s) at `pos` (a packed run gives several) and the position after them."""
    if wire == _VARINT and kind == "int":
        value, pos = _read_varint(data, pos, where)
        return [_signed(value)], pos
    if wire == _I32 and kind == "float":
        if pos + 4 > len(data):
            raise ProtoError(f"{where}: truncated float")
        return [struct.unpack_from("<f", data, pos)[0]], pos + 4
    if wire != _LEN:
        raise ProtoError(f"{where}: wire type {wire} does not fit the field")
    size, pos = _read_varint(data, pos, where)
    if pos + size > len(data):
        raise ProtoError(f"{where}: length {size} runs past the end of the message")
    chunk, end = data[pos:pos + size], pos + size
    if kind == "int":          # a packed run of varints
        values, at = [], 0
        while at < len(chunk):
            value, at = _read_varint(chunk, at, where)
            values.append(_signed(value))
        return values, end
    if kind == "float":        # a packed run of floats
        if size % 4:
            raise ProtoError(f"{where}: packed floats of {size} bytes")
        return list(struct.unpack(f"<{size // 4}f", chunk)), end
    if kind == "str":
        try:
            return [chunk.tobytes().decode("utf-8")], end
        except UnicodeDecodeError:
            raise ProtoError(f"{where}: not UTF-8 text") from None
    if kind == "bytes":
        return [chunk.tobytes()], end
    return [_decode(kind, chunk, where)], end


def _decode(cls: type, data: memoryview, where: str) -> Any:
    by_number = {s.field.number: s for s in _SCHEMA[cls]}
    repeated: dict[str, list[Any]] = {s.name: [] for s in _SCHEMA[cls] if s.repeated}
    single: dict[str, Any] = {}
    pos = 0
    while pos < len(data):
        key, pos = _read_varint(data, pos, f"{where}{cls.__name__}")
        slot = by_number.get(key >> 3)
        if slot is None:
            raise ProtoError(f"{where}{cls.__name__}: field number {key >> 3} is not one this "
                             f"writer knows (onnx.proto's {cls.__name__})")
        at = f"{where}{cls.__name__}.{slot.name}"
        values, pos = _read_value(slot.field.kind, key & 7, data, pos, f"{at} > ")
        if slot.repeated:
            repeated[slot.name].extend(values)
        else:
            single[slot.name] = values[-1]
    return cls(**single, **{k: tuple(v) for k, v in repeated.items()})


def decode(cls: type, data: bytes) -> Any:
    """A message of type `cls` from its protobuf bytes (ProtoError naming the field that is not
    in the subset here, or where the bytes are broken)."""
    if cls not in _SCHEMA:
        raise ProtoError(f"{cls!r} is not an ONNX message of this module")
    return _decode(cls, memoryview(bytes(data)), "")


# --- helpers (onnx.helper's and onnx.numpy_helper's) ----------------------------------------


_DTYPES: Final = {np.dtype(np.float32): TensorProto.FLOAT, np.dtype(np.uint8): TensorProto.UINT8,
                  np.dtype(np.int8): TensorProto.INT8, np.dtype(np.int32): TensorProto.INT32,
                  np.dtype(np.int64): TensorProto.INT64, np.dtype(np.bool_): TensorProto.BOOL}
_NP_OF: Final = {code: dtype for dtype, code in _DTYPES.items()}


def from_array(array: NDArray[Any], name: str | None = None) -> TensorProto:
    """A tensor of `array` (raw_data, little-endian), as onnx.numpy_helper.from_array."""
    dtype = np.dtype(array.dtype).newbyteorder("=")
    if dtype not in _DTYPES:
        raise ProtoError(f"tensor {name!r}: dtype {array.dtype} is not one of "
                         f"{', '.join(str(d) for d in _DTYPES)}")
    raw = np.ascontiguousarray(array, dtype=dtype.newbyteorder("<")).tobytes()
    return TensorProto(dims=tuple(int(d) for d in array.shape), data_type=_DTYPES[dtype],
                       name=name or None, raw_data=raw)


def to_array(tensor: TensorProto) -> NDArray[Any]:
    """The numpy array of a tensor (raw_data or the typed data fields)."""
    dtype = _NP_OF.get(tensor.data_type or 0)
    if dtype is None:
        raise ProtoError(f"tensor {tensor.name!r}: data_type {tensor.data_type} is not one of "
                         f"{', '.join(map(str, _NP_OF))}")
    if tensor.raw_data is not None:
        flat = np.frombuffer(tensor.raw_data, dtype=dtype.newbyteorder("<")).astype(dtype)
    else:
        typed = (tensor.float_data if dtype == np.float32 else
                 tensor.int64_data if dtype == np.int64 else tensor.int32_data)
        flat = np.array(typed, dtype=np.int64 if dtype != np.float32 else dtype).astype(dtype)
    try:
        return flat.reshape(tensor.dims)
    except ValueError:
        raise ProtoError(f"tensor {tensor.name!r}: {flat.size} values for dims "
                         f"{tensor.dims}") from None


def make_attribute(key: str, value: Any) -> AttributeProto:
    """An attribute of an int, float, str/bytes, tensor, graph or a list of ints/floats/
    strings, as onnx.helper.make_attribute infers its type."""
    if isinstance(value, numbers.Integral):
        return AttributeProto(name=key, i=int(value), type=AttributeProto.INT)
    if isinstance(value, numbers.Real):
        return AttributeProto(name=key, f=float(value), type=AttributeProto.FLOAT)
    if isinstance(value, str | bytes):
        return AttributeProto(name=key, s=_utf8(value), type=AttributeProto.STRING)
    if isinstance(value, TensorProto):
        return AttributeProto(name=key, t=value, type=AttributeProto.TENSOR)
    if isinstance(value, GraphProto):
        return AttributeProto(name=key, g=value, type=AttributeProto.GRAPH)
    items = list(value) if isinstance(value, Iterable) else None
    if items and all(isinstance(v, numbers.Integral) for v in items):
        return AttributeProto(name=key, ints=tuple(int(v) for v in items),
                              type=AttributeProto.INTS)
    if items and all(isinstance(v, numbers.Real) for v in items):
        return AttributeProto(name=key, floats=tuple(float(v) for v in items),
                              type=AttributeProto.FLOATS)
    if items and all(isinstance(v, str | bytes) for v in items):
        return AttributeProto(name=key, strings=tuple(_utf8(v) for v in items),
                              type=AttributeProto.STRINGS)
    raise ProtoError(f"attribute {key!r}: cannot infer an ONNX attribute type of {value!r:.60}")


def _utf8(value: str | bytes) -> bytes:
    return value.encode("utf-8") if isinstance(value, str) else value


def make_node(op_type: str, inputs: Sequence[str], outputs: Sequence[str],
              name: str | None = None, **attributes: Any) -> NodeProto:
    """A node, its attributes sorted by name (onnx.helper.make_node)."""
    return NodeProto(input=tuple(inputs), output=tuple(outputs), name=name or None,
                     op_type=op_type,
                     attribute=tuple(make_attribute(k, v) for k, v in sorted(attributes.items())
                                     if v is not None))


def make_tensor_value_info(name: str, elem_type: int, shape: Sequence[str | int | None]
                           ) -> ValueInfoProto:
    """A tensor's name, element type and shape: str dimensions are symbolic (dim_param)."""
    dims = tuple(Dimension() if d is None else
                 Dimension(dim_param=d) if isinstance(d, str) else Dimension(dim_value=int(d))
                 for d in shape)
    return ValueInfoProto(name=name, type=TypeProto(tensor_type=TensorTypeProto(
        elem_type=elem_type, shape=TensorShapeProto(dim=dims))))


def make_graph(nodes: Sequence[NodeProto], name: str, inputs: Sequence[ValueInfoProto],
               outputs: Sequence[ValueInfoProto], initializer: Sequence[TensorProto] = ()
               ) -> GraphProto:
    return GraphProto(node=tuple(nodes), name=name, initializer=tuple(initializer),
                      input=tuple(inputs), output=tuple(outputs))


def make_opsetid(domain: str, version: int) -> OperatorSetIdProto:
    return OperatorSetIdProto(domain=domain, version=version)


def make_model(graph: GraphProto, *, opset_imports: Sequence[OperatorSetIdProto],
               ir_version: int, producer_name: str | None = None) -> ModelProto:
    return ModelProto(ir_version=ir_version, producer_name=producer_name, graph=graph,
                      opset_import=tuple(opset_imports))
