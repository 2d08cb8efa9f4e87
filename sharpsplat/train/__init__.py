"""Training: the loop of standard 3DGS and the plug-in terms added to its loss (docs/training.md).

Modules:
    loop             Trainer, train(): one step = render, loss, backward, Adam, densify
    edge_term        the paper, part 2: λ_edge · L_edge as a plug-in (EdgeTerm, loss_terms)
    appearance       --appearance affine: a colour transform per training photo (exposure)
    losses           L1, D-SSIM (and its tensor definition), PSNR
    fused_ssim       D-SSIM as a fused C++ kernel for CPU training
    fused_edge_loss  the edge loss as a fused C++ kernel for CPU training
    view_data        training images and maps held as stored (uint8 / uint16 / bool)
    schedules        learning-rate decay, SH degree schedule
    checkpoint       checkpoint files of a run folder
    cli_train        the `sharpsplat train` verb
"""
