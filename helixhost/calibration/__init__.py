"""Commissioning a helix machine (issue 14): bleed and shrink compensation, calibration jobs and sheets,
corrections from the operator's readings.

- :mod:`.bleed`: the bleed erosion on the print grid (``HelixSlicer.runs`` / ``coverage`` use it when the
  profile's ``compensation:`` section sets a bleed) and the check that names parts the bleed erases;
- :mod:`.scale`: the shrink scale applied to parts where they are placed (``helixhost.model``);
- :mod:`.jobs`: ``helixhost calibrate KIND``: nozzle-check, head-align, density-ladder, coupon;
- :mod:`.apply`: ``helixhost calibrate apply KIND``: readings -> new profile values, diff, history.
"""
