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
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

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

SCHEMA_VERSION = 1
BUNDLE_FORMAT = "hearing-touch-bundle"
MANIFEST_NAME = "manifest.json"
ACTION_DIMS = ("dx", "dy", "dz", "droll", "dpitch", "dyaw")
# A manifest's optional ``precision.mode``; a manifest without ``precision`` is float32.
PRECISIONS = ("float32", "int8", "fp16")
DEFAULT_BUNDLE_DIR = Path(__file__).resolve().parent / "data" / "default_bundle"

# Graph roles -> (input names, output names). Shapes are checked against the manifest's numbers.
GRAPH_IO = {
    "vision": (("images",), ("frame_emb",)),
    "audio": (("spec",), ("audio_emb",)),
    "fusion": (("frame_emb", "audio_emb"), ("actions_norm",)),
    "fusion_vision_only": (("frame_emb",), ("actions_norm",)),
}

_REQUIRED_KEYS = (
    "schema_version",
    "format",
    "variant",
    "model_config",
    "frontend",
    "image",
    "frame_offsets",
    "horizon",
    "default_h",
    "control_rate_hz",
    "camera_rate_hz",
    "vision_dim",
    "audio_dim",
    "action_dims",
    "action_normalization",
    "audio_normalization",
    "training",
    "export",
    "files",
    "graphs",
)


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


def _is_num(x: Any) -> bool:
    return (isinstance(x, (int, float)) and not isinstance(x, bool)) and math.isfinite(x)


def _check_vector(name: str, v: Any, n: int | None, positive: bool = False) -> None:
    if not isinstance(v, list) or not all(_is_num(x) for x in v):
        _fail(f"manifest {name} must be a list of finite numbers")
    if n is not None and len(v) != n:
        _fail(f"manifest {name} must have {n} values, has {len(v)}")
    if positive and not all(x > 0 for x in v):
        _fail(f"manifest {name} must be positive")


def graph_spec(manifest: dict[str, Any], role: str) -> dict[str, Any] | None:
    """The manifest's entry for graph ``role`` (vision / audio / fusion), or None if absent."""
    return manifest.get("graphs", {}).get(role)


def bundle_precision(manifest: dict[str, Any]) -> str:
    """The precision of a bundle's graphs: ``float32`` (also for manifests written before the
    ``precision`` key existed), ``int8`` or ``fp16`` (``ht bundle quantize``)."""
    p = manifest.get("precision")
    return "float32" if p is None else str(p.get("mode", "float32"))


def validate_manifest(manifest: Any) -> dict[str, Any]:
    """Check the manifest's schema and internal consistency; returns it unchanged.

    Raises :class:`BundleError` naming the first problem found.
    """
    if not isinstance(manifest, dict):
        _fail(f"manifest must be a JSON object, got {type(manifest).__name__}")
    missing = [k for k in _REQUIRED_KEYS if k not in manifest]
    if missing:
        _fail(f"manifest is missing keys {missing}")
    if manifest["format"] != BUNDLE_FORMAT:
        _fail(f"manifest format is {manifest['format']!r}, expected {BUNDLE_FORMAT!r}")
    if manifest["schema_version"] != SCHEMA_VERSION:
        _fail(
            f"manifest schema_version {manifest['schema_version']!r} is not supported "
            f"(this server reads {SCHEMA_VERSION})"
        )
    for key in ("horizon", "default_h", "vision_dim"):
        if not _is_int(manifest[key]) or manifest[key] < 1:
            _fail(f"manifest {key} must be a positive int, got {manifest[key]!r}")
    if manifest["default_h"] > manifest["horizon"]:
        _fail(f"manifest default_h {manifest['default_h']} exceeds horizon {manifest['horizon']}")
    for key in ("control_rate_hz", "camera_rate_hz"):
        if not _is_num(manifest[key]) or manifest[key] <= 0:
            _fail(f"manifest {key} must be a positive number, got {manifest[key]!r}")
    offsets = manifest["frame_offsets"]
    if not isinstance(offsets, list) or not offsets or not all(_is_int(o) for o in offsets):
        _fail(f"manifest frame_offsets must be a non-empty list of ints, got {offsets!r}")
    if sorted(offsets) != offsets or offsets[-1] > 0:
        _fail(f"manifest frame_offsets must be ascending and <= 0, got {offsets!r}")
    if list(manifest["action_dims"]) != list(ACTION_DIMS):
        _fail(f"manifest action_dims must be {list(ACTION_DIMS)}, got {manifest['action_dims']!r}")
    an = manifest["action_normalization"]
    if not isinstance(an, dict):
        _fail("manifest action_normalization must be an object with mean and std")
    _check_vector("action_normalization.mean", an.get("mean"), 6)
    _check_vector("action_normalization.std", an.get("std"), 6, positive=True)
    for key in ("frontend", "image", "model_config", "training", "export"):
        if not isinstance(manifest[key], dict):
            _fail(f"manifest {key} must be an object")
    image = manifest["image"]
    if not _is_int(image.get("crop")) or not _is_int(image.get("resize_short")):
        _fail("manifest image must give integer resize_short and crop")
    uses_audio = manifest["variant"] != "vision_only"
    audio_dim = manifest["audio_dim"]
    if uses_audio and (not _is_int(audio_dim) or audio_dim < 1):
        _fail(f"manifest audio_dim must be a positive int for variant {manifest['variant']!r}")
    if not uses_audio and audio_dim is not None:
        _fail("manifest audio_dim must be null for a vision_only bundle")
    audio_norm = manifest["audio_normalization"]
    if audio_norm is not None:
        if not isinstance(audio_norm, dict):
            _fail("manifest audio_normalization must be null or an object with mean and std")
        _check_vector("audio_normalization.mean", audio_norm.get("mean"), None)
        _check_vector("audio_normalization.std", audio_norm.get("std"), None, positive=True)
    precision = manifest.get("precision")
    if precision is not None and (
        not isinstance(precision, dict) or precision.get("mode") not in PRECISIONS
    ):
        _fail(f"manifest precision must be an object whose mode is one of {list(PRECISIONS)}")
    files = manifest["files"]
    if not isinstance(files, dict) or not files:
        _fail("manifest files must be a non-empty object name -> {sha256, bytes}")
    for name, entry in files.items():
        if not isinstance(name, str) or "/" in name or "\\" in name or name.startswith("."):
            _fail(f"manifest file name {name!r} must be a plain file name in the bundle")
        if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
            _fail(f"manifest files[{name!r}] must hold a sha256")
        if len(entry["sha256"]) != 64:
            _fail(f"manifest files[{name!r}].sha256 is not a hex sha256")
    graphs = manifest["graphs"]
    if not isinstance(graphs, dict):
        _fail("manifest graphs must be an object")
    needed = ["vision", "fusion"] + (["audio"] if uses_audio else [])
    for role in needed:
        g = graphs.get(role)
        if not isinstance(g, dict):
            _fail(f"manifest graphs is missing {role!r} (variant {manifest['variant']!r})")
        if g.get("file") not in files:
            _fail(f"manifest graphs[{role!r}].file {g.get('file')!r} is not listed in files")
        for side in ("inputs", "outputs"):
            ios = g.get(side)
            if not isinstance(ios, list) or not all(
                isinstance(io, dict) and isinstance(io.get("name"), str) for io in ios
            ):
                _fail(f"manifest graphs[{role!r}].{side} must be a list of {{name, shape}}")
        io_role = "fusion_vision_only" if role == "fusion" and not uses_audio else role
        want_in, want_out = GRAPH_IO[io_role]
        got_in = tuple(io["name"] for io in g["inputs"])
        got_out = tuple(io["name"] for io in g["outputs"])
        if got_in != want_in or got_out != want_out:
            _fail(
                f"manifest graphs[{role!r}] has inputs {got_in} / outputs {got_out}, "
                f"expected {want_in} / {want_out}"
            )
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
