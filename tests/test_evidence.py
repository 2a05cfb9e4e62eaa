"""The evidence pipeline: interval maths with published values, the plan (which
rollouts a preset runs, shared across variants and ablations), the report generated from
recorded per-rollout data, the simulated-latency wrapper, and a real uvicorn server started the
way the pipeline starts one. The full smoke run is not a test (minutes); docs/evidence.md."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import pytest

from ht_service.evidence.analysis import control_contrasts, primary_contrast, secondary_contrasts
from ht_service.evidence.pipeline import EvalKey, Pipeline, RunItem, append_jsonl, read_jsonl
from ht_service.evidence.presets import PRESETS, Preset, get_preset
from ht_service.evidence.report import cell, write_report
from ht_service.evidence.stats import (
    hierarchical_rate,
    holm,
    mean_std,
    paired_difference,
    seed_spread,
    wilson_interval,
)

REPO = Path(__file__).resolve().parents[1]
FOUR = ("vision_only", "scratch", "byola", "avid_id")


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


def test_hierarchical_interval_is_wider_than_wilson_when_seeds_differ():
    # the example: one variant's per-seed successes 5/7, 0/7, 2/7 on spatula
    per_seed = {0: [True] * 5 + [False] * 2, 1: [False] * 7, 2: [True] * 2 + [False] * 5}
    h = hierarchical_rate(per_seed)
    assert h["rate"] == pytest.approx(1 / 3) and h["seeds"] == 3 and h["n"] == 21
    lo, hi = wilson_interval(7, 21)  # treats the 21 rollouts as independent
    assert h["low"] == 0.0 and h["high"] > hi + 0.1  # the seed spread is in the interval
    assert lo > 0.15
    # identical seeds: only the rollout noise is left
    same = hierarchical_rate({s: [True, True, False, False] for s in range(5)})
    assert same["rate"] == 0.5 and 0.2 < same["low"] < 0.5 < same["high"] < 0.8
    assert hierarchical_rate({0: [True] * 4, 1: [True] * 4}) == {
        "rate": 1.0, "low": 1.0, "high": 1.0, "seeds": 2, "n": 8
    }  # fmt: skip
    with pytest.raises(ValueError, match="seed 1 has no rollouts"):
        hierarchical_rate({0: [True], 1: []})


def test_hierarchical_interval_covers_the_true_rate_where_wilson_does_not():
    # 300 simulated experiments: 5 training seeds whose success rates differ (Beta(1, 1.5)),
    # 4 rollouts each. The truth is the mean rate over seeds, 0.4.
    import numpy as np

    rng = np.random.default_rng(7)
    hits_h = hits_w = 0
    trials = 300
    for t in range(trials):
        p = rng.beta(1.0, 1.5, size=5)
        per_seed = {s: list(rng.random(4) < p[s]) for s in range(5)}
        h = hierarchical_rate(per_seed, reps=1000, seed=t)
        hits_h += h["low"] <= 0.4 <= h["high"]
        k = sum(sum(v) for v in per_seed.values())
        lo, hi = wilson_interval(int(k), 20)
        hits_w += lo <= 0.4 <= hi
    assert hits_h / trials >= 0.85  # percentile bootstrap with 5 seeds: near nominal
    assert hits_w / trials < hits_h / trials  # rollouts as independent: too narrow


def test_paired_difference_and_holm():
    # a wins on every pair, 5 seeds x 3 rollouts: the interval is [1, 1] and p is tiny
    win = {s: [(True, False)] * 3 for s in range(5)}
    d = paired_difference([win], reps=2000)
    assert (d["diff"], d["low"], d["high"]) == (1.0, 1.0, 1.0)
    assert d["p"] == pytest.approx(2 / 2001) and d["pairs"] == 15 and d["seeds"] == 5
    # identical outcomes: no difference, p = 1
    same = {s: [(True, True), (False, False)] for s in range(5)}
    d = paired_difference([same], reps=2000)
    assert (d["diff"], d["low"], d["high"], d["p"]) == (0.0, 0.0, 0.0, 1.0)
    # pooled over two strata (tasks): the mean of the task differences
    d = paired_difference([win, same], reps=2000)
    assert d["diff"] == 0.5 and d["strata"] == 2 and 0.0 < d["low"] <= 0.5 <= d["high"]
    # pairing matters: the same success counts, but b fails exactly where a fails
    paired = {s: [(True, True), (True, True), (False, False), (True, False)] for s in range(5)}
    assert paired_difference([paired])["low"] > 0  # every pair's difference is >= 0
    # Holm (1979): step-down, monotone, in the order given
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([]) == [] and holm([0.6]) == [0.6]
    with pytest.raises(ValueError, match="p values"):
        holm([1.5])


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
    assert pipe.variants == ("vision_only", "scratch", "byola", "avid_id", "frozen_id", "mlp_id")
    assert pipe.reference == "avid_id"  # no AudioSet weights: in-domain AVID is "Ours"
    items = pipe.run_items()
    # 2 tasks x 6 variants x 2 seeds, + spatula avid_id at 50 % and 150 % for seed 0
    assert len(items) == 24 + 2
    assert RunItem("spatula", "avid_id", 0, 150) in items
    assert RunItem("spoon", "avid_id", 0, 50) not in items
    keys = pipe.eval_keys()
    assert len(keys) == len(set(keys))
    main = [
        k
        for k in keys
        if k.data_pct == 100 and k.h == 2 and k.added_latency_ms == 0 and k.audio == "real"
    ]
    # every variant is evaluated on the same rollout seeds
    by_variant: dict[str, set] = {}
    for k in main:
        if k.rollout_seed < 10_000 + 1000 * k.seed + 3:
            by_variant.setdefault(k.variant, set()).add((k.task, k.seed, k.setting, k.rollout_seed))
    assert len({frozenset(v) for v in by_variant.values()}) == 1
    assert len(next(iter(by_variant.values()))) == 2 * 2 * 2 * 3
    # main 2x6x2x2x3 = 144; ablations on spatula/train/seed 0, 5 rollouts: baseline adds
    # 2 (k=3,4), data 50/150: 10, h=1/4: 10, +100 ms: 5, mlp_id: 2 -> 29; audio controls:
    # 2 tasks x 2 controls x 2 seeds x test visuals x 3 rollouts = 24, on the main seeds
    assert len(keys) == 144 + 29 + 24
    assert EvalKey("spatula", "avid_id", 0, 100, "train", 2, 100, 10_004) in keys
    controls = [k for k in keys if k.audio != "real"]
    assert {k.audio for k in controls} == {"shuffled", "no_contact"}
    assert {(k.variant, k.setting) for k in controls} == {("avid_id", "test")}
    assert {(k.task, k.seed, k.rollout_seed) for k in controls} <= {
        (k.task, k.seed, k.rollout_seed) for k in main
    }
    assert EvalKey.from_record({**controls[0].as_dict()}) == controls[0]
    old = {k: v for k, v in main[0].as_dict().items() if k != "audio"}  # an older record
    assert EvalKey.from_record(old) == main[0]
    assert not [k for k in keys if k.task == "spoon" and k.h != 2]
    assert pipe.preset.n_demos("spatula", 50) == 2 and pipe.preset.max_demos("spoon") == 9


def test_presets_are_consistent():
    smoke, compact, cpu, paper = (get_preset(n) for n in ("smoke", "compact", "cpu", "paper"))
    assert compact.demos == {"spatula": 40, "zipper": 50}  # the paper's flipping / zipping
    assert cpu.demos == paper.demos == {"spatula": 40, "spoon": 60, "zipper": 50}
    assert len(cpu.seeds) >= 5 and len(paper.seeds) >= 5  # the variance lives in the seeds
    assert paper.model_config == "paper" and paper.render == (480, 640)
    assert paper.avid_config == "paper" and paper.avid_play_episodes > 0
    assert smoke.seeds == (0,) and smoke.duration_s is not None
    assert set(PRESETS) == {"smoke", "compact", "cpu", "paper", "paper_probe"}
    probe = get_preset("paper_probe")  # the paper preset's parts, at the smallest counts
    assert (probe.model_config, probe.avid_config, probe.render) == ("paper", "paper", paper.render)
    for p in PRESETS.values():
        assert p.primary == ("avid_id", "vision_only", "test")  # fixed before any run
    with pytest.raises(ValueError, match="preset must be one of"):
        get_preset("huge")
    with pytest.raises(ValueError, match="data_pcts must include 100"):
        Preset(name="x", data_pcts=(50, 150))
    with pytest.raises(ValueError, match="tasks must be a subset"):
        Pipeline(smoke, "/tmp/unused-evidence", tasks=["zipping"], log=lambda _: None)
    with pytest.raises(ValueError, match="variants must include vision_only"):
        Preset(name="x", variants=("scratch", "avid"))
    with pytest.raises(ValueError, match="controls must be among"):
        Preset(name="x", controls=("reversed",))
    with pytest.raises(ValueError, match="shard"):
        Pipeline(smoke, "/tmp/unused-evidence", shard=(2, 2), log=lambda _: None)


def test_shards_split_every_stage_without_overlap(tmp_path):
    pre = _small_preset()
    a, b = (Pipeline(pre, tmp_path / "o", shard=(i, 2), log=lambda _: None) for i in (0, 1))
    items = Pipeline(pre, tmp_path / "o", log=lambda _: None).run_items()
    mine_a, mine_b = a._mine(items), b._mine(items)
    assert not set(mine_a) & set(mine_b) and sorted(mine_a + mine_b, key=items.index) == items
    assert abs(len(mine_a) - len(mine_b)) <= 1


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
        "rtt_wall_p50_ms": 12.5 if key.added_latency_ms == 0 else 13.5,
        "rtt_wall_p95_ms": 20.0,
        "executed": 290 - key.added_latency_ms // 10,
        "starved_ticks": key.added_latency_ms // 10,
        "preset": "compact",
        "metrics": {"peak_force_n": 20.0},
    }


def _outcome(key: EvalKey) -> tuple[bool, float]:
    """A made-up but fixed world: audio variants succeed on 2 of 3 main rollouts per seed
    (all of them on the train visuals for seed 1), vision-only never; h=1 always fails, and so
    does every rollout with shuffled or contact-free audio (a policy that listens)."""
    k = key.rollout_seed % 1000
    if key.variant == "vision_only" or key.h == 1 or key.audio != "real":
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
    # the same key run twice (two processes over one folder): the report counts the first
    first = pipe.eval_keys()[0]
    append_jsonl(out / "rollouts.jsonl", _record(first, not _outcome(first)[0], 0.0))
    for seed, loss in ((0, 0.1), (1, 0.3)):  # two trained models' records
        run = out / "runs" / "spatula" / f"scratch-d100-s{seed}"
        run.mkdir(parents=True)
        (run / "training.json").write_text(json.dumps({"best_val_loss": loss}))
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


def _h(per_seed: dict) -> str:
    h = hierarchical_rate(per_seed)
    return f"{100 * h['rate']:.1f} [{100 * h['low']:.1f}, {100 * h['high']:.1f}]"


def test_report_tables_from_recorded_rollouts(recorded_run, tmp_path):
    md_path = write_report(recorded_run, report_md=tmp_path / "pub" / "results.md")
    md = md_path.read_text()
    assets = md_path.parent / "results"
    two_of_three = [True, True, False]
    # scratch, spatula, test visuals: seeds 0 and 1 each 2/3; reward per seed (.9+.9+.2)/3
    cell_test = _h({0: two_of_three, 1: two_of_three})
    assert f"| spatula | test | scratch | 6 | {cell_test} | 2/3 2/3 | 0.667 |" in md
    # train visuals: seed 0 2/3, seed 1 3/3 -> the mean of the seed rates, 83.3; the extra
    # ablation rollouts of avid_id seed 0 (k = 3, 4) are not in the main table
    cell_train = _h({0: two_of_three, 1: [True] * 3})
    assert cell_train.startswith("83.3 [")
    assert f"| spatula | train | avid_id | 6 | {cell_train} | 2/3 3/3 |" in md
    assert "| spatula | test | vision_only | 6 | 0.0 [0.0, 0.0] | 0/3 0/3 | 0.100 |" in md
    # the paper's Table I beside it, with the in-domain row as "Ours"
    assert f"| Ours (in-domain AVID) | 50.0 | 78.1 | 88.9 | {cell_test} | {cell_test} |" in md
    assert "| Ours (AudioSet AVID) | - | - | - | no AudioSet weights | no AudioSet weights |" in md
    assert re.search(r"\| Vision-Only \| 0\.0 \| 28\.1 \| 44\.4 \| 0\.0 \[", md)
    # the primary contrast: avid_id - vision_only on test visuals, pooled over both tasks
    m = re.search(r"pooled over spatula, spoon .*?\*\*\+66\.7 points \[([+-][\d.]+), ", md)
    assert m and float(m.group(1)) > 0
    assert "**avid_id beats vision_only**" in md
    # secondary contrasts, Holm-adjusted: scratch vs vision-only per task and setting
    row = re.search(r"\| spoon \| test \| scratch - vision_only \| \+66\.7 \[.*?\] \| ([\d.]+) \| "
                    r"([\d.]+) \| (yes|no) \|", md)  # fmt: skip
    assert row and float(row.group(2)) >= float(row.group(1))  # adjusted >= raw
    assert "| spatula | test | avid_id - scratch | +0.0 [+0.0, +0.0] | 1.000 | 1.000 | no |" in md
    # audio controls: the listening policy drops to 0 with shuffled / contact-free audio
    assert "## Audio controls" in md
    assert f"| spatula | test | avid_id, real audio | 6 | {cell_test} | 2/3 2/3 | - |" in md
    assert re.search(r"\| spatula \| test \| avid_id, shuffled \| 6 \| 0\.0 \[0\.0, 0\.0\] \| "
                     r"0/3 0/3 \| \+66\.7 \[", md)  # fmt: skip
    assert "| spatula | test | avid_id, no contact | 6 |" in md
    # ablations (spatula, train, seed 0, 5 rollouts): h = 1 fails always; the main setting
    # succeeds at k = 0, 1, 3, 4: paired -80 points, interval below zero
    assert re.search(r"\| executed steps h \| h=1 \| 5 \| 0\.0 \[0\.0, 43\.4\] \| 0\.100 \| "
                     r"-80\.0 \[-[\d.]+, -[\d.]+\]\* \|", md)  # fmt: skip
    lo, hi = wilson_interval(4, 5)
    assert (
        f"| executed steps h | h=2 | 5 | 80.0 [{100 * lo:.1f}, {100 * hi:.1f}] | 0.760 | (main) |"
        in md
    )
    assert "Resolved at this number of rollouts: executed steps h h=1." in md
    # the latency ablation with the executor's counters and wall-clock round trips
    assert "**spatula: serving latency in detail.**" in md
    assert "| +0 ms | 5 | 80.0 | 100.0 | 0.0 | 0.0 | 12.5 | 20.0 |" in md
    assert "| +100 ms | 5 | 80.0 | 96.6 | 3.4 | 0.0 | 13.5 | 20.0 |" in md
    # stage totals and the end-to-end time of the invocations
    assert "| **all stages** | - | - | **60** (1.0 min) |" in md
    assert "End to end: 1.1 min of `ht evidence run` in 2 invocation(s) (stages eval, train)" in md
    assert "| added serving latency | +100 ms | 5 |" in md
    assert "| fusion | MLP | 5 |" in md
    assert "| data size | 150 % | 5 |" in md
    assert "What differs from the paper and why" in md
    assert "- tsne spoon: last" in md  # failures are listed
    for name in ("success.png", "reward.png", "ablations.png", "tsne_spatula.png"):
        assert (assets / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"results/{name}" in md
    # the raw data beside it
    with open(assets / "rollouts.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 197 and {"task", "variant", "success", "reward", "audio"} <= set(rows[0])
    assert len(read_jsonl(assets / "rollouts.jsonl")) == 197
    summary = json.loads((assets / "summary.json").read_text())
    cell_ = next(
        c
        for c in summary["main"]
        if (c["task"], c["setting"], c["variant"]) == ("spatula", "train", "avid_id")
    )
    assert cell_["n"] == 6 and cell_["successes"] == 5 and cell_["seeds"] == 2
    assert summary["primary"]["diff"] == pytest.approx(2 / 3)
    assert {c["control"] for c in summary["controls"]} == {"shuffled", "no_contact"}
    assert "| scratch | 0.2000 ± 0.1414 (2) |" in md  # offline: the mean of two seeds
    assert "| vision_only | - |" in md
    assert summary["val_loss"] == {"spatula/scratch": [0.1, 0.3]}
    assert "not evidence" not in md  # only the smoke preset carries the warning


def test_smoke_report_is_labelled_and_all_failures_say_nothing(tmp_path):
    out = tmp_path / "smoke"
    pipe = Pipeline(PRESETS["smoke"], out, tasks=["spatula"], log=lambda _: None)
    pipe.stage_plan()
    for key in pipe.eval_keys():
        append_jsonl(out / "rollouts.jsonl", _record(key, False, 0.0))
    md = write_report(out).read_text()
    assert "a pipeline check, not evidence" in md
    assert "**not resolved**" in md  # every rollout failed: the primary contrast is 0 [0, 0]
    assert (out / "report" / "results" / "success.png").exists()


def test_cell_and_contrasts_on_hand_made_records():
    recs = [
        {"task": "t", "setting": "test", "variant": v, "seed": s, "rollout_seed": 100 + k,
         "success": bool(o), "reward": float(o), "audio": "real"}
        for v, per_seed in (("vision_only", [[0, 0], [1, 0]]), ("avid_id", [[1, 1], [1, 0]]),
                            ("scratch", [[1, 0], [0, 0]]))
        for s, outs in enumerate(per_seed)
        for k, o in enumerate(outs)
    ]  # fmt: skip
    c = cell([r for r in recs if r["variant"] == "avid_id"])
    assert c["n"] == 4 and c["successes"] == 3 and c["seeds"] == 2
    assert c["reward_seed_mean"] == pytest.approx(0.75) and c["seed_std"] == pytest.approx(
        0.354, abs=1e-3
    )
    p = primary_contrast(recs, ("avid_id", "vision_only", "test"), ["t"])
    assert p["diff"] == pytest.approx(0.5) and p["pairs"] == 4 and p["tasks"] == ["t"]
    # pairs are matched by (seed, rollout seed): seed 1's rollout 101 is a tie (0, 0)
    assert primary_contrast(recs, ("avid_id", "vision_only", "train"), ["t"]) is None
    rows = secondary_contrasts(recs, ["vision_only", "scratch", "avid_id"], "avid_id")
    got = {(r["variant"], r["versus"]): r for r in rows}
    assert set(got) == {("scratch", "vision_only"), ("avid_id", "vision_only"),
                        ("avid_id", "scratch")}  # fmt: skip
    assert got[("avid_id", "scratch")]["diff"] == pytest.approx(0.5)
    assert all(r["p_holm"] >= r["p"] for r in rows) and not any(r["resolved"] for r in rows)
    ctrl = [dict(r, audio="shuffled", success=False) for r in recs if r["variant"] == "avid_id"]
    (row,) = control_contrasts(recs + ctrl, recs, "avid_id")
    assert row["control"] == "shuffled" and row["diff"] == pytest.approx(0.75)
    assert row["real"]["successes"] == 3 and row["controlled"]["successes"] == 0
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
        duration_s=2.0, ablation_rollouts_per_seed=2, latencies_ms=(0, 100), variants=FOUR,
    )  # fmt: skip
    est = estimate(out, target, step_stride=1)
    # demos: 2 start-ups + (6 train-visual + 4 t-SNE test-visual episodes) x 2 s
    assert est["stages_s"]["demos"] == pytest.approx(2 * 4.0 + 10 * 2.0)
    # 4 variants at 100 % (4 demos -> 960 samples) + avid_id at 50 % (480) and 150 % (1440)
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
    target = Preset(
        name="t", demos={"spatula": 4}, seeds=(0,), epochs=2, train_step_stride=10, variants=FOUR
    )
    est = estimate(out, target, step_stride=10)
    from ht_service.evidence.estimate import VAL_FRACTION

    # training steps of the 6 runs: 4 variants at 100 % (4 demos), avid_id at 50 % and 150 %
    per_run = [(1 - VAL_FRACTION) * d * 300 for d in (4, 4, 4, 4, 2, 6)]
    want = sum(1.0 + 0.002 * s + 2 * 0.01 * s / 10 for s in per_run)
    assert est["stages_s"]["train"] == pytest.approx(want, abs=0.1)


def test_a_variant_subset_trains_only_those_and_keeps_the_plan(tmp_path):
    pre = _small_preset()
    full = Pipeline(pre, tmp_path / "o", log=lambda _: None)
    some = Pipeline(pre, tmp_path / "o", only_variants=["scratch", "vision_only"],
                    log=lambda _: None)  # fmt: skip
    assert some.plan()["n_models"] == full.plan()["n_models"]  # the plan is the whole run
    mine = some._mine(full.run_items())
    assert mine and {i.variant for i in mine} == {"scratch", "vision_only"}
    assert some._mine(["spatula", "spoon"]) == ["spatula", "spoon"]  # tasks are not filtered
    with pytest.raises(ValueError, match="variants must be a subset"):
        Pipeline(pre, tmp_path / "o", only_variants=["avid"], log=lambda _: None)
