# helix-mini: a small machine that keeps tests and the demo fast.
# Two 430-nozzle heads at 360 npi, staggered by 3 degrees, 4 nozzles of overlap, radius 20..80 mm.
name: helix-mini
description: small helix binder-jet machine, 2 x 430 nozzles, 20..80 mm
layer_mm: 0.4
z0_mm: 0.0
phi0_deg: 0.0
lines_per_rev: auto
line_rate_hz: 10000
bits_per_pixel: 2
drop_volumes_pl: [0, 6, 12, 18]
build_height_mm: 100
nozzles_out: []
binder_fill: 0.75        # binder per area = this fraction of one largest drop per pitch x pitch cell
seam_policy: feather     # head overlaps: feather (linear cross-fade) or hard (split at the middle)
heads:
  - {nozzles: 430, pitch_mm: 0.0705556, radius_mm: 20.0000, phase_deg: 0.0, dz_mm: 0.0}
  - {nozzles: 430, pitch_mm: 0.0705556, radius_mm: 50.0567, phase_deg: 3.0, dz_mm: 0.0}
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
