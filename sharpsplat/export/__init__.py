"""Exporters of trained Gaussian models: .splat (web viewers), .spz (Niantic's compressed
format), .las (GIS point clouds of the centres) and the standard 3DGS .ply.

Every writer takes the dict read_gaussian_ply returns (means [N, 3], sh_dc [N, 1, 3],
sh_rest [N, K, 3], opacity_logits [N], log_scales [N, 3], quats [N, 4] w x y z) and writes
atomically; the readers give the same dict back.
"""

from __future__ import annotations

from sharpsplat.export.dispatch import FORMATS, export_model, find_run_ply
from sharpsplat.export.las import write_las
from sharpsplat.export.splat import read_splat, write_splat
from sharpsplat.export.spz import read_spz, write_spz

__all__ = [
    "FORMATS",
    "export_model",
    "find_run_ply",
    "read_splat",
    "read_spz",
    "write_las",
    "write_splat",
    "write_spz",
]
