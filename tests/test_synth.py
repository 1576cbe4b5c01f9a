"""Synthetic scenes: exact rendering, NOCS-layout files, ground truth, procedural shapes, priors."""

from __future__ import annotations

import json
import pickle
from dataclasses import replace
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from catre.data.camera import CAMERA25, REAL275, Intrinsics
from catre.data.depth import backproject
from catre.data.formats.nocs import list_frames
from catre.data.sim.render import apply_depth_noise, render_scene
from catre.data.sim.shapes import (
    REAL275_SIZE_STATS,
    load_point_models,
    load_user_model,
    make_shape,
    point_model_to_shape,
    real_instance_shapes,
    size_statistics,
)
from catre.data.sim.synth import SynthConfig, generate_dataset, make_scene, render_frame
from catre.geometry.symmetry import CATEGORIES

SMALL = Intrinsics(300.0, 310.0, 79.3, 61.7, width=160, height=120)


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


# ----------------------------------------------------------------------------- (a) exact render


def test_render_box_fronto_parallel_is_exact() -> None:
    ext, t = np.array([0.1, 0.08, 0.06]), np.array([0.013, -0.021, 0.5])
    res = render_scene([(trimesh.creation.box(ext), _pose(np.eye(3), t))], SMALL)
    # analytic: only the face z = t_z - ext_z / 2 is visible (the camera lies within the box's
    # x and y ranges); a pixel ray (u, v) hits it where x = (u - cx) z / fx is inside the face
    z = t[2] - ext[2] / 2
    u, v = np.arange(SMALL.width), np.arange(SMALL.height)
    x, y = (u - SMALL.cx) * z / SMALL.fx, (v - SMALL.cy) * z / SMALL.fy
    # no face edge may pass within 1e-3 px of a pixel, or "exact" would be ill-posed
    for c, f, lo, hi in (
        (SMALL.cx, SMALL.fx, t[0] - ext[0] / 2, t[0] + ext[0] / 2),
        (SMALL.cy, SMALL.fy, t[1] - ext[1] / 2, t[1] + ext[1] / 2),
    ):
        edges = np.array([lo, hi]) * f / z + c
        assert np.abs(edges - np.round(edges)).min() > 1e-3
    inside_u = np.abs(x - t[0]) < ext[0] / 2
    inside_v = np.abs(y - t[1]) < ext[1] / 2
    expect = inside_v[:, None] & inside_u[None, :]
    assert expect.sum() > 500
    np.testing.assert_array_equal(res.instance >= 0, expect)
    np.testing.assert_allclose(res.depth[expect], z, atol=1e-6)
    assert np.all(res.depth[~expect] == 0)
    # incidence: cos = 1 / |d| for the ray d = (x / z, y / z, 1) on a fronto-parallel face
    dx, dy = np.meshgrid(x / z, y / z)
    cos = 1 / np.sqrt(1 + dx**2 + dy**2)
    np.testing.assert_allclose(res.incidence[expect], np.arccos(cos[expect]), atol=1e-5)
    # back-projection with the depth module's (integer pixel) convention lands on the face
    pts = backproject(res.depth, SMALL.K, expect)
    np.testing.assert_allclose(pts[:, 2], z, atol=1e-6)
    assert np.all(np.abs(pts[:, 0] - t[0]) <= ext[0] / 2 + 1e-6)


def _slab(d: np.ndarray, R: np.ndarray, t: np.ndarray, half: np.ndarray, grow: float) -> np.ndarray:
    """Analytic ray/box entry parameter (inf = miss) for rays ``s * d`` from the origin."""
    o, dl = R.T @ -t, d @ R  # ray in the box frame
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - grow - o) / dl, (half + grow - o) / dl
    near = np.nanmax(np.minimum(t1, t2), axis=1)
    far = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((near <= far) & (near > 0), near, np.inf)


def test_render_rotated_box_matches_slab_intersection() -> None:
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [25, -40, 10], degrees=True).as_matrix()
    t, ext = np.array([0.02, 0.01, 0.45]), np.array([0.12, 0.07, 0.09])
    res = render_scene([(trimesh.creation.box(ext), _pose(R, t))], SMALL)
    vv, uu = np.meshgrid(np.arange(SMALL.height), np.arange(SMALL.width), indexing="ij")
    d = np.stack([(uu - SMALL.cx) / SMALL.fx, (vv - SMALL.cy) / SMALL.fy, np.ones_like(uu, float)], -1)
    d = d.reshape(-1, 3)
    inner = _slab(d, R, t, ext / 2, -1e-6).reshape(vv.shape)
    outer = _slab(d, R, t, ext / 2, 1e-6).reshape(vv.shape)
    sure = np.isfinite(inner) == np.isfinite(outer)  # not within 1e-6 m of a silhouette edge
    assert sure.mean() > 0.99
    np.testing.assert_array_equal((res.instance >= 0)[sure], np.isfinite(inner)[sure])
    hit = sure & np.isfinite(inner)
    exact = _slab(d, R, t, ext / 2, 0.0).reshape(vv.shape)
    np.testing.assert_allclose(res.depth[hit], exact[hit], atol=1e-6)  # d has z = 1


def test_depth_noise_drops_grazing_and_grows_with_distance() -> None:
    rng = np.random.default_rng(0)
    depth = np.full((200, 200), 0.5, np.float32)
    depth[:, 100:] = 1.5
    inc = np.zeros_like(depth)
    inc[:20] = np.deg2rad(85)
    out = apply_depth_noise(depth, inc, rng)
    assert out.dtype == np.float32 and np.all(out[:20] == 0)
    near, far = out[30:, 5:95], out[30:, 105:195]
    assert np.std(near[near > 0]) < np.std(far[far > 0])
    assert (out[30:, 99:101] == 0).mean() > 0.3  # discontinuity pixels are often lost


# ----------------------------------------------------------------------------- (b) data set


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SynthConfig]:
    cfg = SynthConfig(frames_per_scene=2, min_objects=4, max_objects=5)
    out = tmp_path_factory.mktemp("synth")
    rep = generate_dataset(out, 1, seed=3, config=cfg, workers=1, progress=False)
    assert rep.frames == 2
    return out, cfg


def test_dataset_files_and_dtypes(dataset: tuple[Path, SynthConfig]) -> None:
    out, _ = dataset
    assert (out / "intrinsics.json").is_file() and (out / "obj_models.pkl").is_file()
    for f in range(2):
        stem = out / "scene_1" / f"{f:04d}"
        with Image.open(f"{stem}_color.png") as im:
            assert im.mode == "RGB" and im.size == (640, 480)
        with Image.open(f"{stem}_depth.png") as im:
            assert im.mode in ("I;16", "I") and np.asarray(im).max() > 0
        mask = np.asarray(Image.open(f"{stem}_mask.png"))
        assert mask.dtype == np.uint8 and mask.ndim == 2 and (mask == 255).any()
        with Image.open(f"{stem}_coord.png") as im:
            assert im.mode == "RGB"
        meta = [ln.split() for ln in Path(f"{stem}_meta.txt").read_text().splitlines()]
        assert all(len(m) == 3 and 1 <= int(m[1]) <= 6 for m in meta)
        with open(f"{stem}_label.pkl", "rb") as fh:
            lab = pickle.load(fh)
        n = len(lab["instance_ids"])
        assert n >= 1
        for key, shape in (
            ("bboxes", (n, 4)),
            ("rotations", (n, 3, 3)),
            ("translations", (n, 3)),
            ("size", (n, 3)),
        ):
            assert np.asarray(lab[key]).shape == shape, key
        assert np.asarray(lab["scales"]).shape == (n,)
        assert set(lab["instance_ids"]) <= set(np.unique(mask).tolist())
        assert len(lab["handle_visibility"]) == len(lab["model_list"]) == n


def test_dataset_is_deterministic_across_workers(dataset: tuple[Path, SynthConfig], tmp_path: Path) -> None:
    out, cfg = dataset
    generate_dataset(tmp_path, 1, seed=3, config=cfg, workers=2, progress=False)
    for f in range(2):
        for kind in ("depth.png", "mask.png", "coord.png", "color.png"):
            a = (out / "scene_1" / f"{f:04d}_{kind}").read_bytes()
            assert a == (tmp_path / "scene_1" / f"{f:04d}_{kind}").read_bytes(), kind
    for name in ("scene_1/0000_label.pkl", "scene_1/0001_meta.txt", "obj_models.pkl", "abs_scales.pkl"):
        assert (out / name).read_bytes() == (tmp_path / name).read_bytes(), name


def test_an_interrupted_generation_resumes_to_the_same_files(
    dataset: tuple[Path, SynthConfig], tmp_path: Path
) -> None:
    out, cfg = dataset
    generate_dataset(tmp_path, 1, seed=3, config=cfg, progress=False)
    # a run killed while writing frame 1: its meta file (written last) and the marker are missing,
    # a temporary file is left behind
    (tmp_path / "scene_1" / "0001_meta.txt").unlink()
    (tmp_path / "scene_1" / "0001_depth.png").write_bytes(b"half")
    (tmp_path / "scene_1" / ".0001_color.png.tmp").write_bytes(b"half")
    (tmp_path / "synth_info.json").unlink()
    assert list_frames(tmp_path) == ["scene_1/0000"]  # the half frame is not listed
    generate_dataset(tmp_path, 1, seed=3, config=cfg, progress=False)
    for name in (
        "scene_1/0001_depth.png",
        "scene_1/0001_meta.txt",
        "scene_1/0000_label.pkl",
        "obj_models.pkl",
    ):
        assert (out / name).read_bytes() == (tmp_path / name).read_bytes(), name
    assert (tmp_path / "synth_info.json").is_file()
    with pytest.raises(ValueError, match="another synthetic data set"):
        generate_dataset(tmp_path, 1, seed=4, config=cfg, progress=False)


def test_a_finished_data_set_is_never_rewritten_by_another_run(
    dataset: tuple[Path, SynthConfig], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Another scene count over a finished folder is refused (its synth_info would describe scenes
    it does not hold); the same run again keeps every file and says it was complete."""
    _, cfg = dataset
    generate_dataset(tmp_path, 1, seed=3, config=cfg, progress=False)
    before = {p: p.read_bytes() for p in sorted(tmp_path.rglob("*")) if p.is_file()}
    with pytest.raises(
        ValueError, match=rf"{tmp_path} holds frames of another synthetic data set .*scene count"
    ):
        generate_dataset(tmp_path, 2, seed=3, config=cfg, progress=False)
    assert {p: p.read_bytes() for p in sorted(tmp_path.rglob("*")) if p.is_file()} == before
    with caplog.at_level("INFO", logger="catre.data.sim.synth"):
        generate_dataset(tmp_path, 1, seed=3, config=cfg, progress=False)
    assert "was already complete: kept its 2 frames" in caplog.text
    assert "stopped before it finished" not in caplog.text
    assert {p: p.read_bytes() for p in sorted(tmp_path.rglob("*")) if p.is_file()} == before


def _object_coords(depth_m: np.ndarray, mask: np.ndarray, lab: dict, i: int, K: Intrinsics) -> np.ndarray:
    """Masked depth of instance ``i`` of the label, mapped into its unit box: ``(N, 3)``."""
    pts = backproject(depth_m, K.K, mask == lab["instance_ids"][i]).astype(np.float64)
    R, t = np.asarray(lab["rotations"][i], float), np.asarray(lab["translations"][i], float)
    size = float(lab["scales"][i]) * np.asarray(lab["size"][i], float)
    return ((pts - t) @ R) / size


def test_ground_truth_noiseless_points_inside_unit_box() -> None:
    cfg = SynthConfig(min_objects=5, max_objects=6, noise=False)
    scene = make_scene(11, 1, cfg)
    frame = render_frame(scene, 0, 11, cfg)
    lab = frame.label
    assert len(lab["instance_ids"]) >= 2
    for i in range(len(lab["instance_ids"])):
        p = _object_coords(frame.depth_clean, frame.mask, lab, i, cfg.intrinsics)
        assert len(p) >= cfg.min_visible_pixels
        assert np.abs(p).max() <= 0.5 + 1e-4
        # and the points span the object, not a sliver of it
        assert np.ptp(p, axis=0).max() > 0.3
    # the written mm depth, too (1 mm quantisation)
    pq = _object_coords(frame.depth_mm.astype(np.float64) / 1000.0, frame.mask, lab, 0, cfg.intrinsics)
    assert np.abs(pq).max() <= 0.5 + 0.001 / float(lab["scales"][0] * np.min(lab["size"][0])) + 1e-4


def test_ground_truth_noisy_files(dataset: tuple[Path, SynthConfig]) -> None:
    out, cfg = dataset
    for f in range(2):
        stem = out / "scene_1" / f"{f:04d}"
        depth = np.asarray(Image.open(f"{stem}_depth.png")).astype(np.float64) / 1000.0
        mask = np.asarray(Image.open(f"{stem}_mask.png"))
        coord = np.asarray(Image.open(f"{stem}_coord.png")).astype(np.float64) / 255.0
        coord[..., 2] = 1 - coord[..., 2]  # NOCS stores z flipped
        with open(f"{stem}_label.pkl", "rb") as fh:
            lab = pickle.load(fh)
        for i, inst in enumerate(lab["instance_ids"]):
            p = _object_coords(depth, mask, lab, i, cfg.intrinsics)
            inside = np.all(np.abs(p) <= 0.5 + 0.05, axis=1)
            assert inside.mean() > 0.95, (f, inst, inside.mean())
            # NOCS map = unit-box point * normalised size + 0.5 (same pixels, noiseless geometry)
            m = (mask == inst) & (depth > 0)
            c_nocs = coord[m] - 0.5
            p_nocs = p * np.asarray(lab["size"][i], float)
            assert np.median(np.abs(c_nocs - p_nocs)) < 0.01


def test_handle_visibility_and_tiny_objects() -> None:
    cfg = SynthConfig(categories=("mug",), min_objects=4, max_objects=4, noise=False)
    seen = []
    for f in range(3):
        frame = render_frame(make_scene(5, 1, cfg), f, 5, cfg)
        lab = frame.label
        assert set(lab["class_ids"]) <= {6}
        seen += list(zip(lab["handle_visibility"], lab["handle_fraction"], strict=True))
        # a labelled object always has enough visible pixels
        assert np.all(lab["visible_pixels"] >= cfg.min_visible_pixels)
    assert all((v == 1) == (fr >= cfg.handle_visible_fraction) for v, fr in seen)


def test_camera25_intrinsics() -> None:
    cfg = replace(SynthConfig(noise=False, min_objects=2, max_objects=2), intrinsics=CAMERA25)
    frame = render_frame(make_scene(0, 1, cfg), 0, 0, cfg)
    assert frame.depth_mm.shape == (480, 640)


# ----------------------------------------------------------------------------- (c) shapes


@pytest.mark.parametrize("category", CATEGORIES)
def test_procedural_shapes(category: str) -> None:
    for seed in range(4):
        m = make_shape(category, np.random.default_rng(seed))
        assert m.category == category and m.model_name.startswith(f"synth_{category}_")
        # every part is a closed, consistently wound solid
        assert all(c.is_watertight and c.is_volume for c in m.mesh.split(only_watertight=False))
        np.testing.assert_allclose(m.size, 2 * np.abs(m.mesh.vertices).max(axis=0))
        mean = np.asarray(REAL275_SIZE_STATS[category][0])
        assert np.all(m.size > 0.4 * mean) and np.all(m.size < 2.2 * mean), m.size
        lo, hi = m.mesh.bounds
        assert abs(lo[1] + hi[1]) < 1e-9  # y centred
        if category == "mug":  # origin on the body axis, handle along +x
            assert hi[0] > -lo[0] + 0.01 and abs(lo[2] + hi[2]) < 1e-6
            assert m.part_faces("handle").any()
            handle_verts = np.unique(m.mesh.faces[m.part_faces("handle")])
            assert m.mesh.vertices[handle_verts, 0].min() > 0
        else:
            np.testing.assert_allclose(lo + hi, 0, atol=1e-9)
            np.testing.assert_allclose(m.size, hi - lo)
    a, b = (make_shape(category, np.random.default_rng(7)) for _ in range(2))
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    assert a.model_name == b.model_name


def test_intra_class_variation() -> None:
    sizes = np.array([make_shape("bottle", np.random.default_rng(s)).size for s in range(12)])
    assert np.all(sizes.std(axis=0) > 0.003)


def test_user_mesh_round_trip(tmp_path: Path) -> None:
    m = make_shape("can", np.random.default_rng(0))
    path = tmp_path / "can.ply"
    m.mesh.export(path)
    u = load_user_model(path, "can")
    np.testing.assert_allclose(u.size, m.size, atol=1e-6)
    with pytest.raises(ValueError, match="category"):
        load_user_model(path, "spoon")
    with pytest.raises(FileNotFoundError):
        load_user_model(tmp_path / "missing.obj", "can")


def test_real_instance_shapes_by_name(shared_nocs: Path) -> None:
    names = ["mug_vignesh_norm", "can_porridge_norm"]
    shapes = real_instance_shapes(shared_nocs, names)
    assert sorted(s.model_name for s in shapes) == sorted(names)
    assert {s.category for s in shapes} == {"mug", "can"}
    with pytest.raises(ValueError, match=r"holds no instance \['spoon_norm'\]"):
        real_instance_shapes(shared_nocs, [*names, "spoon_norm"])


def test_size_statistics_match_the_real_file(shared_nocs: Path) -> None:
    stats = size_statistics(shared_nocs / "abs_scale_real_train.pkl")
    for cat, (mean, std) in REAL275_SIZE_STATS.items():
        np.testing.assert_allclose(stats[cat][0], mean, atol=6e-5)
        np.testing.assert_allclose(stats[cat][1], std, atol=6e-5)


def test_point_models(shared_nocs: Path) -> None:
    models = load_point_models(shared_nocs / "real_train_spd.pkl", shared_nocs / "abs_scale_real_train.pkl")
    assert len(models) == 18 and {m.category for m in models} == set(CATEGORIES)
    mug = next(m for m in models if m.category == "mug")
    shape = point_model_to_shape(mug)
    np.testing.assert_allclose(shape.size, mug.abs_size, rtol=0.05)
    assert shape.part_faces("handle").any()


# ----------------------------------------------------------------------------- (d) priors


def test_bundled_priors_have_box_side_one() -> None:
    res = resources.files("catre").joinpath("assets/priors/priors.npz")
    with resources.as_file(res) as f, np.load(f) as z:
        assert sorted(z.files) == sorted(CATEGORIES)
        for cat in CATEGORIES:
            p = z[cat]
            assert p.shape == (1024, 3) and p.dtype == np.float32
            np.testing.assert_allclose(np.abs(p).max(axis=0), 0.5, atol=1e-6)
    assert Path(str(res)).stat().st_size < 200 * 1024


def test_real275_default() -> None:
    assert SynthConfig().intrinsics == REAL275


@pytest.mark.parametrize(
    ("columns", "expect_visible"),
    [
        (((0, 0, -1), (0, -1, 0), (-1, 0, 0)), True),  # handle towards the camera
        (((1, 0, 0), (0, -1, 0), (0, 0, -1)), True),  # handle to the side
        (((0, 0, 1), (0, -1, 0), (1, 0, 0)), False),  # handle hidden behind the body
    ],
)
def test_handle_fraction_follows_the_view(columns: tuple, expect_visible: bool) -> None:
    from catre.data.sim.synth import SceneObject, _handle_fraction

    shape = make_shape("mug", np.random.default_rng(2))
    handle = shape.mesh.submesh([np.flatnonzero(shape.part_faces("handle"))], append=True)
    obj = SceneObject(shape, np.eye(3), np.zeros(3), 1, np.ones((2, 3)), handle)
    T = _pose(np.array(columns, float).T, np.array([0.0, 0.0, 0.45]))
    res = render_scene([(shape.mesh, T)], REAL275)
    frac = _handle_fraction(obj, T, res, 0, REAL275)
    assert (frac > 0.5) if expect_visible else (frac < 0.05), frac


def test_reader_returns_what_synth_wrote(tmp_path: Path) -> None:
    """The NOCS reader recovers the rendered frame's objects, poses, sizes and depth exactly."""
    from catre.data.formats.nocs import read_frame
    from catre.data.sim.synth import write_frame

    cfg = SynthConfig(min_objects=3, max_objects=4)
    scene = make_scene(11, 1, cfg)
    frame = render_frame(scene, 0, 11, cfg)
    write_frame(frame, tmp_path / "scene_1", 0)
    K = {"fx": REAL275.fx, "fy": REAL275.fy, "cx": REAL275.cx, "cy": REAL275.cy, "width": 640, "height": 480}
    (tmp_path / "intrinsics.json").write_text(json.dumps(K))
    got = read_frame(tmp_path, "scene_1/0000")
    lab = frame.label
    assert [o.inst_id for o in got.objects] == [int(i) for i in lab["instance_ids"]]
    np.testing.assert_array_equal(got.depth, frame.depth_mm)
    np.testing.assert_array_equal(got.mask, frame.mask)
    for i, o in enumerate(got.objects):
        assert o.class_id == int(lab["class_ids"][i]) and o.model_name == lab["model_list"][i]
        np.testing.assert_allclose(o.R, lab["rotations"][i], atol=1e-6)
        np.testing.assert_allclose(o.t, lab["translations"][i], atol=1e-6)
        np.testing.assert_allclose(o.size, np.asarray(lab["size"][i]) * lab["scales"][i], atol=1e-6)
        assert o.handle_visible == bool(lab["handle_visibility"][i])


def test_an_interrupted_frame_write_leaves_no_temporary_file(tmp_path: Path, monkeypatch) -> None:
    """Ctrl-C between a frame's files: neither the frame (no meta file) nor a ``.tmp`` is left."""
    from catre.data.sim import synth

    cfg = SynthConfig(min_objects=1, max_objects=1)
    frame = render_frame(make_scene(3, 1, cfg), 0, 3, cfg)

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(synth.pickle, "dumps", interrupt)  # after the four PNGs were written
    with pytest.raises(KeyboardInterrupt):
        synth.write_frame(frame, tmp_path / "scene_1", 0)
    assert sorted(p.name for p in (tmp_path / "scene_1").iterdir()) == []
