"""``catre bench`` measures every path it names and writes a complete JSON report."""

from __future__ import annotations

import json

from catre.cli.main import main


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
