# The table alone off its config height for `clfnet generate --config` (issue 36): each sample's
# table (and the cubes resting on it) drawn within 3 cm above or below `sim.scene.table_top_z`
# (randomize.table_mm), the robustness suite's `table_height` severity of +-30 mm; nothing else
# changes (no blocks, no stacks, the rig, light and cubes as calibrated). The labels are the cLf
# of the true poses. With `--geometry fitted` the loop measures each episode's table from the pair.
randomize:
  table_mm: [-30, 30]
