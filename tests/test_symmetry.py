"""Averaging the network over the pyramid's symmetries: the twin is symmetric as an ideal
pyramid is, the modes map by the Zernikes' parities, and the average is exactly equivariant."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from benchctl.networks.inference import NetworkEstimator, averaged_network, load_network, output_basis  # noqa: E402
from benchctl.networks.symmetry import SYMMETRY_SETS, frame_op, modal_map, symmetrised  # noqa: E402
from benchctl.optics.zernike import noll_to_nm, zernike_basis  # noqa: E402

ALL = SYMMETRY_SETS[8]


@pytest.fixture(scope="module")
def basis():
    return zernike_basis(64, j_max=45)  # radial orders 1-8, whole


@pytest.fixture(scope="module")
def shipped():
    from benchctl.gcvit_reconstructor import packaged_model

    return load_network(packaged_model("compact", 0.0))


def test_the_twin_pyramid_frame_of_a_transformed_phase_is_the_transformed_frame():
    # An ideal four-sided pyramid has the square's symmetries: mirror or rotate the phase and
    # the four pupil images are mirrored or rotated with it. Only the SLM's phase quantisation
    # (rounding to 256 levels, not symmetric at the half-level) breaks it, far below the signal.
    from benchctl.networks.optics_spec import OpticsSpec
    from benchctl.training.generator import WFSDataGenerator

    gen = WFSDataGenerator(OpticsSpec(preset="compact", modulation_lambda_over_d=0.0), 96)
    phase, _ = gen.phases(torch.tensor([0.06, 0.15]), torch.Generator().manual_seed(2))
    frames = gen.frames_of_phase(phase, misregister=False)
    peak = frames.abs().max()
    for name in ALL:
        op = frame_op(name)
        moved = gen.frames_of_phase(op(phase), misregister=False)
        assert (moved - op(frames)).abs().max() < 1e-4 * peak, name  # 3-4e-5 measured


def _parity(name: str, j: int) -> float:
    """Sign of Zernike j under the mirrors and the half turn: cos(mθ) and sin(mθ) under θ → π − θ
    (x → −x), θ → −θ (y → −y) and θ → θ + π."""
    _, m = noll_to_nm(j)
    k = abs(m)
    cosine = m >= 0
    return {
        "identity": 1.0,
        "flip-x": (-1.0) ** k if cosine else -((-1.0) ** k),
        "flip-y": 1.0 if cosine else -1.0,
        "rotate-180": (-1.0) ** k,
    }[name]


@pytest.mark.parametrize("name", SYMMETRY_SETS[4])
def test_mirrors_and_half_turn_keep_each_mode_with_its_parity(basis, name):
    a = modal_map(name, basis)
    want = np.diag([_parity(name, j) for j in range(2, 46)])
    np.testing.assert_array_equal(a, want)


def test_transpose_swaps_tip_and_tilt_and_keeps_the_oblique_astigmatism(basis):
    # x ↔ y: Z2 ∝ x and Z3 ∝ y trade places, Z5 ∝ 2xy stays, Z6 ∝ x² − y² changes sign, focus stays.
    a = modal_map("transpose", basis)
    assert a[0, 1] == 1 and a[1, 0] == 1  # row and column i hold Noll j = i + 2
    assert a[2, 2] == 1  # j = 4, focus
    assert a[3, 3] == 1 and a[4, 4] == -1  # j = 5 (sin 2θ), j = 6 (cos 2θ)
    for name in ALL:
        m = modal_map(name, basis)
        np.testing.assert_array_equal(m @ m.T, np.eye(len(m)))  # a signed permutation


def test_a_basis_without_the_squares_symmetry_is_refused():
    from benchctl.optics.zernike import ZernikeBasis

    with pytest.raises(ValueError, match="not closed under transpose"):
        modal_map("transpose", zernike_basis(32, j_max=7))  # coma's sine term without its cosine (j = 8)
    pupil = np.zeros((32, 32), bool)
    yy, xx = np.mgrid[:32, :32]
    pupil[(yy - 12) ** 2 + (xx - 15.5) ** 2 < 100] = True  # off-centre in y
    with pytest.raises(ValueError, match="not closed under flip-y"):
        modal_map("flip-y", ZernikeBasis(pupil, j_max=11))


class _Tiny(torch.nn.Module):
    """A small network with no symmetry of its own."""

    def __init__(self, n_modes: int, px: int):
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(1, 3, 5, stride=4)
        self.head = torch.nn.Linear(3 * ((px - 5) // 4 + 1) ** 2, n_modes)

    def forward(self, x):
        return self.head(torch.tanh(self.conv(x)).flatten(1))


@pytest.mark.parametrize("k", [2, 4, 8])
def test_the_average_is_exactly_equivariant_under_its_subgroup(basis, k):
    net = _Tiny(basis.n_modes, 24).eval()
    averaged = symmetrised(net, k, basis)
    x = torch.randn(3, 1, 24, 24)
    with torch.no_grad():
        base = averaged(x)
        for name in SYMMETRY_SETS[k]:
            a = torch.as_tensor(modal_map(name, basis))
            torch.testing.assert_close(averaged(frame_op(name)(x)), base @ a, rtol=0, atol=1e-5)
        # ... which the network alone is not
        name = SYMMETRY_SETS[k][1]
        a = torch.as_tensor(modal_map(name, basis))
        assert (net(frame_op(name)(x)) - net(x) @ a).abs().max() > 1e-3


def test_one_symmetry_is_the_network_itself_and_others_are_refused(basis):
    net = _Tiny(basis.n_modes, 24)
    assert symmetrised(net, 1, basis) is net
    with pytest.raises(ValueError, match="choose one of 1, 2, 4, 8"):
        symmetrised(net, 3, basis)


def test_the_loops_estimator_averages_on_every_backend_as_eager_does(shipped):
    net, meta = shipped
    frame = (np.random.default_rng(1).standard_normal((80, 80)) * 1e-4).astype(np.float32)
    want = symmetrised(net, 2, output_basis(meta))
    eager = NetworkEstimator(averaged_network(net, meta, 2), meta, backend="eager")
    onnx = NetworkEstimator(averaged_network(net, meta, 2), meta, backend="onnxruntime")
    onnx.warm_up()  # checks agreement with eager to 1e-4 of the output rms
    x = torch.zeros((1, 1, 96, 96))
    x[0, 0, 8:88, 8:88] = torch.from_numpy(frame)
    with torch.no_grad():
        expected = want(x)[0].numpy()
    np.testing.assert_allclose(eager.estimate(frame), expected, rtol=0, atol=1e-6)
    np.testing.assert_allclose(onnx.estimate(frame), expected, rtol=0, atol=1e-3 * np.sqrt(np.mean(expected**2)))
    alone = NetworkEstimator(net, meta, backend="eager").estimate(frame)
    assert np.sqrt(np.mean((alone - expected) ** 2)) > 1e-3 * np.sqrt(np.mean(expected**2))


def test_averaging_lowers_the_networks_error_on_generated_frames(shipped):
    # The shipped network's per-mode error on a batch of the training distribution at D/r0 ≤ 30,
    # alone and averaged over the half turn and the two mirrors: the symmetrised estimate must be
    # no worse, its orientation-dependent error averaged down (on 48 samples here 3-8 % lower).
    from benchctl.networks.optics_spec import OpticsSpec
    from benchctl.training.generator import SampleRange, WFSDataGenerator

    net, meta = shipped
    gen = WFSDataGenerator(OpticsSpec(**meta["optics"]), meta["input"]["input_px"])
    x, labels, _ = gen.batch(48, SampleRange(r0_min_m=0.05, r0_max_m=0.2), seed=11)
    with torch.no_grad():
        alone = ((net(x) - labels) ** 2).mean().sqrt()
        four = ((symmetrised(net, 4, output_basis(meta))(x) - labels) ** 2).mean().sqrt()
    assert four < 0.99 * alone


@pytest.mark.parametrize(
    ("loop", "name", "want"),
    [
        ({"reconstructor": {"name": "gcvit", "checkpoint": None, "symmetry_average": 4}}, "gcvit", 4),
        ({"reconstructor": {"name": "gcvit", "checkpoint": None}}, "gcvit", 1),  # recorded before the setting
        ({"reconstructor": {"name": "linear", "checkpoint": None, "symmetry_average": 2}}, "gcvit", 1),
        (None, "gcvit", 1),
    ],
)
def test_replay_re_estimates_with_the_symmetries_the_recorded_loop_used(loop, name, want):
    from types import SimpleNamespace

    from benchctl.reestimation import recorded_symmetry_average

    assert recorded_symmetry_average(SimpleNamespace(metadata={"loop": loop}), name) == want


def test_the_config_takes_the_symmetry_sets_the_estimator_has():
    from typing import get_args

    from benchctl.loop.settings import ReconstructorSettings

    field = ReconstructorSettings.model_fields["symmetry_average"]
    assert set(get_args(field.annotation)) == set(SYMMETRY_SETS)
    assert all(len(SYMMETRY_SETS[k]) == k and SYMMETRY_SETS[k][0] == "identity" for k in SYMMETRY_SETS)


def test_a_network_whose_basis_lacks_the_symmetry_is_refused_as_a_reconstructor(basis):
    # A network trained for a basis cut inside a radial order (here after coma's sine term) cannot
    # be averaged over the transposes: the loop refuses it with one line before any backend is
    # tried, naming the setting that runs it alone.
    from benchctl.gcvit_reconstructor import NetworkReconstructor
    from benchctl.reconstructors import ReconstructorError

    metadata = {"modal_basis": {"grid_px": 32, "j_min": 2, "j_max": 7}, "config": {"n_outputs": 6}}
    with pytest.raises(ReconstructorError, match=r"not closed under transpose.*symmetry_average: 1") as info:
        NetworkReconstructor(_Tiny(6, 24), metadata, "gcvit", Path("cut.safetensors"), symmetries=8)
    assert "\n" not in str(info.value)
