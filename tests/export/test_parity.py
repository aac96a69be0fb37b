"""int8 parity that holds on every CPU: the engine computes the float arithmetic the file
defines (never onnxruntime's CPU-dependent integer kernels), and the reference set stored in
the model bounds the parity on the machine that runs it (deploy/parity.py)."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import onnx
import pytest
from export_synth import LENS
from onnx import numpy_helper

from homing.deploy.bearing_graph import INPUT_NAME, OUTPUT_NAME, bearing_graph
from homing.deploy.engine import InferenceEngine, open_session
from homing.deploy.formats.onnx_proto import encode
from homing.deploy.parity import (
    REFERENCE_SEEDS,
    ReferenceError,
    cpu_features,
    measure_parity,
    reference_from_metadata,
    reference_panorama,
    reference_panoramas,
)

# sha256 of reference_panorama(0)'s bytes: generated with integers only, so this holds on
# every platform; it changes only if the generator (GENERATOR) changes, which must then bump
# its version string.
REFERENCE_0_SHA256 = "2e8d5ca3f4fb92e745cebde979c8c0eb66de7b1592d848e79056b7264d6d4365"


def test_reference_panoramas_are_textured_exact_and_seeded() -> None:
    a, b = reference_panorama(0), reference_panorama(0)
    assert a.dtype == np.uint8 and a.shape == (201, 1800)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, reference_panorama(1))
    assert a.min() < 40 and a.max() > 215          # the whole range is used
    assert np.abs(np.diff(a.astype(int), axis=1)).mean() > 5   # texture, not a flat field
    assert hashlib.sha256(a.tobytes()).hexdigest() == REFERENCE_0_SHA256
    assert reference_panoramas().shape == (len(REFERENCE_SEEDS), 201, 1800)


def _dequantized_state(path: str, state: dict) -> dict:
    """The trained state with fc1's weights replaced by what the int8 file stores."""
    inits = {t.name: numpy_helper.to_array(t) for t in onnx.load(path).graph.initializer}
    w = inits["fc1_w_int8"].astype(np.float32) * inits["fc1_w_scale"][:, None]
    return {**state, "fc1.weight": w}


def test_int8_model_runs_as_float_arithmetic_on_its_int8_weights(exported, dataset,
                                                                  trained_state) -> None:
    # The engine's result is the float graph of the dequantized weights, whatever the CPU's
    # integer kernels would do: parity is a property of the file, not of the machine.
    path = exported["int8"]["path"]
    engine = InferenceEngine(path, LENS)
    ref = open_session(encode(bearing_graph(_dequantized_state(path, trained_state))))
    views = np.stack([dataset.view(i) for i in range(0, len(dataset), 97)])
    ours = engine.outputs(views)
    assert np.abs(ours - ref.run([OUTPUT_NAME], {INPUT_NAME: views})[0]).max() <= 1e-5


def test_export_records_cpu_and_reference_set(exported) -> None:
    meta = InferenceEngine(exported["int8"]["path"], LENS).metadata
    parity = json.loads(meta["parity"])
    assert parity["cpu"] == cpu_features() and parity["cpu"]["machine"]
    doc = reference_from_metadata(meta, "m")
    assert doc["seeds"] == list(REFERENCE_SEEDS)
    assert doc["export_parity_deg_mean"] == exported["int8"]["parity_deg_mean"]
    assert doc["bound_deg_mean"] == 0.3 and doc["bound_deg_max"] == 2.0


@pytest.mark.parametrize("kind", ["fp32", "int8"])
def test_parity_here_matches_the_export_machine(exported, kind) -> None:
    engine = InferenceEngine(exported[kind]["path"], LENS)
    doc = reference_from_metadata(engine.metadata, "m")
    report = measure_parity(doc, engine.outputs(reference_panoramas()), "m",
                            json.loads(engine.metadata["parity"])["cpu"])
    assert report.ok and report.views == len(REFERENCE_SEEDS)
    assert report.drift_deg_max < 1e-3           # same machine, same arithmetic
    assert report.bound_deg_mean == pytest.approx(exported[kind]["parity_deg_mean"], abs=1e-3)
    assert "within the goal" in report.detail()


def _rotated(xy: list, deg: float) -> list:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [[c * x - s * y, s * x + c * y] for x, y in xy]


def test_a_cpu_that_computes_differently_fails_the_check(exported) -> None:
    engine = InferenceEngine(exported["int8"]["path"], LENS)
    doc = reference_from_metadata(engine.metadata, "m")
    # as if the exporting CPU had answered 3 deg away from what this one answers
    doc = {**doc, "model_xy": _rotated(doc["model_xy"], 3.0)}
    report = measure_parity(doc, engine.outputs(reference_panoramas()), "m")
    assert not report.ok
    assert report.drift_deg_mean == pytest.approx(3.0, abs=1e-3)
    assert "BEYOND the goal" in report.detail()


def test_missing_or_malformed_reference_is_named(exported) -> None:
    meta = dict(InferenceEngine(exported["int8"]["path"], LENS).metadata)
    with pytest.raises(ReferenceError, match="m.onnx: no homing.reference"):
        reference_from_metadata({k: v for k, v in meta.items() if k != "reference"}, "m.onnx")
    with pytest.raises(ReferenceError, match="generator"):
        reference_from_metadata({**meta, "reference": '{"generator": "x"}'}, "m.onnx")
    doc = reference_from_metadata(meta, "m.onnx")
    with pytest.raises(ReferenceError, match="model_xy must be 8 finite"):
        measure_parity({**doc, "model_xy": doc["model_xy"][:3]}, np.zeros((8, 2)), "m.onnx")
