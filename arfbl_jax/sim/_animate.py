"""The arm in motion: an animated GIF of a run from the arm's forward kinematics."""

from pathlib import Path

import jax
import numpy as np

from ..core._files import atomic_write, check_writable, new_figure
from ..core._style import styled
from ._simulate import Solution

# The actual arm and path, the desired path, the payload: the palette's blue, orange, vermillion.
_ARM, _DESIRED, _PAYLOAD = "#0072B2", "#E69F00", "#D55E00"


@styled
def animate(
    solution: Solution,
    arm,
    path,
    *,
    fps: float = 20.0,
    speed: float = 1.0,
    title: str | None = None,
    dpi: int = 80,
) -> Path:
    """Write ``path`` (``.gif``): the run ``solution`` of ``arm`` (the plant it ran
    on, with its payload if it held one) in motion, beside its tracking error.

    The arm's links join the points of ``arm.skeleton(q)`` at each saved time; the
    desired and the actual tip paths are drawn behind it, the payload (``arm.held_mass(t)``
    above 0) as a dot at the tip, and a cursor moves along ``||e||(t)``.  A planar arm
    (every point at ``z = 0``, as the RR arm's vertical plane) is drawn in 2-D, a
    chain in 3-D.  ``fps`` frames per second of playback, ``speed`` simulated seconds
    per second of playback.  In a notebook, ``IPython.display.Image(path)`` shows it."""
    path = check_writable(path)
    if path.suffix.lower() != ".gif":
        raise ValueError(f"{path}: animate writes a GIF (.gif), not {path.suffix or 'a file without suffix'}")
    if not (fps > 0 and speed > 0):
        raise ValueError(f"animate: fps and speed must be > 0, got fps = {fps}, speed = {speed}")
    ts = np.asarray(solution.ts)
    q, q_des = np.asarray(solution.obs.q), np.asarray(solution.obs.q_des)
    e = np.linalg.norm(np.asarray(solution.obs.e), axis=-1)
    frames = np.unique(np.searchsorted(ts, np.arange(ts[0], ts[-1] + 1e-12, speed / fps)).clip(0, len(ts) - 1))
    points = np.asarray(jax.vmap(arm.skeleton)(q))  # (time, point, 3)
    desired_tip = np.asarray(jax.vmap(arm.skeleton)(q_des))[:, -1]
    held = np.asarray(jax.vmap(arm.held_mass)(ts))
    planar = bool(np.allclose(points[..., 2], 0.0) and np.allclose(desired_tip[:, 2], 0.0))
    dims = 2 if planar else 3

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = new_figure(figsize=(8.0, 4.2), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)  # rendered to pixels, frame by frame
    grid = fig.add_gridspec(1, 2, width_ratios=(1.3, 1.0))
    ax = fig.add_subplot(grid[0], **({} if planar else {"projection": "3d"}))
    err = fig.add_subplot(grid[1])
    every = np.concatenate([points.reshape(-1, 3), desired_tip])
    centre, half = (every.max(0) + every.min(0)) / 2, 0.55 * np.ptp(every, 0).max()
    for set_lim, c in zip((ax.set_xlim, ax.set_ylim, *(() if planar else (ax.set_zlim,))), centre):
        set_lim(c - half, c + half)
    if planar:
        ax.set_aspect("equal")
    else:
        ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if not planar:
        ax.set_zlabel("z [m]")
    ax.plot(*desired_tip[:, :dims].T, color=_DESIRED, lw=1.0, ls="--", label="desired tip path")
    (trail,) = ax.plot([], [], *([[]] * (dims - 2)), color=_ARM, lw=1.0, alpha=0.6, label="tip path")
    (links,) = ax.plot([], [], *([[]] * (dims - 2)), color=_ARM, lw=3.0, marker="o", ms=4, label="arm")
    (payload,) = ax.plot([], [], *([[]] * (dims - 2)), "o", color=_PAYLOAD, ms=9, label="payload")
    fig.legend(loc="lower left", fontsize=7, ncols=4, frameon=False)
    err.plot(ts, e, color=_ARM, lw=1.0)
    err.set_yscale("log" if np.all(e[1:] > 0) and e.max() > 10 * e[1:].min() else "linear")
    err.set_xlabel("t [s]")
    err.set_ylabel("||e|| [rad]")
    cursor = err.axvline(ts[0], color="k", lw=0.8)
    fig.suptitle(title or "", fontsize=10)

    def draw(k: int):
        p = points[k]
        links.set_data(p[:, 0], p[:, 1])
        trail.set_data(points[: k + 1, -1, 0], points[: k + 1, -1, 1])
        tip = p[-1:] if held[k] > 0 else np.zeros((0, 3))
        payload.set_data(tip[:, 0], tip[:, 1])
        if not planar:
            links.set_3d_properties(p[:, 2])
            trail.set_3d_properties(points[: k + 1, -1, 2])
            payload.set_3d_properties(tip[:, 2])
        cursor.set_xdata([ts[k], ts[k]])
        err.set_title(f"t = {ts[k]:.2f} s", fontsize=9)

    images = []
    for k in frames:
        draw(int(k))
        fig.canvas.draw()
        images.append(_image(fig))
    atomic_write(path, lambda tmp: _save_gif(images, tmp, 1000.0 / fps))
    return path


def _image(fig):
    from PIL import Image

    rgba = np.asarray(fig.canvas.buffer_rgba())
    return Image.fromarray(rgba[..., :3]).quantize(colors=64, dither=0)


def _save_gif(images, path, ms_per_frame: float) -> None:
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:], duration=ms_per_frame, loop=0)
