"""instant-ngp snapshots written here from the format's definition (a msgpack map with the
network config and ``snapshot.params_binary``, zlib-compressed for .ingp), read by hnf and
compared with the independent float64 reference."""

from __future__ import annotations

import copy
import zlib

import msgpack
import numpy as np
import pytest
import torch

from hnf_cli.errors import HnfError
from hnf_cli.interop.sources import detect_format, instant_ngp_frame, load_source
from tests.tcnn_reference import reference_encoding, reference_mlp

ENCODING = {"otype": "HashGrid", "n_levels": 4, "n_features_per_level": 2, "log2_hashmap_size": 10,
            "base_resolution": 4, "per_level_scale": 2.0}
NETWORK = {"otype": "FullyFusedMLP", "activation": "ReLU", "output_activation": "None", "n_neurons": 16,
           "n_hidden_layers": 2}


def synthetic_snapshot(rng, params_type="__half", mode="Sdf", encoding=ENCODING, network=NETWORK, extra=0):
    """(msgpack object, encoding params, [W0, W1, W2] unpadded) of an instant-ngp SDF snapshot.

    Network first: W0 16 x 16 (8 encoding outputs padded to 16), W1 16 x 16, W2 16 x 16 (1
    output padded to 16); the padded entries get random values (tiny-cuda-nn feeds zeros to
    the padded inputs and never reads the padded outputs). Then the encoding: levels of
    4^3 = 64, 8^3 = 512 rows (dense), 2^10 and 2^10 rows (hashed), 2 features each.
    """
    dtype = np.float16 if params_type == "__half" else np.float32
    w0, w1, w2 = (rng.normal(0, 0.5, (16, 16)) for _ in range(3))
    enc = rng.uniform(-1, 1, (64 + 512 + 1024 + 1024) * 2)
    flat = np.concatenate([w0.ravel(), w1.ravel(), w2.ravel(), enc, np.zeros(extra)]).astype(dtype)
    flat64 = flat.astype(np.float64)
    n_net = 3 * 256
    mats = [flat64[:256].reshape(16, 16)[:, :8], flat64[256:512].reshape(16, 16), flat64[512:768].reshape(16, 16)[:1]]
    # copies: callers edit the returned object, which must not change ENCODING / NETWORK for the
    # tests that run after them in the same process (xdist orders files differently)
    obj = {"encoding": copy.deepcopy(encoding), "network": copy.deepcopy(network), "loss": {"otype": "RelativeL2"},
           "snapshot": {"version": 1, "mode": mode, "params_type": params_type, "n_params": int(flat.size),
                        "params_binary": flat.tobytes(), "aabb": {"min": [0, 0, 0], "max": [1, 1, 1]}}}
    return obj, flat64[n_net:n_net + enc.size], mats


def _reference(x, enc_params, mats):
    feats, _ = reference_encoding(x, enc_params, dim=3, levels=4, features=2, base=4, scale_step=2.0, log2_t=10)
    return reference_mlp(feats, mats)[:, 0]


@pytest.mark.parametrize("suffix, params_type", [(".msgpack", "__half"), (".ingp", "__half"), (".msgpack", "float")])
def test_snapshot_values_match_the_reference(tmp_path, suffix, params_type):
    rng = np.random.default_rng(0)
    obj, enc, mats = synthetic_snapshot(rng, params_type)
    data = msgpack.packb(obj, use_bin_type=True)
    path = tmp_path / f"field{suffix}"
    path.write_bytes(zlib.compress(data) if suffix == ".ingp" else data)
    renamed = tmp_path / "snapshot.bin"  # detected from the content, not the extension
    renamed.write_bytes(path.read_bytes())
    assert detect_format(renamed) == "instant-ngp"
    ckpt = load_source(renamed)
    assert ckpt.config.layout == "tcnn" and ckpt.source["format"] == "instant-ngp" and ckpt.parent["sha256"]
    x = rng.uniform(0, 1, (3000, 3))
    with torch.no_grad():
        got = ckpt.normalized_field()(torch.tensor(x, dtype=torch.float32)).double().numpy()
    expect = _reference(x, enc, mats)
    np.testing.assert_allclose(got, expect, rtol=1e-4, atol=1e-4 * np.abs(expect).max())


def test_frame_option_and_instant_ngp_normalisation(tmp_path):
    rng = np.random.default_rng(1)
    obj, enc, mats = synthetic_snapshot(rng)
    path = tmp_path / "f.msgpack"
    path.write_bytes(msgpack.packb(obj, use_bin_type=True))
    from hnf_cli.interop.sources import SourceOptions

    ckpt = load_source(path, options=SourceOptions(frame=(0.5, 1.0, 2.0, 3.0)))
    x = rng.uniform(0, 1, (100, 3)) / 0.5 + np.array([1.0, 2.0, 3.0])  # mesh points whose u = (x - O) * 0.5
    with torch.no_grad():
        got = ckpt.normalized_field()(torch.tensor(x, dtype=torch.float32)).double().numpy()
    np.testing.assert_allclose(got, _reference((x - [1, 2, 3]) * 0.5, enc, mats) / 0.5, rtol=1e-3, atol=1e-3)
    # instant-ngp: u = (v - centre) / s + 0.5 with the box inflated by 0.5 % of its diagonal
    verts = np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    origin, scale = instant_ngp_frame(verts)
    pad = np.linalg.norm([2, 1, 1]) * 0.005
    side = 2 + 2 * pad
    u = (verts - origin) * scale
    expect = (verts - (np.array([1, 0.5, 0.5]))) / side + 0.5
    np.testing.assert_allclose(u, expect, atol=1e-12)


def test_nerf_snapshot_is_refused(tmp_path):
    obj, _, _ = synthetic_snapshot(np.random.default_rng(2), mode="Nerf")
    path = tmp_path / "nerf.msgpack"
    path.write_bytes(msgpack.packb(obj, use_bin_type=True))
    with pytest.raises(HnfError, match="Nerf snapshot"):
        load_source(path)


def test_truncated_and_corrupt_snapshots_are_refused(tmp_path):
    obj, _, _ = synthetic_snapshot(np.random.default_rng(3))
    data = msgpack.packb(obj, use_bin_type=True)
    for name, blob in (("cut.ingp", zlib.compress(data)[:-100]), ("cut.msgpack", data[:len(data) // 2])):
        path = tmp_path / name
        path.write_bytes(blob)
        with pytest.raises(HnfError, match="truncated"):
            load_source(path)


def test_unknown_otype_and_count_mismatch_and_nan_are_refused(tmp_path):
    rng = np.random.default_rng(4)
    cases = [(synthetic_snapshot(rng, encoding={**ENCODING, "otype": "Frequency"})[0], "unknown encoding otype"),
             (synthetic_snapshot(rng, extra=8)[0], "do not belong to this config")]
    obj, _, _ = synthetic_snapshot(rng, params_type="float")
    flat = np.frombuffer(obj["snapshot"]["params_binary"], np.float32).copy()
    flat[-3] = np.nan
    obj["snapshot"]["params_binary"] = flat.tobytes()
    cases.append((obj, "NaN"))
    for i, (bad, match) in enumerate(cases):
        path = tmp_path / f"bad{i}.msgpack"
        path.write_bytes(msgpack.packb(bad, use_bin_type=True))
        with pytest.raises(HnfError, match=match):
            load_source(path)
