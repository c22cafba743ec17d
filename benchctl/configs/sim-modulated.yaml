# The simulated twin with a 3 lambda/D modulated PyWFS: the linear-reconstructor baseline the
# paper compares against. Only what differs from the defaults is written here; calibration:
# and loop: take theirs (`benchctl config show sim-modulated.yaml` prints them all).

name: sim-modulated            # written into calibrations and recordings
preset: compact                # model geometry: compact (32 px sub-pupils) or paper (68 px)

telescope:
  diameter_m: 1.5m             # pupil diameter the turbulence is scaled to
  wavelength_m: 550nm          # WFS wavelength; model phases are radians at this wavelength

slm:
  driver: sim-slm              # Meadowlark HSP1920 geometry: 1152x1920 panel, 9.2 um, 560 px pupil
  settings:
    wavelength_m: 550nm        # wavelength of its (linear) LUT: must equal telescope.wavelength_m
wfs_camera:
  driver: sim-wfs-camera       # Emergent HR-500-S-M geometry: 620x620 ROI, 110 px sub-pupils
  settings:
    exposure_s: 1ms            # exposure at open()
science_camera:
  driver: sim-science-camera   # images the PSF at simulation.science sampling
  settings:
    exposure_s: 1ms

simulation:                    # the twin's physics; only simulated devices read it
  seed: 1                      # every random draw of the twin (noise) derives from it
  modulation_lambda_over_d: 3 lambda/D  # circular modulation radius of the PyWFS
  latency_frames: 0            # WFS frames after an SLM write that still show the old state: 0 is
                               # the paper's one-frame loop delay (and its bench at 10 Hz, where the
                               # SLM settles within a frame); 1 doubles the delay, which costs about
                               # half the Strehl with the paper's wind

loop:
  leak: 0                      # integrator leak per frame: none, the rim filter holds the rim (README, "Pupil rim")
