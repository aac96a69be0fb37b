"""BearingNet's graph as an `onnx.ModelProto`, for what needs the onnx package: onnx.checker,
onnxruntime's static quantizer and the tools that edit a model with onnx's API (benches,
tests). The graph itself is deploy/bearing_graph.py's (torch- and onnx-free, so that the
companion computer writes the same file), as messages of deploy/formats/onnx_proto.py; these
two functions cross between the two representations through the bytes, which are the same.
"""

from __future__ import annotations

import onnx

from homing.deploy.formats import onnx_proto as proto


def to_onnx(model: proto.ModelProto, full_check: bool = True) -> onnx.ModelProto:
    """The onnx package's message of the same bytes, checked with onnx.checker."""
    out = onnx.load_from_string(proto.encode(model))
    onnx.checker.check_model(out, full_check=full_check)
    return out


def from_onnx(model: onnx.ModelProto | bytes) -> proto.ModelProto:
    """deploy's message of an onnx model (or its bytes), e.g. the static quantizer's."""
    data = model if isinstance(model, bytes) else model.SerializeToString()
    return proto.decode(proto.ModelProto, data)


def check_bytes(data: bytes) -> None:
    """onnx.checker's full check of a serialized model (what homing-export writes)."""
    onnx.checker.check_model(onnx.load_from_string(data), full_check=True)
