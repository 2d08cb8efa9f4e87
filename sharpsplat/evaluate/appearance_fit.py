"""The NeRF-in-the-wild protocol for photos with their own exposure (`sharpsplat eval
--fit-appearance`).

A held-out photo of an auto-exposure flight has a brightness and white balance of its own, which
no model can know from the training photos. NeRF-W (Martin-Brualla et al. 2021) therefore fits
the appearance of each test image on its left half and scores only its right half. Our
appearance model is an affine colour transform (train/appearance.py), and its best fit to half a
photo has a closed form: the least-squares ``[A | b]`` with ``photo ≈ A render + b`` over the
left half's pixels. The right half is scored with that transform applied, so the fit never sees
a scored pixel.
"""

from __future__ import annotations

import torch

# Ridge on the matrix, per pixel: colour directions along which the fitted half varies by less
# than ~0.01 (its variance below 1e-4) stay as rendered instead of being fitted to noise. A
# poorly trained render of grey facades has R = G = B nearly everywhere, and a plain least-squares
# fit then returns entries of +-90 that wreck the scored half (seen on a 30-step run).
RIDGE = 1e-4


def fit_affine_colour(
    render: torch.Tensor,
    photo: torch.Tensor,
    mask: torch.Tensor | None = None,
    ridge: float = RIDGE,
) -> torch.Tensor:
    """Least-squares affine colour transform from ``render`` to ``photo``, ridge to identity.

    Args:
        render, photo: [H, W, 3] RGB (any float type).
        mask: optional [H, W] bool, the pixels to fit on (None = all).
        ridge: weight per pixel of |A - I|^2 (see :data:`RIDGE`); the offset is free.
    Returns:
        [3, 4] float32 ``[A | b]`` minimising
        ``mean |A render + b - photo|^2 + ridge |A - I|^2`` over the pixels (float64 normal
        equations; an empty selection gives the identity).

    Example: for ``photo = render @ A.T + b`` and a render of varied colours the result is
    ``[A | b]`` up to the ridge's shrinkage, ``ridge / colour variance`` of the change (1e-3
    relative for colours uniform in [0, 1]).
    """
    if render.shape != photo.shape or render.ndim != 3 or render.shape[-1] != 3:
        raise ValueError(f"want two [H, W, 3] images, got {render.shape}, {photo.shape}")
    x = render.reshape(-1, 3).double().cpu()
    y = photo.reshape(-1, 3).double().cpu()
    if mask is not None:
        keep = mask.reshape(-1).bool().cpu()
        x, y = x[keep], y[keep]
    if len(x) == 0:
        return torch.eye(3, 4)
    design = torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype)], dim=1)  # [P, 4]
    # Solved for the change from identity, so the ridge pulls towards "as rendered".
    gram = design.T @ design / len(x) + torch.diag(x.new_tensor([ridge] * 3 + [0.0]))
    delta = torch.linalg.solve(gram, design.T @ (y - x) / len(x))  # [4, 3]
    return (torch.eye(3, 4, dtype=torch.float64) + delta.T).float()


def apply_colour(image: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    """``A image + b`` per pixel: image [H, W, 3], transform [3, 4] -> [H, W, 3]."""
    t = transform.to(image)
    return image @ t[:, :3].T + t[:, 3]


def fit_left_score_right(
    render: torch.Tensor, photo: torch.Tensor, mask: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """The images to score under the NeRF-W protocol.

    Args:
        render, photo: [H, W, 3] in [0, 1]. mask: optional [H, W] building mask.
    Returns:
        (render's right half with the transform fitted on the left half applied, clamped to
        [0, 1]; the photo's right half; the mask's right half or None; the transform [3, 4]).
        The left half is columns ``[0, W // 2)``, the right half ``[W // 2, W)``.
    """
    w = render.shape[1]
    if w < 2:
        raise ValueError(f"an image {w} px wide has no left and right halves")
    half = w // 2
    transform = fit_affine_colour(render[:, :half], photo[:, :half])
    right = apply_colour(render[:, half:], transform).clamp(0, 1)
    return right, photo[:, half:], None if mask is None else mask[..., half:], transform
