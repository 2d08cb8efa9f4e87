"""The Gaussian model: parameters as a dict of tensors, their activations, init, PLY I/O.

Parameters (rows = Gaussians, N of them), stored in optimizer-friendly raw form:

============== ============ ==========================================================
name           shape        meaning
============== ============ ==========================================================
means          [N, 3]       centres, world units
log_scales     [N, 3]       log of the standard deviations along the local axes
quats          [N, 4]       rotation quaternion w x y z, unnormalised
opacity_logits [N]          logit of the opacity
sh_dc          [N, 1, 3]    degree-0 SH colour coefficient per RGB channel
sh_rest        [N, K, 3]    higher SH coefficients, K = (sh_degree + 1)^2 - 1
============== ============ ==========================================================

One Adam optimizer per parameter (as gsplat), so densification ops (gaussians/ops.py) can add
or remove rows of one tensor and its Adam moments together.
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np
import torch
from scipy.spatial import cKDTree

from sharpsplat.config import PRIMITIVES
from sharpsplat.gaussians.ply import ply_primitive, read_gaussian_ply, write_gaussian_ply
from sharpsplat.gaussians.sh import num_sh_bases, rgb_to_sh_dc
from sharpsplat.render.types import SplitSH

PARAM_NAMES = ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest")
# A surfel's third log-scale: flat along its normal, so splits sample offsets in its plane and
# a 3DGS viewer shows the PLY as thin disks.
FLAT_LOG_SCALE = -20.0


class GaussianModel:
    """A set of 3D Gaussians with SH colours.

    Attributes:
        params: name -> ``torch.nn.Parameter`` (see the module docstring for shapes).
        optimizers: name -> Adam, after :meth:`create_optimizers`; empty before.
        sh_degree: maximum SH degree the coefficients are stored for (0..3).
        primitive: "3dgs" (Gaussians) or "2dgs" (surfels, render/surfel.py: the first two
            scales span the disk, the third is held at FLAT_LOG_SCALE and unused).
    """

    def __init__(
        self, params: dict[str, torch.Tensor], sh_degree: int, primitive: str = "3dgs"
    ) -> None:
        if primitive not in PRIMITIVES:
            raise ValueError(f"primitive must be one of {', '.join(PRIMITIVES)}, got {primitive!r}")
        self.primitive = primitive
        missing = [k for k in PARAM_NAMES if k not in params]
        if missing:
            raise ValueError(f"GaussianModel needs parameters {missing}")
        n = params["means"].shape[0]
        expected = {
            "means": (n, 3),
            "log_scales": (n, 3),
            "quats": (n, 4),
            "opacity_logits": (n,),
            "sh_dc": (n, 1, 3),
            "sh_rest": (n, num_sh_bases(sh_degree) - 1, 3),
        }
        for k, shape in expected.items():
            if tuple(params[k].shape) != shape:
                raise ValueError(f"parameter {k} has shape {list(params[k].shape)}, want {shape}")
        self.sh_degree = sh_degree
        self.params: dict[str, torch.nn.Parameter] = {
            k: torch.nn.Parameter(params[k].detach().to(torch.float32).contiguous())
            for k in PARAM_NAMES
        }
        self.optimizers: dict[str, torch.optim.Optimizer] = {}

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_points(
        cls,
        points: np.ndarray | torch.Tensor,
        colors: np.ndarray | torch.Tensor,
        *,
        sh_degree: int = 3,
        opacity: float = 0.1,
    ) -> GaussianModel:
        """One isotropic Gaussian per point (Inria init).

        Args:
            points: [P, 3] world positions (P >= 1). colors: [P, 3] RGB in [0, 1].
            sh_degree: SH degree to store coefficients for. opacity: initial opacity.
        Scales are sqrt(mean squared distance to the 3 nearest other points) (Inria's
        ``distCUDA2``), via a scipy cKDTree; rotations identity; higher SH zero.
        """

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        cols = np.asarray(colors, dtype=np.float32).reshape(-1, 3)
        if len(pts) == 0:
            raise ValueError("from_points needs at least one point")
        if len(cols) != len(pts):
            raise ValueError(f"{len(pts)} points but {len(cols)} colours")
        if len(pts) > 1:
            k = min(4, len(pts))  # the point itself + up to 3 neighbours
            dist, _ = cKDTree(pts).query(pts, k=k)
            dist2 = (dist[:, 1:] ** 2).mean(axis=1)
        else:
            dist2 = np.ones(1)
        # Coincident points would give log(0); Inria clamps the squared distance at 1e-7.
        log_scales = 0.5 * np.log(np.maximum(dist2, 1e-7))
        n = len(pts)
        params = {
            "means": torch.from_numpy(pts.astype(np.float32)),
            "log_scales": torch.from_numpy(np.repeat(log_scales[:, None], 3, 1).astype(np.float32)),
            "quats": torch.tensor([1.0, 0.0, 0.0, 0.0]).repeat(n, 1),
            "opacity_logits": torch.full((n,), math.log(opacity / (1.0 - opacity))),
            "sh_dc": rgb_to_sh_dc(torch.from_numpy(np.clip(cols, 0.0, 1.0)))[:, None, :],
            "sh_rest": torch.zeros(n, num_sh_bases(sh_degree) - 1, 3),
        }
        return cls(params, sh_degree)

    @classmethod
    def from_scene(
        cls,
        scene,  # sharpsplat.scene.types.Scene (not imported: keeps this module light)
        *,
        sh_degree: int = 3,
        opacity: float = 0.1,
        random_points: int = 20000,
        seed: int = 0,
        far_points: int = 0,
        far_radius: float = 3.0,
    ) -> GaussianModel:
        """Init from ``scene.points``; with no points, random points in the view frusta + warning.

        Random init draws, for each point, a training view, a pixel and a depth uniform in
        [0.05, 2] * scene.extent along that pixel's ray, with a random colour: every point is
        seen by at least one camera, unlike Inria's fixed cube.

        ``far_points`` > 0 adds that many points on a shell around the cameras, coloured from
        the photos and facing their cameras (gaussians/far_field.py): a backdrop for what lies
        beyond the SfM points. Its radius is ``far_radius`` x the scene's size
        (`far_field.scene_radius`: the camera extent, or the SfM points' spread if larger).
        """
        if len(scene.points) > 0:
            pts, cols = np.asarray(scene.points), np.asarray(scene.colors)
        else:
            pts, cols = cls._random_points(scene, random_points, seed)
        if far_points <= 0:
            return cls.from_points(pts, cols, sh_degree=sh_degree, opacity=opacity)
        from sharpsplat.gaussians.far_field import quats_facing, scene_radius, shell_points

        radius = far_radius * scene_radius(scene.train, pts, scene.extent)
        far, far_cols, normals = shell_points(scene.train, far_points, radius, seed=seed)
        model = cls.from_points(
            np.concatenate([pts, far]), np.concatenate([cols, far_cols]),
            sh_degree=sh_degree, opacity=opacity,
        )  # fmt: skip
        with torch.no_grad():
            model.params["quats"][len(pts) :] = torch.from_numpy(
                quats_facing(normals).astype(np.float32)
            )
        return model

    @staticmethod
    def _random_points(scene, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """``n`` random points in the training views' frusta and random colours (a scene without
        3D points), with a warning; see `from_scene`."""
        if not scene.train:
            raise ValueError(f"{scene.root}: no training views to initialise from")
        warnings.warn(
            f"{scene.root}: the scene has no 3D points; starting from {n} random "
            "Gaussians inside the camera frusta (expect slower convergence)",
            stacklevel=3,
        )
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, len(scene.train), n)
        pts = np.empty((n, 3))
        for i, view in enumerate(scene.train):
            sel = np.nonzero(idx == i)[0]
            if len(sel) == 0:
                continue
            uv1 = np.stack(
                [
                    rng.uniform(0, view.width, len(sel)),
                    rng.uniform(0, view.height, len(sel)),
                    np.ones(len(sel)),
                ],
                axis=1,
            )
            rays = uv1 @ np.linalg.inv(view.K).T  # camera frame, z = 1
            depth = rng.uniform(0.05, 2.0, len(sel)) * scene.extent
            cam = rays * depth[:, None]
            R, t = view.viewmat[:3, :3], view.viewmat[:3, 3]
            pts[sel] = (cam - t) @ R  # R^T (x - t), row-wise
        cols = rng.uniform(0, 1, (n, 3))
        return pts, cols

    @classmethod
    def from_ply(cls, path: str | os.PathLike, *, sh_degree: int | None = None) -> GaussianModel:
        """Load a 3DGS PLY (ours or another tool's).

        ``sh_degree``: store coefficients up to this degree; extra ones in the file are dropped,
        missing ones are zero. Default: the file's degree.
        """
        d = read_gaussian_ply(path)
        file_degree = math.isqrt(d["sh_rest"].shape[1] + 1) - 1
        degree = file_degree if sh_degree is None else sh_degree
        k = num_sh_bases(degree) - 1
        rest = d["sh_rest"][:, :k]
        if rest.shape[1] < k:
            pad = np.zeros((rest.shape[0], k - rest.shape[1], 3), np.float32)
            rest = np.concatenate([rest, pad], axis=1)
        params = {name: torch.from_numpy(np.ascontiguousarray(d[name])) for name in PARAM_NAMES}
        params["sh_rest"] = torch.from_numpy(np.ascontiguousarray(rest))
        return cls(params, degree, primitive=ply_primitive(path))

    def save_ply(self, path: str | os.PathLike) -> None:
        """Write the standard 3DGS PLY (atomic; see gaussians/ply.py for the layout)."""
        p = {k: v.detach().cpu().numpy() for k, v in self.params.items()}
        write_gaussian_ply(
            path,
            means=p["means"],
            sh_dc=p["sh_dc"],
            sh_rest=p["sh_rest"],
            opacity_logits=p["opacity_logits"],
            log_scales=p["log_scales"],
            quats=p["quats"],
            primitive=self.primitive,
        )

    # ----------------------------------------------------------------- activations
    @property
    def num_gaussians(self) -> int:
        return int(self.params["means"].shape[0])

    @property
    def device(self) -> torch.device:
        return self.params["means"].device

    @property
    def means(self) -> torch.Tensor:
        """[N, 3] world positions."""
        return self.params["means"]

    @property
    def scales(self) -> torch.Tensor:
        """[N, 3] standard deviations, world units (exp of the log-scales)."""
        return torch.exp(self.params["log_scales"])

    @property
    def quats(self) -> torch.Tensor:
        """[N, 4] unit quaternions w x y z."""
        return torch.nn.functional.normalize(self.params["quats"], dim=-1)

    @property
    def opacities(self) -> torch.Tensor:
        """[N] opacities in (0, 1)."""
        return torch.sigmoid(self.params["opacity_logits"])

    def sh(self, degree: int | None = None) -> torch.Tensor:
        """[N, (degree + 1)^2, 3] SH coefficients up to ``degree`` (default: all stored)."""
        degree = self.sh_degree if degree is None else degree
        if degree > self.sh_degree:
            raise ValueError(f"SH degree {degree} asked of a degree-{self.sh_degree} model")
        k = num_sh_bases(degree) - 1
        if k == 0:
            return self.params["sh_dc"]
        return torch.cat([self.params["sh_dc"], self.params["sh_rest"][:, :k]], dim=1)

    def sh_split(self, degree: int | None = None) -> torch.Tensor | SplitSH:
        """:meth:`sh` as `rasterize` takes it without a copy: the DC tensor alone at degree 0
        (the higher coefficients then get no gradient, as with :meth:`sh`), else both stored
        tensors (`SplitSH`; the higher bases beyond ``degree`` get zero gradients, as through
        :meth:`sh`'s slice)."""
        degree = self.sh_degree if degree is None else degree
        if degree > self.sh_degree:
            raise ValueError(f"SH degree {degree} asked of a degree-{self.sh_degree} model")
        if degree == 0:
            return self.params["sh_dc"]
        return SplitSH(self.params["sh_dc"], self.params["sh_rest"])

    # ----------------------------------------------------------------- optimisation
    def create_optimizers(self, optim, extent: float) -> None:
        """One Adam per parameter with the learning rates of ``optim`` (config.OptimConfig).

        The means' learning rate is scaled by the scene ``extent`` (Inria's spatial_lr_scale);
        :meth:`set_means_lr` moves it along the schedule.
        """
        lrs = {
            "means": optim.means_lr_init * extent,
            "log_scales": optim.scaling_lr,
            "quats": optim.rotation_lr,
            "opacity_logits": optim.opacity_lr,
            "sh_dc": optim.sh_dc_lr,
            "sh_rest": optim.sh_rest_lr,
        }
        self.optimizers = {k: _adam(self.params[k], lr, optim.adam_eps) for k, lr in lrs.items()}

    def set_means_lr(self, lr: float) -> None:
        for group in self.optimizers["means"].param_groups:
            group["lr"] = lr

    def optimizer_step(self) -> None:
        """Adam step on every parameter, then clear the gradients."""
        for opt in self.optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)

    # ----------------------------------------------------------------- state
    def make_surfels(self) -> GaussianModel:
        """Turn the model into 2DGS surfels (in place): the third scale flat (FLAT_LOG_SCALE),
        the disk spanned by the first two. Call before :meth:`create_optimizers`."""
        if self.optimizers:
            raise RuntimeError("make the model surfels before creating its optimizers")
        with torch.no_grad():
            self.params["log_scales"][:, 2] = FLAT_LOG_SCALE
        self.primitive = "2dgs"
        return self

    def to(self, device: str | torch.device) -> GaussianModel:
        """Move the parameters (call before :meth:`create_optimizers`)."""
        if self.optimizers:
            raise RuntimeError("move the model before creating its optimizers")
        self.params = {k: torch.nn.Parameter(v.detach().to(device)) for k, v in self.params.items()}
        return self

    def state_dict(self) -> dict:
        """Parameters and optimizer states (for checkpoints)."""
        return {
            "sh_degree": self.sh_degree,
            "primitive": self.primitive,
            "params": {k: v.detach().clone() for k, v in self.params.items()},
            "optimizers": {k: opt.state_dict() for k, opt in self.optimizers.items()},
        }

    def load_state_dict(self, state: dict, optim=None, extent: float = 1.0) -> None:
        """Restore :meth:`state_dict` output; recreates the optimizers when ``optim`` is given."""
        device = self.device
        self.sh_degree = int(state["sh_degree"])
        self.primitive = str(state.get("primitive", "3dgs"))  # checkpoints before 2DGS
        self.params = {k: torch.nn.Parameter(state["params"][k].to(device)) for k in PARAM_NAMES}
        self.optimizers = {}
        if optim is not None:
            self.create_optimizers(optim, extent)
            for k, opt in self.optimizers.items():
                opt.load_state_dict(state["optimizers"][k])

    def check_finite(self) -> str | None:
        """Name of the first parameter holding NaN/Inf, or None when all are finite."""
        for k, v in self.params.items():
            if not bool(torch.isfinite(v).all()):
                return k
        return None


def _adam(param: torch.nn.Parameter, lr: float, eps: float) -> torch.optim.Adam:
    """Adam with the fused kernel where this torch build has one for the device (several
    times faster on the CPU than the per-tensor loop), else the default implementation."""
    try:
        return torch.optim.Adam([param], lr=lr, eps=eps, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam([param], lr=lr, eps=eps)
