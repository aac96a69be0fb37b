"""Per-inference latency of the onboard engine (fp32 and int8) against torch eager, and the
whole onboard frame path, one thread.

    .venv/bin/python bench/run.py infer

Setup: a BearingNet briefly trained (TRAIN_SAMPLES samples, fast preset) on views of a rendered
3 x 3 grid in the forest world with the 1080 px SITL lens, exported in-process by train.export
(fp32, and int8 in its default scheme: fc1 weights only); `InferenceEngine(...,
threads=1)`; torch eager with torch.set_num_threads(1) on the same panorama, in the same run.

Figures (median and p99 over REPEAT calls, ms):
  infer_fp32_ms            InferenceEngine.infer, fp32 model (baseline: torch eager, uint8 ->
                           float / 255 -> BearingNet); timed interleaved with:
  infer_fp32_ungated_ms    the same weights in the graph before issue 14's gate: the gaze
                           path's nodes outside an If, run on an empty batch by every single
                           look (baseline: infer_fp32_ms, so the ratio is the gate's saving)
  infer_fp32_gated_cpu_ms, infer_fp32_ungated_cpu_ms: that pair again in thread CPU time
                           (time.thread_time, interleaved)
  infer_int8_ms            the same, int8 model (baseline: torch eager)
  infer_fp32_traced_ms     onnxruntime on torch.onnx.export's graph of the same network, with
                           the engine's session options (baseline: torch eager): the
                           formulation of deploy/bearing_graph.py against the traced one
  onboard_frame_ms         BGR 1080 x 1080 -> gray -> unwarp -> (normalise + infer, in the
                           graph) -> angle and bearing: deploy.pipeline.Pipeline.look
  onboard_frame_gray_ms, onboard_frame_unwarp_ms, onboard_frame_infer_ms: its stages
  infer_fp32_cpu_ms, infer_int8_cpu_ms, onboard_frame_cpu_ms: the same calls in process CPU
                           time (baseline: torch eager's), for a machine shared with other jobs
  infer_sgemm_gflops       one-core SGEMM rate (numpy 512 x 512 float32 matmul in a child
                           process with OPENBLAS/OMP/MKL_NUM_THREADS=1), GFLOP/s
  infer_flop_limit_ms      the network's multiply-adds (NETWORK_MACS, 2 FLOP each) at that
                           rate: the compute limit of one inference. Its baseline is
                           infer_fp32_ms, so the printed ratio is how far ours is from it
  infer_k1_ms, infer_k9_ms InferenceEngine.infer_gazes(pano, K), fp32 model: K = 1 is the
                           single path, K = 9 the graph's shared-convolution path (baseline
                           of k9: torch eager on the batch of 9 rolls)
  infer_k9_rolled_ms       the same 9 rolls as a batch of 9 rolled views through the single
                           path (what the shared convolutions save; baseline torch eager)
  infer_gaze_extra_ms      (t(K=9) - t(K=1)) / 8 over interleaved pairs of calls (baseline:
                           torch eager of one view)
The frame path uses the int8 model (what `make demo` ships).
"""

from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _timing import figure, interleaved_ms, time_ms

from homing.deploy.bearing_graph import bearing_graph
from homing.deploy.conventions import PANO_COLS, PANO_ROWS
from homing.deploy.dataset import PanoramaDataset
from homing.deploy.engine import InferenceEngine, gaze_views, open_session
from homing.deploy.pipeline import Pipeline
from homing.sitl.patterns import grid_offsets
from homing.sitl.render import CameraPose, Renderer, default_lens
from homing.sitl.world import build_world
from homing.train.export import export_onnx
from homing.train.model import FEATURE_SHAPE, INPUT_SHAPE, BearingNet
from homing.train.onnx_graph import to_onnx
from homing.train.training import PRESETS, TrainConfig, train

REPEAT = 2000
FRAME_REPEAT = 500
TRAIN_SAMPLES = 3200  # 200 steps of the fast preset
GAZES = 9
GAZE_REPEAT = 300
SGEMM_N = 512
SGEMM_REPEAT = 40


def _conv_out(size: int, kernel: int = 5, stride: int = 4) -> int:
    return (size - kernel) // stride + 1


def network_macs() -> int:
    """BearingNet's multiply-adds per view: conv1 (2 x 50 x 449 outputs x 25 taps), conv2
    (4 x 12 x 112 x 50), fc1 (2 x 5376)."""
    rows1, cols1 = _conv_out(INPUT_SHAPE[1]), _conv_out(INPUT_SHAPE[2])
    conv1 = 2 * rows1 * cols1 * 25
    conv2 = int(np.prod(FEATURE_SHAPE)) * 2 * 25
    assert (_conv_out(rows1), _conv_out(cols1)) == FEATURE_SHAPE[1:]
    return conv1 + conv2 + 2 * int(np.prod(FEATURE_SHAPE))


NETWORK_MACS = network_macs()
_SGEMM_CHILD = f"""
import json, time, numpy as np
a = np.random.default_rng(0).standard_normal(({SGEMM_N}, {SGEMM_N})).astype(np.float32)
b = a.copy()
for _ in range(5):
    a @ b
out = []
for _ in range({SGEMM_REPEAT}):
    t0 = time.perf_counter(); a @ b; out.append(time.perf_counter() - t0)
print(json.dumps(out))
"""


def sgemm_seconds() -> list[float]:
    """Times of one 512^3 float32 matmul on one core (a child process, so that the BLAS
    thread count is fixed before numpy loads it)."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    done = subprocess.run([sys.executable, "-c", _SGEMM_CHILD], env=env, check=True,
                          capture_output=True, text=True, timeout=300)
    return json.loads(done.stdout.strip().splitlines()[-1])


def gaze_pairs(engine: InferenceEngine, pano: np.ndarray, k: int) -> tuple[list, list]:
    """Interleaved wall times (ms) of infer_gazes at K = 1 and K = k."""
    for _ in range(10):
        engine.infer_gazes(pano, 1)
        engine.infer_gazes(pano, k)
    one, many = [], []
    for _ in range(GAZE_REPEAT):
        t0 = time.perf_counter()
        engine.infer_gazes(pano, 1)
        t1 = time.perf_counter()
        engine.infer_gazes(pano, k)
        one.append((t1 - t0) * 1e3)
        many.append((time.perf_counter() - t1) * 1e3)
    return one, many


def _ungated(gated: Path, state: dict[str, np.ndarray]) -> Path:
    """The exported fp32 model's file with the graph before the gate (flat bearing_graph)."""
    import onnx

    flat = to_onnx(bearing_graph(state))
    flat.metadata_props.extend(onnx.load(gated).metadata_props)
    out = gated.with_name("ungated.onnx")
    onnx.save(flat, out)
    return out


def cpu_ms(fn, repeat: int) -> list[float]:
    """Process CPU time of `fn()` in ms (immune to other processes preempting this one)."""
    return time_ms(fn, repeat, warmup=20, clock=time.process_time)


def _dataset(renderer: Renderer, nest_enu: tuple[float, float]) -> PanoramaDataset:
    offsets = grid_offsets(2.0, 1.0)  # (north, east), 3 x 3
    panos, yaws = [], []
    for i, (dn, de) in enumerate(offsets):
        yaws.append(math.radians(40.0 * i))
        panos.append(renderer.panorama(CameraPose(nest_enu[0] + de, nest_enu[1] + dn, yaws[-1])))
    return PanoramaDataset(np.stack(panos), offsets, np.array(yaws), (0.0, 0.0))


def _train(dataset: PanoramaDataset) -> dict[str, np.ndarray]:
    config = TrainConfig(preset=PRESETS["fast"], max_samples=TRAIN_SAMPLES)
    net = train(dataset, config).model
    return {k: v.detach().numpy() for k, v in net.state_dict().items()}


def _traced(state: dict[str, np.ndarray]) -> bytes:
    net = BearingNet()
    net.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
    buffer = io.BytesIO()
    torch.onnx.export(net.eval(), (torch.zeros(1, 1, PANO_ROWS, PANO_COLS),), buffer, dynamo=True,
                      opset_version=18, input_names=["x"], verbose=False)
    return buffer.getvalue()


def run() -> dict[str, dict]:
    torch.set_num_threads(1)
    world = build_world("forest", seed=1)
    lens = default_lens(1080)
    renderer = Renderer(world, lens)
    dataset = _dataset(renderer, world.nest_enu_m)
    state = _train(dataset)
    pano = dataset.view(123)
    net = BearingNet()
    net.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
    net.eval()

    def torch_eager() -> None:
        with torch.no_grad():
            net(torch.from_numpy(pano).float().div(255.0)[None, None])

    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for name, int8 in (("fp32", False), ("int8", True)):
            paths[name] = Path(tmp) / f"{name}.onnx"
            export_onnx(state, lens, paths[name], dataset=dataset, training={"source": "bench"},
                        int8=int8, calib_samples=64, eval_gaze_step_deg=60)
        torch_ms = time_ms(torch_eager, REPEAT // 4, warmup=20)
        base = float(np.median(torch_ms))
        paths["ungated"] = _ungated(paths["fp32"], state)
        engines = {name: InferenceEngine(path, lens, threads=1) for name, path in paths.items()}
        times = interleaved_ms({name: (lambda e=e: e.infer(pano)) for name, e in engines.items()},
                            REPEAT, warmup=100)
        for name in ("fp32", "int8"):
            results[f"infer_{name}_ms"] = figure(times[name], "ms", base)
        results["infer_fp32_ungated_ms"] = figure(times["ungated"], "ms",
                                                  results["infer_fp32_ms"]["median"])
        pair = {name: (lambda e=engines[name]: e.infer(pano)) for name in ("fp32", "ungated")}
        cpu_pair = interleaved_ms(pair, REPEAT, warmup=100, clock=time.thread_time)
        results["infer_fp32_gated_cpu_ms"] = figure(cpu_pair["fp32"])
        results["infer_fp32_ungated_cpu_ms"] = figure(cpu_pair["ungated"], "ms",
                                                      results["infer_fp32_gated_cpu_ms"]["median"])
        del paths["ungated"]
        session = open_session(_traced(state))
        name = session.get_inputs()[0].name

        def traced() -> None:  # from the same uint8 panorama, as a user of that graph would
            session.run(None, {name: (pano.astype(np.float32) / 255.0)[None, None]})

        results["infer_fp32_traced_ms"] = figure(time_ms(traced, REPEAT, warmup=100), "ms",
                                                 base)
        # CPU time of the same calls: what a dedicated core would see when the benchmark
        # machine is shared (all of these run on the calling thread)
        cpu_base = float(np.median(cpu_ms(torch_eager, REPEAT // 4)))
        for name_, path in paths.items():
            engine = InferenceEngine(path, lens, threads=1)
            results[f"infer_{name_}_cpu_ms"] = figure(
                cpu_ms(lambda e=engine: e.infer(pano), REPEAT), "ms", cpu_base)

        # multi-gaze looks, and the compute limit from a same-run one-core SGEMM
        engine = InferenceEngine(paths["fp32"], lens, threads=1)
        rolls = torch.from_numpy(gaze_views(pano, GAZES)).float().div(255.0)[:, None]

        def torch_rolls() -> None:
            with torch.no_grad():
                net(rolls)

        torch_k_ms = float(np.median(time_ms(torch_rolls, GAZE_REPEAT // 3, warmup=5)))
        one, many = gaze_pairs(engine, pano, GAZES)
        results["infer_k1_ms"] = figure(one, "ms", base)
        results[f"infer_k{GAZES}_ms"] = figure(many, "ms", torch_k_ms)
        results["infer_gaze_extra_ms"] = figure(
            [(m - o) / (GAZES - 1) for o, m in zip(one, many, strict=True)], "ms", base)
        rolled = gaze_views(pano, GAZES)
        results[f"infer_k{GAZES}_rolled_ms"] = figure(
            time_ms(lambda: engine.outputs(rolled), GAZE_REPEAT // 3, warmup=5), "ms",
            torch_k_ms)
        sgemm = np.asarray(sgemm_seconds())
        results["infer_sgemm_gflops"] = figure(2 * SGEMM_N ** 3 / sgemm / 1e9, "GFLOP/s")
        results["infer_flop_limit_ms"] = figure(2 * NETWORK_MACS / (2 * SGEMM_N ** 3 / sgemm)
                                                * 1e3, "ms", results["infer_fp32_ms"]["median"])

        engine = InferenceEngine(paths["int8"], lens, threads=1)
        pipeline = Pipeline(lens, engine)
        frame = renderer.raw(CameraPose(world.nest_enu_m[0] + 1.0, world.nest_enu_m[1], 0.3))
        stages: dict[str, list[float]] = {"gray": [], "unwarp": [], "infer": []}

        def look() -> None:
            timings = pipeline.look(frame, 0.3).timings_ms
            for key in stages:
                stages[key].append(timings[key])

        total = time_ms(look, FRAME_REPEAT, warmup=20)
        results["onboard_frame_ms"] = figure(total, "ms")
        results["onboard_frame_cpu_ms"] = figure(cpu_ms(look, FRAME_REPEAT), "ms")
        for key, values in stages.items():
            results[f"onboard_frame_{key}_ms"] = figure(values[-FRAME_REPEAT:], "ms")
    return results
