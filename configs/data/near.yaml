# Tool poses concentrated near the cubes, where the last 2 cm of a reach are decided (issue 37's
# learning curve): the half of the samples whose distance from the anchor cube is |N(0, sigma)|
# draws it with sigma 7.5 cm instead of SPEC §5's 15 cm (within 5 cm of the cube: about 29% of
# all samples against 17%); the other half stays U(0, 0.6 m), so the far workspace keeps its
# coverage. Made by `clfnet generate --config configs/data/near.yaml --out data/near.zarr
# --samples 10000 --seed 0 --width 256 --height 192`.
sampling:
  sigma: 0.075
