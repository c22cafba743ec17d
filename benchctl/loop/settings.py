"""The loop's settings: one strict type, read from the bench config's ``loop:`` section and
handed to the executor as it is; command-line overrides make a validated copy.

Quantities take units (``rate_hz: 250Hz``, ``clip_rad: 10rad``); a bare number is in the unit
the key names.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, model_validator

from benchctl.optics.units import Frequency_hz, Length_m, Phase_rad, parse_angle_deg, parse_list, parse_speed_m_s

Speeds_m_s = Annotated[
    list[Annotated[float, Field(ge=0, le=100)]], BeforeValidator(lambda v: parse_list(v, parse_speed_m_s))
]
Angles_deg = Annotated[
    list[Annotated[float, Field(ge=-360, le=360)]], BeforeValidator(lambda v: parse_list(v, parse_angle_deg))
]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ReconstructorSettings(_Strict):
    name: str = Field(
        "linear",
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$",
        description="installed reconstructor (entry-point group benchctl.reconstructors): linear, "
        "truth (simulation only), or a plugin's name",
    )
    checkpoint: str | None = Field(
        None,
        min_length=1,
        description="the estimator's model file, relative to the config file's folder; null: its default",
    )
    symmetry_average: Literal[1, 2, 4, 8] = Field(
        1,
        description="network estimators (gcvit): average the estimate over this many of the pyramid's "
        "symmetries (1: none; 2: 180° rotation; 4: the mirrors in x and y; 8: every rotation and mirror "
        "of the square), the frames run as one batch; the other estimators ignore it",
    )
    device: str = Field(
        "cpu",
        pattern=r"^(cpu|cuda(:[0-9]+)?)$",
        description="network estimators (gcvit): the torch device the network runs on: cpu (ONNX Runtime), "
        "or cuda / cuda:N (a GPU, the forward pass replayed as a CUDA graph); the other estimators ignore it",
    )


class LoopSettings(_Strict):
    reconstructor: ReconstructorSettings = Field(
        default_factory=ReconstructorSettings, description="the estimator: {name, checkpoint}"
    )
    gain: float = Field(0.5, gt=0, le=1, description="integrator gain (0 < g <= 1)")
    leak: float = Field(0.0, ge=0, lt=1, description="integrator leak per frame (0 <= leak < 1)")
    leak_from_order: int = Field(
        1,
        ge=1,
        le=100,
        description="the leak acts on the modes of this radial order and above (1: every mode, "
        "tip/tilt included); the lower orders integrate without it",
    )
    rim_filter_energy: float | None = Field(
        0.95,
        gt=0.5,
        lt=1,
        description="linear reconstructor: leave out the command directions with more than this "
        "fraction of their phase energy in the outermost ring of model pixels (null: keep all; README, 'Pupil rim')",
    )
    clip_rad: Phase_rad | None = Field(
        None,
        gt=0,
        le=1e4,
        description="per-mode command clip, rad rms (0 < clip <= 10000); null: each mode's SLM limit, the "
        "amplitude at which its steepest slope reaches pi rad per SLM pixel (past it the wrapped pattern aliases)",
    )
    close_at_frame: int = Field(100, ge=0, le=10**7, description="frame at which the loop closes")
    frames: int = Field(1000, ge=1, le=10**7, description="frames per loop run (1 to 1e7)")
    rate_hz: Frequency_hz = Field(250.0, gt=0, le=1e4, description="loop rate, Hz (0 < f <= 10 kHz)")
    wind_speeds_m_s: Speeds_m_s = Field(
        [5.0, 10.0],
        min_length=1,
        max_length=10,
        description="frozen-flow layer speeds, m/s (one per layer, 0 to 100 m/s)",
    )
    wind_directions_deg: Angles_deg = Field(
        [0.0, 90.0],
        min_length=1,
        max_length=10,
        description="direction each frozen-flow layer's wind blows toward, deg counter-clockwise "
        "from +x (columns) toward +y (rows), one per layer",
    )
    L0_m: Length_m = Field(25.0, gt=0, le=1e4, description="turbulence outer scale, m (0 < L0 <= 10 km)")
    divergence_residual_ratio: float = Field(
        1.5,
        gt=1,
        le=100,
        description="simulated bench: open the loop when the inner-pupil (r < 0.9 R) residual rms passes this "
        "multiple of the uncorrected turbulence rms there in the same frame (the truth is known only in simulation)",
    )
    divergence_strehl_ratio: float = Field(
        0.5,
        gt=0,
        lt=1,
        description="open the loop when the Strehl, averaged over divergence_window_frames, falls "
        "below this fraction of the open-loop Strehl",
    )
    divergence_command_rad: Phase_rad = Field(
        50.0, gt=0, le=1e4, description="open the loop when the command norm passes this, rad"
    )
    divergence_window_frames: int = Field(
        10,
        ge=1,
        le=10**4,
        description="frames the Strehl is averaged over for the divergence safety; it trips "
        "only below the best such average since the close and after this many closed frames",
    )

    camera_timeout_s: float = Field(1.0, gt=0, le=60, description="WFS and science camera grab timeout, s")
    on_camera_timeout: Literal["skip", "abort"] = Field(
        "skip", description="a WFS grab that times out: 'skip' holds the command and goes on; 'abort' ends the run"
    )
    max_consecutive_timeouts: int = Field(
        5, ge=0, le=10**4, description="consecutive WFS timeouts after which the run ends as a fault"
    )

    @model_validator(mode="after")
    def _one_direction_per_layer(self) -> LoopSettings:
        if len(self.wind_speeds_m_s) != len(self.wind_directions_deg):
            raise ValueError(
                f"wind_speeds_m_s has {len(self.wind_speeds_m_s)} layers but wind_directions_deg has "
                f"{len(self.wind_directions_deg)}; give one direction per speed"
            )
        return self

    def with_overrides(self, **overrides: Any) -> LoopSettings:
        """A validated copy with the ``overrides`` that are not None (field names, values in
        the fields' units); the same bounds as the config apply."""
        changed = {key: value for key, value in overrides.items() if value is not None}
        unknown = sorted(set(changed) - set(type(self).model_fields))
        if unknown:
            raise ValueError(f"unknown loop setting(s) {', '.join(unknown)}")
        try:
            return type(self).model_validate({**self.model_dump(), **changed})
        except ValidationError as exc:
            first = exc.errors(include_url=False)[0]
            key = ".".join(map(str, first["loc"])) or "loop"
            raise ValueError(f"loop setting {key}: {first['msg'][0].lower()}{first['msg'][1:]}") from None
