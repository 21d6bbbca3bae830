"""Animated GIF of an episode: the operator view redrawn step by step, or the developer view with a moving cursor.

Frames are rendered on the Agg canvas and written as a GIF by pillow, with a
tqdm progress bar on stderr. Frames are kept as palette images (one byte per
pixel, all on the first frame's palette, so the GIF stores only what changed)
until the file is written. The developer view is drawn
once and only its cursor lines (and the untrusted label of a surrogate, when
the cursor is on a step it is not trusted on) are redrawn per frame
(blitting), so long episodes animate quickly. Operator frames carry the
operator view's untrusted label (:mod:`xaiframe.viz.operator`).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from xaiframe.core.artifacts import write_bytes_atomic
from xaiframe.viz.data import RunView, load_run
from xaiframe.viz.developer import developer_view, set_cursor_label
from xaiframe.viz.operator import draw_operator_frame
from xaiframe.viz.style import new_figure

__all__ = ["animate_episode", "VIEWS"]

VIEWS = ("operator", "developer")


def _frame_steps(rv: RunView, method: str, episode: int, every: int | None, max_frames: int) -> np.ndarray:
    df = rv.method_rows(method, episode)
    steps = df["step"].to_numpy(dtype=np.int64)
    if steps.size == 0:
        raise ValueError(f"{method} has no successful explanations in episode {episode} to animate")
    stride = every if every is not None else max(1, int(np.ceil(len(steps) / max_frames)))
    return steps[::stride]


def animate_episode(run: str | Path | RunView, method: str, out: str | Path, *, view: str = "operator",
                    episode: int = 0, every: int | None = None, max_frames: int = 150, fps: float | None = None,
                    dpi: float = 80.0, progress: bool = True) -> Path:
    """Render ``episode`` explained by ``method`` as a GIF at ``out``; returns the path.

    ``every`` takes every n-th step (default: as many as keep at most
    ``max_frames`` frames); ``fps`` defaults to playing the episode in about
    15 s (5 to 20 frames per second); every frame shows its simulated time.
    """
    from tqdm.auto import tqdm

    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    if every is not None and every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    if max_frames < 1:
        raise ValueError(f"max_frames must be at least 1, got {max_frames}")
    rv = load_run(run)
    rv.check_method(method, "attribution")
    frames = _frame_steps(rv, method, episode, every, max_frames)
    if fps is None:  # the whole episode in about 15 s: a docking episode in real time would take many minutes
        fps = min(20.0, max(5.0, len(frames) / 15.0))
    if not 0.01 <= fps <= 100:
        raise ValueError(f"fps must be from 0.01 to 100, got {fps}")
    if not 10 <= dpi <= 1000:
        raise ValueError(f"dpi must be from 10 to 1000, got {dpi}")
    out = Path(out)
    if out.suffix.lower() != ".gif":
        raise ValueError(f"the animation is written as a GIF; give an output path ending in .gif, got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    from PIL import Image

    if view == "operator":
        fig = new_figure(10.0, 5.0, dpi)
        axes = None
    else:
        fig = developer_view(rv, rv.methods("attribution"), episode=episode, cursor_step=int(frames[0]), dpi=dpi)
        animated = list(fig.xai_cursors)
        if getattr(fig, "xai_trust_label", None) is not None:  # the untrusted label follows the cursor
            animated.append(fig.xai_trust_label)
        for artist in animated:
            artist.set_animated(True)  # left out of the background, drawn per frame
        fig.canvas.draw()
        background = fig.canvas.copy_from_bbox(fig.bbox)
    images = []
    bar = tqdm(total=len(frames), desc=f"animating {method}", unit="frame", file=sys.stderr, disable=not progress,
               leave=False)
    for step in frames:
        if view == "operator":
            axes = draw_operator_frame(fig, rv, method, episode, int(step), axes)
            fig.canvas.draw()
        else:
            fig.canvas.restore_region(background)
            for line in fig.xai_cursors:
                line.set_xdata([step * rv.control_period_s] * 2)
                line.axes.draw_artist(line)
            if getattr(fig, "xai_trust_label", None) is not None and set_cursor_label(fig, int(step)):
                fig.draw_artist(fig.xai_trust_label)
        rgba = np.asarray(fig.canvas.buffer_rgba())
        frame = Image.fromarray(rgba[..., :3].copy())
        # one palette for all frames (taken from the first): pillow then stores only what changed between frames
        images.append(frame.quantize(colors=255, method=Image.Quantize.MEDIANCUT) if not images
                      else frame.quantize(palette=images[0], dither=Image.Dither.NONE))
        bar.update(1)
    bar.close()
    import io

    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=int(round(1000.0 / fps)),
                   loop=0, optimize=False)
    write_bytes_atomic(out, buf.getvalue())  # written whole, then renamed: no half GIF on a full disk
    return out
