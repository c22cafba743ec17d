"""Network checkpoints: metadata round trip, and every kind of bad file refused with one line."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import torch

from benchctl.networks.checkpoint import CheckpointError, check_optics, load_checkpoint, read_metadata, save_checkpoint
from benchctl.networks.estimator_net import EstimatorNet, architecture_config
from benchctl.networks.inference import NetworkEstimator, load_network
from benchctl.networks.optics_spec import OpticsSpec


def _model_file(tmp_path, spec=None):
    spec = spec or OpticsSpec()
    torch.manual_seed(0)
    net = EstimatorNet("gcvit-narrow", architecture_config("gcvit-narrow", 96, 209))
    meta = {
        "kind": "model",
        "architecture": "gcvit-narrow",
        "config": net.config,
        "optics": spec.to_dict(),
        "optics_hash": spec.optics_hash(),
        "input": {"frame_px": 80, "input_px": 96},
        "samples_seen": 123,
        "metrics": {"val_error_nm": 12.5},
    }
    path = save_checkpoint(tmp_path / "m.safetensors", dict(net.state_dict()), meta)
    return net, path


def test_metadata_and_weights_round_trip(tmp_path):
    net, path = _model_file(tmp_path)
    meta = read_metadata(path)
    assert meta["samples_seen"] == 123 and meta["metrics"]["val_error_nm"] == 12.5
    assert meta["config"]["depths"] == [2, 2, 6, 2]
    loaded, _ = load_network(path)
    x = torch.randn(2, 1, 96, 96) * 1e-4
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), net.eval()(x))


def test_no_pickle_is_involved(tmp_path):
    # The format is a JSON header and raw tensor bytes: nothing in the file can name code.
    _, path = _model_file(tmp_path)
    raw = path.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8 : 8 + n])
    assert all(set(v) == {"dtype", "shape", "data_offsets"} for k, v in header.items() if k != "__metadata__")
    assert b"\x80\x04" not in raw[: 8 + n]  # no pickle protocol marker in the header


def test_truncated_file_is_refused(tmp_path):
    _, path = _model_file(tmp_path)
    path.write_bytes(path.read_bytes()[:-1000])
    with pytest.raises(CheckpointError, match="damaged checkpoint"):
        load_checkpoint(path)


def test_corrupt_header_is_refused(tmp_path):
    _, path = _model_file(tmp_path)
    raw = bytearray(path.read_bytes())
    raw[12:20] = b"\xff" * 8
    path.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match=str(path.name)):
        read_metadata(path)


def test_foreign_safetensors_file_is_refused(tmp_path):
    from safetensors.torch import save_file

    path = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(3)}, str(path))
    with pytest.raises(CheckpointError, match="without benchctl metadata"):
        read_metadata(path)


def test_missing_file_says_so(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        read_metadata(tmp_path / "nothing.safetensors")


def test_weights_that_do_not_fit_the_architecture_are_refused(tmp_path):
    _, path = _model_file(tmp_path)
    tensors, meta = load_checkpoint(path)
    meta["config"]["embed_dim"] = 64  # the metadata now names another width than the weights have
    save_checkpoint(path, tensors, {k: v for k, v in meta.items() if k != "format"})
    with pytest.raises(CheckpointError, match="do not fit the architecture"):
        load_network(path)


def test_other_optics_are_refused_with_the_difference(tmp_path):
    _, path = _model_file(tmp_path, OpticsSpec(modulation_lambda_over_d=3.0))
    bench = OpticsSpec()
    with pytest.raises(CheckpointError, match=r"modulation_lambda_over_d 3\.0.*this bench"):
        check_optics(path, read_metadata(path), bench.optics_hash(), "compact, modulation 0")


def test_batch1_estimator_agrees_with_the_batched_network(tmp_path):
    net, path = _model_file(tmp_path)
    _loaded, meta = load_network(path)
    frame = (np.random.default_rng(0).standard_normal((80, 80)) * 1e-4).astype(np.float32)
    x = torch.nn.functional.pad(torch.from_numpy(frame), (8, 8, 8, 8))[None, None]
    with torch.no_grad():
        want = net.eval()(x)[0].numpy()
    for backend in ("eager", "channels-last", "onnxruntime"):
        est = NetworkEstimator(load_network(path)[0], meta, backend=backend)
        est.warm_up()
        np.testing.assert_allclose(est.estimate(frame), want, rtol=1e-4, atol=1e-6 * np.abs(want).max())
