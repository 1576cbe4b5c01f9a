"""catre.data.inits.sources: every init source as one record, and the one mask rule."""

from __future__ import annotations

import numpy as np
import pytest

import catre
from catre.data.formats.nocs import read_frame
from catre.data.formats.results import read_init_json
from catre.data.inits.perturb import perturb_dataset
from catre.data.inits.sources import (
    InitFrame,
    InitObject,
    assign_gt,
    box_iou_2d,
    init_masks,
    mask_box,
    object_seed,
    output_name,
    read_inits,
    results_name,
)
from catre.data.sim.synth import SynthConfig, generate_dataset
from catre.data.types import ObjectAnnotation


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("inits")
    generate_dataset(
        out, 2, seed=4, config=SynthConfig(min_objects=3, max_objects=3), workers=1, progress=False
    )
    return out


def _gt(inst_id: int, class_id: int, t: tuple[float, float, float], bbox=None) -> ObjectAnnotation:
    return ObjectAnnotation(
        inst_id, catre.CATEGORIES[class_id - 1], class_id, np.eye(3), t, np.ones(3), bbox=bbox
    )


def _init(class_id: int, t, box=None, gt_inst_id=None, mask=None) -> InitObject:
    return InitObject(catre.CATEGORIES[class_id - 1], class_id, np.eye(3), t, np.ones(3), box=box,
                      gt_inst_id=gt_inst_id, mask=mask, source="test")  # fmt: skip


def test_box_helpers() -> None:
    m = np.zeros((6, 8), bool)
    m[1:3, 2:5] = True
    assert mask_box(m) == (1, 2, 3, 5)
    assert mask_box(np.zeros((3, 3), bool)) is None
    assert box_iou_2d((0, 0, 2, 2), (0, 0, 2, 2)) == 1.0
    assert box_iou_2d((0, 0, 2, 2), (1, 1, 3, 3)) == pytest.approx(1 / 7)
    assert box_iou_2d((0, 0, 1, 1), (2, 2, 3, 3)) == 0.0


def test_rule_order_named_then_box_then_nearest() -> None:
    gt = [_gt(1, 6, (0, 0, 1), (0, 0, 10, 10)), _gt(2, 6, (0.3, 0, 1), (0, 20, 10, 30)), _gt(3, 4, (0, 0, 2))]
    inits = [
        _init(6, (0.3, 0, 1), gt_inst_id=1),  # named wins over being nearest to instance 2
        _init(6, (0, 0, 1), box=(0, 21, 10, 30)),  # box IoU 0.9 with instance 2, though nearer to 1
        _init(6, (0, 0, 1), box=(50, 50, 60, 60)),  # a box overlapping nothing: no mask, no guess
        _init(4, (0.1, 0, 2)),  # no box: the nearest of its class
        _init(2, (0, 0, 1)),  # a class the frame does not have
        _init(6, (0, 0, 1), gt_inst_id=7),  # names an instance the frame lacks
    ]
    ids, how, notes = assign_gt(inits, gt)
    assert ids == [1, 2, None, 3, None, None]
    assert how == ["named", "box", None, "nearest", None, None]
    assert len(notes) == 1 and "instance 7" in notes[0]


def test_exclusive_gives_each_instance_once() -> None:
    gt = [_gt(1, 6, (0, 0, 1)), _gt(2, 6, (0.5, 0, 1))]
    inits = [_init(6, (0.01, 0, 1)), _init(6, (0.02, 0, 1)), _init(6, (0.03, 0, 1))]
    assert assign_gt(inits, gt)[0] == [1, 1, 1]
    ids, _, _ = assign_gt(inits, gt, exclusive=True)
    assert ids == [1, None, 2]  # closest pairs first: the farthest init gets instance 2
    named = [_init(6, (0, 0, 1), gt_inst_id=2), _init(6, (0, 0, 1), gt_inst_id=2)]
    ids, _, notes = assign_gt(named, gt, exclusive=True)
    assert ids == [2, None] and "again" in notes[0]


def test_results_and_json_inits_carry_the_profile_masks(data, tmp_path) -> None:
    """Both formats give the same records: the perturbed detection masks, the named gt instance."""
    res_dir, js = tmp_path / "res", tmp_path / "init.json"
    perturb_dataset(data, "spd", res_dir, seed=1, progress=False)
    perturb_dataset(data, "spd", js, seed=1, fmt="json", progress=False)
    a, b = read_inits(res_dir), read_inits(js)
    assert [f.frame_id for f in a] == [f.frame_id for f in b] and len(a) == 2
    gold = read_init_json(js)
    for fa, fb in zip(a, b, strict=True):
        frame = read_frame(data, fa.frame_id)
        assert len(fa.objects) == len(fb.objects) == len(gold[fa.frame_id])
        for oa, ob, g in zip(fa.objects, fb.objects, gold[fa.frame_id], strict=True):
            assert oa.gt_inst_id == ob.gt_inst_id is not None
            np.testing.assert_array_equal(oa.mask, ob.mask)
            np.testing.assert_array_equal(oa.mask, g.mask)
            np.testing.assert_allclose(oa.t, ob.t, atol=1e-12)
            assert oa.box == mask_box(oa.mask)
        masks, how, _, _ = init_masks(fa, frame)
        assert how == ["own"] * len(fa.objects) and masks.shape == (len(fa.objects), *frame.depth.shape)
        # a profile mask is the gt mask dilated or eroded a few pixels: it overlaps its own object most
        for m, o in zip(masks, fa.objects, strict=True):
            overlap = {g.inst_id: (m & (frame.mask == g.inst_id)).sum() for g in frame.objects}
            assert max(overlap, key=overlap.get) == o.gt_inst_id


def test_output_names_and_seeds(tmp_path) -> None:
    assert results_name("scene_1/0003") == "results_scene_1_0003.pkl"
    own = tmp_path / "results_mine.pkl"
    assert output_name(InitFrame("scene_1/0003", [], None, own, single_file=True)) == "results_mine.pkl"
    assert (
        output_name(InitFrame("scene_1/0003", [], None, own, single_file=False)) == "results_scene_1_0003.pkl"
    )
    odd = tmp_path / "spd.pkl"  # catre eval nocs reads results_*.pkl only
    assert (
        output_name(InitFrame("scene_1/0003", [], None, odd, single_file=True)) == "results_scene_1_0003.pkl"
    )
    assert object_seed(0, "scene_1/0000", 2) == object_seed(0, "scene_1/0000", 2)
    assert object_seed(0, "scene_1/0000", 2) != object_seed(0, "scene_1/0000", 3)
    assert object_seed(0, "scene_1/0000", 2) != object_seed(0, "scene_2/0000", 2)


def test_a_pose_does_not_depend_on_its_batch_mates(data) -> None:
    """Refining one object alone, or anywhere in a batch, gives the same pose."""
    frame = read_frame(data, "scene_1/0000")
    objs = frame.objects
    masks = np.stack([frame.mask == o.inst_id for o in objs])
    R = np.stack([o.R for o in objs])
    t = np.stack([o.t for o in objs]) + 0.01
    s = np.stack([o.size for o in objs]) * 1.1
    cats = [o.category for o in objs]
    ref = catre.Refiner.from_pretrained(options="fast", seed=5)  # trained weights: the poses move
    full = ref.refine_frame(frame.depth, frame.intrinsics, masks, cats, R, t, s, 2)
    assert np.abs(full.t - t).max() > 1e-3  # the refinement moved the objects
    order = np.arange(len(objs))[::-1]
    rev = ref.refine_frame(frame.depth, frame.intrinsics, masks[order], [cats[i] for i in order],
                           R[order], t[order], s[order], 2)  # fmt: skip
    for k, i in enumerate(order):
        alone = ref.refine_frame(frame.depth, frame.intrinsics, masks[i : i + 1], cats[i : i + 1],
                                 R[i : i + 1], t[i : i + 1], s[i : i + 1], 2)  # fmt: skip
        np.testing.assert_array_equal(alone.points[0], full.points[i])
        np.testing.assert_array_equal(rev.points[k], full.points[i])
        for a, b in ((alone.R[0], full.R[i]), (alone.t[0], full.t[i]), (rev.s[k], full.s[i])):
            np.testing.assert_allclose(a, b, atol=1e-5)
