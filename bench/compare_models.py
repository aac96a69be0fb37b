"""Mean angular error of model files on the same samples: every (location, whole-degree gaze
roll) of a learning flight's PanoramaDataset (the nest excluded, as in training), run through
the onboard engine (onnxruntime, the file as homing-onboard uses it). docs/train.md's table of
`homing-onboard record --learn` against `homing-onboard learn` on the same flight.

    python bench/compare_models.py FLIGHT MODEL.onnx [MODEL.onnx ...]

Prints one JSON object: per model the mean, median and p90 error in degrees, and each model's
mean over the first one's.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from homing.deploy import conventions as cv
from homing.deploy.dataset import GAZES_PER_LOCATION, PanoramaDataset
from homing.deploy.engine import InferenceEngine
from homing.deploy.formats.learning_flight import read_flight
from homing.deploy.learning import angular_errors_deg
from homing.deploy.lens import LensModel


def errors_deg(model: Path, dataset: PanoramaDataset, lens: LensModel) -> np.ndarray:
    engine = InferenceEngine(model, lens)
    out = np.empty((len(dataset), 2), np.float32)
    for loc in range(dataset.num_locations):  # one location's 360 views at a time (130 MB)
        views = np.stack([cv.roll_gaze(dataset.panoramas[loc], k)
                          for k in range(GAZES_PER_LOCATION)])
        out[loc * GAZES_PER_LOCATION:(loc + 1) * GAZES_PER_LOCATION] = engine.outputs(views)
    return angular_errors_deg(out, dataset)


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    flight = read_flight(Path(argv[0]))
    dataset = PanoramaDataset.from_flight(flight)
    result: dict[str, object] = {"flight": argv[0], "locations": dataset.num_locations,
                                 "samples": len(dataset), "models": {}}
    first = None
    for name in argv[1:]:
        e = errors_deg(Path(name), dataset, flight.meta.lens)
        first = float(e.mean()) if first is None else first
        result["models"][name] = {  # type: ignore[index]
            "error_deg_mean": round(float(e.mean()), 3),
            "error_deg_median": round(float(np.median(e)), 3),
            "error_deg_p90": round(float(np.percentile(e, 90)), 3),
            "ratio_to_first": round(float(e.mean()) / first, 3)}
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
