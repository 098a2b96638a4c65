"""Every picture qrts-swarm draws, headless (matplotlib's Agg canvas, outside pyplot), and the one
place that writes them (save_png: savefig into memory, then engine.rundir.atomic_write_bytes).

    run_directory_pictures(Path("runs/first"))   # mcr.png, trajectories.png, srp.png: what the run holds
    render_run(Path("runs/first"), Path("run.png"), gif=Path("run.gif"), mcr_out=Path("mcr.png"),
               srp_out=Path("srp.png"))          # `qrts-swarm render`
    write_figures(results, Path("docs/figures"))        # the paper's figures of a results.json
    write_study_figures(results, Path("runs/study"))    # the reproduction study's

A run directory is read through RunData: run.json (the track), poses.npz (poses every k-th tick and
where collision avoidance took over, engine.rundir.write_poses), rewards.npz (MCR, SRP). The
paper's figures are drawn from results.json alone (ops/analysis/experiments.py writes it): Fig. 6/7
(MCR over step delays), Fig. 8 (MCR over 1/4/8 agents, with convergence), Fig. 9 (SRP per
episode), Table 2 (as a PNG table, ours beside the paper's), Fig. 10 (dynamic track). The frame
drawing (new_figure, draw_frame, figure_rgb) is shared with the PettingZoo environment's render().
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle, PathPatch, Rectangle
from matplotlib.path import Path as MplPath

from qrts_swarm.core.config import RobotConfig
from qrts_swarm.core.metrics import mcr, movmean, srp_per_episode
from qrts_swarm.core.tracks import Track, TrackError, create_track, get_track
from qrts_swarm.core.sites import agent_site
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


def new_figure(size: tuple[float, float] = FRAME_SIZE, dpi: int = DPI) -> Figure:
    """A figure on the Agg canvas, outside pyplot: no window, no global state, safe headless."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = Figure(figsize=size, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _subplots(size: tuple[float, float], *grid: int, dpi: int = 110, **kwargs: Any) -> tuple[Figure, Any]:
    """A new figure and its axes (Figure.subplots: one Axes, or an array of them for a grid)."""
    fig = new_figure(size, dpi)
    return fig, fig.subplots(*grid, **kwargs)


def save_png(fig: Figure, path: Path, *, tight_layout: bool = True) -> Path:
    """Write `fig` as a PNG at `path`, atomically (a crash never leaves half a picture under the name)."""
    if tight_layout:
        fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    rundir.atomic_write_bytes(path, buf.getvalue())
    return path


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
            self.sites = int(self.config.get("sites", 1))
            site_tracks = list(self.config.get("site_tracks") or [track] * self.sites)
        except FileNotFoundError:
            raise RenderError(f"{self.run}: no run.json; pass the directory a `qrts-swarm run --out` wrote") from None
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
            raise RenderError(f"{self.run / 'run.json'}: not a run.json ({type(exc).__name__}: {exc})") from None
        try:
            self.track = get_track(track)
            self.site_tracks = [get_track(name) for name in site_tracks]  # robot i is in site i mod sites
        except TrackError as exc:
            raise RenderError(f"{self.run / 'run.json'}: its track cannot be loaded: {exc}") from None

    def column_sites(self, n: int) -> np.ndarray:
        """(n,) the site of each robot column: robot i is in site i mod sites (core/sites.py); a bus run's columns
        are its agents in summary.json's `agent_ids` (a spawned a5 is column 4 of a0-a3, a5), each in its site."""
        try:
            ids = json.loads((self.run / "summary.json").read_text()).get("agent_ids")
        except (OSError, ValueError, AttributeError):
            ids = None
        if isinstance(ids, list) and len(ids) == n and all(isinstance(a, str) for a in ids):
            return np.array([agent_site(a, self.sites) for a in ids], dtype=np.int64)
        return np.arange(n) % self.sites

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
    episodes = int(last) + 1
    title = f"{n} robot(s), {data.config['track']}, {episodes} episode(s) (last in colour), poses every {every} ticks"
    if data.sites == 1:
        fig = new_figure((7.2, 5.2))
        _trajectory_panel(fig.add_axes((0.01, 0.08, 0.98, 0.85)), data.track, data.arena, poses, broken, episode,
                          avoiding, np.arange(n), colours)
        fig.axes[0].set_title(f"{data.run_id}: {title}", fontsize=9)
        fig.legend(loc="lower center", fontsize=7, ncol=min(n + 1, 6), frameon=False)
        return save_png(fig, out, tight_layout=False)
    fig = new_figure(_site_grid_size(data.sites))
    for site, ax in enumerate(_site_axes(fig, data.sites)):
        robots = np.flatnonzero(data.column_sites(n) == site)
        _trajectory_panel(ax, data.site_tracks[site], data.arena, poses, broken, episode, avoiding, robots, colours)
        ax.set_title(_site_title(data, site), fontsize=8)
    fig.suptitle(f"{data.run_id}: {title}, {data.sites} sites", fontsize=9)
    return save_png(fig, out, tight_layout=False)


def _site_grid(sites: int) -> tuple[int, int]:
    """(columns, rows) of a near-square grid of `sites` panels."""
    columns = math.ceil(math.sqrt(sites))
    return columns, math.ceil(sites / columns)


def _site_grid_size(sites: int) -> tuple[float, float]:
    columns, rows = _site_grid(sites)
    return 3.6 * columns, 2.5 * rows + 0.5


def _site_axes(fig: Figure, sites: int) -> list:
    """One axes per site, in a near-square grid under a title line: each site in its own arena frame."""
    columns, rows = _site_grid(sites)
    return [fig.add_axes((column / columns, 1 - (row + 1) * 0.92 / rows - 0.04, 1 / columns, 0.88 / rows))
            for row, column in (divmod(site, columns) for site in range(sites))]


def _site_title(data: RunData, site: int) -> str:
    return f"site {site}: {data.site_tracks[site].name}, a{site}, a{site + data.sites}, ..."


def _trajectory_panel(ax, track: Track, arena, poses, broken, episode, avoiding, robots, colours) -> None:
    """The trajectories of `robots` (indices into the pose arrays' robot axis) in one arena."""
    last = episode.max()
    earlier, final = np.where(episode[:, None, None] < last, broken, np.nan), np.where(
        episode[:, None, None] == last, broken, np.nan)
    draw_arena(ax, track, arena)
    for i in robots:
        ax.plot(earlier[:, 0, i], earlier[:, 1, i], color=colours[i], lw=0.5, alpha=0.15, zorder=2)
        ax.plot(final[:, 0, i], final[:, 1, i], color=colours[i], lw=1.3, zorder=3, label=f"a{i}")
    mine = np.zeros(poses.shape[2], dtype=bool)
    mine[robots] = True
    taken_over = np.argwhere(avoiding & mine)  # (K, 2) sample index, robot
    if len(taken_over):
        ax.scatter(poses[taken_over[:, 0], 0, taken_over[:, 1]], poses[taken_over[:, 0], 1, taken_over[:, 1]],
                   s=6, color=AVOIDING_COLOUR, zorder=3.5, label="collision avoidance")
    draw_robots(ax, poses[-1][:, robots].astype(np.float64), avoiding[-1][robots], [colours[i] for i in robots])


def trajectories_gif(data: RunData, out: Path, frames: int = GIF_FRAMES, fps: int = GIF_FPS) -> Path:
    """An animation of the last episode: robots with their recent tails, red while avoiding."""
    poses, every, avoiding = data.poses()
    episode = np.arange(len(poses)) * every // data.iterations
    in_last = np.flatnonzero(episode == episode.max())
    picks = in_last[np.unique(np.linspace(0, len(in_last) - 1, min(frames, len(in_last))).astype(int))]
    fig = new_figure() if data.sites == 1 else new_figure(_site_grid_size(data.sites))
    start = in_last[0]

    def frame(k: int) -> None:
        index = picks[k]
        tail = poses[max(start, index - TAIL_SAMPLES):index + 1].astype(np.float64)
        title = f"{data.run_id}: tick {index * every:,} (episode {episode[index] + 1})"
        if data.sites == 1:
            draw_frame(fig, data.track, data.arena, poses[index].astype(np.float64), avoiding[index], title=title,
                       tails=tail)
            return
        fig.clear()
        colours = _colours(poses.shape[2])
        for site, ax in enumerate(_site_axes(fig, data.sites)):  # robot i is in site i mod sites
            robots = np.flatnonzero(data.column_sites(poses.shape[2]) == site)
            draw_arena(ax, data.site_tracks[site], data.arena)
            for i in robots:
                ax.plot(tail[:, 0, i], tail[:, 1, i], color=colours[i], lw=1.0, alpha=0.8, zorder=2)
            draw_robots(ax, poses[index][:, robots].astype(np.float64), avoiding[index][robots],
                        [colours[i] for i in robots])
            ax.set_title(_site_title(data, site), fontsize=8)
        fig.suptitle(title, fontsize=9)

    return save_gif(fig, frame, len(picks), out, fps)


def save_gif(fig: Figure, draw: Callable[[int], None], frames: int, out: Path, fps: int) -> Path:
    """Animate `fig` through draw(k), k = 0 .. frames - 1, into a GIF at `out`, atomically (needs pillow)."""
    try:
        import PIL  # noqa: F401  (matplotlib's PillowWriter needs it)
    except ImportError:
        raise RenderError("--gif needs pillow, which is not installed: pip install pillow") from None
    from matplotlib.animation import FuncAnimation, PillowWriter

    animation = FuncAnimation(fig, lambda k: draw(k) or [], frames=frames, blit=False)
    tmp = out.with_name(f".{out.name}.tmp.gif")  # PillowWriter writes a path: write aside, then rename
    try:
        animation.save(str(tmp), writer=PillowWriter(fps=fps))
        rundir.atomic_write_bytes(out, tmp.read_bytes())
    finally:
        tmp.unlink(missing_ok=True)
    return out


def mcr_png(data: RunData, out: Path, *, run_directory: bool = False) -> Path:
    """The movmean-smoothed MCR curve (eq. 4). `render` titles it with the run id and counts every
    recorded reward column; the run directory's own mcr.png (run_directory=True) counts the configured
    agents, as summary.json's window does (a bus run's late joiner adds a column, not an agent)."""
    rewards, _ = data.rewards()
    agents = int(data.config["agents"]) if run_directory else rewards.shape[1]
    window = rundir.smoothing_window(agents, len(rewards))
    title = f"MCR, {agents} agent(s), {data.config.get('aggregation')}"
    fig, ax = _subplots((7, 4))
    ax.plot(np.arange(1, len(rewards) + 1), movmean(mcr(rewards), window), label=f"{agents} agent(s)", lw=1.4)
    ax.set_xlabel("iteration")
    ax.set_ylabel(f"MCR (movmean, k={window:,})")
    ax.set_title(title if run_directory else f"{data.run_id}: {title}")
    ax.grid(alpha=0.3)
    return save_png(fig, out)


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
    return save_png(fig, out)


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
        written.extend(write_figures(results, results_out or out.parent))
    return written


def run_directory_pictures(run: Path) -> list[Path]:
    """The PNGs a run directory gets once its engine has written the data (`qrts-swarm run`, either
    engine): mcr.png (if it ran a tick), trajectories.png (if it recorded poses.npz) and srp.png (if
    it has a whole episode)."""
    data, written = RunData(run), []
    rewards, inside = data.rewards()
    if len(rewards):
        written.append(mcr_png(data, data.run / "mcr.png", run_directory=True))
    if (data.run / "poses.npz").exists():
        written.append(trajectories_png(data, data.run / "trajectories.png"))
    if len(inside) >= data.iterations:
        written.append(srp_png(data, data.run / "srp.png"))
    return written


# ---- the paper's figures, from results.json alone (ops/analysis/experiments.py) ----------------

def write_figures(results: dict[str, Any], out: Path) -> list[Path]:
    """Write the PNG of every experiment in `results` into `out`; returns the paths written."""
    draw = {"step-delay-1": _step_delays, "step-delay-4": _step_delays, "agents": _agents, "srp": _srp,
            "table2": _table2, "dynamic": _dynamic}
    written = []
    for name, experiment in results["experiments"].items():
        fig = draw[name](results, [results["runs"][r] for r in experiment["runs"]], experiment)
        written.append(save_png(fig, out / experiment["figure"]))
    return written


def _mcr_axes(ax: Axes, runs: list[dict[str, Any]], label) -> None:
    for run in runs:
        ax.plot(run["mcr_iteration"], run["mcr_smoothed"], lw=1.3, label=label(run))
    windows = sorted({run["mcr_window"] for run in runs})
    ax.set_xlabel("iteration")
    ax.set_ylabel("MCR (movmean, k = " + " / ".join(f"{k:,}" for k in windows) + ")")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def _step_delays(results, runs, experiment) -> Figure:
    fig, ax = _subplots((7.5, 4.2))
    _mcr_axes(ax, runs, lambda r: f"D = {r['spec']['step_delay']}")
    agents = runs[0]["spec"]["agents"]
    ax.set_title(f"{experiment['paper']}: MCR, {agents} agent{'s' * (agents > 1)}, step delay D")
    return fig


def _agents(results, runs, experiment) -> Figure:
    fig, ax = _subplots((7.5, 4.2))

    def label(run):
        c = run["convergence_iteration"]
        return f"{run['spec']['agents']} agent(s), converged at {c:,}" if c is not None else \
            f"{run['spec']['agents']} agent(s), not converged"

    _mcr_axes(ax, runs, label)
    for line, run in zip(ax.get_lines(), runs):
        if run["convergence_iteration"] is not None:
            ax.axvline(run["convergence_iteration"], color=line.get_color(), ls="--", lw=0.8)
    ax.set_title(f"{experiment['paper']}: MCR over agents, D = 1 (dashed: convergence iteration)")
    return fig


def _srp(results, runs, experiment) -> Figure:
    fig, ax = _subplots((7.5, 4.2))
    episodes = results["protocol"]["srp_episodes"]
    for run in runs:
        curve = run["srp_per_episode"][:episodes]
        ax.plot(np.arange(1, len(curve) + 1), curve, lw=1.3, marker=".", ms=3, label=f"{run['spec']['agents']} agent(s)")
    ax.set_xlabel("training episode (5000 iterations in the paper)")
    ax.set_ylabel("SRP per episode (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{experiment['paper']}: SRP over the first {episodes} training episodes, D = 1")
    return fig


def _table2(results, runs, experiment) -> Figure:
    rows = []
    for run in runs:
        n = str(run["spec"]["agents"])
        ours, paper = run.get("evaluation"), results["paper"]["srp_final"][n]
        rows.append([n, f"{ours['srp_mean']:.2f} ± {ours['srp_std']:.2f} %" if ours else "not evaluated",
                     f"{paper['mean']:.2f} ± {paper['std']:.2f} %"])
    episodes = runs[0].get("evaluation", {}).get("episodes", 0)
    fig, ax = _subplots((6, 1.2 + 0.35 * len(rows)))
    ax.axis("off")
    table = ax.table(cellText=rows, colLabels=["agents", f"ours ({episodes} greedy episodes)", "paper (Table 2)"],
                     loc="center", cellLoc="center")
    table.scale(1, 1.5)
    ax.set_title(f"{experiment['paper']}: final SRP after training, D = 1")
    return fig


def _dynamic(results, runs, experiment) -> Figure:
    fig, axes = _subplots((11, 3.8 * len(runs)), len(runs), 2, dpi=100, squeeze=False)
    for (arena_ax, curve_ax), run, panel in zip(axes, runs, "ab"):
        spec, dyn = run["spec"], run["dynamic"]
        for name, style in ((spec["track"], "-"), (spec["switch_to"], "--")):
            track = create_track(name)
            for border in (track.inner, track.outer):
                closed = np.vstack([border, border[:1]])
                arena_ax.plot(closed[:, 0], closed[:, 1], "k" + style, lw=1)
        xy = np.asarray(dyn["trajectory_xy"])  # (P, 2, A)
        cut = dyn["trajectory_switch_index"]
        for a in range(xy.shape[2]):
            arena_ax.plot(xy[:cut, 0, a], xy[:cut, 1, a], color="tab:blue", lw=0.6, alpha=0.7)
            arena_ax.plot(xy[cut:, 0, a], xy[cut:, 1, a], color="tab:red", lw=0.6, alpha=0.7)
        arena_ax.set(xlim=(-1.6, 1.6), ylim=(-1, 1), aspect="equal")
        arena_ax.set_title(f"({panel}) {spec['track']} (solid) -> {spec['switch_to']} (dashed)\n"
                           "one run's robots: blue before, red after the switch", fontsize=9)
        curve_ax.plot(dyn["iteration"], dyn["srp"], color="tab:green", lw=0.8, label="SRP (% of agents inside)")
        curve_ax.set_ylim(-2, 102)
        curve_ax.set_xlabel("iteration of the evaluation run")
        curve_ax.set_ylabel("SRP (%)")
        curve_ax.axvline(dyn["switch_iteration"], color="k", ls=":", lw=1)
        mcr_ax = curve_ax.twinx()
        mcr_ax.plot(dyn["iteration"], dyn["mcr"], color="tab:purple", lw=0.8, label="MCR")
        mcr_ax.set_ylabel("MCR")
        curve_ax.set_title(f"({panel}) SRP, last quarter of each half: {dyn['srp_first_track_settled']:.1f} % "
                           f"before, {dyn['srp_second_track_settled']:.1f} % after the switch", fontsize=9)
        lines = curve_ax.get_lines()[:1] + mcr_ax.get_lines()
        curve_ax.legend(lines, [ln.get_label() for ln in lines], fontsize=8, loc="lower left")
    fig.suptitle(f"{experiment['paper']}: dynamic track, 4 agents, D = 1, greedy from the trained tables")
    return fig


# ---- the reproduction study (ops/analysis/study.py) -------------------------------------------

STUDY_FIGURES = {"readings": "study_readings.png", "sharing": "study_sharing.png",
                 "certificates": "study_certificates.png", "srp": "study_srp.png", "table2": "study_table2.png"}


def write_study_figures(results: dict[str, Any], out: Path) -> list[Path]:
    """The study's PNGs (STUDY_FIGURES) into `out`: curves as the median over seeds, the min-max band shaded."""
    draw = {"readings": lambda: _study_mcr(results, ["text", "figures"], (1, 4, 8), "the two readings of epsilon"),
            "sharing": lambda: _study_mcr(results, ["figures", "figures_independent"], (4, 8),
                                          "Q-RTS against independent learners (figures' reading)", single="figures"),
            "certificates": lambda: _study_mcr(results, ["figures", "figures_cert2", "figures_local",
                                                         "figures_cert2_boundary"], (4, 8),
                                               "the certificate arms (figures' reading)"),
            "srp": lambda: _study_srp(results), "table2": lambda: _study_table2(results)}
    written = []
    for key, name in STUDY_FIGURES.items():
        written.append(save_png(draw[key](), out / name))
    return written


def _seed_runs(results: dict[str, Any], arm: str, agents: int) -> list[dict[str, Any]]:
    return [results["runs"][f"{arm}_a{agents}_s{seed}"] for seed in results["arms"][arm]["seeds"]]


def _band(ax: Axes, x: Any, curves: list[list[float]], label: str, color: str | None = None) -> str:
    stacked = np.asarray(curves, dtype=float)
    (line,) = ax.plot(x, np.median(stacked, axis=0), lw=1.3, label=label, color=color)
    ax.fill_between(x, stacked.min(axis=0), stacked.max(axis=0), color=line.get_color(), alpha=0.18, lw=0)
    return line.get_color()


def _study_mcr(results, arms: list[str], agents: tuple[int, ...], title: str, single: str | None = None) -> Figure:
    fig, axes = _subplots((5.2 * len(agents), 4.0), 1, len(agents), squeeze=False)
    for ax, n in zip(axes[0], agents):
        if single is not None:
            runs = _seed_runs(results, single, 1)
            _band(ax, runs[0]["mcr_iteration"], [r["mcr_smoothed"] for r in runs], "1 agent", color="0.55")
        for arm in arms:
            if str(n) not in results["arms"].get(arm, {}).get("convergence_iteration", {}):
                continue  # an arm run at other swarm sizes only
            runs = _seed_runs(results, arm, n)
            median = results["arms"][arm]["convergence_iteration"][str(n)]["median"]
            color = _band(ax, runs[0]["mcr_iteration"], [r["mcr_smoothed"] for r in runs],
                          f"{arm} (convergence {f'{median:,.0f}' if median is not None else 'none'})")
            if median is not None:
                ax.axvline(median, color=color, ls="--", lw=0.8)
        ax.set_title(f"{n} agent{'s' * (n > 1)}", fontsize=10)
        ax.set_xscale("log")  # convergence comes within the first tenth of the run: a log axis shows it
        ax.set_xlabel("iteration (log scale)")
        ax.set_ylabel(f"MCR (movmean, k = {runs[0]['mcr_window']:,})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    seeds = len(results["arms"][arms[0]]["seeds"])
    fig.suptitle(f"MCR, {title}: median over {seeds} seeds, min-max band; dashed = median convergence (90 % of the rise)",
                 fontsize=10)
    return fig


def _study_srp(results) -> Figure:
    episodes = results["protocol"]["srp_episodes"]
    fig, axes = _subplots((15, 4.0), 1, 3)
    for ax, n in zip(axes, (1, 4, 8)):
        for arm in ("text", "figures"):
            runs = _seed_runs(results, arm, n)
            _band(ax, np.arange(1, episodes + 1), [r["srp_per_episode"][:episodes] for r in runs], arm)
        target = {"1": 90, "4": 93, "8": 98}[str(n)]
        ax.axhline(target, color="k", ls=":", lw=0.8, label=f"paper's Fig. 9 ({target} %)")
        ax.set(title=f"{n} agent{'s' * (n > 1)}", xlabel="training episode", ylabel="SRP (%)", ylim=(0, 102))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Fig. 9 over seeds: training SRP per episode, median and min-max band", fontsize=10)
    return fig


def _study_table2(results) -> Figure:
    rows = []
    for arm, summary in results["arms"].items():
        for key, start in (("srp_final", "arena"), ("srp_final_track", "track")):
            for n, entry in summary.get(key, {}).items():
                rows.append((f"{arm}\n{n} ag., {start}", entry, results["paper"]["srp_final"][n]["mean"]))
    fig, ax = _subplots((max(8.0, 0.55 * len(rows)), 4.6))
    for i, (_, entry, paper) in enumerate(rows):
        ax.errorbar(i, entry["mean"], yerr=entry["std"], fmt="o", color="tab:blue", capsize=3)
        ax.plot(np.full(len(entry["by_seed"]), i + 0.18), entry["by_seed"], ".", color="tab:gray", ms=4)
        ax.plot(i, paper, "*", color="tab:red", ms=8)
    ax.set_xticks(range(len(rows)), [r[0] for r in rows], fontsize=6, rotation=90)
    ax.set_ylabel("final SRP, greedy (%)")
    ax.set_title("Table 2 over seeds: mean ± std across seeds (blue), each seed (grey), the paper (red star)", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    return fig
