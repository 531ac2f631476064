"""Rollout videos: the task's colour camera, one frame per environment step, with the step, the action chunk it
belongs to (a yellow border on the first step of each chunk, where the policy was queried) and success drawn on
the frame; written as MP4 with imageio + imageio-ffmpeg (which ships its own ffmpeg), atomically.

Rendering colour costs 22-60 ms a frame on a CPU, so videos are opt-in: `omp-bench reeval --video K` and
`eval.video_episodes` for the training evaluations."""
from __future__ import annotations

from pathlib import Path

import numpy as np

FRAME_SIZE = 256  # output pixels a side: camera images (84-128 px) are scaled up so the text stays legible
FPS = 20
CHUNK_COLOUR = (255, 210, 0)
SUCCESS_COLOUR, FAILURE_COLOUR = (40, 200, 60), (220, 50, 50)


class EpisodeRecorder:
    """Collects one episode's annotated frames: call `frame` after reset and after every step."""

    def __init__(self, episode_length: int, seed: int, label: str = ""):
        self.episode_length = episode_length
        self.seed = seed
        self.label = label
        self.frames: list[np.ndarray] = []
        self.success = False

    def frame(self, image: np.ndarray, step: int, chunk: int, chunk_start: bool, success: bool) -> None:
        self.success = self.success or success
        self.frames.append(annotate(image, [f"{self.label} seed {self.seed}".strip(),
                                            f"step {step}/{self.episode_length}  chunk {chunk}"
                                            + (" (new)" if chunk_start else "")],
                                    chunk_start, self.success))


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def annotate(image: np.ndarray, lines: list[str], chunk_start: bool, success: bool) -> np.ndarray:
    """(H, W, 3) uint8 -> (FRAME_SIZE, FRAME_SIZE, 3) uint8 with the text at the top, a success badge at the bottom
    and, on the first step of an action chunk, a border."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(image)).resize((FRAME_SIZE, FRAME_SIZE), Image.Resampling.NEAREST)
    draw = ImageDraw.Draw(img)
    font = _font(13)
    draw.rectangle([0, 0, FRAME_SIZE, 16 * len(lines) + 4], fill=(0, 0, 0))
    for i, line in enumerate(lines):
        draw.text((4, 2 + 16 * i), line, fill=(255, 255, 255), font=font)
    badge = "success" if success else "no success yet"
    draw.rectangle([0, FRAME_SIZE - 20, FRAME_SIZE, FRAME_SIZE], fill=SUCCESS_COLOUR if success else FAILURE_COLOUR)
    draw.text((4, FRAME_SIZE - 18), badge, fill=(255, 255, 255), font=font)
    if chunk_start:  # the policy was queried for a new action chunk before this step
        draw.rectangle([0, 0, FRAME_SIZE - 1, FRAME_SIZE - 1], outline=CHUNK_COLOUR, width=4)
    return np.asarray(img)


def write_mp4(frames: list[np.ndarray], path: Path, fps: int = FPS) -> Path:
    """H.264 MP4 through imageio-ffmpeg, written to a temp file in the same folder and renamed into place; a write
    that fails (a frame of another size, a full disk) leaves the old file, or none, and no temp file."""
    import imageio.v2 as imageio

    from omp_bench.core.store import replacing

    if not frames:
        raise ValueError("a video needs at least one frame")
    with replacing(path, suffix=".mp4") as tmp:
        writer = imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", quality=7, pixelformat="yuv420p",
                                    macro_block_size=16, ffmpeg_log_level="error")
        try:
            try:
                for f in frames:
                    writer.append_data(f)
            finally:
                # closed on an error too, which waits for ffmpeg: imageio's `with` leaves it running then, and it
                # wrote the temp file after it had been removed
                writer.close()
        except OSError as exc:  # ffmpeg died: imageio's broken pipe
            _full_disk_is_no_space(tmp, f"ffmpeg stopped ({exc.strerror or exc})")
            raise
        written = _frames_in(tmp)
        if written != len(frames):
            _full_disk_is_no_space(tmp, f"ffmpeg wrote {written} of {len(frames)} frames")
            raise RuntimeError(f"ffmpeg wrote {written} of {len(frames)} frames of {path}")
    return Path(path)


def _frames_in(path: Path) -> int:
    """The frames an MP4 holds. imageio never reads ffmpeg's exit code: on a full disk ffmpeg stops, and the cut-off
    file (no index: unplayable) would be renamed into place unless it is counted."""
    import imageio_ffmpeg

    try:
        return imageio_ffmpeg.count_frames_and_secs(str(path))[0]
    except RuntimeError:  # no readable video at all
        return 0


def _full_disk_is_no_space(path: Path, what: str) -> None:
    """A failed write to a filesystem with no room left is the full disk's ENOSPC (store.replacing turns it into
    DiskFull); ffmpeg's own error only reaches its stderr."""
    import errno
    import shutil

    if shutil.disk_usage(Path(path).parent).free < 2**20:
        raise OSError(errno.ENOSPC, what, str(path))
