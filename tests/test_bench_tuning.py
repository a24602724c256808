"""Smoke test of python -m benchmarks.bench_tuning --quick (numbers not checked)."""

import json

from benchmarks import bench_tuning


def test_bench_tuning_quick_writes_its_table(tmp_path):
    out = tmp_path / "tuning.md"
    args = ["--quick", "--axes", "bucket", "--dir", str(tmp_path / "runs"), "--out", str(out)]
    rc = bench_tuning.main(args)
    assert rc == 0
    text = out.read_text()
    assert text == (tmp_path / "runs" / "tuning.md").read_text()
    rows = [r for r in text.splitlines() if r.startswith("| bucket |")]
    (header,) = [r for r in text.splitlines() if r.startswith("| axis |")]
    assert "undone steps" in header and "CMA-ES final CVaR90" in header
    assert len(rows) == 1 and rows[0].count("|") == header.count("|") == 20
    (row,) = json.loads((tmp_path / "runs" / "tuning.json").read_text())
    assert row["adam_exit"] in (0, 3) and row["cmaes_exit"] in (0, 3)
    assert row["trajectories"] > 0 and row["cmaes_trajectories"] > 0
    assert (tmp_path / "runs" / "bucket-0" / "comparison.png").exists()
    assert out.with_suffix(".png").stat().st_size > 0
    # --table-only rebuilds the same table from the run folders (wall times from row.json).
    again = tmp_path / "again.md"
    table_args = ["--table-only", "--axes", "bucket", "--seeds", "0"]
    assert (
        bench_tuning.main([*table_args, "--dir", str(tmp_path / "runs"), "--out", str(again)]) == 0
    )
    (rebuilt,) = [r for r in again.read_text().splitlines() if r.startswith("| bucket |")]
    assert rebuilt == rows[0]
    wall_adam, wall_cmaes = (c.strip() for c in rebuilt.split("|")[-4:-2])
    assert float(wall_adam) > 0 and float(wall_cmaes) > 0
