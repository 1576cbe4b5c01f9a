"""Shared by the refine / tracker tests: a network whose refinement leaves every pose unchanged."""

from __future__ import annotations

import torch

from catre import CATRE, build_model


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
