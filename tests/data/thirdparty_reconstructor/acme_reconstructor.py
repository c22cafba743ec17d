"""A third-party reconstructor that reads the network input (the full normalised model-grid
frame), as a network would, and maps it through the calibration's matrix.

The network input is N = I/ΣI − I0/ΣI0 over the whole frame; on the valid pixels the
calibrated signal is S = I/ΣI_valid − I0/ΣI0_valid. For small aberrations the valid share of
the light hardly changes, so S ≈ N·ΣI0/ΣI0_valid there, and the matrix closes the loop.
``warm_up`` must come before the first estimate: the fixture fails loudly if it does not.
"""

import numpy as np


class FrameMVM:
    name = "acme-frame"
    input_kind = "model_frame"

    def __init__(self, calibration):
        self.valid = calibration.valid_mask
        reference = calibration.reference_model.astype(np.float64)
        self.scale = np.float32(reference.sum() / reference[self.valid].sum())
        self.matrix = np.asarray(calibration.reconstructor, np.float32)
        self.n_modes = self.matrix.shape[0]
        self.warmed = False

    def warm_up(self):
        self.warmed = True

    def estimate(self, x):
        if not self.warmed:
            raise RuntimeError("acme-frame: estimate() before warm_up()")
        if x.shape != self.valid.shape:
            raise RuntimeError(f"acme-frame: expected the (F, F) network input, got {x.shape}")
        return self.matrix @ (x[self.valid] * self.scale)


def make(context):
    return FrameMVM(context.calibration)
