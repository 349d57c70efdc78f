# Scenes off the table's plane for `clfnet generate --config` (issue 36; clfnet/data/offplane.py):
# half the cubes on blocks up to 40 mm high (the robustness suite's `blocks` severity), a third
# of the layouts with a cube stacked on another, and the table itself within 3 cm of its config
# height (randomize.table_mm). The labels are the cLf of the true poses; a covered cube is no target.
off_plane:
  p_block: 0.5
  block_mm: [0, 40]
  p_stack: 0.33
  stacked: 1
randomize:
  table_mm: [-30, 30]
