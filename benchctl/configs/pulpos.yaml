# The PULPOS bench (paper, sec. 4): a Meadowlark HSP1920 SLM as turbulence generator and
# corrector, an Emergent HR-500-S-M camera behind the non-modulated PyWFS and another as the
# science camera, a 635 nm fibre laser. No simulation: section, as nothing here is simulated.
# Before the first run: set the SDK paths, the LUT and the two serials below for your bench,
# then `benchctl drivers check --config pulpos.yaml` (README, "On the real bench").
# Relative paths (*_path, *_file, *_dir keys) are relative to this file's folder.

name: pulpos                   # written into calibrations and recordings
preset: paper                  # model geometry: 68 px sub-pupils, as the paper's networks

telescope:
  diameter_m: 1.5m             # the telescope the bench emulates: r0 is scaled to it (D/r0 = 25 at 6 cm)
  wavelength_m: 635nm          # the fibre laser; model phases are radians at this wavelength
  central_obstruction: 0       # the 5 mm aperture stop is unobstructed

slm:
  driver: meadowlark-slm       # Blink SDK C wrapper through ctypes (no pip package needed)
  settings:
    sdk_path: 'C:\Program Files\Meadowlark Optics\Blink OverDrive Plus\SDK'  # folder holding Blink_C_wrapper and its .h
    # sdk_variant: pcie-legacy-8-8  # only if the SDK ships no Blink_C_wrapper.h: the variant is read from the header
    sdk_lut_file: luts/slm_at635.lut   # the panel's LUT at 635 nm, loaded into the SDK (Meadowlark: slm<serial>_at635.lut)
    board: 1                   # Blink board index, 1-based
    sdk_bit_depth: 12          # Create_SDK's bit depth on the 8-argument SDKs: 12 for the HSP1920
    two_pi_level: 256          # with a LUT calibrated at 635 nm the 8 bits span one wave
    write_timeout_s: 1s        # longest wait for ImageWriteComplete
    shape_px: [1152, 1920]     # (rows, cols) of the panel, checked against the board at open
    pixel_pitch_m: 9.2um       # HSP1920 pixel pitch
    bit_depth: 8               # bits per pixel of the images sent (the LUT maps them to 12-bit drive)
    pupil_diameter_px: 560     # side of the square phase map the beam fills (the paper's 560 x 560)
    wavelength_m: 635nm        # wavelength the LUT is calibrated for: must equal telescope.wavelength_m

wfs_camera:
  driver: emergent-camera      # eSDK through EVT_Py (Emergent publishes no GenTL producer)
  settings:
    serial: WFS-SERIAL         # replace with the camera's serial number, as eCapture lists it
    emergent_dir: /opt/EVT     # the eSDK install folder (EMERGENT_DIR)
    pixel_format: Mono12       # delivered frames: uint16, LSB-aligned; Mono8 steps are larger than a push-pull signal
    device_pixel_format: Mono12Packed  # on the wire: 1.5 bytes per pixel
    sensor_shape_px: [620, 812]    # (rows, cols) of the sensor: check against the camera's WidthMax/HeightMax
    roi_shape_px: [620, 620]   # the square crop holding the four sub-pupils (110 px each)
    roi_offset_px: [0, 96]     # (row, col) of the ROI's corner: centred, (812 - 620) / 2 = 96
    exposure_s: 1ms            # exposure at open(); keep the brightest pupil pixel below saturation
    trigger: software          # one frame per loop step, exposed after the SLM write
    reconnect_attempts: 1      # re-open the camera once if its link drops during a run

science_camera:
  driver: emergent-camera
  settings:
    serial: SCIENCE-SERIAL     # replace with the camera's serial number
    emergent_dir: /opt/EVT
    pixel_format: Mono12       # 12-bit for the PSF's dynamic range (uint16, LSB-aligned)
    device_pixel_format: Mono12Packed
    sensor_shape_px: [620, 812]
    roi_shape_px: [620, 620]
    roi_offset_px: [0, 96]
    exposure_s: 1ms            # the diffraction-limited peak must not saturate (Strehl uses the peak)
    trigger: software
    reconnect_attempts: 1
    psf_reference_file: psf_reference.npy  # diffraction-limited PSF on this ROI at this exposure, offset removed

calibration:
  modes: 209                   # Noll j = 2 .. 210 by push-pull, as on the bench in the paper
  amplitude_rad: 0.1           # push-pull amplitude per mode, rad rms at 635 nm
  averages: 4                  # frames averaged per push and per pull: the bench frames are noisy
  settle_frames: 1             # frames dropped after each SLM write (the SLM settles within one)
  method: tsvd                 # reconstructor inversion: tsvd or tikhonov
  rcond: 1.0e-3                # tsvd: drop singular values below rcond * s_max
  tikhonov_alpha: 1.0e-2       # tikhonov: regularisation, relative to s_max

loop:
  gain: 0.3                    # the paper's bench gain
  leak: 0                      # integrator leak per frame
  clip_rad: null               # per-mode command clip, rad rms; null: each mode's SLM limit (slope of pi rad/px)
  close_at_frame: 100          # as in the paper
  frames: 400                  # covers the paper's integrated PSF, frames 100 to 300
  rate_hz: 10Hz                # the bench loop rate in the paper
  wind_speeds_m_s: [5, 10]     # two frozen-flow layers written on the SLM
  wind_directions_deg: [0, 90] # where each layer blows toward: 0 = +x (columns), 90 = +y (rows)
  L0_m: 25m                    # outer scale of the von Karman turbulence
  divergence_residual_ratio: 1.5 # sim: open the loop, SLM flat, when the residual passes 1.5x the turbulence of that frame
  divergence_command_rad: 50   # command norm past which the same happens

data_dir: benchctl-data        # calibrations, recordings, plots; relative to the working directory
