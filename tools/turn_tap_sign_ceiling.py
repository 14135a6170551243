"""How well can any policy guess the turn direction of turn_tap's version-1 expert from an augmented view?

Version 1 of the expert turned the handle clockwise when its folded yaw was positive, else counter-clockwise. The
policy trains under a random yaw perturbation (SE(3) augmentation: up to +-45 degrees in 5-degree steps) that turns
the scene and the labels, but not that rule's sign. This samples the layouts' bar yaw (tap yaw U(+-0.5 rad) plus
handle angle U(+-45 deg), as ``envs/tasks/tap.py`` samples them), adds the augmentation, and reports the accuracy of
the Bayes-optimal guess of the sign given the augmented yaw (1-degree bins): the ceiling of any policy's fit on the
turn, release and retreat keyframes. Printed: 0.757 (results/policy_small.md).

    python tools/turn_tap_sign_ceiling.py
"""

import numpy as np


def ceiling(n: int = 2_000_000, max_aug_deg: float = 45.0, step_deg: float = 5.0, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    yaw = np.rad2deg(rng.uniform(-0.5, 0.5, n)) + rng.uniform(-45.0, 45.0, n)
    k = int(max_aug_deg // step_deg)
    seen = yaw + step_deg * rng.integers(-k, k + 1, n)
    bins = np.floor(seen).astype(np.int64)
    bins -= bins.min()
    pos = np.bincount(bins, weights=(yaw > 0).astype(np.float64))
    tot = np.bincount(bins).astype(np.float64)
    return float(np.maximum(pos, tot - pos).sum() / n)


if __name__ == "__main__":
    print(f"best accuracy of the turn's sign given the augmented bar yaw: {ceiling():.3f}")
