"""ht_service.runtime: BundlePolicy on ONNX Runtime == the torch model; frame selection ==
training's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ht_service.runtime import frame_indices, select_frame_indices


def test_frame_indices_match_training_definition() -> None:
    from ht_service.policy.dataset import frame_indices_for_steps

    rng = np.random.default_rng(0)
    # a jittery 30 Hz camera with two dropped frames and a late start
    ft = 5.0 + np.arange(120) / 30.0 + rng.normal(0, 0.002, 120)
    ft = np.sort(np.delete(ft, [40, 77]))
    steps = 5.0 + np.arange(-3, 130) / 30.0
    offsets = (-45, -30, -15, 0)
    cur_p, idx_p = frame_indices_for_steps(ft, steps, offsets, 30.0)
    cur, idx = frame_indices(ft, steps, offsets, 30.0)
    np.testing.assert_array_equal(cur, cur_p)
    np.testing.assert_array_equal(idx, idx_p)
    # the rules themselves: first frame repeated at the start, never a future frame
    assert select_frame_indices(ft, float(ft[0]), offsets, 30.0) == [0, 0, 0, 0]
    i = select_frame_indices(ft, float(ft[100]) + 0.01, offsets, 30.0)
    assert i[-1] == 100 and i == sorted(i)
    assert abs(ft[i[0]] - (ft[100] - 1.5)) < 1 / 30


def test_frame_indices_reject_bad_input() -> None:
    with pytest.raises(ValueError, match="frame_times"):
        frame_indices([], [0.0], (0,), 30.0)
    with pytest.raises(ValueError, match="camera_rate_hz"):
        frame_indices([0.0], [0.0], (0,), 0.0)


def test_runtime_modules_do_not_import_torch() -> None:
    code = (
        "import sys; import ht_service.runtime, ht_service.wire, ht_service.bundle, "
        "ht_service.scoring, ht_service.server.app, ht_service.server.stream, "
        "ht_service.server.jobs; "
        "bad = [m for m in ('torch', 'torchvision', 'onnx') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_server_sessions_use_default_threads_and_sleep_when_idle() -> None:
    """The server's default: min(4, CPUs) intra-op threads per graph, and idle ORT threads
    sleep (spinning threads took the cores the other worker and the event loop need)."""
    from ht_service.bundle import DEFAULT_BUNDLE_DIR
    from ht_service.runtime import default_threads
    from ht_service.server.app import _default_policy_factory
    from ht_service.server.settings import Settings

    policy = _default_policy_factory(DEFAULT_BUNDLE_DIR, Settings.from_env({}))
    assert policy.threads == default_threads() == max(1, min(4, os.cpu_count() or 1))
    assert set(policy._graphs) == {"vision", "audio", "fusion"}
    for sess in policy._graphs.values():
        opts = sess.get_session_options()
        assert opts.intra_op_num_threads == policy.threads
        assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    # workers fill the CPUs at that many threads each, never more (1 on a 2-core machine)
    from ht_service.runtime import default_workers
    from ht_service.server.app import create_app

    cpus = max(1, os.cpu_count() or 1)
    state = create_app(Settings.from_env({})).state.ht
    assert state.infer_workers == state.pool.workers == default_workers(policy.threads)
    assert state.infer_workers == max(1, cpus // policy.threads)
    assert state.infer_workers * state.ort_threads <= max(cpus, state.ort_threads)
    state.pool.shutdown()
    state = create_app(Settings.from_env({"HT_INFER_WORKERS": "3"})).state.ht
    assert state.pool.workers == 3
    state.pool.shutdown()
    pinned = _default_policy_factory(DEFAULT_BUNDLE_DIR, Settings.from_env({"HT_ORT_THREADS": "3"}))
    assert pinned.threads == 3
    assert pinned._graphs["vision"].get_session_options().intra_op_num_threads == 3


torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory):
    from server_helpers import make_tiny_bundle

    from ht_service.synthetic import write_synthetic_dataset

    eps = write_synthetic_dataset(tmp_path_factory.mktemp("eps"), 1, seed=5, audio_dtype="uint16")
    return eps, make_tiny_bundle(tmp_path_factory.mktemp("b") / "bundle", eps, seed=4)


def test_bundle_policy_equals_torch_on_an_episode_observation(tiny) -> None:
    from ht_service.episodes import EpisodeReader
    from ht_service.frontend import FrontendConfig, spectrogram
    from ht_service.imaging import preprocess
    from ht_service.runtime import BundlePolicy

    eps, (net, cfg, norm, path) = tiny
    policy = BundlePolicy(path, threads=1)
    assert policy.horizon == 8 and policy.frame_offsets == [-45, -30, -15, 0]
    assert policy.bundle_id == json.loads(json.dumps(policy.bundle_id))
    r = EpisodeReader(eps[0])
    assert r.meta["audio_dtype"] == "uint16"  # ADC codes with bias/scale, like the real mics
    t = float(r.frame_times_s[45])
    idx = select_frame_indices(r.frame_times_s, t, policy.frame_offsets, 30.0)
    end = r.sample_at_time(t)
    frames = [r.frame(i) for i in idx]
    res = policy.act_detailed(frames, r.audio[:end], 32000)
    assert set(res.timings) >= {"vision_ms", "audio_ms", "head_ms", "frontend_ms"}

    fc = FrontendConfig.from_dict(json.loads((path / "manifest.json").read_text())["frontend"])
    images = np.stack([preprocess(f, cfg.image) for f in frames])[None]
    spec = spectrogram(r.audio[:end], 32000, fc)[None]
    with torch.no_grad():
        ref = net(torch.from_numpy(images), torch.from_numpy(spec)).numpy()[0]
    np.testing.assert_allclose(res.actions, ref * norm.action_std + norm.action_mean, atol=1e-5)

    # the split graphs compose to the same thing, batched
    fe = policy.embed_frames(policy.preprocess_frames(frames + frames))
    ae = policy.embed_audio(np.concatenate([spec, spec]))
    both = policy.head(fe.reshape(2, 4, -1), ae)
    np.testing.assert_allclose(both[0], res.actions, atol=1e-6)
    np.testing.assert_allclose(both[1], res.actions, atol=1e-6)


def test_bundle_policy_checks_its_inputs(tiny) -> None:
    from ht_service.runtime import BundlePolicy

    policy = BundlePolicy(tiny[1][3])
    with pytest.raises(ValueError, match="4 frames"):
        policy.act([np.zeros((8, 8, 3), np.uint8)] * 3, np.zeros((10, 4), np.int16), 32000)
    with pytest.raises(ValueError, match="images must be"):
        policy.embed_frames(np.zeros((1, 3, 10, 10), np.float32))
    with pytest.raises(ValueError, match="frame_emb"):
        policy.head(np.zeros((1, 3, policy.vision_dim), np.float32), None)
    with pytest.raises(ValueError, match="samples and rate"):
        policy.act([np.zeros((8, 8, 3), np.uint8)] * 4, None, None)


def test_bundle_policy_refuses_a_tampered_bundle(tiny, tmp_path: Path) -> None:
    import shutil

    from ht_service.bundle import BundleError
    from ht_service.runtime import BundlePolicy

    bad = tmp_path / "bad"
    shutil.copytree(tiny[1][3], bad)
    data = bytearray((bad / "vision.onnx").read_bytes())
    data[-1] ^= 0xFF
    (bad / "vision.onnx").write_bytes(bytes(data))
    with pytest.raises(BundleError, match="sha256"):
        BundlePolicy(bad)
