"""crowdlens render: videos of recorded episodes, read back frame by frame; its refusals."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import polars as pl
import pytest

from crowdlens import __version__
from crowdlens.config import EvalConfig, SimConfig
from crowdlens.errors import CrowdlensError
from crowdlens.eval.methods import CheckpointPaths, Force
from crowdlens.experiments.evaluate import evaluate
from crowdlens.provenance import file_sha256
from crowdlens.viz.rerun_log import read_episode_scene
from crowdlens.viz.video import render_episode


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "force"
    cfg = EvalConfig(sim=SimConfig(n_humans=3), episodes=2, seed=100_000, record="all", ct_samples=0)
    evaluate(Force(), cfg, CheckpointPaths(), out)
    return out


def test_gif_has_one_frame_per_state(run, tmp_path):
    from PIL import Image

    seed = 100_001
    steps = pl.read_parquet(run / "episodes.parquet").filter(pl.col("episode_seed") == seed)["steps"][0]
    report = render_episode(run, seed, tmp_path / "episode.gif")
    with Image.open(report.path) as gif:
        assert gif.n_frames == steps + 1 == report.frames
        assert gif.size == (480, 480) and gif.info["duration"] == 250  # ms per frame: real time at dt = 0.25 s
        provenance = json.loads(gif.info["comment"])
    recording = f"force-s{seed}.rrd"
    assert provenance["inputs"] == {recording: file_sha256(run / "recordings" / recording)}
    assert (provenance["crowdlens_version"], provenance["episode_seed"], provenance["run_id"]) == (__version__, seed, "force")
    scene = read_episode_scene(run / f"recordings/force-s{seed}.rrd")
    assert scene.positions.shape == (steps + 1, 4, 2) and scene.goals.shape == (4, 2) and scene.dt == 0.25


def test_mp4_is_h264_and_holds_every_frame(run, tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    report = render_episode(run, 100_000, tmp_path / "episode.mp4")
    reader = imageio_ffmpeg.read_frames(str(report.path))
    meta = reader.__next__()
    frames = [np.frombuffer(f, dtype=np.uint8) for f in reader]
    assert meta["codec"] == "h264" and meta["size"] == (480, 480) and meta["fps"] == 4
    assert len(frames) == report.frames
    # the provenance in the container's metadata, as ffmpeg itself reads it back
    dump = subprocess.run(
        [imageio_ffmpeg.get_ffmpeg_exe(), "-v", "error", "-i", str(report.path), "-f", "ffmetadata", "-"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    comment = next(line.removeprefix("comment=") for line in dump.splitlines() if line.startswith("comment="))
    assert json.loads(comment)["inputs"] == {"force-s100000.rrd": file_sha256(run / "recordings/force-s100000.rrd")}


def test_refusals_name_the_problem(run, tmp_path, monkeypatch):
    with pytest.raises(CrowdlensError, match="no episode 7; its seeds run 100000..100001"):
        render_episode(run, 7, tmp_path / "x.gif")
    with pytest.raises(CrowdlensError, match="unknown video format"):
        render_episode(run, 100_000, tmp_path / "x.avi")
    with pytest.raises(CrowdlensError, match="not an evaluation run directory"):
        render_episode(tmp_path, 100_000, tmp_path / "x.gif")
    unrecorded = run.parent / "unrecorded"
    pl.read_parquet(run / "episodes.parquet").with_columns(recording=pl.lit(None, pl.String)).write_parquet(
        unrecorded / "episodes.parquet", mkdir=True
    )
    with pytest.raises(CrowdlensError, match="was not recorded; re-run `crowdlens evaluate` with --record all"):
        render_episode(unrecorded, 100_000, tmp_path / "x.gif")
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # the extra not installed
    with pytest.raises(CrowdlensError, match=r"pip install 'crowdlens\[video\]'"):
        render_episode(run, 100_000, tmp_path / "x.mp4")
    assert not list(tmp_path.glob("x.*"))


def test_an_existing_file_is_kept_unless_overwrite_is_given(run, tmp_path):
    target = tmp_path / "episode.gif"
    target.write_bytes(b"a user's animation")
    with pytest.raises(CrowdlensError, match="exists; pass --overwrite to replace it"):
        render_episode(run, 100_000, target)
    assert target.read_bytes() == b"a user's animation"
    report = render_episode(run, 100_000, target, overwrite=True)
    assert report.path == target and target.read_bytes()[:6] == b"GIF89a"
    (tmp_path / "clip.gif").mkdir()
    with pytest.raises(CrowdlensError, match="exists and is not a regular file"):
        render_episode(run, 100_000, tmp_path / "clip.gif", overwrite=True)
