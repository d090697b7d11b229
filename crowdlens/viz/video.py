"""``crowdlens render``: a video (GIF or MP4) of one recorded evaluation episode.

The episode is found through the run's ``episodes.parquet`` (its ``recording`` column) and read
back from its Rerun recording (:func:`crowdlens.viz.rerun_log.read_episode_scene`); each state
becomes a frame of :mod:`crowdlens.viz.frames`, one frame per step (dt = 0.25 s → 4 fps, so the
video plays in real time). GIFs are written with Pillow (installed with matplotlib); MP4 (H.264)
needs the optional extra ``crowdlens[video]`` (imageio-ffmpeg, whose wheel ships an ffmpeg
binary).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from numpy.typing import NDArray

from crowdlens import __version__
from crowdlens.errors import CrowdlensError
from crowdlens.locks import owned_path
from crowdlens.provenance import atomic_path, file_sha256
from crowdlens.viz.frames import HALF_EXTENT_M, SCENE_COLORS, FrameRenderer, SceneFrame
from crowdlens.viz.rerun_log import EpisodeScene, read_episode_scene

VIDEO_SUFFIXES = (".gif", ".mp4")
VIDEO_EXTRA = "crowdlens[video]"


@dataclass(frozen=True, slots=True)
class VideoReport:
    """What :func:`render_episode` wrote."""

    path: Path
    episode_seed: int
    frames: int
    fps: float
    seconds: float
    """Wall time of reading, drawing and encoding."""

    def to_dict(self) -> dict[str, object]:
        return {"path": str(self.path), "episode_seed": self.episode_seed, "frames": self.frames, "fps": self.fps, "seconds": self.seconds}


def scene_frames(scene: EpisodeScene, *, label: str = "") -> list[NDArray[np.uint8]]:
    """One RGB frame per state of ``scene``, the view fitted to every position and goal of the episode."""
    points = np.concatenate([scene.positions.reshape(-1, 2), scene.goals])
    low, high = points.min(axis=0), points.max(axis=0)
    center = (float((low[0] + high[0]) / 2), float((low[1] + high[1]) / 2))
    half = max(float((high - low).max()) / 2 + 1.0, HALF_EXTENT_M / 2)  # 1 m margin around the action
    renderer = FrameRenderer(scene.positions.shape[1] - 1, half_extent=half, center=center)
    frames = []
    for k, state in enumerate(scene.positions):
        frame = SceneFrame(
            robot_xy=state[0],
            robot_radius=float(scene.radii[0]),
            robot_goal=scene.goals[0],
            humans_xy=state[1:],
            human_radii=scene.radii[1:],
            human_static=scene.human_static,
            human_goals=scene.goals[1:],
            fallback=bool(scene.fallback[k]),
            caption=f"{label}t = {k * scene.dt:.2f} s",
        )
        frames.append(renderer.draw(frame))
    return frames


def _video_suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise CrowdlensError(f"{path}: unknown video format; use {' or '.join(VIDEO_SUFFIXES)}")
    return suffix


def write_video(frames: Sequence[NDArray[np.uint8]], path: str | Path, fps: float, *, comment: str = "") -> Path:
    """Write (H, W, 3) uint8 frames as a GIF (Pillow) or an MP4 (H.264, yuv420p; extra crowdlens[video]), atomically.

    Args:
        frames: the frames, all of one size.
        path: the video file; its suffix picks the format.
        fps: frames per second.
        comment: text stored in the file (the GIF comment; the MP4's ``comment`` metadata), e.g. its provenance.

    Raises:
        CrowdlensError: an unknown suffix, or MP4 without the extra installed.
    """
    final = Path(path)
    if _video_suffix(final) == ".mp4":
        try:
            import imageio_ffmpeg
        except ImportError:
            raise CrowdlensError(f"writing .mp4 needs the optional extra: pip install '{VIDEO_EXTRA}' (or write a .gif)") from None
        height, width = frames[0].shape[:2]
        with atomic_path(final) as tmp:
            # The temporary file has no .mp4 suffix, so the container is named; yuv420p is the pixel
            # format every player decodes (it needs even sizes, see frames.FRAME_PIXELS).
            writer = imageio_ffmpeg.write_frames(
                str(tmp),
                (width, height),
                fps=fps,
                codec="libx264",
                pix_fmt_out="yuv420p",
                output_params=["-f", "mp4", "-metadata", f"comment={comment}"],
                macro_block_size=16,
            )
            writer.send(None)  # start ffmpeg
            for frame in frames:
                writer.send(np.ascontiguousarray(frame))
            writer.close()
        return final
    images = _gif_frames(frames)
    with atomic_path(final) as tmp:
        # GIF frame durations are in ms (stored as centiseconds); loop=0 repeats forever.
        images[0].save(
            tmp, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0, comment=comment.encode()
        )
    return final


def _gif_frames(frames: Sequence[NDArray[np.uint8]]) -> list[Any]:
    """The frames as palette images sharing one palette.

    Pillow's default quantizes every frame on its own (median cut, ~35 ms a frame). One palette,
    built once from a sample of the frames and a swatch of the scene colours (so the fallback
    orange is in it even when the sample has none), then mapped without dithering, costs ~2 ms
    a frame, and the flat colours of these frames lose nothing.
    """
    from PIL import Image, ImageColor

    swatch = np.array([[ImageColor.getrgb(c) for c in SCENE_COLORS]], dtype=np.uint8)  # (1, K, 3)
    sample = np.concatenate([f.reshape(-1, 3) for f in frames[:: max(1, len(frames) // 8)]] + [swatch.reshape(-1, 3)])
    palette = Image.fromarray(sample[None]).quantize(colors=128, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
    return [Image.fromarray(frame).quantize(palette=palette, dither=Image.Dither.NONE) for frame in frames]


def episode_recording(run_dir: str | Path, episode_seed: int) -> Path:
    """The .rrd file of episode ``episode_seed`` in an evaluation run directory.

    Raises:
        CrowdlensError: not a run directory, no such episode, or the episode was not recorded.
    """
    run = Path(run_dir)
    table = run / "episodes.parquet"
    if not table.is_file():
        raise CrowdlensError(f"{run} is not an evaluation run directory (no episodes.parquet); pass the --out of `crowdlens evaluate`")
    try:
        rows = pl.read_parquet(table, columns=["episode_seed", "recording"])
    except (OSError, pl.exceptions.PolarsError) as exc:
        raise CrowdlensError(f"{table}: unreadable ({exc})") from None
    match = rows.filter(pl.col("episode_seed") == episode_seed)
    if match.height == 0:
        seeds = rows["episode_seed"].to_list()
        raise CrowdlensError(f"{run} has no episode {episode_seed}; its seeds run {min(seeds)}..{max(seeds)}")
    recording = str(match["recording"][0]) if match["recording"][0] is not None else None
    if recording is None:
        raise CrowdlensError(
            f"episode {episode_seed} of {run} was not recorded; re-run `crowdlens evaluate` with --record all (or pick a recorded episode)"
        )
    return run / recording


def _check_target(path: Path, *, overwrite: bool) -> None:
    """Refuse to replace what is at ``path`` unless ``overwrite``, and anything but a regular file always.

    A video is a single file with nothing in it to tell ours from a user's, so an existing one is
    kept unless the user asks for it to be replaced.
    """
    if not os.path.lexists(path):
        return
    if not path.is_file() or path.is_symlink():
        raise CrowdlensError(f"{path} exists and is not a regular file; choose another --out")
    if not overwrite:
        raise CrowdlensError(f"{path} exists; pass --overwrite to replace it, or choose another --out")


def video_provenance(recording: Path, episode_seed: int, properties: dict[str, Any]) -> dict[str, Any]:
    """What a video records of where it came from: the crowdlens version, the episode, and the recording's name and sha256."""
    return {
        "kind": "video",
        "crowdlens_version": __version__,
        "episode_seed": episode_seed,
        **{key: properties.get(key) for key in ("run_id", "method", "scenario", "outcome")},
        "inputs": {recording.name: file_sha256(recording)},
    }


def render_episode(run_dir: str | Path, episode_seed: int, out: str | Path, *, overwrite: bool = False) -> VideoReport:
    """Write a video of one recorded episode of an evaluation run (see the module docstring).

    Args:
        run_dir: the ``--out`` directory of ``crowdlens evaluate`` (or a sweep / reproduce cell).
        episode_seed: the episode's seed (the ``episode_seed`` column of episodes.parquet).
        out: the video file, ``.gif`` or ``.mp4``.
        overwrite: replace an existing file at ``out`` (without it, an existing file is refused).

    Raises:
        CrowdlensError: an existing ``out`` (see :func:`_check_target`), another run writing it; see also
            :func:`episode_recording` and :func:`write_video`.
    """
    start = time.perf_counter()
    _video_suffix(Path(out))  # refuse an unknown format or an existing file before any work
    with owned_path(out) as target:  # held from the check to the rename: no other render replaces the file in between
        _check_target(target, overwrite=overwrite)
        path = episode_recording(run_dir, episode_seed)
        try:
            scene = read_episode_scene(path)
        except (OSError, ValueError) as exc:
            raise CrowdlensError(f"{path}: not a readable episode recording ({exc})") from None
        props = scene.properties
        label = f"{props.get('method', '')} {props.get('scenario', '')} s{episode_seed} ({props.get('outcome', '')})  "
        frames = scene_frames(scene, label=label)
        fps = 1.0 / scene.dt
        final = write_video(frames, target, fps, comment=json.dumps(video_provenance(path, episode_seed, props), sort_keys=True))
    return VideoReport(path=final, episode_seed=episode_seed, frames=len(frames), fps=fps, seconds=time.perf_counter() - start)
