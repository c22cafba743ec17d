# The simulated twin of the PULPOS bench: the default config of every benchctl command.
# Non-modulated pyramid WFS on the compact (CPU-sized) model grid. Quantities take units
# ("1.5m", "550nm", "250Hz"); a bare number is in the unit the key names.
# `benchctl config show` prints this file with every default filled in.

name: sim                      # written into calibrations and recordings
preset: compact                # model geometry: compact (40 px sub-pupils) or paper (68 px)

telescope:
  diameter_m: 1.5m             # pupil diameter the turbulence is scaled to (the paper's 1.5 m)
  wavelength_m: 550nm          # WFS wavelength; model phases are radians at this wavelength
  central_obstruction: 0       # fraction of the diameter; the bench's pupil is unobstructed

# One driver per device, by its installed name (`benchctl drivers list`); `settings:` are
# the driver's own and are checked against its schema. The twins share one light path:
# turbulence -> SLM -> PyWFS camera and science camera.
slm:
  driver: sim-slm              # Meadowlark HSP1920 geometry: 1152x1920 panel, 9.2 um, 560 px pupil
  settings:
    wavelength_m: 550nm        # wavelength of its (linear) LUT: must equal telescope.wavelength_m
wfs_camera:
  driver: sim-wfs-camera       # Emergent HR-500-S-M geometry: 620x812 sensor, 620x620 ROI, 110 px sub-pupils
  settings:
    exposure_s: 1ms            # exposure at open()
    pixel_format: Mono12       # Mono12 (uint16); Mono8 steps are ~4 % of the pupil level,
                               # larger than the signal of a 0.1 rad push-pull
science_camera:
  driver: sim-science-camera   # images the PSF at simulation.science sampling
  settings:
    exposure_s: 1ms
    pixel_format: Mono12       # uint16, LSB-aligned

simulation:                    # the twin's physics; only simulated devices read it
  # preset: compact            # the twin's optics grid; defaults to the bench's preset above
  seed: 1                      # every random draw of the twin (noise) derives from it
  modulation_lambda_over_d: 0  # PyWFS modulation radius; 0 is the paper's non-modulated PyWFS
  misregistration:             # where the model frame lands on the WFS camera
    shift_px: [0.0, 0.0]       # (dx, dy) shift of the pupil images, camera px
    rotation_deg: 0.0          # rotation about the ROI centre
    magnification: 1.0         # scale of the pupil images, 1 = nominal 110 px sub-pupils
  source:
    magnitude: null            # null: noiseless images; a magnitude (e.g. 5) adds photon noise
    zero_point_photons_per_s: 1.0e10  # photons/s of a magnitude-0 source on each camera
  latency_frames: 0            # WFS frames after an SLM write that still show the old state: 0 is
                               # the paper's one-frame loop delay (and its bench at 10 Hz, where the
                               # SLM settles within a frame); 1 doubles the delay, which costs about
                               # half the Strehl with the paper's wind
  science:
    pad_factor: 4              # science camera px per lambda/D
    crop_px: 128               # side of the science image, px (at most pad_factor x sub-pupil px)
    photon_noise: false        # false: noiseless science PSF at any magnitude (SNR is the WFS's)

calibration:
  modes: 209                   # Noll j = 2 .. 210, piston excluded (the paper's 209)
  amplitude_rad: 0.1           # push-pull amplitude per mode, rad rms
  averages: 1                  # frames averaged per push and per pull
  settle_frames: 1             # frames dropped after each SLM write (one frame of latency)
  method: tsvd                 # reconstructor inversion: tsvd or tikhonov
  rcond: 1.0e-3                # tsvd: drop singular values below rcond * s_max
  tikhonov_alpha: 1.0e-2       # tikhonov: regularisation, relative to s_max

loop:
  reconstructor:
    name: gcvit                # the estimator (installed: linear, gcvit, truth, plugins'): the GCViT
                               # shipped in the package reads the non-modulated PyWFS image
    checkpoint: null           # its model file, relative to this file; null: the estimator's default
    symmetry_average: 2        # the GCViT's estimate averaged with its estimate of the frame turned by 180°
                               # (the pyramid's symmetry): frozen r0 = 6 cm 78 -> 74 nm for twice the
                               # network's time; 4 adds the two mirrors (README, "Symmetry averaging")
  gain: 0.5                    # integrator gain (the paper's simulations)
  leak: 0.02                   # integrator leak per frame: the GCViT's loop settles where the network
                               # reads almost none of the high orders left and, without a leak, drifts
                               # there until the safety opens it (README, "The GCViT estimator";
                               # benchmarks/results/gcvit_loop_stall.json); the linear loop needs none
  leak_from_order: 4           # ... on radial orders 4 and up only: orders 1-3, which the network reads
                               # well, integrate without it, so tip/tilt keeps no (leak/gain)·command error
  rim_filter_energy: 0.95      # linear reconstructor: leave out the command directions with > 95 % of
                               # their energy in the outermost ring of model pixels, which the sensor
                               # sees around a flat wavefront but not in closed loop, so they drift
                               # (README, "Pupil rim"; benchmarks/results/pupil_rim.json, remedies)
  clip_rad: null               # per-mode command clip, rad rms; null: each mode's SLM limit (slope of pi rad/px)
  close_at_frame: 100          # open-loop frames before the loop closes
  frames: 1000                 # frames per run
  rate_hz: 250Hz               # loop rate (the paper's sequences)
  wind_speeds_m_s: [5, 10]     # two frozen-flow layers (the paper's 5 and 10 m/s)
  wind_directions_deg: [0, 90] # where each layer blows toward: 0 = +x (columns), 90 = +y (rows)
  L0_m: 25m                    # outer scale of the von Karman turbulence
  divergence_residual_ratio: 1.5 # sim: open the loop, SLM flat, when the inner-pupil residual passes 1.5x
                               # the turbulence there in that frame ...
  divergence_strehl_ratio: 0.5 # ... or the Strehl (mean of the last divergence_window_frames) falls
                               # below half the open-loop Strehl ...
  divergence_command_rad: 200  # ... or the command norm passes 200 rad (the turbulence's own 209-mode norm
                               # reaches ~55 rad at D/r0 = 150, the paper's strongest); never at the loop's best Strehl
  divergence_window_frames: 10

recording:                     # what `close-loop` records (benchctl-data/recordings/*.mcap)
  images: true                 # false: telemetry, estimate and command only (README: sizes per 1000 frames)
  every_frames:                # topic: record every N frames; telemetry is always every frame
    /slm/phase: 10
  compression: zstd            # zstd, lz4 or none

data_dir: benchctl-data        # calibrations, recordings, plots; relative to the working directory
