# helix-ref: the reference machine every benchmark uses.
# Six 1024-nozzle heads at 360 npi in two staggered rows (odd heads trail the even ones by
# 2 degrees), 4 nozzles of overlap at each seam, from radius 60 mm out to about 492 mm.
# L is derived from the outermost nozzle so that its drop spacing r*2*pi/L <= the nozzle pitch.
name: helix-ref
description: reference helix binder-jet machine, 6 x 1024 nozzles, 60..492 mm
layer_mm: 0.4            # s: lead of the lead screw = z rise per revolution
z0_mm: 0.0               # height of the arm reference at the z reference (turns = 0)
phi0_deg: 0.0            # arm angle at the z reference
lines_per_rev: auto      # L; auto = ceil(2*pi*r_outer / pitch)
line_rate_hz: 10000      # encoder line triggers per second at print speed
bits_per_pixel: 2
drop_volumes_pl: [0, 6, 12, 18]   # drop volume of each greyscale level
build_height_mm: 1500
nozzles_out: []          # disabled nozzles (0-based, arm order from the inside out)
binder_fill: 0.75        # binder per area = this fraction of one largest drop per pitch x pitch cell
seam_policy: feather     # head overlaps: feather (linear cross-fade) or hard (split at the middle)
heads:
  - {nozzles: 1024, pitch_mm: 0.0705556, radius_mm: 60.0000, phase_deg: 0.0, dz_mm: 0.0}
  - {nozzles: 1024, pitch_mm: 0.0705556, radius_mm: 131.9667, phase_deg: 2.0, dz_mm: 0.0}
  - {nozzles: 1024, pitch_mm: 0.0705556, radius_mm: 203.9333, phase_deg: 0.0, dz_mm: 0.0}
  - {nozzles: 1024, pitch_mm: 0.0705556, radius_mm: 275.9000, phase_deg: 2.0, dz_mm: 0.0}
  - {nozzles: 1024, pitch_mm: 0.0705556, radius_mm: 347.8667, phase_deg: 0.0, dz_mm: 0.0}
  - {nozzles: 1024, pitch_mm: 0.0705556, radius_mm: 419.8333, phase_deg: 2.0, dz_mm: 0.0}
# consumables and service (issue 23; helixhost/geometry/service.py documents every key)
recoating:                  # sand spread per revolution = annulus area x layer_mm x overfill
  overfill: 1.15
  bulk_density_g_cm3: 1.45  # sand counted in kg
  activator_ml_per_kg: 2.0  # activator premixed into the sand
head_health:
  warn_below: 7             # head health 0-10 (10 - one point per 0.5 % of its nozzles out)
  redistribute_limit: 0.03  # density compensation cannot carry more than 3 % of a head's nozzles out
maintenance:
  - {item: head-wipe, every: {drops: 2.0e+9, days: 1}, description: wipe the nozzle plates}
  - {item: head-replace, every: {drops: 5.0e+12}, blocking: true, description: replace a worn printhead}
  - {item: screw-lube, every: {revolutions: 100000, days: 90}, description: lubricate the lead screw}
  - {item: hopper-clean, every: {jobs: 20, days: 14}, description: empty and clean the sand hopper}
  - {item: filter, every: {hours: 500}, description: replace the binder filter}
