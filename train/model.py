"""The paper's 11k-parameter CNN: view (1 x 201 x 1800 in [0, 1]) -> relative home vector.

Conv2d(1, 2, 5, stride 4) -> tanh -> Conv2d(2, 4, 5, stride 4) -> tanh -> flatten 4 x 12 x 112
-> Linear(5376, 2) -> tanh. Layer names match the authors' `bearing_net.pth` (conv1, conv2,
fc1) so their state_dict loads as it is (its unused `fc2` is dropped).
"""

from __future__ import annotations

from typing import Final

import torch
from torch import nn

from homing.deploy.bearing_graph import FEATURE_SHAPE
from homing.deploy.conventions import PANO_COLS, PANO_ROWS

INPUT_SHAPE: Final = (1, PANO_ROWS, PANO_COLS)
PARAMETER_COUNT: Final = 11_010


class BearingNet(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(1, 2, kernel_size=5, stride=4)
        self.conv2 = nn.Conv2d(2, 4, kernel_size=5, stride=4)
        self.fc1 = nn.Linear(FEATURE_SHAPE[0] * FEATURE_SHAPE[1] * FEATURE_SHAPE[2], 2)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The second convolution's activations (what Grad-CAM looks at)."""
        return torch.tanh(self.conv2(torch.tanh(self.conv1(x))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.fc1(torch.flatten(self.features(x), 1)))


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
