"""Pictures of recorded episodes: the paper's 3D landing-trajectory figure and a top-down
animation of the swarm (GIF), both from a `Recording`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from safeswarm.evaluation.record import Recording
from safeswarm.files import write_atomic
from safeswarm.world.world import CRASHED, LANDED

LEGEND_DRONES = 8  # drones up to which the 3D figure names each in a legend


def _atomic_save(fig_or_anim, path: Path, **kw) -> None:
    save = fig_or_anim.save if hasattr(fig_or_anim, "to_jshtml") else fig_or_anim.savefig
    write_atomic(path, lambda tmp: save(tmp, **kw))


def _cylinder(ax, x, y, r, h, color, alpha):
    theta = np.linspace(0, 2 * np.pi, 24)
    z = np.array([0.0, h])
    t, zz = np.meshgrid(theta, z)
    ax.plot_surface(x + r * np.cos(t), y + r * np.sin(t), zz, color=color, alpha=alpha, linewidth=0)


def _box(ax, x, y, hx, hy, h, color, alpha):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    c = np.array([[x - hx, y - hy], [x + hx, y - hy], [x + hx, y + hy], [x - hx, y + hy]])
    bottom = [(px, py, 0.0) for px, py in c]
    top = [(px, py, h) for px, py in c]
    faces = [bottom, top] + [[bottom[i], bottom[(i + 1) % 4], top[(i + 1) % 4], top[i]] for i in range(4)]
    ax.add_collection3d(Poly3DCollection(faces, facecolor=color, alpha=alpha, edgecolor="none"))


def plot_3d(rec: Recording, episode: int, path: Path, title: str | None = None) -> Path:
    """Each drone's path from start (circle) to its end (triangle: landed; cross: crashed),
    its pad, the static obstacles and the pedestrians' paths, in 3D."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_end = int(rec.steps[episode]) + 1
    pos = rec.drone_pos[episode, :t_end]
    status = rec.status[episode, t_end - 1]
    fig = plt.figure(figsize=(8, 6.5))
    ax = fig.add_subplot(projection="3d")
    colors = plt.cm.tab10(np.arange(pos.shape[1]) % 10)
    for c in rec.cyl[episode]:
        _cylinder(ax, *c, color="0.45", alpha=0.35)
    for b in rec.box[episode]:
        _box(ax, *b, color="0.45", alpha=0.35)
    for p in range(rec.ped_pos.shape[2]):
        track = rec.ped_pos[episode, :t_end, p]
        ax.plot(track[:, 0], track[:, 1], 0.0, color="tab:brown", lw=0.8, alpha=0.6)
        _cylinder(ax, *track[-1], rec.meta["pedestrian_radius"], rec.meta["pedestrian_height"], "tab:brown", 0.25)
    for i in range(pos.shape[1]):
        pad = rec.pad_pos[episode, :t_end, i]
        ax.plot(pad[:, 0], pad[:, 1], pad[:, 2], color=colors[i], lw=3, alpha=0.35)
        _cylinder(ax, pad[-1, 0], pad[-1, 1], rec.meta["pad_radius"], rec.meta["pad_height"], colors[i], 0.3)
        ax.plot(pos[:, i, 0], pos[:, i, 1], pos[:, i, 2], color=colors[i], lw=1.6, label=f"drone {i}")
        ax.scatter(*pos[0, i], color=colors[i], marker="o", s=25)
        end = {LANDED: "^", CRASHED: "x"}.get(int(status[i]), "s")
        ax.scatter(*pos[-1, i], color=colors[i], marker=end, s=50)
    half = np.asarray(rec.meta["arena"]) / 2
    ax.set(xlim=(-half[0], half[0]), ylim=(-half[1], half[1]), zlim=(0, rec.meta["ceiling"]),
           xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
    landed = int((status == LANDED).sum())
    ax.set_title(title or f"{rec.meta['scenario']}, episode {episode}: {landed}/{pos.shape[1]} landed, "
                          f"{(t_end - 1) * rec.dt:.1f} s")
    if pos.shape[1] <= LEGEND_DRONES:
        ax.legend(loc="upper left", fontsize=8)
    else:  # a legend of dozens of drones covers the scene; the markers say it instead
        ax.text2D(0.0, 0.98, "o start   ^ landed   x crashed   s flying; each pad in its drone's colour",
                  transform=ax.transAxes, fontsize=8, va="top")
    fig.tight_layout()
    _atomic_save(fig, path, dpi=110)
    plt.close(fig)
    return path


def animate_top_down(rec: Recording, episode: int, path: Path, fps: int = 10, max_frames: int = 120) -> Path:
    """Top-down GIF: drones (coloured, trail behind), their pads, obstacles, pedestrians; at
    most `max_frames` frames (sped up for long episodes), small enough for a report page."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.patches import Circle, Rectangle

    t_end = int(rec.steps[episode]) + 1
    stride = max(1, -(-t_end // max_frames))
    frames = list(range(0, t_end, stride)) + [t_end - 1]
    pos, pads, peds = rec.drone_pos[episode], rec.pad_pos[episode], rec.ped_pos[episode]
    n = pos.shape[1]
    colors = plt.cm.tab10(np.arange(n) % 10)
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    half = np.asarray(rec.meta["arena"]) / 2
    ax.set(xlim=(-half[0], half[0]), ylim=(-half[1], half[1]), aspect="equal", xlabel="x (m)", ylabel="y (m)")
    for c in rec.cyl[episode]:
        ax.add_patch(Circle(c[:2], c[2], color="0.5"))
    for b in rec.box[episode]:
        ax.add_patch(Rectangle(b[:2] - b[2:4], 2 * b[2], 2 * b[3], color="0.5"))
    pad_patches = [ax.add_patch(Circle(pads[0, i, :2], rec.meta["pad_radius"], color=colors[i], alpha=0.3))
                   for i in range(n)]
    ped_patches = [ax.add_patch(Circle(peds[0, p], rec.meta["pedestrian_radius"], color="tab:brown", alpha=0.7))
                   for p in range(peds.shape[1])]
    trails = [ax.plot([], [], color=colors[i], lw=1)[0] for i in range(n)]
    dots = ax.scatter(pos[0, :, 0], pos[0, :, 1], c=colors, s=30, zorder=3)
    clock = ax.set_title("")

    def draw(t):
        for i in range(n):
            pad_patches[i].center = pads[t, i, :2]
            trails[i].set_data(pos[: t + 1, i, 0], pos[: t + 1, i, 1])
        for p, patch in enumerate(ped_patches):
            patch.center = peds[t, p]
        dots.set_offsets(pos[t, :, :2])
        landed = int((rec.status[episode, t] == LANDED).sum())
        clock.set_text(f"{rec.meta['scenario']}  t = {t * rec.dt:4.1f} s  landed {landed}/{n}")
        return [*pad_patches, *ped_patches, *trails, dots, clock]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    _atomic_save(anim, path, writer=PillowWriter(fps=fps), dpi=72)
    plt.close(fig)
    return path
