"""The comparison protocol: training runs on fixed scenes, one JSON per finished run.

Each run (scene × engine configuration × method × seed × iterations) is trained and scored on
the scene's held-out views, and its result written to
``benchmarks/results/protocol/<scene>/<config>/<method>/it<N>_seed<S>.json`` (committed), so a
later session -- on any machine -- adds seeds or configurations and re-aggregates without
retraining. Runs that already have a result are skipped; the run folders themselves live under
``build/protocol/`` (not committed).

    python benchmarks/protocol.py run --scene town96 --config nearcam --method 3dgs \\
        --seeds 1,2,3,4,5 --iterations 2000
    python benchmarks/protocol.py report [--scene town96]
    python benchmarks/protocol.py work --jobs 2 --hours 2.5   # the plan's missing runs, to a deadline

``report`` prints, per scene / configuration / method / iteration: seeds, mean test PSNR ± its
standard deviation over seeds, the worst run's gap between its mean and its worst test view
(a veil shows as a gap of many dB), SSIM and LPIPS; then every method and configuration against
its reference (3DGS of the same configuration; the `inria` configuration) with the 95 %
confidence interval of the difference of means (Welch), and the same over the seeds both
sides ran on one reconstruction (paired, with Welch's interval on those runs beside it and a
check of how correlated the pairs are); then what each method − 3DGS comparison can resolve
(the seeds a ±0.1 dB interval would need), L_edge where the term trains and on new views, the
training curves and the mesh metrics.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

RESULTS = REPO / "benchmarks" / "results" / "protocol"
BUILD = REPO / "build" / "protocol"
SHARED = REPO.parent / "shared" / "data"

# Scene name -> how to get it. "town*": generated; "strecha:*": triangulated from known poses.
SCENES = {
    # "masks": the edge maps' mask source (the town's exact building masks; elsewhere none:
    # no SAM 3 weights here, so E_SAM is the whole image's edges)
    "town96": {
        "kind": "town",
        "views": 96,
        "width": 320,
        "height": 240,
        "downscale": 1,
        "masks": "scene",
    },
    "entry-P10": {"kind": "strecha", "name": "entry-P10", "downscale": 2},
    "fountain-P11": {"kind": "strecha", "name": "fountain-P11", "downscale": 2},
    # the real drone flight: SfM on the photos (~22 min here), georeferenced from its GCPs
    "sheffield": {"kind": "flight", "name": "sheffield-cross", "downscale": 2},
}
# Engine configurations: dotted TrainConfig overrides on top of the defaults.
CONFIGS: dict[str, dict[str, object]] = {
    # Inria's adaptive density control alone: the trainer's defaults until 2026-12-15 (the
    # results stored under "inria" were run as "default" then, with no overrides)
    # (every configuration pins the far-field shell's size, so a name keeps the meaning its
    # stored results had whatever the trainer's default becomes; today's is 0, off; should
    # densify.stop_epochs get a default other than 0, each configuration must pin it at 0 too)
    "inria": {"densify.prune_near_camera": 0.0, "init.far_points": 0},
    "mcmc": {"strategy": "mcmc", "init.far_points": 0},
    # the veil's cure (docs/evaluation.md): prune Gaussians a training camera sits inside;
    # the trainer's default since 2026-12-15, pinned here so the name keeps its meaning
    "nearcam": {"densify.prune_near_camera": 5.0, "init.far_points": 0},
    # 2DGS surfels (render/surfel.py) on the nearcam engine; its methods are the same (3dgs =
    # no edge term), so "2dgs/sharpsplat" is 2DGS + the edge term
    "2dgs": {"densify.prune_near_camera": 5.0, "primitive": "2dgs", "init.far_points": 0},
    # ... each with a far-field shell of 10 000 points (gaussians/far_field.py; SfM gives the
    # town ~15 000 points), for the empty horizon of 2DGS and the weakest views of 3DGS;
    # (the trainer's default stays without it: it cost entry-P10 3.5 dB; the town demo uses it)
    "nearcam-far": {"densify.prune_near_camera": 5.0, "init.far_points": 10000},
    "2dgs-far": {"densify.prune_near_camera": 5.0, "primitive": "2dgs", "init.far_points": 10000},
    # What Inria's world-size prune (from the first opacity reset, step 3000 of a 7000-step run)
    # does to the shell, brought into a 2000-step run by starting it at the first refinement:
    # with the absolute limit (0.1 x extent) and with the limit scaled by the distance from
    # the cameras (densify.prune_world_size_far)
    "nearcam-far-wsp": {
        "densify.prune_near_camera": 5.0,
        "init.far_points": 10000,
        "densify.prune_large_after": 0,
    },
    "nearcam-far-wspd": {
        "densify.prune_near_camera": 5.0,
        "init.far_points": 10000,
        "densify.prune_large_after": 0,
        "densify.prune_world_size_far": True,
    },
    # Gaussian dropout (gaussians/dropout.py) against the few-photo overfit of the Strecha
    # scenes at 7000 steps: up to 10 % of the Gaussians left out of each training render
    "nearcam-drop": {"densify.prune_near_camera": 5.0, "init.far_points": 0, "drop_rate": 0.1},
    # ... and on the town's engine, to see whether it costs a scene that does not overfit
    "nearcam-far-drop": {
        "densify.prune_near_camera": 5.0,
        "init.far_points": 10000,
        "drop_rate": 0.1,
    },
    # A 7000-step run that densifies only as long as a 2000-step one (steps 500-1000): on
    # the Strecha facades the longer window grows ~6x the Gaussians (24k -> 140k on nine
    # photos) and the held-out PSNR falls below the 2000-step runs'
    "nearcam-ds1000": {
        "densify.prune_near_camera": 5.0,
        "init.far_points": 0,
        "densify.stop_iter": 1000,
    },
    # ... and on the town's engine, where 7000 steps (331k Gaussians) do not overfit
    "nearcam-far-ds1000": {
        "densify.prune_near_camera": 5.0,
        "init.far_points": 10000,
        "densify.stop_iter": 1000,
    },
}
REFERENCE_CONFIG = "inria"  # what the other configurations are compared with
# ... and a primitive with its engine's Gaussians
PRIMITIVE_BASE = {"2dgs": "nearcam", "2dgs-far": "nearcam-far"}
# ... and a variant with the configuration it varies
CONFIG_BASE = {
    "mcmc": "nearcam",  # the other strategy against the stable default one
    "nearcam-far": "nearcam",
    "2dgs-far": "2dgs",
    "nearcam-far-wsp": "nearcam-far",
    "nearcam-far-wspd": "nearcam-far-wsp",
    "nearcam-drop": "nearcam",
    "nearcam-far-drop": "nearcam-far",
    "nearcam-ds1000": "nearcam",
    "nearcam-far-ds1000": "nearcam-far",
}
# ... and a method with its controls: edge-aware densification against the same loss without
# it, against plain 3DGS densifying to about as many Gaussians, and against the same loss
# densifying to about as many (so only where the Gaussians go differs)
CONTROLS = {"sharpsplat-edgedens": ("sharpsplat", "3dgs-g0.00016", "sharpsplat-g0.00016")}
# Methods: overrides of the paper's layer on top of a configuration (3DGS: no edge term).
METHODS: dict[str, dict[str, object]] = {
    "3dgs": {"loss.lambda_edge": 0.0},
    "sharpsplat": {},  # the config default lambda_edge, the paper's image-wide term
    "sharpsplat-building": {"loss.edge_region": "building"},
    # the paper's lambda range, either side of the default
    "sharpsplat-l0.001": {"loss.lambda_edge": 0.001},
    "sharpsplat-l0.1": {"loss.lambda_edge": 0.1},
    # edge-aware densification (beyond the paper): B = 5 doubles the statistic of a Gaussian
    # whose footprint is ~20 % strong edge (a thin line through a small Gaussian)
    "sharpsplat-edgedens": {"loss.edge_densify": 5.0},
    # the control for edgedens: plain 3DGS densifying more (a lower clone/split threshold), to
    # about as many Gaussians, so more Gaussians alone can be told from where they go
    "3dgs-g0.00016": {"loss.lambda_edge": 0.0, "densify.grad_threshold": 0.00016},
    # ... and with the edge term: edgedens against it differs only in where the growth goes
    "sharpsplat-g0.00016": {"densify.grad_threshold": 0.00016},
}


# What each result keeps: per view, and as means over the test views.
VIEW_KEYS = ("psnr", "ssim", "lpips", "edge_psnr", "covisible", "psnr_covisible", "edge_loss")
MEAN_KEYS = (*VIEW_KEYS, "edge_ssim", "edge_f1", "gmsd")
TRAIN_EDGE_VIEWS = 24  # training views scored for the training-view L_edge, at most
CURVE_WINDOW = 50  # steps per stored training-curve point (the log's values averaged over it)
# Phase boundaries (steps) of the report's paired training-L1 table: fine early, where a term
# that fights the photometric loss would show first (the question behind a λ_edge warm-up).
CURVE_PHASES = (0, 250, 500, 1000, 2000, 3500, 7000, 15000)


@contextlib.contextmanager
def _file_lock(what: str, wait: bool = True) -> Iterator[bool]:
    """An exclusive flock on build/protocol/locks/<what>.lock for the block: yields True once
    held; with ``wait`` False yields False at once where another process holds it."""
    import fcntl

    path = BUILD / "locks" / f"{what}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _prepare_lock(what: str) -> contextlib.AbstractContextManager[bool]:
    """Held while one process prepares a scene or its edge cache: two `run`s started side by
    side (one per method) would otherwise both prepare it, and SfM is not deterministic across
    processes (entry-P10 gave 3662 and 3678 points), so the two methods could train on
    different point sets, or one read the folder while the other replaced it."""
    return _file_lock(what)


def _run_lock(
    scene: str, config: str, method: str, iterations: int, seed: int
) -> contextlib.AbstractContextManager[bool]:
    """Held while one process trains a run (its folder, checkpoints and result): yields True
    when this process got it, False when another holds it (then train nothing: two would
    resume the same checkpoint and overwrite each other's)."""
    return _file_lock(f"run-{scene}-{config}-{method}-it{iterations}-seed{seed}", wait=False)


def run_busy(item: dict) -> bool:
    """Whether another process trains this queue item now (holds its run lock)."""
    with _run_lock(
        item["scene"], item["config"], item["method"], item["iterations"], item["seed"]
    ) as mine:
        return not mine


# One thread: COLMAP's threads finish in varying order and the model's points differ from
# one process to the next (fountain-P11: other points3D.bin and images.bin on a second run);
# with one thread a new machine prepares the same scene again, so seeds added there train on
# the reconstruction the stored seeds had (the scene hash says so).
PREPARE_ARGS = ["--threads", "1"]
PART_WAY = (2000, 7000, 15000)  # a longer run is scored at these steps too: the paper's budgets


def scene_dir(name: str) -> Path:
    """The dataset folder of a scene, prepared once under build/protocol/scenes/."""
    with _prepare_lock(f"scene-{name}"):
        return _scene_dir(name)


def _scene_dir(name: str) -> Path:
    spec = SCENES[name]
    out = BUILD / "scenes" / name
    if (out / "sparse" / "0").is_dir():
        return out
    if spec["kind"] == "town":
        from sharpsplat.town.generate import generate_town

        generate_town(
            out,
            num_views=spec["views"],
            width=spec["width"],
            height=spec["height"],
            overwrite=True,
        )
    elif spec["kind"] == "flight":
        src = SHARED / spec["name"]
        cmd = [sys.executable, "-m", "sharpsplat.cli", "prepare", str(src / "images"), str(out)]
        cmd += PREPARE_ARGS
        gcp = ["--gcp", str(src / "gcp_list_4000x3000.txt"), "--gcp-pixel-scale", "0.2"]
        subprocess.run([*cmd, *gcp], check=True)
    else:
        src = SHARED / "strecha" / spec["name"]
        cmd = [sys.executable, "-m", "sharpsplat.cli", "prepare", str(src / "images"), str(out)]
        subprocess.run([*cmd, *PREPARE_ARGS, "--known-poses", str(src)], check=True)
    return out


def edge_cache(name: str, data: Path) -> Path:
    """The scene's edge cache, from its mask source (`mask_source`)."""
    from sharpsplat.edges.cache import build_cache
    from sharpsplat.edges.sources import make_mask_source
    from sharpsplat.scene import load_scene

    out = BUILD / "edges" / name
    with _prepare_lock(f"edges-{name}"):
        scene = load_scene(data, downscale=SCENES[name]["downscale"])
        build_cache(scene.views, make_mask_source(mask_source(name)), out, previews=False,
                    progress=False)  # fmt: skip
    return out


def scene_fingerprint(data: Path) -> str:
    """A short hash of the prepared scene's SfM model (cameras, poses, points: sparse/0).

    With several threads `prepare` does not give the same points in two processes (with one,
    as here since `PREPARE_ARGS`, it does); results record this hash so that seeds added later
    are known to have trained on the same reconstruction (`report` flags a mix)."""
    import hashlib

    h = hashlib.sha256()
    for f in sorted((data / "sparse" / "0").iterdir()):
        if f.is_file():
            h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16]


def fingerprints_of(recs: list[dict]) -> tuple[dict[str, int], int]:
    """The scene fingerprints ``recs`` carry, with how many each, and how many carry none
    (stored before fingerprints were recorded)."""
    counts: dict[str, int] = {}
    for r in recs:
        if r.get("scene_sha"):
            counts[r["scene_sha"]] = counts.get(r["scene_sha"], 0) + 1
    return counts, sum(1 for r in recs if not r.get("scene_sha"))


def mask_source(name: str) -> str:
    """The mask source of a scene's edge maps: "scene" (its own exact masks) or "none"."""
    return SCENES[name].get("masks", "none")


def result_path(
    scene: str, config: str, method: str, iteration: int, seed: int, iterations: int | None = None
) -> Path:
    """One run's score at one iteration. An iteration short of the run's budget is named with
    the budget too: the schedules (densification stop, learning rates) depend on the budget, so
    iteration 2000 of a 7000-step run is not a 2000-step run."""
    budget = "" if iterations in (None, iteration) else f"of{iterations}"
    return RESULTS / scene / config / method / f"it{iteration}{budget}_seed{seed}.json"


def run_one(
    scene: str, config: str, method: str, seed: int, iterations: int, fresh: bool = False
) -> list[Path]:
    """Train one run and write one result per evaluated iteration; returns the files.

    A run folder left by an interrupted run of the same settings is resumed from its newest
    checkpoint (every 1000 steps; resume is bitwise exact, so the result is the one an
    uninterrupted run gives); one of other settings (older code), or any with ``fresh``, is
    trained again from scratch."""
    import shutil

    from sharpsplat.config import TrainConfig
    from sharpsplat.evaluate.evaluate import evaluate_run
    from sharpsplat.experiments.compare import ensure_run, holds_other_run
    from sharpsplat.extensions import cpu_model
    from sharpsplat.options import with_values
    from sharpsplat.scene import load_scene
    from sharpsplat.train.checkpoint import list_checkpoints

    data = scene_dir(scene)
    spec = SCENES[scene]
    scene_sha = scene_fingerprint(data)
    # The runs this one is compared with: its configuration's other seeds of the method (the
    # mean and sd) and other methods at its seed (the pairs). A scene's other studies may sit
    # on other preparations without concerning this run.
    peers = [r for r in load_results(scene)
             if r["config"] == config and (r["method"] == method or r["seed"] == seed)]  # fmt: skip
    others = sorted(set(fingerprints_of(peers)[0]) - {scene_sha})
    if others:  # said before hours of training, not only in the report
        print(f"protocol: warning: {scene} was prepared again here (scene {scene_sha}); stored "
              f"results this run is compared with ({config}: {method}'s seeds, or seed {seed}) "
              f"come from scene {', '.join(others)}: it trains on different SfM points (copy the "
              f"prepared build/protocol/scenes/{scene} of those runs to keep one reconstruction)",
              file=sys.stderr)  # fmt: skip
    eval_at = tuple(s for s in PART_WAY if s < iterations) + (iterations,)
    cfg = with_values(
        TrainConfig(
            data=str(data),
            out=str(BUILD / "runs" / scene / config / method / f"it{iterations}_seed{seed}"),
            downscale=spec["downscale"],
            iterations=iterations,
            eval_at=eval_at,
            seed=seed,
            progress=False,
        ),
        CONFIGS[config],
    )
    cfg = with_values(cfg, METHODS[method])
    cache = edge_cache(scene, data)
    if cfg.loss.lambda_edge > 0 or cfg.loss.edge_densify > 0:
        cfg = with_values(cfg, {"edges": str(cache)})
    run = Path(cfg.out)
    scene_obj = load_scene(data, downscale=spec["downscale"], test_every=cfg.test_every)
    if fresh or holds_other_run(cfg):  # --rerun, or a run of older code: start again, cleanly
        shutil.rmtree(run, ignore_errors=True)
    resumed_from = max((s for s, _ in list_checkpoints(run)), default=0)

    def score(it: int) -> dict:
        """Evaluate the run's model at ``it``: its result record, training time not yet set."""
        # The same edge cache scores both methods' held-out L_edge (3DGS has none of its own).
        res = evaluate_run(
            run, iteration=it, scene=scene_obj, save_renders=False, progress=False, edges=cache
        )
        per_view = {r["name"]: {k: r.get(k) for k in VIEW_KEYS} for r in res.per_image}
        train_edge = train_edge_loss(run, it, scene_obj, cache)
        curve = train_curve(run, it)
        geometry = mesh_geometry(run, it, data)
        record = {
            "scene": scene,
            "config": config,
            "overrides": {**CONFIGS[config], **METHODS[method]},
            "method": method,
            "lambda_edge": cfg.loss.lambda_edge,
            "seed": seed,
            "iterations": iterations,
            "iteration": it,
            "downscale": spec["downscale"],
            "scene_sha": scene_sha,
            "train_views": len(scene_obj.train),
            "test_views": len(scene_obj.test),
            "num_gaussians": res.info.get("num_gaussians"),
            "mean": {k: res.mean.get(k) for k in MEAN_KEYS},
            "train_edge_loss": train_edge,
            "geometry": geometry,
            "train_edge_views": len(train_edge_views(scene_obj)),
            "train_curve": curve,
            "per_view": per_view,
            "train_wall_s": None,
            **({"resumed_from_step": resumed_from} if resumed_from else {}),
            "git": git_rev(),
            "machine": cpu_model(),
        }
        return record

    def write(record: dict, wall: float) -> Path:
        path = result_path(scene, config, method, record["iteration"], seed, iterations)
        _write_json(path, {**record, "train_wall_s": wall})
        return path

    # Part-way scores are written as soon as the run reaches them (training stops there and
    # goes on from that checkpoint, bitwise as if never stopped): a machine lost late in a long
    # run keeps them. At the end they are written again with the whole run's training time.
    t0, scoring, scored = time.perf_counter(), 0.0, {}
    for it in eval_at[:-1]:
        if it > max((s for s, _ in list_checkpoints(run)), default=0):  # not reached yet
            ensure_run(cfg, scene_obj, stop_after=it)
            t1 = time.perf_counter()
            scored[it] = score(it)
            write(scored[it], logged_train_seconds(run))
            scoring += time.perf_counter() - t1
    ensure_run(cfg, scene_obj)
    wall = time.perf_counter() - t0 - scoring
    if resumed_from:  # this call trained only part of it: the loop's own time, from its log
        wall = logged_train_seconds(run)
    return [write(scored[it] if it in scored else score(it), wall) for it in eval_at]


def logged_train_seconds(run: Path) -> float:
    """Training time of a run from its metrics.jsonl: each logged window's steps over its
    it/s (the loop alone, without evaluations and checkpoint writes)."""
    total, prev = 0.0, 0
    for line in (run / "metrics.jsonl").read_text().splitlines():
        try:
            rec = json.loads(line)
            step, rate = int(rec["step"]), float(rec["it_per_s"])
        except (ValueError, KeyError, TypeError):
            continue  # a torn last line
        if step > prev and rate > 0:
            total += (step - prev) / rate
        prev = step
    return total


GEOMETRY_KEYS = ("accuracy_mean", "completeness_mean", "chamfer", "normal_consistency",
                 "fscore@0.246", "fscore@0.616", "fscore@1.232")  # fmt: skip


def mesh_geometry(run: Path, iteration: int, data: Path) -> dict | None:
    """The run's TSDF mesh at ``iteration`` (`sharpsplat mesh` defaults; 2DGS from its median
    depth) scored against the town's ground-truth building surfaces; None for scenes without
    them (the Strecha facades, the flight)."""
    if not (data / "gt_mesh.ply").is_file():
        return None
    from sharpsplat.mesh.accuracy import evaluate_mesh
    from sharpsplat.mesh.fusion import extract_run_mesh

    mesh = run / "mesh" / f"iteration_{iteration}.ply"
    extract_run_mesh(run, mesh, iteration=iteration, data=data)
    res = evaluate_mesh(mesh, data)
    return {k: res[k] for k in GEOMETRY_KEYS if k in res}


def train_edge_views(scene_obj) -> list:
    return scene_obj.train[:: math.ceil(len(scene_obj.train) / TRAIN_EDGE_VIEWS)]


def train_edge_loss(run: Path, iteration: int, scene_obj, cache: Path) -> float:
    """Mean L_edge (no gradient) over at most TRAIN_EDGE_VIEWS evenly spaced training views at
    ``iteration``: where the edge term trains. With the held-out ``edge_loss`` beside it, the report shows
    whether the term lowers edge error where it trains and whether that carries over."""
    from sharpsplat.config import load_config
    from sharpsplat.evaluate.evaluate import evaluate_model
    from sharpsplat.gaussians.model import GaussianModel

    cfg = load_config(run / "config.json")
    ply = run / "point_cloud" / f"iteration_{iteration}" / "point_cloud.ply"
    res = evaluate_model(
        GaussianModel.from_ply(ply), train_edge_views(scene_obj),
        background=cfg.background, backend=cfg.backend, antialias=cfg.antialias,
        edges=cache, alpha_max=cfg.alpha_max, lpips=False,
    )  # fmt: skip
    vals = [r["edge_loss"] for r in res.per_image if not math.isnan(r["edge_loss"])]
    return statistics.fmean(vals) if vals else math.nan


def train_curve(run: Path, iteration: int, window: int = CURVE_WINDOW) -> dict | None:
    """The run's training curve up to ``iteration`` from its metrics.jsonl: point i is the mean
    of the logged photometric L1 (and L_edge where logged) over steps (i·window, (i+1)·window].
    Logged values are single training views, so a point is a mean over window / log_every
    views. None without a log."""
    from sharpsplat.experiments.report import read_metrics_jsonl

    log = run / "metrics.jsonl"
    if not log.is_file():
        return None
    bins: dict[str, dict[int, list[float]]] = {"l1": {}, "edge": {}}
    for row in read_metrics_jsonl(log):
        step = row.get("step")
        if not isinstance(step, int) or not 0 < step <= iteration:
            continue
        for key, vals in bins.items():
            if isinstance(row.get(key), (int, float)) and math.isfinite(row[key]):
                vals.setdefault((step - 1) // window, []).append(float(row[key]))
    n = iteration // window
    curve: dict = {"window": window}
    for key, vals in bins.items():
        if vals:  # a point with no logged step (a gap in the log) is None
            curve[key] = [statistics.fmean(vals[i]) if i in vals else None for i in range(n)]
    return curve if "l1" in curve else None


def rescore(
    runs_root: Path, scene: str | None, geometry: bool = False, configs: list[str] | None = None
) -> int:
    """Adds ``train_edge_loss`` and ``train_curve`` to stored results that lack them, from
    their run folders under ``runs_root`` (``<scene>/<config>/<method>/it<N>_seed<S>``, as `run`
    lays them out). ``geometry``: also mesh the run again with today's `sharpsplat mesh` and
    replace ``geometry`` (``geometry_git`` records the code), for scenes with ground truth.
    ``configs``: only these configurations."""
    from sharpsplat.scene import load_scene

    loaded: dict[tuple[str, int], tuple] = {}  # (scene, downscale) -> (scene, edge cache)
    done = 0
    for path in sorted(RESULTS.glob(f"{scene or '*'}/*/*/*.json")):
        rec = json.loads(path.read_text())
        if configs and rec["config"] not in configs:
            continue
        if geometry and rec.get("geometry") is not None:
            run = runs_root / rec["scene"] / rec["config"] / rec["method"]
            run = run / f"it{rec['iterations']}_seed{rec['seed']}"
            if (run / "point_cloud" / f"iteration_{rec['iteration']}").is_dir():
                rec["geometry"] = mesh_geometry(run, rec["iteration"], scene_dir(rec["scene"]))
                rec["geometry_git"] = git_rev()
                _write_json(path, rec)
                done += 1
                chamfer = rec["geometry"]["chamfer"]
                print(f"{path.relative_to(RESULTS)}: geometry again, Chamfer {chamfer:.4f}",
                      file=sys.stderr)  # fmt: skip
        if rec.get("train_edge_loss") is not None and rec.get("train_curve") is not None:
            continue
        run = runs_root / rec["scene"] / rec["config"] / rec["method"]
        run = run / f"it{rec['iterations']}_seed{rec['seed']}"
        if not (run / "point_cloud" / f"iteration_{rec['iteration']}").is_dir():
            print(f"{path.relative_to(RESULTS)}: no run folder {run}", file=sys.stderr)
            continue
        if rec.get("train_curve") is None:
            rec["train_curve"] = train_curve(run, rec["iteration"])
        if rec.get("train_edge_loss") is not None:
            _write_json(path, rec)
            done += 1
            print(f"{path.relative_to(RESULTS)}: training curve added", file=sys.stderr)
            continue
        key = (rec["scene"], rec["downscale"])
        if key not in loaded:  # once per scene, not per result
            data = scene_dir(rec["scene"])
            loaded[key] = (
                load_scene(data, downscale=rec["downscale"]),
                edge_cache(rec["scene"], data),
            )
        scene_obj, cache = loaded[key]
        rec["train_edge_loss"] = train_edge_loss(run, rec["iteration"], scene_obj, cache)
        rec["train_edge_views"] = len(train_edge_views(scene_obj))
        _write_json(path, rec)
        done += 1
        print(
            f"{path.relative_to(RESULTS)}: train L_edge {rec['train_edge_loss']:.4f}",
            file=sys.stderr,
        )
    return done


def find_run(roots: list[Path], scene: str, config: str, method: str, iterations: int,
             seed: int) -> Path | None:  # fmt: skip
    """The first run folder of that run under ``roots`` (layout as `run` writes it)."""
    for root in roots:
        run = root / scene / config / method / f"it{iterations}_seed{seed}"
        if (run / "config.json").is_file():
            return run
    return None


def crop_figure(
    scene: str, config: str, methods: list[str], seed: int, iterations: int, iteration: int,
    roots: list[Path], out: Path, views: int = 2,
) -> tuple[Path, list[str]]:  # fmt: skip
    """Zoomed crops of the same building edges, one column per method (and the photo).

    The held-out views shown are the ``views`` with the most E_SAM edge (the scene's edge
    cache), and in each the two squares with the most edge: chosen from the edge map alone,
    never from how the methods did. Labels carry each run's stored PSNR / edge PSNR of that
    view. Writes one PNG to ``out``; returns it and the names of the views shown.
    """
    import numpy as np
    import torch
    from PIL import Image

    from sharpsplat.config import load_config
    from sharpsplat.edges.cache import EdgeCache
    from sharpsplat.experiments.report import pick_crops, side_by_side
    from sharpsplat.gaussians.filter3d import render_settings
    from sharpsplat.gaussians.model import GaussianModel
    from sharpsplat.gaussians.render import render_view
    from sharpsplat.scene import load_scene
    from sharpsplat.scene.loader import load_image

    runs = {m: find_run(roots, scene, config, m, iterations, seed) for m in methods}
    missing = [m for m, r in runs.items() if r is None]
    if missing:
        raise SystemExit(f"no run folder for {', '.join(missing)} (seed {seed}) under "
                         f"{', '.join(map(str, roots))}")  # fmt: skip
    data = scene_dir(scene)
    scene_obj = load_scene(data, downscale=SCENES[scene]["downscale"])
    cache = EdgeCache.open(edge_cache(scene, data))
    ranked = sorted(scene_obj.test, key=lambda v: -float(cache.load(v.name).sum()))[:views]
    models, records = {}, {}
    for m, run in runs.items():
        ply = run / "point_cloud" / f"iteration_{iteration}" / "point_cloud.ply"
        if not ply.is_file():
            raise SystemExit(f"{run}: no PLY at iteration {iteration}")
        models[m] = (GaussianModel.from_ply(ply), load_config(run / "config.json"))
        rp = result_path(scene, config, m, iteration, seed, iterations)
        records[m] = json.loads(rp.read_text()) if rp.is_file() else None
    figures = []
    for view in ranked:
        gt = load_image(view)
        panels = [(f"photo {Path(view.name).stem}", gt)]
        for m, (model, cfg) in models.items():
            bg = torch.tensor(list(cfg.background), dtype=torch.float32)
            with torch.no_grad():
                img = render_view(model, view, background=bg, backend=cfg.backend,
                                  alpha_max=cfg.alpha_max, **render_settings(cfg.antialias))  # fmt: skip
            pv = (records[m] or {}).get("per_view", {}).get(view.name) or {}
            label = m if pv.get("psnr") is None else (
                f"{m} {pv['psnr']:.2f} dB, edge {pv['edge_psnr']:.2f}")  # fmt: skip
            panels.append((label, img.image.clamp(0, 1).numpy()))
        h, w = gt.shape[:2]
        size = max(24, min(h, w) // 6)
        crops = pick_crops(cache.load(view.name).numpy(), size, 2)
        figures.append(side_by_side(panels, crops, size, panel_width=min(320, w)))
    width = max(f.shape[1] for f in figures)
    sheet = np.full((sum(f.shape[0] + 8 for f in figures), width, 3), 255, np.uint8)
    y = 0
    for f in figures:
        sheet[y : y + f.shape[0], : f.shape[1]] = f
        y += f.shape[0] + 8
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(sheet).save(out)
    return out, [v.name for v in ranked]


def _write_json(path: Path, record: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1, default=_json_default) + "\n")
    tmp.replace(path)


def _json_default(x):
    return None if isinstance(x, float) and math.isnan(x) else str(x)


def git_rev(repo: Path = REPO) -> str:
    """The short commit of the checkout at ``repo`` ("unknown" without git)."""
    try:
        out = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def load_results(scene: str | None = None) -> list[dict]:
    pattern = f"{scene}/*/*/*.json" if scene else "*/*/*/*.json"
    return [json.loads(p.read_text()) for p in sorted(RESULTS.glob(pattern))]


def _stats(records: list[dict]) -> dict[str, float]:
    psnr = [r["mean"]["psnr"] for r in records]
    gaps = [r["mean"]["psnr"] - min(v["psnr"] for v in r["per_view"].values()) for r in records]
    out = {
        "n": len(records),
        "psnr": statistics.fmean(psnr),
        "psnr_sd": statistics.stdev(psnr) if len(psnr) > 1 else math.nan,
        "worst_gap": max(gaps),
    }
    for k in ("ssim", "lpips", "edge_psnr"):
        vals = [r["mean"][k] for r in records if r["mean"].get(k) is not None]
        out[k] = statistics.fmean(vals) if vals else math.nan
    out["gaussians"] = statistics.fmean(r["num_gaussians"] for r in records)
    out["wall_s"] = statistics.median(r["train_wall_s"] for r in records)
    return out


def _iter_label(record: dict) -> str:
    """ "2000" for a run's final score; "2000/7000" for iteration 2000 of a 7000-step run."""
    it, budget = record["iteration"], record.get("iterations", record["iteration"])
    return f"{it}" if it == budget else f"{it}/{budget}"


def _welch_ci(a: list[float], b: list[float]) -> tuple[float, float]:
    from sharpsplat.experiments.seed_stats import welch

    _, lo, hi = welch(a, b)
    return lo, hi


# The report's metrics: (record key, label). train_edge_loss is a record field, the rest are
# means over the held-out views.
REPORT_METRICS = (
    ("psnr", "PSNR"), ("ssim", "SSIM"), ("lpips", "LPIPS"), ("edge_psnr", "edge PSNR"),
    ("edge_f1", "edge F1"), ("gmsd", "GMSD"), ("edge_loss", "L_edge held-out"),
    # PSNR over the pixels training cameras see (each model's own set, from its depth: compare
    # `covisible` too); tells a model worse where it was taught from one worse elsewhere
    ("psnr_covisible", "covisible PSNR"),
    ("train_edge_loss", "L_edge train"),
    ("geometry.chamfer", "Chamfer"), ("geometry.fscore@0.616", "F-score@0.616"),
    ("geometry.normal_consistency", "mesh normal consistency"),
)  # fmt: skip


def _value(record: dict, key: str) -> float | None:
    if key == "train_edge_loss":
        return record.get(key)
    if key.startswith("geometry."):
        return (record.get("geometry") or {}).get(key.split(".", 1)[1])
    return record["mean"].get(key)


def _finite(record: dict, key: str) -> float | None:
    """`_value` as a float, None where it is missing or not finite."""
    v = _value(record, key)
    return float(v) if v is not None and math.isfinite(float(v)) else None


def _values(records: list[dict], key: str) -> list[float]:
    return [v for r in records if (v := _finite(r, key)) is not None]


def _num(x: float, fmt: str) -> str:
    """x formatted, or "–" where it is undefined (a spread or interval of one seed)."""
    return "–" if math.isnan(x) else format(x, fmt)


def _mean_sd(v: list[float]) -> str:
    """ "mean ± sd (runs)" for the L_edge and mesh tables; the sd "–" for one run."""
    sd = statistics.stdev(v) if len(v) > 1 else math.nan
    return f"{statistics.fmean(v):.4f} ± {_num(sd, '.4f')} ({len(v)})"


def _ci_cell(lo: float, hi: float, fmt: str = ".4g") -> str:
    """A 95 % interval for the tables; "–" where it is undefined (one run a side, no spread)."""
    return "–" if math.isnan(lo) else f"[{lo:+{fmt}}, {hi:+{fmt}}]"


def verdict(key: str, lo: float, hi: float) -> str:
    """ "better" / "worse" / "not distinguishable" from the 95 % interval of A − B."""
    from sharpsplat.evaluate.metrics import HIGHER_IS_BETTER

    if math.isnan(lo) or lo <= 0 <= hi:
        return "not distinguishable"
    lower = ("edge_loss", "train_edge_loss", "geometry.chamfer")
    higher = {**HIGHER_IS_BETTER, **dict.fromkeys(lower, False),
              "geometry.fscore@0.616": True, "geometry.normal_consistency": True,
              "psnr_covisible": True}[key]  # fmt: skip
    return "better" if (lo > 0) == higher else "worse"


def mechanism(groups: dict[tuple, list[dict]], order: list[tuple]) -> list[str]:
    """The edge term's mechanism: L_edge on training views (where it trains) and on held-out
    views, per method, mean ± sd over seeds; 3DGS's is computed alike, without gradient."""
    rows = []
    for key in order:
        tr = _values(groups[key], "train_edge_loss")
        te = _values(groups[key], "edge_loss")
        if not tr and not te:
            continue
        cells = [_mean_sd(v) if v else "–" for v in (tr, te)]
        rows.append(f"| {' | '.join(key)} | {cells[0]} | {cells[1]} |")
    if not rows:
        return []
    head = ["L_edge where the term trains and on new views (mean ± sd over seeds, (runs)):", "",
            "| scene | config | method | iter | training views | held-out views |",
            "|---|---|---|---|---|---|"]  # fmt: skip
    return head + rows


PAPER_GAIN_DB = 0.10  # the SharpSplat paper's smallest reported PSNR gain


def seeds_for_half_width(sd_a: float, sd_b: float, h: float, most: int = 100_000) -> int:
    """The fewest seeds n per side (n >= 2) for which Welch's 95 % interval of the difference
    of two means, with these seed sds, has half-width <= h: t(0.975, df) sqrt((sd_a^2 +
    sd_b^2) / n) with the Welch-Satterthwaite df of n runs a side. ``most`` if none below it
    does (or h <= 0 with spread)."""
    from scipy.stats import t

    v = sd_a * sd_a + sd_b * sd_b
    if v == 0:
        return 2
    if h <= 0:
        return most
    w4 = sd_a**4 + sd_b**4
    # start from the normal approximation's n, which t can only raise
    n = max(2, math.ceil((1.96 / h) ** 2 * v))
    while n < most:
        df = (n - 1) * v * v / w4
        if t.ppf(0.975, df) * math.sqrt(v / n) <= h:
            return n
        n += 1
    return most


def resolution(groups: dict[tuple, list[dict]], order: list[tuple]) -> list[str]:
    """How small an effect each method − 3DGS comparison can resolve: per scene, engine and
    budget, PSNR and edge PSNR's seed sd on each side, the half-width of the 95 % interval of
    the difference of means now (Welch), and the seeds per method an interval of
    +-PAPER_GAIN_DB would need at these spreads (`seeds_for_half_width`: a planning figure,
    not a result)."""
    rows = []
    for sc, config, method, it in order:
        ref = (sc, config, "3dgs", it)
        if method == "3dgs" or ref not in groups:
            continue
        for k, label in (("psnr", "PSNR"), ("edge_psnr", "edge PSNR")):
            a, b = _values(groups[(sc, config, method, it)], k), _values(groups[ref], k)
            if len(a) < 2 or len(b) < 2:
                continue
            sa, sb = statistics.stdev(a), statistics.stdev(b)
            lo, hi = _welch_ci(a, b)
            need = seeds_for_half_width(sa, sb, PAPER_GAIN_DB)
            rows.append(f"| {sc} | {config} | {method} | {it} | {label} | {len(a)}/{len(b)} | "
                        f"{sa:.2f} / {sb:.2f} | {_num((hi - lo) / 2, '.2f')} | {need} |")  # fmt: skip
    if not rows:
        return []
    head = [f"Resolution: what each method − 3DGS comparison can tell apart (seed sd of each side, "
            f"the 95 % interval's half-width now, Welch, and the seeds per method for a "
            f"±{PAPER_GAIN_DB:.2f} dB interval, the paper's smallest gain, at these spreads):", "",
            "| scene | config | method | iter | metric | seeds | sd A / 3DGS | ± now (dB) | seeds for "
            f"±{PAPER_GAIN_DB:.2f} dB |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    return head + rows


SD_GOAL_DB = 0.3  # the stable-engine issue's target for the seed sd of the mean test PSNR
GAP_GOAL_DB = 6.0  # ... and no test view further than this below its run's mean (no veil)


def stability_rows(groups: dict[tuple, list[dict]], order: list[tuple]) -> list[str]:
    """The stable engine's targets per group of three runs or more at its final budget: the
    seed sd of the mean test PSNR with its 95 % interval (chi-square, `sd_interval`) against
    SD_GOAL_DB, read as "met" / "not met" only when the interval lies on one side, and the
    worst view's gap against GAP_GOAL_DB (a largest value over the runs: no interval). A group
    trained on several preparations of its scene gets one row per preparation."""
    from sharpsplat.experiments.seed_stats import sd_interval

    parts = []  # (key, label, runs): a group from several preparations, one part per
    for key in order:  # preparation (another SfM reconstruction is not seed noise)
        if not key[3].isdigit():
            continue
        by_sha: dict[str | None, list[dict]] = {}
        for r in groups[key]:
            by_sha.setdefault(r.get("scene_sha"), []).append(r)
        for sha, runs in sorted(by_sha.items(), key=lambda kv: kv[0] or ""):
            tag = "" if len(by_sha) == 1 else f" (SfM {sha[:8] if sha else 'unrecorded'})"
            if len(runs) >= 3:
                parts.append((key, tag, runs))
    rows = []
    for key, tag, runs in parts:
        s, lo, hi = sd_interval(_values(runs, "psnr"))
        if hi <= SD_GOAL_DB:
            sd_v = "met"
        elif lo > SD_GOAL_DB:
            sd_v = "not met"
        else:
            side = "≤" if s <= SD_GOAL_DB else ">"
            sd_v = f"not resolved (sd {side} {SD_GOAL_DB:g})"
        gap = _stats(runs)["worst_gap"]
        gap_v = "met" if gap <= GAP_GOAL_DB else "not met"
        rows.append(f"| {key[0]} | {key[1]}{tag} | {key[2]} | {key[3]} | {len(runs)} | "
                    f"{s:.2f} [{lo:.2f}, {hi:.2f}] | {sd_v} | {gap:.1f} | {gap_v} |")  # fmt: skip
    if not rows:
        return []
    head = [f"Stability (the stable engine's targets: seed sd of the mean test PSNR ≤ "
            f"{SD_GOAL_DB:g} dB, read from its 95 % interval; no test view more than "
            f"{GAP_GOAL_DB:g} dB below its run's mean), groups of three runs or more:", "",
            "| scene | config | method | iter | runs | PSNR sd [95 % CI] | sd target | worst gap "
            "(dB) | gap target |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    return head + rows


def headline_rows(groups: dict[tuple, list[dict]]) -> list[str]:
    """The paper's protocol at a glance (the README's table): per scene on its stable engine
    (`_SCENE_CONFIGS`) and each final budget both methods reached, the runs a side, test PSNR
    (mean ± seed sd), SharpSplat − 3DGS in PSNR and edge PSNR with Welch 95 % intervals and
    verdicts, and the held-out L_edge's relative change; 3DGS's runs on SharpSplat's
    reconstruction where it can (`same_reconstruction`)."""
    rows = []
    for sc, config in _SCENE_CONFIGS:
        budgets = sorted(
            {k[3] for k in groups if k[:2] == (sc, config) and k[3].isdigit()}, key=int
        )
        for it in budgets:
            a_runs = groups.get((sc, config, "sharpsplat", it))
            b_runs = groups.get((sc, config, "3dgs", it))
            if not a_runs or not b_runs:
                continue
            b_runs, limited = same_reconstruction(a_runs, b_runs)
            cells = []
            for k in ("psnr", "edge_psnr"):
                a, b = _values(a_runs, k), _values(b_runs, k)
                if not a or not b:  # results stored before the metric existed
                    cells.append("–")
                    continue
                lo, hi = _welch_ci(a, b) if len(a) > 1 and len(b) > 1 else (math.nan, math.nan)
                d = statistics.fmean(a) - statistics.fmean(b)
                v = verdict(k, lo, hi) if not math.isnan(lo) else "one run on a side"
                cells.append(f"{d:+.2f} {_ci_cell(lo, hi, '.2f')} {v}".replace(" – ", " "))
            la, lb = _values(a_runs, "edge_loss"), _values(b_runs, "edge_loss")
            led = (
                f"{100 * (statistics.fmean(la) / statistics.fmean(lb) - 1):+.0f} %"
                if la and lb
                else "–"
            )
            sa, sb = _stats(a_runs), _stats(b_runs)
            psnr = [f"{x['psnr']:.2f}" + ("" if math.isnan(x["psnr_sd"]) else f" ± {x['psnr_sd']:.2f}")
                    for x in (sb, sa)]  # fmt: skip
            mark = " †" if limited else ""
            rows.append(f"| {sc} | {config} | {it} | {sa['n']}/{sb['n']}{mark} | {psnr[0]} | {psnr[1]} | "
                        f"{cells[0]} | {cells[1]} | {led} |")  # fmt: skip
    if not rows:
        return []
    return ["The paper's protocol at a glance (each scene on its stable engine; SharpSplat = "
            "λ_edge 0.01, the paper's image-wide term; Welch 95 % intervals over seeds; †: 3DGS's "
            "runs on SharpSplat's reconstruction only):", "",
            "| scene | engine | iter | seeds | 3DGS PSNR | SharpSplat PSNR | Δ PSNR [95 % CI] | "
            "Δ edge PSNR [95 % CI] | held-out L_edge |",
            "|---|---|---|---|---|---|---|---|---|", *rows]  # fmt: skip


# The goal the method is held to (docs/evaluation.md, "At a glance, and the goal"): against 3DGS on the same
# engine and budget, edge-band MSE at least 10 % lower, i.e. edge PSNR up by 10 log10(1 / 0.9)
# dB with its interval above zero; GMSD better; PSNR, SSIM and LPIPS not worse. Variants at
# their default lambda_edge only (the sweep's other lambdas are not candidates).
GOAL_EDGE_DB = 10 * math.log10(1 / 0.9)
GOAL_VARIANTS = ("sharpsplat", "sharpsplat-building", "sharpsplat-edgedens")
_GOAL_NOT_WORSE = (("psnr", "PSNR"), ("ssim", "SSIM"), ("lpips", "LPIPS"))


def same_reconstruction(a_runs: list[dict], b_runs: list[dict]) -> tuple[list[dict], bool]:
    """``b_runs`` limited to the reconstruction (``scene_sha``, or none recorded) all of
    ``a_runs`` share, where two or more of them are on it and some are not -> (runs, whether
    limited); else all of ``b_runs``. Two preparations of a scene give other SfM points, which
    can move held-out PSNR as much as a method does (entry-P10's 3DGS at 2000: 22.66 ± 0.27 dB
    on one, 22.14 ± 0.12 on the other), so a comparison should not mix them where it need not."""
    shas = {r.get("scene_sha") for r in a_runs}  # None: stored before it was recorded
    if len(shas) == 1:  # (as the paired table: the same fingerprint, or neither recorded)
        same = [r for r in b_runs if r.get("scene_sha") in shas]
        if 2 <= len(same) < len(b_runs):
            return same, True
    return b_runs, False


def goal_rows(groups: dict[tuple, list[dict]], order: list[tuple]) -> list[str]:
    """Each default-lambda variant against 3DGS of its engine at each final budget with two
    seeds or more a side (Welch, as the report's main table; 3DGS's runs on the variant's
    reconstruction where it has two or more there: `same_reconstruction`), checked against the
    goal; then one line per scene saying whether any variant meets it at any budget."""
    rows, met_by_scene = [], {}
    for sc, config, method, it in order:
        ref = (sc, config, "3dgs", it)
        if method not in GOAL_VARIANTS or not it.isdigit() or ref not in groups:
            continue
        a_runs = groups[(sc, config, method, it)]
        b_runs, limited = same_reconstruction(a_runs, groups[ref])
        keys = (("edge_psnr", "edge PSNR"), ("gmsd", "GMSD"))
        sides = {k: (_values(a_runs, k), _values(b_runs, k)) for k, _ in keys}
        if any(len(a) < 2 or len(b) < 2 for a, b in sides.values()):
            continue
        cells, missed = [], []
        for k, label in keys:
            a, b = sides[k]
            lo, hi = _welch_ci(a, b)
            d = statistics.fmean(a) - statistics.fmean(b)
            cells.append(f"{d:+.3f} {_ci_cell(lo, hi, '.3f')}")
            if verdict(k, lo, hi) != "better":
                missed.append(f"{label} not better")
            elif k == "edge_psnr" and d < GOAL_EDGE_DB:
                missed.append(f"edge PSNR +{d:.2f} < +{GOAL_EDGE_DB:.2f} dB")
        worse = []
        for k, label in _GOAL_NOT_WORSE:
            a, b = _values(a_runs, k), _values(b_runs, k)
            if a and b and verdict(k, *_welch_ci(a, b)) == "worse":
                worse.append(label)
        if worse:
            missed.append(", ".join(worse) + " worse")
        n = f"{len(sides['edge_psnr'][0])}/{len(sides['edge_psnr'][1])}" + (" †" if limited else "")
        status = "met" if not missed else "not met: " + "; ".join(missed)
        met_by_scene.setdefault(sc, []).append((not missed, f"{config}/{method} @ {it}"))
        rows.append(f"| {sc} | {config} | {method} | {it} | {n} | {cells[0]} | {cells[1]} | "
                    f"{', '.join(worse) or 'none'} | {status} |")  # fmt: skip
    if not rows:
        return []
    head = [f"The goal (each default-λ variant against 3DGS of its engine, Welch 95 % intervals, "
            f"two seeds or more a side): edge PSNR better by at least +{GOAL_EDGE_DB:.2f} dB (10 % "
            f"lower edge-band MSE) with its interval above zero, GMSD better, PSNR, SSIM and "
            f"LPIPS not worse (†: 3DGS's runs on the variant's reconstruction only):", "",
            "| scene | config | method | iter | seeds | Δ edge PSNR [95 % CI] | Δ GMSD [95 % CI] | "
            "worse on | goal |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    summary = ["", "Per scene: " + "; ".join(
        f"{sc} " + (f"met by {', '.join(w for ok, w in v if ok)}" if any(ok for ok, _ in v)
                    else f"not met ({len(v)} comparison{'s' if len(v) > 1 else ''})")
        for sc, v in met_by_scene.items())]  # fmt: skip
    return head + rows + summary


def mechanism_figure(pairs: list[tuple[str, str, str]], iteration: int, out: Path) -> Path:
    """The mechanism as a picture: L_edge of 3DGS and of a method, each seed a line from its
    3DGS run to its run with the edge term (same scene, configuration, seed), on training views
    (left, where the term trains) and held-out views (right). ``pairs``: (scene, config,
    method) groups of stored results at ``iteration``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[tuple, dict[int, dict]] = {}
    for r in load_results(None):
        if _iter_label(r) == str(iteration):
            groups.setdefault((r["scene"], r["config"], r["method"]), {})[r["seed"]] = r
    fig, axes = plt.subplots(1, 2, figsize=(3.2 + 1.6 * len(pairs), 3.6), sharey=False)
    labels = []
    for col, (sc, config, method) in enumerate(pairs):
        base, other = groups.get((sc, config, "3dgs"), {}), groups.get((sc, config, method), {})
        seeds = sorted(set(base) & set(other))
        if not seeds:
            raise SystemExit(f"no seed has both {sc}/{config}/3dgs and /{method} at {iteration}")
        labels.append(f"{sc}\n{config}\n{method} ({len(seeds)})")
        for ax, key in zip(axes, ("train_edge_loss", "edge_loss"), strict=True):
            drawn = 0
            for seed in seeds:
                ys = [_value(base[seed], key), _value(other[seed], key)]
                if None in ys:
                    continue
                xs = [col - 0.15, col + 0.15]
                ax.plot(xs, ys, color="0.6", lw=0.8, zorder=1)
                ax.scatter(xs, ys, c=["0.35", "tab:red"], s=14, zorder=2)
                drawn += 1
            if not drawn:  # results older than the value (their run folders are gone)
                ax.annotate("not stored", (col, 0.5), xycoords=("data", "axes fraction"),
                            ha="center", fontsize=7, color="0.4")  # fmt: skip
    for ax, title in zip(axes, ("training views (the term trains here)", "held-out views"),
                         strict=True):  # fmt: skip
        ax.set_xticks(range(len(pairs)), labels, fontsize=7)
        ax.set_xlim(-0.5, len(pairs) - 0.5)
        ax.set_title(title, fontsize=9)
        ax.set_ylabel("L_edge (mean |Sobel(render) − E_SAM|)", fontsize=8)
        ax.tick_params(axis="y", labelsize=7)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"L_edge per seed, 3DGS (grey) → with the edge term (red), {iteration} its",
                 fontsize=9)  # fmt: skip
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


# the methods that differ from SharpSplat only in lambda_edge (the sweep's points)
SWEEP_METHODS = ("sharpsplat-l0.001", "sharpsplat", "sharpsplat-l0.1")
SWEEP_KEYS = (("edge_psnr", "edge PSNR (dB)"), ("psnr", "PSNR (dB)"),
              ("edge_loss", "held-out L_edge"))  # fmt: skip


def sweep_runs(
    scene: str, config: str, iteration: int
) -> tuple[str | None, dict[str, dict[int, dict]]]:
    """The results the sweep figure compares, by method and seed, and the scene fingerprint
    they were limited to. The sweep's own runs (the lambdas other than the default) fix the
    reconstruction when they share one: the other methods then count only runs on it, so no
    difference mixes two sets of SfM points (fountain-P11's lambda-0.01 seeds 1-5 trained on
    another preparation than its sweep)."""
    recs = [
        r for r in load_results(scene) if r["config"] == config and _iter_label(r) == str(iteration)
    ]
    shas = {
        r.get("scene_sha")
        for r in recs
        if r["method"] in SWEEP_METHODS and r["method"] != "sharpsplat"
    }
    sha = next(iter(shas)) if len(shas) == 1 else None
    by_method: dict[str, dict[int, dict]] = {}
    for r in recs:
        if sha is None or r.get("scene_sha") == sha:
            by_method.setdefault(r["method"], {})[r["seed"]] = r
    return sha, by_method


def sweep_figure(scene: str, config: str, iteration: int, out: Path) -> Path:
    """Edge-band error, PSNR and held-out L_edge against lambda_edge: each lambda's mean minus
    3DGS's, with the report's 95 % interval (Welch, seeds as independent samples), log-scale
    lambda. A point with fewer than 2 seeds a side is drawn without an interval. Where the
    sweep's runs share one scene fingerprint, only runs with it are used."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sha, by_method = sweep_runs(scene, config, iteration)
    base = by_method.get("3dgs", {})
    fig, axes = plt.subplots(1, len(SWEEP_KEYS), figsize=(3.3 * len(SWEEP_KEYS), 3.2))
    drawn = 0
    for ax, (key, label) in zip(axes, SWEEP_KEYS, strict=True):
        for method in SWEEP_METHODS:
            runs = by_method.get(method, {})
            a, b = _values(list(runs.values()), key), _values(list(base.values()), key)
            if not a or not b:
                continue
            lam = next(iter(runs.values()))["lambda_edge"]
            m = statistics.fmean(a) - statistics.fmean(b)
            lo, hi = _welch_ci(a, b)
            err = None if math.isnan(lo) else [[m - lo], [hi - m]]
            ax.errorbar([lam], [m], yerr=err, fmt="o", color="tab:red", capsize=3)
            ax.annotate(f"{len(a)}/{len(b)}", (lam, m), textcoords="offset points",
                        xytext=(5, 3), fontsize=7)  # fmt: skip
            drawn += 1
        ax.axhline(0, color="0.5", lw=0.8)
        ax.set_xscale("log")
        ax.set_xlabel("λ_edge", fontsize=8)
        ax.set_title(f"{label}: − 3DGS", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    if not drawn:
        raise SystemExit(f"no sweep method of {scene}/{config} with 3DGS beside it at {iteration}")
    on = f"; scene {sha}" if sha else ""
    fig.suptitle(f"{scene}, {config}, {iteration} its: mean − 3DGS's (95 % CI, Welch; seeds "
                 f"method/3DGS beside{on})", fontsize=9)  # fmt: skip
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


def geometry_table(groups: dict[tuple, list[dict]], order: list[tuple]) -> list[str]:
    """The meshes against the ground truth, mean ± sd over the runs that have geometry."""
    keys = [k for k, _ in REPORT_METRICS if k.startswith("geometry.")]
    rows = []
    for key in order:
        cols = [_values(groups[key], k) for k in keys]
        if not any(cols):
            continue
        cells = [_mean_sd(v) if v else "–" for v in cols]
        rows.append(f"| {' | '.join(key)} | " + " | ".join(cells) + " |")
    if not rows:
        return []
    labels = [label for k, label in REPORT_METRICS if k.startswith("geometry.")]
    head = ["Meshes (`sharpsplat mesh` defaults) against the town's ground-truth buildings "
            "(mean ± sd, (runs)):", "",
            "| scene | config | method | iter | " + " | ".join(labels) + " |",
            "|---|---|---|---|" + "---|" * len(labels)]  # fmt: skip
    return head + rows


def _phase_l1(curve: dict, lo: int, hi: int) -> float | None:
    """Mean training L1 of a stored curve over steps (lo, hi]."""
    w = curve["window"]
    vals = [v for v in curve["l1"][lo // w : hi // w] if v is not None]
    return statistics.fmean(vals) if vals else None


def paired_ci(diffs: list[float]) -> tuple[float, float, float]:
    """(mean, 95 % CI low, high) of paired differences: `seed_stats.paired`."""
    from sharpsplat.experiments.seed_stats import paired

    return paired(diffs)


def paired_rows(a: list[dict], b: list[dict], head: str, check: list | None = None) -> list[str]:
    """Table rows (``head`` = its first cells) for A − B over the seeds that both ran on the
    same reconstruction: a pair shares the seed's initial points and view order. Beside the
    paired interval, Welch's on the same runs (the two sides as independent samples, as
    `compare` reads seeds), with its verdict where the two disagree: a pair's shared start
    narrows the paired interval only as far as the two runs stay correlated. ``check`` (if
    given) collects per metric (Pearson r of the pairs, paired verdict, Welch verdict).
    Nothing below two pairs."""
    from sharpsplat.experiments.seed_stats import correlation

    by_seed = {(r["seed"], r.get("scene_sha")): r for r in b}
    pairs = [(r, by_seed[(r["seed"], r.get("scene_sha"))]) for r in a
             if (r["seed"], r.get("scene_sha")) in by_seed]  # fmt: skip
    if len(pairs) < 2:
        return []
    rows = []
    for k, label in REPORT_METRICS:
        va, vb = [], []
        for ra, rb in pairs:
            x, y = _finite(ra, k), _finite(rb, k)
            if x is not None and y is not None:
                va.append(x)
                vb.append(y)
        if len(va) < 2:
            continue
        m, lo, hi = paired_ci([x - y for x, y in zip(va, vb, strict=True)])
        wlo, whi = _welch_ci(va, vb)
        v, wv = verdict(k, lo, hi), verdict(k, wlo, whi)
        if check is not None:
            check.append((correlation(va, vb), v, wv))
        welch_cell = _ci_cell(wlo, whi) + (f" {wv}" if wv != v else "")
        rows.append(f"{head} {len(va)} | {label} | {m:+.4g} | [{lo:+.4g}, {hi:+.4g}] | {v} | "
                    f"{welch_cell} |")  # fmt: skip
    return rows


def pairing_check(check: list) -> list[str]:
    """One paragraph on whether pairing by seed pays: the median correlation of the paired
    runs over every (comparison, metric) with three pairs or more, and how many verdicts the
    two tests disagree on."""
    rs = sorted(r for r, _, _ in check if not math.isnan(r))
    if not rs:
        return []
    q = statistics.quantiles(rs, n=4) if len(rs) > 1 else [rs[0]] * 3
    differ = sum(v != wv for _, v, wv in check)
    return [f"Pairing check: the paired runs' correlation (Pearson r of A's and B's values over "
            f"the pairs, {len(rs)} comparison-metric cells with three pairs or more) has median "
            f"{q[1]:+.2f} (quartiles {q[0]:+.2f}, {q[2]:+.2f}). Where it is near zero a seed's "
            f"shared start does not carry to the scores, and Welch's interval (more degrees of "
            f"freedom) reads the same runs as well. The two tests' verdicts differ on {differ} "
            f"of {len(check)} rows (marked in the Welch column): a verdict that rests on one "
            f"test alone is a weak one."]  # fmt: skip


def curve_table(groups: dict[tuple, list[dict]], order: list[tuple]) -> list[str]:
    """Training-view photometric L1 of each method against 3DGS of the same configuration and
    seed, per phase of training: the relative difference (%), mean and 95 % interval over
    seeds. A term that fights the photometric loss shows as a positive difference."""
    blocks: dict[tuple[int, ...], list[str]] = {}  # phase bounds -> rows
    for key in order:
        sc, config, method, it = key
        base = groups.get((sc, config, "3dgs", it))
        if method == "3dgs" or base is None:
            continue
        base_by_seed = {r["seed"]: r for r in base if r.get("train_curve")}
        pairs = [(r["train_curve"], base_by_seed[r["seed"]]["train_curve"])
                 for r in groups[key] if r.get("train_curve") and r["seed"] in base_by_seed]  # fmt: skip
        if not pairs:
            continue
        end = min(len(c["l1"]) * c["window"] for pair in pairs for c in pair)
        bounds = tuple(b for b in CURVE_PHASES if b < end) + (end,)
        cells = []
        for lo, hi in zip(bounds, bounds[1:], strict=False):
            diffs = []
            for a, b in pairs:
                va, vb = _phase_l1(a, lo, hi), _phase_l1(b, lo, hi)
                if va is not None and vb:
                    diffs.append(100 * (va - vb) / vb)
            m, clo, chi = paired_ci(diffs)
            cells.append(f"{m:+.2f} {_ci_cell(clo, chi, '.2f')}")
        row = f"| {sc} | {it} | {config}/{method} − {config}/3dgs | {len(pairs)} | "
        blocks.setdefault(bounds, []).append(row + " | ".join(cells) + " |")
    if not blocks:
        return []
    lines = ["Training-view photometric L1, method − 3DGS of the same seed, relative (%), mean "
             "[95 % CI] per phase of training (steps); positive = the method fits the training "
             "photos worse there:"]  # fmt: skip
    for bounds, rows in blocks.items():
        phases = [f"{lo}–{hi}" for lo, hi in zip(bounds, bounds[1:], strict=False)]
        lines += ["", "| scene | iter | A − B | seeds | " + " | ".join(phases) + " |",
                  "|---|---|---|---|" + "---|" * len(phases), *rows]  # fmt: skip
    return lines


def reconstructions(recs: list[dict]) -> list[str]:
    """Report lines for each scene whose results come from more than one preparation (scene
    fingerprints), or partly from results stored before fingerprints were recorded."""
    lines = []
    for sc in sorted({r["scene"] for r in recs}):
        shas, unknown = fingerprints_of([r for r in recs if r["scene"] == sc])
        if len(shas) > 1:
            parts = ", ".join(f"{sha} ({n})" for sha, n in sorted(shas.items()))
            lines.append(f"- {sc}: results from {len(shas)} different preparations of the "
                         f"scene (SfM points differ between them): {parts}")  # fmt: skip
        elif shas and unknown:
            lines.append(f"- {sc}: {unknown} results stored before the scene fingerprint was "
                         f"recorded; {sum(shas.values())} from scene {next(iter(shas))}")  # fmt: skip
    return ["", "Reconstructions:", *lines] if lines else []


# What the issues ask the protocol for (docs/evaluation.md), counted by `plan`:
# (scene, configuration, method, iterations, seeds (a count n = seeds 1..n, or the seeds
# themselves), why). Each scene's configuration is its
# stable engine (the town's shell keeps its horizon from veiling views; the facades and the
# flight did not need one).
_SCENE_CONFIGS = (("town96", "nearcam-far"), ("entry-P10", "nearcam"),
                  ("fountain-P11", "nearcam"), ("sheffield", "nearcam"))  # fmt: skip
TARGETS: tuple[tuple[str, str, str, int, int | tuple[int, ...], str], ...] = (
    *((sc, cf, m, 7000, 5, "paper protocol") for sc, cf in _SCENE_CONFIGS
      for m in ("3dgs", "sharpsplat")),
    *(("town96", "nearcam-far", m, 15000, 3, "paper protocol") for m in ("3dgs", "sharpsplat")),
    # the sweep on one recorded reconstruction beside 3DGS's same seeds: the town's seeds 2-4
    # (its seed 1 has no fingerprint), fountain-P11's 6-8 (the one-thread preparation, so
    # lambda 0.01 runs there again: its seeds 1-5 trained on another)
    *(("town96", "nearcam-far", m, 7000, (2, 3, 4), "λ_edge sweep")
      for m in ("sharpsplat-l0.001", "sharpsplat-l0.1")),
    *(("fountain-P11", "nearcam", m, 7000, (6, 7, 8), "λ_edge sweep") for m in SWEEP_METHODS),
    *(("town96", "2dgs-far", m, 7000, 5, "2DGS") for m in ("3dgs", "sharpsplat")),
    # Gaussian dropout against the same seeds without it, on the reconstructions recorded
    # since 2026-12-16 (fountain-P11's seeds 1-5 and the town's seed 1 trained on others)
    *(("fountain-P11", cf, "3dgs", 7000, (6, 7, 8, 9, 10), "dropout, paired")
      for cf in ("nearcam", "nearcam-drop")),
    ("town96", "nearcam-far-drop", "3dgs", 7000, (2, 3, 4), "dropout, paired"),
    # the densification window of a 2000-step run in a 7000-step one, against the same seeds
    # (the town against its seeds 2-4 on reconstruction f4bd41a66c172988; entry-P10 against
    # its 2000-step runs, having one 7000-step seed)
    ("fountain-P11", "nearcam-ds1000", "3dgs", 7000, (6, 7, 8, 9, 10), "densify stop, paired"),
    ("town96", "nearcam-far-ds1000", "3dgs", 7000, (2, 3, 4), "densify stop, paired"),
    ("entry-P10", "nearcam-ds1000", "3dgs", 7000, 5, "densify stop"),
    # the method on the short-window engine (the window that lifted fountain-P11's 3DGS by
    # 1.9 dB at 7000), paired with the 3DGS seeds above on the same reconstructions
    ("fountain-P11", "nearcam-ds1000", "sharpsplat", 7000, (6, 7, 8, 9, 10), "short window, method"),
    ("entry-P10", "nearcam-ds1000", "sharpsplat", 7000, 5, "short window, method"),
    # edge-aware densification, the one variant whose edge gain was resolved (on `nearcam`),
    # on the town's stable engine, with its count-matched controls (without and with the term)
    *(("town96", "nearcam-far", m, 2000, 5, "edge-aware densification")
      for m in ("sharpsplat-edgedens", "3dgs-g0.00016", "sharpsplat-g0.00016")),
    # ... and on the facades (the goal asks every scene), 3DGS beside it on the one-thread
    # reconstructions (seeds 6-10: seeds 1-5 came from earlier preparations)
    *((sc, "nearcam", m, 2000, (6, 7, 8, 9, 10), "edge-aware densification, facades")
      for sc in ("entry-P10", "fountain-P11") for m in ("3dgs", "sharpsplat-edgedens")),
    # ... at the paper's budget on the town, beside the paper's 3DGS and SharpSplat seeds 1-5,
    # then its count-matched control with the term (where the Gaussians go, not how many)
    *(("town96", "nearcam-far", m, 7000, 5, "edge-aware densification at 7000")
      for m in ("sharpsplat-edgedens", "sharpsplat-g0.00016")),
    # the building-only edge term on the town's stable engine (its 5 seeds at 2000 ran on
    # `nearcam`), at 2000 and at the paper's budget
    *(("town96", "nearcam-far", "sharpsplat-building", it, 5, "building-only term")
      for it in (2000, 7000)),
    # MCMC (a fixed growth, nothing pruned) on the facades, where the default strategy's seeds
    # spread by 0.3-0.7 dB: against nearcam's 3DGS seeds 6-10 on the same reconstructions
    *((sc, "mcmc", "3dgs", 2000, (6, 7, 8, 9, 10), "MCMC, facades")
      for sc in ("fountain-P11", "entry-P10")),
)  # fmt: skip


def _wall_estimate(
    recs: list[dict], scene: str, config: str, iterations: int, machine: str | None = None
) -> float | None:
    """Median recorded training time of a finished run like this one: the same configuration
    first (any method: the edge term costs a few per cent), else the same scene and primitive;
    of those, the runs recorded on this CPU model (``machine``, default this one's) where there
    are any (other CPUs, and older code, ran at other speeds). Recorded on a shared machine,
    mostly as 1-thread jobs two at a time: a rough guide."""
    if machine is None:
        from sharpsplat.extensions import cpu_model

        machine = cpu_model()
    prim = CONFIGS[config].get("primitive", "3dgs")
    for same in (lambda r: r["config"] == config,
                 lambda r: CONFIGS.get(r["config"], {}).get("primitive", "3dgs") == prim):  # fmt: skip
        runs = [r for r in recs
                if r["scene"] == scene and _iter_label(r) == str(iterations)
                and r.get("train_wall_s") and same(r)]  # fmt: skip
        here = [r for r in runs if r.get("machine") == machine]
        if runs:
            return statistics.median(r["train_wall_s"] for r in here or runs)
    return None


def _scaled_estimate(
    recs: list[dict], scene: str, config: str, iterations: int, machine: str | None = None
) -> float | None:
    """For a budget no run of this kind has finished: the configuration's own time at the
    longest shorter budget it has finished, times the median ratio of the two budgets' times
    over the scene's configurations that finished both (later steps cost more than early ones:
    the model grows, so the ratio is not the steps'). None where either is missing."""
    shorter = sorted({r["iteration"] for r in recs if r["scene"] == scene and r["config"] == config
                      and _iter_label(r) == str(r["iteration"]) and r["iteration"] < iterations
                      and r.get("train_wall_s")})  # fmt: skip
    if not shorter:
        return None
    if machine is None:  # once, not in every _wall_estimate below
        from sharpsplat.extensions import cpu_model

        machine = cpu_model()
    b = shorter[-1]
    base = _wall_estimate(recs, scene, config, b, machine)
    ratios = []
    for c in sorted({r["config"] for r in recs if r["scene"] == scene and r["config"] != config}):
        mine = [r for r in recs if r["scene"] == scene and r["config"] == c]
        long_, short = (
            _wall_estimate(mine, scene, c, iterations, machine),
            _wall_estimate(mine, scene, c, b, machine),
        )
        if long_ and short:
            ratios.append(long_ / short)
    return base * statistics.median(ratios) if base and ratios else None


def _target_status(
    recs: list[dict],
    roots: list[Path],
    sc: str,
    config: str,
    method: str,
    iters: int,
    n: int | tuple[int, ...],
    machine: str,
) -> tuple[list[int], list[int], dict[int, int], float | None, bool]:
    """One target's seeds, the missing ones, the newest checkpoint step of each missing seed's
    run folder under ``roots`` (left part-way), the recorded seconds a run takes on CPU model
    ``machine`` (or None), and whether those seconds are scaled from a shorter budget
    (`_scaled_estimate`) rather than recorded."""
    from sharpsplat.train.checkpoint import list_checkpoints

    done = {r["seed"] for r in recs if (r["scene"], r["config"], r["method"]) == (sc, config, method)
            and _iter_label(r) == str(iters)}  # fmt: skip
    seeds = list(range(1, n + 1)) if isinstance(n, int) else list(n)
    missing = [s for s in seeds if s not in done]
    part = {}
    for s in missing:
        run = find_run(roots, sc, config, method, iters, s)
        steps = [st for st, _ in list_checkpoints(run)] if run else []
        if steps:
            part[s] = max(steps)
    wall = _wall_estimate(recs, sc, config, iters, machine)
    scaled = False
    if wall is None:
        wall = _scaled_estimate(recs, sc, config, iters, machine)
        scaled = wall is not None
    return seeds, missing, part, wall, scaled


def plan(roots: list[Path], scene: str | None = None) -> str:
    """The TARGETS' finished and missing seeds, the runs left part-way under ``roots`` (their
    newest checkpoint: `run` goes on from it), the recorded time a run takes, the core-hours
    still needed and the command for each group."""
    from sharpsplat.extensions import cpu_model

    recs, cpu = load_results(scene), cpu_model()
    lines = [
        "| scene | config | method | iter | for | done | missing seeds | part-way (step) | h per run | core-h left |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    commands, total, runs_left, unknown, any_scaled = [], 0.0, 0, 0, False
    for sc, config, method, iters, n, why in TARGETS:
        if scene and sc != scene:
            continue
        seeds, missing, part, wall, scaled = _target_status(
            recs, roots, sc, config, method, iters, n, cpu
        )
        any_scaled |= scaled and bool(missing)
        left = sum(1 - part.get(s, 0) / iters for s in missing)
        runs_left += len(missing)
        if wall is None:
            unknown += len(missing)
        else:
            total += wall * left
        lines.append(
            f"| {sc} | {config} | {method} | {iters} | {why} | {len(seeds) - len(missing)}/{len(seeds)} | "
            f"{','.join(map(str, missing)) or '-'} | "
            f"{', '.join(f'{s} ({st})' for s, st in part.items()) or '-'} | "
            f"{'?' if wall is None else ('≈' if scaled else '') + f'{wall / 3600:.2f}'} | "
            f"{'-' if not missing else '?' if wall is None else f'{wall * left / 3600:.1f}'} |"
        )
        if missing:
            commands.append(f"python benchmarks/protocol.py run --scene {sc} --config {config} "
                            f"--method {method} --seeds {','.join(map(str, missing))} --iterations {iters}")  # fmt: skip
    lines += [
        "",
        f"{runs_left} runs missing: about {total / 3600:.0f} core-hours at the recorded times"
        + (
            " (≈: scaled from the configuration's shorter budget by the ratio of the scene's "
            "other configurations that ran both)"
            if any_scaled
            else ""
        )
        + (
            f", plus {unknown} runs with no finished run of their kind to time them by"
            if unknown
            else ""
        )
        + " (recorded as 1-thread jobs on a shared 2-core machine; a part-way run counts the steps"
        " it has left at the run's average rate; later steps are slower than early ones).",
    ]
    if commands:
        lines += [
            "",
            "Commands (one job per core: OMP_NUM_THREADS=1):",
            *(f"    {c}" for c in commands),
        ]
    return "\n".join(lines)


def work_queue(
    roots: list[Path], scene: str | None = None, purpose: str | None = None
) -> list[dict]:
    """The plan's missing runs, one per seed, in the order `work` starts them: runs left
    part-way first (their checkpoints live on this machine only), then the TARGETS' blocks
    (same scene, budget and purpose) as listed, each seed by seed with all of the block's
    methods and configurations at that seed, so that pairs finish together. ``hours`` is what
    a run still needs at its kind's recorded time (None: no finished run to time it by)."""
    from sharpsplat.extensions import cpu_model

    recs, cpu = load_results(scene), cpu_model()
    items = []
    blocks: dict[tuple, int] = {}
    for t, (sc, config, method, iters, n, why) in enumerate(TARGETS):
        if (scene and sc != scene) or (purpose and purpose not in why):
            continue
        block = blocks.setdefault((sc, iters, why), len(blocks))
        _, missing, part, wall, _ = _target_status(recs, roots, sc, config, method, iters, n, cpu)
        for seed in missing:
            step = part.get(seed, 0)
            items.append({"scene": sc, "config": config, "method": method, "iterations": iters,
                          "seed": seed, "why": why, "step": step,
                          "hours": None if wall is None else wall * (1 - step / iters) / 3600,
                          "_key": (0 if step else 1, block, seed, t)})  # fmt: skip
    items.sort(key=lambda it: it["_key"])
    for it in items:
        del it["_key"]
    return items


def _launch(item: dict) -> subprocess.Popen:
    """One `run` of one seed as a 1-thread child in its own session, logging to
    build/protocol/logs/."""
    import os

    name = "{scene}_{config}_{method}_it{iterations}_seed{seed}".format(**item)
    log_dir = BUILD / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(Path(__file__).resolve()), "run", "--scene", item["scene"],
           "--config", item["config"], "--method", item["method"], "--seeds", str(item["seed"]),
           "--iterations", str(item["iterations"])]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(log_dir / f"{name}.log", "ab") as log:
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=env, start_new_session=True)  # fmt: skip


def work(
    queue: list[dict],
    jobs: int,
    deadline: float | None,
    launch=_launch,
    poll: float = 10.0,
    grace: float = 180.0,
    say=None,
    busy=run_busy,
) -> dict[str, list[dict]]:
    """Run ``queue``'s runs ``jobs`` at a time (1-thread children) until it is done or
    ``deadline`` (a time.time()). A run whose recorded time does not fit before the deadline
    is left for later (a shorter one further on may fit); one never timed is started. At the
    deadline, or on Ctrl-C, the running children get SIGTERM: each saves a checkpoint and
    stops, and the next `work` or `run` goes on from it (``grace`` s to do so, then SIGKILL).
    A run another process trains now (``busy``: it holds the run's lock) is passed over.
    Returns the runs "finished", "stopped", "failed", "busy" and "left" (never started)."""
    import os
    import signal

    say = say or (
        lambda msg: print(f"[{time.strftime('%H:%M')}] {msg}", file=sys.stderr, flush=True)
    )

    def label(it: dict) -> str:
        return "{scene} {config} {method} seed {seed} at {iterations}".format(**it)

    todo, running = list(queue), []  # running: (item, process)
    out: dict[str, list[dict]] = {
        "finished": [],
        "stopped": [],
        "failed": [],
        "busy": [],
        "left": [],
    }

    def stop_all(why: str) -> None:
        for it, p in running:
            say(f"stopping {label(it)} ({why}): it saves a checkpoint")
            # the child's whole process group (its own session): a worker pool it forked
            # (the town's generator has one) would otherwise outlive it
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGTERM)
        end = time.time() + grace
        for it, p in running:
            try:
                p.wait(timeout=max(0.0, end - time.time()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
            out["stopped"].append(it)
        running.clear()

    try:
        while todo or running:
            for it, p in list(running):
                if p.poll() is not None:
                    running.remove((it, p))
                    ok = p.returncode == 0
                    out["finished" if ok else "failed"].append(it)
                    say(f"{'finished' if ok else f'failed (exit {p.returncode})'}: {label(it)}")
            left = None if deadline is None else (deadline - time.time()) / 3600
            if left is not None and left <= 0:
                stop_all("deadline")
                break
            while todo and len(running) < jobs:
                fits = [
                    it for it in todo if it["hours"] is None or left is None or it["hours"] <= left
                ]
                if not fits:
                    break
                it = fits[0]
                todo.remove(it)
                if busy(it):
                    say(f"passed over {label(it)}: another process trains it now")
                    out["busy"].append(it)
                    continue
                est = "never timed" if it["hours"] is None else f"about {it['hours']:.2f} h"
                where = f" from step {it['step']}" if it["step"] else ""
                say(f"start {label(it)}{where} ({est})")
                running.append((it, launch(it)))
            if not running:
                break  # nothing left that fits
            time.sleep(poll)
    except KeyboardInterrupt:
        stop_all("interrupted")
    out["left"] = todo
    return out


GLANCE_MARKS = (
    "<!-- protocol.py report --glance -->",
    "<!-- end of protocol.py report --glance -->",
)
GLANCE_DOCS = (REPO / "docs" / "evaluation.md", REPO / "README.md")  # both tables; the first's rows


def write_glance(glance: str, docs: tuple[Path, Path] = GLANCE_DOCS) -> list[Path]:
    """Put ``report --glance``'s text between the GLANCE_MARKS of docs/evaluation.md (both
    tables, as printed) and of the README (only the first table's rows: its prose is its own).

    Raises:
        ValueError: a file lacks the two markers (in this order); nothing is written then.
    """
    first = glance.split("\n\nThe goal")[0]
    bodies = (glance.strip(), "\n".join(ln for ln in first.splitlines() if ln.startswith("|")))
    start, end = GLANCE_MARKS
    texts = []
    for path, body in zip(docs, bodies, strict=True):
        s = path.read_text()
        i, j = s.find(start), s.find(end)
        if i < 0 or j < i:
            raise ValueError(f"{path}: no '{start}' ... '{end}' block to write the tables into")
        texts.append(s[: i + len(start)] + "\n" + body + "\n" + s[j:])
    from sharpsplat.atomic import atomic_write_text

    for path, text in zip(docs, texts, strict=True):
        atomic_write_text(path, text)
    return list(docs)


def report(scene: str | None, glance: bool = False) -> str:
    """The stored results aggregated (Markdown); ``glance``: only the protocol-at-a-glance and
    goal tables (docs/evaluation.md and the README copy them)."""
    recs = load_results(scene)
    groups: dict[tuple, list[dict]] = {}
    for r in recs:
        key = (r["scene"], r["config"], r["method"], _iter_label(r))
        groups.setdefault(key, []).append(r)
    order = sorted(groups, key=lambda k: (*k[:3], [int(x) for x in k[3].split("/")]))
    if glance:
        return "\n".join([*headline_rows(groups), "", *goal_rows(groups, order)])
    lines = [
        "| scene | config | method | iter | seeds | test PSNR | sd | worst gap | SSIM | LPIPS "
        "| edge PSNR | Gaussians | train s (median) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key in order:
        s = _stats(groups[key])
        lines.append(
            f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {s['n']} | {s['psnr']:.2f} | "
            f"{_num(s['psnr_sd'], '.2f')} | {s['worst_gap']:.1f} | {s['ssim']:.4f} | {s['lpips']:.4f} | "
            f"{s['edge_psnr']:.2f} | {s['gaussians']:.0f} | {s['wall_s']:.0f} |"
        )
    shown = sorted({k[0] for k in order})
    lines += ["", "Edge maps (E_SAM) from: " + "; ".join(
        f"{sc} {mask_source(sc)}" + (" (the town's exact building masks)" if mask_source(sc) == "scene"
                                     else " (whole image: no building masks)")
        for sc in shown if sc in SCENES)]  # fmt: skip
    lines += reconstructions(recs)
    if head := headline_rows(groups):
        lines += ["", *head]
    if goal := goal_rows(groups, order):
        lines += ["", *goal]
    lines += ["", "| scene | iter | A − B | seeds | metric | Δ (A − B) | 95 % CI | verdict |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    verdicts = []
    paired: list[str] = []  # the same comparisons over the seeds both sides ran
    check: list = []  # per paired row: (r, paired verdict, Welch verdict)
    for sc, config, method, it in order:
        group = groups[(sc, config, method, it)]
        refs = []
        if method != "3dgs":
            refs.append((sc, config, "3dgs", it))
        if config != REFERENCE_CONFIG:
            refs.append((sc, REFERENCE_CONFIG, method, it))
        refs += [(sc, config, m, it) for m in CONTROLS.get(method, ())]
        if config in PRIMITIVE_BASE:  # a primitive against the same engine with Gaussians
            refs.append((sc, PRIMITIVE_BASE[config], method, it))
        if config in CONFIG_BASE:
            refs.append((sc, CONFIG_BASE[config], method, it))
        if it.isdigit():  # a longer budget against each shorter one (2000; the paper's 7K, 15K)
            refs += [(sc, config, method, b) for b in ("2000", "7000") if int(b) < int(it)]
        for ref in refs:
            if ref not in groups:
                continue
            name = f"{config}/{method} − {ref[1]}/{ref[2]}"
            if ref[3] != it:
                name = f"{config}/{method} {it} − {ref[3]} iterations"
            by_verdict: dict[str, list[str]] = {}
            for k, label in REPORT_METRICS:
                a, b = _values(group, k), _values(groups[ref], k)
                if not a or not b:
                    continue
                lo, hi = _welch_ci(a, b)
                d = statistics.fmean(a) - statistics.fmean(b)
                v = verdict(k, lo, hi)
                by_verdict.setdefault(v, []).append(label)
                lines.append(f"| {sc} | {it} | {name} | {len(a)}/{len(b)} | {label} | {d:+.4g} | "
                             f"{_ci_cell(lo, hi)} | {v} |")  # fmt: skip
            parts = [f"{v}: {', '.join(m)}" for v, m in sorted(by_verdict.items())]
            verdicts.append(f"- {sc} @ {it}, {name}: " + "; ".join(parts))
            if ref[3] == it:
                paired += paired_rows(group, groups[ref], f"| {sc} | {it} | {name} |", check)
    lines += ["", "Verdicts (from the 95 % intervals, never from one run; each metric's interval "
              "on its own: with a dozen metrics per comparison, one of them outside zero now and "
              "then is what chance alone gives):", *verdicts]  # fmt: skip
    if paired:
        lines += ["", "Paired over seeds: the runs of A and B with the same seed on the same "
                  "reconstruction (scene fingerprint, or neither recorded), mean of the per-seed "
                  "differences with its 95 % interval (Student t, pairs − 1 degrees of freedom), "
                  "and Welch's interval on the same runs:",
                  "", "| scene | iter | A − B | pairs | metric | Δ (A − B) | 95 % CI | verdict "
                  "| Welch 95 % CI (same runs) |",
                  "|---|---|---|---|---|---|---|---|---|", *paired, "", *pairing_check(check)]  # fmt: skip
    lines += ["", *resolution(groups, order)]
    lines += ["", *stability_rows(groups, order)]
    lines += ["", *mechanism(groups, order), "", *curve_table(groups, order)]
    lines += ["", *geometry_table(groups, order)]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="train and score runs that have no result yet")
    r.add_argument("--scene", choices=sorted(SCENES), required=True)
    r.add_argument("--config", choices=sorted(CONFIGS), default="nearcam")
    r.add_argument("--method", choices=sorted(METHODS), default="3dgs")
    r.add_argument("--seeds", default="1,2,3,4,5")
    r.add_argument("--iterations", type=int, default=2000)
    r.add_argument(
        "--rerun", action="store_true",
        help="train runs that have a result again (e.g. to add what newer code scores, such "
        "as the mesh geometry); the new result replaces the old and keeps its test PSNR as "
        "previous_psnr",
    )  # fmt: skip
    p = sub.add_parser("report", help="aggregate the stored results")
    p.add_argument("--scene", choices=sorted(SCENES))
    p.add_argument("--glance", action="store_true",
                   help="only the protocol-at-a-glance and goal tables")  # fmt: skip
    p.add_argument("--write-docs", action="store_true",
                   help="with --glance: also write them into docs/evaluation.md and the README")  # fmt: skip
    q = sub.add_parser(
        "rescore", help="add the training-view L_edge and training curve to stored results"
    )
    q.add_argument("--scene", choices=sorted(SCENES))
    q.add_argument("--runs", type=Path, default=BUILD / "runs", help="the run folders' root")
    q.add_argument("--geometry", action="store_true", help="mesh again with today's code")
    q.add_argument("--configs", help="only these configurations (comma-separated)")
    c = sub.add_parser("crops", help="zoomed crops of the same building edges, per method")
    c.add_argument("--scene", choices=sorted(SCENES), required=True)
    c.add_argument("--config", choices=sorted(CONFIGS), default="nearcam")
    c.add_argument("--methods", default="3dgs,sharpsplat", help="comma-separated")
    c.add_argument("--seed", type=int, default=1)
    c.add_argument("--iterations", type=int, default=2000, help="the runs' budget")
    c.add_argument("--iteration", type=int, help="the PLY shown (default: the budget)")
    c.add_argument("--views", type=int, default=2, help="held-out views (most edge first)")
    c.add_argument(
        "--runs", type=Path, action="append",
        help="run folders' root (repeatable; searched in order; default build/protocol/runs)",
    )  # fmt: skip
    c.add_argument("--out", type=Path, help="PNG (default docs/images/protocol_<...>.png)")
    f = sub.add_parser("mechanism", help="plot L_edge of 3DGS against the edge term per seed")
    f.add_argument(
        "--pairs", required=True,
        help="scene/config/method groups, comma-separated (e.g. town96/nearcam-far/sharpsplat)",
    )  # fmt: skip
    f.add_argument("--iteration", type=int, default=2000)
    f.add_argument("--out", type=Path, default=REPO / "docs" / "images" / "protocol_mechanism.png")
    pl = sub.add_parser("plan", help="what the protocol still needs, and how long it takes")
    pl.add_argument("--scene", choices=sorted(SCENES))
    pl.add_argument(
        "--runs", type=Path, action="append",
        help="run folders' root, for runs left part-way (repeatable; default build/protocol/runs)",
    )  # fmt: skip
    wk = sub.add_parser("work", help="run the plan's missing runs, N at a time, until a deadline")
    wk.add_argument("--jobs", type=int, default=2, help="1-thread runs side by side (one per core)")
    wk.add_argument("--hours", type=float, help="stop after this long (default: when all are done)")
    wk.add_argument("--scene", choices=sorted(SCENES))
    wk.add_argument("--purpose", help="only targets whose purpose contains this (e.g. 'sweep')")
    wk.add_argument("--dry-run", action="store_true", help="print the queue and start nothing")
    wk.add_argument(
        "--runs", type=Path, action="append",
        help="run folders' root, for runs left part-way (repeatable; default build/protocol/runs)",
    )  # fmt: skip
    w = sub.add_parser("sweep", help="plot each lambda_edge's difference from 3DGS")
    w.add_argument("--scene", choices=sorted(SCENES), required=True)
    w.add_argument("--config", choices=sorted(CONFIGS), default="nearcam")
    w.add_argument("--iteration", type=int, default=2000)
    w.add_argument("--out", type=Path, help="PNG (default docs/images/protocol_sweep_<...>.png)")
    args = ap.parse_args()
    if args.cmd == "sweep":
        out = args.out or REPO / "docs" / "images" / (
            f"protocol_sweep_{args.scene}_{args.config}_it{args.iteration}.png"
        )  # fmt: skip
        print(sweep_figure(args.scene, args.config, args.iteration, out))
        return 0
    if args.cmd == "mechanism":
        pairs = [tuple(p.split("/")) for p in args.pairs.split(",") if p]
        if any(len(p) != 3 for p in pairs):
            ap.error("--pairs: each is scene/config/method")
        print(mechanism_figure(pairs, args.iteration, args.out))  # type: ignore[arg-type]
        return 0
    if args.cmd == "crops":
        methods = [m for m in args.methods.split(",") if m]
        bad = [m for m in methods if m not in METHODS]
        if bad or len(methods) < 1:
            ap.error(f"--methods: unknown {', '.join(bad)}; choose from {', '.join(METHODS)}")
        it = args.iteration or args.iterations
        out = args.out or REPO / "docs" / "images" / (
            f"protocol_{args.scene}_{args.config}_{'_vs_'.join(methods)}_it{it}_seed{args.seed}.png"
        )  # fmt: skip
        path, names = crop_figure(args.scene, args.config, methods, args.seed, args.iterations,
                                  it, args.runs or [BUILD / "runs"], out, views=args.views)  # fmt: skip
        print(f"{path} (held-out views {', '.join(names)})")
        return 0
    if args.cmd == "plan":
        print(plan(args.runs or [BUILD / "runs"], args.scene))
        return 0
    if args.cmd == "report":
        if args.write_docs and (not args.glance or args.scene):
            ap.error("--write-docs goes with --glance over every scene")
        text = report(args.scene, glance=args.glance)
        print(text)
        if args.write_docs:
            for path in write_glance(text):
                print(f"wrote the tables into {path.relative_to(REPO)}", file=sys.stderr)
        return 0
    if args.cmd == "work":
        if args.jobs < 1 or (args.hours is not None and args.hours <= 0):
            ap.error("--jobs must be at least 1 and --hours positive")
        queue = work_queue(args.runs or [BUILD / "runs"], args.scene, args.purpose)
        for it in queue:
            est = "never timed" if it["hours"] is None else f"{it['hours']:.2f} h"
            print("{scene} {config} {method} seed {seed} at {iterations} ({why}; ".format(**it)
                  + (f"from step {it['step']}; " if it["step"] else "") + f"{est})"
                  + (" -- another process trains it now" if run_busy(it) else ""))  # fmt: skip
        if args.dry_run or not queue:
            print(f"{len(queue)} runs queued" + ("" if queue else ": nothing to do"))
            return 0
        deadline = None if args.hours is None else time.time() + 3600 * args.hours

        def on_term(signum, frame):  # as Ctrl-C: the children checkpoint and stop
            raise KeyboardInterrupt

        import signal

        signal.signal(signal.SIGTERM, on_term)
        done = work(queue, args.jobs, deadline)
        print(", ".join(f"{len(v)} {k}" for k, v in done.items())
              + " (logs in build/protocol/logs; results in benchmarks/results/protocol: commit them)")  # fmt: skip
        return 1 if done["failed"] else 0
    if args.cmd == "rescore":
        configs = args.configs.split(",") if args.configs else None
        n = rescore(args.runs, args.scene, geometry=args.geometry, configs=configs)
        print(f"{n} results rescored", file=sys.stderr)
        return 0
    try:
        return _run_seeds(args)
    except KeyboardInterrupt as e:  # TrainingInterrupted too: its checkpoint is saved
        where = f" at step {e.step}" if hasattr(e, "step") else ""
        print(f"protocol: interrupted{where}; the same command goes on from the last "
              "checkpoint", file=sys.stderr)  # fmt: skip
        return 130


def _run_seeds(args: argparse.Namespace) -> int:
    """`run`: train and score each seed of ``args`` that has no result yet (or all: --rerun)."""
    for seed in (int(s) for s in args.seeds.split(",")):
        with _run_lock(args.scene, args.config, args.method, args.iterations, seed) as mine:
            if not mine:
                print(f"seed {seed}: another process is training it now; skipped", file=sys.stderr)
                continue
            _run_seed(args, seed)
    return 0


def _run_seed(args: argparse.Namespace, seed: int) -> None:
    """`run` of one seed, under its run lock."""
    path = result_path(args.scene, args.config, args.method, args.iterations, seed)
    previous = json.loads(path.read_text()) if path.is_file() else None
    if previous is not None and not args.rerun:
        print(f"seed {seed}: done already", file=sys.stderr)
        return
    t0 = time.perf_counter()
    files = run_one(args.scene, args.config, args.method, seed, args.iterations,
                    fresh=args.rerun)  # fmt: skip
    rec = json.loads(files[-1].read_text())
    if previous is not None:  # the same run again: say whether it reproduced
        rec["previous_psnr"] = previous["mean"]["psnr"]
        rec["previous_git"] = previous.get("git")
        _write_json(files[-1], rec)
        print(f"seed {seed}: test PSNR {rec['mean']['psnr']:.4f} now, "
              f"{previous['mean']['psnr']:.4f} before ({previous.get('git')})", file=sys.stderr)  # fmt: skip
    print(
        f"{args.scene} {args.config} {args.method} seed {seed}: test PSNR "
        f"{rec['mean']['psnr']:.2f} dB at {rec['iteration']} "
        f"({time.perf_counter() - t0:.0f} s)",
        file=sys.stderr,
    )


if __name__ == "__main__":
    sys.exit(main())
