"""How closely the numpy trainer (deploy/bearing_np.py) follows the torch patch engine: the runs
of tests/train/test_bearing_np.py over seeds 0-9, fused and non-fused Adam, printing the largest
weight difference and the 99.9 % quantile (what the tests' WEIGHT_ATOL and FEW_ULPS are set from).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tests/train/bearing_np_agreement.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from conftest import random_flight_dataset  # noqa: E402
from test_bearing_np import banks_of, train_both  # noqa: E402


def main() -> None:
    data = random_flight_dataset()
    banks = banks_of(data)
    for steps, batch in ((48, 1), (6, 8)):
        for fused in (True, False):
            worst, q999, moved = [], [], []
            for seed in range(10):
                ours, theirs, _, m = train_both(data, banks, seed, steps, batch, fused)
                d = np.concatenate([np.abs(ours[k] - theirs[k]).ravel() for k in ours])
                worst.append(d.max())
                q999.append(np.quantile(d, 0.999))
                moved.append(m)
            print(f"{steps} steps of batch {batch}, fused={fused}: max |dw| {max(worst):.3g} "
                  f"(median over seeds {np.median(worst):.3g}), 99.9 % quantile "
                  f"{max(q999):.3g}, weights moved >= {min(moved):.3g}")


if __name__ == "__main__":
    main()
