# Example job: four built-in propellers around the axis of helix-mini.
#   helixhost slice config/jobs/example.yaml --machine helix-mini --out /tmp/props
# Keys (unknown keys are rejected):
#   name            job name (default: the file name)
#   machine         optional machine profile this job was laid out for
#   parts[]         one entry per part:
#     file            mesh file (STL/OBJ/PLY/3MF), relative to this job file, or builtin:propeller
#     units           mm (default), cm, m, inch
#     translate_mm    [x, y, z] where the part goes, machine frame (z axis = arm axis, z = 0 = z reference):
#                     its bounding box's xy centre at (x, y), its bottom at z; omit it to centre the part
#                     on +x at mid-annulus radius with its bottom at z0
#     rotate_deg      [rx, ry, rz] about the part's own centre, applied before the translation
#     copies          number of copies (default 1), placed around the z axis ...
#     copy_pitch_deg  ... this many degrees apart (default 360 / copies)
name: four propellers
machine: helix-mini
parts:
  - file: builtin:propeller         # at 0 and 180 degrees
    translate_mm: [50.16, 0, 0]
    copies: 2
  - file: builtin:propeller         # at 90 and 270 degrees, each turned 60 degrees on its own axis
    rotate_deg: [0, 0, 60]
    translate_mm: [0, 50.16, 0]
    copies: 2
