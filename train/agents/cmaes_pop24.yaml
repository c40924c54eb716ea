# cmaes_tiles with pycma's own population for the controller's 867 weights, 4 + int(3 ln 867) = 24 candidates
# a generation instead of 16 (`sb3-wm train cmaes --config cmaes_pop24`). 40 generations of 24 x 2 tracks stay
# within the 2 million env frames of the solve issue on a WM2. docs/results.md lists what each seed scored.
algo: cmaes
base: cmaes_tiles          # every other setting as there

popsize: 24                # pycma's default for 867 parameters (cmaes_tiles: 16; Ha & Schmidhuber: 64)
