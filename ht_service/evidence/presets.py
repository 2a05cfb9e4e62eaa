"""Presets: how big a run of the evidence pipeline is. Every count of the run is a field here.

- ``smoke``: the whole pipeline end to end in minutes (tiny model, a handful of demonstrations,
  one epoch, one seed, a few short rollouts, small renders). Its numbers are not evidence: it
  checks that every stage runs and that the report is produced.
- ``compact``: the quick CPU check (docs/evidence.md gives its measured/extrapolated time):
  the paper's demonstration counts for two tasks, 3 seeds, the tiny model at 96 x 128 renders.
- ``cpu``: the CPU run of the statistics the report's verdict needs: all three tasks, 5
  training seeds and few rollouts per seed (the seed is where the variance lives), in-domain
  AVID pretraining, the audio controls; its time on 2 cores is in docs/evidence.md.
- ``paper``: the paper-size network and recipe (100 epochs, patience 15, batch 64, BYOL-A 100
  epochs at batch 1024), 480 x 640 renders, 5 seeds x 20 rollouts per cell: for a GPU machine.
- ``paper_probe``: the paper preset's parts at the smallest counts, to time them on a machine
  before the full run (``ht evidence estimate OUT --preset paper``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "AUDIOSET_VARIANTS",
    "BASE_VARIANTS",
    "CONTROLS",
    "PRESETS",
    "VARIANT_SPECS",
    "Preset",
    "get_preset",
]

# The evidence run's variants: name -> (`ht train --variant`, where its audio weights come
# from). "in-domain": `ht pretrain avid` on the task's own recordings (the pipeline's avid
# stage); "audioset": the converted AudioSet AVID checkpoint (`--encoders`, paper network only:
# no machine here can download it); "byola": the pipeline's BYOL-A stage; None: random init.
VARIANT_SPECS: dict[str, tuple[str, str | None]] = {
    "vision_only": ("vision_only", None),
    "scratch": ("scratch", None),
    "byola": ("byola", "byola"),
    "avid_id": ("avid", "in-domain"),
    "frozen_id": ("frozen_audio", "in-domain"),
    "mlp_id": ("mlp_fusion", "in-domain"),
    "avid": ("avid", "audioset"),
    "frozen_audio": ("frozen_audio", "audioset"),
    "mlp_fusion": ("mlp_fusion", "audioset"),
}
# Trained in every run (the in-domain AVID weights come from the run's own avid stage).
BASE_VARIANTS = ("vision_only", "scratch", "byola", "avid_id", "frozen_id", "mlp_id")
# Added when `--encoders` holds AudioSet AVID weights (paper network).
AUDIOSET_VARIANTS = ("avid", "frozen_audio", "mlp_fusion")
# Evaluation-time audio conditions besides the real audio: "shuffled" plays the audio of a
# different expert episode (another hidden geometry) in place of the rollout's own; "no_contact"
# synthesises the rollout's audio with every contact term at zero (hum, ambient, knocks and
# noise stay). A policy that uses the contact sound must lose success under both.
CONTROLS = ("shuffled", "no_contact")

# The paper's demonstration counts: flipping 40, scooping 60, zipping 50, for the simulated
# tasks patterned on them (docs/sim.md).
PAPER_DEMOS = {"spatula": 40, "spoon": 60, "zipper": 50}
# The compact preset: the two tasks cheapest to simulate (spoon's 24 grains cost twice a
# spatula step), so the quick check stays within 90 minutes on 2 cores (docs/evidence.md).
COMPACT_DEMOS = {"spatula": 40, "zipper": 50}


@dataclass(frozen=True)
class Preset:
    """One size of the evidence run (see the module docstring)."""

    name: str
    demos: dict[str, int] = field(default_factory=lambda: dict(PAPER_DEMOS))  # task -> 100 %
    render: tuple[int, int] = (96, 128)  # camera height x width for demos and rollouts
    model_config: str = "tiny"  # `ht train --config`
    epochs: int | None = None  # None: the config's default
    batch_size: int | None = None
    lr: float | None = None
    patience: int | None = None
    # train on every n-th control step only (consecutive 30 Hz samples are nearly identical):
    # passed as `ht train --step-stride` when the trainer offers it (see docs/evidence.md)
    train_step_stride: int = 1
    byola_epochs: int | None = None
    byola_batch_size: int | None = None
    byola_window_stride: int = 1  # one BYOL-A window every n control steps
    seeds: tuple[int, ...] = (0, 1, 2)
    variants: tuple[str, ...] = BASE_VARIANTS
    # in-domain AVID (`ht pretrain avid`) on the task's 100 % demonstrations plus
    # `avid_play_episodes` unlabelled `ht sim play` episodes; `avid_args` are its flags
    avid_config: str = "tiny"
    avid_epochs: int | None = None
    avid_play_episodes: int = 0
    avid_args: tuple[str, ...] = ()
    # the one contrast fixed before the run: (variant, versus, visual setting), pooled over the
    # run's tasks; every other contrast in the report is corrected for multiplicity (Holm)
    primary: tuple[str, str, str] = ("avid_id", "vision_only", "test")
    bootstrap_reps: int = 10_000
    # audio controls (CONTROLS) on the reference variant, every training seed
    controls: tuple[str, ...] = CONTROLS
    control_settings: tuple[str, ...] = ("test",)
    control_rollouts_per_seed: int | None = None  # None: rollouts_per_seed
    settings: tuple[str, ...] = ("train", "test")
    rollouts_per_seed: int = 7  # per task, setting, variant and training seed
    duration_s: float | None = None  # None: the task's own time limit
    # ablations, on the reference variant (avid when its weights are given, else scratch)
    data_pcts: tuple[int, ...] = (50, 100, 150)
    h_values: tuple[int, ...] = (1, 2, 4)
    latencies_ms: tuple[int, ...] = (0, 100, 200)  # added serving latency (simulated time)
    ablation_tasks: tuple[str, ...] | None = None  # None: every task
    ablation_seeds: tuple[int, ...] = (0,)
    ablation_settings: tuple[str, ...] = ("train",)
    ablation_rollouts_per_seed: int = 20
    # t-SNE: expert episodes per visual setting and every n-th step
    tsne_episodes_per_setting: int = 4
    tsne_stride: int = 3
    threads: int = 2  # torch / ONNX Runtime threads per process
    main_h: int = 2
    eval_seed_base: int = 10_000  # rollout seeds never overlap demonstration seeds (0 ...)

    def __post_init__(self) -> None:
        if not self.demos or any(int(n) < 2 for n in self.demos.values()):
            raise ValueError(f"Preset.demos needs >= 2 demonstrations per task, got {self.demos}")
        if 100 not in self.data_pcts:
            raise ValueError(f"Preset.data_pcts must include 100, got {self.data_pcts}")
        if self.main_h not in self.h_values:
            raise ValueError(f"Preset.h_values must include main_h {self.main_h}")
        if 0 not in self.latencies_ms:
            raise ValueError(f"Preset.latencies_ms must include 0, got {self.latencies_ms}")
        if self.rollouts_per_seed < 1 or self.ablation_rollouts_per_seed < 1:
            raise ValueError("rollouts per seed must be >= 1")
        if not set(self.ablation_seeds) <= set(self.seeds):
            raise ValueError(f"ablation_seeds {self.ablation_seeds} not in seeds {self.seeds}")
        bad = [v for v in self.variants if v not in VARIANT_SPECS or v in AUDIOSET_VARIANTS]
        if bad or "vision_only" not in self.variants:
            raise ValueError(
                f"Preset.variants must include vision_only and be among {BASE_VARIANTS}, got "
                f"{self.variants}"
            )
        if self.primary[0] not in VARIANT_SPECS or self.primary[1] not in VARIANT_SPECS:
            raise ValueError(f"Preset.primary names unknown variants: {self.primary}")
        if self.primary[2] not in self.settings:
            raise ValueError(f"Preset.primary's setting must be in {self.settings}")
        if bad := [c for c in self.controls if c not in CONTROLS]:
            raise ValueError(f"Preset.controls must be among {CONTROLS}, got {bad}")
        if self.avid_config not in ("tiny", "paper"):
            raise ValueError(f"Preset.avid_config must be tiny or paper, got {self.avid_config}")

    def n_demos(self, task: str, pct: int = 100) -> int:
        """Demonstrations for `task` at `pct` % of the 100 % count (at least 2)."""
        return max(2, round(self.demos[task] * pct / 100))

    @property
    def n_control_rollouts(self) -> int:
        n = self.control_rollouts_per_seed
        return self.rollouts_per_seed if n is None else n

    def max_demos(self, task: str) -> int:
        return max(self.n_demos(task, p) for p in self.data_pcts)

    def eval_seed(self, model_seed: int, k: int) -> int:
        """The rollout seed (hidden geometry) of rollout k for training seed `model_seed`: the
        same set for every variant, so variants are compared on the same episodes."""
        return self.eval_seed_base + 1000 * int(model_seed) + int(k)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    def replace(self, **changes: Any) -> Preset:
        return dataclasses.replace(self, **changes)


# In-domain AVID on 2 cores (docs/training.md): AVID's own recipe (NCE, uniform negatives) did
# not leave chance retrieval in the epochs that fit; InfoNCE with half the negatives from the
# clip's own episode and an in-batch term did.
AVID_CPU_ARGS = (
    "--clip-stride", "10", "--video-width", "16", "--negatives", "256", "--loss", "infonce",
    "--same-episode-negatives", "0.5", "--in-batch-weight", "1", "--retrieval-n", "100",
)  # fmt: skip

# compact's and cpu's training recipe: the tiny model for 4 epochs on every 10th control step,
# BYOL-A 2 epochs on every 10th window, in-domain AVID 10 epochs (docs/evidence.md)
CPU_RECIPE: dict[str, Any] = dict(
    epochs=4, batch_size=32, patience=4, train_step_stride=10, byola_epochs=2,
    byola_window_stride=10, avid_epochs=10, avid_args=AVID_CPU_ARGS,
)  # fmt: skip

PRESETS: dict[str, Preset] = {
    "smoke": Preset(
        name="smoke",
        demos={"spatula": 3, "spoon": 3},
        render=(96, 128),  # as compact, so the smoke run measures compact's unit costs
        epochs=1,
        batch_size=32,
        byola_epochs=1,
        byola_window_stride=4,
        avid_epochs=1,
        avid_args=("--clip-stride", "15", "--retrieval-n", "8"),
        seeds=(0,),
        rollouts_per_seed=1,
        duration_s=4.0,
        ablation_tasks=("spatula",),
        ablation_rollouts_per_seed=1,
        tsne_episodes_per_setting=1,
        tsne_stride=6,
        latencies_ms=(0, 100),
    ),
    "compact": Preset(
        name="compact",
        demos=dict(COMPACT_DEMOS),
        **CPU_RECIPE,
        rollouts_per_seed=2,
        data_pcts=(50, 100),
        ablation_tasks=("spatula",),
        ablation_rollouts_per_seed=4,
        threads=1,  # scripts/evidence-cpu.sh --preset compact: two shards
    ),
    "cpu": Preset(
        name="cpu",
        **CPU_RECIPE,
        seeds=(0, 1, 2, 3, 4),
        rollouts_per_seed=2,
        data_pcts=(50, 100),
        ablation_tasks=("spatula",),  # the cheapest task to simulate: the ablations on one task
        ablation_rollouts_per_seed=4,
        threads=1,  # one core per process: scripts/evidence-cpu.sh runs two shards
    ),
    "paper": Preset(
        name="paper",
        render=(480, 640),
        model_config="paper",
        avid_config="paper",
        avid_play_episodes=100,
        seeds=(0, 1, 2, 3, 4),
        rollouts_per_seed=20,
        ablation_seeds=(0, 1, 2),
        ablation_settings=("train", "test"),
        ablation_rollouts_per_seed=20,
        tsne_episodes_per_setting=8,
        tsne_stride=2,
        threads=4,
    ),
    # The paper preset's parts at the smallest counts, for timing them on a machine (a GPU
    # machine: scripts/gpu-evidence.sh) before committing to the full run: `ht evidence
    # estimate OUT --preset paper` extrapolates from it. Not evidence.
    "paper_probe": Preset(
        name="paper_probe",
        demos={"spatula": 2, "spoon": 2, "zipper": 2},
        render=(480, 640),
        model_config="paper",
        epochs=1,
        byola_epochs=1,
        byola_batch_size=64,
        avid_config="paper",
        avid_epochs=1,
        avid_play_episodes=2,
        seeds=(0,),
        rollouts_per_seed=1,
        duration_s=4.0,
        data_pcts=(50, 100),
        ablation_tasks=("spatula",),
        ablation_rollouts_per_seed=1,
        latencies_ms=(0, 100),
        tsne_episodes_per_setting=1,
        tsne_stride=6,
        threads=4,
    ),
}


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {name!r}")
    return PRESETS[name]
