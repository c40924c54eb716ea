# SAC on [z, h] as sac_sampled, with a training-only charge for each skipped tile at the step that leaves it behind
# (`sb3-wm train sac --config sac_tiles`): a CarRacing lap ends only once every tile is visited, so a cut corner
# costs the rest of the episode; the charge shows the critics that cost where the corner was cut. Paid back if the
# car visits the tile later; selection and evaluation see the real env. Not in the paper; docs/experiments/sac.md
# gives what it measured, and results/ its test-split score.
algo: sac
base: sac_sampled          # every other setting as there

skipped_tile_penalty: 10.0 # per skipped tile
skipped_tile_charge: skip  # at the skip, not at the episode's end (the default, which CMA-ES uses)
