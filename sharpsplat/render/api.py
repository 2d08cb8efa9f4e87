"""The one public entry point, `rasterize()`, its output type, and input validation.

Every backend (``cpu``, ``cuda``, ``reference``) receives inputs that have been checked here,
once, so a backend never sees a wrong shape, a NaN or a non-positive image size.
Conventions are documented in docs/rendering.md.
"""

from __future__ import annotations

import functools
import sys

import torch

from sharpsplat import extensions
from sharpsplat.render import cpu, reference
from sharpsplat.render.types import RenderOutput, SplitSH, num_sh_bases

BACKENDS = ("auto", "cpu", "reference", "cuda")
# The cap on each Gaussian's alpha (Inria's 0.99): rasterize's default, render_view's, and
# TrainConfig.alpha_max's (sharpsplat/config.py keeps the same number without importing torch).
ALPHA_MAX = 0.99


@functools.cache
def _gsplat_importable() -> bool:
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


# Where the probe's tiny render runs (a test points it at the CPU, with a stand-in gsplat).
_PROBE_DEVICE = "cuda"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _probe_gsplat() -> None:
    """A tiny render and its backward through the cuda backend: gsplat compiles its kernels on
    first use (minutes, and it fails without nvcc or for an unsupported GPU), so importing it
    proves little. Raises whatever that first use raises."""
    from sharpsplat.render.cuda import rasterize_cuda  # imports gsplat

    dev = torch.device(_PROBE_DEVICE)
    means = torch.tensor([[0.0, 0.0, 2.0], [0.1, 0.0, 3.0]], device=dev, requires_grad=True)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2, device=dev)
    K = torch.tensor([[16.0, 0.0, 8.0], [0.0, 16.0, 8.0], [0.0, 0.0, 1.0]], device=dev)
    out = rasterize_cuda(
        means, quats, torch.full((2, 3), 0.2, device=dev), torch.full((2,), 0.5, device=dev),
        torch.full((2, 3), 0.5, device=dev), torch.eye(4, device=dev), K, 16, 16,
        sh_degree=None, background=torch.zeros(3, device=dev), alpha_max=0.999,
        near_plane=0.01, far_plane=1e10, eps2d=0.3,
    )  # fmt: skip
    out.image.sum().backward()
    if means.grad is None or not bool(torch.isfinite(means.grad).all()):
        raise RuntimeError("the probe render gave no finite gradient")


@functools.cache
def cuda_status() -> tuple[bool, str]:
    """(whether the ``cuda`` backend works on this machine, why not), probed once per process.

    It works when a CUDA GPU is visible, gsplat imports, and a tiny render with its backward
    runs (so a gsplat whose kernels cannot be compiled here is not picked by ``auto``). When a
    GPU is visible but the backend cannot be used, one line on stderr says why, since the
    ``auto`` choices then fall back to the CPU.
    """
    if not torch.cuda.is_available():
        return False, "no CUDA GPU is visible"
    if not _gsplat_importable():
        why = "gsplat is not installed (pip install .[cuda])"
    else:
        try:
            _probe_gsplat()
        except Exception as exc:
            why = f"gsplat's CUDA kernels do not run here ({_first_line(exc)})"
        else:
            return True, ""
    print(
        f"sharpsplat: warning: a CUDA GPU is visible but the cuda backend cannot be used: {why}; "
        "--backend auto uses the cpu backend",
        file=sys.stderr,
    )
    return False, why


def require_cuda() -> None:
    """Raise a one-line RuntimeError when the ``cuda`` backend cannot run here."""
    ok, why = cuda_status()
    if not ok:
        raise RuntimeError(f"the cuda backend cannot be used: {why}; use --backend cpu")


def available_backends() -> list[str]:
    """Backends usable on this machine, best first (``auto`` picks the first).

    ``cpu`` is listed when a C++ compiler is found (the extension itself is compiled on first
    use); ``cuda`` when a CUDA GPU is visible, gsplat imports and a tiny render through it runs
    (:func:`cuda_status`, probed once); ``reference`` always.
    """
    out: list[str] = []
    if cuda_status()[0]:
        out.append("cuda")
    if extensions.find_compiler() is not None:
        out.append("cpu")
    out.append("reference")
    return out


def resolve_backend(backend: str, device: torch.device | None) -> str:
    """The backend ``backend`` ("auto" or a name) means for tensors on ``device``: "auto" is
    cuda on a CUDA device (one line when gsplat cannot be used), cpu elsewhere; a named one is
    checked against the device."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if device is None:  # not a tensor: validation reports it
        return "reference" if backend == "auto" else backend
    if backend != "auto":
        if backend == "cpu" and device.type != "cpu":
            raise ValueError(f"backend 'cpu' needs CPU tensors, got tensors on {device}")
        if backend == "cuda" and device.type != "cuda":
            raise ValueError(f"backend 'cuda' needs CUDA tensors, got tensors on {device}")
        return backend
    if device.type == "cuda":
        ok, why = cuda_status()
        if not ok:
            raise RuntimeError(
                f"tensors are on a CUDA device but the cuda backend cannot be used ({why}); "
                "install the CUDA extra (pip install .[cuda]) or move the tensors to the CPU"
            )
        return "cuda"
    return "cpu"


def _check_tensor(name: str, x: object, shape: tuple[int | None, ...], dtype: torch.dtype) -> None:
    """Shape/dtype check; ``None`` in ``shape`` matches any size."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
    if x.dim() != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, x.shape, strict=False)
    ):
        raise ValueError(f"{name} must have shape {want}, got {list(x.shape)}")
    if x.dtype != dtype:
        raise ValueError(f"{name} must be {dtype}, got {x.dtype}")


_VALUE_NAMES = ("means", "quats", "scales", "opacities", "colors", "viewmat", "K", "background")
_BAD_SCALE, _BAD_OPACITY, _ZERO_QUAT, _BAD_FOCAL = 1 << 8, 1 << 9, 1 << 10, 1 << 11


def _value_flags(tensors: list[torch.Tensor], fast: bool) -> int:
    """Bit i: tensors[i] holds NaN/inf; plus the _BAD_* bits (``_BAD_FOCAL`` only when not
    ``fast``). ``fast``: one C++ pass over float32 CPU tensors instead of ~15 torch reductions
    (each a thread-pool round trip). Otherwise every check is reduced on the tensors' device
    into one integer and copied to the host once: a single synchronisation per render on CUDA
    (one per check would stall the GPU a dozen times a step)."""
    if fast:
        return int(cpu.load_extension().check_values(tensors))
    ts = [t.detach() for t in tensors]
    quats, scales, opacities, K = ts[1], ts[2], ts[3], ts[6]
    checks = [~torch.isfinite(t).all() for t in ts]
    checks += [
        (scales < 0).any(),
        ((opacities < 0) | (opacities > 1)).any(),
        (quats.norm(dim=-1) == 0).any(),
        (K[0, 0] <= 0) | (K[1, 1] <= 0),
    ]
    bits = torch.stack(checks).to(torch.int64)
    shifts = torch.arange(len(checks), device=bits.device)
    return int((bits << shifts).sum().item())  # the one device-to-host copy


def validate_inputs(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor | SplitSH,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    sh_degree: int | None,
    background: torch.Tensor | None,
    alpha_max: float,
    near_plane: float,
    far_plane: float,
    eps2d: float,
    dtype: torch.dtype,
    fast: bool = False,
) -> None:
    """Raise ValueError with a one-line message naming the offending input.

    ``fast`` (float32 contiguous CPU tensors only) checks the values in one C++ pass."""
    if not isinstance(means, torch.Tensor):
        raise ValueError(f"means must be a torch.Tensor, got {type(means).__name__}")
    n = means.shape[0] if means.dim() == 2 else None
    _check_tensor("means", means, (None, 3), dtype)
    _check_tensor("quats", quats, (n, 4), dtype)
    _check_tensor("scales", scales, (n, 3), dtype)
    _check_tensor("opacities", opacities, (n,), dtype)
    rest = None  # the higher SH coefficients of split colours (SplitSH)
    if isinstance(colors, SplitSH):
        if sh_degree is None:
            raise ValueError("colors given as SplitSH (SH coefficients) need an sh_degree")
        colors, rest = colors.dc, colors.rest
        _check_tensor("colors.dc", colors, (n, 1, 3), dtype)
        _check_tensor("colors.rest", rest, (n, None, 3), dtype)
    if sh_degree is None:
        _check_tensor("colors", colors, (n, 3), dtype)
    else:
        if not isinstance(sh_degree, int) or not 0 <= sh_degree <= 3:
            raise ValueError(f"sh_degree must be None or an int in 0..3, got {sh_degree!r}")
        _check_tensor("colors", colors, (n, None, 3), dtype)
        k = colors.shape[1] + (0 if rest is None else rest.shape[1])
        if k < num_sh_bases(sh_degree):
            raise ValueError(
                f"colors holds {k} SH coefficients per channel; "
                f"sh_degree={sh_degree} needs at least {num_sh_bases(sh_degree)}"
            )
    _check_tensor("viewmat", viewmat, (4, 4), dtype)
    _check_tensor("K", K, (3, 3), dtype)
    if background is not None:
        _check_tensor("background", background, (3,), dtype)
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    tensors = [means, quats, scales, opacities, colors, viewmat, K]
    if background is not None:
        tensors.append(background)
    if rest is not None:
        tensors.append(rest)
    devices = {t.device for t in tensors}
    if len(devices) > 1:
        raise ValueError(f"all tensors must be on one device, got {sorted(map(str, devices))}")
    vals = [means, quats, scales, opacities, colors, viewmat, K]
    vals.append(background if background is not None else K)
    if rest is not None:  # its NaN is reported as the colours' (bit 4)
        if fast:
            vals.append(rest)
        else:
            vals[4] = torch.cat([colors.detach().flatten(), rest.detach().flatten()])
    flags = _value_flags(vals, fast)
    for i, name in enumerate(_VALUE_NAMES):
        if flags & (1 << i):
            raise ValueError(f"{name} contains NaN or infinite values")
    if flags & _BAD_SCALE:
        raise ValueError(
            "scales must be linear and >= 0; got negative values (pass exp(log_scales))"
        )
    if flags & _BAD_OPACITY:
        raise ValueError("opacities must lie in [0, 1]; got values outside (pass sigmoid(logits))")
    if flags & _ZERO_QUAT:
        raise ValueError("quats contains a zero quaternion (it has no rotation)")
    if flags & _BAD_FOCAL or (fast and not (float(K[0, 0]) > 0 and float(K[1, 1]) > 0)):
        fx, fy = float(K[0, 0]), float(K[1, 1])  # the error path only: syncs do not matter
        raise ValueError(f"K must have positive focal lengths, got fx={fx}, fy={fy}")
    if not 0.0 < alpha_max < 1.0:
        raise ValueError(f"alpha_max must lie in (0, 1), got {alpha_max}")
    if not 0.0 < near_plane < far_plane:
        raise ValueError(f"need 0 < near_plane < far_plane, got {near_plane}, {far_plane}")
    if eps2d < 0:
        raise ValueError(f"eps2d must be >= 0, got {eps2d}")


def rasterize(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor | SplitSH,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    *,
    sh_degree: int | None = None,
    background: torch.Tensor | None = None,
    alpha_max: float = ALPHA_MAX,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    antialiased: bool = False,
    absgrad: bool = False,
    backend: str = "auto",
) -> RenderOutput:
    """Render N 3D Gaussians from one camera, differentiably (standard 3DGS semantics).

    Args:
        means: [N, 3] world positions.
        quats: [N, 4] rotations (w, x, y, z); need not be normalised (never zero).
        scales: [N, 3] linear standard deviations along the rotated axes, >= 0.
        opacities: [N] in [0, 1].
        colors: [N, 3] RGB used as is when ``sh_degree`` is None, else SH coefficients
            [N, K, 3] with K >= (sh_degree + 1)^2 (extra coefficients are ignored), or the
            same in two parts as a model stores them (`SplitSH`: no copy on the cpu backend);
            the colour is max(SH(dir) + 0.5, 0) with dir the unit vector from the camera
            centre.
        viewmat: [4, 4] world-to-camera (COLMAP/OpenCV: x right, y down, z forward).
        K: [3, 3] intrinsics in pixels; pixel (i, j) has its centre at (i + 0.5, j + 0.5).
        width, height: image size in pixels (> 0).
        sh_degree: None or 0..3.
        background: [3] colour composited behind the Gaussians; default black.
        alpha_max: cap on each Gaussian's alpha (0.99 Inria; gsplat uses 0.999).
        near_plane, far_plane: camera-space z range kept (z <= near or z >= far is culled).
        eps2d: screen-space dilation added to the 2D covariance diagonal, pixels^2.
        antialiased: the 2D Mip filter (Mip-Splatting; gsplat's ``rasterize_mode=
            "antialiased"``): each opacity is also multiplied by sqrt(det(Sigma_2D) /
            det(Sigma_2D + eps2d I)), so the dilation blurs a Gaussian without adding energy
            (Mip-Splatting uses eps2d=0.1 with it). False: the classic 3DGS dilation.
        absgrad: also compute gsplat's absgrad: after ``backward()``,
            ``out.means2d.absgrad`` [N, 2] holds per Gaussian the sum over pixels of
            |dL/d(means2d)| of each pixel's contribution, per axis, in pixels like
            ``means2d.grad`` (None until a backward; each backward pass through the render
            adds to it, like ``.grad``, torch.autograd.grad included).
        backend: "auto" (cuda when the tensors are on a GPU and gsplat imports, else cpu),
            "cpu" (our C++), "cuda" (gsplat), "reference" (pure PyTorch, slow).

    Returns:
        RenderOutput; gradients flow to means, quats, scales, opacities and colors (not to the
        camera or the background).

    Example:
        >>> out = rasterize(means, quats, scales, opac, rgb, viewmat, K, 64, 48)
        >>> out.image.shape
        torch.Size([48, 64, 3])
    """
    f64 = isinstance(means, torch.Tensor) and means.dtype == torch.float64
    dtype = torch.float64 if backend == "reference" and f64 else torch.float32
    name = resolve_backend(backend, means.device if isinstance(means, torch.Tensor) else None)
    if name == "cpu":  # the C++ reads raw memory: make every tensor contiguous once, here
        means, quats, scales, opacities, viewmat, K = (
            t.contiguous() if isinstance(t, torch.Tensor) else t
            for t in (means, quats, scales, opacities, viewmat, K)
        )
        if isinstance(colors, SplitSH):
            colors = SplitSH(colors.dc.contiguous(), colors.rest.contiguous())
        elif isinstance(colors, torch.Tensor):
            colors = colors.contiguous()
        if isinstance(background, torch.Tensor):
            background = background.contiguous()
    validate_inputs(
        means, quats, scales, opacities, colors, viewmat, K, width, height, sh_degree,
        background, alpha_max, near_plane, far_plane, eps2d, dtype, fast=name == "cpu",
    )  # fmt: skip
    if isinstance(colors, SplitSH) and name != "cpu":
        colors = colors.joined(sh_degree)  # the other backends take one tensor
    if background is None:
        background = torch.zeros(3, dtype=means.dtype, device=means.device)
    args = (means, quats, scales, opacities, colors, viewmat, K, int(width), int(height))
    kwargs = dict(
        sh_degree=sh_degree,
        background=background,
        alpha_max=float(alpha_max),
        near_plane=float(near_plane),
        far_plane=float(far_plane),
        eps2d=float(eps2d),
        antialiased=bool(antialiased),
        absgrad=bool(absgrad),
    )
    if name == "reference":
        return reference.rasterize_reference(*args, **kwargs)
    if name == "cpu":
        return cpu.rasterize_cpu(*args, **kwargs)
    from sharpsplat.render.cuda import rasterize_cuda  # imports gsplat: only when used

    return rasterize_cuda(*args, **kwargs)
