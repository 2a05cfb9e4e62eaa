"""The evidence run: demonstrations -> BYOL-A and in-domain AVID pretraining -> training ->
export -> serving -> rollouts (with audio controls) -> brackets -> t-SNE -> report, every stage
resumable.

Each stage calls the project's own commands (``ht sim demos``, ``ht train``, ``ht export``,
``ht policy tsne`` in subprocesses; BYOL-A through ``python -m ht_service.evidence.jobs byola``,
which is ``ht train-byola`` plus a window stride; ``uvicorn ht_service:app`` per bundle) and
skips what is already complete in OUT, so an interrupted run continues where it stopped:

- demonstrations: counted per task folder (stale ``*.partial`` files of a killed writer removed);
- BYOL-A / AVID / training: a run folder is complete when its ``training.json`` exists; a
  training run with only ``last.pt`` is continued with ``--resume``;
- export: a bundle is complete when its ``manifest.json`` exists;
- rollouts: one JSON line per rollout in ``rollouts.jsonl`` (appended and flushed one by one),
  keyed by (task, variant, seed, data %, setting, h, added latency, rollout seed, audio
  condition); keys already there are not run again;
- brackets: the scripted audio-only oracle and blind guess (``client.sim.brackets``) on the main
  comparison's rollout seeds, one JSON line each in ``brackets.jsonl``, keyed likewise.

OUT layout: ``plan.json``, ``timings.jsonl`` (one line per stage item: wall seconds and sizes),
``failures.jsonl``, ``rollouts.jsonl``, ``logs/``, ``demos/<task>/{all,d50,d100,d150,tsne}``,
``byola/<task>/``, ``avid/<task>/`` (in-domain AVID), ``runs/<task>/<variant>-d<pct>-s<seed>/``,
``bundles/...`` (same names), ``tsne/<task>.png``,
``report/`` (results.md, plots, CSV, summary.json).
"""

from __future__ import annotations

import json
import os
import re
import resource
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ht_service.evidence.presets import AUDIOSET_VARIANTS, VARIANT_SPECS, Preset

__all__ = ["EvalKey", "Pipeline", "RunItem", "read_jsonl"]

ROLLOUTS = "rollouts.jsonl"
BRACKETS = "brackets.jsonl"
TIMINGS = "timings.jsonl"
FAILURES = "failures.jsonl"


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """The JSON objects of a JSON-lines file; a torn last line (a killed writer) is skipped."""
    p = Path(path)
    if not p.is_file():
        return []
    out = []
    for line in p.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(obj, dict):
            out.append(obj)
    return out


def append_jsonl(path: Path, obj: dict[str, Any]) -> None:
    """Append one line and flush it to disk, so a killed run keeps every finished item."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(obj, sort_keys=True) + "\n")
        f.flush()
        os.fsync(f.fileno())


@dataclass(frozen=True)
class RunItem:
    """One trained model: task, variant, training seed and data size (% of the paper count)."""

    task: str
    variant: str
    seed: int
    data_pct: int = 100

    @property
    def name(self) -> str:
        return f"{self.variant}-d{self.data_pct}-s{self.seed}"


@dataclass(frozen=True)
class EvalKey:
    """One rollout of one model under one evaluation condition."""

    task: str
    variant: str
    seed: int
    data_pct: int
    setting: str
    h: int
    added_latency_ms: int
    rollout_seed: int
    audio: str = "real"  # "real" or one of presets.CONTROLS

    @property
    def run(self) -> RunItem:
        return RunItem(self.task, self.variant, self.seed, self.data_pct)

    def as_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "variant": self.variant,
            "seed": self.seed,
            "data_pct": self.data_pct,
            "setting": self.setting,
            "h": self.h,
            "added_latency_ms": self.added_latency_ms,
            "rollout_seed": self.rollout_seed,
            "audio": self.audio,
        }

    @classmethod
    def from_record(cls, r: dict[str, Any]) -> EvalKey:
        return cls(
            str(r["task"]), str(r["variant"]), int(r["seed"]), int(r["data_pct"]),
            str(r["setting"]), int(r["h"]), int(r["added_latency_ms"]), int(r["rollout_seed"]),
            str(r.get("audio", "real")),
        )  # fmt: skip


def trainer_supports(flag: str) -> bool:
    """Whether `ht train` accepts `flag` (the pipeline uses newer trainer options only where
    the installed trainer has them, and records which it used)."""
    from ht_service.cli import build_parser

    parser = build_parser()
    for action in parser._subparsers._group_actions:  # argparse has no public API for this
        train = getattr(action, "choices", {}).get("train")
        if train is not None:
            return any(flag in a.option_strings for a in train._actions)
    return False


def _avid_in(encoders: Path | None) -> bool:
    """Whether a converted encoders file (ht policy convert-weights) holds AVID audio weights."""
    if encoders is None:
        return False
    from safetensors import safe_open

    with safe_open(str(encoders), framework="np") as f:
        return any(k.startswith("audio_avid.") for k in f.keys())  # noqa: SIM118


class Pipeline:
    """Plans and runs the evidence pipeline for one preset into one OUT folder."""

    def __init__(
        self,
        preset: Preset,
        out: str | Path,
        *,
        encoders: str | Path | None = None,
        tasks: Iterable[str] | None = None,
        log: Callable[[str], None] | None = None,
        shard: tuple[int, int] = (0, 1),
        only_variants: Iterable[str] | None = None,
    ) -> None:
        i, n = (int(x) for x in shard)
        if not (n >= 1 and 0 <= i < n):
            raise ValueError(f"shard must be i/n with 0 <= i < n, got {i}/{n}")
        self.shard = (i, n)
        self.preset = preset
        self.out = Path(out).resolve()
        self.encoders = Path(encoders).resolve() if encoders else None
        if self.encoders is not None and not self.encoders.is_file():
            raise FileNotFoundError(f"encoders file {str(encoders)!r} does not exist")
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        known = list(preset.demos)
        chosen = list(tasks) if tasks is not None else known
        bad = [t for t in chosen if t not in known]
        if bad or not chosen:
            raise ValueError(f"tasks must be a subset of {known}, got {chosen}")
        self.tasks = tuple(chosen)
        self.has_avid = False
        if self.encoders is not None:
            if preset.model_config != "paper":
                self.log(
                    f"[evidence] --encoders ignored: the {preset.name!r} preset trains the "
                    f"{preset.model_config!r} config, and pretrained weights fit only the paper "
                    "network"
                )
                self.encoders = None
            else:
                self.has_avid = _avid_in(self.encoders)
        self.variants = tuple(preset.variants) + (AUDIOSET_VARIANTS if self.has_avid else ())
        # "Ours": AudioSet AVID when its weights are given, else in-domain AVID
        self.reference = next(
            (v for v in ("avid", "avid_id", "scratch") if v in self.variants), "vision_only"
        )
        self.mlp_variant = {"avid": "mlp_fusion", "avid_id": "mlp_id"}.get(self.reference)
        # train / export / eval only these (the plan keeps every variant): lets the variants
        # that need no pretraining start while the pretraining of the others still runs
        self.only_variants = None if only_variants is None else tuple(only_variants)
        if self.only_variants is not None:
            bad = [v for v in self.only_variants if v not in self.variants]
            if bad or not self.only_variants:
                raise ValueError(f"variants must be a subset of {self.variants}, got {bad}")
        self._last_cpu_s: float | None = None
        self.step_stride = 1
        if preset.train_step_stride > 1:
            if trainer_supports("--step-stride"):
                self.step_stride = preset.train_step_stride
            else:
                self.log(
                    f"[evidence] the preset asks for a training step stride of "
                    f"{preset.train_step_stride}, but `ht train` has no --step-stride: training "
                    "on every step (slower; docs/evidence.md)"
                )

    def _mine(self, items: Iterable[Any]) -> list[Any]:
        """This process's share of a stage's items (`--shard i/n`: every n-th from the i-th),
        so n processes on one OUT folder split a stage between them; with `only_variants`,
        only the items of those variants."""
        i, n = self.shard
        keep = self.only_variants

        def variant(x: Any) -> str | None:
            x = x[0] if isinstance(x, tuple) else x
            return getattr(x, "variant", None)

        items = [x for x in items if keep is None or variant(x) in (None, *keep)]
        return [x for k, x in enumerate(items) if k % n == i]

    # -- the plan ------------------------------------------------------------------------------
    def ablation_tasks(self) -> tuple[str, ...]:
        abl = self.preset.ablation_tasks
        return self.tasks if abl is None else tuple(t for t in self.tasks if t in abl)

    def run_items(self) -> list[RunItem]:
        p = self.preset
        items = [RunItem(t, v, s) for t in self.tasks for v in self.variants for s in p.seeds]
        for t in self.ablation_tasks():
            for pct in p.data_pcts:
                if pct != 100:
                    items += [RunItem(t, self.reference, s, pct) for s in p.ablation_seeds]
        return items

    def eval_keys(self) -> list[EvalKey]:
        """Every rollout of the run: the main comparison, then the ablations (their baseline
        cells share keys with the main comparison, so they are run once)."""
        p = self.preset
        keys: list[EvalKey] = []
        for t in self.tasks:
            for v in self.variants:
                for s in p.seeds:
                    for st in p.settings:
                        for k in range(p.rollouts_per_seed):
                            keys.append(EvalKey(t, v, s, 100, st, p.main_h, 0, p.eval_seed(s, k)))
        ref = self.reference
        for t in self.ablation_tasks():
            for s in p.ablation_seeds:
                for st in p.ablation_settings:
                    for k in range(p.ablation_rollouts_per_seed):
                        rs = p.eval_seed(s, k)
                        for pct in p.data_pcts:
                            keys.append(EvalKey(t, ref, s, pct, st, p.main_h, 0, rs))
                        for h in p.h_values:
                            keys.append(EvalKey(t, ref, s, 100, st, h, 0, rs))
                        for lat in p.latencies_ms:
                            keys.append(EvalKey(t, ref, s, 100, st, p.main_h, int(lat), rs))
                        if self.mlp_variant in self.variants:
                            keys.append(EvalKey(t, self.mlp_variant, s, 100, st, p.main_h, 0, rs))
        for t in self.tasks:
            for c in p.controls:
                for s in p.seeds:
                    for st in p.control_settings:
                        for k in range(p.n_control_rollouts):
                            rs = p.eval_seed(s, k)
                            keys.append(EvalKey(t, ref, s, 100, st, p.main_h, 0, rs, c))
        seen: set[EvalKey] = set()
        unique = []
        for key in keys:
            if key not in seen:
                seen.add(key)
                unique.append(key)
        return unique

    def plan(self) -> dict[str, Any]:
        return {
            "preset": self.preset.to_dict(),
            "tasks": list(self.tasks),
            "variants": list(self.variants),
            "reference_variant": self.reference,
            "pretrained_weights": str(self.encoders) if self.encoders else None,
            "avid_weights": self.has_avid,
            "n_models": len(self.run_items()),
            "n_rollouts": len(self.eval_keys()),
            "train_step_stride_applied": self.step_stride,
            "git_commit": _git_commit(),
        }

    # -- paths -----------------------------------------------------------------------------------
    def demos_dir(self, task: str, sub: str = "all") -> Path:
        return self.out / "demos" / task / sub

    def run_dir(self, item: RunItem) -> Path:
        return self.out / "runs" / item.task / item.name

    def bundle_dir(self, item: RunItem) -> Path:
        return self.out / "bundles" / item.task / item.name

    def byola_dir(self, task: str) -> Path:
        return self.out / "byola" / task

    def avid_dir(self, task: str) -> Path:
        return self.out / "avid" / task

    def donor_files(self, task: str, setting: str) -> list[Path]:
        """Expert episodes whose audio the "shuffled" control plays instead of a rollout's own:
        the demonstrations of that visual setting (train: the training demonstrations; test:
        the t-SNE episodes recorded in the test setting), hidden geometries the rollout seeds
        never use."""
        sub = "all" if setting == "train" else "tsne_test_src"
        return sorted(self.demos_dir(task, sub).glob("*.h5"))

    # -- plumbing --------------------------------------------------------------------------------
    def _timing(self, stage: str, name: str, wall_s: float, ok: bool, **extra: Any) -> None:
        append_jsonl(
            self.out / TIMINGS,
            {"stage": stage, "name": name, "wall_s": round(wall_s, 3), "ok": ok,
             "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
             "load1": round(os.getloadavg()[0], 2),
             **({"shard": "{}/{}".format(*self.shard)} if self.shard[1] > 1 else {}), **extra},
        )  # fmt: skip

    def _fail(self, stage: str, name: str, error: str) -> None:
        self.log(f"[evidence] FAILED {stage} {name}: {error}")
        append_jsonl(self.out / FAILURES, {"stage": stage, "name": name, "error": error[-2000:]})

    def _ht(
        self,
        args: list[str],
        log_name: str,
        module: str = "ht_service.cli",
        prefix: list[str] | None = None,
    ) -> tuple[bool, float, str]:
        """Run `ht ARGS` (or `python -m MODULE PREFIX ARGS`) in a subprocess, its output in
        logs/<log_name>.log."""
        args = [*(prefix or []), *args]
        env = dict(os.environ)
        env.setdefault("MUJOCO_GL", "osmesa")
        threads = str(self.preset.threads)
        env["OMP_NUM_THREADS"] = threads
        log_path = self.out / "logs" / f"{log_name}.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        cpu0 = _cpu_children()
        with open(log_path, "ab") as f:
            f.write(f"$ ht {' '.join(args)}\n".encode())
            f.flush()
            rc = subprocess.call(
                [sys.executable, "-m", module, *args],
                stdout=f, stderr=subprocess.STDOUT, env=env,
            )  # fmt: skip
        wall = time.monotonic() - t0
        self._last_cpu_s = round(_cpu_children() - cpu0, 3)
        tail = log_path.read_text(errors="replace")[-1500:]
        return rc == 0, wall, tail

    # -- stages ----------------------------------------------------------------------------------
    def stage_plan(self, replan: bool = False) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / "plan.json"
        plan = self.plan()
        if path.exists() and not replan:
            old = json.loads(path.read_text())
            if old.get("preset") != plan["preset"] or old.get("variants") != plan["variants"]:
                changed = sorted(
                    k
                    for k in set(plan["preset"]) | set(old.get("preset") or {})
                    if (old.get("preset") or {}).get(k) != plan["preset"].get(k)
                )
                if old.get("variants") != plan["variants"]:
                    changed.append("variants")
                raise ValueError(
                    f"{self.out} holds a run made with other settings (preset "
                    f"{old.get('preset', {}).get('name')!r}; differs in {changed}): use another "
                    "--out, or --replan to continue it with the new settings, keeping its "
                    "finished items"
                )
        plan["started"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        plan["command"] = " ".join(sys.argv)
        path.write_text(json.dumps(plan, indent=2))

    def stage_demos(self) -> None:
        p = self.preset
        for task in self._mine(self.tasks):
            self._demos(task, "train", self.demos_dir(task), p.max_demos(task), first_seed=0)
            all_files = sorted(self.demos_dir(task).glob("*.h5"))
            for pct in p.data_pcts:
                self._link_subset(
                    self.demos_dir(task, f"d{pct}"), all_files[: p.n_demos(task, pct)]
                )
            # t-SNE: expert episodes in both visual settings (test seeds never used in training)
            n = p.tsne_episodes_per_setting
            tsne_test = self.demos_dir(task, "tsne_test_src")
            self._demos(task, "test", tsne_test, n, first_seed=5000)
            self._link_subset(
                self.demos_dir(task, "tsne"),
                all_files[:n] + sorted(tsne_test.glob("*.h5"))[:n],
            )

    def _demos(self, task: str, setting: str, folder: Path, n: int, first_seed: int) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        for stale in folder.glob("*.partial"):
            stale.unlink()
        for _attempt in range(4):  # the expert may fail a seed: top up with further seeds
            have = sorted(folder.glob("*.h5"))
            missing = n - len(have)
            if missing <= 0:
                return
            seeds = [int(m.group(1)) for f in have if (m := re.search(r"_(\d+)\.h5$", f.name))]
            start = max(seeds) + 1 if seeds else first_seed
            h, w = self.preset.render
            args = ["sim", "demos", "--task", task, "-n", str(missing), "--out", str(folder),
                    "--setting", setting, "--seed", str(start), "--render", f"{h}x{w}"]  # fmt: skip
            ok, wall, tail = self._ht(args, f"demos-{task}-{setting}")
            self._timing("demos", f"{task}/{setting}", wall, ok, cpu_s=self._last_cpu_s,
                         episodes=missing, render=f"{h}x{w}",
                         steps=_count_steps(folder))  # fmt: skip
            if not ok:
                self._fail("demos", f"{task}/{setting}", tail)
                raise RuntimeError(f"ht sim demos failed for {task}; see logs/demos-{task}.log")
        if len(list(folder.glob("*.h5"))) < n:
            raise RuntimeError(f"could not write {n} successful demonstrations for {task}")

    @staticmethod
    def _link_subset(folder: Path, files: list[Path]) -> None:
        """A folder of relative symlinks to `files` (the data-size ablation's subsets)."""
        folder.mkdir(parents=True, exist_ok=True)
        wanted = {f.name for f in files}
        for old in folder.iterdir():
            if old.name not in wanted:
                old.unlink()
        for f in files:
            link = folder / f.name
            if not link.exists():
                link.symlink_to(os.path.relpath(f, folder))

    def stage_byola(self) -> None:
        if "byola" not in self.variants:
            return
        p = self.preset
        for task in self._mine(self.tasks):
            out = self.byola_dir(task)
            if (out / "training.json").exists():
                continue
            args = ["--episodes", str(self.demos_dir(task, "d100")), "--out", str(out),
                    "--config", p.model_config, "--threads", str(p.threads),
                    "--window-stride", str(p.byola_window_stride)]  # fmt: skip
            if p.byola_epochs:
                args += ["--epochs", str(p.byola_epochs)]
            if p.byola_batch_size:
                args += ["--batch-size", str(p.byola_batch_size)]
            ok, wall, tail = self._ht(
                args, f"byola-{task}", module="ht_service.evidence.jobs", prefix=["byola"]
            )
            rec = _read_json(out / "training.json")
            self._timing("byola", task, wall, ok, cpu_s=self._last_cpu_s,
                         windows=rec.get("windows"), epochs=rec.get("epochs"))  # fmt: skip
            if not ok:
                self._fail("byola", task, tail)

    def stage_avid(self) -> None:
        """In-domain AVID (`ht pretrain avid`) per task, on its 100 % demonstrations plus
        `avid_play_episodes` unlabelled play episodes (`ht sim play`)."""
        if not any(VARIANT_SPECS[v][1] == "in-domain" for v in self.variants):
            return
        p = self.preset
        for task in self._mine(self.tasks):
            out = self.avid_dir(task)
            if (out / "training.json").exists():
                continue
            src = self.demos_dir(task, "d100")
            if p.avid_play_episodes > 0:
                play = self.demos_dir(task, "play")
                self._play(task, play, p.avid_play_episodes)
                src = self.demos_dir(task, "avid_src")
                self._link_subset(
                    src, sorted(self.demos_dir(task, "d100").glob("*.h5")) + sorted(
                        play.glob("*.h5"))
                )  # fmt: skip
            args = ["pretrain", "avid", "--episodes", str(src), "--out", str(out),
                    "--config", p.avid_config, "--threads", str(p.threads), "--no-progress",
                    *p.avid_args]  # fmt: skip
            if p.avid_epochs:
                args += ["--epochs", str(p.avid_epochs)]
            if (out / "last.pt").exists():
                args.append("--resume")
            self.log(f"[evidence] pretrain avid {task}")
            ok, wall, tail = self._ht(args, f"avid-{task}")
            rec = _read_json(out / "training.json")
            self._timing("avid", task, wall, ok, cpu_s=self._last_cpu_s,
                         clips=rec.get("n_train_clips"), epochs=rec.get("epochs_completed"),
                         retrieval_before=rec.get("retrieval_before"),
                         retrieval_after=rec.get("retrieval_after"))  # fmt: skip
            if not ok:
                self._fail("avid", task, tail)

    def _play(self, task: str, folder: Path, n: int) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        for stale in folder.glob("*.partial"):
            stale.unlink()
        missing = n - len(list(folder.glob("*.h5")))
        if missing <= 0:
            return
        h, w = self.preset.render
        args = ["sim", "play", "--task", task, "-n", str(n), "--out", str(folder),
                "--seed", "20000", "--render", f"{h}x{w}"]  # fmt: skip
        ok, wall, tail = self._ht(args, f"play-{task}")
        self._timing("play", task, wall, ok, cpu_s=self._last_cpu_s, episodes=missing)
        if not ok:
            self._fail("play", task, tail)
            raise RuntimeError(f"ht sim play failed for {task}; see logs/play-{task}.log")

    def stage_train(self) -> None:
        p = self.preset
        for item in self._mine(self.run_items()):
            out = self.run_dir(item)
            if (out / "training.json").exists():
                continue
            train_variant, weights = VARIANT_SPECS[item.variant]
            byola = self.byola_dir(item.task) / "byola.pt"
            in_domain = self.avid_dir(item.task) / "encoders.safetensors"
            if weights == "byola" and not byola.exists():
                self._fail("train", f"{item.task}/{item.name}", "no BYOL-A weights (byola stage)")
                continue
            if weights == "in-domain" and not in_domain.exists():
                self._fail("train", f"{item.task}/{item.name}", "no in-domain AVID weights "
                           "(avid stage)")  # fmt: skip
                continue
            episodes = self.demos_dir(item.task, f"d{item.data_pct}")
            args = ["train", "--episodes", str(episodes), "--out", str(out),
                    "--config", p.model_config, "--variant", train_variant,
                    "--seed", str(item.seed), "--no-progress",
                    "--threads", str(p.threads)]  # fmt: skip
            for flag, value in (("--epochs", p.epochs), ("--batch-size", p.batch_size),
                                ("--lr", p.lr), ("--patience", p.patience)):  # fmt: skip
                if value is not None:
                    args += [flag, str(value)]
            if self.step_stride > 1:
                args += ["--step-stride", str(self.step_stride)]
            if weights == "in-domain":
                # the run's own AVID audio; with a converted AudioSet/R3M file as well, its
                # audio part would clash, so in-domain rows keep a random vision encoder
                args += ["--encoders", str(in_domain)]
            elif self.encoders is not None:
                args += ["--encoders", str(self.encoders)]
            if weights == "byola":
                args += ["--byola", str(byola)]
            if (out / "last.pt").exists():
                args.append("--resume")
            self.log(f"[evidence] train {item.task}/{item.name}")
            ok, wall, tail = self._ht(args, f"train-{item.task}-{item.name}")
            rec = _read_json(out / "training.json")
            epoch_s = [m.get("time_s") for m in _read_metrics(out)]
            self._timing("train", f"{item.task}/{item.name}", wall, ok, cpu_s=self._last_cpu_s,
                         n_train_samples=rec.get("n_train_samples"),
                         epochs=rec.get("epochs_completed"),
                         epoch_s=[e for e in epoch_s if e is not None])  # fmt: skip
            if not ok:
                self._fail("train", f"{item.task}/{item.name}", tail)

    def stage_export(self) -> None:
        for item in self._mine(self.run_items()):
            run, bundle = self.run_dir(item), self.bundle_dir(item)
            if (bundle / "manifest.json").exists() or not (run / "training.json").exists():
                continue
            args = ["export", str(run), "--out", str(bundle), "--force"]
            ok, wall, tail = self._ht(args, f"export-{item.task}-{item.name}")
            self._timing("export", f"{item.task}/{item.name}", wall, ok, cpu_s=self._last_cpu_s)
            if not ok:
                self._fail("export", f"{item.task}/{item.name}", tail)

    def stage_eval(self) -> None:
        from ht_service.evidence.rollout import rollout
        from ht_service.evidence.server import ServedBundle

        os.environ.setdefault("MUJOCO_GL", "osmesa")
        done = {EvalKey.from_record(r) for r in read_jsonl(self.out / ROLLOUTS) if "task" in r}
        pending: dict[RunItem, list[EvalKey]] = {}
        for key in self.eval_keys():
            if key not in done:
                pending.setdefault(key.run, []).append(key)
        if not pending:
            return
        from client.sim.tasks import make_task

        tasks: dict[str, Any] = {}
        try:
            for item, keys in self._mine(list(pending.items())):
                bundle = self.bundle_dir(item)
                if not (bundle / "manifest.json").exists():
                    self._fail("eval", f"{item.task}/{item.name}", "no bundle (train/export)")
                    continue
                if item.task not in tasks:
                    tasks[item.task] = make_task(item.task, render_size=tuple(self.preset.render))
                task = tasks[item.task]
                self.log(f"[evidence] eval {item.task}/{item.name}: {len(keys)} rollouts")
                t_bundle, cpu_bundle = time.monotonic(), _cpu_self() + _cpu_children()
                n_done = 0
                try:
                    with ServedBundle(
                        bundle,
                        log_path=self.out / "logs" / f"serve-{item.task}-{item.name}.log",
                        threads=1,
                    ) as srv:
                        self._timing("serve_start", f"{item.task}/{item.name}", srv.startup_s, True)
                        for key in keys:
                            self._one_rollout(rollout, task, srv.url, key)
                            n_done += 1
                except Exception as exc:  # one broken bundle must not end the whole run
                    self._fail("eval", f"{item.task}/{item.name}", repr(exc))
                # client + server CPU (the server's is counted once it has exited)
                cpu = _cpu_self() + _cpu_children() - cpu_bundle
                self._timing(
                    "eval_bundle", f"{item.task}/{item.name}", time.monotonic() - t_bundle,
                    n_done == len(keys), rollouts=n_done, cpu_s=round(cpu, 3),
                )  # fmt: skip
        finally:
            for task in tasks.values():
                task.close()

    def _one_rollout(self, rollout: Callable, task: Any, url: str, key: EvalKey) -> None:
        donors = self.donor_files(key.task, key.setting) if key.audio == "shuffled" else None
        r = rollout(
            task, key.rollout_seed, key.setting, url, h=key.h,
            added_latency_ms=key.added_latency_ms, duration_s=self.preset.duration_s,
            audio=key.audio, donors=donors,
        )  # fmt: skip
        m = r.get("metrics", {})
        record = {
            **key.as_dict(),
            "success": bool(r["success"]),
            "reward": float(r["reward"]),
            "steps": r.get("steps"),
            "sim_time_s": r.get("sim_time_s"),
            "wall_s": r.get("rollout_wall_s"),
            "latency_p50_s": m.get("latency_p50_s"),
            "rtt_wall_p50_ms": m.get("rtt_wall_p50_ms"),
            "rtt_wall_p95_ms": m.get("rtt_wall_p95_ms"),
            "audio_donor": r.get("audio_donor"),
            "executed": m.get("executed"),
            "dropped_due": m.get("dropped_due"),
            "dropped_late": m.get("dropped_late"),
            "starved_ticks": m.get("starved_ticks"),
            "stale_replies": m.get("stale_replies"),
            "peak_force_n": m.get("peak_force_n"),
            "safety_interventions": sum((m.get("safety_interventions") or {}).values()),
            "metrics": m,
            "preset": self.preset.name,
        }
        append_jsonl(self.out / ROLLOUTS, record)

    def stage_brackets(self) -> None:
        """The scripted brackets beside the learned variants: the audio-only oracle and the
        blind guess, on the main comparison's rollout seeds, through the task's safety layer
        (no camera: neither looks)."""
        p = self.preset
        done = {
            (r["task"], r["setting"], r["bracket"], r["rollout_seed"])
            for r in read_jsonl(self.out / BRACKETS)
            if "bracket" in r
        }
        todo = [
            (t, st, b, s, p.eval_seed(s, k))
            for t in self.tasks
            for st in p.settings
            for b in ("oracle", "blind")
            for s in p.seeds
            for k in range(p.rollouts_per_seed)
        ]
        todo = [x for x in todo if (x[0], x[1], x[2], x[4]) not in done]
        if not todo:
            return
        os.environ.setdefault("MUJOCO_GL", "osmesa")
        from client.sim.brackets import run_bracket_episode
        from client.sim.tasks import make_task

        tasks: dict[str, Any] = {}
        try:
            for t, st, b, s, rs in self._mine(todo):
                if t not in tasks:
                    tasks[t] = make_task(t, render_size=None)
                t0 = time.monotonic()
                r = run_bracket_episode(tasks[t], rs, st, b, duration_s=p.duration_s)
                append_jsonl(
                    self.out / BRACKETS,
                    {
                        "task": t, "setting": st, "bracket": b, "seed": s, "rollout_seed": rs,
                        "success": bool(r.success), "reward": float(r.reward),
                        "peak_force_n": r.metrics.get("peak_force_n"),
                        "belief_z": r.metrics.get("belief_z"), "true_z": r.metrics.get("true_z"),
                        "wall_s": round(time.monotonic() - t0, 3), "preset": p.name,
                    },
                )  # fmt: skip
                self._timing("brackets", f"{t}/{st}/{b}", time.monotonic() - t0, True)
        finally:
            for task in tasks.values():
                task.close()

    def stage_tsne(self) -> None:
        """`ht policy tsne` of the reference ("Ours") and of scratch (the same network with a
        randomly initialised audio encoder), seed 0 of each task: pretrained vs scratch."""
        p = self.preset
        which = [v for v in dict.fromkeys((self.reference, "scratch")) if v in self.variants]
        for task in self._mine(self.tasks):
            for variant in which:
                png = self.out / "tsne" / f"{task}-{variant}.png"
                run = self.run_dir(RunItem(task, variant, p.seeds[0]))
                if png.exists() or not (run / "training.json").exists():
                    continue
                png.parent.mkdir(parents=True, exist_ok=True)
                args = ["policy", "tsne", "--run", str(run), "--episodes",
                        str(self.demos_dir(task, "tsne")), "--out", str(png),
                        "--stride", str(p.tsne_stride)]  # fmt: skip
                ok, wall, tail = self._ht(args, f"tsne-{task}-{variant}")
                self._timing("tsne", f"{task}/{variant}", wall, ok, cpu_s=self._last_cpu_s)
                if not ok:
                    self._fail("tsne", f"{task}/{variant}", tail)

    STAGES = ("demos", "byola", "avid", "train", "export", "eval", "brackets", "tsne")

    def run(self, *, stages: Iterable[str] | None = None, replan: bool = False) -> None:
        chosen = tuple(stages) if stages is not None else self.STAGES
        bad = [s for s in chosen if s not in self.STAGES]
        if bad:
            raise ValueError(f"stages must be among {self.STAGES}, got {bad}")
        self.stage_plan(replan=replan)
        t_run, t_started = time.monotonic(), time.time()
        for stage in self.STAGES:
            if stage not in chosen:
                continue
            t0, started = time.monotonic(), time.time()
            self.log(f"[evidence] stage {stage}")
            getattr(self, f"stage_{stage}")()
            self._timing("stage", stage, time.monotonic() - t0, True, started=round(started, 1))
        # one row per invocation: a resumed run's report adds them up
        self._timing(
            "run", ",".join(s for s in self.STAGES if s in chosen), time.monotonic() - t_run, True,
            started=round(t_started, 1),
        )  # fmt: skip


def _cpu_children() -> float:
    """User + system CPU seconds of the finished child processes (subprocess jobs, servers)."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _cpu_self() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _git_commit() -> str | None:
    """The checkout's commit, for the record (None outside a git checkout)."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def _read_json(path: Path) -> dict[str, Any]:
    try:
        obj = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    return obj if isinstance(obj, dict) else {}


def _read_metrics(run: Path) -> list[dict[str, Any]]:
    return read_jsonl(run / "metrics.jsonl")


def _count_steps(folder: Path) -> int | None:
    """Control steps over the episodes of a folder (for the time estimate), or None."""
    try:
        from ht_service.episodes import EpisodeReader
    except ImportError:
        return None
    total = 0
    for f in sorted(folder.glob("*.h5")):
        try:
            with EpisodeReader(f) as r:
                total += len(r.step_times_s)
        except Exception:  # a broken file is the trainer's to report, not the estimate's
            continue
    return total
