"""Where each encoder's weights came from: the ``weights`` record of a run, a bundle's manifest
and the server's ``/v1/model`` (no torch; the server imports it).

A record is ``{"vision": part, "audio": part or None}``; a part holds ``origin`` (one of
:data:`ORIGINS`), ``label`` (the words a person reads), and where known the ``file``, its
``source`` (the published file it was converted from), ``sha256``, the pre-training ``run_id``,
and for audio the ``frontend`` the encoder was fed and ``frontend_trained_on`` /
``frontend_chosen_by`` (``weights``: selected because the weights were trained on it; ``user``:
``--frontend`` given; ``default``: the config's).
"""

from __future__ import annotations

from typing import Any

__all__ = ["ORIGINS", "label", "manifest_weights", "part"]

ORIGINS = {
    "avid_audioset": "AudioSet AVID (Morgado et al. 2021, Cross-N1024)",
    "avid_kinetics": "Kinetics AVID (Morgado et al. 2021)",
    "avid_in_domain": "in-domain AVID (ht pretrain avid)",
    "byola_in_domain": "in-domain BYOL-A (ht train-byola)",
    "byola_published": "BYOL-A (published AudioNTT2020 weights)",
    "r3m": "R3M ResNet-18 (Nair et al. 2022)",
    "random": "random initialisation",
    "unrecorded": "not recorded (bundle made before weight provenance was recorded)",
}


def label(origin: str, run_id: str | None = None) -> str:
    text = ORIGINS.get(origin, origin)
    return f"{text}, run {run_id}" if run_id else text


def part(origin: str, **fields: Any) -> dict[str, Any]:
    """One encoder's provenance; ``None`` fields are left out."""
    out = {"origin": origin, "label": label(origin, fields.get("run_id"))}
    out.update({k: v for k, v in fields.items() if v is not None})
    return out


def manifest_weights(manifest: dict[str, Any]) -> dict[str, Any]:
    """A bundle manifest's ``weights``; for a bundle made before it was recorded, what the
    training record says (no pretrained entry means random weights) or ``unrecorded``."""
    training = manifest.get("training") or {}
    rec = training.get("record")
    for w in (
        manifest.get("weights"),
        training.get("weights"),
        rec.get("weights") if isinstance(rec, dict) else None,
    ):
        if isinstance(w, dict):
            return w
    has_audio = manifest.get("variant") != "vision_only"
    if not isinstance(rec, dict) or not isinstance(rec.get("pretrained"), dict):
        p = part("unrecorded")
        return {"vision": p, "audio": p if has_audio else None}
    pre = rec["pretrained"]

    def guess(text: str | None) -> dict[str, Any]:
        if not text:
            return part("random")
        low = text.lower()
        if low.startswith("r3m"):
            return part("r3m", detail=text)
        if low.startswith("byol"):
            return part("byola_in_domain" if "byola.pt" in low else "byola_published", detail=text)
        return part("avid_audioset", detail=text)

    return {
        "vision": guess(pre.get("vision")),
        "audio": guess(pre.get("audio")) if has_audio else None,
    }
