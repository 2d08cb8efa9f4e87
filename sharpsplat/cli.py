"""The `sharpsplat` command. Thin: each verb lives in its own module, imported only when used.

A verb module exposes ``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys

# verb -> (module, one-line help). Modules are imported lazily so `sharpsplat --help` is fast
# and a verb's heavy dependencies (transformers, pycolmap) load only when that verb runs.
VERBS: dict[str, tuple[str, str]] = {
    # In pipeline order, as `sharpsplat --help` lists them.
    "demo": (
        "sharpsplat.experiments.cli_demo",
        "the whole method on the built-in town, with its report",
    ),
    "town": ("sharpsplat.town.cli_town", "generate the procedural UAV town example dataset"),
    "prepare": (
        "sharpsplat.scene.cli_prepare",
        "photos -> COLMAP dataset: SfM, or triangulation from known poses",
    ),
    "georef": (
        "sharpsplat.scene.cli_georef",
        "tie a dataset to a metric CRS (UTM) from the photos' GPS and/or GCPs",
    ),
    "edges": (
        "sharpsplat.edges.cli_edges",
        "building masks (SAM 3, folder, scene, none) + edge maps, cached for training",
    ),
    "train": ("sharpsplat.train.cli_train", "train 3DGS (+ the edge loss) into a run folder"),
    "eval": ("sharpsplat.evaluate.cli_eval", "score a trained run or PLY on its held-out views"),
    "compare": (
        "sharpsplat.experiments.cli_compare",
        "train 3DGS and SharpSplat alike, evaluate both, write a report",
    ),
    "view": (
        "sharpsplat.viewer.cli_view",
        "runs in a web viewer on localhost: cameras, held-out views, switch between runs",
    ),
    "export": (
        "sharpsplat.export.cli_export",
        "a trained model as .ply, .splat (web viewers), .spz (compressed) or .las (GIS)",
    ),
    "ortho": (
        "sharpsplat.export.cli_ortho",
        "orthophoto and DSM GeoTIFFs of a georeferenced run (top-down orthographic render)",
    ),
    "mesh": (
        "sharpsplat.mesh.cli_mesh",
        "a coloured triangle mesh of a run (TSDF fusion of depth)",
    ),
}


class _Parser(argparse.ArgumentParser):
    """argparse with a usage error on one line (its usage block is in --help): a bad flag is
    reported as every other bad input is, `sharpsplat VERB: error: ...`, exit code 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="sharpsplat",
        description="3D Gaussian Splatting of buildings from UAV photos, with crisp edges.",
    )
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    for verb, (module_name, help_text) in VERBS.items():
        p = sub.add_parser(verb, help=help_text, description=help_text)
        p.set_defaults(_module=module_name)
        importlib.import_module(module_name).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        return _run(sys.argv[1:] if argv is None else argv)
    except BrokenPipeError:
        # Output piped into `head` and the like: stop quietly, as a shell tool does.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes stdout
        return 141  # 128 + SIGPIPE


def _run(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "verb", None):
        parser.print_help()
        return 2
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        raise  # main() handles it, also while the parser prints --help
    except (FileNotFoundError, ValueError, RuntimeError, OSError) as exc:
        # User-facing errors are one line; tracebacks only with SHARPSPLAT_DEBUG=1.
        if os.environ.get("SHARPSPLAT_DEBUG"):
            raise
        print(f"sharpsplat {args.verb}: error: {_describe(exc)}", file=sys.stderr)
        return 1


def _describe(exc: BaseException) -> str:
    """One sentence for an error; file-system errors name the path and what to do."""
    if isinstance(exc, OSError) and not isinstance(exc, FileNotFoundError) and exc.strerror:
        where = f" {exc.filename}" if exc.filename else ""
        hints = {
            errno.EACCES: "check its permissions, or choose another output folder",
            errno.EPERM: "check its permissions, or choose another output folder",
            errno.EROFS: "the file system is read-only: choose another output folder",
            errno.ENOSPC: "free some space, then run the same command again (it resumes)",
            errno.ENOTDIR: "a part of that path is a file, not a folder",
            errno.EISDIR: "that is a folder, not a file",
        }
        hint = hints.get(exc.errno or 0)
        return f"{exc.strerror.lower()}:{where}" + (f" ({hint})" if hint else "")
    return str(exc)


if __name__ == "__main__":
    sys.exit(main())
