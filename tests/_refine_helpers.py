"""Shared by the refine / tracker tests: networks whose refinement leaves every pose unchanged
(:func:`identity_model`) or turns it by a fixed angle (:func:`turning_model`); objects seen from
the front (:func:`front_views`)."""

from __future__ import annotations

import math

import numpy as np
import torch

from catre import CATRE, build_model
from catre.data.priors import bundled_prior
from catre.geometry.rotations import axis_angle_to_matrix


def identity_model(config: str = "catre_256") -> CATRE:
    """A CATRE network that predicts R_delta = I, t_delta = 0, s_delta = 0 for any input.

    Each rotation branch outputs a constant (its ``neck`` bias, averaged by ``conv_p``): e_x for
    branch x and e_y for branch y, i.e. the 6D identity; the TS-Head's output layers are zero.
    """
    model = build_model(config).eval()
    n = model.config.n_obs + model.config.n_prior
    with torch.no_grad():
        for branch, axis in (("rot_head_x", 0), ("rot_head_y", 1)):
            b = getattr(model.rot_head, branch)
            b.neck[0].weight.zero_()
            b.neck[0].bias.zero_()
            b.neck[0].bias[axis] = 1.0
            b.conv_p.weight.fill_(1.0 / n)
            b.conv_p.bias.zero_()
        for fc in (model.ts_head.fc_t, model.ts_head.fc_s):
            if fc is None:  # the instance-level T-Head has no size output
                continue
            fc.weight.zero_()
            fc.bias.zero_()
    return model


def turning_model(deg: float, config: str = "catre_256") -> CATRE:
    """A network that turns every estimate by ``deg`` about the camera's y axis, whatever it sees
    (a refiner that does not stop at the truth, exaggerated)."""
    model = identity_model(config)
    a = math.radians(deg)
    with torch.no_grad():
        model.rot_head.rot_head_x.neck[0].bias.copy_(torch.tensor([math.cos(a), 0.0, -math.sin(a)]))
    return model


def front_views(n: int = 12, seed: int = 0):
    """``n`` objects seen from the front (400 noisy points each), inits from 0 to 20 degrees and
    0 to 1 cm off: some converge within the iterations, some do not."""
    rng = np.random.default_rng(seed)
    names = ("mug", "bowl", "can", "bottle", "laptop", "camera")
    cats = [names[i % len(names)] for i in range(n)]
    pts, R0, t0, s0 = [], [], [], []
    for b, cat in enumerate(cats):
        prior = bundled_prior(cat)
        s = np.array([0.12, 0.1, 0.11]) * rng.uniform(0.8, 1.2, 3)
        t = np.array([0.05, -0.02, 0.8])
        visible = prior[prior[:, 2] < 0.1]
        pts.append(visible[rng.choice(len(visible), 400)] * s + t + rng.normal(scale=0.002, size=(400, 3)))
        f = b / (n - 1)
        R0.append(axis_angle_to_matrix(rng.normal(size=3), math.radians(20 * f)))
        t0.append(t + rng.normal(scale=0.01 * f, size=3))
        s0.append(s * (1 + 0.1 * f))
    return pts, cats, np.array(R0), np.array(t0), np.array(s0)
