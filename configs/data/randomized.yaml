# A randomised lab for `clfnet generate --config` (issue 35; clfnet/data/randomize.py): each
# sample draws each factor uniformly from its range. The ranges reach the robustness suite's
# "calibrated lab" to "careless lab" severities of the factors that exist at generation time
# (`clfnet robustness --list`): a rig off by up to 1 degree and 10 mm, the table within 2 cm,
# the light turned up to 30 degrees and 20% dimmer or brighter, cubes of another paint batch,
# up to three distractors, and a camera's noise up to 5 levels of 255.
randomize:
  camera_deg: [0, 1]
  camera_mm: [0, 10]
  table_mm: [-20, 20]
  light_deg: [0, 30]
  light_intensity: [-20, 20]
  light_colour: [-10, 10]
  cube_shade: [-20, 20]
  distractors: [0, 3]
  noise: [0, 5]
