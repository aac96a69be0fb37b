"""homing-export's graph and files run through the onboard engine: angles against torch, int8
within its bound, calibration and file refusals, input and NaN refusals."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from export_synth import LENS

from homing.deploy.bearing_graph import (
    GAZE_INPUT_NAME,
    GAZE_OUTPUT_NAME,
    GAZE_PANORAMA_NAME,
    INPUT_NAME,
    OUTPUT_NAME,
    GraphError,
    bearing_graph,
    gate_gaze_path,
)
from homing.deploy.conventions import angular_error_deg, predicted_angle, roll_gaze, wrap_angle
from homing.deploy.dataset import PanoramaDataset
from homing.deploy.engine import (
    ALLOWED_GAZES,
    InferenceEngine,
    InferenceRefused,
    ModelError,
    gaze_offsets_deg,
    gaze_shifts,
    gaze_views,
    open_session,
)
from homing.deploy.formats.calib import calibration_hash, hashed_fields
from homing.deploy.formats.onnx_proto import encode
from homing.train.export import GOALS, torch_model
from homing.train.onnx_graph import to_onnx


def _torch_out(state: dict, views: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return torch_model(state)(torch.from_numpy(views).float().div(255).unsqueeze(1)).numpy()


def _views(dataset: PanoramaDataset, step: int = 37) -> np.ndarray:
    return np.stack([dataset.view(i) for i in range(0, len(dataset), step)])


def test_fp32_graph_equals_torch_within_1e5(dataset, trained_state) -> None:
    views = _views(dataset)
    rng = np.random.default_rng(0)
    extremes = np.stack([np.zeros_like(views[0]), np.full_like(views[0], 255),
                         rng.integers(0, 256, views[0].shape, dtype=np.uint8)])
    session = open_session(encode(bearing_graph(trained_state)))
    for batch in (views, extremes):
        ours = session.run([OUTPUT_NAME], {INPUT_NAME: batch})[0]
        assert ours.shape == (len(batch), 2)
        assert np.abs(ours - _torch_out(trained_state, batch)).max() <= 1e-5
    one = session.run([OUTPUT_NAME], {INPUT_NAME: views[3:4]})[0]
    np.testing.assert_array_equal(one[0], session.run([OUTPUT_NAME], {INPUT_NAME: views})[0][3])


def test_the_gated_gaze_path_changes_no_output(dataset, trained_state) -> None:
    """gate_gaze_path (what export writes) leaves the single path bit for bit and the gaze
    path within float rounding; a single look runs none of the gaze path's nodes."""
    flat = bearing_graph(trained_state)
    gated = gate_gaze_path(flat)
    single = [n.name for n in flat.graph.node if not n.name.startswith("g_")
              and n.name != "fc1_gazes"]
    assert [n.name for n in gated.graph.node] == [*single, "g_gate_views", "g_gate_any",
                                                  "g_gate"]
    flat_s, gated_s = (open_session(encode(m)) for m in (flat, gated))
    views = _views(dataset)[:3]
    no_views = np.empty((0, *views.shape[1:]), np.uint8)
    shifts = np.arange(0, 450, 50, dtype=np.int64)
    for session in (flat_s, gated_s):
        assert session.run([GAZE_OUTPUT_NAME], {INPUT_NAME: views})[0].shape == (0, 2)
    np.testing.assert_array_equal(*(s.run([OUTPUT_NAME], {INPUT_NAME: views})[0]
                                    for s in (flat_s, gated_s)))
    gazes = [s.run([GAZE_OUTPUT_NAME], {INPUT_NAME: no_views, GAZE_PANORAMA_NAME: views[:1],
                                        GAZE_INPUT_NAME: shifts})[0] for s in (flat_s, gated_s)]
    assert gazes[0].shape == (9, 2) and np.abs(gazes[0] - gazes[1]).max() <= 1e-6
    with pytest.raises(GraphError, match="gated already"):
        gate_gaze_path(gated)


def test_graph_is_valid_onnx_of_opset_18_with_uint8_input(trained_state) -> None:
    flat = bearing_graph(trained_state)
    for model in (flat, gate_gaze_path(flat)):
        onnx.checker.check_model(onnx.load_from_string(encode(model)), full_check=True)
    model = to_onnx(flat)
    assert model.opset_import[0].version >= 18
    assert model.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.UINT8


def test_engine_angles_match_torch(exported, dataset, trained_state) -> None:
    engine = InferenceEngine(exported["fp32"]["path"], LENS)
    views = _views(dataset, 53)
    ref = _torch_out(trained_state, views)
    angles, conf = predicted_angle(ref.astype(np.float64))
    for view, out, a, c in zip(views, ref, angles, conf, strict=True):
        got = engine.infer(view)
        assert np.abs(np.subtract(got.output_xy, out)).max() <= 1e-5
        assert angular_error_deg(got.angle_rad, a) < 1e-3
        assert got.confidence == pytest.approx(c, abs=2e-5)
        assert -math.pi < got.angle_rad <= math.pi


def test_trained_model_is_better_than_chance(exported) -> None:
    # The fixture's training is what makes the int8 figures mean something.
    assert exported["fp32"]["eval_error_deg_mean"] < 45.0


def test_int8_meets_its_bounds_and_reports_them_truthfully(exported, dataset) -> None:
    q, f = exported["int8"], exported["fp32"]
    assert q["int8"] and q["int8_layers"] == ["fc1"] and not f["int8"]
    assert q["parity_deg_mean"] <= GOALS["parity_deg_mean"]
    assert q["eval_error_deg_mean"] - f["eval_error_deg_mean"] <= GOALS["eval_error_delta_deg"]
    assert q["size_bytes"] <= GOALS["size_bytes"] < f["size_bytes"]
    assert Path(q["path"]).stat().st_size == q["size_bytes"]
    # recompute the parity over the same views through two engines
    e8, e32 = InferenceEngine(q["path"], LENS), InferenceEngine(f["path"], LENS)
    idx = (np.arange(dataset.num_locations)[:, None] * 360 + np.arange(0, 360, 15)).ravel()
    diff = [angular_error_deg(e8.infer(dataset.view(int(i))).angle_rad,
                              e32.infer(dataset.view(int(i))).angle_rad) for i in idx]
    assert len(diff) == q["parity_views"]
    assert float(np.mean(diff)) == pytest.approx(q["parity_deg_mean"], abs=1e-3)
    assert float(np.max(diff)) == pytest.approx(q["parity_deg_max"], abs=1e-3)
    assert e8.int8 and not e32.int8


def test_metadata_carries_the_schema(exported) -> None:
    meta = InferenceEngine(exported["int8"]["path"]).metadata
    assert meta["schema_version"] == "1" and meta["int8"] == "true"
    assert meta["calibration_hash"] == calibration_hash(LENS)
    assert json.loads(meta["calibration"]) == hashed_fields(LENS)
    assert json.loads(meta["input"]) | {"layout": None} == {
        "name": INPUT_NAME, "shape": ["N", 201, 1800], "dtype": "uint8",
        "normalisation": "x / 255 inside the graph (folded into conv1)", "layout": None}
    assert json.loads(meta["output"])["shape"] == ["N", 2]
    assert json.loads(meta["training"]) == {"source": "tests", "seed": 1}
    quant = json.loads(meta["quantization"])
    assert quant["int8_layers"] == ["fc1"] and quant["float_layers"] == ["conv1", "conv2"]
    assert quant["calibration_samples"] == 0 and quant["scheme"] == "weights"
    assert json.loads(meta["exporter"])["homing"]
    assert int(meta["size_bytes"]) == exported["int8"]["size_bytes"]
    assert json.loads(meta["parity"])["deg_mean"] == exported["int8"]["parity_deg_mean"]


@pytest.mark.parametrize(("change", "field"), [
    ({"center_x_px": 80.0}, "center"),
    ({"radius_outer_px": 70.0}, "radius_outer"),
    ({"flip": False}, "flip"),
    ({"elevation_max_deg": 40.0}, "elevation_deg"),
])
def test_model_for_another_calibration_is_refused_naming_the_field(exported, change, field
                                                                    ) -> None:
    with pytest.raises(ModelError, match=f"different calibration: {field} is") as err:
        InferenceEngine(exported["fp32"]["path"], LENS.with_changes(**change))
    assert str(exported["fp32"]["path"]) in str(err.value)
    assert "; " not in str(err.value)  # only the field that differs is named


def test_mounting_offset_does_not_invalidate_a_model(exported) -> None:
    InferenceEngine(exported["fp32"]["path"], LENS.with_changes(yaw_offset_deg=12.0))


def _resave(src: str, dst: Path, edit) -> Path:
    model = onnx.load(src)
    edit(model)
    onnx.save(model, dst)
    return dst


def test_files_that_are_not_our_models_are_refused(tmp_path: Path, exported, trained_state
                                                   ) -> None:
    with pytest.raises(ModelError, match="no such model file"):
        InferenceEngine(tmp_path / "missing.onnx")
    (tmp_path / "text.onnx").write_text("not a model\n")
    with pytest.raises(ModelError, match="text.onnx: not a loadable ONNX model"):
        InferenceEngine(tmp_path / "text.onnx")
    (tmp_path / "bare.onnx").write_bytes(encode(bearing_graph(trained_state)))
    with pytest.raises(ModelError, match="not one written by homing-export"):
        InferenceEngine(tmp_path / "bare.onnx")

    def schema_99(m: onnx.ModelProto) -> None:
        next(p for p in m.metadata_props if p.key == "homing.schema_version").value = "99"

    with pytest.raises(ModelError, match="schema version '99' is not supported"):
        InferenceEngine(_resave(exported["fp32"]["path"], tmp_path / "s99.onnx", schema_99))

    def drop_calibration(m: onnx.ModelProto) -> None:
        keep = [p for p in m.metadata_props if p.key != "homing.calibration"]
        del m.metadata_props[:]
        m.metadata_props.extend(keep)

    with pytest.raises(ModelError, match="lacks homing.calibration"):
        InferenceEngine(_resave(exported["fp32"]["path"], tmp_path / "nocal.onnx",
                                drop_calibration))


def test_bad_panoramas_are_refused(exported, dataset) -> None:
    engine = InferenceEngine(exported["fp32"]["path"], LENS)
    view = dataset.view(5)
    cases = [(view[:200], "shape"), (view.astype(np.float32) / 255, "dtype is float32"),
             (view.tolist(), "numpy array"), (np.full_like(view, 17), "blank .* is 17")]
    for bad, message in cases:
        with pytest.raises(InferenceRefused, match=message):
            engine.infer(bad)
    assert isinstance(InferenceRefused("x"), ValueError)  # the controller catches ValueError
    flipped = engine.infer(np.ascontiguousarray(view[:, ::-1]))  # strided input is copied
    assert math.isfinite(flipped.angle_rad)


def test_nan_output_is_refused_not_a_heading(tmp_path: Path, exported, dataset) -> None:
    def nan_bias(m: onnx.ModelProto) -> None:
        for t in m.graph.initializer:
            if t.name == "fc1_b":
                t.CopyFrom(onnx.numpy_helper.from_array(np.array([np.nan, 0.0], np.float32),
                                                        "fc1_b"))

    path = _resave(exported["fp32"]["path"], tmp_path / "nan.onnx", nan_bias)
    with pytest.raises(InferenceRefused, match="not finite"):
        InferenceEngine(path, LENS).infer(dataset.view(0))


# --- multi-gaze looks ------------------------------------------------------------------------


def test_batched_graph_output_equals_per_view_outputs(exported, dataset) -> None:
    # the fp32 graph and the int8 (fc1) form of it, batch of rolled views vs one at a time
    views = gaze_views(dataset.view(7), 9)
    for name in ("fp32", "int8"):
        session = open_session(Path(exported[name]["path"]))
        batched = session.run([OUTPUT_NAME], {INPUT_NAME: views})[0]
        single = np.concatenate([session.run([OUTPUT_NAME], {INPUT_NAME: v[None]})[0]
                                 for v in views])
        assert batched.shape == (9, 2)
        np.testing.assert_allclose(batched, single, rtol=0, atol=1e-6)
        assert np.abs(batched - batched[0]).max() > 1e-3  # the rolls are different views


def test_multi_gaze_k1_is_exactly_the_single_gaze(exported, dataset) -> None:
    engine = InferenceEngine(exported["fp32"]["path"], LENS)
    for i in (3, 40):
        one, multi = engine.infer(dataset.view(i)), engine.infer_gazes(dataset.view(i), 1)
        assert multi.angle_rad == one.angle_rad and multi.confidence == one.confidence
        assert multi.output_xy == one.output_xy
        assert multi.gaze_offsets_deg == (0,) and multi.gaze_angles_rad == (one.angle_rad,)


@pytest.mark.parametrize("kind", ["fp32", "int8"])
def test_multi_gaze_is_the_mean_of_single_looks_rotated_back(exported, dataset, kind) -> None:
    # the graph's shared-convolution path against separate single looks of each roll
    engine = InferenceEngine(exported[kind]["path"], LENS)
    view = dataset.view(11)
    got = engine.infer_gazes(view, 18)
    assert got.gaze_offsets_deg == tuple(range(0, 360, 20))
    # by hand: a separate single look per roll; a roll d clockwise answers relative to a
    # gaze d clockwise of the original, so it is turned back by +d
    xs, ys, angles = [], [], []
    for d in range(0, 360, 20):
        single = engine.infer(roll_gaze(view, d))
        x, y = single.output_xy
        c, s = math.cos(math.radians(d)), math.sin(math.radians(d))
        xs.append(c * x - s * y)
        ys.append(s * x + c * y)
        angles.append(float(wrap_angle(single.angle_rad + math.radians(d))))
    mean = (float(np.mean(xs)), float(np.mean(ys)))
    # float rounding only: the path sums the same products in another order
    assert got.output_xy == pytest.approx(mean, abs=1e-6)
    assert got.confidence == pytest.approx(math.hypot(*mean), abs=1e-6)
    assert got.angle_rad == pytest.approx(math.atan2(mean[1], mean[0]), abs=1e-5)
    assert np.allclose(got.gaze_angles_rad, angles, atol=1e-5)
    # a trained network mostly agrees with itself across rolls: the mean points near most
    # rolls' answers and its length is below the mean of the lengths
    assert got.confidence < float(np.mean(np.hypot(xs, ys)))
    assert np.median([angular_error_deg(a, got.angle_rad) for a in angles]) < 45.0


def test_a_model_without_the_multi_gaze_path_is_refused_for_k_above_1(tmp_path: Path,
                                                                     exported, dataset) -> None:
    def single_path_only(m: onnx.ModelProto) -> None:   # what homing-export wrote before
        keep = [n for n in m.graph.node if not n.name.startswith("g_")
                and n.name != "fc1_gazes"]
        del m.graph.node[:]
        m.graph.node.extend(keep)
        del m.graph.output[1:]
        inputs = [i for i in m.graph.input if i.name == INPUT_NAME]
        del m.graph.input[:]
        m.graph.input.extend(inputs)

    path = _resave(exported["fp32"]["path"], tmp_path / "old.onnx", single_path_only)
    engine = InferenceEngine(path, LENS)
    assert not engine.multi_gaze and InferenceEngine(exported["fp32"]["path"]).multi_gaze
    assert engine.infer_gazes(dataset.view(2), 1).output_xy == engine.infer(
        dataset.view(2)).output_xy
    with pytest.raises(ModelError, match="old.onnx: exported before multi-gaze"):
        engine.infer_gazes(dataset.view(2), 9)


@pytest.mark.parametrize("k", [0, 7, 8, 91, -4, 2.0, True, "9"])
def test_a_bad_gaze_count_is_refused_naming_k(exported, dataset, k) -> None:
    engine = InferenceEngine(exported["fp32"]["path"], LENS)
    with pytest.raises(InferenceRefused, match=f"k={k!r} is not allowed.*divisor of 90"):
        engine.infer_gazes(dataset.view(0), k)
    with pytest.raises(InferenceRefused, match="k="):
        gaze_offsets_deg(k)


def test_allowed_gaze_counts_spread_4_degree_rolls_evenly() -> None:
    assert ALLOWED_GAZES == (1, 2, 3, 5, 6, 9, 10, 15, 18, 30, 45, 90)
    for k in ALLOWED_GAZES:
        offsets = gaze_offsets_deg(k)
        assert len(offsets) == k and offsets[0] == 0
        assert set(np.diff(offsets + (360,))) == {360 // k}
        assert all(d % 4 == 0 for d in offsets)   # 20 columns: 5 conv1 columns
    # the graph's shifts in conv1 columns: a 40 degree roll starts at column 200 = 4 * 50
    assert gaze_shifts((0, 40, 320)).tolist() == [0, 50, 400]


def test_multi_gaze_refuses_bad_views_and_non_finite_outputs(tmp_path: Path, exported,
                                                             dataset) -> None:
    engine = InferenceEngine(exported["fp32"]["path"], LENS)
    with pytest.raises(InferenceRefused, match="blank"):
        engine.infer_gazes(np.full((201, 1800), 9, np.uint8), 5)

    def nan_bias(m: onnx.ModelProto) -> None:
        for t in m.graph.initializer:
            if t.name == "fc1_b":
                t.CopyFrom(onnx.numpy_helper.from_array(np.array([np.nan, 0.0], np.float32),
                                                        "fc1_b"))

    path = _resave(exported["fp32"]["path"], tmp_path / "nan.onnx", nan_bias)
    with pytest.raises(InferenceRefused, match="not all finite"):
        InferenceEngine(path, LENS).infer_gazes(dataset.view(0), 5)


def test_pipeline_looks_with_k_gazes_through_the_engine(exported, dataset) -> None:
    from homing.deploy.pipeline import Pipeline
    from homing.deploy.unwarp import Unwarper

    engine = InferenceEngine(exported["int8"]["path"], LENS)
    view = dataset.view(30)

    class Fixed(Unwarper):       # the pipeline's unwarp stage returns the dataset's view
        def remap(self, window, maps=None):
            return view

    one, nine = Pipeline(LENS, engine), Pipeline(LENS, engine, gazes=9)
    for p in (one, nine):
        p._unwarper = Fixed(LENS)
    frame = np.zeros((LENS.image_height_px, LENS.image_width_px), np.uint8)
    assert one.look(frame, 0.0).output_xy == engine.infer(view).output_xy
    look = nine.look(frame, 0.0)
    expected = engine.infer_gazes(view, 9)
    assert look.output_xy == expected.output_xy and look.confidence == expected.confidence
