"""The modal integrator and its per-order leak, against the closed forms of the recursion
c_k = (1 − l)·c_(k−1) − g·e and Noll's count of n + 1 modes in radial order n."""

from __future__ import annotations

import numpy as np
import pytest

from benchctl.loop.controller import Integrator, modal_leak


def test_the_leak_spares_the_radial_orders_below_its_first():
    leak = modal_leak(209, 0.02, from_order=4)
    # Orders 1-3 hold 2 + 3 + 4 = 9 modes (Noll j = 2-10); j = 11 opens order 4.
    assert np.all(leak[:9] == 0)
    assert np.allclose(leak[9:], 0.02)
    assert np.allclose(modal_leak(209, 0.02, from_order=1), 0.02)
    # Order 19 (the last of the 209) starts at j = 19·20/2 + 1 = 191: from it on only its 20 modes.
    assert np.count_nonzero(modal_leak(209, 0.01, from_order=19)) == 20


def test_a_constant_estimate_integrates_without_the_leak_and_settles_with_it():
    gain, leak, frames = 0.5, 0.05, 60
    integrator = Integrator(20, gain, modal_leak(20, leak, from_order=3))
    estimate = np.full(20, 0.1, np.float32)
    for _ in range(frames):
        command = integrator.update(estimate)
    # Orders 1-2 (j = 2-6, five modes): a pure integrator, −g·e·k.
    assert np.allclose(command[:5], -gain * 0.1 * frames, rtol=1e-5)
    # The rest: the geometric sum −g·e·(1 − (1 − l)^k)/l, on its way to −g·e/l.
    expected = -gain * 0.1 * (1 - (1 - leak) ** frames) / leak
    assert np.allclose(command[5:], expected, rtol=1e-5)


@pytest.mark.parametrize(("leak", "from_order"), [(-0.01, 1), (1.0, 1), (0.01, 0)])
def test_a_leak_out_of_range_is_refused(leak, from_order):
    with pytest.raises(ValueError, match="leak"):
        modal_leak(10, leak, from_order)


def test_a_per_mode_leak_out_of_range_is_refused():
    with pytest.raises(ValueError, match=r"leak must be in \[0, 1\)"):
        Integrator(3, 0.5, np.array([0.0, 0.5, 1.0]))
