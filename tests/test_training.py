"""Training data and training: screen statistics, labels, noise, learning, exact resumption, gloo."""

from __future__ import annotations

import math
import os
import socket

import numpy as np
import pytest
import torch

from benchctl.networks.optics_spec import OpticsSpec
from benchctl.optics.noise import snr
from benchctl.optics.phasescreen import von_karman_structure_function
from benchctl.optics.screen_batch import ScreenBatch
from benchctl.training.generator import SampleRange, WFSDataGenerator
from benchctl.training.recipe import Recipe, Stage
from benchctl.training.trainer import Trainer, train_step


@pytest.fixture(scope="module")
def generator():
    return WFSDataGenerator(OpticsSpec(), 96)


def test_screen_batch_structure_function_is_von_karman():
    # 1000 screens of 128 px over 1.5 m at r0 = 0.1 m, L0 = 25 m. The FFT+subharmonics method
    # runs low at large separations (measured over 2000 screens: 0.98 of theory at 4.7 cm,
    # 0.95-0.97 at 0.56 m; Johansson & Gavel 1994 report the same few %); the standard error of
    # the mean of 1000 screens is 0.7 % at 4.7 cm and 2.3 % at 0.56 m. Tolerances: that bias
    # plus 2 standard errors.
    screens = ScreenBatch(128, 1.5 / 128, 25.0)
    phase = screens.draw(torch.full((1000,), 0.1), torch.Generator().manual_seed(3)).double()
    for lag, tolerance in ((4, 0.04), (16, 0.05), (48, 0.10)):
        r = lag * 1.5 / 128
        along_x = (phase[:, :, lag:] - phase[:, :, :-lag]).pow(2).mean()
        along_y = (phase[:, lag:, :] - phase[:, :-lag, :]).pow(2).mean()
        theory = von_karman_structure_function(r, 0.1, 25.0)
        assert float(along_x) == pytest.approx(theory, rel=tolerance), lag
        assert float(along_y) == pytest.approx(theory, rel=tolerance), lag


def test_real_and_imaginary_screens_are_independent():
    screens = ScreenBatch(64, 0.02, 25.0)
    phase = screens.draw(torch.full((400,), 0.1), torch.Generator().manual_seed(4))
    a, b = phase[:200].reshape(200, -1), phase[200:].reshape(200, -1)
    corr = float((a * b).sum() / (a.norm() * b.norm()))
    # Two independent sets of 200 screens correlate by ~1/sqrt(200 · independent patches) < 0.05.
    assert abs(corr) < 0.05


def test_a_moved_screen_is_the_same_pattern_shifted():
    # Toward increasing column by 3 px and decreasing row by 2: new(y, x) = old(y + 2, x - 3),
    # subharmonics included; two half-pixel moves make one whole pixel (sub-pixel exact).
    screens = ScreenBatch(64, 0.02, 25.0)
    spectrum, coeffs = screens.spectra(3, torch.Generator().manual_seed(5))
    still = screens.moved(spectrum, coeffs)
    moved = screens.moved(spectrum, coeffs, torch.tensor([[3.0, -2.0]] * 3))
    torch.testing.assert_close(moved[:, :-2, 3:], still[:, 2:, :-3], atol=1e-4, rtol=0)
    half = screens.moved(spectrum, coeffs, torch.tensor([[0.5, 0.0]] * 3))
    half_again = screens.moved(torch.fft.fft2(torch.fft.ifft2(spectrum)), coeffs, torch.tensor([[1.0, 0.0]] * 3))
    assert not torch.allclose(half, still, atol=1e-2)
    torch.testing.assert_close(half_again[:, :, 1:], still[:, :, :-1], atol=1e-4, rtol=0)


def test_moving_turbulence_travels_at_the_wind_speed(generator):
    # Two layers at 5 and 10 m/s, 250 Hz, 1.5 m over 128 px: 1.71 and 3.41 px a frame, each
    # toward its own random direction. One layer moved 3 px along x a frame: frame 2 is frame 0
    # moved 6 px toward increasing column (each frame's piston removed: equal up to a constant).
    n = 64
    gen = torch.Generator().manual_seed(6)
    flow = generator.flow(torch.full((n,), 0.06), (5.0, 10.0), 250.0, gen)
    travel = flow["step_px"].norm(dim=-1)
    torch.testing.assert_close(travel, torch.tensor([[5.0, 10.0]] * n) / (250 * 1.5 / 128))
    angles = torch.atan2(flow["step_px"][..., 1], flow["step_px"][..., 0])
    assert float(angles.std()) > 1.0  # spread over the circle, not one direction
    one = generator.flow(torch.full((n,), 0.06), (5.0,), 250.0, gen)
    one["step_px"] = torch.tensor([[[3.0, 0.0]]] * n)
    first, labels = generator.flow_phases(one, torch.zeros(n, dtype=torch.int64))
    third, _ = generator.flow_phases(one, torch.full((n,), 2))
    offset = third[:, :, 6:] - first[:, :, :-6]
    torch.testing.assert_close(
        offset - offset.mean(dim=(1, 2), keepdim=True), torch.zeros_like(offset), atol=2e-3, rtol=0
    )
    # With a moving fraction, that share of the loops travels and the rest stand still.
    mixed = generator.flow(torch.full((200,), 0.06), (5.0, 10.0), 250.0, gen, moving_fraction=0.25)
    moving = mixed["step_px"].norm(dim=-1).amax(dim=1) > 0
    assert 30 < int(moving.sum()) < 70
    torch.testing.assert_close(mixed["step_px"][moving].norm(dim=-1), travel[:1].expand(int(moving.sum()), 2))
    still, _ = generator.flow_phases({k: v[~moving] for k, v in mixed.items()}, torch.zeros(int((~moving).sum())))
    later, _ = generator.flow_phases({k: v[~moving] for k, v in mixed.items()}, torch.full((int((~moving).sum()),), 9))
    torch.testing.assert_close(later, still)
    # Each frame is turbulence of the stage's r0: the phase variance of a frozen draw's, and
    # its labels are its projection.
    two, _ = generator.flow_phases(flow, torch.full((n,), 7))
    frozen, _ = generator.phases(torch.full((n,), 0.06), gen)
    assert float(two.var()) == pytest.approx(float(frozen.var()), rel=0.2)
    torch.testing.assert_close(labels, generator.project(first))


def test_labels_are_the_projection_and_modal_phase_inverts_it(generator):
    coeffs = torch.zeros(2, generator.n_modes)
    coeffs[0, 0], coeffs[1, 5] = 1.0, -0.5  # tip, and Noll j = 7 (coma)
    phase = generator.modal_phase(coeffs)
    torch.testing.assert_close(generator.project(phase), coeffs, atol=1e-5, rtol=0)
    # 1 rad rms each: the basis is orthonormal on the pupil pixels.
    pupil = torch.as_tensor(generator.basis.pupil)
    assert float(phase[0][pupil].pow(2).mean().sqrt()) == pytest.approx(1.0, rel=1e-4)


def test_flat_phase_gives_the_reference_and_zero_input(generator):
    frames = generator.frames_of_phase(torch.zeros(1, 128, 128), misregister=False)
    torch.testing.assert_close(frames[0], generator.reference)
    assert float(generator.network_input(frames).abs().max()) < 1e-9
    # Equal flux in the four sub-pupils for a flat wavefront (the pyramid's symmetry).
    f = generator.reference.numpy()
    quadrants = [f[r, c].sum() for r in (slice(0, 40), slice(40, 80)) for c in (slice(0, 40), slice(40, 80))]
    assert np.ptp(quadrants) / np.mean(quadrants) < 1e-4


def test_photon_noise_reaches_the_requested_snr(generator):
    g = torch.Generator().manual_seed(5)
    phase, _ = generator.phases(torch.full((8,), 0.06), g)
    frames = generator.frames_of_phase(phase, misregister=False)
    for target in (0.7, 1.41, 7.0):
        noisy = generator.add_photon_noise(frames, torch.full((8,), target), g)
        measured = [snr(f.numpy(), n.numpy()) for f, n in zip(frames, noisy, strict=True)]
        # 6400 pixels per frame: the sample std of the noise is good to ~1 %.
        assert np.mean(measured) == pytest.approx(target, rel=0.03)


def test_batches_are_reproducible_and_ranks_differ(generator):
    a = generator.batch(4, SampleRange(), seed=1, stage=0, step=7, rank=0)
    b = generator.batch(4, SampleRange(), seed=1, stage=0, step=7, rank=0)
    c = generator.batch(4, SampleRange(), seed=1, stage=0, step=7, rank=1)
    torch.testing.assert_close(a[0], b[0])
    assert not torch.allclose(a[1], c[1])
    d_r0 = 1.5 / a[2]
    assert float(d_r0.min()) >= 7.5 and float(d_r0.max()) <= 150.0 + 1e-3


def test_generated_frames_match_the_twins_frames_for_the_same_phase(generator):
    # The twin's chain (8-bit SLM at 560 px, camera at 110 px sub-pupils, the loop's
    # resampling back to the model grid) and the generator's model of it (SLM pixels at 8 per
    # model px, the camera round trip as one sparse operator) must give the network the same
    # input: the loop's own Preprocessor.network_input against the generator's. 6 % of the
    # input's rms is the tolerance: the twin's 560 px field and the generator's 320 px field
    # differ at the rim; at D/r0 = 150 that is ~4 %.
    from benchctl.calibration_store import plan_from_config
    from benchctl.config import load_config, open_bench
    from calib.procedure import calibrate, preprocessor_for
    from calib.slm_modes import SLMModes

    loaded = load_config(None)
    g = torch.Generator().manual_seed(6)
    with open_bench(loaded) as bench:
        cal = calibrate(bench, plan_from_config(loaded), log=lambda *a: None)
        pre = preprocessor_for(cal)
        rows, _ = bench.slm.pupil_slices
        modes = SLMModes(rows.stop - rows.start, 209, 128)
        for d_r0 in (7.5, 150.0):
            phase, _ = generator.phases(torch.tensor([1.5 / d_r0]), g)
            bench.slm.write(modes.to_slm(phase[0].numpy()))
            frame = bench.wfs_camera.grab(1.0)
            twin = pre.network_input(frame.data)
            ours = generator.network_input(generator.frames_of_phase(phase, misregister=False))[0, 0, 8:-8, 8:-8]
            assert np.std(twin - ours.numpy()) / np.std(twin) < 0.06, d_r0


def _tiny_recipe(steps: int, batch: int = 8, closed_loop: bool = False) -> Recipe:
    stage = Stage("s", "mae", 2e-3, steps * batch, SampleRange(0.02, 0.2), closed_loop=closed_loop)
    return Recipe(stages=(stage,), batch_size=batch, warmup_fraction=0.0)


def test_a_tiny_model_learns(tmp_path):
    torch.manual_seed(0)
    trainer = Trainer(tmp_path, OpticsSpec(), _tiny_recipe(40), "gcvit-narrow", 96, log=lambda *a: None)
    trainer.initialise_standardisation(256)
    inputs, labels = trainer.batch(0, 0)
    losses = [train_step(trainer.model, trainer.optimizer, inputs, labels, "mae", 2e-3) for _ in range(40)]
    # On one fixed batch the loss must fall (fitting it): the gradient reaches every layer.
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])


@pytest.mark.parametrize("loop_pool, wind", [(0, ()), (6, ()), (6, (5.0, 10.0))])
def test_resume_continues_exactly(tmp_path, loop_pool, wind):
    # A closed-loop stage: its batches also depend on the network itself, so a resumed run
    # matches only if weights, moments, step and data stream are all restored — with the
    # network's own loops (loop_pool) their state too (6 loops, 4 a batch: they wrap around),
    # their moving turbulence's included.
    from dataclasses import replace

    def trainer(folder):
        torch.manual_seed(0)
        recipe = _tiny_recipe(6, batch=4, closed_loop=True)
        stage = replace(recipe.stages[0], loop_pool=loop_pool, loop_lifetime=3, loop_wind_m_s=wind)
        recipe = replace(recipe, stages=(stage,))
        return Trainer(folder, OpticsSpec(), recipe, "gcvit-narrow", 96, log=lambda *a: None, half_export=False)

    straight = trainer(tmp_path / "a")
    straight.run(progress=False)
    first = trainer(tmp_path / "b")
    first.run(progress=False, max_steps=3)
    assert first.step == 3 and (tmp_path / "b" / "loop-pool-rank0.safetensors").is_file() == bool(loop_pool)
    resumed = trainer(tmp_path / "b")
    resumed.run(progress=False)
    assert resumed.samples_seen == straight.samples_seen == 24
    for (name, p), q in zip(straight.model.state_dict().items(), resumed.model.state_dict().values(), strict=True):
        torch.testing.assert_close(p, q, msg=name)
    # The stage is over: its loops are gone with it.
    assert not (tmp_path / "b" / "loop-pool-rank0.safetensors").exists()


def test_the_networks_own_loops_integrate_its_estimates(tmp_path):
    # One frame of a pool loop: the labels are the in-band residual the frame shows, and the
    # loop's command moves by gain x the network's estimate of that frame.
    from dataclasses import replace

    from benchctl.gcvit_reconstructor import packaged_model

    torch.manual_seed(0)
    recipe = _tiny_recipe(2, batch=4, closed_loop=True)
    stage = replace(recipe.stages[0], loop_pool=4, loop_lifetime=10, loop_gain=0.5)
    trainer = Trainer(tmp_path, OpticsSpec(), replace(recipe, stages=(stage,)), "gcvit-narrow", 96)
    trainer.initialise_from(packaged_model("compact", 0.0))  # a trained network: its loops converge
    inputs, first = trainer._loop_pool_batch(stage, 0, 0, 4)
    pool = trainer._pool
    torch.testing.assert_close(first, pool["labels"])  # fresh loops: open loop, nothing corrected yet
    with torch.no_grad():
        estimate = trainer.model.eval()(inputs).float()
    torch.testing.assert_close(pool["command"], 0.5 * estimate)
    # Loops at the end of their life, or run away, start afresh.
    alive = pool["age"] < pool["life"]
    labels = pool["labels"].clone()
    _, second = trainer._loop_pool_batch(stage, 0, 1, 4)
    assert 0 < int(alive.sum()) < 4
    torch.testing.assert_close(second[alive], labels[alive] - 0.5 * estimate[alive])
    torch.testing.assert_close(second[~alive], pool["labels"][~alive])
    assert not torch.allclose(pool["labels"][~alive], labels[~alive])


@pytest.mark.parametrize("first_order", [1, 4])
def test_a_leaky_pool_loop_follows_the_loop_controller(tmp_path, first_order):
    # With --loop-leak the pool's loops run the loop executor's integrator law, leak included
    # (on every mode, or from radial order 4 up as the sim bench's): frame by frame their
    # command is minus benchctl.loop.controller.Integrator's command fed the same estimates
    # (the controller subtracts, the pool adds the estimated phase).
    from dataclasses import replace

    from benchctl.gcvit_reconstructor import packaged_model
    from benchctl.loop.controller import Integrator

    torch.manual_seed(0)
    recipe = _tiny_recipe(3, batch=4, closed_loop=True)
    stage = replace(
        recipe.stages[0], loop_pool=4, loop_lifetime=100, loop_gain=0.5, loop_leak=0.2, loop_leak_from_order=first_order
    )
    trainer = Trainer(tmp_path, OpticsSpec(), replace(recipe, stages=(stage,)), "gcvit-narrow", 96)
    trainer.initialise_from(packaged_model("compact", 0.0))
    n = trainer.generator.n_modes
    # Noll j = 2-10 are radial orders 1-3: the leak spares them from order 4 on.
    per_mode = np.where(np.arange(n) >= (9 if first_order == 4 else 0), 0.2, 0.0)
    leaky = [Integrator(n, gain=0.5, leak=per_mode) for _ in range(4)]
    leak_free = [Integrator(n, gain=0.5) for _ in range(4)]
    for step in range(3):
        inputs, _ = trainer._loop_pool_batch(stage, 0, step, 4)
        trainer._pool["life"][:] = 100  # no loop renewed during the check
        with torch.no_grad():
            estimate = trainer.model.eval()(inputs).float().numpy()
        expected = np.stack([-c.update(e) for c, e in zip(leaky, estimate, strict=True)])
        np.testing.assert_allclose(trainer._pool["command"].numpy(), expected, rtol=1e-4, atol=1e-6)
        without = np.stack([-c.update(e) for c, e in zip(leak_free, estimate, strict=True)])
    # By the third frame the leak has taken a visible share of the leaky modes' command.
    leaky_modes = per_mode > 0
    command = trainer._pool["command"].numpy()[:, leaky_modes]
    gap = np.linalg.norm(command - without[:, leaky_modes], axis=1) / np.linalg.norm(without[:, leaky_modes], axis=1)
    assert np.all(gap > 0.05)


def test_pool_loops_average_the_estimate_over_the_symmetries_the_bench_loop_does(tmp_path):
    # With --loop-symmetry-average 2 a pool loop integrates the network's estimate averaged with
    # its estimate of the frame turned by 180°, as the sim bench's loop does: its first command
    # is the gain times that average, not the network's estimate alone.
    from dataclasses import replace

    from benchctl.gcvit_reconstructor import packaged_model
    from benchctl.networks.symmetry import symmetrised

    recipe = _tiny_recipe(2, batch=4, closed_loop=True)
    stage = replace(recipe.stages[0], loop_pool=4, loop_lifetime=100, loop_gain=0.5, loop_symmetry_average=2)
    trainer = Trainer(tmp_path, OpticsSpec(), replace(recipe, stages=(stage,)), "gcvit-narrow", 96)
    trainer.initialise_from(packaged_model("compact", 0.0))
    inputs, _ = trainer._loop_pool_batch(stage, 0, 0, 4)
    model = trainer.model.eval()
    with torch.no_grad():
        averaged = symmetrised(model, 2, trainer.generator.basis)(inputs).float()
        alone = model(inputs).float()
    torch.testing.assert_close(trainer._pool["command"], 0.5 * averaged, rtol=1e-4, atol=1e-6)
    assert float((averaged - alone).norm()) > 1e-3 * float(alone.norm())


def test_a_pool_loop_with_wind_shows_its_turbulence_one_frame_on(tmp_path):
    # With --loop-wind a pool loop's next frame is its flow one frame on, less its command:
    # the labels are that phase's modes minus the command, not the first frame's.
    from dataclasses import replace

    from benchctl.gcvit_reconstructor import packaged_model

    torch.manual_seed(0)
    recipe = _tiny_recipe(2, batch=4, closed_loop=True)
    stage = replace(recipe.stages[0], loop_pool=4, loop_lifetime=100, loop_wind_m_s=(5.0, 10.0))
    trainer = Trainer(tmp_path, OpticsSpec(), replace(recipe, stages=(stage,)), "gcvit-narrow", 96)
    trainer.initialise_from(packaged_model("compact", 0.0))
    _, first = trainer._loop_pool_batch(stage, 0, 0, 4)
    trainer._pool["life"][:] = 100
    pool = trainer._pool
    assert "phase" not in pool and pool["spectrum"].shape[0] == 4
    command = pool["command"].clone()
    _, second = trainer._loop_pool_batch(stage, 0, 1, 4)
    flow = {k: pool[k] for k in ("spectrum", "subharmonics", "scale", "step_px")}
    _, moved_on = trainer.generator.flow_phases(flow, torch.ones(4, dtype=torch.int64))
    torch.testing.assert_close(second, moved_on - command)
    # The turbulence moved on (one 4 ms frame: ≈ 9 % of the modal norm here, mostly high orders).
    assert float((moved_on - first).norm()) > 0.03 * float(first.norm())


def test_the_loop_leak_option_is_checked():
    from benchctl.training.model_card import _stage_line
    from benchctl.training.recipe import paper_recipe, with_overrides

    windy = with_overrides(paper_recipe(), loop_pool=8, loop_wind_m_s=[5.0, 10.0])
    assert windy.stages[2].loop_wind_m_s == (5.0, 10.0) and windy.stages[0].loop_wind_m_s == ()
    assert "8 loops run by the network itself (gain 0.5, wind 5,10 m/s at 250 Hz" in _stage_line(
        windy.stages[2].to_dict()
    )
    leaky = with_overrides(paper_recipe(), loop_pool=8, loop_leak=0.02, loop_leak_from_order=4)
    assert "(gain 0.5, leak 0.02 from radial order 4, each renewed" in _stage_line(leaky.stages[2].to_dict())
    with pytest.raises(ValueError, match="--loop-leak-from-order 0: give a radial order >= 1"):
        with_overrides(paper_recipe(), loop_leak_from_order=0)
    with pytest.raises(ValueError, match="--loop-symmetry-average 3: give 1, 2, 4 or 8"):
        with_overrides(paper_recipe(), loop_symmetry_average=3)
    averaged = with_overrides(paper_recipe(), loop_pool=8, loop_symmetry_average=2)
    assert "the estimate averaged over 2 symmetries" in _stage_line(averaged.stages[2].to_dict())
    assert with_overrides(paper_recipe(), loop_wind_m_s=[0.0]).stages[2].loop_wind_m_s == ()
    half = with_overrides(paper_recipe(), loop_pool=8, loop_wind_m_s=[5.0], loop_wind_fraction=0.5)
    assert "wind 5 m/s at 250 Hz in 50% of them, each renewed" in _stage_line(half.stages[2].to_dict())
    with pytest.raises(ValueError, match="--loop-wind-fraction 1.5: give a fraction in"):
        with_overrides(paper_recipe(), loop_wind_fraction=1.5)
    with pytest.raises(ValueError, match="give one or two layer speeds"):
        with_overrides(paper_recipe(), loop_wind_m_s=[5.0, 10.0, 20.0])
    leaky = with_overrides(paper_recipe(), loop_pool=8, loop_leak=0.01)
    assert [s.loop_leak for s in leaky.stages] == [0.0, 0.0, 0.01, 0.0]  # closed-loop stages only
    assert "(gain 0.5, leak 0.01, each renewed" in _stage_line(leaky.stages[2].to_dict())
    assert "leak" not in _stage_line(with_overrides(paper_recipe(), loop_pool=8).stages[2].to_dict())
    with pytest.raises(ValueError, match="--loop-leak 1: give a leak per frame in"):
        with_overrides(paper_recipe(), loop_leak=1.0)


def test_an_open_loop_share_of_a_pool_batch_is_fresh_open_loop_frames(tmp_path):
    # 25 % of an 8-sample batch: the last 2 are the generator's open-loop batch for this step,
    # the first 6 the next 6 pool loops (their first frame: open loop too, but their own screens).
    from dataclasses import replace

    recipe = _tiny_recipe(2, batch=8, closed_loop=True)
    stage = replace(recipe.stages[0], loop_pool=12, loop_lifetime=10, open_loop_fraction=0.25)
    trainer = Trainer(tmp_path, OpticsSpec(), replace(recipe, stages=(stage,)), "gcvit-narrow", 96)
    inputs, labels = trainer.batch(0, 1)
    assert inputs.shape[0] == labels.shape[0] == 8
    fresh_inputs, fresh_labels, _ = trainer.generator.batch(2, stage.ranges, recipe.seed, 0, 1, 0)
    torch.testing.assert_close(inputs[6:], fresh_inputs)
    torch.testing.assert_close(labels[6:], fresh_labels)
    pool = trainer._pool
    touched = torch.arange(6, 12)  # step 1 of 6 a batch: loops 6-11
    torch.testing.assert_close(labels[:6], pool["labels"][touched])
    assert not torch.any(pool["command"][:6]) and torch.all(pool["command"][touched].abs().sum(dim=1) > 0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, folder: str, queue) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank))
    torch.set_num_threads(1)
    torch.manual_seed(0)
    t = Trainer(
        folder,
        OpticsSpec(),
        _tiny_recipe(3, batch=4),
        "gcvit-narrow",
        96,
        device="cpu",
        log=lambda *a: None,
        half_export=False,
    )
    t.run(progress=False)
    if rank == 0:
        # numpy, pickled by value: a tensor would travel as a shared-memory handle that dies with this process
        queue.put({k: v.detach().cpu().numpy().copy() for k, v in t.model.state_dict().items()})
    torch.distributed.destroy_process_group()


@pytest.mark.timeout(300)
def test_two_gloo_processes_agree_with_one(tmp_path):
    # Two ranks of batch 4 average their gradients: the same update as one process on the
    # concatenation of both ranks' batches (batch 8) with the same learning rates.
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    port = _free_port()
    procs = [ctx.Process(target=_ddp_worker, args=(r, 2, port, str(tmp_path / "ddp"), queue)) for r in range(2)]
    for p in procs:
        p.start()
    distributed = queue.get(timeout=280)
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0

    torch.manual_seed(0)
    single = Trainer(tmp_path / "one", OpticsSpec(), _tiny_recipe(3, batch=4), "gcvit-narrow", 96, log=lambda *a: None)
    single.initialise_standardisation()
    start = {k: v.clone() for k, v in single.model.state_dict().items()}
    s = single.recipe.stages[0]
    for step in range(single.recipe.steps(0)):
        halves = [single.generator.batch(4, s.ranges, single.recipe.seed, 0, step, rank) for rank in (0, 1)]
        inputs = torch.cat([h[0] for h in halves])
        labels = torch.cat([h[1] for h in halves])
        train_step(single.model, single.optimizer, inputs, labels, s.loss, single.recipe.lr(0, step))
    # AdamW moves an element by about the learning rate whatever its gradient's size, so a
    # gradient near zero whose sign the all-reduce's summation order flips moves it the other
    # way: a handful of elements differ by ~lr. Compared is the whole update: 2.5e-4 apart
    # here, where ranks that did not average their gradients would be ~1 apart.
    update = torch.cat([(p - start[k]).flatten().double() for k, p in single.model.state_dict().items()])
    other = torch.cat(
        [(torch.from_numpy(distributed[k]) - start[k]).flatten().double() for k in single.model.state_dict()]
    )
    assert float(update.norm()) > 0
    assert float((other - update).norm() / update.norm()) < 0.01
    assert math.isfinite(float(next(iter(distributed.values())).astype(float).sum()))


def test_a_converged_residual_keeps_the_high_orders_and_the_scaled_in_band_error(generator):
    # The closed-loop sample at scale s: the residual's in-band modes are s·(labels − estimate)
    # (its label), and what no 209-mode correction removes — the phase minus its projection —
    # is the uncorrected phase's, whatever the estimate.
    g = torch.Generator().manual_seed(8)
    phase, labels = generator.phases(torch.full((3,), 0.06), g)
    estimate = labels + 0.3 * torch.randn(labels.shape, generator=g)
    scale = torch.tensor([1.0, 0.1, 0.0])
    residual_phase = phase - generator.modal_phase(labels - scale[:, None] * (labels - estimate))
    _, error = generator.residual_batch(phase, labels, estimate, None, SampleRange(misregistration=False), scale)
    torch.testing.assert_close(error, scale[:, None] * (labels - estimate))
    torch.testing.assert_close(generator.project(residual_phase), error, atol=2e-4, rtol=0)
    pupil = torch.as_tensor(generator.basis.pupil)
    high_orders = (phase - generator.modal_phase(labels))[:, pupil]
    left = (residual_phase - generator.modal_phase(error))[:, pupil]
    torch.testing.assert_close(left, high_orders, atol=1e-4, rtol=0)
    # s = 0: only the high orders are left, a small fraction of the D/r0 = 25 screen.
    assert float(high_orders[2].std()) < 0.3 * float(phase[2][pupil].std())


def test_closed_loop_overrides_reach_the_closed_loop_stages_only():
    from benchctl.training.recipe import paper_recipe, with_overrides

    recipe = with_overrides(
        paper_recipe(), residual_scale_min=0.01, open_loop_fraction=0.15, independent_error_fraction=0.5
    )
    changed = [
        (s.name, s.residual_scale_min, s.open_loop_fraction, s.independent_error_fraction)
        for s in recipe.stages
        if s.closed_loop
    ]
    assert changed == [("closed-loop", 0.01, 0.15, 0.5)]
    assert all(
        (s.residual_scale_min, s.open_loop_fraction, s.independent_error_fraction) == (1.0, 0, 0)
        for s in recipe.stages
        if not s.closed_loop
    )
    bad_values = (
        {"residual_scale_min": 0.0},
        {"residual_scale_min": 2.0},
        {"open_loop_fraction": 1.0},
        {"independent_error_fraction": -0.1},
    )
    for bad in bad_values:
        with pytest.raises(ValueError, match="--residual-scale-min|--open-loop-fraction|--independent-error-fraction"):
            with_overrides(paper_recipe(), **bad)


def test_a_closed_loop_stage_can_train_on_noisy_frames(tmp_path):
    # --snr closed-loop=2:2: the pool loops' frames carry photon noise at the paper's SNR 2
    # (measured against the same loops' noiseless frames), the labels are unchanged, and the
    # other stages keep their own noise (the noise stage 0.7-7, the rest none).
    from dataclasses import replace

    from benchctl.training.recipe import paper_recipe, with_overrides

    stages = with_overrides(paper_recipe(), snr={"closed-loop": (2.0, 2.0)}).stages
    assert [(s.name, s.ranges.snr_min, s.ranges.snr_max) for s in stages] == [
        ("open-loop-strong", None, None),
        ("open-loop-full", None, None),
        ("closed-loop", 2.0, 2.0),
        ("noise", 0.7, 7.0),
    ]
    with pytest.raises(ValueError, match="--snr"):
        with_overrides(paper_recipe(), snr={"closed-loop": (3.0, 1.0)})
    recipe = _tiny_recipe(2, batch=4, closed_loop=True)
    quiet = replace(recipe.stages[0], loop_pool=4, ranges=SampleRange(misregistration=False))
    noisy = replace(quiet, ranges=SampleRange(misregistration=False, snr_min=2.0, snr_max=2.0))
    runs = {}
    for name, stage in (("quiet", quiet), ("noisy", noisy)):
        torch.manual_seed(0)
        trainer = Trainer(tmp_path / name, OpticsSpec(), replace(recipe, stages=(stage,)), "gcvit-narrow", 96)
        runs[name] = trainer._loop_pool_batch(stage, 0, 0, 4)
    torch.testing.assert_close(runs["noisy"][1], runs["quiet"][1])
    # Back from the network input I/ΣI − I0/ΣI0 (the 80 px frame padded to 96) to the frame
    # I/ΣI: the SNR is σ(I)/σ(I − I_noisy), and ΣI moves by well under a per cent.
    reference = trainer.generator.reference
    offset = reference / reference.sum()
    quiet, loud = (runs[name][0][:, 0, 8:88, 8:88] + offset for name in ("quiet", "noisy"))
    measured = (quiet.std(dim=(-2, -1)) / (loud - quiet).std(dim=(-2, -1))).numpy()
    assert np.mean(measured) == pytest.approx(2.0, rel=0.05)


def test_r0_narrows_one_stage_and_the_loops_of_its_pool(tmp_path):
    # --r0 closed-loop=MIN:MAX moves that stage's r0 draws, its own loops' screens included, and
    # nothing else. The pool's in-band labels follow Kolmogorov: modal rms ∝ (D/r0)^(5/6), so
    # loops drawn at r0 ≈ 1 cm carry (19.5 / 1.05)^(5/6) ≈ 11.4 times the rms of loops at ≈ 20 cm.
    from dataclasses import replace

    from benchctl.training.recipe import paper_recipe, with_overrides

    narrowed = with_overrides(paper_recipe(), r0={"closed-loop": (0.05, 0.075)}, snr={"closed-loop": (2.0, 2.0)})
    assert [(s.name, s.ranges.r0_min_m, s.ranges.r0_max_m, s.ranges.snr_min) for s in narrowed.stages] == [
        ("open-loop-strong", 0.01, 0.06, None),
        ("open-loop-full", 0.01, 0.20, None),
        ("closed-loop", 0.05, 0.075, 2.0),
        ("noise", 0.01, 0.20, 0.7),
    ]
    for bad in ((0.075, 0.05), (0.0, 0.05)):
        with pytest.raises(ValueError, match="--r0"):
            with_overrides(paper_recipe(), r0={"closed-loop": bad})
    recipe = _tiny_recipe(1, batch=4, closed_loop=True)
    trainer = Trainer(tmp_path, OpticsSpec(), recipe, "gcvit-narrow", 96, log=lambda *a: None)
    rms = {}
    for name, (lo, hi) in (("strong", (0.010, 0.011)), ("weak", (0.19, 0.20))):
        overridden = with_overrides(
            replace(recipe, stages=(replace(recipe.stages[0], name="closed-loop"),)), r0={"closed-loop": (lo, hi)}
        )
        loops = trainer._fresh_loops(overridden.stages[0], 96, torch.Generator().manual_seed(3))
        rms[name] = loops["labels"].pow(2).mean().sqrt().item()
    assert rms["strong"] / rms["weak"] == pytest.approx((0.195 / 0.0105) ** (5 / 6), rel=0.3)


def test_an_independent_error_is_another_screens_modes_not_the_networks_own(tmp_path):
    # The same draw twice (stage 0, step 0): with the network's own error, an untrained
    # network (estimating next to nothing) leaves about the phase's modes; with another
    # screen's modes the error is as large but uncorrelated with those.
    from dataclasses import replace

    torch.manual_seed(0)
    trainer = Trainer(tmp_path, OpticsSpec(), _tiny_recipe(1, batch=32, closed_loop=True), "gcvit-narrow", 96)
    trainer.initialise_standardisation(256)
    stage = replace(trainer.recipe.stages[0], residual_scale_min=0.999)
    _, own = trainer._closed_loop(replace(stage, independent_error_fraction=0.0), 0, 0)
    _, other = trainer._closed_loop(replace(stage, independent_error_fraction=0.999), 0, 0)
    assert 0.5 < float(other.norm() / own.norm()) < 2.0
    assert abs(float(torch.nn.functional.cosine_similarity(own.flatten(), other.flatten(), dim=0))) < 0.2


def test_a_run_initialised_from_a_model_starts_from_its_weights_and_refuses_another_kind(tmp_path):
    from benchctl.networks.checkpoint import CheckpointError, read_metadata

    torch.manual_seed(0)
    first = Trainer(tmp_path / "a", OpticsSpec(), _tiny_recipe(2), "gcvit-narrow", 96, log=lambda *a: None)
    first.run(progress=False)
    model = first.export(metrics={})
    second = Trainer(
        tmp_path / "b", OpticsSpec(), _tiny_recipe(1, closed_loop=True), "gcvit-narrow", 96, init_from=model
    )
    second.initialise_from(model)
    for (name, p), q in zip(first.model.state_dict().items(), second.model.state_dict().values(), strict=True):
        # The export keeps the backbone in float16: the weights come back to its precision.
        torch.testing.assert_close(p, q, rtol=1e-3, atol=1e-3, msg=name)
    second.run(progress=False)
    meta = read_metadata(tmp_path / "b" / "model.safetensors")
    assert meta["initialised_from"]["samples_seen"] == first.samples_seen and meta["samples_seen"] == 8
    # The model card counts both runs and lists the first one's stages.
    from benchctl.training.model_card import model_card

    no_evaluation = {"snrs": [], "rows": []}
    card = model_card(tmp_path / "b" / "model.safetensors", no_evaluation, "benchctl train ...", "this machine")
    assert f"samples seen: {first.samples_seen + 8}" in card and "initialised from model.safetensors" in card
    assert card.count("  - s: mae") == 2
    other = Trainer(tmp_path / "c", OpticsSpec(), _tiny_recipe(1), "resnet", 96, init_from=model)
    with pytest.raises(CheckpointError, match="--init-from is gcvit-narrow"):
        other.run(progress=False)


def test_an_interpolated_export_is_the_weighted_mean_of_its_start_and_its_training(tmp_path):
    from benchctl.networks.checkpoint import CheckpointError, load_checkpoint, read_metadata
    from benchctl.training.model_card import model_card

    torch.manual_seed(0)
    first = Trainer(tmp_path / "a", OpticsSpec(), _tiny_recipe(2), "gcvit-narrow", 96, log=lambda *a: None)
    first.run(progress=False)
    start = first.export(tmp_path / "start.safetensors")
    recipe = _tiny_recipe(3)
    out = tmp_path / "b"

    def interpolating(init_from) -> Trainer:
        return Trainer(
            out,
            OpticsSpec(),
            recipe,
            "gcvit-narrow",
            96,
            log=lambda *a: None,
            half_export=False,
            init_from=init_from,
            interpolate=0.25,
        )

    second = interpolating(start)
    second.initialise_from(start)
    init = {k: v.clone() for k, v in second.model.state_dict().items()}
    second.run(progress=False, max_steps=2)
    # Stopped part-way and resumed in a new process (a new Trainer): the export reads the start again.
    resumed = interpolating(start)
    validation = resumed.run(progress=False)
    trained = {k[6:]: v for k, v in load_checkpoint(out / "state.safetensors")[0].items() if k.startswith("model.")}
    exported, meta = load_checkpoint(out / "model.safetensors")
    moved = 0.0
    for name, w in exported.items():
        if w.is_floating_point():
            torch.testing.assert_close(w, 0.75 * init[name] + 0.25 * trained[name], rtol=1e-5, atol=1e-6, msg=name)
            moved = max(moved, float((trained[name] - init[name]).abs().max()))
    assert moved > 1e-4  # the run trained: the mean is not the start itself
    # The state keeps the trained weights; the metrics are the exported model's, not the state's.
    assert torch.equal(resumed.model.state_dict()["backbone.head.weight"], trained["backbone.head.weight"])
    assert meta["metrics"] == validation and meta["interpolation"]["trained_weight"] == 0.25
    card = model_card(out / "model.safetensors", {"snrs": [], "rows": []}, "benchctl train ...", "here")
    assert "weights: 0.75 × those it was initialised from + 0.25 × those this run trained" in card
    # Another file under the --init-from name is refused, not averaged with.
    other = first.export(tmp_path / "other.safetensors", metrics={"different": 1.0})
    with pytest.raises(CheckpointError, match="not the --init-from file this run started from"):
        interpolating(other).run(progress=False)
    for bad in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match=f"--interpolate {bad:g}: give a weight in"):
            Trainer(tmp_path / "c", OpticsSpec(), recipe, "gcvit-narrow", 96, init_from=start, interpolate=bad)
    with pytest.raises(ValueError, match="with --init-from"):
        Trainer(tmp_path / "c", OpticsSpec(), recipe, "gcvit-narrow", 96, interpolate=0.5)
    assert not (tmp_path / "c").exists() and read_metadata(start)["kind"] == "model"


def test_a_validation_row_without_losses_of_its_own_is_saved(tmp_path):
    # A stage that ends on a 50-step log row validates with no new losses (nan): the state's
    # metadata is strict JSON, so that row's loss is null there, and the state still saves.
    from benchctl.networks.checkpoint import read_metadata

    trainer = Trainer(tmp_path, OpticsSpec(), _tiny_recipe(1), "gcvit-narrow", 96, log=lambda *a: None)
    stage = trainer.recipe.stages[0]
    trainer._record(stage, float("nan"), 1e-4, None, {"val_error_nm": 30.0, "val_open_loop_nm": 60.0})
    trainer.save_state()
    assert read_metadata(trainer.state_path)["history"][-1]["loss"] is None
    assert "nan" in (tmp_path / "log.csv").read_text().splitlines()[-1]


def test_a_stopped_training_says_its_state_is_saved_and_resumes(tmp_path):
    import signal
    import subprocess
    import sys

    out = tmp_path / "run"
    command = [sys.executable, "-m", "benchctl", "train", "--threads", "1", "--samples", "100000", "--out", str(out)]
    child = subprocess.Popen(command, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    line = ""
    while not line.startswith("starting"):
        line = child.stderr.readline()
        assert line or child.poll() is None, child.communicate()
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 128 + signal.SIGTERM, err
    assert f"its state is saved in {out}: rerun the same command to resume" in err.splitlines()[-1]
    assert (out / "state.safetensors").is_file() and "Traceback" not in err


def test_mode_weighting_scales_each_modes_error_by_its_rms_to_the_power(tmp_path):
    # --mode-weighting p: the loss is the mean of |w_j (out_j - label_j)| with w_j ∝ σ_j^-p,
    # σ_j the network's output scale (each mode's rms over the full range), mean(w) = 1.
    from dataclasses import replace

    from benchctl.training.recipe import paper_recipe, with_overrides

    recipe = with_overrides(paper_recipe(), mode_weight_power=1.0)
    assert {s.mode_weight_power for s in recipe.stages} == {1.0}
    with pytest.raises(ValueError, match="--mode-weighting"):
        with_overrides(paper_recipe(), mode_weight_power=-1.0)

    torch.manual_seed(0)
    tiny = _tiny_recipe(2)
    tiny = replace(tiny, stages=(replace(tiny.stages[0], mode_weight_power=1.0),))
    trainer = Trainer(tmp_path, OpticsSpec(), tiny, "gcvit-narrow", 96, log=lambda *a: None)
    trainer.initialise_standardisation(256)
    sigma = trainer.model.output_scale.double()
    # The full range's modal rms falls with radial order (von Kármán): tilt's is > 50× j = 210's.
    assert sigma[0] > 50 * sigma[-1]
    w = trainer._mode_weights(trainer.recipe.stages[0]).double()
    assert w.mean().item() == pytest.approx(1.0)
    torch.testing.assert_close(w * sigma, torch.full_like(w, (w * sigma)[0].item()))
    assert trainer._mode_weights(replace(trainer.recipe.stages[0], mode_weight_power=0.0)) is None

    inputs, labels = trainer.batch(0, 0)
    with torch.no_grad():
        trainer.model.eval()
        expected = ((trainer.model(inputs).double() - labels.double()) * w).abs().mean().item()
    # lr 0: the step reports the weighted loss of the weights it started from.
    got = train_step(trainer.model, trainer.optimizer, inputs, labels, "mae", 0.0, mode_weights=w.float())
    assert got == pytest.approx(expected, rel=1e-4)


def test_a_state_saved_before_the_mode_weighting_existed_resumes(tmp_path):
    # Older states' recipes have no mode_weight_power: they ran with its default (0) and resume.
    from benchctl.networks.checkpoint import load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    first = Trainer(tmp_path, OpticsSpec(), _tiny_recipe(4, batch=4), "gcvit-narrow", 96, log=lambda *a: None)
    first.run(progress=False, max_steps=2)
    tensors, meta = load_checkpoint(first.state_path)
    for stage in meta["recipe"]["stages"]:
        del stage["mode_weight_power"]
    save_checkpoint(first.state_path, tensors, meta)
    again = Trainer(tmp_path, OpticsSpec(), _tiny_recipe(4, batch=4), "gcvit-narrow", 96, log=lambda *a: None)
    assert again.resume() and again.step == 2


@pytest.mark.parametrize(
    ("option", "text", "parsed"),
    [
        ("--stage-samples", "1=4e5", ("1", 400_000)),
        ("--lr", "closed-loop=5e-5", ("closed-loop", 5e-5)),
        ("--snr", "noise=0.7:7", ("noise", (0.7, 7.0))),
        ("--r0", "closed-loop=5cm:75mm", ("closed-loop", (0.05, 0.075))),
        ("--r0", "3=0.05:0.075", ("3", (0.05, 0.075))),
        ("--stage-samples", "1=inf", None),
        ("--stage-samples", "1=nan", None),
        ("--stage-samples", "1=1.7", None),
        ("--lr", "2", None),
        ("--snr", "noise=0.7", None),
        ("--snr", "noise=1:2:3", None),
        ("--r0", "closed-loop=5:7", None),  # bare numbers above 1 are metres: a forgotten cm
        ("--r0", "closed-loop=5cm", None),
        ("--r0", "closed-loop=5furlongs:7cm", None),
        ("--r0", "closed-loop=-1cm:7cm", None),
    ],
)
def test_stage_value_options_parse_or_give_one_usage_line(option, text, parsed, capsys):
    from benchctl import cli

    argv = ["train", option, text]
    parser, _ = cli.build_parser(argv)
    if parsed is None:
        with pytest.raises(SystemExit) as exc:
            parser.parse_args(argv)
        message = capsys.readouterr().err
        assert exc.value.code == 2 and message.count("\n") == 1 and text in message
    else:
        args = parser.parse_args(argv)
        assert vars(args)[option[2:].replace("-", "_")] == [parsed]
