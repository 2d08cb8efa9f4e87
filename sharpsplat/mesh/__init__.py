"""Meshes from a trained run, and their accuracy against a known surface.

Modules:
    fusion     TSDF fusion of rendered depth + colour over the training views (Open3D),
               marching cubes, quadric decimation, georeferencing; `extract_run_mesh`
    io         mesh files: PLY (Open3D), OBJ and glTF (.glb/.gltf), atomically; `read_mesh`
    accuracy   accuracy, completeness, Chamfer, F-score, normal consistency against the town's
               ground-truth building surfaces, inside the footprints
    cli_mesh   the `sharpsplat mesh` verb, and the `eval --mesh` report
"""
