"""`sharpsplat view RUN [RUN2 ...]`: the runs in a web viewer on localhost (viser), with the
training cameras, the held-out views to jump to, and a switch between runs at the same camera."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sharpsplat.viewer.server import Viewer


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "runs",
        nargs="+",
        metavar="RUN",
        help="run folder(s) (point_cloud/iteration_<N>/...) or .ply file(s); the first is shown "
        "first, e.g. the 3DGS and the SharpSplat run of a comparison",
    )
    parser.add_argument(
        "--port", type=int, default=8080, help="TCP port (default 8080; 0 = any free port)"
    )
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)"
    )
    parser.add_argument("--iteration", type=int, help="which saved iteration (default: last)")
    parser.add_argument(
        "--data", help="dataset whose cameras to show (default: the one the run's config names)"
    )
    parser.add_argument(
        "--background",
        help="black | white | R,G,B in [0,1] behind the splats (default: the run's, black)",
    )
    parser.add_argument(
        "--stop-after",
        type=float,
        metavar="SECONDS",
        help="stop by itself after this many seconds (default: run until Ctrl-C)",
    )


def _background(text: str | None) -> tuple[float, float, float] | None:
    from sharpsplat.config import parse_background

    rgb = None if text is None else parse_background(text)
    if rgb == "random":
        raise ValueError("--background random is for training; give black, white or R,G,B")
    return rgb  # type: ignore[return-value]


def summary(viewer: Viewer) -> str:
    """The line printed when the viewer is up."""
    runs = "; ".join(r.describe() for r in viewer.runs)
    if viewer.cameras is not None:
        cams = (
            f"{len(viewer.cameras.train)} training + {len(viewer.cameras.test)} held-out "
            f"cameras from {viewer.cameras.source}"
        )
    else:
        cams = "no cameras"
    return f"viewer at {viewer.url} ({runs}; {cams})"


def run(args: argparse.Namespace) -> int:
    from sharpsplat.viewer.server import serve

    if args.stop_after is not None and not args.stop_after > 0:
        raise ValueError(f"--stop-after must be > 0 seconds, got {args.stop_after:g}")
    viewer = serve(
        args.runs,
        port=args.port,
        host=args.host,
        data=args.data,
        iteration=args.iteration,
        background=_background(args.background),
    )
    print(f"sharpsplat view: {summary(viewer)}", flush=True)
    if args.stop_after is None:
        print("sharpsplat view: open it in a browser; Ctrl-C to stop", flush=True)
    try:
        viewer.wait(args.stop_after)
    except KeyboardInterrupt:
        print("sharpsplat view: stopped", file=sys.stderr)
    return 0
