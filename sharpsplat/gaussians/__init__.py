"""The Gaussians: parameters and activations, initialisation, PLY I/O, rendering a model from a
view, and the densification strategies.

Modules:
    model     GaussianModel (parameters, optimizers, state)
    render    render_view(): where the model meets `sharpsplat.render.rasterize`
    filter3d  Mip-Splatting's 3D smoothing filter (per-Gaussian variance from the cameras)
    strategy  the Strategy interface, Inria's DefaultStrategy, make_strategy()
    mcmc      MCMCStrategy (relocation, growth to a cap, position noise, L1 terms)
    ops       row operations that change parameters and Adam state together
    ply       the standard 3DGS PLY layout
    sh        spherical-harmonics helpers
"""
