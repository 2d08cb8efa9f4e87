"""Row operations that grow or shrink the model, written once.

Each op changes every parameter tensor *and* its Adam state together, so densification never
leaves an optimizer pointing at a stale tensor or a moment of the wrong length. New rows start
with zero Adam moments (as in Inria 3DGS and gsplat); the step counter is kept.

``params`` is a dict name -> ``torch.nn.Parameter`` with rows = Gaussians; ``optimizers`` a dict
name -> ``torch.optim.Optimizer`` holding exactly that one parameter (missing = no optimizer).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix

Params = dict[str, torch.nn.Parameter]
Optimizers = dict[str, torch.optim.Optimizer]


@torch.no_grad()
def update_params_and_optimizers(
    params: Params,
    optimizers: Optimizers,
    param_fn: Callable[[str, torch.Tensor], torch.Tensor],
    state_fn: Callable[[str, str, torch.Tensor], torch.Tensor],
    names: list[str] | None = None,
) -> None:
    """Replace ``params[name]`` by ``param_fn(name, p)`` and each Adam moment ``v`` of it by
    ``state_fn(name, key, v)``, for every name (default: all). Scalar state (``step``) is kept.
    """
    for name in names if names is not None else list(params):
        old = params[name]
        new = torch.nn.Parameter(param_fn(name, old.detach()), requires_grad=old.requires_grad)
        opt = optimizers.get(name)
        if opt is not None:
            for group in opt.param_groups:
                for i, p in enumerate(group["params"]):
                    if p is not old:
                        continue
                    state = opt.state.pop(old, {})
                    for key, v in state.items():
                        if isinstance(v, torch.Tensor) and v.dim() > 0 and key != "step":
                            state[key] = state_fn(name, key, v)
                    group["params"][i] = new
                    opt.state[new] = state
        params[name] = new


def _zeros_rows(v: torch.Tensor, n: int) -> torch.Tensor:
    return torch.zeros((n, *v.shape[1:]), dtype=v.dtype, device=v.device)


def duplicate(params: Params, optimizers: Optimizers, mask: torch.Tensor) -> None:
    """Clone the rows selected by ``mask`` ([N] bool); copies are appended at the end."""
    sel = mask.nonzero(as_tuple=True)[0]
    update_params_and_optimizers(
        params,
        optimizers,
        lambda _, p: torch.cat([p, p[sel]]),
        lambda _n, _k, v: torch.cat([v, _zeros_rows(v, len(sel))]),
    )


def split(
    params: Params,
    optimizers: Optimizers,
    mask: torch.Tensor,
    *,
    samples: int = 2,
    generator: torch.Generator | None = None,
) -> None:
    """Replace each selected Gaussian by ``samples`` smaller ones (Inria's split).

    The new means are drawn from the parent Gaussian itself (N(0, S) rotated by R, around the
    mean); their scales are the parent's divided by 0.8 * samples (1.6 for 2). New rows are
    appended; the parents are removed. Noise comes from ``generator`` (CPU) so runs replay.
    """
    sel = mask.nonzero(as_tuple=True)[0]
    rest = (~mask).nonzero(as_tuple=True)[0]
    m = len(sel)
    with torch.no_grad():
        scales = torch.exp(params["log_scales"][sel])  # [M, 3]
        rot = quaternion_to_rotation_matrix(
            torch.nn.functional.normalize(params["quats"][sel], dim=-1)
        )  # [M, 3, 3]
        noise = torch.randn((samples, m, 3), generator=generator).to(scales.device)
        offsets = torch.einsum("mij,smj->smi", rot, noise * scales)  # [S, M, 3]
        new_means = (params["means"][sel] + offsets).reshape(-1, 3)
        new_log_scales = torch.log(scales / (0.8 * samples)).repeat(samples, 1)

    def param_fn(name: str, p: torch.Tensor) -> torch.Tensor:
        if name == "means":
            new = new_means
        elif name == "log_scales":
            new = new_log_scales
        else:
            new = p[sel].repeat(samples, *[1] * (p.dim() - 1))
        return torch.cat([p[rest], new])

    update_params_and_optimizers(
        params,
        optimizers,
        param_fn,
        lambda _n, _k, v: torch.cat([v[rest], _zeros_rows(v, samples * m)]),
    )


def remove(params: Params, optimizers: Optimizers, mask: torch.Tensor) -> None:
    """Delete the rows selected by ``mask`` ([N] bool)."""
    keep = (~mask).nonzero(as_tuple=True)[0]
    update_params_and_optimizers(
        params, optimizers, lambda _, p: p[keep], lambda _n, _k, v: v[keep]
    )


def reset_opacity(params: Params, optimizers: Optimizers, value: float) -> None:
    """Clamp every opacity to at most ``value`` and zero the opacity's Adam moments."""
    max_logit = float(torch.logit(torch.tensor(value)))
    update_params_and_optimizers(
        params,
        optimizers,
        lambda _, p: p.clamp_max(max_logit),
        lambda _n, _k, v: torch.zeros_like(v),
        names=["opacity_logits"],
    )


def _check_rows(name: str, rows: torch.Tensor, n: int) -> None:
    if rows.dtype != torch.long or rows.dim() != 1:
        raise ValueError(f"{name} must be a 1-D long tensor of row indices")
    if len(rows) and (int(rows.min()) < 0 or int(rows.max()) >= n):
        raise ValueError(f"{name} holds a row outside [0, {n})")


def relocate(
    params: Params,
    optimizers: Optimizers,
    dst: torch.Tensor,
    src: torch.Tensor,
    updates: dict[str, torch.Tensor],
) -> None:
    """Move the Gaussians of rows ``dst`` onto those of rows ``src`` (MCMC relocation).

    First ``params[name][src] = updates[name]`` for each name in ``updates`` (the sources'
    new raw values, e.g. opacity logits and log-scales after the split), then every row
    ``dst[i]`` becomes a copy of row ``src[i]``. Both ends are new Gaussians, so their Adam
    moments are zeroed; every other row keeps its own. The count does not change.

    Args:
        dst: [M] long, distinct rows to overwrite. src: [M] long rows to copy; may repeat
            (one Gaussian split into several) but must not meet ``dst``.
        updates: name -> [M, ...] raw values for the ``src`` rows; repeated sources must get
            equal values (the scatter keeps an arbitrary one of them).
    """
    n = int(params["means"].shape[0])
    _check_rows("dst", dst, n)
    _check_rows("src", src, n)
    if len(dst) != len(src):
        raise ValueError(f"{len(dst)} destinations but {len(src)} sources")
    if len(dst) == 0:
        return
    if len(torch.unique(dst)) != len(dst) or bool(torch.isin(dst, src).any()):
        raise ValueError("dst rows must be distinct and disjoint from src rows")
    touched = torch.cat([src, dst])

    def param_fn(name: str, p: torch.Tensor) -> torch.Tensor:
        q = p.clone()
        if name in updates:
            q[src] = updates[name].to(q)
        q[dst] = q[src]
        return q

    def state_fn(_n: str, _k: str, v: torch.Tensor) -> torch.Tensor:
        w = v.clone()
        w[touched] = 0
        return w

    update_params_and_optimizers(params, optimizers, param_fn, state_fn)


def append_copies(
    params: Params,
    optimizers: Optimizers,
    src: torch.Tensor,
    updates: dict[str, torch.Tensor],
) -> None:
    """Append one copy of each row in ``src`` (MCMC growth).

    As :func:`relocate`, but the copies are new rows at the end instead of overwriting others:
    ``params[name][src] = updates[name]``, then the rows ``src`` are appended. The sources'
    and the copies' Adam moments are zero; the other rows keep theirs.

    Args:
        src: [M] long rows to copy; may repeat. updates: name -> [M, ...] raw values for them.
    """
    n = int(params["means"].shape[0])
    _check_rows("src", src, n)
    if len(src) == 0:
        return

    def param_fn(name: str, p: torch.Tensor) -> torch.Tensor:
        q = p.clone()
        if name in updates:
            q[src] = updates[name].to(q)
        return torch.cat([q, q[src]])

    def state_fn(_n: str, _k: str, v: torch.Tensor) -> torch.Tensor:
        w = v.clone()
        w[src] = 0
        return torch.cat([w, _zeros_rows(w, len(src))])

    update_params_and_optimizers(params, optimizers, param_fn, state_fn)


def set_rows(
    params: Params,
    optimizers: Optimizers,
    mask: torch.Tensor,
    updates: dict[str, torch.Tensor],
) -> None:
    """Overwrite the raw values of the rows selected by ``mask`` ([N] bool), keeping every
    Adam moment: ``params[name][mask] = updates[name]`` for each name in ``updates``.

    Used before :func:`duplicate` / :func:`split` to give the copies new values (e.g. the
    corrected opacity of a clone), so those two stay the only code that adds rows.

    Args:
        updates: name -> [M, ...] new raw values, M = mask.sum(), in row order.
    """
    sel = mask.nonzero(as_tuple=True)[0]
    for name, v in updates.items():
        if v.shape[0] != len(sel):
            raise ValueError(f"{name}: {v.shape[0]} values for {len(sel)} selected rows")

    def param_fn(name: str, p: torch.Tensor) -> torch.Tensor:
        q = p.clone()
        q[sel] = updates[name].to(q)
        return q

    update_params_and_optimizers(
        params, optimizers, param_fn, lambda _n, _k, v: v, names=list(updates)
    )
