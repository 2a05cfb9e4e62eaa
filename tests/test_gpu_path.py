"""The GPU path, as far as a CPU-only machine can check it: device parsing and provider
selection (ht_service.runtime), the error a missing CUDA provider gives (from BundlePolicy, the
settings and a live server's /readyz), and IOBinding on the CPU provider giving the outputs of
the plain run. The GPU figures themselves come from scripts/gpu-serve-bench.sh on a GPU machine
(docs/serving.md, "Precision and GPUs")."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from ht_service.bundle import DEFAULT_BUNDLE_DIR
from ht_service.runtime import (
    BundlePolicy,
    Device,
    DeviceError,
    execution_providers,
    parse_device,
)
from ht_service.server.settings import Settings

REPO = Path(__file__).resolve().parents[1]
NO_CUDA = "CUDAExecutionProvider" not in ort.get_available_providers()


def test_device_strings() -> None:
    assert parse_device(None) == Device("cpu", 0)
    assert parse_device(" CUDA ") == Device("cuda", 0)
    assert parse_device("cuda:3") == Device("cuda", 3) and str(parse_device("cuda:3")) == "cuda:3"
    assert parse_device("tensorrt:1").provider == "TensorrtExecutionProvider"
    assert not parse_device("cpu").gpu and parse_device("cuda").gpu
    for bad in ("gpu", "cuda:x", "cpu:0", "cuda:-1", "rocm", ""):
        with pytest.raises(ValueError, match="cuda"):
            parse_device(bad)


def test_provider_lists_for_each_device() -> None:
    gpu = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    assert execution_providers("cpu", ["CPUExecutionProvider"]) == [("CPUExecutionProvider", {})]
    assert execution_providers("cuda:1", gpu) == [
        ("CUDAExecutionProvider", {"device_id": 1}),
        ("CPUExecutionProvider", {}),
    ]
    trt = execution_providers("tensorrt", gpu, fp16=True, trt_cache_dir="/tmp/x")
    assert [p for p, _ in trt] == gpu  # TensorRT first, CUDA for what it cannot take, then CPU
    assert trt[0][1]["trt_fp16_enable"] is True and trt[0][1]["trt_engine_cache_path"] == "/tmp/x"
    assert execution_providers("tensorrt", gpu)[0][1]["trt_fp16_enable"] is False


def test_a_missing_provider_is_named_with_the_fix() -> None:
    with pytest.raises(DeviceError, match="CUDAExecutionProvider") as e:
        execution_providers("cuda", ["CPUExecutionProvider"])
    assert "gpu extra" in str(e.value) and "pip uninstall -y onnxruntime" in str(e.value)
    # TensorRT's provider is the one named when only CUDA's is there
    with pytest.raises(DeviceError, match="TensorrtExecutionProvider"):
        execution_providers("tensorrt", ["CUDAExecutionProvider", "CPUExecutionProvider"])


@pytest.mark.skipif(not NO_CUDA, reason="this onnxruntime has CUDA: nothing is missing")
def test_bundle_policy_on_cuda_without_the_gpu_build_refuses() -> None:
    with pytest.raises(DeviceError, match="CUDAExecutionProvider"):
        BundlePolicy(DEFAULT_BUNDLE_DIR, device="cuda")


def test_io_binding_on_cpu_gives_the_plain_outputs() -> None:
    plain = BundlePolicy(DEFAULT_BUNDLE_DIR, threads=1)
    bound = BundlePolicy(DEFAULT_BUNDLE_DIR, threads=1, io_binding=True)
    assert not plain.io_binding and bound.io_binding  # CPU default: plain session.run
    assert bound.providers == ["CPUExecutionProvider"]
    rng = np.random.default_rng(0)
    crop = plain.manifest["image"]["crop"]
    images = rng.uniform(0, 255, (4, 3, crop, crop)).astype(np.float32)
    t, f = plain.manifest["graphs"]["audio"]["inputs"][0]["shape"][2:]
    spec = rng.normal(0, 1, (2, 1, t, f)).astype(np.float32)
    fe_p, fe_b = plain.embed_frames(images), bound.embed_frames(images)
    np.testing.assert_array_equal(fe_p, fe_b)
    ae_p, ae_b = plain.embed_audio(spec), bound.embed_audio(spec)
    np.testing.assert_array_equal(ae_p, ae_b)
    fe = np.stack([fe_p, fe_p[::-1]])
    out_b = bound.head(fe, ae_b)
    np.testing.assert_array_equal(plain.head(fe, ae_p), out_b)
    assert out_b.shape == (2, plain.horizon, 6) and np.all(np.isfinite(out_b))
    # a full chunk from RGB frames and raw audio, through both
    frames = [rng.integers(0, 255, (96, 128, 3), dtype=np.uint8) for _ in range(4)]
    samples = rng.normal(0, 0.1, (16000, 4)).astype(np.float32)
    np.testing.assert_array_equal(
        plain.act(frames, samples, 16000), bound.act(frames, samples, 16000)
    )


def test_ht_device_setting() -> None:
    assert Settings.from_env({}).device == "cpu"
    assert Settings.from_env({"HT_DEVICE": "CUDA:1"}).device == "cuda:1"
    assert Settings.from_env({"HT_DEVICE": "tensorrt"}).device == "tensorrt:0"
    with pytest.raises(ValueError, match="HT_DEVICE"):
        Settings.from_env({"HT_DEVICE": "gpu0"})


@pytest.mark.skipif(not NO_CUDA, reason="this onnxruntime has CUDA: nothing is missing")
def test_server_on_a_missing_cuda_provider_says_so_in_readyz() -> None:
    from server_helpers import serve_in_thread

    from ht_service.server.app import create_app

    app = create_app(Settings(device="cuda", keep_warm="off"))
    with serve_in_thread(app) as url:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            r = httpx.get(url + "/readyz", timeout=5)
            if "failed to load" in r.text:
                break
            time.sleep(0.1)
        assert r.status_code == 503
        assert "CUDAExecutionProvider" in r.text and "gpu extra" in r.text


def test_gpu_script_is_valid_bash() -> None:
    script = REPO / "scripts" / "gpu-serve-bench.sh"
    subprocess.run(["bash", "-n", str(script)], check=True)
    text = script.read_text()
    assert "uninstall --quiet -y onnxruntime onnxruntime-gpu" in text and "nvidia-smi" in text
