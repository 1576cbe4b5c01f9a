"""``catre bench`` measures every path it names and writes a complete JSON report; its catre
rows time :class:`catre.Refiner` itself."""

from __future__ import annotations

import json

import numpy as np
import torch

from catre import bench
from catre.cli.main import main
from catre.model.catre import CATRE
from catre.model.config import get_config
from catre.refiner import Refiner


def test_bench_reports_paths_ratios_and_precision(tmp_path, capsys) -> None:
    out = tmp_path / "bench.json"
    args = "bench --random-weights --config catre_256 --batches 1 2 --paths reference bf16 --repeats 1"
    args = [*args.split(), "--warmup", "0", "--no-train", "--threads", "1", "--json", str(out)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "reference" in text and "bf16" in text and "matrix-product peak" in text
    rep = json.loads(out.read_text())
    rows = {(r["path"], r["batch"]): r for r in rep["inference"]}
    assert set(rows) == {("reference", 1), ("reference", 2), ("bf16", 1), ("bf16", 2)}
    for r in rows.values():
        assert r["seconds"] > 0 and r["objects_per_s"] > 0 and r["peak_rss_mb"] > 0
        assert 0 < r["fraction_of_peak"]
    assert rows[("reference", 1)]["x_reference"] == 1.0
    assert (
        rows[("bf16", 2)]["x_reference"]
        == rows[("bf16", 2)]["objects_per_s"] / rows[("reference", 2)]["objects_per_s"]
    )
    assert rep["peak_tflops"]["bf16"] > 0 and rep["peak_tflops"]["fp32"] > 0
    assert rep["threads"] == 1 and rep["n_obs"] == 256
    assert {"rot_deg_median", "rot_deg_max", "trans_mm_median", "trans_mm_max"} <= set(rep["bf16_vs_fp32"])


def test_bench_times_what_refiner_refine_runs(tmp_path) -> None:
    cfg = get_config("catre_256")
    state_file = tmp_path / "state.pt"
    torch.save(CATRE(cfg).state_dict(), state_file)
    job = {"state_file": str(state_file), "path": "bf16", "chunk": 3, "compile": False}
    refiner = bench._refiner(job, cfg, torch.device("cpu"))  # what each catre worker times
    assert isinstance(refiner, Refiner) and refiner.precision == "bf16" and refiner.chunk_size == 3
    obs, prior, pose = bench.synthetic_inputs(cfg, 5)  # exactly N_o points: refine does not resample
    timed = refiner.iterate(obs, prior, pose, iters=2)
    out = refiner.refine(obs.numpy(), prior.numpy(), *(x.numpy() for x in pose), iters=2)
    assert len(timed) == len(out.history) == 2
    for p, h in zip(timed, out.history, strict=True):
        for x, y in zip(p, h, strict=True):
            np.testing.assert_array_equal(x.float().numpy(), y)
