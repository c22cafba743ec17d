"""The network estimator's device and GPU paths: half precision (tested here on the CPU in
bfloat16), CUDA graphs (tested where torch sees a GPU), the loop's device setting, and a
recording made with a GPU replaying on a machine without one."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from benchctl.networks.inference import AGREEMENT, NetworkEstimator, best_backend, load_network

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="torch sees no CUDA device here (CPU build or no GPU)")


@pytest.fixture(scope="module")
def shipped():
    from benchctl.gcvit_reconstructor import packaged_model

    return load_network(packaged_model("compact", 0.0))


def _frame(seed: int = 0) -> np.ndarray:
    # the scale of a real network input: a normalised frame's deviations from the reference
    return (np.random.default_rng(seed).standard_normal((80, 80)) * 1e-2).astype(np.float32)


def _rel(got: np.ndarray, want: np.ndarray) -> float:
    return float(np.sqrt(np.mean((got - want) ** 2)) / np.sqrt(np.mean(want**2)))


def test_half_precision_runs_the_network_and_the_loops_rule_refuses_it(shipped):
    # bfloat16 keeps 8 bits of mantissa: a few per cent of the output rms through the network's
    # depth, the right neighbourhood but far outside the 1e-4 the loop accepts, so warm_up (which
    # the loop always runs) refuses it instead of letting it estimate silently worse.
    net, meta = shipped
    want = NetworkEstimator(net, meta, "eager").estimate(_frame())
    half = NetworkEstimator(net, meta, "half")
    assert half._input.dtype == torch.bfloat16
    err = _rel(half.estimate(_frame()), want)
    assert AGREEMENT < err < 0.1
    with pytest.raises(RuntimeError, match=r"'half' disagrees with eager by .* \(limit 0.0001\)"):
        half.warm_up()
    # the float32 network the caller holds is untouched by the half-precision copy
    assert next(net.parameters()).dtype == torch.float32


def test_each_backend_runs_only_where_it_can(shipped):
    net, meta = shipped
    with pytest.raises(ValueError, match="'cuda-graph' needs a CUDA device, not cpu"):
        NetworkEstimator(net, meta, "cuda-graph", device="cpu")
    with pytest.raises(ValueError, match="'onnxruntime' runs on the CPU, not on cuda"):
        NetworkEstimator(net, meta, "onnxruntime", device="cuda")
    assert best_backend("cuda") == "cuda-graph" and best_backend("cuda:1") == "cuda-graph"
    assert best_backend("cpu") in ("onnxruntime", "eager")


@pytest.mark.skipif(CUDA, reason="checks the refusal on a machine without CUDA")
def test_a_cuda_device_on_a_machine_without_one_is_refused_in_one_line(calibrated):
    from benchctl.config import load_config
    from benchctl.optics.presets import get_preset
    from benchctl.reconstructors import ReconstructorContext, ReconstructorError, make_reconstructor
    from calib.calibration_file import load_calibration

    config = load_config(None).config
    loop = config.loop.with_overrides(reconstructor={**config.loop.reconstructor.model_dump(), "device": "cuda:0"})
    context = ReconstructorContext(
        calibration=load_calibration(next((calibrated / "benchctl-data" / "calibrations").glob("*.npz"))),
        checkpoint=None,
        preset=get_preset(config.preset),
        simulated=True,
        truth=None,
        config=config.model_copy(update={"loop": loop}),
    )
    with pytest.raises(
        ReconstructorError, match=r"reconstructor.device: cuda:0, but this torch .* set device: cpu"
    ) as info:
        make_reconstructor("gcvit", context)
    assert "\n" not in str(info.value)


def test_a_recording_made_on_a_gpu_re_estimates_where_the_replay_runs(calibrated):
    # The recorded config says the loop ran on cuda:0; replay uses that device where this
    # machine has it and the CPU where it has none, instead of refusing the recording.
    from benchctl.config import load_config
    from benchctl.reestimation import recorded_reconstructor
    from calib.calibration_file import load_calibration

    config = load_config(None).config
    recorded = config.model_dump(mode="json")
    recorded["loop"]["reconstructor"]["device"] = "cuda:0"

    class Recording:  # the part of a SessionReader recorded_reconstructor reads
        def __init__(self):
            self.metadata = {"config": recorded, "simulated": True}

    cal = load_calibration(next((calibrated / "benchctl-data" / "calibrations").glob("*.npz")))
    rec = recorded_reconstructor(Recording(), "gcvit", calibration=cal)
    assert rec.device == ("cuda:0" if CUDA else "cpu")
    assert rec.estimate(_frame()).shape == (209,)


@needs_cuda
def test_the_cuda_graph_replays_the_network_on_each_new_frame(shipped):
    net, meta = shipped
    eager = NetworkEstimator(net, meta, "eager", device="cuda")
    graph = NetworkEstimator(net, meta, "cuda-graph", device="cuda")
    graph.warm_up()
    for seed in (1, 2):  # a second frame: the captured graph reads the refilled input buffer
        assert _rel(graph.estimate(_frame(seed)), eager.estimate(_frame(seed))) < AGREEMENT


@needs_cuda
def test_half_precision_on_a_gpu_is_float16_and_close(shipped):
    net, meta = shipped
    want = NetworkEstimator(net, meta, "eager", device="cuda").estimate(_frame())
    half = NetworkEstimator(net, meta, "half", device="cuda")
    assert half._input.dtype == torch.float16
    assert _rel(half.estimate(_frame()), want) < 1e-2
