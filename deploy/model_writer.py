"""model.onnx from a BearingNet state, without torch or onnx: what `homing-export` writes and
what `homing-onboard learn` writes on the companion computer (issue 20).

`write_model(state, lens, out, dataset=..., training=..., forward=..., reference_name=...)`
builds the graph (deploy/bearing_graph.py), optionally int8 (weights only, or another
`Int8Scheme`: homing-export's static QDQ), gates the multi-gaze path, runs the fp32 and int8
files in onnxruntime over the evaluation views against a reference `forward` (torch eager for
homing-export; the onboard learner's numpy network), refuses to write unless the fp32 graph is
within FP32_TOLERANCE of it, records the figures and the reference set in the metadata
(deploy/engine.py's schema) and writes the file atomically. The file is byte for byte the one
the same inputs gave before the writer left train/ (onnx.helper and SerializeToString), apart
from `homing.exporter`'s torch and onnx versions: null where they were not used.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Final

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from homing.deploy import conventions as cv
from homing.deploy.bearing_graph import (
    INPUT_NAME,
    OUTPUT_NAME,
    WEIGHTS,
    GraphError,
    bearing_graph,
    gate_gaze_path,
    quantize_weights_only,
)
from homing.deploy.dataset import PanoramaDataset
from homing.deploy.engine import PREFIX, SCHEMA_VERSION, open_session
from homing.deploy.formats.calib import calibration_hash, hashed_fields
from homing.deploy.formats.onnx_proto import ModelProto, StringStringEntryProto, encode
from homing.deploy.lens import LensModel
from homing.deploy.parity import cpu_features, reference_document, reference_panoramas

FP32_TOLERANCE: Final = 1e-5      # max |onnx - reference| over every output of every view
INT8_LAYERS: Final = tuple(WEIGHTS)  # conv1, conv2, fc1
DEFAULT_INT8_LAYERS: Final = ("fc1",)
_BATCH: Final = 32

Forward = Callable[[NDArray[np.uint8]], NDArray[np.float32]]


class ExportError(ValueError):
    """The model cannot be made or would be wrong; the message says which input/figure."""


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


# --- int8 schemes ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Int8Scheme:
    """How the int8 model is made of the flat fp32 graph: `quantize(fp32, views, layers)`.
    A `calibrated` scheme's metadata counts the calibration views it was given."""

    name: str
    method: str      # homing.quantization.method
    quantize: Callable[[ModelProto, Views, tuple[str, ...]], ModelProto]
    calibrated: bool = False


WEIGHTS_ONLY: Final = Int8Scheme(
    "weights", "weights only: per-channel symmetric int8 weights (DequantizeLinear), float "
               "activations",
    lambda fp32, _views, layers: quantize_weights_only(fp32, layers))


# --- evaluation -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Figures:
    views: int
    reference_fp32_xy: NDArray      # outputs on deploy.parity's reference panoramas, here
    reference_model_xy: NDArray     # the exported model's (int8 if any, else fp32)
    output_abs_max: float          # fp32 onnx vs the reference forward
    fp32_parity_deg: NDArray       # per view: fp32 onnx angle vs the reference forward's
    int8_parity_deg: NDArray | None  # per view: int8 angle vs fp32 onnx
    fp32_error_deg: NDArray | None  # per view: vs the true relative home angle
    int8_error_deg: NDArray | None


def _angles(out: NDArray) -> NDArray:
    return np.asarray(cv.predicted_angle(out.astype(np.float64))[0])


def _reference(forward: Forward, panoramas: NDArray[np.uint8]) -> NDArray:
    out = np.asarray(forward(panoramas))
    if out.shape != (len(panoramas), 2):
        raise ExportError(f"the reference forward returned shape {out.shape} for "
                          f"{len(panoramas)} panoramas; expected ({len(panoramas)}, 2)")
    return out


def evaluate(forward: Forward, fp32: ModelProto, int8: ModelProto | None, views: Views,
             batch: int = _BATCH) -> Figures:
    """One streaming pass over the evaluation views through `forward`, fp32 and int8, `batch`
    views at a time (onnxruntime's arena grows with it: about 180 MB a session at 32)."""
    sessions = [open_session(encode(m)) for m in (fp32, int8) if m is not None]
    out_max, fp_par, q_par, fp_err, q_err = 0.0, [], [], [], []
    for pano, truth in views.batches(views.eval_indices, batch):
        ref = _reference(forward, pano)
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


def exporter_versions(tools: Mapping[str, str | None] | None = None) -> dict[str, str | None]:
    """homing.exporter: homing's and onnxruntime's versions, and torch's and onnx's where
    `tools` gives them (homing-export), else null (the onboard learner uses neither)."""
    return {"homing": _version("homing"), "torch": None, "onnx": None,
            "onnxruntime": ort.__version__} | dict(tools or {})


def _mean(a: NDArray | None) -> float | None:
    return None if a is None else round(float(a.mean()), 4)


def _max(a: NDArray | None) -> float | None:
    return None if a is None else round(float(a.max()), 4)


def build_metadata(lens: LensModel, training: dict[str, Any], figures: Figures,
                   int8_layers: Sequence[str], *, scheme: Int8Scheme = WEIGHTS_ONLY,
                   calib_samples: int = 0, reference_name: str = "torch eager",
                   tools: Mapping[str, str | None] | None = None) -> dict[str, str]:
    """The homing.* metadata_props (deploy/engine.py's schema) of a model; `reference_name`
    is what the fp32 parity was measured against."""
    int8 = bool(int8_layers)
    parity = figures.int8_parity_deg if int8 else figures.fp32_parity_deg
    float_layers = [n for n in INT8_LAYERS if n not in int8_layers]
    doc: dict[str, Any] = {
        "schema_version": str(SCHEMA_VERSION),
        "model": "BearingNet",
        # the formulation's name as files have carried it (its code is bearing_graph.py now):
        # a file written today is byte for byte one written before the move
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
        "calibration": hashed_fields(lens),
        "training": training,
        "exporter": exporter_versions(tools),
        "int8": "true" if int8 else "false",
        "quantization": {
            "int8_layers": list(int8_layers), "float_layers": float_layers,
            "scheme": scheme.name if int8 else None,
            "method": scheme.method if int8 else None,
            "calibration_samples": calib_samples if int8 else 0},
        "parity": {"reference": "fp32 onnx" if int8 else reference_name,
                   "views": figures.views, "deg_mean": _mean(parity), "deg_max": _max(parity),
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


def with_metadata(model: ModelProto, meta: dict[str, str]) -> bytes:
    """Serialized model with `meta` and its own size (iterated until the digits settle)."""
    size = 0
    for _ in range(4):
        props = tuple(StringStringEntryProto(key=k, value=v)
                      for k, v in {**meta, PREFIX + "size_bytes": str(size)}.items())
        data = encode(replace(model, metadata_props=props))
        if len(data) == size:
            return data
        size = len(data)
    raise ExportError("internal: model size did not settle")  # digits grow at most twice


def summary_line(path: Path, meta: dict[str, str], size: int) -> dict[str, Any]:
    """What homing-export prints last (and write_model returns): the model's figures."""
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


# --- the model file -------------------------------------------------------------------------


def write_model(state: dict[str, NDArray[np.float32]], lens: LensModel, out: Path, *,
                dataset: PanoramaDataset | None, training: dict[str, Any],
                forward: Forward, reference_name: str, int8: bool = False,
                int8_layers: Sequence[str] = DEFAULT_INT8_LAYERS,
                eval_gaze_step_deg: int = 10, seed: int = 0,
                scheme: Int8Scheme = WEIGHTS_ONLY, calib_samples: int = 256,
                tools: Mapping[str, str | None] | None = None,
                check: Callable[[bytes], None] | None = None,
                eval_batch: int = _BATCH) -> dict[str, Any]:
    """Write `out` (tmp + replace) and return summary_line's dict.

    `forward(panoramas uint8 (n, 201, 1800)) -> (n, 2)` is the network the fp32 graph must
    reproduce within FP32_TOLERANCE on every evaluation view (ExportError otherwise, nothing
    written); `reference_name` says what it is in the metadata ("torch eager", ...). The
    evaluation views are every location of `dataset` at gazes 0, step, 2 step, ... degrees,
    or 32 synthetic views without a dataset. homing-export's extras: `scheme` (the int8
    scheme; weights only by default), `calib_samples` (views a calibrated scheme gets), `tools`
    (its torch and onnx versions for homing.exporter) and `check` (called with the file's bytes
    before they are written). `eval_batch`: views per evaluation batch (the onboard learner
    takes 1, which keeps the peak memory low)."""
    layers = tuple(int8_layers) if int8 else ()
    bad = [name for name in layers if name not in INT8_LAYERS]
    if bad or (int8 and not layers):
        raise ExportError(f"--int8-layers: {', '.join(bad) or 'none given'}; choose from "
                          f"{', '.join(INT8_LAYERS)}")
    views = make_views(dataset, eval_gaze_step_deg, calib_samples, seed)
    try:
        fp32 = bearing_graph(state)
    except GraphError as e:
        raise ExportError(str(e)) from None
    q = scheme.quantize(fp32, views, layers) if int8 else None
    # what is evaluated is what is written: the gaze path behind its If (bearing_graph.py)
    fp32 = gate_gaze_path(fp32)
    q = None if q is None else gate_gaze_path(q)
    figures = evaluate(forward, fp32, q, views, eval_batch)
    if not figures.output_abs_max <= FP32_TOLERANCE:
        raise ExportError(f"fp32 graph differs from {reference_name} by "
                          f"{figures.output_abs_max:.3g} (> {FP32_TOLERANCE:g}); not writing "
                          f"{out}")
    meta = build_metadata(lens, training, figures, layers, scheme=scheme,
                          calib_samples=len(views.calib_indices) if scheme.calibrated else 0,
                          reference_name=reference_name, tools=tools)
    data = with_metadata(q if q is not None else fp32, meta)
    if check is not None:
        check(data)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(out)  # a reader never sees half a model
    return summary_line(out, {k.removeprefix(PREFIX): v for k, v in meta.items()}, len(data))
