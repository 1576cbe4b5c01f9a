"""catre.checks: the package's shared input checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from catre.checks import (
    ROTATION_ATOL,
    as_finite_array,
    check_points,
    check_pose,
    check_rotations,
    check_vec3,
)
from catre.geometry.rotations import is_rotation, random_rotation


def test_as_finite_array():
    a = as_finite_array(torch.ones(2, 3, dtype=torch.float32), "x")
    assert a.dtype == np.float64 and a.shape == (2, 3)
    assert as_finite_array([[1, 2, 3]], "x").dtype == np.float64
    with pytest.raises(ValueError, match=r"x must hold real numbers .* got dtype <U1"):
        as_finite_array(["a", "b"], "x")
    with pytest.raises(ValueError, match="x must be a numeric array"):
        as_finite_array([[1.0, 2.0], [3.0]], "x")  # ragged
    for bad in (np.ones(3, bool), np.ones(3, complex), np.ones(3, object), torch.ones(3, dtype=torch.bool)):
        with pytest.raises(ValueError, match="x must hold real numbers"):
            as_finite_array(bad, "x")
    assert as_finite_array(torch.ones(3, dtype=torch.bfloat16), "x").dtype == np.float64  # numpy has no bf16
    with pytest.raises(ValueError, match="x contains NaN or inf"):
        as_finite_array([1.0, np.inf], "x")


def test_check_rotations_agrees_with_is_rotation():
    R = random_rotation(6, rng=0)
    bad = R.copy()
    bad[1] *= 1 + 2 * ROTATION_ATOL  # not orthonormal
    bad[4] = -bad[4]  # a reflection
    bad[5, 0, 0] += 0.3 * ROTATION_ATOL  # within the tolerance: still a rotation
    ok = is_rotation(bad, atol=ROTATION_ATOL)
    assert ok.tolist() == [True, False, True, True, False, True]
    check_rotations(R)
    check_rotations(torch.as_tensor(R[0], dtype=torch.float32))
    with pytest.raises(ValueError, match=r"R_in is not a rotation matrix .* batch item\(s\) \[1, 4\]$"):
        check_rotations(bad, "R_in")
    with pytest.raises(ValueError, match=r"batch item\(s\) \[\(0, 1\)\]"):
        check_rotations(bad[None, :2])
    with pytest.raises(ValueError, match="cam_R is not a rotation matrix"):
        check_rotations(-np.eye(3), "cam_R")
    with pytest.raises(ValueError, match="cam_R is not a rotation matrix"):
        check_rotations(np.full((3, 3), np.nan), "cam_R")
    with pytest.raises(ValueError, match=r"Q must have shape \(\.\.\., 3, 3\)"):
        check_rotations(np.eye(2), "Q")


def test_check_pose():
    R, t, s, single = check_pose(np.eye(3), [0, 0, 1], [0.1, 0.2, 0.3])
    assert single and R.shape == (1, 3, 3) and t.shape == (1, 3) and s.shape == (1, 3)
    R, t, s, single = check_pose(random_rotation(2, rng=1), np.zeros((2, 3)), np.ones((2, 3)))
    assert not single and len(R) == 2
    with pytest.raises(ValueError, match="t must have shape"):
        check_pose(np.eye(3), np.zeros(2), np.ones(3))
    with pytest.raises(ValueError, match=r"s must be positive .* \[1\]"):
        check_pose(np.stack([np.eye(3)] * 2), np.zeros((2, 3)), [[1, 1, 1], [1, 0, 1]])
    with pytest.raises(ValueError, match="R is an empty batch"):
        check_pose(np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)))


def test_check_points_and_vec3():
    p = np.zeros((4, 3), np.float32)
    assert check_points(p).dtype == np.float32  # kept, not cast
    assert check_points(np.zeros((0, 3))).shape == (0, 3)
    with pytest.raises(ValueError, match=r"cloud must have shape \(N, 3\)"):
        check_points(np.zeros((4, 2)), "cloud")
    with pytest.raises(ValueError, match="cloud contains NaN"):
        check_points(np.full((1, 3), np.nan), "cloud")
    assert check_vec3([1, 2, 3], "c").dtype == np.float64
    with pytest.raises(ValueError, match=r"c must have shape \(3,\)"):
        check_vec3([1, 2], "c")
    with pytest.raises(ValueError, match="c contains NaN"):
        check_vec3([1, np.nan, 2], "c")


def test_model_points_count_distinct_points() -> None:
    from catre.checks import check_model_points

    corners = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.04, 0.04) for z in (-0.03, 0.03)])
    assert check_model_points(np.repeat(corners, 3, axis=0), 2).shape == (2, 24, 3)  # 8 distinct
    three = np.repeat(corners[:3], 10, axis=0)
    with pytest.raises(ValueError, match=r"^prior: model 1 has 3 distinct point\(s\) \(of 30\); at least 8"):
        check_model_points(np.stack([np.repeat(corners, 4, axis=0)[:30], three]), 2)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_check_device_refuses_cuda_without_cuda_naming_the_argument() -> None:
    from catre.checks import check_device

    assert check_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match=r"^--device='cuda:0' was requested but CUDA is not available"):
        check_device("cuda:0", "--device")
