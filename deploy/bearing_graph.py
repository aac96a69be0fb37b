"""BearingNet written as an ONNX graph that onnxruntime's CPU kernels run fast.

The traced graph (torch.onnx.export of `BearingNet`) spends most of its time in the first
convolution: one input channel and two output channels, which onnxruntime's NCHWc layout pads
to a block of 8 or 16 output channels, so most of each vector FMA is wasted. Here that layer
is one matrix product instead, built from cheap uint8 moves:

- conv1 (5 x 5, stride 4) sees, for output row i, the five input rows 4i..4i+4 (row bands
  overlap by one row). A Gather of whole rows lays the 50 bands out one after another
  (250 rows of 1800 bytes, each a memcpy).
- Within a band, output column j sees columns 4j..4j+4: the 4-column block j plus column 0 of
  block j+1. So a band is a (450 blocks x 5 rows x 4 columns) tensor after one uint8 transpose
  that moves 4-byte runs, and conv1 = W (4 x 20) @ patches^T, whose rows are the two channels'
  taps on the block itself ("main", dj 0..3) and on the next block's first column ("right",
  dj 4). Output = main[j] + right[j + 1]: two contiguous slices and an add.
- The /255 input scaling is folded into the conv1 weights; the graph input is the uint8
  panorama itself.
- conv2 only reads conv1 rows 0..48 (4 * 11 + 4), so row 49 is never computed. The junk
  column 449 of each row (main[449] + right of the next row's first block) is finite and
  conv2 never reads it (4 * 111 + 4 = 448).

conv2 (2 input channels, 12 x 112 outputs) and fc1 stay ordinary Conv and Gemm nodes: they
are a small part of the time. Input (N, 201, 1800) uint8, output (N, 2) float32.

The multi-gaze path (input `gaze_panorama`, output `gaze_vectors`): K gaze
rolls share their convolutions. A roll of 4 whole degrees is 20 columns, 5 conv1 columns, so a
view rolled by a multiple of 4 degrees sees conv1 columns of the unrolled view, shifted
circularly (conv1 computed once over the wrapped panorama: 450 columns instead of 449).
conv2 is computed once at every conv1 column (stride 1 along the columns, wrapped: 12 x 450),
and roll k reads its 112 columns at (shift_k + 4 j) mod 450, then fc1. So an extra gaze costs
a gather and fc1 (10.7 k multiply-adds) instead of the whole network (1.4 M). The shifts are
the graph input `gaze_shifts` (conv1 columns, int64 (K,), default [0]); the engine computes
them from the gaze offsets (deploy/engine.py). Each roll's output equals the single-view
graph's on `roll_gaze(panorama, 4 n)` (float rounding aside: the sums are the same).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Final

import numpy as np
from numpy.typing import NDArray

from homing.deploy.conventions import PANO_COLS, PANO_ROWS
from homing.deploy.formats import onnx_proto as proto
from homing.deploy.formats.onnx_proto import ModelProto, NodeProto, TensorProto

OPSET: Final = 18
IR_VERSION: Final = 9  # what onnxruntime >= 1.17 reads
INPUT_NAME: Final = "panorama"
OUTPUT_NAME: Final = "home_vector"
GAZE_PANORAMA_NAME: Final = "gaze_panorama"  # uint8 (G, 201, 1800), G = 1 for a look, else 0
GAZE_INPUT_NAME: Final = "gaze_shifts"      # int64 (K,): conv1 columns of each gaze roll
GAZE_OUTPUT_NAME: Final = "gaze_vectors"    # float (K, 2): each roll's (x, y), unrotated
GAZE_STEP_DEG: Final = 4                    # rolls share the convolutions in steps of 4 deg
FEATURE_SHAPE: Final = (4, 12, 112)         # conv2's output: what fc1 reads, flattened
# Node names, also what `--int8-layers` selects (see quantize_weights_only).
CONV1_NODE: Final = "conv1"
CONV2_NODE: Final = "conv2"
FC1_NODE: Final = "fc1"
FC1_GAZES_NODE: Final = "fc1_gazes"  # fc1 of the multi-gaze path (the same weights)

_K, _S = 5, 4                       # both convolutions: 5 x 5 kernels, stride 4
_BANDS = 50                         # conv1 row bands gathered (49 used, see the docstring)
_BLOCKS = PANO_COLS // _S           # 450 column blocks of 4
_ROWS1 = FEATURE_SHAPE[1] * _S + 1  # 49 conv1 rows that conv2 reads
# BearingNet's state: the tensors, in torch's state_dict order, and their shapes.
STATE_SHAPES: Final = {"conv1.weight": (2, 1, _K, _K), "conv1.bias": (2,),
                       "conv2.weight": (4, 2, _K, _K), "conv2.bias": (4,),
                       "fc1.weight": (2, int(np.prod(FEATURE_SHAPE))), "fc1.bias": (2,)}


class GraphError(ValueError):
    """The weights do not fit BearingNet (the message names the tensor), or the graph is not
    one of `bearing_graph`'s."""


def _i64(*values: int) -> NDArray[np.int64]:
    return np.array(values, dtype=np.int64)


def check_state(state: Mapping[str, NDArray]) -> dict[str, NDArray[np.float32]]:
    """The six BearingNet tensors as float32 arrays, or GraphError naming what is wrong."""
    missing = [k for k in STATE_SHAPES if k not in state]
    if missing:
        raise GraphError(f"missing tensor(s) {', '.join(missing)} (BearingNet has "
                         f"{', '.join(STATE_SHAPES)})")
    out = {}
    for key, shape in STATE_SHAPES.items():
        try:
            with np.errstate(over="ignore"):  # out of float32's range: inf, refused below
                value = np.asarray(state[key], dtype=np.float32)
        except (TypeError, ValueError):
            raise GraphError(f"{key} is not an array of numbers "
                             f"({type(state[key]).__name__})") from None
        if value.shape != shape:
            raise GraphError(f"{key} has shape {value.shape}, BearingNet's is {shape}")
        if not np.isfinite(value).all():
            raise GraphError(f"{key} holds NaN or inf")
        out[key] = value
    return out


def conv1_band_weights(conv1_weight: NDArray, scale: float = 1.0 / 255.0) -> NDArray[np.float32]:
    """(2, 1, 5, 5) kernel -> (4, 20): rows (main c0, main c1, right c0, right c1), columns the
    band's (row di, column q) taps; `scale` (the input's 1/255) folded in."""
    w = np.asarray(conv1_weight, dtype=np.float64)[:, 0] * scale  # (2, 5, 5) [c, di, dj]
    band = np.zeros((2, 2, _K, _S), dtype=np.float64)            # [part, c, di, q]
    band[0] = w[:, :, :_S]
    band[1, :, :, 0] = w[:, :, _S]
    return band.reshape(4, _K * _S).astype(np.float32)


def _gaze_path() -> tuple[dict[str, NDArray], list[NodeProto]]:
    """Initializers and nodes of the multi-gaze path (see the module's docstring); it reads
    the single path's band_rows, conv1_w/b, conv2_w/b and fc1_w/b."""
    blocks = _BLOCKS + 1                    # 450 blocks + the wrapped first one
    inits = {
        "g_zero": _i64(0),
        "g_wrap_end": _i64(_S), "g_axis_2": _i64(2), "g_axis_3": _i64(3),
        "g_band_shape": _i64(-1, _K, blocks, _S),
        "g_parts_shape": _i64(4, -1, _BANDS, blocks),
        "g_main_start": _i64(0, 0, 0), "g_main_end": _i64(2, _ROWS1, _BLOCKS),
        "g_right_start": _i64(2, 0, 1), "g_right_end": _i64(4, _ROWS1, blocks),
        "g_axes_023": _i64(0, 2, 3),
        "g_feature_end": np.array(FEATURE_SHAPE[2] * _S, np.int64),
        "g_conv1_cols": np.array(_BLOCKS, np.int64),
    }
    n = proto.make_node
    nodes = [
        n("Slice", [GAZE_PANORAMA_NAME, "g_zero", "g_wrap_end", "g_axis_2"], ["g_wrap"],
          name="g_wrap_columns"),
        n("Concat", [GAZE_PANORAMA_NAME, "g_wrap"], ["g_pano_wrapped"], axis=2,
          name="g_wrapped"),
        n("Gather", ["g_pano_wrapped", "band_rows"], ["g_bands"], axis=1,
          name="g_gather_row_bands"),
        n("Reshape", ["g_bands", "g_band_shape"], ["g_band_blocks"], name="g_band_blocks"),
        n("Transpose", ["g_band_blocks"], ["g_patches_u8"], perm=[0, 2, 1, 3],
          name="g_patches"),
        n("Cast", ["g_patches_u8"], ["g_patches_f"], to=TensorProto.FLOAT, name="g_to_float"),
        n("Reshape", ["g_patches_f", "patch_shape"], ["g_patch_rows"], name="g_patch_rows"),
        n("Gemm", ["conv1_w", "g_patch_rows", "conv1_b"], ["g_conv1_parts"], transB=1,
          name="g_conv1"),
        n("Reshape", ["g_conv1_parts", "g_parts_shape"], ["g_parts"], name="g_parts"),
        n("Slice", ["g_parts", "g_main_start", "g_main_end", "g_axes_023"], ["g_main"],
          name="g_main"),
        n("Slice", ["g_parts", "g_right_start", "g_right_end", "g_axes_023"], ["g_right"],
          name="g_right"),
        n("Add", ["g_main", "g_right"], ["g_conv1_out"], name="g_conv1_sum"),
        n("Tanh", ["g_conv1_out"], ["g_act1_c"], name="g_tanh1"),
        n("Transpose", ["g_act1_c"], ["g_act1"], perm=[1, 0, 2, 3], name="g_act1_nchw"),
        n("Slice", ["g_act1", "g_zero", "g_wrap_end", "g_axis_3"], ["g_act1_wrap"],
          name="g_act1_wrap_columns"),
        n("Concat", ["g_act1", "g_act1_wrap"], ["g_act1_wrapped"], axis=3,
          name="g_act1_wrapped"),
        n("Conv", ["g_act1_wrapped", "conv2_w", "conv2_b"], ["g_conv2_out"],
          kernel_shape=[_K, _K], strides=[_S, 1], name="g_conv2"),
        n("Tanh", ["g_conv2_out"], ["g_act2"], name="g_tanh2"),
        # roll k's features: conv2 columns (shift_k + 4 j) mod 450, j = 0..111
        n("Range", ["zero", "g_feature_end", "stride"], ["g_feature_cols"],
          name="g_feature_cols"),
        n("Unsqueeze", [GAZE_INPUT_NAME, "axis_1"], ["g_shifts_col"], name="g_shifts_col"),
        n("Add", ["g_shifts_col", "g_feature_cols"], ["g_cols_unwrapped"], name="g_cols"),
        n("Mod", ["g_cols_unwrapped", "g_conv1_cols"], ["g_cols_idx"], name="g_cols_mod"),
        # columns first, so that each gathered index copies a run of 4 x 12 floats: a Gather
        # along the last axis copies single floats (0.38 ms of a 9-gaze look's 0.98 ms; the
        # look takes 0.60 ms this way, same outputs bit for bit; thread time, issue 14)
        n("Transpose", ["g_act2"], ["g_act2_cols"], perm=[3, 0, 1, 2], name="g_cols_first"),
        n("Gather", ["g_act2_cols", "g_cols_idx"], ["g_act2_k"], axis=0, name="g_gather_gazes"),
        n("Transpose", ["g_act2_k"], ["g_act2_kn"], perm=[0, 2, 3, 4, 1], name="g_gazes_first"),
        n("Reshape", ["g_act2_kn", "flat_shape"], ["g_features"], name="g_flatten"),
        n("Gemm", ["g_features", "fc1_w", "fc1_b"], ["g_fc1_out"], transB=1,
          name=FC1_GAZES_NODE),
        n("Tanh", ["g_fc1_out"], [GAZE_OUTPUT_NAME], name="g_tanh3"),
    ]
    return inits, nodes


def bearing_graph(state: Mapping[str, NDArray], name: str = "BearingNet") -> ModelProto:
    """The deployable graph of a BearingNet state (numpy arrays; GraphError naming a tensor
    that is missing, of the wrong shape or not finite)."""
    s = check_state(state)
    conv1_bias = np.zeros((4, 1), dtype=np.float32)
    conv1_bias[:2, 0] = s["conv1.bias"]  # the bias once, on the "main" rows
    span = _ROWS1 * _BLOCKS  # conv1 outputs per channel kept (49 rows x 450 columns)
    inits = {
        # row indices 4i + d of band i, tap row d: built by Range nodes that onnxruntime
        # folds into a constant at load time (250 stored int64 would be 2 kB of the file)
        "zero": np.array(0, np.int64), "one": np.array(1, np.int64),
        "stride": np.array(_S, np.int64), "band_end": np.array(_S * _BANDS, np.int64),
        "taps": np.array(_K, np.int64), "axis_1": _i64(1), "flat": _i64(-1),
        "band_shape": _i64(-1, _K, _BLOCKS, _S),
        "patch_shape": _i64(-1, _K * _S),
        "conv1_w": conv1_band_weights(s["conv1.weight"]),
        "conv1_b": conv1_bias,
        "parts_shape": _i64(4, -1, _BANDS * _BLOCKS),
        "axes_0_2": _i64(0, 2),
        "main_start": _i64(0, 0), "main_end": _i64(2, span),
        "right_start": _i64(2, 1), "right_end": _i64(4, 1 + span),
        "conv1_shape": _i64(2, -1, _ROWS1, _BLOCKS),
        "conv2_w": s["conv2.weight"], "conv2_b": s["conv2.bias"],
        "flat_shape": _i64(-1, int(np.prod(FEATURE_SHAPE))),  # (N, 5376), N = 0 too
        "fc1_w": s["fc1.weight"], "fc1_b": s["fc1.bias"],
    }
    n = proto.make_node
    nodes = [
        n("Range", ["zero", "band_end", "stride"], ["band_starts"], name="band_starts"),
        n("Unsqueeze", ["band_starts", "axis_1"], ["band_starts_col"], name="band_starts_col"),
        n("Range", ["zero", "taps", "one"], ["tap_rows"], name="tap_rows"),
        n("Add", ["band_starts_col", "tap_rows"], ["band_rows_2d"], name="band_rows_2d"),
        n("Reshape", ["band_rows_2d", "flat"], ["band_rows"], name="band_rows"),
        n("Gather", [INPUT_NAME, "band_rows"], ["bands"], axis=1, name="gather_row_bands"),
        n("Reshape", ["bands", "band_shape"], ["band_blocks"], name="band_blocks"),
        n("Transpose", ["band_blocks"], ["patches_u8"], perm=[0, 2, 1, 3], name="patches"),
        n("Cast", ["patches_u8"], ["patches_f"], to=TensorProto.FLOAT, name="to_float"),
        n("Reshape", ["patches_f", "patch_shape"], ["patch_rows"], name="patch_rows"),
        n("Gemm", ["conv1_w", "patch_rows", "conv1_b"], ["conv1_parts"], transB=1,
          name=CONV1_NODE),
        n("Reshape", ["conv1_parts", "parts_shape"], ["parts"], name="parts"),
        n("Slice", ["parts", "main_start", "main_end", "axes_0_2"], ["main"], name="main"),
        n("Slice", ["parts", "right_start", "right_end", "axes_0_2"], ["right"], name="right"),
        n("Add", ["main", "right"], ["conv1_out"], name="conv1_sum"),
        n("Tanh", ["conv1_out"], ["act1"], name="tanh1"),
        n("Reshape", ["act1", "conv1_shape"], ["act1_cn"], name="act1_rows"),
        n("Transpose", ["act1_cn"], ["act1_nchw"], perm=[1, 0, 2, 3], name="act1_nchw"),
        n("Conv", ["act1_nchw", "conv2_w", "conv2_b"], ["conv2_out"], kernel_shape=[_K, _K],
          strides=[_S, _S], name=CONV2_NODE),
        n("Tanh", ["conv2_out"], ["act2"], name="tanh2"),
        n("Reshape", ["act2", "flat_shape"], ["features"], name="flatten"),
        n("Gemm", ["features", "fc1_w", "fc1_b"], ["fc1_out"], transB=1, name=FC1_NODE),
        n("Tanh", ["fc1_out"], [OUTPUT_NAME], name="tanh3"),
    ]
    gaze_inits, gaze_nodes = _gaze_path()
    # The gaze inputs have default values (initializers of the same name): no gaze panorama
    # (G = 0), one shift. onnxruntime runs every node whatever is fetched, so the path that is
    # not wanted is fed an empty batch: a single look costs the gaze path's empty nodes
    # (microseconds), a multi-gaze look feeds `panorama` with N = 0.
    inits = {**inits, **gaze_inits, GAZE_INPUT_NAME: _i64(0),
             GAZE_PANORAMA_NAME: np.zeros((0, PANO_ROWS, PANO_COLS), np.uint8)}
    vector = proto.make_tensor_value_info
    graph = proto.make_graph(
        nodes + gaze_nodes, name,
        [vector(INPUT_NAME, TensorProto.UINT8, ["N", PANO_ROWS, PANO_COLS]),
         vector(GAZE_PANORAMA_NAME, TensorProto.UINT8, ["G", PANO_ROWS, PANO_COLS]),
         vector(GAZE_INPUT_NAME, TensorProto.INT64, ["K"])],
        [vector(OUTPUT_NAME, TensorProto.FLOAT, ["N", 2]),
         vector(GAZE_OUTPUT_NAME, TensorProto.FLOAT, ["K", 2])],
        [proto.from_array(v, k) for k, v in inits.items()])
    return proto.make_model(graph, opset_imports=[proto.make_opsetid("", OPSET)],
                            ir_version=IR_VERSION, producer_name="homing")


GATE_NODE: Final = "g_gate"  # names start with g_: the gaze path's (as tests strip it)


def gate_gaze_path(model: ModelProto) -> ModelProto:
    """A copy of a `bearing_graph` model (fp32 or quantized) in which the nodes that only
    GAZE_OUTPUT_NAME needs run inside an If on `gaze_panorama` holding a view (G > 0); else
    the output is an empty (0, 2), as the flat graph gives for G = 0."""
    graph = model.graph
    if graph is None:
        raise GraphError("the model has no graph")
    if any(n.op_type == "If" for n in graph.node):
        raise GraphError("the gaze path is gated already")
    producer = {o: i for i, n in enumerate(graph.node) for o in n.output}
    needed, stack = set(), [OUTPUT_NAME]
    while stack:  # every node the single path's output depends on
        i = producer.get(stack.pop())
        if i is not None and i not in needed:
            needed.add(i)
            stack.extend(graph.node[i].input)
    main = [n for i, n in enumerate(graph.node) if i in needed]
    inner = "g_gaze_vectors_then"
    gaze = [replace(n, output=tuple(inner if o == GAZE_OUTPUT_NAME else o for o in n.output))
            for i, n in enumerate(graph.node) if i not in needed]
    vector = proto.make_tensor_value_info
    then_branch = proto.make_graph(gaze, "gaze_path", [],
                                   [vector(inner, TensorProto.FLOAT, ["K", 2])])
    empty = proto.from_array(np.zeros((0, 2), np.float32), "g_no_gazes")
    else_branch = proto.make_graph(
        [proto.make_node("Constant", [], ["g_no_gazes"], value=empty, name="g_no_gazes")],
        "no_gazes", [], [vector("g_no_gazes", TensorProto.FLOAT, [0, 2])])
    n = proto.make_node
    gate = [
        n("Shape", [GAZE_PANORAMA_NAME], ["g_gate_views"], start=0, end=1, name="g_gate_views"),
        n("Greater", ["g_gate_views", "g_gate_zero"], ["g_gate_any"], name="g_gate_any"),
        n("If", ["g_gate_any"], [GAZE_OUTPUT_NAME], then_branch=then_branch,
          else_branch=else_branch, name=GATE_NODE),
    ]
    initializer = (*graph.initializer, proto.from_array(_i64(0), "g_gate_zero"))
    return replace(model, graph=replace(graph, node=(*main, *gate), initializer=initializer))


# The initializer of each layer's weights (what weights-only int8 stores as int8).
WEIGHTS: Final = {"conv1": "conv1_w", "conv2": "conv2_w", "fc1": "fc1_w"}


def quantize_weights_only(fp32: ModelProto, layers: Sequence[str]) -> ModelProto:
    """int8 weights (per output channel, symmetric, axis 0) behind DequantizeLinear nodes;
    activations stay float, so no calibration is involved."""
    graph = fp32.graph
    if graph is None:
        raise GraphError("the model has no graph")
    for layer in layers:
        name = WEIGHTS[layer]
        init = next((t for t in graph.initializer if t.name == name), None)
        if init is None:
            raise GraphError(f"no initializer {name!r} (layer {layer}) in the graph")
        w = proto.to_array(init)
        flat = w.reshape(w.shape[0], -1)
        scale = (np.abs(flat).max(axis=1) / 127.0).astype(np.float32)
        scale[scale == 0] = 1.0  # an all-zero channel stays exactly zero
        q = np.clip(np.rint(flat / scale[:, None]), -127, 127).astype(np.int8).reshape(w.shape)
        initializer = (*(t for t in graph.initializer if t is not init),
                       proto.from_array(q, name + "_int8"),
                       proto.from_array(scale, name + "_scale"),
                       proto.from_array(np.zeros(len(scale), np.int8), name + "_zero"))
        dequantize = proto.make_node(
            "DequantizeLinear", [name + "_int8", name + "_scale", name + "_zero"], [name],
            axis=0, name=name + "_dequantize")
        graph = replace(graph, node=(dequantize, *graph.node), initializer=initializer)
    return replace(fp32, graph=graph)
