"""Loaders for the published pretrained checkpoints, and the one-time conversion to safetensors.

Layouts (docs/training.md, "Pretrained encoders"):

* AVID-CMA ``checkpoint.pth.tar``: a dict with ``model`` (the state dict of a DataParallel
  ``AV_Wrapper``), ``epoch``, ``optimizer``, ``train_criterion``; the audio network is under
  ``module.audio_model.``.
* R3M ``model.pt``: a dict with ``r3m`` (state dict of a DataParallel ``R3M``); the ResNet trunk is
  under ``module.convnet.``; ``lang_enc`` / ``lang_rew`` keys belong to the language heads and are
  dropped.
* BYOL-A ``AudioNTT2020-BYOLA-64x96d*.pth`` (or our ``ht train-byola`` output): a plain state dict,
  possibly wrapped in ``state_dict``; keys are taken from ``features.`` / ``fc.`` onward.

Every file is read with ``torch.load(..., weights_only=True)``: no pickled code runs. A mismatch
raises :class:`CheckpointError` naming the missing, unexpected and mis-shaped keys.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = [
    "CheckpointError",
    "apply_state",
    "avid_audio_state",
    "byola_state",
    "convert_weights",
    "encoders_file_info",
    "encoders_info",
    "load_checkpoint_file",
    "load_encoders_file",
    "load_pretrained",
    "load_pretrained_with_provenance",
    "r3m_vision_state",
]

AVID_PREFIX = "module.audio_model."
R3M_PREFIX = "module.convnet."
R3M_DROPPED = ("lang_enc", "lang_rew")
ENCODERS_FORMAT = "hearing-touch-encoders"


class CheckpointError(ValueError):
    """A checkpoint does not match the network it is loaded into."""


def _list(keys: list[str], limit: int = 12) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f", ... ({len(keys) - limit} more)" if len(keys) > limit else "")


def load_checkpoint_file(path: str | Path) -> Any:
    """``torch.load`` with ``weights_only=True`` on the CPU, with a clear error."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # UnpicklingError for disallowed globals, RuntimeError for damage
        raise CheckpointError(
            f"{p}: cannot be read with weights_only=True (damaged, or it holds pickled objects "
            f"other than tensors and containers, which are never loaded): {exc}"
        ) from None


def _state_dict_of(obj: Any, where: str, key: str | None) -> Mapping[str, torch.Tensor]:
    if key is not None:
        if not isinstance(obj, Mapping) or key not in obj:
            found = list(obj)[:10] if isinstance(obj, Mapping) else type(obj).__name__
            raise CheckpointError(f"{where}: expected a dict with key {key!r}, found {found}")
        obj = obj[key]
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{where}: expected a state dict, found {type(obj).__name__}")
    return obj


def avid_audio_state(ckpt: Any, where: str = "AVID checkpoint") -> dict[str, torch.Tensor]:
    """Audio-network tensors from an AVID-CMA checkpoint dict, ``module.audio_model.`` stripped."""
    sd = _state_dict_of(ckpt, where, "model")
    out = {k[len(AVID_PREFIX) :]: v for k, v in sd.items() if k.startswith(AVID_PREFIX)}
    if not out:
        prefixes = sorted({k.split(".")[0] + "." + k.split(".")[1] for k in sd if "." in k})[:8]
        raise CheckpointError(
            f"{where}: no keys start with {AVID_PREFIX!r} (found prefixes {prefixes}); "
            "is this an AVID-CMA AudioSet/Kinetics checkpoint?"
        )
    return out


def r3m_vision_state(ckpt: Any, where: str = "R3M checkpoint") -> dict[str, torch.Tensor]:
    """ResNet tensors from an R3M ``model.pt`` dict, ``module.convnet.`` stripped.

    Language-head keys are dropped; any other key outside ``module.convnet.`` is reported.
    """
    sd = _state_dict_of(ckpt, where, "r3m")
    out: dict[str, torch.Tensor] = {}
    unexpected = []
    for k, v in sd.items():
        if any(tag in k for tag in R3M_DROPPED):
            continue
        if k.startswith(R3M_PREFIX):
            out[k[len(R3M_PREFIX) :]] = v
        else:
            unexpected.append(k)
    if unexpected:
        raise CheckpointError(
            f"{where}: unexpected keys outside {R3M_PREFIX!r}: {_list(unexpected)}"
        )
    if not out:
        raise CheckpointError(f"{where}: no keys start with {R3M_PREFIX!r}")
    return out


_BYOLA_KEY = re.compile(r"(^fc\.|\.fc\.|^features\.|\.features\.)")


def byola_state(obj: Any, where: str = "BYOL-A weights") -> dict[str, torch.Tensor]:
    """AudioNTT2020 tensors (``features.*``, ``fc.*``) from a BYOL-A state dict."""
    if isinstance(obj, Mapping) and "state_dict" in obj:
        obj = obj["state_dict"]
    sd = _state_dict_of(obj, where, None)
    out = {}
    for k, v in sd.items():
        m = _BYOLA_KEY.search(k)
        if m is None:
            continue
        out[k[m.start() :].lstrip(".")] = v
    if not out:
        raise CheckpointError(f"{where}: no 'features.' or 'fc.' keys found")
    return out


def apply_state(
    module: nn.Module,
    state: Mapping[str, torch.Tensor],
    where: str,
    allow_missing_bn_counters: bool = True,
) -> None:
    """Copy ``state`` into ``module``, or raise naming every missing/unexpected/mis-shaped key.

    BatchNorm ``num_batches_tracked`` counters absent from old checkpoints are tolerated.
    """
    target = module.state_dict()
    missing = [k for k in target if k not in state]
    if allow_missing_bn_counters:
        missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    unexpected = [k for k in state if k not in target]
    misshaped = [
        f"{k} (checkpoint {tuple(state[k].shape)}, model {tuple(target[k].shape)})"
        for k in state
        if k in target and tuple(state[k].shape) != tuple(target[k].shape)
    ]
    not_tensors = [k for k in state if k in target and not isinstance(state[k], torch.Tensor)]
    if missing or unexpected or misshaped or not_tensors:
        parts = []
        if missing:
            parts.append(f"missing keys: {_list(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {_list(unexpected)}")
        if misshaped:
            parts.append(f"mis-shaped keys: {_list(misshaped)}")
        if not_tensors:
            parts.append(f"non-tensor values: {_list(not_tensors)}")
        raise CheckpointError(f"{where} does not fit {type(module).__name__}: " + "; ".join(parts))
    with torch.no_grad():
        for k, v in state.items():
            target[k].copy_(v.to(target[k].dtype))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def convert_weights(
    out: str | Path,
    avid: str | Path | None = None,
    r3m: str | Path | None = None,
    byola: str | Path | None = None,
    check: bool = True,
) -> dict[str, Any]:
    """Extract just the encoder weights into one pickle-free safetensors file.

    Keys: ``audio_avid.<AVIDAudioEncoder key>``, ``vision_r3m.<R3MVisionEncoder.convnet key>``,
    ``audio_byola.<ByolaNTT2020 key>``. With ``check``, each part is first loaded into the
    paper-size network, so a wrong file fails here rather than at training time.
    """
    from safetensors.torch import save_file

    from ht_service.policy.encoders import AVIDAudioEncoder, ByolaNTT2020, R3MVisionEncoder

    if avid is None and r3m is None and byola is None:
        raise ValueError("convert_weights needs at least one of avid, r3m, byola")
    tensors: dict[str, torch.Tensor] = {}
    meta: dict[str, str] = {"format": ENCODERS_FORMAT, "version": "1"}

    def add(prefix: str, src: Any, state: Any, model: Any, what: str, sha: bool = True) -> None:
        """One part: its state dict (``state``) from ``src``, checked against ``model(sd)``."""
        sd = state(load_checkpoint_file(src), str(src))
        if check:
            apply_state(model(sd), sd, f"{src} ({what})")
        tensors.update({f"{prefix}.{k}": v for k, v in sd.items()})
        meta[f"{prefix}_source"] = Path(src).name
        if sha:
            meta[f"{prefix}_sha256"] = _sha256(Path(src))
        if prefix == "audio_avid":
            # the published AVID checkpoints were trained on AudioSet or Kinetics, on 257-bin
            # linear spectrograms at 24 kHz (the avid24k frontend)
            kinetics = "kinetics" in Path(src).name.lower()
            meta["audio_avid_origin"] = "avid_kinetics" if kinetics else "avid_audioset"
            meta["audio_avid_frontend"] = "avid24k"

    def byola_model(sd: dict[str, Any]) -> Any:
        return ByolaNTT2020(d=sd["fc.0.weight"].shape[0] if "fc.0.weight" in sd else 2048)

    if avid is not None:
        add("audio_avid", avid, avid_audio_state, lambda sd: AVIDAudioEncoder(64), "audio_model")
    if r3m is not None:
        add("vision_r3m", r3m, r3m_vision_state, lambda sd: R3MVisionEncoder(64).convnet, "convnet")
    if byola is not None:
        add("audio_byola", byola, byola_state, byola_model, "AudioNTT2020", sha=False)
    out_p = Path(out)
    out_p.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_p.with_name(out_p.name + ".partial")
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp), metadata=meta)
    tmp.replace(out_p)
    return {"out": str(out_p), "tensors": len(tensors), **meta}


def load_encoders_file(path: str | Path) -> dict[str, dict[str, torch.Tensor]]:
    """Read a converted encoders file -> {"audio_avid": sd, "vision_r3m": sd, "audio_byola": sd}.

    Accepts our safetensors output, or a torch.save'd dict of plain tensors with the same keys
    (read with weights_only=True).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"encoders file {str(path)!r} does not exist")
    if p.suffix == ".safetensors":
        from safetensors.torch import load_file

        flat = load_file(str(p))
    else:
        flat = load_checkpoint_file(p)
        if not isinstance(flat, Mapping):
            raise CheckpointError(f"{p}: expected a flat dict of tensors")
    parts: dict[str, dict[str, torch.Tensor]] = {}
    for k, v in flat.items():
        group, _, rest = k.partition(".")
        if group not in ("audio_avid", "vision_r3m", "audio_byola") or not rest:
            raise CheckpointError(f"{p}: unexpected key {k!r} in an encoders file")
        parts.setdefault(group, {})[rest] = v
    return parts


def _file_metadata(p: Path) -> dict[str, str]:
    if p.suffix != ".safetensors":
        return {}
    from safetensors import safe_open

    with safe_open(str(p), framework="pt") as f:
        return dict(f.metadata() or {})


def encoders_file_info(path: str | Path) -> dict[str, dict[str, Any]]:
    """Provenance of each part of an encoders file (``audio``: AVID audio, ``vision``: R3M,
    ``byola``), from its metadata: ``ht pretrain avid`` output says in-domain AVID with its run
    id; a ``convert-weights`` file names the published checkpoint (AudioSet AVID unless its name
    says Kinetics) and its SHA-256. Each part records the frontend its weights were trained on
    where that is known."""
    from ht_service.policy.provenance import part

    p = Path(path)
    groups = set(load_encoders_file(p))
    meta = _file_metadata(p)
    out: dict[str, dict[str, Any]] = {}
    if "audio_avid" in groups:
        src = meta.get("audio_avid_source")
        origin = meta.get("audio_avid_origin") or (
            "avid_kinetics" if src and "kinetics" in src.lower() else "avid_audioset"
        )
        frontend = meta.get("audio_avid_frontend") or (
            "avid24k" if origin in ("avid_audioset", "avid_kinetics") else None
        )
        out["audio"] = part(
            origin, file=p.name, source=src, sha256=meta.get("audio_avid_sha256"),
            run_id=meta.get("audio_avid_run_id"), frontend_trained_on=frontend,
        )  # fmt: skip
    if "vision_r3m" in groups:
        out["vision"] = part(
            "r3m", file=p.name, source=meta.get("vision_r3m_source"),
            sha256=meta.get("vision_r3m_sha256"),
        )  # fmt: skip
    if "audio_byola" in groups:
        out["byola"] = part("byola_published", file=p.name, source=meta.get("audio_byola_source"))
    return out


def _as_list(encoders: Any) -> list[Path]:
    if encoders is None:
        return []
    if isinstance(encoders, (str, Path)):
        return [Path(encoders)]
    return [Path(e) for e in encoders]


def encoders_info(encoders: Any) -> dict[str, dict[str, Any]]:
    """:func:`encoders_file_info` over one or several files; a part given twice is an error."""
    merged: dict[str, dict[str, Any]] = {}
    for p in _as_list(encoders):
        for k, v in encoders_file_info(p).items():
            if k in merged:
                raise ValueError(
                    f"--encoders: {merged[k]['file']} and {p.name} both hold {k} weights; "
                    "give each encoder once"
                )
            merged[k] = v
    return merged


def load_pretrained(
    net: nn.Module,
    encoders: str | Path | None = None,
    byola: str | Path | None = None,
    vision: bool = True,
    audio: bool = True,
) -> dict[str, str]:
    """Initialise a :class:`PolicyNet` from converted/pretrained files; returns what was loaded.

    ``encoders``: one or several files from :func:`convert_weights` or ``ht pretrain avid``
    (R3M vision and/or AVID audio). ``byola``: the output of ``ht train-byola`` or a BYOL-A
    weight file (variant ``byola``). The ``scratch`` variant loads vision only; ``vision_only``
    has no audio encoder. :func:`load_pretrained_with_provenance` also says where each
    encoder's weights came from.
    """
    return load_pretrained_with_provenance(net, encoders, byola, vision, audio)[0]


def load_pretrained_with_provenance(
    net: nn.Module,
    encoders: Any = None,
    byola: str | Path | None = None,
    vision: bool = True,
    audio: bool = True,
) -> tuple[dict[str, str], dict[str, Any]]:
    """:func:`load_pretrained`, plus the weights record (:mod:`ht_service.policy.provenance`):
    ``{"vision": part, "audio": part or None}``, ``random`` where nothing was loaded."""
    from ht_service.policy.model import PolicyNet
    from ht_service.policy.provenance import part

    if not isinstance(net, PolicyNet):
        raise TypeError(f"net must be a PolicyNet, got {type(net).__name__}")
    files = _as_list(encoders)
    info = encoders_info(files)
    loaded: dict[str, str] = {}
    for p in files:
        loaded.update(_load_pretrained_one(net, p, None, vision, audio))
    if byola is not None:
        loaded.update(_load_pretrained_one(net, None, byola, vision, audio))
    weights: dict[str, Any] = {"vision": part("random"), "audio": None}
    if "vision" in loaded:
        weights["vision"] = info["vision"]
    if net.audio_encoder is not None:
        weights["audio"] = part("random")
        if "audio" in loaded and byola is not None:
            from ht_service.policy.byola import BYOLA_FORMAT

            obj = load_checkpoint_file(byola)
            fmt = obj.get("format") if isinstance(obj, Mapping) else None
            origin = "byola_in_domain" if fmt == BYOLA_FORMAT else "byola_published"
            weights["audio"] = part(origin, file=Path(byola).name, sha256=_sha256(Path(byola)))
        elif "audio" in loaded and net.cfg.variant == "byola":
            weights["audio"] = info["byola"]
        elif "audio" in loaded:
            weights["audio"] = info["audio"]
    return loaded, weights


def _load_pretrained_one(
    net: nn.Module,
    encoders: str | Path | None = None,
    byola: str | Path | None = None,
    vision: bool = True,
    audio: bool = True,
) -> dict[str, str]:
    """One encoders file and/or one BYOL-A file into ``net`` (see :func:`load_pretrained`)."""
    from ht_service.policy.model import PolicyNet

    if not isinstance(net, PolicyNet):
        raise TypeError(f"net must be a PolicyNet, got {type(net).__name__}")
    variant = net.cfg.variant
    loaded: dict[str, str] = {}
    if encoders is not None:
        parts = load_encoders_file(encoders)
        if vision and "vision_r3m" in parts:
            apply_state(net.vision_encoder.convnet, parts["vision_r3m"], f"{encoders} vision_r3m")
            loaded["vision"] = f"R3M from {Path(encoders).name}"
        if (
            audio
            and variant in ("avid", "frozen_audio", "mlp_fusion")
            and "audio_avid" in parts
            and net.audio_encoder is not None
        ):
            apply_state(net.audio_encoder, parts["audio_avid"], f"{encoders} audio_avid")
            loaded["audio"] = f"AVID from {Path(encoders).name}"
        if audio and variant == "byola" and "audio_byola" in parts and byola is None:
            apply_state(net.audio_encoder.net, parts["audio_byola"], f"{encoders} audio_byola")
            loaded["audio"] = f"BYOL-A from {Path(encoders).name}"
    if byola is not None:
        if variant != "byola":
            raise ValueError(f"byola weights given but the variant is {variant!r}")
        sd = byola_state(load_checkpoint_file(byola), str(byola))
        apply_state(net.audio_encoder.net, sd, f"{byola} (AudioNTT2020)")
        loaded["audio"] = f"BYOL-A from {Path(byola).name}"
    return loaded
