"""The viewer's server: :func:`serve` loads runs, starts viser on localhost and returns a
:class:`Viewer`, the handle that switches runs and moves the browsers' cameras (what the GUI's
buttons do, callable from Python: the browser test drives it).

In the browser: a ``Run`` switch (and a ``Flip`` button that steps to the next run without
moving the camera: 3DGS <-> SharpSplat at the same view), one button per held-out view that
jumps there, the training cameras as frustums (click one to look through it; held-out ones in
orange), and notes (a dataset that is gone, the viewer's limits).

viser renders the splats itself (WebGL, one global depth sort per frame, degree-0 colour); the
differences from our ``rasterize`` are measured in tests/viewer and described in docs/viewer.md.
"""

from __future__ import annotations

import contextlib
import errno
import io
import socket
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sharpsplat.scene.types import View
from sharpsplat.viewer.geometry import (
    CameraJump,
    camera_to_world,
    estimate_up,
    jump_for_view,
    overview_jump,
    rotmat_to_wxyz,
    splat_arrays,
    vertical_fov,
)
from sharpsplat.viewer.runs import Cameras, ViewerRun, load_cameras, load_run, run_labels

if TYPE_CHECKING:  # viser is imported inside serve(): `sharpsplat --help` must not load it
    import viser

__all__ = ["Viewer", "check_port", "serve"]

TRAIN_COLOR = (170, 170, 170)
TEST_COLOR = (255, 140, 0)
MAX_FRUSTUMS = 1000  # training frustums drawn at most (evenly spaced); held-out ones always


def check_port(host: str, port: int) -> None:
    """Fail early, in one line, when ``host:port`` cannot be listened on (viser would silently
    move to the next free port, or hang on a host it cannot bind).

    Raises:
        RuntimeError: the port is in use, or the host is not an address of this machine.
    """
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise RuntimeError(f"cannot listen on host {host!r}: {exc.strerror}") from None
    family, kind, proto, _, addr = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio's server does
        try:
            s.bind(addr)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise RuntimeError(
                    f"port {port} on {host} is in use (another viewer?): choose another with "
                    "--port N, or --port 0 for a free one"
                ) from None
            raise RuntimeError(f"cannot listen on {host}:{port}: {exc.strerror}") from None


def _sample(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    if len(points) <= n:
        return points
    idx = np.random.default_rng(seed).choice(len(points), n, replace=False)
    return points[idx]


class Viewer:
    """A running viewer. Made by :func:`serve`; stop it with :meth:`stop` (or ``with``).

    Attributes:
        server: the ``viser.ViserServer``.
        runs: the models, in the order of the run switch.
        cameras: the dataset's cameras, or None (no frustums, no held-out views).
        notes: what the viewer could not show, one line each (also in the browser's panel).
        scene_up: [3] the up direction (orbit axis) in world coordinates.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        runs: list[ViewerRun],
        cameras: Cameras | None,
        notes: list[str],
        scene_up: np.ndarray,
        centers: np.ndarray,
        host: str,
    ) -> None:
        self.server = server
        self.runs = runs
        self.cameras = cameras
        self.notes = notes
        self.scene_up = scene_up
        self._centers = centers  # a sample of Gaussian centres: look-at depths
        self._host = host
        self._splats: list[Any] = []
        self._current = 0
        self._lock = threading.Lock()
        self._stopped = False
        self._run_select: Any = None
        self._info: Any = None
        self._frames: dict[str, Any] = {}
        self._frustums: dict[str, Any] = {}  # view name -> frustum handle
        self._checkboxes: dict[str, Any] = {}
        self._hidden: Any = None  # the frustum of the view the camera looks through

    # ----------------------------------------------------------------- properties
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = "localhost" if self._host in ("0.0.0.0", "::", "") else self._host  # all addresses
        return f"http://{host}:{self.port}"

    @property
    def current(self) -> int:
        """Index of the run shown."""
        return self._current

    @property
    def test_views(self) -> list[View]:
        return list(self.cameras.test) if self.cameras is not None else []

    @property
    def train_views(self) -> list[View]:
        return list(self.cameras.train) if self.cameras is not None else []

    # ----------------------------------------------------------------- actions
    def show_run(self, which: int | str) -> None:
        """Show one run (by index or label) and hide the others; the cameras stay put."""
        labels = [r.label for r in self.runs]
        index = labels.index(which) if isinstance(which, str) else int(which)
        if not 0 <= index < len(self.runs):
            raise ValueError(f"no run {which!r} (runs: {', '.join(labels)})")
        if self._run_select is not None and self._run_select.value != labels[index]:
            self._run_select.value = labels[index]  # its callback applies it
        else:
            self._apply_run(index)

    def _apply_run(self, index: int) -> None:
        with self._lock, self.server.atomic():
            for i, handle in enumerate(self._splats):
                handle.visible = i == index
            self._current = index
            if self._info is not None:
                self._info.content = self._info_text()

    def flip(self) -> None:
        """Show the next run (the last one wraps to the first)."""
        self.show_run((self._current + 1) % len(self.runs))

    def jump_for(self, view: View | str | int) -> CameraJump:
        """The client camera that shows a view (a View, a view name, or a held-out index)."""
        if isinstance(view, int):
            view = self.test_views[view]
        elif isinstance(view, str):
            named = [v for v in self.test_views + self.train_views if v.name == view]
            if not named:
                raise ValueError(f"no camera named {view!r}")
            view = named[0]
        extent = self.cameras.extent if self.cameras is not None else 1.0
        return jump_for_view(view, self.scene_up, self._centers, fallback=extent)

    def jump_to(
        self,
        view: View | str | int,
        clients: Sequence[Any] | None = None,
        *,
        wait: float = 0.0,
    ) -> CameraJump:
        """Move the browsers' cameras (every connected one by default) to a view.

        The view's own frustum is hidden while the camera looks through it. viser's camera has
        a vertical fov and a centred principal point: the image matches the view's when the
        canvas has the view's aspect and the view's principal point is centred (see
        ``geometry.viewer_intrinsics``).

        Args:
            wait: seconds to wait until every target browser reports the new camera back
                (0: do not wait). A browser that has just connected applies its initial camera
                after its first report, which can undo a jump sent in between: the jump is
                re-sent until it holds.
        Raises:
            TimeoutError: ``wait`` > 0 and a browser did not take the camera in time.
        """
        jump = self.jump_for(view)
        self._hide_frustum_of(view)
        targets = list(self.server.get_clients().values()) if clients is None else list(clients)
        end = time.monotonic() + wait
        while True:
            for client in targets:
                _set_client_camera(client, jump)
            if wait <= 0:
                return jump
            resend = time.monotonic() + 0.5
            while time.monotonic() < min(resend, end):
                time.sleep(0.05)
                if all(_camera_is(c, jump) for c in targets):
                    return jump
            if time.monotonic() >= end:
                raise TimeoutError(f"a browser did not take the camera within {wait:g} s")

    def show_cameras(self, train: bool | None = None, test: bool | None = None) -> None:
        """Show or hide the training / held-out frustums (the GUI's checkboxes)."""
        for key, value in (("train", train), ("test", test)):
            if value is not None and key in self._checkboxes:
                self._checkboxes[key].value = bool(value)  # its callback applies it

    def _hide_frustum_of(self, view: View | str | int) -> None:
        if isinstance(view, int):
            view = self.test_views[view]
        name = view if isinstance(view, str) else view.name
        with self._lock:
            if self._hidden is not None:
                self._hidden.visible = True
                self._hidden = None
            handle = self._frustums.get(name)
            if handle is not None:
                handle.visible = False
                self._hidden = handle

    def clients(self) -> list[Any]:
        return list(self.server.get_clients().values())

    def wait_for_client(self, timeout: float = 30.0) -> Any:
        """The first connected browser (one that has reported its camera), waiting for it.

        Raises:
            TimeoutError: none connected within ``timeout`` seconds.
        """
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            clients = self.server.get_clients()
            if clients:
                return clients[min(clients)]
            time.sleep(0.05)
        raise TimeoutError(f"no browser connected to {self.url} within {timeout:g} s")

    def stop(self) -> None:
        """Stop the server (idempotent)."""
        if self._stopped:
            return
        self._stopped = True
        with contextlib.redirect_stdout(io.StringIO()):  # viser's "Server stopped"
            self.server.stop()

    def wait(self, duration: float | None = None) -> None:
        """Block until ``duration`` seconds have passed (None: until Ctrl-C), then stop."""
        try:
            end = None if duration is None else time.monotonic() + duration
            while end is None or time.monotonic() < end:
                time.sleep(0.2 if end is None else max(0.0, min(0.2, end - time.monotonic())))
        finally:
            self.stop()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----------------------------------------------------------------- building the scene
    def _info_text(self) -> str:
        run = self.runs[self._current]
        lines = [f"**{run.label}**", "", run.summary()]
        if run.sh_degree > 0 and np.any(run.gaussians["sh_rest"]):
            lines += ["", f"(SH degree {run.sh_degree} in the file; the viewer shows degree 0)"]
        lines += ["", f"`{run.ply}`"]
        return "\n".join(lines)

    def _build_gui(self) -> None:
        gui = self.server.gui
        labels = [r.label for r in self.runs]
        self._info = gui.add_markdown(self._info_text())
        if len(self.runs) > 1:
            self._run_select = gui.add_dropdown("Run", labels, initial_value=labels[0])

            @self._run_select.on_update
            def _(event: Any) -> None:
                self._apply_run(labels.index(self._run_select.value))

            flip = gui.add_button("Flip run", hint="the next run, at the same camera")

            @flip.on_click
            def _(event: Any) -> None:
                self.flip()

        if self.test_views:
            with gui.add_folder("Held-out views"):
                for i, view in enumerate(self.test_views):
                    self._jump_button(gui, view.name, i)
        if self.cameras is not None:
            show_train = gui.add_checkbox("Training cameras", True)
            show_test = gui.add_checkbox("Held-out cameras", True)
            self._checkboxes = {"train": show_train, "test": show_test}

            @show_train.on_update
            def _(event: Any) -> None:
                self._frames["train"].visible = show_train.value

            @show_test.on_update
            def _(event: Any) -> None:
                self._frames["test"].visible = show_test.value

        if self.notes:
            gui.add_markdown("\n\n".join(f"*{n}*" for n in self.notes))

    def _jump_button(self, gui: Any, label: str, index: int) -> None:
        button = gui.add_button(label, hint="look through this held-out camera")

        @button.on_click
        def _(event: Any) -> None:
            if event.client is not None:
                self.jump_to(index, [event.client])

    def _add_frustums(self) -> None:
        scene = self.server.scene
        cams = self.cameras
        if cams is None:
            return
        scene.add_frame("/cameras", show_axes=False)
        for group in ("train", "test"):
            self._frames[group] = scene.add_frame(f"/cameras/{group}", show_axes=False)
        size = 0.03 * max(cams.extent, 1e-6)
        train = cams.train
        if len(train) > MAX_FRUSTUMS:
            keep = np.linspace(0, len(train) - 1, MAX_FRUSTUMS).round().astype(int)
            self.notes.append(f"{MAX_FRUSTUMS} of {len(train)} training cameras drawn")
            train = [train[i] for i in sorted(set(keep.tolist()))]
        for group, views, color in (("train", train, TRAIN_COLOR), ("test", cams.test, TEST_COLOR)):
            for i, view in enumerate(views):
                R, c = camera_to_world(view)
                handle = scene.add_camera_frustum(
                    f"/cameras/{group}/{i}",
                    fov=vertical_fov(view),
                    aspect=view.width / view.height,
                    scale=size,
                    thickness=1.5,
                    thickness_units="screen",
                    color=color,
                    wxyz=rotmat_to_wxyz(R),
                    position=c,
                    cast_shadow=False,
                    receive_shadow=False,
                )
                self._frustums[view.name] = handle
                self._frustum_click(handle, view)

    def _frustum_click(self, handle: Any, view: View) -> None:
        @handle.on_click
        def _(event: Any) -> None:
            self.jump_to(view, [event.client])


def _camera_is(client: Any, jump: CameraJump, tol: float = 1e-4) -> bool:
    """Whether a browser's reported camera is ``jump``: position and look-at point (relative to
    the look distance) and field of view (relative), since a browser's late initial camera can
    undo any of them."""
    cam = client.camera
    scale = max(float(np.linalg.norm(jump.look_at - jump.position)), 1e-9)
    pos = float(np.linalg.norm(np.asarray(cam.position) - jump.position))
    look = float(np.linalg.norm(np.asarray(cam.look_at) - jump.look_at))
    fov = abs(float(cam.fov) - float(jump.fov_y)) / max(float(jump.fov_y), 1e-9)
    return max(pos, look) <= tol * scale and fov <= tol


def _set_client_camera(client: Any, jump: CameraJump) -> None:
    """Move one browser's orbit camera: fov, position, look-at point, up (in one message batch)."""
    cam = client.camera
    with client.atomic():
        cam.fov = float(jump.fov_y)
        cam.position = jump.position
        cam.look_at = jump.look_at
        cam.up_direction = jump.up
    client.flush()


def serve(
    runs: Sequence[str | Path | ViewerRun],
    *,
    port: int = 8080,
    host: str = "127.0.0.1",
    data: str | Path | None = None,
    iteration: int | None = None,
    background: tuple[float, float, float] | None = None,
    verbose: bool = True,
) -> Viewer:
    """Load runs and start the viewer on ``http://host:port`` (returns once it listens).

    Args:
        runs: run folders or PLY files (or already loaded :class:`ViewerRun`s); the first is
            shown first.
        port: TCP port; 0 picks a free one (``Viewer.port`` says which).
        host: address to listen on (127.0.0.1: this machine only).
        data: dataset whose cameras to show instead of the one the runs' config.json names.
        iteration: which saved iteration of each run folder (default: the last).
        background: RGB in [0, 1] behind the splats; default the first run's training
            background (black without a config).
        verbose: print one line per note (a missing dataset, ...).
    Raises:
        FileNotFoundError: a run or its PLY is missing; ValueError: not a 3DGS PLY;
        RuntimeError: the port is in use or the host cannot be bound.
    """
    if not runs:
        raise ValueError("give at least one run folder or PLY file")
    port = int(port)
    if not 0 <= port <= 65535:
        raise ValueError(f"--port must be in 0..65535, got {port}")
    check_port(host, port)  # before the minutes a big PLY can take to read

    paths = [r.path if isinstance(r, ViewerRun) else Path(r) for r in runs]
    labels = run_labels(paths)
    loaded = [
        r if isinstance(r, ViewerRun) else load_run(r, iteration, label)
        for r, label in zip(runs, labels, strict=True)
    ]
    cameras, notes = load_cameras(loaded, data)
    if verbose:
        for note in notes:
            print(f"sharpsplat view: {note}")

    import viser  # lazily: the verb's parser must stay light

    views = cameras.train + cameras.test if cameras is not None else []
    scene_up = estimate_up(views)
    centers = _sample(np.concatenate([r.gaussians["means"] for r in loaded]), 20000)
    if background is None:
        cfg = loaded[0].config
        background = tuple(cfg.background) if cfg is not None else (0.0, 0.0, 0.0)

    with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: we print our own line
        server = viser.ViserServer(host=host, port=port, verbose=False)
    if port and server.get_port() != port:  # taken between check_port and here
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
        raise RuntimeError(f"port {port} on {host} is in use: choose another with --port N")
    viewer = Viewer(server, loaded, cameras, notes, scene_up, centers, host)
    try:
        _populate(viewer, server, background)
    except BaseException:
        viewer.stop()
        raise
    return viewer


def _populate(viewer: Viewer, server: Any, background: tuple[float, float, float]) -> None:
    scene = server.scene
    scene.set_up_direction(tuple(float(x) for x in viewer.scene_up))
    bg = np.clip(np.rint(np.asarray(background, np.float64) * 255), 0, 255).astype(np.uint8)
    scene.set_background_image(np.broadcast_to(bg, (4, 4, 3)).copy(), format="png")
    server.gui.configure_theme(dark_mode=True, show_share_button=False)

    # Far enough for the whole model, near enough for close-ups.
    centers = viewer._centers
    mid = np.median(centers, axis=0) if len(centers) else np.zeros(3)
    radius = float(np.percentile(np.linalg.norm(centers - mid, axis=1), 98)) if len(centers) else 1
    extent = max(radius, viewer.cameras.extent if viewer.cameras is not None else 0.0, 1e-3)
    near, far = min(0.01, 1e-3 * extent), max(1000.0, 100.0 * extent)

    for i, run in enumerate(viewer.runs):
        s = splat_arrays(run.gaussians)
        handle = scene.add_gaussian_splats(
            f"/runs/{i}",
            centers=s.centers,
            covariances=s.covariances,
            rgbs=s.rgbs,
            opacities=s.opacities,
            scale=s.scale,
            visible=i == 0,
        )
        viewer._splats.append(handle)
    viewer._add_frustums()
    viewer._build_gui()

    start_views = viewer.test_views or viewer.train_views
    if start_views:
        jump = viewer.jump_for(start_views[0])
    else:
        jump = overview_jump(centers, viewer.scene_up)
    init = server.initial_camera
    init.position = jump.position
    init.look_at = jump.look_at
    init.up = jump.up
    init.fov = float(jump.fov_y)
    init.near = near
    init.far = far
