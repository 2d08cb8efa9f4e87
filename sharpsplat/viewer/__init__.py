"""The web viewer: `sharpsplat view RUN [RUN2 ...]` serves trained models on localhost with
viser (its WebGL Gaussian-splat renderer), the training cameras as frustums, the held-out views
as jump-to buttons and a switch between runs at the same camera.

Modules (imported directly; this package imports nothing, so `sharpsplat --help` stays light,
and only ``server`` imports viser, inside its functions):
    geometry   numpy only: Gaussians -> viser's splat arrays, our cameras -> viser's camera
    runs       run folders -> models and the dataset's cameras (when the dataset is there)
    server     serve(): the viser server, its GUI, the camera jumps (a `Viewer` handle)
    cli_view   the `sharpsplat view` verb
    browser    a headless Chromium (selenium) that opens the viewer and takes screenshots:
               the browser test, the benchmark, the docs' screenshot
"""
