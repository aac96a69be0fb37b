"""The onboard inference engine: a `homing-export` model run by onnxruntime (no torch, no onnx).

`InferenceEngine(model.onnx, lens)` checks that the file is one of ours (its metadata_props
carry the schema below) and that it was exported for the calibration `lens`, then
`infer(panorama)` turns one uint8 (201, 1800) panorama into the relative home angle and the
confidence (conventions.predicted_angle); `infer_gazes(panorama, k)` is a multi-gaze look (K
gaze rolls, rotated back and averaged as vectors). Non-finite outputs are refused, never a
heading.

Metadata schema version 1 (every value a string; JSON where noted), written by
homing.deploy.model_writer (for homing-export and homing-onboard learn):
    homing.schema_version   "1"
    homing.model            "BearingNet"
    homing.graph            graph formulation (see deploy/bearing_graph.py)
    homing.input            JSON: name, shape ["N", 201, 1800], dtype "uint8", normalisation
    homing.output           JSON: name, shape ["N", 2], convention
    homing.calibration_hash deploy.formats.calib.calibration_hash of the training calibration
    homing.calibration      JSON: deploy.formats.calib.hashed_fields of that calibration
    homing.training         JSON: the training run's summary (scalars)
    homing.exporter         JSON: homing, torch, onnx, onnxruntime versions (torch and onnx
                            null when neither made the file: the onboard learner)
    homing.int8             "true" | "false"
    homing.quantization     JSON: int8 and float layers, calibration samples, method
    homing.parity           JSON: reference, views, deg_mean, deg_max, output_abs_max, cpu
    homing.reference        JSON: generated reference panoramas and outputs on them, for the
                            parity check on the companion's CPU (deploy/parity.py)
    homing.evaluation       JSON: views, error_deg_mean (and fp32's for int8 models)
    homing.size_bytes       the file's size
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from homing.deploy.bearing_graph import GAZE_INPUT_NAME as GAZE_SHIFTS_NAME
from homing.deploy.bearing_graph import GAZE_OUTPUT_NAME, GAZE_PANORAMA_NAME, GAZE_STEP_DEG
from homing.deploy.conventions import (
    PANO_COLS,
    PANO_ROWS,
    network_target,
    predicted_angle,
    rad_from_deg,
    roll_gaze,
)
from homing.deploy.formats.calib import calibration_hash, hashed_fields
from homing.deploy.lens import LensModel

SCHEMA_VERSION: Final = 1
PREFIX: Final = "homing."
REQUIRED_KEYS: Final = ("schema_version", "model", "input", "output", "calibration_hash",
                        "calibration", "int8")
# A blank panorama (lens cap, dark camera, unwarp off the frame) is refused; checking every
# 97th pixel costs a few microseconds instead of a pass over all 361,800.
_BLANK_SAMPLE_STRIDE: Final = 97
# ... and so is one that is nearly all clipped (over-exposed into the sun, or dark): a
# network answers any input, but such a view has no scene left to answer about.
_CLIPPED_LOW: Final = 5
_CLIPPED_HIGH: Final = 250
_MAX_CLIPPED_FRACTION: Final = 0.9
# Multi-gaze looks: K rolls evenly spread over 360 deg in steps of GAZE_STEP_DEG (20 panorama
# columns = 5 conv1 columns), the step in which the graph's rolls share their convolutions
# (deploy/bearing_graph.py): K divides 90.
FULL_TURN_DEG: Final = 360
_GAZE_SHIFT_PER_DEG: Final = 5 / 4  # conv1 columns per degree of roll (5 columns / stride 4)
ALLOWED_GAZES: Final = tuple(k for k in range(1, FULL_TURN_DEG + 1)
                             if FULL_TURN_DEG % (k * GAZE_STEP_DEG) == 0)


class ModelError(ValueError):
    """The model file is unusable here (missing, not ONNX, not ours, wrong calibration)."""


class InferenceRefused(ModelError):
    """This panorama gave no usable answer (bad input or non-finite output)."""


class BlankView(InferenceRefused):
    """The panorama shows no scene (covered, dark, over-exposed): a camera fault, not a model's."""


@dataclass(frozen=True)
class Inference:
    angle_rad: float                 # home relative to the gaze, clockwise +, (-pi, pi]
    confidence: float                # |(x, y)|
    output_xy: tuple[float, float]   # (forward, right)


@dataclass(frozen=True)
class MultiGazeInference:
    """K gaze rolls of one panorama, each output rotated back to the original gaze and
    averaged as vectors (each keeps its length)."""

    angle_rad: float                      # of the mean vector, relative to the original gaze
    confidence: float                     # |mean vector|: low when the rolls disagree
    output_xy: tuple[float, float]        # the mean vector (forward, right)
    gaze_offsets_deg: tuple[int, ...]     # roll j turned the gaze this far clockwise
    gaze_angles_rad: tuple[float, ...]    # roll j's home angle, relative to the original gaze


def gaze_offsets_deg(k: int) -> tuple[int, ...]:
    """The K gaze rolls of a multi-gaze look: 0, 360/K, 2 * 360/K, ... degrees clockwise;
    InferenceRefused naming k unless 360/K is a multiple of 4 degrees (K divides 90)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or int(k) not in ALLOWED_GAZES:
        raise InferenceRefused(f"gaze count k={k!r} is not allowed: k must be a divisor of "
                               f"{FULL_TURN_DEG // GAZE_STEP_DEG} (rolls spread evenly over a "
                               f"turn in steps of {GAZE_STEP_DEG} degrees): "
                               f"{', '.join(map(str, ALLOWED_GAZES))}")
    step = FULL_TURN_DEG // int(k)
    return tuple(range(0, FULL_TURN_DEG, step))


def _rotation(offsets_deg: tuple[int, ...]) -> NDArray[np.float64]:
    """(K, 2) unit vectors (cos d, sin d) of the rolls, as network outputs at angle d."""
    return network_target(rad_from_deg(np.asarray(offsets_deg, dtype=np.float64)))


def combine_gazes(outputs_xy: NDArray, offsets_deg: tuple[int, ...],
                  rotation: NDArray[np.float64] | None = None) -> MultiGazeInference:
    """Rotate each roll's raw (x, y) back by its offset and average them as vectors.

    A view rolled d degrees clockwise is seen from a gaze d clockwise of the original, so its
    angle a is relative to that gaze; from the original gaze (-d from the rolled one) home
    lies at relative_home_angle(a, -d) = a + d. The vector is turned by d as a complex
    product with (cos d, sin d), which keeps its length, so predicted_angle of the turned
    vector is that angle (and d = 0 leaves the output bit for bit as it is). `rotation` is
    _rotation(offsets_deg) when the caller has it already."""
    out = np.asarray(outputs_xy, dtype=np.float64)
    if out.shape != (len(offsets_deg), 2):
        raise InferenceRefused(f"outputs have shape {out.shape}: expected "
                               f"({len(offsets_deg)}, 2), one per gaze offset")
    r = _rotation(offsets_deg) if rotation is None else rotation
    # Python floats (IEEE doubles, as numpy's): for the few gazes of a look, 20 numpy calls
    # on K-element arrays cost more than the arithmetic (about 30 us at K = 1).
    turned = []
    for (c, s), (x, y) in zip(r.tolist(), out.tolist(), strict=True):
        if not (math.isfinite(x) and math.isfinite(y)):
            raise InferenceRefused(f"the model's outputs are not all finite: {out.tolist()}")
        turned.append((c * x - s * y, s * x + c * y))
    n = len(turned)
    mean = (math.fsum(t[0] for t in turned) / n, math.fsum(t[1] for t in turned) / n)
    angle, confidence = predicted_angle(mean)
    per_gaze, _ = predicted_angle(turned)  # each a + d, wrapped
    return MultiGazeInference(float(angle), float(confidence), mean, tuple(offsets_deg),
                              tuple(float(a) for a in np.atleast_1d(per_gaze)))


def gaze_views(panorama: NDArray, k: int) -> NDArray:
    """The (K, rows, cols) rolled views of a multi-gaze look, by conventions.roll_gaze (what
    the graph's shared-convolution path is tested against)."""
    return np.stack([roll_gaze(panorama, d) for d in gaze_offsets_deg(k)])


def gaze_shifts(offsets_deg: tuple[int, ...]) -> NDArray[np.int64]:
    """The graph's `gaze_shifts` input: each roll in conv1 columns (5 columns a degree,
    stride 4), as roll_gaze turns the gaze (view column 0 is original column 5 d)."""
    columns = np.arange(PANO_COLS)
    starts = [int(roll_gaze(columns, d)[0]) for d in offsets_deg]
    if any(start % 4 for start in starts):
        raise InferenceRefused(f"gaze offsets {offsets_deg} are not in steps of "
                               f"{GAZE_STEP_DEG} degrees")
    return np.array([start // 4 for start in starts], dtype=np.int64)


@dataclass(frozen=True)
class _GazeLook:
    """What a K-gaze look feeds and turns back by (one per K, made once)."""

    offsets_deg: tuple[int, ...]
    rotation: NDArray[np.float64]
    shifts: NDArray[np.int64]


def session_options(threads: int = 1) -> ort.SessionOptions:
    """CPU session options of the engine (also what homing-export measures with)."""
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ModelError(f"threads must be an integer >= 1, got {threads!r}")
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Run every int8 model as the float arithmetic its QDQ nodes define, never through
    # onnxruntime's fused integer kernels: those differ by CPU (U8S8 on x86 without VNNI uses
    # VPMADDUBSW, whose int16 pair sums saturate: 0.78 deg from fp32 there, 0.48 elsewhere,
    # same file). With QDQ fusion off, the DequantizeLinear of constant int8 weights is folded
    # into a float constant at load, so a weights-only model costs exactly the fp32 graph.
    so.add_session_config_entry("session.disable_quant_qdq", "1")
    # Idle worker threads must not spin on the companion computer's shared cores.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3  # errors only
    return so


def open_session(model: str | Path | bytes, threads: int = 1) -> ort.InferenceSession:
    """An onnxruntime CPU session, or ModelError saying why the file is not a model."""
    where = "model" if isinstance(model, bytes) else str(model)
    if not isinstance(model, bytes):
        path = Path(model)
        if not path.is_file():
            raise ModelError(f"{path}: no such model file")
        model = path.read_bytes()
    try:
        return ort.InferenceSession(model, session_options(threads),
                                    providers=["CPUExecutionProvider"])
    except ModelError:
        raise
    except Exception as e:  # onnxruntime raises its own Fail/InvalidProtobuf/... types
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelError(f"{where}: not a loadable ONNX model ({first})") from None


def model_metadata(session: ort.InferenceSession, where: str) -> dict[str, str]:
    """The homing.* metadata (prefix stripped), or ModelError if the model is not ours."""
    props = session.get_modelmeta().custom_metadata_map
    meta = {k[len(PREFIX):]: v for k, v in props.items() if k.startswith(PREFIX)}
    if "schema_version" not in meta:
        raise ModelError(f"{where}: an ONNX model, but not one written by homing-export "
                         f"(no {PREFIX}schema_version in its metadata)")
    if meta["schema_version"] != str(SCHEMA_VERSION):
        raise ModelError(f"{where}: metadata schema version {meta['schema_version']!r} is not "
                         f"supported (this homing reads {SCHEMA_VERSION})")
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise ModelError(f"{where}: metadata lacks {', '.join(PREFIX + k for k in missing)}")
    return meta


def json_field(meta: dict[str, str], key: str, where: str) -> Any:
    try:
        return json.loads(meta[key])
    except (KeyError, json.JSONDecodeError):
        raise ModelError(f"{where}: metadata {PREFIX}{key} is missing or not JSON") from None


def calibration_mismatch(meta: dict[str, str], lens: LensModel, where: str) -> str | None:
    """None if the model was exported for `lens`, else a message naming the fields."""
    if meta["calibration_hash"] == calibration_hash(lens):
        return None
    diffs = calibration_differences(json_field(meta, "calibration", where),
                                    hashed_fields(lens), "the model", "the calibration")
    if not diffs:  # the stored fields agree but the hash does not: edited metadata
        return (f"{where}: calibration_hash does not match the calibration stored in the "
                f"model's own metadata")
    return f"{where}: exported for a different calibration: {diffs}"


def calibration_differences(a: dict[str, Any], b: dict[str, Any], a_name: str, b_name: str
                            ) -> str:
    """'field is X in a but Y in b; ...' over the fields whose values differ ('' if none)."""
    fields = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return "; ".join(f"{k} is {a.get(k)!r} in {a_name} but {b.get(k)!r} in {b_name}"
                     for k in fields)


def _check_io(session: ort.InferenceSession, meta: dict[str, str], where: str
              ) -> tuple[str, str, bool]:
    """(input name, output name, has the multi-gaze path) of a model, or ModelError."""
    inputs, outputs = session.get_inputs(), session.get_outputs()
    # the multi-gaze inputs have defaults: onnxruntime lists them as overridable initializers
    defaults = {i.name for i in session.get_overridable_initializers()}
    gaze_in = {GAZE_PANORAMA_NAME, GAZE_SHIFTS_NAME} <= defaults
    gaze_out = [o.name for o in outputs[1:]] == [GAZE_OUTPUT_NAME]
    multi = len(inputs) == 1 and len(outputs) == 2 and gaze_in and gaze_out
    if not multi and (len(inputs) != 1 or len(outputs) != 1):
        raise ModelError(f"{where}: expected one input and one output (or the multi-gaze "
                         f"{GAZE_PANORAMA_NAME}, {GAZE_SHIFTS_NAME} -> {GAZE_OUTPUT_NAME} "
                         f"beside them), got inputs {[i.name for i in inputs]} (defaults "
                         f"{sorted(defaults)}) and outputs "
                         f"{[o.name for o in outputs]}")
    spec = json_field(meta, "input", where)
    inp, out = inputs[0], outputs[0]
    if inp.type != "tensor(uint8)" or list(inp.shape[1:]) != [PANO_ROWS, PANO_COLS]:
        raise ModelError(f"{where}: input {inp.name!r} is {inp.type} {inp.shape}; the engine "
                         f"feeds uint8 (N, {PANO_ROWS}, {PANO_COLS}) panoramas")
    if spec.get("name") != inp.name:
        raise ModelError(f"{where}: metadata names input {spec.get('name')!r}, the graph's "
                         f"is {inp.name!r}")
    if out.type != "tensor(float)" or out.shape[-1] != 2:
        raise ModelError(f"{where}: output {out.name!r} is {out.type} {out.shape}; expected "
                         f"float (N, 2)")
    return inp.name, out.name, multi


class InferenceEngine:
    """One model, one calibration, one CPU session; `infer` per panorama."""

    def __init__(self, model_path: str | Path, lens: LensModel | None = None,
                 threads: int = 1) -> None:
        self.model_path = Path(model_path)
        where = str(self.model_path)
        self._session = open_session(self.model_path, threads)
        self.metadata: dict[str, str] = model_metadata(self._session, where)
        self._input, self._output, self.multi_gaze = _check_io(self._session, self.metadata,
                                                                where)
        if lens is not None:
            problem = calibration_mismatch(self.metadata, lens, where)
            if problem:
                raise ModelError(problem)
        self.lens = lens
        self.threads = threads
        self.int8 = self.metadata["int8"] == "true"
        # One preallocated output and bound input: about 15 us less per call than run().
        self._binding = self._session.io_binding()
        self._out = np.empty((1, 2), dtype=np.float32)
        self._binding.bind_output(self._output, "cpu", 0, np.float32, [1, 2],
                                  self._out.ctypes.data)
        self._gaze_looks: dict[int, _GazeLook] = {}
        # a multi-gaze look feeds the single path an empty batch (onnxruntime runs all nodes)
        self._no_views = np.empty((0, PANO_ROWS, PANO_COLS), dtype=np.uint8)

    @staticmethod
    def check_panorama(panorama: Any) -> NDArray[np.uint8]:
        """A C-contiguous uint8 (201, 1800) panorama, or InferenceRefused naming the fault."""
        if not isinstance(panorama, np.ndarray):
            raise InferenceRefused(f"panorama must be a numpy array, got "
                                   f"{type(panorama).__name__}")
        if panorama.shape != (PANO_ROWS, PANO_COLS):
            raise InferenceRefused(f"panorama has shape {panorama.shape}: expected "
                                   f"({PANO_ROWS}, {PANO_COLS})")
        if panorama.dtype != np.uint8:  # uint8 fixes the value range to 0..255
            raise InferenceRefused(f"panorama dtype is {panorama.dtype}: expected uint8 "
                                   f"pixels 0..255 (the unwarper's output)")
        # One contiguous copy of the strided sample, and the clipped counts only when the
        # extremes say some pixel is clipped: half the time of the four strided passes.
        sample = panorama.reshape(-1)[::_BLANK_SAMPLE_STRIDE].copy()
        low, high = int(sample.min()), int(sample.max())
        if low == high:
            raise BlankView(f"panorama is blank (every sampled pixel is {low}): lens "
                                   f"covered, camera dark or unwarp outside the frame")
        for name, any_clipped, side in (("over-exposed", high >= _CLIPPED_HIGH, 1),
                                        ("dark", low <= _CLIPPED_LOW, -1)):
            if not any_clipped:
                continue
            clipped = sample >= _CLIPPED_HIGH if side > 0 else sample <= _CLIPPED_LOW
            fraction = float(np.count_nonzero(clipped)) / sample.size
            if fraction > _MAX_CLIPPED_FRACTION:
                raise BlankView(f"panorama is {name}: {fraction:.0%} of the sampled "
                                       f"pixels are clipped")
        return np.ascontiguousarray(panorama)

    def _gaze_look(self, k: int) -> _GazeLook:
        offsets = gaze_offsets_deg(k)
        look = self._gaze_looks.get(len(offsets))
        if look is not None:
            return look
        if not self.multi_gaze:
            raise ModelError(f"{self.model_path}: exported before multi-gaze looks (no "
                             f"{GAZE_OUTPUT_NAME} output): export it again for k > 1")
        look = _GazeLook(offsets, _rotation(offsets), gaze_shifts(offsets))
        self._gaze_looks[len(offsets)] = look
        return look

    def infer_gazes(self, panorama: NDArray[np.uint8], k: int) -> MultiGazeInference:
        """A multi-gaze look: the K rolls of gaze_offsets_deg(k) in one run of the graph's
        shared-convolution path, each output rotated back and averaged (combine_gazes).
        K = 1 is `infer`'s answer. InferenceRefused for bad input, a bad k or a non-finite
        output; ModelError for k > 1 on a model exported without the multi-gaze path."""
        if k == 1 and not isinstance(k, bool):
            single = self.infer(panorama)
            return combine_gazes(np.array([single.output_xy]), (0,))
        look = self._gaze_look(k)
        pano = self.check_panorama(panorama)
        # run() with a feed: IOBinding does not bind inputs that have defaults
        out = self._session.run([GAZE_OUTPUT_NAME], {
            self._input: self._no_views, GAZE_PANORAMA_NAME: pano[np.newaxis],
            GAZE_SHIFTS_NAME: look.shifts})[0]
        return combine_gazes(out, look.offsets_deg, look.rotation)

    def infer(self, panorama: NDArray[np.uint8]) -> Inference:
        """Relative home angle and confidence of one view; InferenceRefused instead of a
        heading for bad input or a non-finite output."""
        pano = self.check_panorama(panorama)[np.newaxis]
        self._binding.bind_cpu_input(self._input, pano)
        self._session.run_with_iobinding(self._binding)
        x, y = float(self._out[0, 0]), float(self._out[0, 1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise InferenceRefused(f"the model's output ({x}, {y}) is not finite")
        angle, confidence = predicted_angle((x, y))
        return Inference(float(angle), float(confidence), (x, y))

    def outputs(self, panoramas: NDArray[np.uint8], batch: int = 64) -> NDArray[np.float32]:
        """Raw (N, 2) outputs of a stack of uint8 panoramas (evaluation; no refusals)."""
        p = np.asarray(panoramas)
        if p.dtype != np.uint8 or p.ndim != 3 or p.shape[1:] != (PANO_ROWS, PANO_COLS):
            raise InferenceRefused(f"panoramas must be uint8 (N, {PANO_ROWS}, {PANO_COLS}), "
                                   f"got {p.dtype} {p.shape}")
        parts = [self._session.run([self._output], {self._input: p[i:i + batch]})[0]
                 for i in range(0, len(p), batch)]
        return np.concatenate(parts) if parts else np.empty((0, 2), np.float32)
