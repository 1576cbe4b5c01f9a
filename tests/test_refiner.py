"""The public ``catre.Refiner.refine`` API: shapes, resampling, precision, chunking, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import catre
from _refine_helpers import front_views
from catre.geometry.rotations import geodesic_angle, random_rotation


@pytest.fixture(scope="module")
def refiner() -> catre.Refiner:
    torch.manual_seed(0)
    return catre.Refiner(catre.build_model("catre", n_obs=128, n_prior=64), chunk_size=2)


def _batch(B, n=128, seed=0):
    rng = np.random.default_rng(seed)
    t = rng.normal([0, 0, 0.7], 0.05, (B, 3))
    return (
        rng.normal(0, 0.04, (B, n, 3)) + t[:, None],
        rng.random((64, 3)) - 0.5,
        random_rotation(B, rng=rng),
        t,
        rng.uniform(0.05, 0.2, (B, 3)),
    )


def test_single_object_shapes(refiner):
    pts, prior, R, t, s = _batch(1)
    out = refiner.refine(pts[0], prior, R[0], t[0], s[0], iters=3)
    assert out.R.shape == (3, 3) and out.t.shape == (3,) and out.s.shape == (3,)
    assert len(out.history) == 3 and out.history[0][0].shape == (3, 3)
    np.testing.assert_array_equal(out.history[-1][1], out.t)


@pytest.mark.parametrize("B", [1, 5])
def test_batch_shapes_and_chunking_do_not_change_results(refiner, B):
    pts, prior, R, t, s = _batch(B)
    out = refiner.refine(pts, prior, R, t, s)
    assert out.R.shape == (B, 3, 3) and out.t.shape == (B, 3) and out.s.shape == (B, 3)
    assert len(out.history) == 4
    one_by_one = [refiner.refine(pts[i], prior, R[i], t[i], s[i]) for i in range(B)]
    np.testing.assert_allclose(np.stack([o.t for o in one_by_one]), out.t, atol=1e-5)
    np.testing.assert_allclose(np.stack([o.R for o in one_by_one]), out.R, atol=1e-5)


def test_torch_inputs_are_accepted(refiner):
    pts, prior, R, t, s = _batch(2)
    a = refiner.refine(pts, prior, R, t, s)
    b = refiner.refine(*(torch.as_tensor(x) for x in (pts, prior, R, t, s)))
    np.testing.assert_allclose(a.t, b.t, atol=1e-6)


def test_points_used_as_given_when_n_matches(refiner):
    pts, prior, R, t, s = _batch(1)
    ref2 = catre.Refiner(refiner.model, seed=123)
    # N == N_o: order and content are used as given, so the seed cannot matter
    np.testing.assert_array_equal(refiner.refine(pts, prior, R, t, s).t, ref2.refine(pts, prior, R, t, s).t)


@pytest.mark.parametrize("n", [30, 500])
def test_points_resampled_reproducibly_otherwise(refiner, n):
    pts, prior, R, t, s = _batch(1, n=n)
    a = refiner.refine(pts[0], prior, R[0], t[0], s[0])
    b = refiner.refine(pts[0], prior, R[0], t[0], s[0])
    np.testing.assert_array_equal(a.t, b.t)


def test_variable_length_clouds(refiner):
    _, prior, R, t, s = _batch(2)
    rng = np.random.default_rng(1)
    clouds = [rng.normal(0, 0.04, (50, 3)) + t[0], rng.normal(0, 0.04, (900, 3)) + t[1]]
    assert refiner.refine(clouds, prior, R, t, s).t.shape == (2, 3)


def test_bf16_close_to_fp32(refiner):
    pts, prior, R, t, s = _batch(3)
    a = refiner.refine(pts, prior, R, t, s)
    b = catre.Refiner(refiner.model, precision="bf16").refine(pts, prior, R, t, s)
    assert b.t.dtype == np.float32
    assert np.abs(a.t - b.t).max() < 5e-3  # random weights: only a sanity bound


def test_per_object_priors(refiner):
    pts, prior, R, t, s = _batch(2)
    priors = np.stack([prior, prior[::-1]])
    out = refiner.refine(pts, priors, R, t, s)
    assert out.t.shape == (2, 3)


@pytest.mark.parametrize(
    "change,match",
    [
        (dict(points=np.full((128, 3), np.nan)), "points contains NaN"),
        (dict(points=np.zeros((0, 3))), "points"),
        (dict(points=np.zeros((3, 3))), "at least 8"),
        (dict(points=np.zeros((128, 2))), r"points.*shape"),
        (dict(R=np.eye(3) * 2), "R is not a rotation"),
        (dict(R=-np.eye(3)), "R is not a rotation"),
        (dict(R=np.eye(4)), r"R must have shape"),
        (dict(t=np.array([0.0, np.inf, 0.5])), "t contains NaN or inf"),
        (dict(t=np.zeros(2)), "t must have shape"),
        (dict(s=np.array([0.1, 0.0, 0.1])), "s must be positive"),
        (dict(s=np.array([0.1, -0.1, 0.1])), "s must be positive"),
        (dict(prior=np.zeros((64, 2))), "prior must have shape"),
        (dict(prior=np.full((64, 3), np.inf)), "prior contains NaN"),
        (dict(prior=["bottle", "ufo"]), "prior"),
        (dict(iters=0), "iters"),
    ],
)
def test_bad_input_names_the_argument(refiner, change, match):
    pts, prior, R, t, s = _batch(1)
    args = dict(points=pts[0], prior=prior, R=R[0], t=t[0], s=s[0])
    args.update(change)
    with pytest.raises(ValueError, match=match):
        refiner.refine(**args)


def test_batch_size_mismatch(refiner):
    pts, prior, R, t, s = _batch(3)
    with pytest.raises(ValueError, match="points holds 2"):
        refiner.refine(pts[:2], prior, R, t, s)
    with pytest.raises(ValueError, match="t must have shape"):
        refiner.refine(pts, prior, R, t[:2], s)


def test_bad_constructor_options():
    with pytest.raises(ValueError, match="precision"):
        catre.Refiner(precision="fp8")
    with pytest.raises(ValueError, match="chunk_size"):
        catre.Refiner(chunk_size=0)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            catre.Refiner(device="cuda")


def test_compiled_refiner_matches_eager():
    torch.manual_seed(1)
    net = catre.build_model("catre", n_obs=32, n_prior=32)
    pts, prior, R, t, s = _batch(2, n=32)
    eager = catre.Refiner(net).refine(pts, prior[:32], R, t, s, iters=2)
    compiled = catre.Refiner(net, compile=True).refine(pts, prior[:32], R, t, s, iters=2)
    np.testing.assert_allclose(compiled.t, eager.t, atol=1e-4)
    np.testing.assert_allclose(compiled.R, eager.R, atol=1e-4)


def test_bf16_agrees_with_fp32_on_the_shipped_weights() -> None:
    """The bf16 path (``precision="bf16"``, what ``"auto"`` picks where bf16 is native) against
    fp32, the shipped weights, 6 objects, 4 iterations without the gate (the network alone): within
    1 degree and 1 mm (the bf16 copy keeps the first layers, the T-Nets' last layers and the
    TS-Head in fp32; ``catre bench`` measures a median of 0.04 degrees)."""
    pts, cats, R0, t0, s0 = front_views(6)
    fp32 = catre.Refiner.from_pretrained(options="paper")
    bf16 = catre.Refiner(fp32.model, "paper", precision="bf16")
    a, b = fp32.refine(pts, cats, R0, t0, s0), bf16.refine(pts, cats, R0, t0, s0)
    assert np.degrees(geodesic_angle(a.R, b.R)).max() < 1.0
    assert np.abs(a.t - b.t).max() < 1e-3 and np.abs(a.s - b.s).max() < 1e-3
