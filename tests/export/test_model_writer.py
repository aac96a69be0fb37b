"""deploy.model_writer.write_model, the onboard learner's model file: it runs in onnxruntime and
matches its reference forward, it is homing-export's file (byte for byte with the same
reference and tools), it is written by an interpreter that cannot import torch or onnx, and
it refuses bad weights or a graph that does not reproduce the reference."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import pytest
from export_synth import LENS, numpy_forward, random_state

from homing.deploy.dataset import PanoramaDataset
from homing.deploy.engine import InferenceEngine
from homing.deploy.formats.onnx_proto import ModelProto, decode
from homing.deploy.model_writer import FP32_TOLERANCE, ExportError, synthetic_view, write_model

HERE = Path(__file__).parent
TRAINING = {"source": "homing-onboard learn", "seed": 3}


@pytest.fixture(scope="module")
def small_dataset(dataset: PanoramaDataset) -> PanoramaDataset:
    """Four of the fixture flight's locations (the evaluation at 4 gazes: 16 views)."""
    keep = [0, 5, 10, 15]
    return PanoramaDataset(dataset.panoramas[keep], dataset.positions_ned_m[keep],
                           dataset.yaws_rad[keep], (0.0, 0.0))


def _write(tmp: Path, name: str, state: dict, dataset, **kw) -> dict:
    forward = kw.pop("forward", None) or numpy_forward(state)
    return write_model(state, LENS, tmp / name, dataset=dataset, training=TRAINING,
                       forward=forward,
                       reference_name=kw.pop("reference_name", "numpy float64"),
                       eval_gaze_step_deg=90, **kw)


@pytest.mark.parametrize("int8", [False, True])
def test_the_file_runs_in_onnxruntime_and_matches_the_reference(tmp_path, small_dataset,
                                                                int8) -> None:
    state = random_state(1)
    summary = _write(tmp_path, "m.onnx", state, small_dataset, int8=int8)
    path = tmp_path / "m.onnx"
    assert summary["path"] == str(path) and summary["size_bytes"] == path.stat().st_size
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]  # no .tmp left
    assert summary["parity_views"] == 16 and summary["int8"] is int8
    assert summary["parity_reference"] == ("fp32 onnx" if int8 else "numpy float64")
    assert summary["output_abs_max"] <= FP32_TOLERANCE
    engine = InferenceEngine(path, LENS)
    views = np.stack([small_dataset.view(i) for i in (0, 400, 1000, 1300)])
    ref = numpy_forward(state)(views)
    got = engine.outputs(views)
    assert np.abs(got - ref).max() <= (2e-2 if int8 else FP32_TOLERANCE)
    meta = engine.metadata
    assert json.loads(meta["training"]) == TRAINING
    exporter = json.loads(meta["exporter"])
    assert exporter["torch"] is None and exporter["onnx"] is None and exporter["onnxruntime"]
    quant = json.loads(meta["quantization"])
    assert quant["scheme"] == ("weights" if int8 else None)
    assert quant["int8_layers"] == (["fc1"] if int8 else [])
    onnx.checker.check_model(onnx.load(path), full_check=True)


def test_homing_export_writes_the_same_file(tmp_path, small_dataset) -> None:
    # export_onnx is write_model with torch eager and homing-export's tool versions: the same
    # call through write_model gives the same bytes; without the tools only homing.exporter
    # (and the size it changes) differ
    import torch

    from homing.train.export import export_onnx, torch_forward

    state = random_state(2)
    for int8 in (False, True):
        export_onnx(state, LENS, tmp_path / "export.onnx", dataset=small_dataset,
                    training=TRAINING, int8=int8, eval_gaze_step_deg=90)
        tools = {"torch": torch.__version__, "onnx": onnx.__version__}
        torch_ref = {"forward": torch_forward(state), "reference_name": "torch eager"}
        _write(tmp_path, "same.onnx", state, small_dataset, int8=int8, tools=tools,
               **torch_ref)
        _write(tmp_path, "onboard.onnx", state, small_dataset, int8=int8, **torch_ref)
        exported = (tmp_path / "export.onnx").read_bytes()
        assert (tmp_path / "same.onnx").read_bytes() == exported
        a, b = (decode(ModelProto, (tmp_path / n).read_bytes())
                for n in ("export.onnx", "onboard.onnx"))
        assert replace(a, metadata_props=()) == replace(b, metadata_props=())
        ma, mb = ({p.key: p.value for p in m.metadata_props} for m in (a, b))
        differ = sorted(k for k in ma if ma[k] != mb[k])
        assert differ == ["homing.exporter", "homing.size_bytes"]
        assert json.loads(mb["homing.exporter"]) == {**json.loads(ma["homing.exporter"]),
                                                      "torch": None, "onnx": None}


def test_write_model_runs_where_torch_and_onnx_cannot_be_imported(tmp_path, small_dataset
                                                                   ) -> None:
    np.savez(tmp_path / "flight.npz", panoramas=small_dataset.panoramas,
             positions=small_dataset.positions_ned_m, yaws=small_dataset.yaws_rad)
    code = f"""
import json, sys
sys.modules["torch"] = None   # import torch raises ImportError
sys.modules["onnx"] = None
sys.path.insert(0, {str(HERE)!r})
from pathlib import Path
import numpy as np
from export_synth import LENS, numpy_forward, random_state
from homing.deploy.dataset import PanoramaDataset
from homing.deploy.model_writer import write_model
f = np.load({str(tmp_path / 'flight.npz')!r})
flight = PanoramaDataset(f["panoramas"], f["positions"], f["yaws"], (0.0, 0.0))
state = random_state(4)
out = {{}}
for name, dataset, int8 in (("fp32", None, False), ("int8", flight, True)):
    out[name] = write_model(state, LENS, Path({str(tmp_path)!r}) / f"sub_{{name}}.onnx",
                            dataset=dataset, training={TRAINING!r},
                            forward=numpy_forward(state), reference_name="numpy float64",
                            int8=int8, eval_gaze_step_deg=90)
out["modules"] = sorted(m for m, v in sys.modules.items()
                        if m.split(".")[0] in ("torch", "onnx", "onnxscript") and v is not None)
print(json.dumps(out))
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["modules"] == []
    assert out["fp32"]["parity_views"] == 32 and out["int8"]["parity_views"] == 16
    state = random_state(4)
    for name, dataset, int8 in (("fp32", None, False), ("int8", small_dataset, True)):
        # the same file as this interpreter (torch and onnx loaded) writes
        here = _write(tmp_path, f"here_{name}.onnx", state, dataset, int8=int8)
        assert {**here, "path": None} == {**out[name], "path": None}
        assert (tmp_path / f"sub_{name}.onnx").read_bytes() == \
            (tmp_path / f"here_{name}.onnx").read_bytes()
    views = np.stack([synthetic_view(i) for i in range(3)])
    got = InferenceEngine(tmp_path / "sub_fp32.onnx", LENS).outputs(views)
    assert np.abs(got - numpy_forward(state)(views)).max() <= FP32_TOLERANCE


@pytest.mark.parametrize(("edit", "message"), [
    (lambda s: {k: v for k, v in s.items() if k != "fc1.bias"}, "missing tensor\\(s\\) fc1.bias"),
    (lambda s: {**s, "conv2.weight": s["conv2.weight"][:, :1]},
     r"conv2.weight has shape \(4, 1, 5, 5\), BearingNet's is \(4, 2, 5, 5\)"),
    (lambda s: {**s, "conv1.bias": np.array([0.0, np.nan], np.float32)},
     "conv1.bias holds NaN or inf"),
    (lambda s: {**s, "fc1.weight": "weights"}, "fc1.weight is not an array of numbers"),
])
def test_a_bad_state_is_refused_naming_the_tensor(tmp_path, edit, message) -> None:
    state = random_state(5)
    with pytest.raises(ExportError, match=message):
        _write(tmp_path, "m.onnx", edit(state), None, forward=numpy_forward(state))
    assert not list(tmp_path.iterdir())


def test_a_graph_that_misses_the_reference_is_not_written(tmp_path) -> None:
    state = random_state(6)
    ref = numpy_forward(state)
    with pytest.raises(ExportError, match=r"differs from numpy float64 by 0\.001 \(> 1e-05\); "
                                          r"not writing .*m\.onnx"):
        _write(tmp_path, "m.onnx", state, None, forward=lambda p: ref(p) + 1e-3)
    with pytest.raises(ExportError, match=r"reference forward returned shape \(32,\) for 32 "
                                          r"panoramas; expected \(32, 2\)"):
        _write(tmp_path, "m.onnx", state, None, forward=lambda p: ref(p)[:, 0])
    with pytest.raises(ExportError, match="--int8-layers: conv3; choose from conv1, conv2"):
        _write(tmp_path, "m.onnx", state, None, int8=True, int8_layers=["conv3"])
    assert not list(tmp_path.iterdir())
