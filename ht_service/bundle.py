"""Model bundles: a directory with ``manifest.json`` and the ONNX graphs (no torch).

The manifest is the single source of every number the server needs to reproduce training-time
preprocessing (frontend config, image spec, frame offsets, normalisation), so a server can never
run a model with a different frontend from the one it was trained with. Each file's sha256 is in
the manifest; :func:`verify_bundle` re-checks hashes, the schema and the graphs' input/output
names and shapes. See docs/bundle.md.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from client.contract import (
    ACTION_DIMS,
    BUNDLE_FORMAT,
    MANIFEST_SCHEMA_VERSION,
    PRECISIONS,
    BundleManifest,
    problem,
)

__all__ = [
    "ACTION_DIMS",
    "BUNDLE_FORMAT",
    "DEFAULT_BUNDLE_DIR",
    "MANIFEST_NAME",
    "PRECISIONS",
    "SCHEMA_VERSION",
    "BundleError",
    "VerifyReport",
    "bundle_id",
    "bundle_precision",
    "graph_spec",
    "load_manifest",
    "sha256_file",
    "validate_manifest",
    "verify_bundle",
]

SCHEMA_VERSION = MANIFEST_SCHEMA_VERSION
MANIFEST_NAME = "manifest.json"
DEFAULT_BUNDLE_DIR = Path(__file__).resolve().parent / "data" / "default_bundle"


class BundleError(ValueError):
    """A bundle that is missing, malformed, or does not match its manifest."""


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file, read in blocks (bundles can hold 80 MB graphs)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def bundle_id(bundle_dir: str | Path) -> str:
    """A bundle's identity: the sha256 of its manifest (which holds the hash of every file)."""
    return sha256_file(Path(bundle_dir) / MANIFEST_NAME)


def _fail(msg: str) -> None:
    raise BundleError(msg)


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def graph_spec(manifest: dict[str, Any], role: str) -> dict[str, Any] | None:
    """The manifest's entry for graph ``role`` (vision / audio / fusion), or None if absent."""
    return manifest.get("graphs", {}).get(role)


def bundle_precision(manifest: dict[str, Any]) -> str:
    """The precision of a bundle's graphs: ``float32`` (also for manifests written before the
    ``precision`` key existed), ``int8`` or ``fp16`` (``ht bundle quantize``)."""
    p = manifest.get("precision")
    return "float32" if p is None else str(p.get("mode", "float32"))


def validate_manifest(manifest: Any) -> dict[str, Any]:
    """Check the manifest's schema and internal consistency with the contract's
    :class:`~client.contract.BundleManifest`; returns it unchanged (a dict).

    Raises :class:`BundleError` naming the first problem found.
    """
    if not isinstance(manifest, dict):
        _fail(f"manifest must be a JSON object, got {type(manifest).__name__}")
    missing = [
        f.alias or name
        for name, f in BundleManifest.model_fields.items()
        if f.is_required() and (f.alias or name) not in manifest
    ]
    if missing:
        _fail(f"manifest is missing keys {missing}")
    try:
        BundleManifest.model_validate(manifest)
    except ValidationError as exc:
        p = problem(exc, BundleManifest)
        _fail(f"manifest {p.field} {p.message}")
    return manifest


def load_manifest(bundle_dir: str | Path) -> dict[str, Any]:
    """Read and validate ``<bundle_dir>/manifest.json`` (no hash checks; see verify_bundle)."""
    d = Path(bundle_dir)
    if not d.is_dir():
        raise BundleError(f"bundle directory {str(d)!r} does not exist")
    path = d / MANIFEST_NAME
    if not path.is_file():
        raise BundleError(f"bundle {str(d)!r} has no {MANIFEST_NAME}")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{path} is not valid JSON: {exc}") from None
    return validate_manifest(manifest)


@dataclass
class VerifyReport:
    """What :func:`verify_bundle` checked; ``ok`` is False when any problem was found."""

    bundle_dir: str
    bundle_id: str | None = None
    checked_files: list[str] = field(default_factory=list)
    checked_graphs: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        return {
            "bundle_dir": self.bundle_dir,
            "bundle_id": self.bundle_id,
            "ok": self.ok,
            "checked_files": self.checked_files,
            "checked_graphs": self.checked_graphs,
            "problems": self.problems,
        }


def _expected_shapes(manifest: dict[str, Any], role: str) -> dict[str, list[Any]]:
    """Concrete shapes (None = dynamic) each graph input/output must have, from the numbers."""
    ev = manifest["vision_dim"]
    ea = manifest["audio_dim"]
    crop = manifest["image"]["crop"]
    n_frames = len(manifest["frame_offsets"])
    h = manifest["horizon"]
    shapes: dict[str, list[Any]] = {}
    if role == "vision":
        shapes = {"images": [None, 3, crop, crop], "frame_emb": [None, ev]}
    elif role == "audio":
        spec_shape = manifest["graphs"]["audio"]["inputs"][0].get("shape")
        tf = list(spec_shape[2:]) if isinstance(spec_shape, list) and len(spec_shape) == 4 else []
        shapes = {"spec": [None, 1, *tf], "audio_emb": [None, ea]}
    elif role == "fusion":
        shapes = {
            "frame_emb": [None, n_frames, ev],
            "audio_emb": [None, ea],
            "actions_norm": [None, h, 6],
        }
    return shapes


def _dims_match(got: list[Any], want: list[Any]) -> bool:
    if len(got) != len(want):
        return False
    for g, w in zip(got, want, strict=True):
        if w is None:
            if _is_int(g):  # a fixed batch size would break batching and the embedding cache
                return False
        elif g != w:
            return False
    return True


def verify_bundle(bundle_dir: str | Path, check_graphs: bool = True) -> VerifyReport:
    """Re-check a bundle: manifest schema, every file's sha256 and size, and (with
    ``check_graphs``) each ONNX graph's input/output names and shapes as ONNX Runtime sees them.

    Never raises for a bad bundle: the problems are listed in the report.
    """
    d = Path(bundle_dir)
    report = VerifyReport(bundle_dir=str(d))
    try:
        manifest = load_manifest(d)
    except BundleError as exc:
        report.problems.append(str(exc))
        return report
    report.bundle_id = bundle_id(d)
    for name, entry in manifest["files"].items():
        path = d / name
        if not path.is_file():
            report.problems.append(f"file {name} is listed in the manifest but missing")
            continue
        size = path.stat().st_size
        if "bytes" in entry and entry["bytes"] != size:
            report.problems.append(f"file {name} is {size} bytes, manifest says {entry['bytes']}")
        digest = sha256_file(path)
        if digest != entry["sha256"]:
            report.problems.append(
                f"file {name} sha256 {digest[:12]}... does not match manifest "
                f"{entry['sha256'][:12]}..."
            )
        report.checked_files.append(name)
    if not check_graphs or report.problems:
        return report
    import onnxruntime as ort

    for role, g in manifest["graphs"].items():
        if role not in ("vision", "audio", "fusion"):
            continue
        try:
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 1
            opts.log_severity_level = 3
            sess = ort.InferenceSession(
                str(d / g["file"]), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own exception types
            report.problems.append(f"graph {role} ({g['file']}) does not load: {exc}")
            continue
        want = _expected_shapes(manifest, role)
        for side, ios, declared in (
            ("input", sess.get_inputs(), g["inputs"]),
            ("output", sess.get_outputs(), g["outputs"]),
        ):
            got_names = [io.name for io in ios]
            want_names = [io["name"] for io in declared]
            if got_names != want_names:
                report.problems.append(
                    f"graph {role} {side}s are {got_names}, manifest says {want_names}"
                )
                continue
            for io in ios:
                got_shape = [s if _is_int(s) else None for s in io.shape]
                if io.name in want and not _dims_match(got_shape, want[io.name]):
                    report.problems.append(
                        f"graph {role} {side} {io.name} has shape {list(io.shape)}, "
                        f"expected {want[io.name]} (None = dynamic batch)"
                    )
                if io.type != "tensor(float)":
                    report.problems.append(f"graph {role} {side} {io.name} is {io.type}, not float")
        report.checked_graphs.append(role)
    return report
