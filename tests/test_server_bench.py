"""`python -m ht_service.bench serve` runs end to end (tiny model, short: a check of the script,
not a measurement)."""

from __future__ import annotations

import json
import os

import pytest

pytest.importorskip("torch")


def test_bench_serve_runs_and_reports_every_part(tmp_path, capsys) -> None:
    from ht_service.bench.serve import main

    code = main(
        ["--model", "tiny", "--json", "--reps", "2", "--duration", "1.5", "--sessions", "1,2",
         "--cache", str(tmp_path), "--threads", "1"]
    )  # fmt: skip
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    a, b = out["a_ort_vs_torch"], out["b_cached_tick"]
    assert a["max_abs_diff"] < 1e-4 and a["onnxruntime"]["n"] == 2
    assert a["speedup_median"] > 0 and b["ratio_median"] > 0
    assert b["tick_frames_cached"] == 4
    assert set(out["c"]) == {"off", "sessions"}  # the default comparison
    for mode, part in out["c"].items():
        floor, c = part["floor"], part["ws_sessions"]
        assert floor["keep_warm_threads"] == (0 if mode == "off" else max(1, os.cpu_count() or 1))
        assert floor["ticks"] == 150 and floor["total"]["p99_ms"] >= floor["total"]["p50_ms"] > 0
        assert floor["total"]["p50_ms"] >= floor["vision"]["p50_ms"]
        assert c["server"]["keep_warm"] == mode and c["server"]["infer_workers"] >= 1
        assert set(c["results"]) == {"1", "2"}
        one = c["results"]["1"]
        assert one["chunks"] > 5 and one["p50_ms"] > 0 and one["p99_ms"] >= one["p50_ms"]
        assert one["p99_fraction_of_budget"] == pytest.approx(one["p99_ms"] / (2 / 30 * 1e3))
