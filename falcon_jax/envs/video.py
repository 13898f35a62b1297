"""Videos and contact sheets of rollouts: what the policy sees (side RGB, depth, wrist RGB).

``save_video`` writes a GIF (always available through imageio/Pillow) or an MP4 when the path ends
in ``.mp4`` and imageio's ffmpeg plugin is installed. ``contact_sheet`` writes a PNG grid with one
column per sampled time step and rows for RGB, depth (metres, colour-mapped with a shared range)
and the wrist camera, titled with the instruction.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np


def _depth_to_rgb(depth: np.ndarray, mask: np.ndarray, lo: float, hi: float) -> np.ndarray:
    import matplotlib

    cmap = matplotlib.colormaps["turbo"]
    x = np.clip((depth - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    rgb = (cmap(x)[..., :3] * 255).astype(np.uint8)
    rgb[~mask.astype(bool)] = 0
    return rgb


def side_by_side(obs: Mapping[str, np.ndarray], upscale: int = 1) -> np.ndarray:
    """(T, H, W·k, 3) frames: side RGB | depth | wrist RGB for every step of a trajectory's obs
    (arrays with a leading time axis)."""
    image = np.asarray(obs["image"])
    parts = [image]
    if "depth" in obs:
        depth = np.asarray(obs["depth"])
        mask = np.asarray(obs["depth_mask"]).astype(bool)
        valid = depth[mask]
        lo, hi = (np.percentile(valid, 1), np.percentile(valid, 99)) if valid.size else (0.0, 1.0)
        parts.append(np.stack([_depth_to_rgb(d, m, lo, hi) for d, m in zip(depth, mask)]))
    if "wrist_image" in obs:
        parts.append(np.asarray(obs["wrist_image"]))
    frames = np.concatenate(parts, axis=2)
    if upscale > 1:
        frames = frames.repeat(upscale, axis=1).repeat(upscale, axis=2)
    return frames


def save_video(frames: np.ndarray, path: str, fps: int = 10) -> str:
    """Writes (T, H, W, 3) uint8 frames to ``path`` (.gif, or .mp4 when ffmpeg is available;
    falls back to a .gif next to it otherwise). Returns the path written."""
    import imageio.v2 as imageio

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if path.endswith(".mp4"):
        try:
            imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
            return path
        except Exception:  # noqa: BLE001 - no ffmpeg backend: fall back to GIF
            path = path[:-4] + ".gif"
    imageio.mimwrite(path, list(frames), duration=1.0 / fps, loop=0)
    return path


def contact_sheet(
    obs: Mapping[str, np.ndarray],
    path: str,
    n_cols: int = 6,
    title: str | None = None,
    steps: Sequence[int] | None = None,
) -> str:
    """PNG grid of observations: rows RGB / depth (+ validity) / wrist, ``n_cols`` time steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    image = np.asarray(obs["image"])
    t_len = image.shape[0]
    if steps is None:
        steps = np.unique(np.linspace(0, t_len - 1, min(n_cols, t_len)).round().astype(int))
    rows = [("side RGB", lambda t: image[t], None)]
    if "depth" in obs:
        depth = np.asarray(obs["depth"])
        mask = np.asarray(obs["depth_mask"]).astype(bool)
        valid = depth[mask]
        lo, hi = (
            (float(np.percentile(valid, 1)), float(np.percentile(valid, 99)))
            if valid.size
            else (0.0, 1.0)
        )
        rows.append(
            (f"depth {lo:.2f}–{hi:.2f} m", lambda t: _depth_to_rgb(depth[t], mask[t], lo, hi), None)
        )
    if "wrist_image" in obs:
        wrist = np.asarray(obs["wrist_image"])
        rows.append(("wrist RGB", lambda t: wrist[t], None))
    fig, axes = plt.subplots(
        len(rows), len(steps), figsize=(2.1 * len(steps), 2.2 * len(rows)), squeeze=False
    )
    for r, (label, get, _) in enumerate(rows):
        for c, t in enumerate(steps):
            ax = axes[r, c]
            ax.imshow(get(int(t)), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"t = {int(t)}", fontsize=9)
            if c == 0:
                ax.set_ylabel(label, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def episode_caption(
    *,
    task: str,
    variation: str,
    instruction: str,
    step: int,
    length: int,
    time_limit: int,
    success_step: int | None,
) -> list[str]:
    """The caption lines of one video frame: what is asked, where the episode is, how it ends.

    Args:
      step: 1-based control step of the frame; length: the episode's recorded steps.
      success_step: 1-based control step of the success (``None``: the episode failed).
    """
    if success_step is None:
        outcome = f"FAILURE (no success in {time_limit} steps)"
    elif step >= success_step:
        outcome = f"SUCCESS at step {success_step}"
    else:
        outcome = f"(succeeds at step {success_step})"
    return [f"{task} ({variation}): {instruction!r}", f"step {step}/{length}  {outcome}"]


CAPTION_LINE_PX = 12  # line height of PIL's built-in bitmap font (≈ 6 px per character)


def caption_frames(frames: np.ndarray, captions: Sequence[Sequence[str]]) -> np.ndarray:
    """(T, H, W, 3) uint8 frames with a black caption band on top: (T, H + band, W, 3).

    ``captions[t]`` are the lines of frame ``t``; lines longer than the frame is wide are wrapped.
    The band has the same height on every frame (the most lines any frame needs).
    """
    import textwrap

    from PIL import Image, ImageDraw

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    if len(captions) != frames.shape[0]:
        raise ValueError(f"{len(captions)} captions for {frames.shape[0]} frames")
    width = frames.shape[2]
    chars = max(8, (width - 4) // 6)
    wrapped = [
        [w for line in lines for w in textwrap.wrap(line, chars) or [""]] for lines in captions
    ]
    band = CAPTION_LINE_PX * max((len(w) for w in wrapped), default=0) + 4
    out = np.zeros((frames.shape[0], frames.shape[1] + band) + frames.shape[2:], np.uint8)
    out[:, band:] = frames
    for t, lines in enumerate(wrapped):
        img = Image.fromarray(out[t, :band])
        draw = ImageDraw.Draw(img)
        for j, line in enumerate(lines):
            draw.text((2, 2 + CAPTION_LINE_PX * j), line, fill=(255, 255, 255))
        out[t, :band] = np.asarray(img)
    return out
