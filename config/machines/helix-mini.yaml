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
