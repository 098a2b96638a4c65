"""Pictures of a run, headless (matplotlib Agg): the arena with the track and every robot's
trajectory, an animated GIF, the MCR and SRP curves, and the paper's figures of a results.json.

    render_run(Path("runs/first"), Path("runs/first/trajectories.png"), gif=Path("run.gif"),
               mcr_out=Path("mcr.png"), srp_out=Path("srp.png"))

Reads the run directory: run.json (the track), poses.npz (poses every k-th tick and where
collision avoidance took over, engine.rundir.write_poses), rewards.npz (MCR, SRP). The frame
drawing (new_figure, draw_frame, figure_rgb) is shared with the PettingZoo environment's render().
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle, PathPatch, Rectangle
from matplotlib.path import Path as MplPath

from qrts_swarm.core.config import RobotConfig
from qrts_swarm.core.metrics import mcr, srp_per_episode
from qrts_swarm.core.tracks import Track, TrackError, get_track
from qrts_swarm.engine import rundir

FRAME_SIZE = (6.4, 4.4)  # inches: the 3.2 x 2 m arena plus a margin and a title
DPI = 100
GIF_FRAMES = 120  # frames of the animation, spread over the last episode
GIF_FPS = 15
TAIL_SAMPLES = 40  # recorded poses drawn behind each robot in a GIF frame
AVOIDING_COLOUR = "#d62728"
ROBOT_RADIUS = RobotConfig().diameter / 2


class RenderError(ValueError):
    """A run directory cannot be drawn; the one-line message names the file and the fix."""


def new_figure(size: tuple[float, float] = FRAME_SIZE) -> Figure:
    """A figure on the Agg canvas, outside pyplot: no window, no global state, safe headless."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = Figure(figsize=size, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def draw_arena(ax, track: Track, arena: tuple[float, float, float, float]) -> None:
    """The arena rectangle and the track: the ring shaded, both borders drawn."""
    x_min, x_max, y_min, y_max = arena
    ax.add_patch(Rectangle((x_min, y_min), x_max - x_min, y_max - y_min, fill=False, lw=1.5, color="black"))
    outer, inner = np.vstack([track.outer, track.outer[:1]]), np.vstack([track.inner, track.inner[:1]])
    ring = MplPath.make_compound_path(MplPath(outer), MplPath(inner[::-1]))  # a hole needs the reverse winding
    ax.add_patch(PathPatch(ring, facecolor="#e8e8e8", edgecolor="none", zorder=0))
    for border in (outer, inner):
        ax.plot(border[:, 0], border[:, 1], color="#555555", lw=1.2, zorder=1)
    ax.set_xlim(x_min - 0.1, x_max + 0.1)
    ax.set_ylim(y_min - 0.1, y_max + 0.1)
    ax.set_aspect("equal")
    ax.set_axis_off()  # the arena rectangle is the frame


def draw_robots(ax, poses: np.ndarray, avoiding: np.ndarray | None = None, colours=None) -> None:
    """Robots at poses (3, N) as discs with a heading tick; red while in collision avoidance."""
    n = poses.shape[1]
    avoiding = np.zeros(n, bool) if avoiding is None else np.asarray(avoiding, bool)
    for i in range(n):
        x, y, theta = poses[:, i]
        face = AVOIDING_COLOUR if avoiding[i] else (colours[i] if colours is not None else "#ffd700")
        ax.add_patch(Circle((x, y), ROBOT_RADIUS, facecolor=face, edgecolor="black", lw=0.8, zorder=4))
        ax.plot([x, x + ROBOT_RADIUS * np.cos(theta)], [y, y + ROBOT_RADIUS * np.sin(theta)],
                color="black", lw=1.2, zorder=5)


def draw_frame(fig: Figure, track: Track, arena, poses: np.ndarray, avoiding: np.ndarray | None = None,
               title: str = "", tails: np.ndarray | None = None) -> None:
    """Redraw `fig` as one frame: arena, track, robots; tails (K, 3, N) recent poses as lines."""
    fig.clear()
    ax = fig.add_axes((0.01, 0.01, 0.98, 0.92))
    draw_arena(ax, track, arena)
    colours = _colours(poses.shape[1])
    if tails is not None:
        for i in range(poses.shape[1]):
            ax.plot(tails[:, 0, i], tails[:, 1, i], color=colours[i], lw=1.0, alpha=0.8, zorder=2)
    draw_robots(ax, poses, avoiding, colours if tails is not None else None)
    ax.set_title(title, fontsize=10)


def figure_rgb(fig: Figure) -> np.ndarray:
    """The figure as an (H, W, 3) uint8 image."""
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def _colours(n: int) -> list:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _save_png(fig: Figure, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    rundir.atomic_write_bytes(path, buf.getvalue())


class RunData:
    """What a run directory holds for drawing (loaded once)."""

    def __init__(self, run: Path):
        self.run = Path(run)
        try:
            meta = json.loads((self.run / "run.json").read_text())
            self.config = meta["config"]
            self.run_id = meta.get("run_id", self.run.name)
            self.iterations = int(self.config["iterations"])
            self.arena = tuple(self.config.get("robot", {}).get("arena", RobotConfig().arena))
            track = self.config["track"]
        except FileNotFoundError:
            raise RenderError(f"{self.run}: no run.json; pass the directory a `qrts-swarm run --out` wrote") from None
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
            raise RenderError(f"{self.run / 'run.json'}: not a run.json ({type(exc).__name__}: {exc})") from None
        try:
            self.track = get_track(track)
        except TrackError as exc:
            raise RenderError(f"{self.run / 'run.json'}: its track cannot be loaded: {exc}") from None

    def poses(self) -> tuple[np.ndarray, int, np.ndarray]:
        try:
            return rundir.load_poses(self.run / "poses.npz")
        except rundir.CheckpointError as exc:
            raise RenderError(str(exc)) from None

    def rewards(self) -> tuple[np.ndarray, np.ndarray]:
        try:
            with np.load(self.run / "rewards.npz", allow_pickle=False) as data:
                return np.array(data["rewards"]), np.array(data["inside"], dtype=bool)
        except FileNotFoundError:
            raise RenderError(f"{self.run}: no rewards.npz; the run has not finished writing") from None
        except Exception as exc:
            raise RenderError(f"{self.run / 'rewards.npz'}: unreadable ({type(exc).__name__}: {exc})") from None


def _episode_breaks(poses: np.ndarray, every: int, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """poses (T', 3, A) with a NaN row before every episode start (robots jump there), and each
    row's episode index, so a line plot does not join one episode's end to the next one's start."""
    episode = np.arange(len(poses)) * every // iterations
    starts = np.flatnonzero(np.diff(episode)) + 1
    broken = np.insert(poses.astype(np.float64), starts, np.nan, axis=0)
    return broken, np.insert(episode, starts, -1)


def trajectories_png(data: RunData, out: Path) -> Path:
    """Every robot's trajectory: earlier episodes faint, the last one in colour, avoidance in red."""
    poses, every, avoiding = data.poses()
    if len(poses) == 0:
        raise RenderError(f"{data.run / 'poses.npz'}: no poses recorded (a run of 0 ticks)")
    broken, episode = _episode_breaks(poses, every, data.iterations)
    last = episode.max()
    n = poses.shape[2]
    colours = _colours(n)
    fig = new_figure((7.2, 5.2))
    ax = fig.add_axes((0.01, 0.08, 0.98, 0.85))
    draw_arena(ax, data.track, data.arena)
    earlier, final = np.where(episode[:, None, None] < last, broken, np.nan), np.where(
        episode[:, None, None] == last, broken, np.nan)
    for i in range(n):
        ax.plot(earlier[:, 0, i], earlier[:, 1, i], color=colours[i], lw=0.5, alpha=0.15, zorder=2)
        ax.plot(final[:, 0, i], final[:, 1, i], color=colours[i], lw=1.3, zorder=3, label=f"a{i}")
    taken_over = np.argwhere(avoiding)  # (K, 2) sample index, robot
    if len(taken_over):
        ax.scatter(poses[taken_over[:, 0], 0, taken_over[:, 1]], poses[taken_over[:, 0], 1, taken_over[:, 1]],
                   s=6, color=AVOIDING_COLOUR, zorder=3.5, label="collision avoidance")
    draw_robots(ax, poses[-1].astype(np.float64), avoiding[-1], colours)
    episodes = int(last) + 1
    ax.set_title(f"{data.run_id}: {n} robot(s), {data.config['track']}, {episodes} episode(s) "
                 f"(last in colour), poses every {every} ticks", fontsize=9)
    fig.legend(loc="lower center", fontsize=7, ncol=min(n + 1, 6), frameon=False)
    _save_png(fig, out)
    return out


def trajectories_gif(data: RunData, out: Path, frames: int = GIF_FRAMES, fps: int = GIF_FPS) -> Path:
    """An animation of the last episode: robots with their recent tails, red while avoiding."""
    try:
        import PIL  # noqa: F401  (matplotlib's PillowWriter needs it)
    except ImportError:
        raise RenderError("--gif needs pillow, which is not installed: pip install pillow") from None
    from matplotlib.animation import FuncAnimation, PillowWriter

    poses, every, avoiding = data.poses()
    episode = np.arange(len(poses)) * every // data.iterations
    in_last = np.flatnonzero(episode == episode.max())
    picks = in_last[np.unique(np.linspace(0, len(in_last) - 1, min(frames, len(in_last))).astype(int))]
    fig = new_figure()
    start = in_last[0]

    def frame(k: int):
        index = picks[k]
        tail = poses[max(start, index - TAIL_SAMPLES):index + 1].astype(np.float64)
        tick = index * every
        draw_frame(fig, data.track, data.arena, poses[index].astype(np.float64), avoiding[index],
                   title=f"{data.run_id}: tick {tick:,} (episode {episode[index] + 1})", tails=tail)
        return []

    animation = FuncAnimation(fig, frame, frames=len(picks), blit=False)
    tmp = out.with_name(f".{out.name}.tmp.gif")  # PillowWriter writes a path: write aside, then rename
    try:
        animation.save(str(tmp), writer=PillowWriter(fps=fps))
        rundir.atomic_write_bytes(out, tmp.read_bytes())
    finally:
        tmp.unlink(missing_ok=True)
    return out


def mcr_png(data: RunData, out: Path) -> Path:
    """The movmean-smoothed MCR curve (eq. 4), as the run directory's mcr.png."""
    rewards, _ = data.rewards()
    agents = rewards.shape[1]
    window = rundir.smoothing_window(agents, len(rewards))
    rundir.write_mcr_plot(out, {f"{agents} agent(s)": mcr(rewards)},
                          f"{data.run_id}: MCR, {agents} agent(s), {data.config.get('aggregation')}", window)
    return out


def srp_png(data: RunData, out: Path) -> Path:
    """SRP (eq. 5) of each whole episode."""
    _, inside = data.rewards()
    whole = len(inside) // data.iterations * data.iterations
    if whole == 0:
        raise RenderError(f"{data.run}: no whole episode of {data.iterations} ticks to draw SRP over")
    per_episode = srp_per_episode(inside[:whole], data.iterations)
    fig = new_figure((7, 4))
    ax = fig.add_subplot()
    ax.plot(np.arange(1, len(per_episode) + 1), per_episode, marker="o" if len(per_episode) < 40 else None, lw=1.3)
    ax.set_xlabel(f"episode ({data.iterations:,} iterations each)")
    ax.set_ylabel("SRP, % of iterations inside the track")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.set_title(f"{data.run_id}: SRP per episode, {inside.shape[1]} agent(s)")
    fig.tight_layout()
    _save_png(fig, out)
    return out


def render_run(run: Path, out: Path, *, gif: Path | None = None, mcr_out: Path | None = None,
               srp_out: Path | None = None, results: dict[str, Any] | None = None,
               results_out: Path | None = None) -> list[Path]:
    """Draw what is asked of run directory `run`; returns the files written.

    out: the trajectories PNG; gif: the animation; mcr_out / srp_out: the curves (SRP needs a
    whole episode); results (a parsed results.json of `qrts-swarm experiment`) -> the paper's
    figures into results_out (default: beside out).
    """
    data = RunData(run)
    written = [trajectories_png(data, out)]
    if gif is not None:
        written.append(trajectories_gif(data, gif))
    if mcr_out is not None:
        written.append(mcr_png(data, mcr_out))
    if srp_out is not None and len(data.rewards()[1]) >= data.iterations:
        written.append(srp_png(data, srp_out))
    if results is not None:
        from qrts_swarm.ops.plots import write_figures

        written.extend(write_figures(results, results_out or out.parent))
    return written


def render_run_directory(run: Path) -> list[Path]:
    """The PNGs every run directory gets at its end, from what it holds: trajectories.png (if it
    recorded poses.npz) and srp.png (if it has a whole episode); mcr.png comes with the results."""
    data, written = RunData(run), []
    if (data.run / "poses.npz").exists():
        written.append(trajectories_png(data, data.run / "trajectories.png"))
    if len(data.rewards()[1]) >= data.iterations:
        written.append(srp_png(data, data.run / "srp.png"))
    return written
