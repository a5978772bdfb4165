"""`delayfleet analyze LOG --movie`: a GIF rendered from a short real simulation log."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageSequence
from typer.testing import CliRunner

from delayfleet.analysis.movie import frame_times, render_movie
from delayfleet.analysis.reader import read_log
from delayfleet.errors import DelayfleetError
from delayfleet.launch.cli import app
from delayfleet.scene_geometry import robot_colors

from .conftest import sim_log

runner = CliRunner()


@pytest.fixture(scope="module")
def short_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return sim_log(tmp_path_factory.mktemp("movie") / "hex.mcap", "run.duration_s=1.5")


def test_frame_times_cover_the_run_at_the_speed() -> None:
    np.testing.assert_allclose(frame_times(2.0, 10.0, 1.0), np.arange(21) * 0.1)
    assert len(frame_times(60.0, 15.0, 4.0)) == 226  # a 60 s run plays in 15 s
    # the last record is the last frame (a diverged run's divergence was never shown)
    diverged = frame_times(3.003333333, 15.0, 4.0)
    assert diverged[-1] == 3.003333333 and len(diverged) == 13
    np.testing.assert_allclose(np.diff(diverged[:-1]), 4.0 / 15.0)


def test_the_frame_holds_every_start_and_most_of_the_run() -> None:
    """Most records at the finished shape (within 0.3 m), the starts spread to 1.5 m: the
    frame holds the starts (three of the hexagon's six were outside it), and a far tail
    of a diverged run does not shrink the formation to a dot."""
    from delayfleet.analysis.movie import _limits

    rng = np.random.default_rng(0)
    z = rng.uniform(-0.3, 0.3, (400, 6, 2))
    z[0] = [[1.5, 0.2], [-1.5, 0.1], [0.0, 1.4], [0.0, -1.45], [1.2, 1.2], [-0.1, 0.0]]
    x0, x1, y0, y1 = _limits(z)
    assert x0 < -1.5 and x1 > 1.5 and y0 < -1.45 and y1 > 1.4
    z[-1] = 1e4  # a blow-up in the last record
    assert _limits(z)[1] < 10.0


def test_the_cli_renders_a_gif_with_one_frame_per_step(short_log: Path, tmp_path: Path) -> None:
    out = tmp_path / "run.gif"
    res = runner.invoke(app, ["analyze", str(short_log), "--movie", str(out), "--movie-speed", "1"])
    assert res.exit_code == 0, res.output
    assert f"movie: {out}" in res.output
    with Image.open(out) as im:
        assert im.format == "GIF" and im.size == (560, 560)
        frames, delays = [], []
        for f in ImageSequence.Iterator(im):
            frames.append(f.convert("RGB"))
            delays.append(f.info["duration"])
    assert len(frames) == len(frame_times(1.5, 15.0, 1.0)) == 24  # the last at 1.5 s
    # whole centiseconds (a GIF's), 15 frames per second on average: 24 frames play
    # 1.6 s (one delay of 67 ms was stored as 60: 1.44 s, 10 % fast)
    assert set(delays) == {60, 70} and sum(delays) == 1600
    last = np.asarray(frames[-1], dtype=np.float64) / 255.0
    # every robot is drawn in its own colour in the last frame
    for c in robot_colors(6):
        dist = np.abs(last - c).max(axis=2)
        assert (dist < 0.06).sum() >= 20, c


def test_the_frames_show_the_run_as_it_goes(short_log: Path, tmp_path: Path) -> None:
    done: list[tuple[int, int]] = []
    res = render_movie(
        read_log(short_log),
        tmp_path / "m.gif",
        fps=4.0,
        speed=1.0,
        size_px=200,
        progress=lambda k, n: done.append((k, n)),
    )
    assert res.frames == 7 and res.size == (200, 200)
    assert done == [(k, 7) for k in range(1, 8)]  # progress after every frame
    with Image.open(res.path) as im:
        frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]
    assert len(frames) == 7
    first, last = frames[0], frames[-1]
    assert (first != last).any(axis=2).sum() > 100  # the robots moved


def test_an_mp4_without_ffmpeg_is_a_clear_error_before_anything(
    short_log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(shutil, "which", lambda _name: None)
    out = tmp_path / "run.mp4"
    res = runner.invoke(app, ["analyze", str(short_log), "--movie", str(out)])
    assert res.exit_code == 2
    assert "needs ffmpeg" in res.output and not out.exists()
    with pytest.raises(DelayfleetError, match=r"must end in \.gif or \.mp4"):
        render_movie(read_log(short_log), tmp_path / "run.avi")


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="ffmpeg is not installed here")
def test_an_mp4_with_ffmpeg(short_log: Path, tmp_path: Path) -> None:
    res = render_movie(read_log(short_log), tmp_path / "m.mp4", fps=4.0, speed=1.0, size_px=200)
    assert res.path.stat().st_size > 1000


def test_an_mp4_pipes_every_frame_to_ffmpeg(
    short_log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What delayfleet hands ffmpeg (a stand-in on PATH that counts what it gets): raw
    RGB frames of the stated size and rate, then the output path."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake = bin_dir / "ffmpeg"
    fake.write_text(
        f"#!{sys.executable}\n"
        "import sys\n"
        "n = len(sys.stdin.buffer.read())\n"
        "open(sys.argv[-1], 'w').write(' '.join(sys.argv[1:-1]) + f'\\nbytes={n}')\n"
    )
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}")
    res = render_movie(read_log(short_log), tmp_path / "m.mp4", fps=4.0, speed=1.0, size_px=200)
    args, count = res.path.read_text().splitlines()
    assert "-s 200x200" in args and "-r 4" in args and "-pix_fmt rgb24" in args
    assert count == f"bytes={res.frames * 200 * 200 * 3}" and res.frames == 7


def test_a_unicycle_movie_shows_the_formation_the_analysis_judges(tmp_path: Path) -> None:
    """The edges, their error and the target follow the points ahead of the axles, as the
    analysis (its last frame showed 88 mm of axle error beside 39 mm at the points)."""
    from delayfleet.analysis.report import analyze, edges_of
    from delayfleet.scene_geometry import edge_errors

    path = sim_log(tmp_path / "uni.mcap", "run.duration_s=2", scenario="robotarium")
    log = read_log(path)
    res = render_movie(log, tmp_path / "uni.gif", fps=2.0, speed=1.0, size_px=120)
    final = analyze(log)["formation"]["final_max_abs_error_m"]
    assert res.last_max_error_m == pytest.approx(final, rel=1e-12)
    ei, ej, d = edges_of(log.scenario)
    axles = edge_errors(log.truth.z[-1], np.stack([ei, ej, d], axis=1).astype(np.float64))
    assert abs(float(np.max(np.abs(axles))) - final) > 1e-3  # the two differ here


def test_a_movie_speed_of_zero_is_refused_before_the_log_is_read(tmp_path: Path) -> None:
    missing = tmp_path / "nothing.mcap"  # never read: the option is refused first
    res = runner.invoke(app, ["analyze", str(missing), "--movie", str(tmp_path / "m.gif"),
                              "--movie-speed", "0"])  # fmt: skip
    assert res.exit_code == 2
    assert "--movie-speed 0: must be > 0" in res.output and "fps" not in res.output
