"""Instance-level CATRE (the paper's supplementary): the T-Head network, its loss, the refiner's
model-points API, its training samples, and the BOP-layout synthetic data it is evaluated on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from _refine_helpers import identity_model
from catre import Refiner, build_model
from catre.cli.main import main
from catre.data.dataset import ObjectSampleDataset, collate
from catre.data.formats.bop import load_bop_model, load_models_info, read_bop_frame, read_bop_scene
from catre.data.formats.bop_results import read_bop_results
from catre.data.sim.synth import SynthConfig, generate_dataset, make_scene
from catre.geometry.rotations import perturb_rotation, random_rotation
from catre.geometry.symmetry import y_symmetry_rotations
from catre.model.checkpoint import save_checkpoint, transfer_weights
from catre.model.config import CatreConfig
from catre.train.losses import instance_losses

#: The instance-level network's state-dict names are the category-level ones without the size
#: output of the TS-Head (``ts_head.fc_s``), whose first layer also loses the 3 s_init columns.
SIZE_KEYS = {"ts_head.fc_s.weight", "ts_head.fc_s.bias"}


def _model_points(n: int = 600, seed: int = 0) -> np.ndarray:
    """An asymmetric L-shaped object (metres) whose origin is far from its box centre."""
    rng = np.random.default_rng(seed)
    a = rng.uniform([-0.04, -0.02, -0.01], [0.04, 0.02, 0.01], (n // 2, 3))
    b = rng.uniform([0.02, 0.0, -0.01], [0.04, 0.08, 0.01], (n - n // 2, 3))
    return np.concatenate([a, b]) + np.array([0.2, -0.1, 0.05])


# ----------------------------------------------------------------------------- the network
def test_instance_network_has_no_size_parameters() -> None:
    cat, inst = build_model("catre_256").state_dict(), build_model("catre_instance_256").state_dict()
    assert not any("fc_s" in k for k in inst)
    assert set(inst) == set(cat) - SIZE_KEYS
    assert inst["ts_head.linears.0.weight"].shape[1] == cat["ts_head.linears.0.weight"].shape[1] - 3
    assert inst["rot_head.rot_head_x.conv_p.weight"].shape[1] == 256 + 128
    net = build_model("catre_instance_256_box")
    assert net.config.n_prior == 8 and net.config.instance_prior == "box"


def test_instance_config_is_checked() -> None:
    with pytest.raises(ValueError, match="no size input"):
        CatreConfig(level="instance")
    with pytest.raises(ValueError, match="8 points"):
        CatreConfig(level="instance", ts_init_size=False, instance_prior="box", n_prior=128)
    with pytest.raises(ValueError, match="level"):
        CatreConfig(level="scene")


def test_instance_forward_keeps_the_size_and_ignores_its_scale() -> None:
    torch.manual_seed(0)
    net = build_model("catre_instance_256").eval()
    obs, prior = torch.randn(2, 256, 3) * 0.05, torch.randn(2, 128, 3) * 0.05
    R = torch.from_numpy(random_rotation(2, rng=np.random.default_rng(0))).float()
    t = torch.tensor([[0.0, 0.0, 0.6], [0.1, 0.0, 0.8]])
    s = torch.tensor([[0.1, 0.2, 0.3], [0.2, 0.2, 0.2]])
    from catre.model.catre import Pose

    with torch.no_grad():
        p1 = net.iterate(obs, prior, Pose(R, t, s), iters=2)
        p2 = net.iterate(obs, prior, Pose(R, t, 2 * s), iters=2)  # the prior is not scaled by s
    torch.testing.assert_close(p1[-1].s, s)
    torch.testing.assert_close(p1[-1].R, p2[-1].R)
    torch.testing.assert_close(p1[-1].t, p2[-1].t)


def test_transfer_weights_from_the_category_network() -> None:
    src, dst = build_model("catre_256"), build_model("catre_instance_256")
    notes = transfer_weights(src, dst)
    a, b = src.state_dict(), dst.state_dict()
    torch.testing.assert_close(b["pcl_net.conv1.weight"], a["pcl_net.conv1.weight"])
    torch.testing.assert_close(b["ts_head.linears.0.weight"], a["ts_head.linears.0.weight"][:, :-3])
    w_src, w_dst = a["rot_head.rot_head_x.conv_p.weight"], b["rot_head.rot_head_x.conv_p.weight"]
    torch.testing.assert_close(w_dst[:, :256], w_src[:, :256])
    torch.testing.assert_close(w_dst[:, 256:], 2 * w_src[:, 256:384])  # half the prior points, same total
    assert any("ts_head.fc_s.weight: not used here" in n for n in notes)


# ----------------------------------------------------------------------------- the loss
def _sym(K: int, sym: bool) -> tuple[torch.Tensor, torch.Tensor]:
    R = torch.from_numpy(y_symmetry_rotations(K)).float() if sym else torch.eye(3).expand(K, 3, 3)
    return R[None], torch.zeros(1, K, 3)


def test_instance_loss_is_zero_at_the_ground_truth() -> None:
    R = torch.from_numpy(random_rotation(1, rng=np.random.default_rng(1))).float()
    t = torch.tensor([[0.1, -0.05, 0.7]])
    pts = torch.from_numpy(_model_points(128)).float()[None]
    for sym in (False, True):
        terms = instance_losses(R, t, R, t, pts, *_sym(8, sym))
        assert set(terms) == {"loss_pm", "loss_rot", "loss_t"}
        assert all(float(v) < 1e-6 for v in terms.values())
    wrong = instance_losses(R, t + 0.01, R, t, pts, *_sym(8, False))
    assert float(wrong["loss_t"]) == pytest.approx(0.03, rel=1e-4)
    assert float(wrong["loss_pm"]) == pytest.approx(0.03, rel=1e-4)


def test_instance_loss_is_invariant_to_the_model_symmetry() -> None:
    """A cylinder's pose turned about its axis by a symmetry costs nothing; a plain object's does."""
    rng = np.random.default_rng(2)
    ang = rng.uniform(0, 2 * np.pi, 256)
    cyl = np.stack([0.03 * np.cos(ang), rng.uniform(-0.05, 0.05, 256), 0.03 * np.sin(ang)], 1)
    pts = torch.from_numpy(cyl).float()[None]
    R = torch.from_numpy(random_rotation(1, rng=rng)).float()
    t = torch.tensor([[0.0, 0.0, 0.6]])
    K = 8
    turned = R @ torch.from_numpy(y_symmetry_rotations(K)[3]).float()
    sym = instance_losses(turned, t, R, t, pts, *_sym(K, True))
    plain = instance_losses(turned, t, R, t, pts, *_sym(K, False))
    assert all(float(v) < 1e-5 for v in sym.values())
    assert float(plain["loss_rot"]) > 0.1
    # an offset symmetry axis (box centre off the axis): sym_t = R_k c - c moves the candidates
    c = torch.tensor([0.01, 0.0, 0.0])
    sym_R, _ = _sym(K, True)
    sym_t = (sym_R @ c - c).reshape(1, K, 3)
    R_k = sym_R[0, 3]
    t_turned = t + (R @ (R_k @ c - c)).reshape(1, 3)
    off = instance_losses(R @ R_k, t_turned, R, t, pts - c, sym_R, sym_t)
    assert all(float(v) < 1e-5 for v in off.values())


# ----------------------------------------------------------------------------- the refiner
def test_refine_with_zero_deltas_returns_the_init_for_any_model_origin() -> None:
    ref = Refiner(identity_model("catre_instance_256"))
    model = _model_points()
    rng = np.random.default_rng(3)
    R = random_rotation(1, rng=rng)[0]
    t = np.array([0.05, 0.02, 0.7])
    pts = model[:300] @ R.T + t
    out = ref.refine(pts, model, R, t)
    np.testing.assert_allclose(out.R, R, atol=1e-6)
    np.testing.assert_allclose(out.t, t, atol=1e-6)
    np.testing.assert_allclose(out.s, np.ptp(model, axis=0), atol=1e-6)  # the model's box
    assert len(out.history) == 4 and 0.9 < out.fit <= 1.0


def test_refine_does_not_depend_on_the_model_origin() -> None:
    torch.manual_seed(1)
    ref = Refiner(build_model("catre_instance_256").eval())
    model = _model_points()
    rng = np.random.default_rng(4)
    R = random_rotation(1, rng=rng)[0]
    t = np.array([0.0, 0.05, 0.6])
    pts = model[:400] @ R.T + t
    R0 = perturb_rotation(R, np.deg2rad(8), rng)
    a = ref.refine(pts, model, R0, t + 0.01)
    shift = np.array([0.3, -0.2, 0.1])  # the same object, its origin elsewhere
    b = ref.refine(pts, model + shift, R0, t + 0.01 - R0 @ shift)
    np.testing.assert_allclose(b.R, a.R, atol=1e-5)
    np.testing.assert_allclose(b.t + b.R @ shift, a.t, atol=1e-5)
    batch = ref.refine(np.stack([pts, pts]), model, np.stack([R0, R0]), np.stack([t, t]) + 0.01)
    np.testing.assert_allclose(batch.t[0], a.t, atol=1e-5)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"s": [0.1, 0.1, 0.1]}, "s: .*instance-level refiner, which has no size input"),
        ({"prior": "mug"}, "prior: .*instance-level refiner; give the object's model points"),
        ({"prior": ["mug"]}, "prior: .*instance-level refiner"),
        ({"prior": np.zeros((100, 3))}, "prior: model 0 has 1 distinct point"),
        ({"prior": np.full((100, 3), np.nan)}, "prior"),
        ({"prior": np.ones((4, 3))}, "at least 8"),
        ({"prior": np.ones((100, 2))}, r"prior \(model points\) must have shape \(M, 3\)"),
        ({"prior": _model_points() * 1000}, "give them in metres"),
        ({"prior": np.random.default_rng(0).uniform(-4, 4, (100, 3))}, "not metres"),  # 8 m sides
        ({"prior": _model_points() * [1, 1, 0]}, "sides .* between 0.001 and 5 m"),
    ],
)
def test_refine_refuses_what_does_not_fit_an_instance_model(kwargs: dict, match: str) -> None:
    ref = Refiner(identity_model("catre_instance_256"))
    pts = _model_points()[:200] + np.array([0, 0, 0.6])
    args = {"points": pts, "prior": _model_points(), "R": np.eye(3), "t": [0, 0, 0.6], **kwargs}
    with pytest.raises(ValueError, match=match):
        ref.refine(**args)


def test_category_refiner_needs_a_size() -> None:
    ref = Refiner(identity_model("catre_256"))
    with pytest.raises(ValueError, match="category-level refiner and needs the initial box size"):
        pts = np.random.default_rng(0).normal(size=(300, 3)) * 0.05 + np.array([0, 0, 0.6])
        ref.refine(pts, "mug", np.eye(3), [0, 0, 0.6])


def test_icp_instance_level_recovers_a_small_offset() -> None:
    from catre.baselines import IcpRefiner

    model = _model_points(2000)
    rng = np.random.default_rng(5)
    R = random_rotation(1, rng=rng)[0]
    t = np.array([0.02, 0.0, 0.6])
    icp = IcpRefiner("plane", instance=True, n_obs=512)
    out = icp.refine(model @ R.T + t, model, R, t + np.array([0.004, -0.003, 0.002]))
    assert np.linalg.norm(out.t - t) < 0.002
    with pytest.raises(ValueError, match="no size input"):
        icp.refine(model @ R.T + t, model, R, t, [0.1, 0.1, 0.1])


# ----------------------------------------------------------------------------- training samples
def test_dataset_instance_items(tmp_path: Path) -> None:
    from catre.data.dataset import NocsFrames
    from catre.data.formats.nocs import read_instance_models

    generate_dataset(tmp_path, 2, seed=3, config=SynthConfig(min_objects=3, max_objects=3), progress=False)
    models = read_instance_models(tmp_path)
    ds = ObjectSampleDataset(NocsFrames(tmp_path), n_obs=64, n_prior=32, prior="instance", seed=0,
                             init_noise=True, instance_models=models)  # fmt: skip
    batch = collate([ds[i] for i in range(len(ds))])
    B = len(ds)
    assert batch["prior"].shape == (B, 32, 3) and batch["model_points"].shape == (B, 128, 3)
    assert batch["sym_R"].shape == (B, 72, 3, 3) and batch["sym_t"].shape == (B, 72, 3)
    torch.testing.assert_close(batch["size_init"], batch["size"])  # the size is the model's, exact
    # the prior is the model centred on its box, in metres: its box is the object's size
    ext = batch["model_points"].amax(1) - batch["model_points"].amin(1)
    assert torch.all(ext <= batch["size"] + 1e-5) and torch.all(ext > 0.5 * batch["size"])
    # the observed points lie on the model posed at the gt (within depth noise)
    obs_local = torch.einsum("bji,bnj->bni", batch["R"], batch["points"] - batch["t"][:, None])
    d = torch.cdist(obs_local, batch["model_points"]).amin(-1)
    assert float(d.median()) < 0.02
    with pytest.raises(ValueError, match="needs instance_models"):
        ObjectSampleDataset(NocsFrames(tmp_path), prior="instance")


def test_instance_training_runs_from_a_category_checkpoint(tmp_path: Path) -> None:
    import yaml

    from catre.model.checkpoint import load_checkpoint
    from catre.train.config import load_config
    from catre.train.trainer import Trainer

    data = tmp_path / "data"
    generate_dataset(data, 2, seed=1, config=SynthConfig(min_objects=2, max_objects=3), progress=False)
    init = tmp_path / "category.pt"
    save_checkpoint(init, build_model("catre", n_obs=32, n_prior=32))
    cfg = {
        "model": {"name": "catre_instance_box", "overrides": {"n_obs": 32}, "init": str(init)},
        "data": {"train": {"root": str(data)}, "prior": "instance", "workers": 0},
        "optim": {"batch_size": 2, "max_steps": 2, "warmup_iters": 1, "iters_warmup_epochs": 0},
        "log": {"out_dir": str(tmp_path / "run"), "tensorboard": False},
    }
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    res = Trainer(load_config(str(tmp_path / "c.yaml"))).run()
    assert res.steps == 2 and res.final
    net, _ = load_checkpoint(res.checkpoint)
    assert net.config.instance and net.config.n_prior == 8
    with pytest.raises(ValueError, match="does not fit model"):
        cfg["data"]["prior"] = "bundled"
        (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
        Trainer(load_config(str(tmp_path / "c.yaml"))).run()


# ----------------------------------------------------------------------------- BOP synthetic data
@pytest.fixture(scope="module")
def bop_synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bop_synth")
    cfg = SynthConfig(frames_per_scene=2, min_objects=2, max_objects=3, layout="bop")
    generate_dataset(out, 2, seed=4, config=cfg, progress=False)
    return out


def test_bop_synth_reads_back_with_identical_poses(bop_synth: Path) -> None:
    cfg = SynthConfig(frames_per_scene=2, min_objects=2, max_objects=3, layout="bop")
    infos = load_models_info(bop_synth / "models" / "models_info.json")
    for k in (1, 2):
        scene = make_scene(4, k, cfg)
        sc = read_bop_scene(bop_synth / "test" / f"{k:06d}")
        gt = json.loads((sc.scene_dir / "scene_gt.json").read_text())
        assert sorted(gt) == ["0", "1"]
        for im in (0, 1):
            from catre.data.sim.synth import render_frame

            lab = render_frame(scene, im, 4, cfg).label
            f = read_bop_frame(sc, im, infos)
            assert len(f.objects) == len(lab["instance_ids"])
            for o, R, t, inst in zip(f.objects, lab["rotations"], lab["translations"], lab["instance_ids"],
                                     strict=True):  # fmt: skip
                assert o.class_id == 10 * k + inst
                np.testing.assert_allclose(o.R, R, atol=1e-6)
                np.testing.assert_allclose(o.extra["t_m2c"], t, atol=1e-6)
                assert 0 < o.extra["visib_fract"] <= 1
    for oid, info in infos.items():  # the PLY and its models_info agree (mm -> m)
        v = load_bop_model(bop_synth / "models" / f"obj_{oid:06d}.ply")
        np.testing.assert_allclose(v.max(0) - v.min(0), info.size, atol=1e-6)


def test_bop_synth_detector_masks_differ_from_the_exact_ones(bop_synth: Path) -> None:
    from PIL import Image

    d = bop_synth / "test" / "000001"
    exact = [np.asarray(Image.open(p)) > 0 for p in sorted((d / "mask_visib").glob("*.png"))]
    det = [np.asarray(Image.open(p)) > 0 for p in sorted((d / "mask_det").glob("*.png"))]
    assert len(exact) == len(det) > 0
    assert any((e != m).any() for e, m in zip(exact, det, strict=True))


def test_perturb_refine_and_eval_bop_instance_level(bop_synth: Path, tmp_path: Path) -> None:
    split, models = bop_synth / "test", bop_synth / "models"
    init = tmp_path / "init.csv"
    assert main(["perturb", "--format", "bop", "--data", str(split), "--models", str(models),
                 "--profile", "posecnn", "--out", str(init), "--no-progress"]) == 0  # fmt: skip
    again = tmp_path / "again.csv"
    main(["perturb", "--format", "bop", "--data", str(split), "--models", str(models), "--profile", "posecnn",
          "--out", str(again), "--no-progress"])  # fmt: skip
    assert init.read_text() == again.read_text()  # deterministic per seed
    assert (
        main(
            [
                "perturb",
                "--format",
                "bop",
                "--data",
                str(split),
                "--models",
                str(models),
                "--profile",
                "posecnn",
                "--out",
                str(again),
                "--no-progress",
            ]
        )
        == 1
    )  # exists: refused
    ckpt = tmp_path / "identity.pt"
    save_checkpoint(ckpt, identity_model("catre_instance_256"))
    out = tmp_path / "refined"
    args = ["refine", "--format", "bop", "--data", str(split), "--models", str(models), "--init", str(init)]
    assert main([*args, "--out", str(out), "--ckpt", str(ckpt), "--masks", "mask_det", "--no-progress",
                 "--no-icp-finish"]) == 0  # fmt: skip
    a, b = read_bop_results(init), read_bop_results(out / "results.csv")
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):  # zero deltas: the init comes back through both frames
        np.testing.assert_allclose(y.R, x.R, atol=1e-5)
        np.testing.assert_allclose(y.t, x.t, atol=1e-2)  # mm
    info = json.loads((out / "refine_info.json").read_text())
    assert info["masks"] == "mask_det" and info["counts"]["objects_refined"] == len(a)
    # the ground truth written as a CSV scores 100 %, the init less
    from catre.pipeline import evaluate_add

    gt_rep = evaluate_add(_gt_csv(split, tmp_path / "gt.csv"), split, models, progress=False)
    assert gt_rep.summary["add_01d"] == 100.0 and gt_rep.summary["median_mm"] < 1e-6
    init_rep = evaluate_add(init, split, models, progress=False)
    assert init_rep.summary["add_01d"] < 100.0 and init_rep.summary["n_missing"] == 0
    ids = sorted(init_rep.per_object)
    assert init_rep.summary_of(ids) == pytest.approx(init_rep.summary)
    assert init_rep.summary_of(ids[:1]) == pytest.approx(init_rep.per_object[ids[0]])
    with pytest.raises(ValueError, match="obj_ids"):
        init_rep.summary_of([max(ids) + 1])
    assert main(["eval", "bop", str(init), "--data", str(split), "--models", str(models), "--add", "--no-ar",
                 "--json", str(tmp_path / "add.json"), "--no-progress"]) == 0  # fmt: skip
    got = json.loads((tmp_path / "add.json").read_text())["add"]
    assert got["add_01d"] == pytest.approx(init_rep.summary["add_01d"])


def _gt_csv(split: Path, path: Path) -> Path:
    from catre.data.formats.bop import list_bop_frames, read_bop_gt
    from catre.data.formats.bop_results import BopEstimate, write_bop_results

    ests = []
    for sd, im in list_bop_frames(split):
        for g in read_bop_gt(read_bop_scene(sd), im):
            ests.append(BopEstimate(int(sd.name), im, g.obj_id, 1.0, g.R, g.t))
    return write_bop_results(path, ests)


def test_refine_bop_refuses_a_category_prior_with_an_instance_model(
    bop_synth: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    split, models = bop_synth / "test", bop_synth / "models"
    init = _gt_csv(split, tmp_path / "gt.csv")
    ckpt = tmp_path / "identity.pt"
    save_checkpoint(ckpt, identity_model("catre_instance_256"))
    args = ["refine", "--format", "bop", "--data", str(split), "--models", str(models), "--init", str(init)]
    code = main([*args, "--out", str(tmp_path / "o"), "--ckpt", str(ckpt), "--prior", "category",
                 "--category", "11=mug", "--no-progress"])  # fmt: skip
    assert code == 1
    assert "instance-level refiner; use 'instance' or 'box'" in capsys.readouterr().err


def test_instance_fast_paths_bf16_and_export(tmp_path: Path) -> None:
    """The category network's fast paths serve the instance network unchanged."""
    from catre.model.export import RefineStep, example_inputs, export_step, load_exported

    torch.manual_seed(2)
    net = build_model("catre_instance_256").eval()
    model = _model_points()
    rng = np.random.default_rng(6)
    R = random_rotation(1, rng=rng)[0]
    t = np.array([0.0, 0.0, 0.7])
    pts = model[:400] @ R.T + t
    a = Refiner(net).refine(pts, model, R, t + 0.01, iters=1)
    b = Refiner(net, precision="bf16").refine(pts, model, R, t + 0.01, iters=1)
    np.testing.assert_allclose(b.t, a.t, atol=2e-3)  # random weights: bf16 rounding only
    np.testing.assert_allclose(b.R, a.R, atol=2e-2)
    path = export_step(net, tmp_path / "inst.pt2", batch=2)
    x = example_inputs(net, 3)
    with torch.no_grad():
        for got, want in zip(load_exported(path)(*x), RefineStep(net)(*x), strict=True):
            torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-6)


def test_nocs_pipelines_refuse_an_instance_refiner(tmp_path: Path) -> None:
    from catre.pipeline import refine_dataset, track_sequences

    ref = Refiner(identity_model("catre_instance_256"))
    with pytest.raises(ValueError, match="instance-level refiner: it needs each object's CAD model"):
        refine_dataset(tmp_path, tmp_path, tmp_path / "out", ref)
    with pytest.raises(ValueError, match="instance-level refiner; tracking needs a category-level one"):
        track_sequences(tmp_path, tmp_path / "out", ref)


def test_icp_point_scale_has_no_instance_level() -> None:
    from catre.baselines import IcpRefiner

    with pytest.raises(ValueError, match="point-scale"):
        IcpRefiner("point-scale", instance=True)


def test_shipped_instance_model_refines_unseen_objects(bop_synth: Path, tmp_path: Path) -> None:
    """The default of ``catre refine --format bop``: the shipped catre_instance, checksum-verified."""
    from catre.pipeline import evaluate_add

    split, models = bop_synth / "test", bop_synth / "models"
    init = tmp_path / "init.csv"
    main(["perturb", "--format", "bop", "--data", str(split), "--models", str(models), "--profile", "posecnn",
          "--out", str(init), "--no-progress"])  # fmt: skip
    out = tmp_path / "shipped"
    args = ["refine", "--format", "bop", "--data", str(split), "--models", str(models), "--init", str(init)]
    assert main([*args, "--out", str(out), "--no-progress"]) == 0
    info = json.loads((out / "refine_info.json").read_text())
    assert info["counts"]["objects_refined"] == info["counts"]["init_rows"]
    before = evaluate_add(init, split, models, progress=False).summary
    after = evaluate_add(out / "results.csv", split, models, progress=False).summary
    assert after["add_01d"] > before["add_01d"]  # 12 objects: 8 -> 10 within 0.1 d when written
    assert after["auc"] > before["auc"]
