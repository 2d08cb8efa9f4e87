"""This checkout's ``cpu`` rasterizer against another checkout's, in one process, interleaved.

Two versions timed in separate runs drift apart with the machine's load (the same code has
measured 11.8 and 13.9 it/s on a shared machine). Here both extensions are loaded side by
side (the other one compiled from ``--against``'s sources under its own name) and calls
alternate A B B A ..., so both see the same load, caches and model; the medians' ratio is the
number to quote. The other checkout's C++ must keep this checkout's function signatures (the
Python side is this checkout's).

    .venv/bin/python benchmarks/bench_ab.py --against ../old        # random scenes, fwd+bwd
    .venv/bin/python benchmarks/bench_ab.py --against ../old --ply RUN/point_cloud/iteration_2000/point_cloud.ply \\
        --data build/protocol/scenes/fountain-P11 --downscale 2     # a grown model's training step

Random scenes (``--scenes``, N@WxH:RMIN-RMAX, footprints in px as bench_rasterizer's): also
says whether the two give bitwise the same image and gradients. Grown model (``--ply``): the
training step of bench_step.py (refinement off), timed per step, with its render and backward
phases; with ``--kernels``, the rasterizer's forward and backward calls alone in the model's
training views (and whether both give bitwise the same image and gradients). ``--sh N``: the SH
colours' backward alone on N random Gaussians; ``--surfels``: the random scenes as 2DGS
surfels through the surfel extension. ``--clock cpu``
times this process's CPU time instead of wall time: on a machine shared with other jobs it
moves less with their load.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

DEFAULT_SCENES = "100000@320x240:1-4,100000@320x240:1-20"


def load_against(checkout: Path, source: str = "rasterizer"):
    """The other checkout's rasterizer (or ``source="surfel"``: 2DGS surfel) extension, built
    from its sources with our flags under a name of its own."""
    from sharpsplat import extensions

    csrc = checkout / "sharpsplat" / "render" / "csrc"
    if not (csrc / f"{source}.cpp").is_file():
        raise SystemExit(f"bench_ab: {checkout} has no sharpsplat/render/csrc/{source}.cpp")
    return extensions.build_extension(
        f"sharpsplat_{source}_against", csrc, (f"{source}.cpp",), f"{checkout}'s {source} kernel"
    )


CLOCK = time.perf_counter  # --clock cpu: time.process_time (less moved by other jobs)


def order(i: int) -> str:
    """A B B A A B B A ...: each version goes first as often as second."""
    return "A" if i % 4 in (0, 3) else "B"


def parse_scene(spec: str) -> tuple[int, int, int, float, float]:
    try:
        n, rest = spec.split("@")
        size, radius = rest.split(":")
        w, h = size.split("x")
        lo, hi = radius.split("-")
        return int(n), int(w), int(h), float(lo), float(hi)
    except ValueError:
        raise SystemExit(f"bench_ab: scene {spec!r} is not N@WxH:RMIN-RMAX") from None


def interleaved(call, reps: int) -> tuple[dict, bool]:
    """``call(k)`` runs version k ("A" or "B") once and returns its outputs (a list of
    tensors). One warm-up call each (also compared: bitwise the same?), then ``reps`` timed
    calls per version in A B B A order -> ({k: median ms}, same)."""
    import torch

    first = {k: call(k) for k in ("A", "B")}
    same = all(torch.equal(a, b) for a, b in zip(first["A"], first["B"], strict=True))
    times: dict[str, list[float]] = {"A": [], "B": []}
    for i in range(2 * reps):
        k = order(i)
        t0 = CLOCK()
        call(k)
        times[k].append(CLOCK() - t0)
    return {k: 1e3 * statistics.median(v) for k, v in times.items()}, same


def _row(what: str, med: dict, same: bool, reps: int, **key) -> dict:
    """Print one A/B line and return its JSON row."""
    print(f"{what}: A {med['A']:.1f} ms, B {med['B']:.1f} ms (medians of {reps}), B/A "
          f"{med['B'] / med['A']:.3f}; bitwise {'the same' if same else 'different'}",
          flush=True)  # fmt: skip
    return {**key, "median_ms": med, "bitwise_same": same, "ratio_b_over_a": med["B"] / med["A"]}


def _fwd_bwd(sc, params: list, weight) -> list:
    """One forward + backward of a random scene -> [image, gradients of params]."""
    from sharpsplat.render import rasterize

    for p in params:
        p.grad = None
    out = rasterize(*sc.args(), sh_degree=3, backend="cpu")
    (out.image * weight).sum().backward()
    return [out.image.detach().clone()] + [p.grad.clone() for p in params]


def random_scenes(exts: dict, specs: list[str], reps: int) -> list[dict]:
    import torch

    import sharpsplat.render.cpu as cpu
    from sharpsplat.render.synthetic import random_scene

    rows = []
    for spec in specs:
        n, w, h, lo, hi = parse_scene(spec)
        sc = random_scene(n, w, h, sh_degree=3, radius_px=(lo, hi), seed=0)
        params = [p.requires_grad_(True) for p in sc.params()]
        weight = torch.rand(h, w, 3, generator=torch.Generator().manual_seed(0))

        def call(k: str, sc=sc, params=params, weight=weight) -> list:
            cpu.load_extension = lambda: exts[k]
            return _fwd_bwd(sc, params, weight)

        med, same = interleaved(call, reps)
        rows.append(_row(f"{spec} fwd+bwd", med, same, reps, scene=spec))
    return rows


def grown_model(exts: dict, args: argparse.Namespace) -> list[dict]:
    import sharpsplat.render.cpu as cpu
    from benchmarks.bench_step import grown_trainer

    with tempfile.TemporaryDirectory() as tmp:
        tr = grown_trainer(args.ply, args.data, Path(tmp), args.downscale)
        phases: dict[str, dict[str, list[float]]] = {k: {} for k in exts}
        for i in range(4 + 2 * args.reps):  # the first four warm both up
            k = order(i)
            cpu.load_extension = lambda ext=exts[k]: ext
            tm: dict[str, float] = {}
            t0 = CLOCK()
            tr.step(3001 + i, tm)
            tm["step"] = CLOCK() - t0
            if i >= 4:
                for p in ("step", "render", "backward"):
                    phases[k].setdefault(p, []).append(tm.get(p, 0.0))
        n = tr.model.num_gaussians
    med = {k: {p: 1e3 * statistics.median(v) for p, v in ph.items()} for k, ph in phases.items()}
    for k in exts:
        print(f"{k}: step {med[k]['step']:.1f} ms (render {med[k]['render']:.1f}, backward "
              f"{med[k]['backward']:.1f}), medians of {args.reps}, {n} Gaussians")  # fmt: skip
    ratio = med["B"]["step"] / med["A"]["step"]
    print(f"step B/A {ratio:.3f}")
    return [{"ply": args.ply, "gaussians": n, "median_ms": med, "ratio_b_over_a": ratio}]


def grown_kernels(exts: dict, args: argparse.Namespace, n_views: int = 6) -> list[dict]:
    """The rasterizer's forward and backward calls alone on a grown model, in its first
    ``n_views`` training views (projected once by A), each timed per call, A B / B A per view;
    also whether both give bitwise the same image and gradients."""
    import torch

    from sharpsplat.gaussians.model import GaussianModel
    from sharpsplat.scene import load_scene

    m = GaussianModel.from_ply(args.ply)
    views = load_scene(args.data, downscale=args.downscale).train[:n_views]
    g = torch.Generator().manual_seed(0)
    times = {k: {"forward": [], "backward": []} for k in exts}
    same = True
    with torch.no_grad():
        means, quats, scales = m.means.contiguous(), m.quats.contiguous(), m.scales.contiguous()
        opac, bg, empty = m.opacities.contiguous(), torch.zeros(3), torch.empty(0)
        for rep in range(args.reps):
            for v in views:
                vm, K = (torch.tensor(x, dtype=torch.float32) for x in (v.viewmat, v.K))
                w, h = v.width, v.height
                m2, con, dep, radii, rects, _, _ = exts["A"].project_forward(
                    means, quats, scales, vm, K, w, h, 0.3, 0.01, 1e10, False
                )
                col = torch.rand(len(m2), 3, generator=g)
                v_img = 1e-3 * torch.randn(h, w, 3, generator=g)
                outs = {}
                for k in "AB" if rep % 2 == 0 else "BA":
                    ext = exts[k]
                    t0 = CLOCK()
                    fwd = ext.rasterize_forward(
                        m2, con, col, opac, dep, radii, rects, w, h, bg, 0.99
                    )
                    t1 = CLOCK()
                    image, _, depth, offsets, ids, last, tfinal, order_, packed = fwd
                    grads = ext.rasterize_backward(
                        m2, con, col, opac, dep, w, h, bg, 0.99, offsets, ids, order_, packed,
                        last, tfinal, depth, v_img, empty, empty, False,
                    )  # fmt: skip
                    t2 = CLOCK()
                    times[k]["forward"].append(t1 - t0)
                    times[k]["backward"].append(t2 - t1)
                    outs[k] = [image, *grads]
                same &= all(torch.equal(a, b) for a, b in zip(outs["A"], outs["B"], strict=True))
    med = {k: {p: 1e3 * statistics.median(v) for p, v in ph.items()} for k, ph in times.items()}
    ratio = {p: med["B"][p] / med["A"][p] for p in ("forward", "backward")}
    for k in exts:
        print(f"{k}: forward {med[k]['forward']:.1f} ms, backward {med[k]['backward']:.1f} ms "
              f"(medians of {args.reps * len(views)} calls, {m.num_gaussians} Gaussians)")  # fmt: skip
    print(f"B/A forward {ratio['forward']:.3f}, backward {ratio['backward']:.3f}; bitwise "
          f"{'the same' if same else 'different'}")  # fmt: skip
    return [{"ply": args.ply, "gaussians": m.num_gaussians, "views": len(views),
             "median_ms": med, "ratio_b_over_a": ratio, "bitwise_same": same}]  # fmt: skip


def sh_backward(exts: dict, args: argparse.Namespace) -> list[dict]:
    """The SH colours' backward alone: ``--sh N`` random Gaussians at degree 3 (the model's two
    tensors, as training passes them), a share of them culled; bitwise check included."""
    import torch

    n, g = args.sh, torch.Generator().manual_seed(0)
    dc, rest = torch.randn(n, 1, 3, generator=g), 0.1 * torch.randn(n, 15, 3, generator=g)
    means, campos = 10 * torch.randn(n, 3, generator=g), torch.tensor([0.0, 0.0, 50.0])
    v_col = torch.randn(n, 3, generator=g)
    rows = []
    for share in (0.65, 0.3):
        radii = (torch.rand(n, generator=g) < share).to(torch.int32) * 5

        def call(k: str, radii=radii) -> list:
            return exts[k].sh_backward(3, dc, rest, True, means, campos, v_col, radii)

        med, same = interleaved(call, args.reps)
        what = f"SH backward, {n} Gaussians, {share:.0%} in view"
        rows.append(_row(what, med, same, args.reps, sh_gaussians=n, in_view=share))
    return rows


def surfel_scenes(exts: dict, specs: list[str], reps: int) -> list[dict]:
    """2DGS surfels (``--surfels``): the random scenes rendered as disks through this
    checkout's surfel extension and the other's (``exts``), forward + backward, with a bitwise
    check."""
    import torch

    import sharpsplat.render.surfel_cpu as scpu
    from sharpsplat.render.surfel import rasterize_surfels
    from sharpsplat.render.synthetic import random_scene

    rows = []
    for spec in specs:
        n, w, h, lo, hi = parse_scene(spec)
        sc = random_scene(n, w, h, sh_degree=None, radius_px=(lo, hi), seed=0)
        weight = torch.rand(h, w, 3, generator=torch.Generator().manual_seed(0))

        def call(k: str, sc=sc, weight=weight) -> list:
            scpu.load_extension = lambda: exts[k]
            ps = [p.detach().requires_grad_() for p in sc.params()]
            ps[2] = sc.scales[:, :2].detach().requires_grad_()  # the disk's two axes
            out = rasterize_surfels(*ps, sc.viewmat, sc.K, sc.width, sc.height, backend="cpu")
            (out["feats"] * weight).sum().backward()
            return [out["feats"].detach()] + [p.grad for p in ps]

        med, same = interleaved(call, reps)
        rows.append(_row(f"2DGS {spec} fwd+bwd", med, same, reps, surfels=spec))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--against", required=True, type=Path, help="the other checkout (B)")
    ap.add_argument("--scenes", default=DEFAULT_SCENES, help="random scenes, comma-separated")
    ap.add_argument("--ply", help="a grown model's PLY: time training steps instead")
    ap.add_argument("--data", help="the dataset the PLY was trained on (with --ply)")
    ap.add_argument("--downscale", type=int, default=1, help="image downscale (with --ply)")
    ap.add_argument("--reps", type=int, default=20, help="timed calls or steps per version")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    ap.add_argument("--kernels", action="store_true",
                    help="with --ply: the rasterizer's forward and backward calls alone, in the "
                    "model's training views, instead of whole training steps")  # fmt: skip
    ap.add_argument("--surfels", action="store_true",
                    help="the random scenes as 2DGS surfels (the surfel extension) instead")  # fmt: skip
    ap.add_argument("--sh", type=int, default=0, metavar="N",
                    help="time the SH colours' backward alone on N random Gaussians instead")  # fmt: skip
    ap.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="wall time, or this process's CPU time (less moved by other jobs)",
    )
    ap.add_argument("--json", help="also write the result to this file")
    args = ap.parse_args()
    global CLOCK
    CLOCK = time.process_time if args.clock == "cpu" else time.perf_counter
    if args.ply and not args.data:
        ap.error("--ply needs --data")
    import torch

    import sharpsplat.render.cpu as cpu
    from sharpsplat import heap

    if args.threads:
        torch.set_num_threads(args.threads)
    heap.keep_large_blocks()  # as CPU training does (--heap keep): no fresh pages per call
    print(f"A = {REPO}, B = {args.against.resolve()}; {torch.get_num_threads()} threads")
    if args.surfels:  # only the extensions the mode runs are built
        import sharpsplat.render.surfel_cpu as scpu

        exts = {"A": scpu.load_extension(), "B": load_against(args.against.resolve(), "surfel")}
        rows = surfel_scenes(exts, args.scenes.split(","), args.reps)
        return _write(args, rows)
    exts = {"A": cpu.load_extension(), "B": load_against(args.against.resolve())}
    if args.sh:
        rows = sh_backward(exts, args)
    elif args.ply:
        rows = (grown_kernels if args.kernels else grown_model)(exts, args)
    else:
        rows = random_scenes(exts, args.scenes.split(","), args.reps)
    return _write(args, rows)


def _write(args: argparse.Namespace, rows: list[dict]) -> int:
    """``--json``: the run's rows with its set-up."""
    import torch

    if args.json:
        res = {"a": str(REPO), "b": str(args.against.resolve()), "threads": torch.get_num_threads(),
               "clock": args.clock, "rows": rows}  # fmt: skip
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
