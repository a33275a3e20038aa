"""Running mean/std normaliser with clipping, as in openai/baselines HER."""

from __future__ import annotations

from typing import Any

import numpy as np


class Normalizer:
    """Tracks sums of x and x**2 over everything seen; normalises to clip((x - mean) / std, -clip, clip).

    std is floored at `eps` so a constant feature does not blow up.
    """

    def __init__(self, dim: int, clip: float = 5.0, eps: float = 1e-2) -> None:
        self.dim, self.clip, self.eps = dim, clip, eps
        self.sum = np.zeros(dim, np.float64)
        self.sumsq = np.zeros(dim, np.float64)
        self.count = 0
        self.mean = np.zeros(dim, np.float32)
        self.std = np.ones(dim, np.float32)

    def update(self, x: np.ndarray) -> None:
        """Add samples. x: (..., dim)."""
        x = np.asarray(x, np.float64).reshape(-1, self.dim)
        self.sum += x.sum(0)
        self.sumsq += np.square(x).sum(0)
        self.count += x.shape[0]
        mean = self.sum / self.count
        var = np.maximum(self.eps**2, self.sumsq / self.count - np.square(mean))
        self.mean = mean.astype(np.float32)
        self.std = np.sqrt(var).astype(np.float32)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Normalise. x: (..., dim) -> (..., dim) float32."""
        return np.clip((x - self.mean) / self.std, -self.clip, self.clip).astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        return {"sum": self.sum.copy(), "sumsq": self.sumsq.copy(), "count": self.count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.sum, self.sumsq, self.count = np.array(state["sum"]), np.array(state["sumsq"]), int(state["count"])
        if self.count:
            self.update(np.zeros((0, self.dim)))
