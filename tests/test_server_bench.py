"""`python -m ht_service.bench serve` runs end to end (tiny model, short: a check of the script,
not a measurement)."""

from __future__ import annotations

import json
import os

import pytest

pytest.importorskip("torch")


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory):
    """One bench cache for the module: the tiny bundle is exported once."""
    return tmp_path_factory.mktemp("bench-cache")


def test_bench_serve_runs_and_reports_every_part(cache, capsys) -> None:
    from ht_service.bench.serve import main

    code = main(
        ["--model", "tiny", "--json", "--reps", "2", "--duration", "1.5", "--sessions", "1,2",
         "--cache", str(cache), "--threads", "1"]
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


def test_bench_serve_capacity_compares_batching_side_by_side(cache, capsys) -> None:
    from ht_service.bench.serve import main

    code = main(
        ["--model", "tiny", "--json", "--parts", "d", "--reps", "2", "--duration", "1.5",
         "--robots", "1,2", "--cache", str(cache), "--threads", "1"]
    )  # fmt: skip
    assert code == 0
    d = json.loads(capsys.readouterr().out)["d_capacity"]
    names = ["float, batching off", "float, batching on"]
    assert sorted(d["capacity_robots"]) == names
    assert all(0 <= v <= 2 for v in d["capacity_robots"].values())
    for r in d["compute"]["float"]["results"].values():  # the in-process model work, both ways
        assert r["unbatched"]["n"] == r["batched"]["n"] == 2 and r["throughput_gain_median"] > 0
    for name in names:
        for n, r in d["results"][name].items():
            e = r["encoders"]
            assert r["sessions"] == int(n) and r["chunks"] > 5
            assert r["throughput_chunks_per_s"] == pytest.approx(r["chunks"] / 1.5)
            # every chunk ran the audio encoder once; frames arrived at 30 Hz from each robot
            assert r["chunks"] <= e["audio"]["rows"] <= r["chunks"] + int(n) + r["errors"]
            assert e["frames_received"] >= 30 * 1.5 * int(n) * 0.9
            assert e["vision"]["rows"] == e["frames_encoded"] <= e["frames_received"]
            if name.endswith("off"):  # without batching no call holds two robots' rows
                assert e["vision"]["batched_calls"] == e["audio"]["batched_calls"] == 0
                assert e["audio"]["calls"] == e["audio"]["rows"]
    assert set(d["batching_ratios"]["float, batching on"]) == {"1", "2"}
