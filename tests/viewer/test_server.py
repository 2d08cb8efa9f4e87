"""The viewer without a browser: loading runs, errors, the server's API, the CLI verb."""

from __future__ import annotations

import json
import shutil
import socket
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from sharpsplat import cli
from sharpsplat.viewer.runs import find_ply, load_cameras, load_run, run_labels
from sharpsplat.viewer.server import check_port, serve

from .conftest import make_run


def test_find_ply_takes_the_last_iteration_or_the_one_asked(tmp_path):
    run = make_run(tmp_path / "run", iteration=7)
    later = run / "point_cloud" / "iteration_30" / "point_cloud.ply"
    later.parent.mkdir()
    shutil.copy(run / "point_cloud" / "iteration_7" / "point_cloud.ply", later)
    assert find_ply(run) == (later, 30)
    assert find_ply(run, 7)[1] == 7
    assert find_ply(later) == (later, 30)
    with pytest.raises(FileNotFoundError, match=r"no iteration 5 \(saved: 7, 30\)"):
        find_ply(run, 5)
    with pytest.raises(FileNotFoundError, match="no run folder or PLY file"):
        find_ply(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no point_cloud"):
        find_ply(tmp_path / "empty")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="not a .ply file"):
        find_ply(tmp_path / "notes.txt")


def test_run_labels_are_short_and_unique(tmp_path):
    a = tmp_path / "town" / "runs" / "3dgs"
    b = tmp_path / "town" / "runs" / "sharpsplat"
    c = tmp_path / "other" / "runs" / "3dgs"
    for p in (a, b, c):
        p.mkdir(parents=True)
    assert run_labels([a, b]) == ["3dgs", "sharpsplat"]
    assert run_labels([a, c]) == ["town/runs/3dgs", "other/runs/3dgs"]
    assert run_labels([a, a]) == ["3dgs #1", "3dgs #2"]


def test_a_run_whose_dataset_is_gone_has_no_cameras_and_one_note(tmp_path):
    run = load_run(make_run(tmp_path / "run", data=str(tmp_path / "gone")))
    cams, notes = load_cameras([run])
    assert cams is None
    assert len(notes) == 1 and "is not there" in notes[0] and "gone" in notes[0]
    plain = load_run(make_run(tmp_path / "plain"))  # no config.json at all
    assert load_cameras([plain]) == (None, [notes_no_dataset()])


def notes_no_dataset() -> str:
    return "no dataset (no config.json names one, and no --data): no camera frustums"


def test_the_cameras_are_the_runs_split(tiny_run):
    run = load_run(tiny_run)
    cams, notes = load_cameras([run, run])
    assert notes == []
    assert [v.name for v in cams.test] == ["0000.png", "0008.png"]  # every 8th of 12
    assert len(cams.train) == 10 and cams.extent > 1


def test_check_port_says_the_port_is_in_use():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(RuntimeError, match=f"port {port} on 127.0.0.1 is in use"):
            check_port("127.0.0.1", port)
    with pytest.raises(RuntimeError, match="cannot listen on host"):
        check_port("no-such-host.invalid", 0)


def test_serve_runs_switches_and_stops(tmp_path):
    a = make_run(tmp_path / "3dgs", seed=1, data=str(tmp_path / "gone"))
    b = make_run(tmp_path / "sharpsplat", seed=2, n=300)
    with serve([a, b], port=0, verbose=False) as viewer:
        assert viewer.port > 0 and viewer.url == f"http://127.0.0.1:{viewer.port}"
        assert [r.label for r in viewer.runs] == ["3dgs", "sharpsplat"]
        assert viewer.cameras is None and "is not there" in viewer.notes[0]
        visible = lambda: [h.visible for h in viewer._splats]  # noqa: E731
        assert visible() == [True, False]
        viewer.flip()
        assert viewer.current == 1 and visible() == [False, True]
        viewer.show_run("3dgs")
        assert viewer.current == 0 and visible() == [True, False]
        with pytest.raises(ValueError, match="no run"):
            viewer.show_run(5)
        # The page is served (the client is one HTML file).
        with urllib.request.urlopen(viewer.url, timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read(4096).lower()
        with pytest.raises(TimeoutError, match="no browser connected"):
            viewer.wait_for_client(timeout=0.2)
    with pytest.raises(OSError):  # stopped: nothing listens any more
        urllib.request.urlopen(viewer.url, timeout=2)


def test_serve_refuses_a_busy_port_before_reading_models(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(RuntimeError, match="in use"):
            serve([tmp_path / "not-read-yet"], port=port)


def test_the_cli_verb(tmp_path, capsys):
    run = make_run(tmp_path / "run", data=str(tmp_path / "gone"))
    assert cli.main(["view", str(run), "--port", "0", "--stop-after", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "dataset" in out and "is not there" in out
    assert "viewer at http://127.0.0.1:" in out and "500 Gaussians, iteration 7" in out
    assert "no cameras" in out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["missing"], "no run folder or PLY file at missing"),
        (["EMPTY"], "holds no point_cloud/iteration_<N>/point_cloud.ply"),
        (["RUN", "--port", "BUSY"], "is in use (another viewer?): choose another with --port N"),
        (["RUN", "--background", "random"], "--background random is for training"),
        (["RUN", "--port", "70000"], "--port must be in 0..65535"),
    ],
)
def test_cli_errors_are_one_line(tmp_path, capsys, args, message):
    run = make_run(tmp_path / "run")
    (tmp_path / "empty").mkdir()
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        subst = {
            "RUN": str(run),
            "EMPTY": str(tmp_path / "empty"),
            "BUSY": str(busy.getsockname()[1]),
        }
        argv = ["view", *(subst.get(a, a) for a in args), "--stop-after", "0.2"]
        if "--port" not in args:
            argv += ["--port", "0"]
        assert cli.main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sharpsplat view: error: ") and message in err[0]


def test_the_summary_counts_cameras(tiny_run, capsys):
    assert cli.main(["view", str(tiny_run), "--port", "0", "--stop-after", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "10 training + 2 held-out cameras from" in out
    cfg = json.loads((Path(tiny_run) / "config.json").read_text())
    assert cfg["data"] in out
    assert np.isfinite(cfg["iterations"])


def test_a_browser_camera_holds_a_jump_only_with_its_field_of_view():
    """A browser that took the jump's pose but kept (or got back) another fov shows another
    picture: `jump_to(wait=...)` must keep re-sending until the fov matches too."""
    from types import SimpleNamespace

    from sharpsplat.viewer.geometry import CameraJump
    from sharpsplat.viewer.server import _camera_is

    jump = CameraJump(
        position=np.array([0.0, 0.0, 10.0]), look_at=np.zeros(3), up=np.array([0.0, 1.0, 0.0]),
        fov_y=0.8,
    )  # fmt: skip

    def client(fov: float, z: float = 10.0) -> SimpleNamespace:
        return SimpleNamespace(camera=SimpleNamespace(
            position=np.array([0.0, 0.0, z]), look_at=np.zeros(3), fov=fov
        ))  # fmt: skip

    assert _camera_is(client(0.8), jump)
    assert not _camera_is(client(0.9), jump)  # same pose, another fov
    assert not _camera_is(client(0.8, z=10.5), jump)  # same fov, another pose
