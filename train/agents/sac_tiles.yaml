# SAC on [z, h] as sac_sampled, with a training-only charge for each skipped tile at the step that leaves it behind
# (`sb3-wm train sac --config sac_tiles`): a CarRacing lap ends only once every tile is visited, so a cut corner
# costs the rest of the episode; the charge shows the critics that cost where the corner was cut. Paid back if the
# car visits the tile later; selection and evaluation see the real env. Not in the paper; docs/results.md gives
# what it measured: over three seeds 793.5, 863.2 and 903.3, a mean of 853.3 (sac_sampled: 815.4, 863.8, 845.9).
algo: sac
base: sac_sampled          # every other setting as there

skipped_tile_penalty: 10.0 # per skipped tile (30 on seed 2: 655.3, more tracks lost)
skipped_tile_charge: skip  # at the skip, not at the episode's end (the default, which CMA-ES uses)
