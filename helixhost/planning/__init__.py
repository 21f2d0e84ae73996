"""Build planning: pack parts into a machine's annulus (:mod:`.pack`) and estimate a job before it
is committed to hours of machine time (:mod:`.estimate`).

Public API::

    pack(specs, machine, gap_mm=3.0, rotate="z", ...) -> PackResult   (helixhost.planning.pack)
    write_job(result, path) / pack_picture(result, path)
    estimate(job, machine, preflight=True, workers=2) -> Estimate     (helixhost.planning.estimate)
"""
