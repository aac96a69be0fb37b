"""deploy/formats/onnx_proto.py writes the bytes that the onnx package writes: each message
built both ways serializes the same, whole models are canonical protobuf, and reading gives
back what was written (or an error naming the field)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import onnx
import pytest
from export_synth import random_state
from onnx import helper, numpy_helper

from homing.deploy.bearing_graph import bearing_graph, gate_gaze_path, quantize_weights_only
from homing.deploy.formats import onnx_proto as proto
from homing.deploy.formats.onnx_proto import ProtoError, decode, encode

ARRAYS = [
    ("w", np.linspace(-1.5, 2.25, 12, dtype=np.float32).reshape(3, 4)),
    ("u8", np.arange(250, 256, dtype=np.uint8)),
    ("i8", np.array([-127, 0, 127], np.int8)),
    ("i64", np.array([-1, 0, 2**40, -(2**62)], np.int64)),   # negative: 10-byte varints
    ("scalar", np.array(7, np.int64)),                          # no dims
    ("empty", np.zeros((0, 201, 1800), np.uint8)),              # raw_data present, empty
    ("", np.array([True, False])),                              # no name
    ("i32", np.array([[1, -2]], np.int32)),
]


@pytest.mark.parametrize(("name", "array"), ARRAYS, ids=[a[0] or "unnamed" for a in ARRAYS])
def test_tensors_are_numpy_helpers_bytes_and_read_back(name, array) -> None:
    ours = proto.from_array(array, name)
    assert encode(ours) == numpy_helper.from_array(array, name).SerializeToString()
    back = proto.to_array(decode(proto.TensorProto, encode(ours)))
    assert back.dtype == array.dtype and back.shape == array.shape
    np.testing.assert_array_equal(back, array)


def test_typed_data_fields_read_as_arrays() -> None:
    # float_data / int64_data (packed), as onnx.helper.make_tensor writes without raw
    for dtype, values in ((onnx.TensorProto.FLOAT, [1.5, -2.0, 0.25, 3.0]),
                          (onnx.TensorProto.INT64, [-5, 0, 7, 2**33])):
        made = helper.make_tensor("t", dtype, [2, 2], values)
        got = proto.to_array(decode(proto.TensorProto, made.SerializeToString()))
        np.testing.assert_array_equal(got, numpy_helper.to_array(made))
        assert encode(decode(proto.TensorProto, made.SerializeToString())) == \
            made.SerializeToString()


def _graph_attr(lib: object, name: str) -> object:
    """A one-node graph built with onnx.helper (lib=helper) or onnx_proto (lib=proto)."""
    t = onnx.TensorProto.FLOAT
    nodes = [lib.make_node("Identity", ["a"], ["b"], name="id")]
    return lib.make_graph(nodes, name, [lib.make_tensor_value_info("a", t, ["K", 2])],
                          [lib.make_tensor_value_info("b", t, [0, 2])])


NODES = {
    "ints, int, negative int": dict(op_type="Conv", inputs=["x", "w", ""], outputs=["y"],
                                    name="c", kernel_shape=[5, 5], strides=[4, 1], group=1,
                                    axis=-1),
    "float, floats, string": dict(op_type="Custom", inputs=["x"], outputs=["y", "z"],
                                  alpha=0.1, betas=[1.5, -2.25, 1e-30], mode="reflect",
                                  modes=["a", "é"]),
    "zero-valued attributes (present)": dict(op_type="Shape", inputs=["x"], outputs=["s"],
                                             name="shape", start=0, end=1, gamma=0.0),
    "no name, no attributes": dict(op_type="Add", inputs=["a", "b"], outputs=["c"]),
}


@pytest.mark.parametrize("case", list(NODES))
def test_nodes_are_onnx_helpers_bytes(case) -> None:
    kw = dict(NODES[case])
    args = (kw.pop("op_type"), kw.pop("inputs"), kw.pop("outputs"))
    ours, theirs = proto.make_node(*args, **kw), helper.make_node(*args, **kw)
    assert encode(ours) == theirs.SerializeToString()
    # read back: the same bytes again (a float attribute reads back as its float32 value)
    assert encode(decode(proto.NodeProto, encode(ours))) == encode(ours)


def test_tensor_and_graph_attributes_are_onnx_helpers_bytes() -> None:
    value = np.zeros((0, 2), np.float32)
    ours = proto.make_node("Constant", [], ["k"], value=proto.from_array(value, "k"), name="k")
    theirs = helper.make_node("Constant", [], ["k"], value=numpy_helper.from_array(value, "k"),
                              name="k")
    assert encode(ours) == theirs.SerializeToString()
    ours = proto.make_node("If", ["c"], ["b"], then_branch=_graph_attr(proto, "then"),
                           else_branch=_graph_attr(proto, "else"), name="if")
    theirs = helper.make_node("If", ["c"], ["b"], then_branch=_graph_attr(helper, "then"),
                              else_branch=_graph_attr(helper, "else"), name="if")
    assert encode(ours) == theirs.SerializeToString()


@pytest.mark.parametrize("shape", [["N", 201, 1800], [0, 2], ["K"], [None, 3], []])
def test_value_infos_are_onnx_helpers_bytes(shape) -> None:
    for elem in (onnx.TensorProto.UINT8, onnx.TensorProto.FLOAT, onnx.TensorProto.INT64):
        ours = proto.make_tensor_value_info("v", elem, shape)
        assert encode(ours) == helper.make_tensor_value_info("v", elem, shape) \
            .SerializeToString()


def test_a_model_with_opsets_and_metadata_is_onnx_helpers_bytes() -> None:
    init = [np.array([1.0, 2.0], np.float32)]
    ours = proto.make_model(
        proto.make_graph([proto.make_node("Add", ["a", "b"], ["c"], name="add")], "g",
                         [proto.make_tensor_value_info("a", onnx.TensorProto.FLOAT, [2])],
                         [proto.make_tensor_value_info("c", onnx.TensorProto.FLOAT, [2])],
                         [proto.from_array(init[0], "b")]),
        opset_imports=[proto.make_opsetid("", 18), proto.make_opsetid("com.microsoft", 1)],
        ir_version=9, producer_name="homing")
    meta = (proto.StringStringEntryProto(key="homing.a", value="ünïcode {\"x\":1}"),
            proto.StringStringEntryProto(key="homing.size_bytes", value="0"))
    ours = replace(ours, metadata_props=meta)
    theirs = helper.make_model(
        helper.make_graph([helper.make_node("Add", ["a", "b"], ["c"], name="add")], "g",
                          [helper.make_tensor_value_info("a", onnx.TensorProto.FLOAT, [2])],
                          [helper.make_tensor_value_info("c", onnx.TensorProto.FLOAT, [2])],
                          [numpy_helper.from_array(init[0], "b")]),
        opset_imports=[helper.make_opsetid("", 18), helper.make_opsetid("com.microsoft", 1)],
        producer_name="homing")
    theirs.ir_version = 9
    for entry in meta:
        theirs.metadata_props.add(key=entry.key, value=entry.value)
    assert encode(ours) == theirs.SerializeToString()
    assert decode(proto.ModelProto, encode(ours)) == ours


def test_bearing_graphs_are_canonical_protobuf_and_read_back() -> None:
    # protobuf parses and writes again the same bytes (its serializer's field order), and
    # onnx.checker accepts each form that homing writes
    flat = bearing_graph(random_state(3))
    for model in (flat, gate_gaze_path(flat), quantize_weights_only(flat, ["fc1"]),
                  gate_gaze_path(quantize_weights_only(flat, ["conv1", "conv2", "fc1"]))):
        data = encode(model)
        parsed = onnx.load_from_string(data)
        assert parsed.SerializeToString() == data
        onnx.checker.check_model(parsed, full_check=True)
        assert decode(proto.ModelProto, data) == model


def test_fields_outside_the_subset_are_refused_by_number() -> None:
    model = helper.make_model(helper.make_graph([], "g", [], []))
    model.functions.add(name="f")
    with pytest.raises(ProtoError, match="ModelProto: field number 25 is not one"):
        decode(proto.ModelProto, model.SerializeToString())
    graph = helper.make_graph([], "g", [], [])
    graph.sparse_initializer.add()
    with pytest.raises(ProtoError, match="ModelProto.graph > GraphProto: field number 15"):
        decode(proto.ModelProto, helper.make_model(graph).SerializeToString())


def test_broken_bytes_and_bad_values_are_named() -> None:
    data = encode(proto.from_array(np.arange(4, dtype=np.float32), "w"))
    with pytest.raises(ProtoError, match="TensorProto.raw_data > : length 16 runs past"):
        decode(proto.TensorProto, data[:-3])
    with pytest.raises(ProtoError, match="truncated or overlong varint"):
        decode(proto.TensorProto, b"\x08\xff")
    with pytest.raises(ProtoError, match="NodeProto.input: a repeated field needs a sequence"):
        encode(proto.NodeProto(input="x"))  # type: ignore[arg-type]
    with pytest.raises(ProtoError, match="AttributeProto.i: 'x' is not a valid int value"):
        encode(proto.AttributeProto(name="a", i="x"))  # type: ignore[arg-type]
    with pytest.raises(ProtoError, match="GraphProto.node: .* is not a NodeProto"):
        encode(proto.GraphProto(node=(proto.TensorProto(),)))  # type: ignore[arg-type]
    with pytest.raises(ProtoError, match="tensor 'x': dtype float16 is not one of"):
        proto.from_array(np.zeros(2, np.float16), "x")
    with pytest.raises(ProtoError, match="attribute 'k': cannot infer"):
        proto.make_attribute("k", [])
