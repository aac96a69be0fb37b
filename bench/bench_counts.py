"""Operation and memory-traffic counts of the onboard frame path, and the Raspberry Pi 4
latency they imply (docs/fieldkit.md, "Raspberry Pi 4 estimate"). Counted, not timed: every
figure is derived from the shapes the code uses, so a change of lens, unwarp or graph moves it.

    .venv/bin/python bench/run.py counts

Stages (one 1080 x 1080 BGR frame, bench_unwarp's lens, one gaze):
  gray     to_gray: BGR -> gray over the window the remap reads (Unwarper.window_gray, what
           the pipeline converts since issue 14: 847 x 847 of the 1080 x 1080 frame here;
           3 multiply-adds per pixel)
  unwarp   cv2.remap, INTER_LINEAR on the CV_16SC2 maps: 4 taps per panorama pixel; the
           traffic is the maps, the panorama and the 64-byte source lines the taps touch
  unwarp_bgr_direct  the alternative the issue names: remap the colour frame straight into a
           gray panorama (4 taps x 3 channels + 3 weights per pixel, no gray stage)
  conv1, conv2, fc1  the deployable graph (deploy/bearing_graph.bearing_graph) as onnxruntime
           runs it: every node's real shapes from one run with all intermediates exposed;
           Gemm/Conv multiply-adds, and bytes read + written per node (activations and
           weights; Reshapes are views and move nothing; nodes that only shape constants are
           folded at load and not counted); a node belongs to the stage of the last compute
           node before it. The `_nominal` figures are the network's own multiply-adds
           (BearingNet's layers on their output shapes), what a direct convolution would do.
  frame    gray + unwarp + conv1 + conv2 + fc1

Figures (unit: M multiply-adds "Mmac", megabytes "MB", million gathered taps "Mtap"):
  count_<stage>_mmac, count_<stage>_mb, count_unwarp_mtap, count_<layer>_nominal_mmac,
  count_<layer>_weights_kb
  pi4_<stage>_ms   the Pi 4 estimate at 1.5 GHz, one core: the largest of compute
                   (mmac / (peak x fraction)), memory (mb / bandwidth) and gathers
                   (taps / (loads per cycle x clock)); pi4_frame_1800mhz_ms at 1.8 GHz
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

import numpy as np
import onnx
import torch
from _timing import figure
from bench_unwarp import LENS
from onnx import helper

from homing.deploy.bearing_graph import CONV1_NODE, CONV2_NODE, FC1_NODE, INPUT_NAME, bearing_graph
from homing.deploy.engine import open_session
from homing.deploy.unwarp import Unwarper
from homing.train.model import INPUT_SHAPE, BearingNet
from homing.train.onnx_graph import to_onnx

LAYERS: Final = (CONV1_NODE, CONV2_NODE, FC1_NODE)
CACHE_LINE_B: Final = 64
_VIEW_OPS: Final = frozenset({"Reshape", "Flatten", "Squeeze", "Unsqueeze", "Identity"})


@dataclass(frozen=True)
class Core:
    """One core's figures for the estimate (sources in docs/fieldkit.md)."""

    clock_hz: float
    fp32_mac_per_cycle: float   # NEON fp32 FMA lanes per cycle (4: one 128-bit FMLA/cycle)
    int16_mac_per_cycle: float  # NEON 16-bit integer multiply-add lanes per cycle
    loads_per_cycle: float      # scalar gathers: one load pipeline
    fraction: float             # realistic fraction of the peak for these small kernels
    bandwidth_b_per_s: float    # one core streaming from LPDDR4 (STREAM, one thread)


# Raspberry Pi 4 (BCM2711, Cortex-A72): 4 fp32 FMA/cycle (8 FLOP/cycle: vfpbench measured
# 15.9 GFLOPS on a 2.0 GHz A72; WikiChip: one 128-bit FMA unit on A57-class cores), 8 int16
# lanes (ASIMD integer multiply only on the F0 pipeline, ARM's A72 optimization guide), one
# load pipeline (same guide), 5.5 GB/s one-thread STREAM copy on a Pi 4.
PI4: Final = Core(clock_hz=1.5e9, fp32_mac_per_cycle=4.0, int16_mac_per_cycle=8.0,
                  loads_per_cycle=1.0, fraction=0.3, bandwidth_b_per_s=5.5e9)


@dataclass(frozen=True)
class Count:
    mac: float                # multiply-adds
    bytes: float              # read + written
    taps: float = 0.0         # gathered (data-dependent) loads
    integer: bool = False     # uint8/int16 arithmetic (gray, remap) instead of fp32
    weights_bytes: float = 0.0

    def __add__(self, other: Count) -> Count:
        return Count(self.mac + other.mac, self.bytes + other.bytes, self.taps + other.taps,
                     self.integer and other.integer, self.weights_bytes + other.weights_bytes)


def gray_count(height: int, width: int) -> Count:
    pixels = height * width
    return Count(mac=3.0 * pixels, bytes=3.0 * pixels + pixels, integer=True)


def _source_lines(x0: np.ndarray, y0: np.ndarray, bytes_per_px: int) -> int:
    """Distinct 64-byte lines of a row-major source that the 2 x 2 bilinear taps touch."""
    lines = set()
    for dy in (0, 1):
        for dx in (0, 1):
            key = (y0 + dy).astype(np.int64) * 1_000_000 + ((x0 + dx) * bytes_per_px
                                                           ) // CACHE_LINE_B
            lines.update(np.unique(key).tolist())
    return len(lines)


def unwarp_counts(unwarp: Unwarper) -> tuple[Count, Count]:
    """(gray remap, BGR-direct remap) counts from the Unwarper's own fixed-point maps."""
    level = unwarp.maps()   # the maps remap reads
    map1, map2 = level.map1, level.map2
    rows, cols = unwarp.output_shape
    pixels = rows * cols
    x0, y0 = map1[..., 0].ravel(), map1[..., 1].ravel()
    maps_b = map1.nbytes + map2.nbytes
    gray = Count(mac=4.0 * pixels, taps=4.0 * pixels, integer=True,
                 bytes=maps_b + pixels + _source_lines(x0, y0, 1) * CACHE_LINE_B)
    # one load per tap for BGR too: a tap's 3 bytes are adjacent (one 32-bit load)
    bgr = Count(mac=(4.0 * 3 + 3) * pixels, taps=4.0 * pixels, integer=True,
                bytes=maps_b + pixels + _source_lines(x0, y0, 3) * CACHE_LINE_B)
    return gray, bgr


def _random_state() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {k: v.detach().numpy() + 0.01 * rng.standard_normal(v.shape).astype(np.float32)
            for k, v in BearingNet().state_dict().items()}


def graph_counts(model: onnx.ModelProto) -> dict[str, Count]:
    """Per layer stage, the graph's multiply-adds and bytes, from one onnxruntime run that
    exposes every intermediate tensor (their real shapes and dtypes)."""
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    for node in probe.graph.node:
        probe.graph.output.extend(helper.ValueInfoProto(name=o) for o in node.output)
    session = open_session(probe.SerializeToString())
    names = [o.name for o in session.get_outputs()]
    pano = np.random.default_rng(1).integers(0, 256, (1, *INPUT_SHAPE[1:]), dtype=np.uint8)
    values: dict[str, np.ndarray] = dict(zip(names, session.run(names, {INPUT_NAME: pano}),
                                             strict=True))
    values[INPUT_NAME] = pano
    weights = {i.name: onnx.numpy_helper.to_array(i) for i in model.graph.initializer}
    live = {INPUT_NAME}  # tensors that depend on the panorama (the rest is folded at load)
    counts = {layer: Count(0.0, 0.0) for layer in LAYERS}
    stage = LAYERS[0]
    for node in model.graph.node:
        if not any(i in live for i in node.input):
            continue
        live.update(node.output)
        if node.name in LAYERS:
            stage = node.name
        out = values[node.output[0]]
        mac = 0.0
        if node.op_type in ("Gemm", "MatMul", "MatMulInteger"):
            a, b = (values.get(i, weights.get(i)) for i in node.input[:2])
            k = a.shape[0] if any(x.name == "transA" and x.i for x in node.attribute) \
                else a.shape[-1]
            mac = float(out.size * k)
        elif node.op_type in ("Conv", "ConvInteger"):
            w = weights[node.input[1]]
            mac = float(out.size * np.prod(w.shape[1:]))
        moved = 0.0
        if node.op_type not in _VIEW_OPS:
            moved = sum(values[i].nbytes for i in node.input if i in values) + sum(
                values[o].nbytes for o in node.output)
        # weights and biases; int64 initializers are shapes and indices, not data
        w_bytes = float(sum(weights[i].nbytes for i in node.input if i in weights
                            and weights[i].dtype != np.int64))
        counts[stage] = counts[stage] + Count(mac, moved + w_bytes, weights_bytes=w_bytes)
    return counts


def nominal_macs() -> dict[str, float]:
    """BearingNet's own multiply-adds per layer, from its output shapes (forward hooks)."""
    net, shapes = BearingNet().eval(), {}
    hooks = [getattr(net, name).register_forward_hook(
        lambda m, i, o, name=name: shapes.__setitem__(name, tuple(o.shape[1:])))
        for name in LAYERS]
    with torch.no_grad():
        net(torch.zeros(1, *INPUT_SHAPE))
    for h in hooks:
        h.remove()
    out = {}
    for name in LAYERS:
        layer = getattr(net, name)
        per_output = layer.weight[0].numel()  # in_channels x kh x kw, or in_features
        out[name] = float(np.prod(shapes[name]) * per_output)
    return out


def pi4_ms(count: Count, core: Core = PI4) -> float:
    per_cycle = core.int16_mac_per_cycle if count.integer else core.fp32_mac_per_cycle
    compute_s = count.mac / (per_cycle * core.clock_hz * core.fraction)
    memory_s = count.bytes / core.bandwidth_b_per_s
    gather_s = count.taps / (core.loads_per_cycle * core.clock_hz)
    return 1e3 * max(compute_s, memory_s, gather_s)


def stage_counts() -> dict[str, Count]:
    unwarp = Unwarper(LENS)
    remap, remap_bgr = unwarp_counts(unwarp)
    rows, cols = unwarp.window_gray(np.empty((LENS.image_height_px, LENS.image_width_px),
                                             np.uint8)).shape
    stages = {"gray": gray_count(rows, cols),
              "unwarp": remap, "unwarp_bgr_direct": remap_bgr}
    stages.update(graph_counts(to_onnx(bearing_graph(_random_state()))))
    return stages


def _one(value: float, unit: str) -> dict:
    return figure([value], unit)


def run() -> dict[str, dict]:
    stages = stage_counts()
    frame_stages = ("gray", "unwarp", *LAYERS)
    results: dict[str, dict] = {}
    for name, c in stages.items():
        results[f"count_{name}_mmac"] = _one(c.mac / 1e6, "Mmac")
        results[f"count_{name}_mb"] = _one(c.bytes / 1e6, "MB")
        results[f"pi4_{name}_ms"] = _one(pi4_ms(c), "ms")
    results["count_unwarp_mtap"] = _one(stages["unwarp"].taps / 1e6, "Mtap")
    for name, mac in nominal_macs().items():
        results[f"count_{name}_nominal_mmac"] = _one(mac / 1e6, "Mmac")
        results[f"count_{name}_weights_kb"] = _one(stages[name].weights_bytes / 1e3, "kB")
    frame = sum((stages[s] for s in frame_stages[1:]), stages[frame_stages[0]])
    results["count_frame_mmac"] = _one(frame.mac / 1e6, "Mmac")
    results["count_frame_mb"] = _one(frame.bytes / 1e6, "MB")
    # the frame's estimate is the sum of its stages' (each bound by its own resource)
    per_stage = {s: pi4_ms(stages[s]) for s in frame_stages}
    results["pi4_frame_ms"] = _one(sum(per_stage.values()), "ms")
    fast = Core(**{**PI4.__dict__, "clock_hz": 1.8e9})
    results["pi4_frame_1800mhz_ms"] = _one(sum(pi4_ms(stages[s], fast) for s in frame_stages),
                                           "ms")
    return results


def table(results: Mapping[str, dict]) -> str:
    """The docs' table: per stage Mmac, MB and the Pi 4 estimate."""
    lines = ["| stage | Mmac | MB | Pi 4 est. (ms, 1.5 GHz) |", "|---|---|---|---|"]
    for s in ("gray", "unwarp", "unwarp_bgr_direct", *LAYERS, "frame"):
        lines.append(f"| {s} | {results[f'count_{s}_mmac']['median']:.3f} | "
                     f"{results[f'count_{s}_mb']['median']:.3f} | "
                     f"{results[f'pi4_{s}_ms']['median']:.3f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(run()))
