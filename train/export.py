"""The export behind `homing-export` (train/export_cli.py): a trained BearingNet -> model.onnx
(fp32 or int8) for the onboard engine.

    homing-export run/ --out model.onnx [--int8] [--calib-samples N]
    homing-export --from-state-dict bearing_net.pth --calib calib.yaml --out model.onnx
                  [--flight flight/] [--int8]
    homing-export --inspect model.onnx

The file is written by deploy/model_writer.py's `write_model` (torch- and onnx-free, the same
function the onboard learner calls): the graph is deploy/bearing_graph.py's formulation (uint8
input, /255 inside), checked against torch eager on the evaluation views: the export fails
unless every output is within 1e-5. This module adds what needs torch or onnx: loading a
state_dict, the torch eager reference, onnxruntime's static quantizer and onnx.checker.
`--int8` stores the layers in `--int8-layers` (fc1 by default) as per-channel symmetric int8
weights behind DequantizeLinear, activations float (`--int8-scheme weights`, the default), or
with onnxruntime's static QDQ quantizer, uint8 activations calibrated on views of the training
flight (`--int8-scheme static`); see docs/export.md for the measurements behind the choice.
It reports the angular difference from fp32 and the evaluation error, measured on this
machine, with its CPU features, and stores the reference set with which `homing-onboard
--check` bounds the parity on the companion's CPU (deploy/parity.py). The metadata schema is
deploy/engine.py's.
The last stdout line is one JSON object (path, size_bytes, int8, parity_deg_mean, ...).
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any, Final

import numpy as np
import onnx
import torch
from numpy.typing import NDArray

from homing.deploy.bearing_graph import (
    CONV1_NODE,
    CONV2_NODE,
    FC1_GAZES_NODE,
    FC1_NODE,
    GAZE_INPUT_NAME,
    GAZE_PANORAMA_NAME,
    INPUT_NAME,
)
from homing.deploy.dataset import PanoramaDataset
from homing.deploy.engine import calibration_differences, model_metadata, open_session
from homing.deploy.formats.calib import calibration_hash, hashed_fields
from homing.deploy.formats.learning_flight import read_flight
from homing.deploy.formats.onnx_proto import GraphProto, ModelProto, encode
from homing.deploy.lens import LensModel
from homing.deploy.model_writer import (
    DEFAULT_INT8_LAYERS,
    WEIGHTS_ONLY,
    ExportError,
    Forward,
    Int8Scheme,
    Views,
    write_model,
)
from homing.deploy.parity import PARITY_GOAL_DEG_MAX, PARITY_GOAL_DEG_MEAN
from homing.train.model import BearingNet
from homing.train.onnx_graph import check_bytes, from_onnx

# The nodes of each layer: the single path's and the multi-gaze path's (same weights).
_LAYER_NODES: Final = {"conv1": (CONV1_NODE, "g_conv1"), "conv2": (CONV2_NODE, "g_conv2"),
                       "fc1": (FC1_NODE, FC1_GAZES_NODE)}
GOALS: Final = {"parity_deg_mean": PARITY_GOAL_DEG_MEAN, "parity_deg_max": PARITY_GOAL_DEG_MAX,
                # 17 kB until the file carried the multi-gaze path (2.3 kB of graph) and the
                # parity reference set (0.8 kB): still 2.6x smaller than the fp32 file
                "eval_error_delta_deg": 0.5, "size_bytes": 20_000}


# --- inputs ---------------------------------------------------------------------------------


def load_state(path: Path) -> tuple[dict[str, NDArray[np.float32]], list[str]]:
    """A BearingNet state_dict file (ours or the authors' bearing_net.pth) -> numpy tensors and
    the names of the tensors dropped (the authors' unused fc2)."""
    if not path.is_file():
        raise ExportError(f"{path}: no such state_dict file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises pickle/zip/runtime errors for non-checkpoints
        raise ExportError(f"{path}: not a PyTorch state_dict ({type(e).__name__}: "
                          f"{str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor)
                                              for v in state.values()):
        raise ExportError(f"{path}: expected a plain state_dict (name -> tensor), got "
                          f"{type(state).__name__}")
    state = {k.removeprefix("module."): v for k, v in state.items()}  # DataParallel saves
    dropped = sorted(k for k in state if k.startswith("fc2."))
    expected = set(BearingNet().state_dict())
    unknown = sorted(set(state) - expected - set(dropped))
    if unknown:
        raise ExportError(f"{path}: not a BearingNet state_dict: unexpected tensor(s) "
                          f"{', '.join(unknown)}")
    try:
        BearingNet().load_state_dict({k: v for k, v in state.items() if k in expected})
    except RuntimeError as e:
        raise ExportError(f"{path}: {str(e).splitlines()[-1].strip()}") from None
    return {k: v.detach().float().numpy() for k, v in state.items() if k in expected}, dropped


def torch_model(state: dict[str, NDArray[np.float32]]) -> BearingNet:
    net = BearingNet()
    net.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
    return net.eval()


def read_summary(run: Path) -> dict[str, Any]:
    path = run / "summary.json"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ExportError(f"{path}: missing (is {run} a homing-train run folder?)") from None
    except (OSError, json.JSONDecodeError) as e:
        raise ExportError(f"{path}: unreadable ({e})") from None
    if not isinstance(summary, dict):
        raise ExportError(f"{path}: expected a JSON object")
    return summary


def open_dataset(flight_dir: Path, lens: LensModel, exclude_radius_m: float) -> PanoramaDataset:
    """The flight's views; refused if the flight was recorded with another calibration."""
    flight = read_flight(flight_dir)
    if calibration_hash(flight.meta.lens) != calibration_hash(lens):
        diffs = calibration_differences(hashed_fields(flight.meta.lens), hashed_fields(lens),
                                        "the flight", "the model's calibration")
        raise ExportError(f"{flight_dir}: recorded with a different calibration: {diffs}")
    return PanoramaDataset.from_flight(flight, exclude_radius_m=exclude_radius_m)


# --- quantization ---------------------------------------------------------------------------


class _CalibrationReader:
    """onnxruntime.quantization's CalibrationDataReader over flight views, one at a time,
    each through both paths (the multi-gaze path as a look of 9 gazes), so that the ranges of
    both are calibrated on views."""

    _SHIFTS: Final = (np.arange(0, 360, 40) * 5 // 4).astype(np.int64)

    def __init__(self, views: Views) -> None:
        self._it = (p[i:i + 1] for p, _ in views.batches(views.calib_indices)
                    for i in range(len(p)))

    def get_next(self) -> dict[str, NDArray] | None:
        batch = next(self._it, None)
        return None if batch is None else {INPUT_NAME: batch, GAZE_PANORAMA_NAME: batch,
                                           GAZE_INPUT_NAME: self._SHIFTS}

    def rewind(self) -> None:  # called by newer onnxruntime versions; one pass is enough
        pass


def quantize(fp32: ModelProto, views: Views, layers: Sequence[str]) -> ModelProto:
    """Static QDQ int8 of the chosen layers: per-channel symmetric int8 weights, uint8
    activations with MinMax ranges from the flight views."""
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    if views.dataset is None:
        raise ExportError("--int8 needs the training flight's views to calibrate on (give "
                          "--flight, or a run whose summary.json names its flight)")
    with tempfile.TemporaryDirectory(prefix="homing-export-") as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        src.write_bytes(encode(fp32))
        quantize_static(
            src, dst, _CalibrationReader(views), quant_format=QuantFormat.QDQ,
            per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
            nodes_to_quantize=[node for name in layers for node in _LAYER_NODES[name]],
            calibrate_method=CalibrationMethod.MinMax,
            extra_options={"WeightSymmetric": True, "ActivationSymmetric": False,
                           # a quantized fc1 output would put 256 levels on the heading
                           "OpTypesToExcludeOutputQuantization": ["Gemm", "Conv"]})
        model = from_onnx(onnx.load(dst))
    # The quantizer drops inputs that have a default value (an initializer of the same name):
    # put the multi-gaze inputs back, as the fp32 graph declares them.
    graph, fp32_inputs = model.graph or GraphProto(), fp32.graph.input if fp32.graph else ()
    declared = {i.name for i in graph.input}
    inputs = (*graph.input, *(i for i in fp32_inputs if i.name not in declared))
    # value_info: the quantizer's shape annotations, 2 kB of a 19 kB file
    return replace(model, graph=replace(graph, input=inputs, value_info=()))


STATIC_QDQ: Final = Int8Scheme(
    "static", "onnxruntime static QDQ: per-channel symmetric int8 weights, uint8 activations, "
              "MinMax calibration", quantize, calibrated=True)
# weights: int8 weights, float activations; static: onnxruntime's calibrated static QDQ.
SCHEMES: Final = {s.name: s for s in (WEIGHTS_ONLY, STATIC_QDQ)}
INT8_SCHEMES: Final = tuple(SCHEMES)
DEFAULT_INT8_SCHEME: Final = WEIGHTS_ONLY.name


# --- metadata -------------------------------------------------------------------------------


def summary_scalars(doc: dict[str, Any]) -> dict[str, Any]:
    """The summary's scalar fields, floats to 4 significant digits (its loss lists and the
    digits would bloat a 19 kB model; the calibration hash and torch version are in their
    own fields already)."""
    out: dict[str, Any] = {}
    for k, v in doc.items():
        if k in ("calibration_hash", "torch"):
            continue
        if isinstance(v, float):
            out[k] = float(f"{v:.4g}")
        elif v is None or isinstance(v, str | int | bool):
            out[k] = v
    return out


# --- the export -----------------------------------------------------------------------------


def torch_forward(state: dict[str, NDArray[np.float32]]) -> Forward:
    """The torch eager network of a state as write_model's reference: uint8 panoramas (n, 201,
    1800) -> (n, 2) float32."""
    net = torch_model(state)

    def forward(panoramas: NDArray[np.uint8]) -> NDArray[np.float32]:
        with torch.no_grad():
            return net(torch.from_numpy(panoramas).float().div(255.0).unsqueeze(1)).numpy()

    return forward


def export_onnx(state: dict[str, NDArray[np.float32]], lens: LensModel, out: Path, *,
                dataset: PanoramaDataset | None, training: dict[str, Any],
                int8: bool = False, int8_layers: Sequence[str] = DEFAULT_INT8_LAYERS,
                scheme: str = DEFAULT_INT8_SCHEME, calib_samples: int = 256,
                eval_gaze_step_deg: int = 10, seed: int = 0) -> dict[str, Any]:
    """Write `out` (deploy's write_model against torch eager, checked with onnx.checker);
    returns the summary printed as the CLI's last line."""
    if scheme not in SCHEMES:
        raise ExportError(f"--int8-scheme: {scheme!r}; choose from {', '.join(INT8_SCHEMES)}")
    return write_model(state, lens, out, dataset=dataset, training=training,
                       forward=torch_forward(state), reference_name="torch eager", int8=int8,
                       int8_layers=int8_layers, eval_gaze_step_deg=eval_gaze_step_deg,
                       seed=seed, scheme=SCHEMES[scheme], calib_samples=calib_samples,
                       tools={"torch": torch.__version__, "onnx": onnx.__version__},
                       check=check_bytes)


def goal_warnings(summary: dict[str, Any]) -> list[str]:
    """The int8 goals that this export misses (reported, not fatal)."""
    if not summary["int8"]:
        return []
    out = []
    for stat in ("mean", "max"):
        key = f"parity_deg_{stat}"
        if (summary[key] or 0) > GOALS[key]:
            out.append(f"{stat} difference from fp32 {summary[key]} deg > {GOALS[key]} deg")
    e8, e32 = summary["eval_error_deg_mean"], summary["fp32_eval_error_deg_mean"]
    if e8 is not None and e32 is not None and e8 - e32 > GOALS["eval_error_delta_deg"]:
        out.append(f"evaluation error {e8} deg vs fp32's {e32} deg")
    if summary["size_bytes"] > GOALS["size_bytes"]:
        out.append(f"file {summary['size_bytes']} bytes > {GOALS['size_bytes']}")
    return out


def inspect_model(path: Path) -> tuple[dict[str, str], int]:
    """The homing metadata of a model file (onnxruntime only, as onboard)."""
    session = open_session(path)
    return model_metadata(session, str(path)), path.stat().st_size
