"""The measurement behind the int8 scheme (docs/export.md): fc1 quantized five ways, parity from
fp32 with onnxruntime's fused integer kernels on this CPU and with the exact arithmetic the QDQ
nodes define (graph optimisations off: what a CPU whose kernels do not saturate computes).

    .venv/bin/python bench/int8_schemes.py RUN        # a homing-train run folder
    .venv/bin/python bench/int8_schemes.py --fixture  # tests/export's synthetic flight
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

from homing.deploy import conventions as cv
from homing.deploy.bearing_graph import (
    FC1_NODE,
    INPUT_NAME,
    OUTPUT_NAME,
    bearing_graph,
    quantize_weights_only,
)
from homing.deploy.formats.calib import load_calibration
from homing.deploy.model_writer import Views, make_views
from homing.train.export import _CalibrationReader, load_state, open_dataset
from homing.train.onnx_graph import to_onnx


def _session(model: onnx.ModelProto, fused: bool) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = so.inter_op_num_threads = 1
    so.log_severity_level = 3
    so.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if fused
                                   else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    return ort.InferenceSession(model.SerializeToString(), so,
                                providers=["CPUExecutionProvider"])


def _static(fp32: onnx.ModelProto, views: Views, act: QuantType, weight: QuantType,
            reduce_range: bool = False, symmetric_act: bool = False) -> onnx.ModelProto:
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        onnx.save(fp32, src)
        quantize_static(src, dst, _CalibrationReader(views), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=act, weight_type=weight,
                        reduce_range=reduce_range, nodes_to_quantize=[FC1_NODE],
                        calibrate_method=CalibrationMethod.MinMax,
                        extra_options={"WeightSymmetric": weight == QuantType.QInt8,
                                       "ActivationSymmetric": symmetric_act,
                                       "OpTypesToExcludeOutputQuantization": ["Gemm"]})
        return onnx.load(dst)


def _angles(session: ort.InferenceSession, views: Views) -> np.ndarray:
    return np.concatenate([
        cv.predicted_angle(session.run([OUTPUT_NAME], {INPUT_NAME: p})[0].astype(np.float64))[0]
        for p, _ in views.batches(views.eval_indices)])


def report(state: dict, views: Views) -> None:
    fp32 = to_onnx(bearing_graph(state))
    schemes = {
        "U8S8 static": _static(fp32, views, QuantType.QUInt8, QuantType.QInt8),
        "U8S8 static, reduce_range": _static(fp32, views, QuantType.QUInt8, QuantType.QInt8,
                                             reduce_range=True),
        "U8U8 static": _static(fp32, views, QuantType.QUInt8, QuantType.QUInt8),
        "S8S8 static, symmetric": _static(fp32, views, QuantType.QInt8, QuantType.QInt8,
                                          symmetric_act=True),
        "weights only": to_onnx(quantize_weights_only(bearing_graph(state), ["fc1"])),
    }
    ref = _angles(_session(fp32, True), views)
    print(f"{len(ref)} views")
    for name, model in schemes.items():
        cells = []
        for fused in (True, False):
            d = cv.angular_error_deg(_angles(_session(model, fused), views), ref)
            cells.append(f"{d.mean():.3f} / {d.max():.2f}")
        print(f"{name:27s} fused {cells[0]:>13}  exact {cells[1]:>13}  "
              f"{len(model.SerializeToString())} B")


def main(argv: list[str]) -> int:
    if argv == ["--fixture"]:
        sys.path.insert(0, str(Path(__file__).parents[1] / "tests" / "export"))
        from export_synth import TRAIN_SAMPLES, grid_positions, landmark_panorama

        from homing.deploy.dataset import PanoramaDataset
        from homing.train.training import PRESETS, TrainConfig, train

        pos = grid_positions()
        yaws = np.radians(np.arange(len(pos)) * 23.0)
        panos = np.stack([landmark_panorama(tuple(p), float(y))
                          for p, y in zip(pos, yaws, strict=True)])
        dataset = PanoramaDataset(panos, pos, yaws, (0.0, 0.0))
        net = train(dataset, TrainConfig(preset=PRESETS["fast"], seed=1,
                                         max_samples=TRAIN_SAMPLES)).model
        state = {k: v.detach().numpy().copy() for k, v in net.state_dict().items()}
        report(state, make_views(dataset, 15, 128))
        return 0
    if len(argv) != 1:
        print(__doc__, file=sys.stderr)
        return 2
    run = Path(argv[0])
    summary = json.loads((run / "summary.json").read_text())
    dataset = open_dataset(Path(summary["flight"]), load_calibration(run / "calib.yaml"),
                           float(summary.get("exclude_radius_m", 0.05)))
    report(load_state(run / "model.pt")[0], make_views(dataset, 10, 256))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
