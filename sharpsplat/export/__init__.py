"""Exporters of trained Gaussian models: .splat (web viewers), .spz (Niantic's compressed
format), .las (GIS point clouds of the centres) and the standard 3DGS .ply.

Every writer takes the dict read_gaussian_ply returns (means [N, 3], sh_dc [N, 1, 3],
sh_rest [N, K, 3], opacity_logits [N], log_scales [N, 3], quats [N, 4] w x y z) and writes
atomically; the readers give the same dict back.

Modules (imported directly; this package imports nothing, so `sharpsplat --help` stays light):
    formats     FORMATS: format name -> file extension
    dispatch    export_model, find_run_ply
    splat, spz, las   the writers and readers
    cli_export  the `sharpsplat export` verb
"""
