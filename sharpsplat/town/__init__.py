"""The procedural UAV town: SharpSplat's built-in example dataset (a data generator, kept apart
from the loaders in `sharpsplat.scene`; it writes an ordinary COLMAP dataset).

Modules:
    layout     the town's solids (buildings, roofs, trees, cars) and the flight's ground plan
    raycast    the numpy ray caster: supersampled images, exact building masks, depth
    surface    the exact building surfaces (gt_mesh.ply), for mesh accuracy
    generate   generate_town(): lay out, fly, render and write the dataset atomically
    cli_town   the `sharpsplat town` verb
"""
