"""The export behind `homing-export` (train/export_cli.py): a trained BearingNet -> model.onnx
(fp32 or int8) for the onboard engine.

    homing-export run/ --out model.onnx [--int8] [--calib-samples N]
    homing-export --from-state-dict bearing_net.pth --calib calib.yaml --out model.onnx
                  [--flight flight/] [--int8]
    homing-export --inspect model.onnx

The graph is train/onnx_graph.py's formulation (uint8 input, /255 inside), checked against
torch eager on the evaluation views: the export fails unless every output is within 1e-5.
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
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Final

import numpy as np
import onnx
import onnxruntime as ort
import torch
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.dataset import PanoramaDataset
from homing.deploy.engine import (
    PREFIX,
    SCHEMA_VERSION,
    calibration_differences,
    model_metadata,
    open_session,
)
from homing.deploy.formats.calib import (
    calibration_hash,
    hashed_fields,
)
from homing.deploy.formats.learning_flight import read_flight
from homing.deploy.lens import LensModel
from homing.deploy.parity import (
    PARITY_GOAL_DEG_MAX,
    PARITY_GOAL_DEG_MEAN,
    cpu_features,
    reference_document,
    reference_panoramas,
)
from homing.train.model import BearingNet
from homing.train.onnx_graph import (
    CONV1_NODE,
    CONV2_NODE,
    FC1_GAZES_NODE,
    FC1_NODE,
    GAZE_INPUT_NAME,
    GAZE_PANORAMA_NAME,
    INPUT_NAME,
    OUTPUT_NAME,
    GraphError,
    bearing_graph,
    gate_gaze_path,
)

FP32_TOLERANCE: Final = 1e-5      # max |onnx - torch| over every output of every view
INT8_LAYERS: Final = {"conv1": CONV1_NODE, "conv2": CONV2_NODE, "fc1": FC1_NODE}
# The nodes of each layer: the single path's and the multi-gaze path's (same weights).
_LAYER_NODES: Final = {"conv1": (CONV1_NODE, "g_conv1"), "conv2": (CONV2_NODE, "g_conv2"),
                       "fc1": (FC1_NODE, FC1_GAZES_NODE)}
DEFAULT_INT8_LAYERS: Final = ("fc1",)
# weights: int8 weights, float activations; static: onnxruntime's calibrated static QDQ.
INT8_SCHEMES: Final = ("weights", "static")
DEFAULT_INT8_SCHEME: Final = "weights"
GOALS: Final = {"parity_deg_mean": PARITY_GOAL_DEG_MEAN, "parity_deg_max": PARITY_GOAL_DEG_MAX,
                # 17 kB until the file carried the multi-gaze path (2.3 kB of graph) and the
                # parity reference set (0.8 kB): still 2.6x smaller than the fp32 file
                "eval_error_delta_deg": 0.5, "size_bytes": 20_000}
_BATCH: Final = 32


class ExportError(ValueError):
    """The export cannot be made or would be wrong; the message says which input/figure."""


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


# --- views ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Views:
    """Evaluation and calibration views: dataset samples, or synthetic ones when there is no
    flight (then only a numerical check of the graph; no evaluation error)."""

    dataset: PanoramaDataset | None
    eval_indices: NDArray[np.int64]
    calib_indices: NDArray[np.int64]

    def batches(self, indices: NDArray[np.int64], size: int = _BATCH
                ) -> Iterator[tuple[NDArray[np.uint8], NDArray[np.float64] | None]]:
        for start in range(0, len(indices), size):
            chunk = indices[start:start + size]
            if self.dataset is None:
                yield np.stack([synthetic_view(int(i)) for i in chunk]), None
            else:
                truth = self.dataset.true_angles_rad()[chunk]
                yield np.stack([self.dataset.view(int(i)) for i in chunk]), truth


def synthetic_view(seed: int) -> NDArray[np.uint8]:
    """A smooth random panorama (a numerical test input only, never calibration data)."""
    rng = np.random.default_rng([7, seed])
    coarse = rng.uniform(0.0, 255.0, size=(9, 46))
    rows = np.linspace(0, coarse.shape[0] - 1, cv.PANO_ROWS)
    cols = np.linspace(0, coarse.shape[1] - 1, cv.PANO_COLS)
    by_row = np.array([np.interp(rows, np.arange(coarse.shape[0]), c) for c in coarse.T]).T
    full = np.array([np.interp(cols, np.arange(coarse.shape[1]), r) for r in by_row])
    return np.clip(np.rint(full), 0, 255).astype(np.uint8)


def make_views(dataset: PanoramaDataset | None, gaze_step_deg: int, calib_samples: int,
               seed: int = 0) -> Views:
    if not 1 <= gaze_step_deg <= 360:
        raise ExportError(f"--eval-gaze-step must be 1..360 degrees, got {gaze_step_deg}")
    if calib_samples < 1:
        raise ExportError(f"--calib-samples must be >= 1, got {calib_samples}")
    if dataset is None:
        return Views(None, np.arange(32, dtype=np.int64), np.empty(0, np.int64))
    rolls = np.arange(0, 360, gaze_step_deg)
    eval_idx = (np.arange(dataset.num_locations)[:, None] * 360 + rolls[None, :]).reshape(-1)
    rng = np.random.default_rng([seed, 11])
    calib = rng.choice(len(dataset), size=min(calib_samples, len(dataset)), replace=False)
    return Views(dataset, eval_idx.astype(np.int64), np.sort(calib).astype(np.int64))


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


def quantize(fp32: onnx.ModelProto, views: Views, layers: Sequence[str]) -> onnx.ModelProto:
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
        onnx.save(fp32, src)
        quantize_static(
            src, dst, _CalibrationReader(views), quant_format=QuantFormat.QDQ,
            per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
            nodes_to_quantize=[node for name in layers for node in _LAYER_NODES[name]],
            calibrate_method=CalibrationMethod.MinMax,
            extra_options={"WeightSymmetric": True, "ActivationSymmetric": False,
                           # a quantized fc1 output would put 256 levels on the heading
                           "OpTypesToExcludeOutputQuantization": ["Gemm", "Conv"]})
        model = onnx.load(dst)
    # The quantizer drops inputs that have a default value (an initializer of the same name):
    # put the multi-gaze inputs back, as the fp32 graph declares them.
    declared = {i.name for i in model.graph.input}
    model.graph.input.extend(i for i in fp32.graph.input if i.name not in declared)
    del model.graph.value_info[:]  # the quantizer's shape annotations: 2 kB of a 19 kB file
    onnx.checker.check_model(model)
    return model


WEIGHTS: Final = {"conv1": "conv1_w", "conv2": "conv2_w", "fc1": "fc1_w"}


def quantize_weights_only(fp32: onnx.ModelProto, layers: Sequence[str]) -> onnx.ModelProto:
    """int8 weights (per output channel, symmetric, axis 0) behind DequantizeLinear nodes;
    activations stay float, so no calibration is involved."""
    from onnx import helper, numpy_helper

    model = onnx.ModelProto()
    model.CopyFrom(fp32)
    for layer in layers:
        name = WEIGHTS[layer]
        init = next(t for t in model.graph.initializer if t.name == name)
        w = numpy_helper.to_array(init)
        flat = w.reshape(w.shape[0], -1)
        scale = (np.abs(flat).max(axis=1) / 127.0).astype(np.float32)
        scale[scale == 0] = 1.0  # an all-zero channel stays exactly zero
        q = np.clip(np.rint(flat / scale[:, None]), -127, 127).astype(np.int8).reshape(w.shape)
        model.graph.initializer.remove(init)
        model.graph.initializer.extend([
            numpy_helper.from_array(q, name + "_int8"),
            numpy_helper.from_array(scale, name + "_scale"),
            numpy_helper.from_array(np.zeros(len(scale), np.int8), name + "_zero")])
        model.graph.node.insert(0, helper.make_node(
            "DequantizeLinear", [name + "_int8", name + "_scale", name + "_zero"], [name],
            axis=0, name=name + "_dequantize"))
    onnx.checker.check_model(model)
    return model


# --- evaluation -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Figures:
    views: int
    reference_fp32_xy: NDArray      # outputs on deploy.parity's reference panoramas, here
    reference_model_xy: NDArray     # the exported model's (int8 if any, else fp32)
    output_abs_max: float          # fp32 onnx vs torch
    fp32_parity_deg: NDArray       # per view: fp32 onnx angle vs torch
    int8_parity_deg: NDArray | None  # per view: int8 angle vs fp32 onnx
    fp32_error_deg: NDArray | None  # per view: vs the true relative home angle
    int8_error_deg: NDArray | None


def _angles(out: NDArray) -> NDArray:
    return np.asarray(cv.predicted_angle(out.astype(np.float64))[0])


def evaluate(net: BearingNet, fp32: onnx.ModelProto, int8: onnx.ModelProto | None,
             views: Views) -> Figures:
    """One streaming pass over the evaluation views through torch, fp32 and int8."""
    sessions = [open_session(m.SerializeToString()) for m in (fp32, int8) if m is not None]
    out_max, fp_par, q_par, fp_err, q_err = 0.0, [], [], [], []
    for pano, truth in views.batches(views.eval_indices):
        with torch.no_grad():
            ref = net(torch.from_numpy(pano).float().div(255.0).unsqueeze(1)).numpy()
        outs = [s.run([OUTPUT_NAME], {INPUT_NAME: pano})[0] for s in sessions]
        out_max = max(out_max, float(np.abs(outs[0] - ref).max()))
        a_ref, a_fp = _angles(ref), _angles(outs[0])
        fp_par.append(cv.angular_error_deg(a_fp, a_ref))
        if truth is not None:
            fp_err.append(cv.angular_error_deg(a_fp, truth))
        if int8 is not None:
            a_q = _angles(outs[1])
            q_par.append(cv.angular_error_deg(a_q, a_fp))
            if truth is not None:
                q_err.append(cv.angular_error_deg(a_q, truth))
    cat = lambda parts: np.concatenate(parts) if parts else None  # noqa: E731
    ref_views = reference_panoramas()
    ref_out = [s.run([OUTPUT_NAME], {INPUT_NAME: ref_views})[0] for s in sessions]
    return Figures(len(views.eval_indices), ref_out[0], ref_out[-1], out_max, cat(fp_par),
                   cat(q_par), cat(fp_err), cat(q_err))


# --- metadata -------------------------------------------------------------------------------


def _version(package: str) -> str | None:
    try:
        return importlib_metadata.version(package)
    except importlib_metadata.PackageNotFoundError:
        return None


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


def _mean(a: NDArray | None) -> float | None:
    return None if a is None else round(float(a.mean()), 4)


def _max(a: NDArray | None) -> float | None:
    return None if a is None else round(float(a.max()), 4)


_METHODS: Final = {
    "weights": "weights only: per-channel symmetric int8 weights (DequantizeLinear), float "
               "activations",
    "static": "onnxruntime static QDQ: per-channel symmetric int8 weights, uint8 activations, "
              "MinMax calibration"}


def build_metadata(lens: LensModel, training: dict[str, Any], figures: Figures,
                   int8_layers: Sequence[str], calib_samples: int,
                   scheme: str = DEFAULT_INT8_SCHEME) -> dict[str, str]:
    int8 = bool(int8_layers)
    parity = figures.int8_parity_deg if int8 else figures.fp32_parity_deg
    float_layers = [n for n in INT8_LAYERS if n not in int8_layers]
    cal = hashed_fields(lens)
    doc: dict[str, Any] = {
        "schema_version": str(SCHEMA_VERSION),
        "model": "BearingNet",
        "graph": "row-band gather + conv1 as one GEMM (train/onnx_graph.py)",
        "input": {"name": INPUT_NAME, "shape": ["N", cv.PANO_ROWS, cv.PANO_COLS],
                  "dtype": "uint8",
                  "normalisation": "x / 255 inside the graph (folded into conv1)",
                  "layout": "gray panorama: row 0 = highest elevation, column 900 = gaze, "
                            "+1 column = 0.2 deg clockwise"},
        "output": {"name": OUTPUT_NAME, "shape": ["N", 2],
                   "convention": "(x, y) = (cos a, sin a), a = wrap(home_bearing - gaze_yaw), "
                                 "x forward, y right; angle = atan2(y, x), confidence = |(x, y)|"},
        "calibration_hash": calibration_hash(lens),
        "calibration": cal,
        "training": training,
        "exporter": {"homing": _version("homing"), "torch": torch.__version__,
                     "onnx": onnx.__version__, "onnxruntime": ort.__version__},
        "int8": "true" if int8 else "false",
        "quantization": {
            "int8_layers": list(int8_layers), "float_layers": float_layers,
            "scheme": scheme if int8 else None,
            "method": _METHODS[scheme] if int8 else None,
            "calibration_samples": calib_samples if int8 else 0},
        "parity": {"reference": "fp32 onnx" if int8 else "torch eager", "views": figures.views,
                   "deg_mean": _mean(parity), "deg_max": _max(parity),
                   "output_abs_max": figures.output_abs_max, "cpu": cpu_features()},
        "reference": reference_document(figures.reference_fp32_xy, figures.reference_model_xy,
                                        _mean(parity) or 0.0, _max(parity) or 0.0),
        "evaluation": {"views": figures.views if figures.fp32_error_deg is not None else 0,
                       "error_deg_mean": _mean(figures.int8_error_deg if int8
                                               else figures.fp32_error_deg),
                       "fp32_error_deg_mean": _mean(figures.fp32_error_deg)},
    }
    return {PREFIX + k: v if isinstance(v, str) else json.dumps(v, separators=(",", ":"))
            for k, v in doc.items()}


def with_metadata(model: onnx.ModelProto, meta: dict[str, str]) -> bytes:
    """Serialized model with `meta` and its own size (iterated until the digits settle)."""
    size = 0
    for _ in range(4):
        del model.metadata_props[:]
        for k, v in {**meta, PREFIX + "size_bytes": str(size)}.items():
            model.metadata_props.add(key=k, value=v)
        data = model.SerializeToString()
        if len(data) == size:
            return data
        size = len(data)
    raise ExportError("internal: model size did not settle")  # digits grow at most twice


# --- the export -----------------------------------------------------------------------------


def export_onnx(state: dict[str, NDArray[np.float32]], lens: LensModel, out: Path, *,
                dataset: PanoramaDataset | None, training: dict[str, Any],
                int8: bool = False, int8_layers: Sequence[str] = DEFAULT_INT8_LAYERS,
                scheme: str = DEFAULT_INT8_SCHEME, calib_samples: int = 256,
                eval_gaze_step_deg: int = 10, seed: int = 0) -> dict[str, Any]:
    """Write `out`; returns the summary printed as the CLI's last line."""
    layers = tuple(int8_layers) if int8 else ()
    bad = [name for name in layers if name not in INT8_LAYERS]
    if bad or (int8 and not layers):
        raise ExportError(f"--int8-layers: {', '.join(bad) or 'none given'}; choose from "
                          f"{', '.join(INT8_LAYERS)}")
    if scheme not in INT8_SCHEMES:
        raise ExportError(f"--int8-scheme: {scheme!r}; choose from {', '.join(INT8_SCHEMES)}")
    weights_only = scheme == "weights"
    views = make_views(dataset, eval_gaze_step_deg, calib_samples, seed)
    try:
        fp32 = bearing_graph(state)
    except GraphError as e:
        raise ExportError(str(e)) from None
    if not int8:
        q = None
    elif weights_only:
        q = quantize_weights_only(fp32, layers)
    else:
        q = quantize(fp32, views, layers)
    # what is evaluated is what is written: the gaze path behind its If (onnx_graph.py)
    fp32 = gate_gaze_path(fp32)
    q = None if q is None else gate_gaze_path(q)
    figures = evaluate(torch_model(state), fp32, q, views)
    if not figures.output_abs_max <= FP32_TOLERANCE:
        raise ExportError(f"fp32 graph differs from torch by {figures.output_abs_max:.3g} "
                          f"(> {FP32_TOLERANCE:g}); not writing {out}")
    meta = build_metadata(lens, training, figures, layers,
                          0 if weights_only else len(views.calib_indices), scheme)
    data = with_metadata(q if q is not None else fp32, meta)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(out)  # a reader never sees half a model
    return summary_line(out, {k.removeprefix(PREFIX): v for k, v in meta.items()}, len(data))


def summary_line(path: Path, meta: dict[str, str], size: int) -> dict[str, Any]:
    parity = json.loads(meta.get("parity", "{}"))
    evaluation = json.loads(meta.get("evaluation", "{}"))
    quant = json.loads(meta.get("quantization", "{}"))
    return {"path": str(path), "size_bytes": size, "int8": meta.get("int8") == "true",
            "int8_layers": quant.get("int8_layers", []),
            "parity_reference": parity.get("reference"), "parity_views": parity.get("views"),
            "parity_deg_mean": parity.get("deg_mean"), "parity_deg_max": parity.get("deg_max"),
            "output_abs_max": parity.get("output_abs_max"),
            "eval_error_deg_mean": evaluation.get("error_deg_mean"),
            "fp32_eval_error_deg_mean": evaluation.get("fp32_error_deg_mean"),
            "calibration_hash": meta.get("calibration_hash")}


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
