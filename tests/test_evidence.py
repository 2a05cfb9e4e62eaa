"""The evidence pipeline (issue 6): interval maths with published values, the plan (which
rollouts a preset runs, shared across variants and ablations), the report generated from
recorded per-rollout data, the simulated-latency wrapper, and a real uvicorn server started the
way the pipeline starts one. The full smoke run is not a test (minutes); docs/evidence.md."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import pytest

from ht_service.evidence.pipeline import EvalKey, Pipeline, RunItem, append_jsonl, read_jsonl
from ht_service.evidence.presets import PRESETS, Preset, get_preset
from ht_service.evidence.report import cell, claim_check, diff_interval, write_report
from ht_service.evidence.stats import mean_std, seed_spread, wilson_interval

REPO = Path(__file__).resolve().parents[1]


# -- intervals -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [
        (0, 10, 0.0, 0.2775),  # the classic cases (Wilson 1927; Newcombe 1998, table I)
        (5, 10, 0.2366, 0.7634),
        (10, 10, 0.7225, 1.0),
        (1, 20, 0.0089, 0.2361),
        (8, 20, 0.2188, 0.6134),
        (15, 21, 0.5004, 0.8619),
    ],
)
def test_wilson_interval_matches_published_values(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=5e-5) and hi == pytest.approx(high, abs=5e-5)
    assert lo <= k / n <= hi


def test_wilson_interval_narrows_with_n_and_rejects_bad_counts():
    widths = [wilson_interval(n // 2, n)[1] - wilson_interval(n // 2, n)[0] for n in (10, 40, 160)]
    assert widths[0] > widths[1] > widths[2]
    assert widths[2] == pytest.approx(0.154, abs=0.002)  # ~ 2 * 1.96 * sqrt(.25 / 160)
    with pytest.raises(ValueError, match="n must be positive"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match=r"successes must be in 0\.\.n"):
        wilson_interval(11, 10)
    with pytest.raises(TypeError, match="successes"):
        wilson_interval(True, 10)
    with pytest.raises(ValueError, match="whole numbers"):
        wilson_interval(2.5, 10)


def test_newcombe_difference_interval_matches_the_papers_example():
    # Newcombe (1998), "Interval estimation for the difference between independent
    # proportions", example 56/70 vs 48/80: method 10 gives 0.0524 to 0.3339.
    lo, hi = diff_interval(56, 70, 48, 80)
    assert lo == pytest.approx(0.0524, abs=5e-5) and hi == pytest.approx(0.3339, abs=5e-5)
    lo, hi = diff_interval(3, 10, 9, 10)
    assert hi < 0  # clearly worse
    assert diff_interval(5, 10, 5, 10)[0] < 0 < diff_interval(5, 10, 5, 10)[1]


def test_seed_spread_and_mean_std():
    s = seed_spread({0: [True, True, False, False], 1: [True] * 4, 2: [False] * 4})
    assert s["seeds"] == 3 and s["mean"] == pytest.approx(0.5)
    assert s["std"] == pytest.approx(0.5) and s["min"] == 0.0 and s["max"] == 1.0
    assert mean_std([2.0]) == (2.0, 0.0)
    with pytest.raises(ValueError, match="seed 1 has no rollouts"):
        seed_spread({0: [True], 1: []})


# -- the plan ------------------------------------------------------------------------------------
def _small_preset() -> Preset:
    return Preset(
        name="compact",
        demos={"spatula": 4, "spoon": 6},
        seeds=(0, 1),
        rollouts_per_seed=3,
        ablation_seeds=(0,),
        ablation_tasks=("spatula",),
        ablation_rollouts_per_seed=5,
        latencies_ms=(0, 100),
    )


def test_plan_counts_shares_rollout_seeds_and_dedups_ablation_baselines(tmp_path):
    pipe = Pipeline(_small_preset(), tmp_path / "out", log=lambda _: None)
    assert pipe.variants == ("vision_only", "scratch", "byola", "mlp_fusion")
    assert pipe.reference == "scratch"  # no AVID weights
    items = pipe.run_items()
    # 2 tasks x 4 variants x 2 seeds, + spatula scratch at 50 % and 150 % for seed 0
    assert len(items) == 16 + 2
    assert RunItem("spatula", "scratch", 0, 150) in items
    assert RunItem("spoon", "scratch", 0, 50) not in items
    keys = pipe.eval_keys()
    assert len(keys) == len(set(keys))
    main = [k for k in keys if k.data_pct == 100 and k.h == 2 and k.added_latency_ms == 0]
    # every variant is evaluated on the same rollout seeds
    by_variant: dict[str, set] = {}
    for k in main:
        if k.rollout_seed < 10_000 + 1000 * k.seed + 3:
            by_variant.setdefault(k.variant, set()).add((k.task, k.seed, k.setting, k.rollout_seed))
    assert len({frozenset(v) for v in by_variant.values()}) == 1
    assert len(next(iter(by_variant.values()))) == 2 * 2 * 2 * 3
    # main 2x4x2x2x3 = 96; ablations on spatula/train/seed 0, 5 rollouts: baseline adds
    # 2 (k=3,4), data 50/150: 10, h=1/4: 10, +100 ms: 5, mlp_fusion: 2 -> 29
    assert len(keys) == 96 + 29
    assert EvalKey("spatula", "scratch", 0, 100, "train", 2, 100, 10_004) in keys
    assert not [k for k in keys if k.task == "spoon" and k.h != 2]
    assert pipe.preset.n_demos("spatula", 50) == 2 and pipe.preset.max_demos("spoon") == 9


def test_presets_are_consistent():
    smoke, compact, paper = (get_preset(n) for n in ("smoke", "compact", "paper"))
    assert compact.demos == {"spatula": 40, "spoon": 60}  # the paper's flipping / scooping
    assert compact.seeds == (0, 1, 2) and paper.seeds == (0, 1, 2)
    assert compact.rollouts_per_seed * len(compact.seeds) >= 20
    assert paper.model_config == "paper" and paper.render == (480, 640)
    assert smoke.seeds == (0,) and smoke.duration_s is not None
    assert set(PRESETS) == {"smoke", "compact", "paper"}
    with pytest.raises(ValueError, match="preset must be one of"):
        get_preset("huge")
    with pytest.raises(ValueError, match="data_pcts must include 100"):
        Preset(name="x", data_pcts=(50, 150))
    with pytest.raises(ValueError, match="tasks must be a subset"):
        Pipeline(smoke, "/tmp/unused-evidence", tasks=["zipping"], log=lambda _: None)


def test_jsonl_append_and_torn_last_line(tmp_path):
    p = tmp_path / "r.jsonl"
    append_jsonl(p, {"a": 1})
    append_jsonl(p, {"a": 2})
    with open(p, "a") as f:
        f.write('{"a": 3, "b"')  # a writer killed mid-line
    assert [r["a"] for r in read_jsonl(p)] == [1, 2]
    assert read_jsonl(tmp_path / "missing.jsonl") == []


# -- the report from recorded rollouts -----------------------------------------------------------
def _record(key: EvalKey, success: bool, reward: float) -> dict:
    return {
        **key.as_dict(),
        "success": success,
        "reward": reward,
        "steps": 300,
        "sim_time_s": 10.0,
        "wall_s": 3.0,
        "latency_p50_s": 0.0,
        "executed": 290,
        "preset": "compact",
        "metrics": {"peak_force_n": 20.0},
    }


def _outcome(key: EvalKey) -> tuple[bool, float]:
    """A made-up but fixed world: audio variants succeed on 2 of 3 main rollouts per seed
    (all of them on the train visuals for seed 1), vision-only never; h=1 always fails."""
    k = key.rollout_seed % 1000
    if key.variant == "vision_only" or key.h == 1:
        return False, 0.1
    if key.setting == "train" and key.seed == 1:
        return True, 1.0
    return k % 3 != 2, 0.9 if k % 3 != 2 else 0.2


@pytest.fixture
def recorded_run(tmp_path) -> Path:
    out = tmp_path / "run"
    pipe = Pipeline(_small_preset(), out, log=lambda _: None)
    pipe.stage_plan()
    for key in pipe.eval_keys():
        append_jsonl(out / "rollouts.jsonl", _record(key, *_outcome(key)))
    (out / "tsne").mkdir()
    (out / "tsne" / "spatula.png").write_bytes(_tiny_png())
    append_jsonl(out / "timings.jsonl", {"stage": "train", "name": "x", "wall_s": 12.0})
    append_jsonl(out / "timings.jsonl", {"stage": "stage", "name": "train", "wall_s": 12.5})
    append_jsonl(out / "timings.jsonl", {"stage": "stage", "name": "eval", "wall_s": 47.5})
    append_jsonl(out / "timings.jsonl", {"stage": "run", "name": "train", "wall_s": 15.0})
    append_jsonl(out / "timings.jsonl", {"stage": "run", "name": "eval", "wall_s": 50.0})
    append_jsonl(out / "failures.jsonl", {"stage": "tsne", "name": "spoon", "error": "boom\nlast"})
    return out


def _tiny_png() -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (4, 4), (200, 10, 10)).save(buf, format="PNG")
    return buf.getvalue()


def test_report_tables_from_recorded_rollouts(recorded_run, tmp_path):
    md_path = write_report(recorded_run, report_md=tmp_path / "pub" / "results.md")
    md = md_path.read_text()
    assets = md_path.parent / "results"
    # scratch, spatula, test visuals: seeds 0 and 1 each 2/3 -> 4/6 = 66.7 % [30.0, 90.3]
    lo, hi = wilson_interval(4, 6)
    row = f"| spatula | test | scratch | 6 | 66.7 [{100 * lo:.1f}, {100 * hi:.1f}] | 66.7 ± 0.0 |"
    assert row in md
    # train visuals: seed 0 2/3, seed 1 3/3 -> 5/6; per-seed mean 83.3, std 23.6; the extra
    # ablation rollouts of scratch seed 0 (k = 3, 4) are not in the main table
    lo, hi = wilson_interval(5, 6)
    assert (
        f"| spatula | train | scratch | 6 | 83.3 [{100 * lo:.1f}, {100 * hi:.1f}] | 83.3 ± 23.6 |"
        in md
    )
    assert "| spatula | test | vision_only | 6 | 0.0 [0.0, 39.0] | 0.0 ± 0.0 |" in md
    # the paper's Table I beside it
    assert "| Ours (AVID) | 50.0 | 78.1 | 88.9 | not run | not run |" in md
    assert re.search(r"\| Vision-Only \| 0\.0 \| 28\.1 \| 44\.4 \| 0\.0 \[", md)
    # the claim check: +66.7 points with Newcombe's interval above zero
    lo, hi = diff_interval(4, 6, 0, 6)
    assert f"scratch +66.7 [{100 * lo:+.1f}, {100 * hi:+.1f}]" in md
    assert lo > 0 and "audio helps: scratch beats vision-only" in md
    # ablations (spatula, train, seed 0, 5 rollouts): h = 1 fails always; baseline has 5
    # rollouts (k = 0..4 -> successes at k = 0, 1, 3, 4)
    # h = 1 against the main setting (h = 2): 0/5 - 4/5 = -80 points, interval below zero
    lo, hi = diff_interval(0, 5, 4, 5)
    assert hi < 0
    assert (
        f"| executed steps h | h=1 | 5 | 0.0 [0.0, 43.4] | 0.100 | "
        f"-80.0 [{100 * lo:+.1f}, {100 * hi:+.1f}]* |" in md
    )
    lo, hi = wilson_interval(4, 5)
    assert (
        f"| executed steps h | h=2 | 5 | 80.0 [{100 * lo:.1f}, {100 * hi:.1f}] | 0.760 | (main) |"
        in md
    )
    assert "Resolved at this number of rollouts: executed steps h h=1." in md
    # stage totals and the end-to-end time of the invocations
    assert "| **all stages** | - | - | **60** (1.0 min) |" in md
    assert "End to end: 1.1 min of `ht evidence run` in 2 invocation(s) (stages eval, train)" in md
    assert "| added serving latency | +100 ms | 5 |" in md
    assert "| fusion | MLP (scratch audio) | 5 |" in md
    assert "| data size | 150 % | 5 |" in md
    assert "What differs from the paper and why" in md
    assert "- tsne spoon: last" in md  # failures are listed
    for name in ("success.png", "reward.png", "ablations.png", "tsne_spatula.png"):
        assert (assets / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"results/{name}" in md
    # the raw data beside it
    with open(assets / "rollouts.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 125 and {"task", "variant", "success", "reward"} <= set(rows[0])
    assert len(read_jsonl(assets / "rollouts.jsonl")) == 125
    summary = json.loads((assets / "summary.json").read_text())
    cell_ = next(
        c
        for c in summary["main"]
        if (c["task"], c["setting"], c["variant"]) == ("spatula", "train", "scratch")
    )
    assert cell_["n"] == 6 and cell_["successes"] == 5 and cell_["seeds"] == 2
    assert "not evidence" not in md  # only the smoke preset carries the warning


def test_smoke_report_is_labelled_and_all_failures_say_nothing(tmp_path):
    out = tmp_path / "smoke"
    pipe = Pipeline(PRESETS["smoke"], out, tasks=["spatula"], log=lambda _: None)
    pipe.stage_plan()
    for key in pipe.eval_keys():
        append_jsonl(out / "rollouts.jsonl", _record(key, False, 0.0))
    md = write_report(out).read_text()
    assert "a pipeline check, not evidence" in md
    assert "no policy succeeded in this cell" in md
    assert (out / "report" / "results" / "success.png").exists()


def test_cell_and_claim_check_on_hand_made_records():
    recs = [
        {"task": "t", "setting": "test", "variant": v, "seed": s, "success": ok, "reward": r}
        for v, outcomes in (("vision_only", [0, 0, 1, 0]), ("scratch", [1, 1, 1, 0]))
        for s, (ok, r) in enumerate((bool(o), float(o)) for o in outcomes)
    ]
    c = cell([r for r in recs if r["variant"] == "scratch"])
    assert c["n"] == 4 and c["successes"] == 3 and c["seeds"] == 4
    assert c["reward_seed_mean"] == pytest.approx(0.75) and c["seed_std"] == pytest.approx(0.5)
    (chk,) = claim_check(recs, ["vision_only", "scratch"])
    assert chk["rows"][0]["diff"] == pytest.approx(0.5)
    assert chk["verdict"].startswith("inconclusive")  # 3/4 vs 1/4 is not enough rollouts
    with pytest.raises(ValueError, match="at least one"):
        cell([])


# -- the latency wrapper and the server ----------------------------------------------------------
class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t


class _Chunk:
    def __init__(self, rid: int) -> None:
        self.request_id = rid


class _Inner:
    """A source whose replies are ready as soon as asked for (a zero-latency server)."""

    connected = True

    def __init__(self) -> None:
        self.n, self.ready = 0, []

    def request(self, t: float) -> int:
        self.n += 1
        self.ready.append(_Chunk(self.n))
        return self.n

    def poll(self):
        out, self.ready = self.ready, []
        return out

    def wait(self, timeout_s: float) -> bool:
        return bool(self.ready)


def test_delayed_source_releases_replies_after_the_added_latency_in_sim_time():
    from ht_service.evidence.rollout import DelayedChunkSource

    clock = _Clock()
    src = DelayedChunkSource(_Inner(), clock, 0.1)
    clock.t = 1.0
    rid = src.request(1.0)
    assert src.wait(1.0) is False  # the real reply is in, but not visible yet
    clock.t = 1.0666
    assert src.poll() == []
    clock.t = 1.1
    (chunk,) = src.poll()
    assert chunk.request_id == rid and src.poll() == []
    with pytest.raises(ValueError, match="delay_s"):
        DelayedChunkSource(_Inner(), clock, -0.1)


def test_served_bundle_starts_a_real_uvicorn_on_loopback():
    pytest.importorskip("onnxruntime")
    pytest.importorskip("uvicorn")
    import httpx

    from ht_service.evidence.server import ServedBundle

    bundle = REPO / "ht_service" / "data" / "default_bundle"
    if not (bundle / "manifest.json").exists():
        pytest.skip("no committed default bundle")
    with ServedBundle(bundle, ready_timeout_s=60) as srv:
        assert srv.url.startswith("http://127.0.0.1:")
        assert httpx.get(srv.url + "/healthz", timeout=5).status_code == 200
        proc = srv.proc
    assert proc is not None and proc.poll() is not None  # stopped on exit
    with pytest.raises(FileNotFoundError, match=r"manifest\.json"):
        ServedBundle(REPO / "docs")


def test_cli_registers_evidence_commands():
    from ht_service.cli import build_parser

    args = build_parser().parse_args(["evidence", "run", "--preset", "smoke", "--out", "x"])
    assert args.preset == "smoke" and args.func.__name__ == "_cmd_run"
    args = build_parser().parse_args(["evidence", "report", "x"])
    assert args.func.__name__ == "_cmd_report"


# -- the time estimate ---------------------------------------------------------------------------
def test_estimate_extrapolates_measured_unit_costs(tmp_path):
    from ht_service.evidence.estimate import estimate, unit_costs

    out = tmp_path / "measured"
    rows = [
        {"stage": "demos", "episodes": 4, "steps": 1200, "wall_s": 12.0, "cpu_s": 6.0},
        {"stage": "demos", "episodes": 1, "steps": 300, "wall_s": 6.0, "cpu_s": 3.0},
        # per-epoch 0.01 s per sample, 3 s of start-up whatever the size
        {"stage": "train", "n_train_samples": 100, "epoch_s": [1.0, 1.0], "wall_s": 5.0,
         "cpu_s": 2.5},
        {"stage": "train", "n_train_samples": 300, "epoch_s": [3.0, 3.0], "wall_s": 9.0,
         "cpu_s": 4.5},
        {"stage": "export", "wall_s": 4.0, "cpu_s": 2.0},
        {"stage": "serve_start", "wall_s": 1.0},
        {"stage": "eval_bundle", "wall_s": 20.0, "cpu_s": 10.0, "rollouts": 2},
    ]  # fmt: skip
    for r in rows:
        append_jsonl(out / "timings.jsonl", {"name": "x", "ok": True, **r})
    for _ in range(2):
        append_jsonl(out / "rollouts.jsonl", {"task": "spatula", "wall_s": 5.0, "sim_time_s": 10})
    u = unit_costs(out)
    assert u["demo_startup_s"] == pytest.approx(4.0) and u["demo_s_per_episode"] == pytest.approx(2)
    assert u["steps_per_episode"] == pytest.approx(300.0)
    assert u["train_epoch_s_per_sample"] == pytest.approx(0.01)
    assert u["train_overhead_s"] == pytest.approx(3.0) and u["rollout_s_per_sim_s"] == 0.5

    target = Preset(
        name="t", demos={"spatula": 4}, seeds=(0,), epochs=2, rollouts_per_seed=2,
        duration_s=2.0, ablation_rollouts_per_seed=2, latencies_ms=(0, 100),
    )  # fmt: skip
    est = estimate(out, target, step_stride=1)
    # demos: 2 start-ups + (6 train-visual + 4 t-SNE test-visual episodes) x 2 s
    assert est["stages_s"]["demos"] == pytest.approx(2 * 4.0 + 10 * 2.0)
    # 4 variants at 100 % (4 demos -> 960 samples) + scratch at 50 % (480) and 150 % (1440)
    assert est["counts"]["models"] == 6
    assert est["stages_s"]["train"] == pytest.approx(6 * 3.0 + 2 * 0.01 * (4 * 960 + 480 + 1440))
    assert est["stages_s"]["export"] == pytest.approx(24.0)
    n = est["counts"]["rollouts"]
    assert est["stages_s"]["eval"] == pytest.approx(6 * 1.0 + n * 2.0 * 0.5, abs=0.1)
    strided = estimate(out, target, step_stride=10)
    assert strided["stages_s"]["train"] == pytest.approx(18 + 2 * 0.01 * 5760 / 10, abs=0.05)
    cpu = estimate(out, target, step_stride=1, basis="cpu")
    assert cpu["stages_s"]["export"] == pytest.approx(12.0)
    assert cpu["unit_costs"]["rollout_s_per_sim_s"] == pytest.approx(0.5)  # 10 cpu s / 20 sim s
    with pytest.raises(ValueError, match="basis"):
        unit_costs(out, "gpu")


def test_estimate_scales_training_start_up_by_the_steps_a_run_loaded(tmp_path):
    """A run trained on every 10th step (plan.json) loaded 10 demonstration steps per training
    sample: its start-up cost per step is a tenth of the per-sample figure, and a target at the
    same stride gets back the measured time (the bug this catches tripled compact's estimate)."""
    from ht_service.evidence.estimate import estimate, unit_costs

    out = tmp_path / "strided"
    out.mkdir()
    (out / "plan.json").write_text(json.dumps({"train_step_stride_applied": 10}))
    # start-up 1 s + 0.002 s per loaded step; 0.01 s per sample-epoch, 2 epochs
    for n in (100, 200):
        wall = 2 * 0.01 * n + 1.0 + 0.002 * n * 10
        append_jsonl(
            out / "timings.jsonl",
            {"stage": "train", "name": f"r{n}", "ok": True, "n_train_samples": n,
             "epoch_s": [0.01 * n, 0.01 * n], "wall_s": wall},
        )  # fmt: skip
    u = unit_costs(out)
    assert u["train_stride_measured"] == 10
    assert u["train_overhead_s"] == pytest.approx(1.0)
    assert u["train_overhead_s_per_sample"] == pytest.approx(0.002)
    target = Preset(name="t", demos={"spatula": 4}, seeds=(0,), epochs=2, train_step_stride=10)
    est = estimate(out, target, step_stride=10)
    from ht_service.evidence.estimate import VAL_FRACTION

    # training steps of the 6 runs: 4 variants at 100 % (4 demos), scratch at 50 % and 150 %
    per_run = [(1 - VAL_FRACTION) * d * 300 for d in (4, 4, 4, 4, 2, 6)]
    want = sum(1.0 + 0.002 * s + 2 * 0.01 * s / 10 for s in per_run)
    assert est["stages_s"]["train"] == pytest.approx(want, abs=0.1)
