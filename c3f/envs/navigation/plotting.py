"""Pictures of the navigation env: an RGB frame of a world and Fig. 4-style trajectory plots.

Everything draws on a bare :class:`matplotlib.figure.Figure` with the Agg canvas, so no display
and no pyplot global state are involved.

Examples:
    >>> from c3f.envs.navigation import NavigationEnv
    >>> from c3f.envs.navigation.tasks import TASKS
    >>> env = NavigationEnv(TASKS["IV"], seed=0)
    >>> rollout = env.rollout(5)
    >>> fig = plot_rollout(rollout, env.config)
    >>> len(fig.axes)
    1
"""

from __future__ import annotations

import os

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon, Rectangle

from c3f.envs.navigation.config import ROBOT_TYPES, TYPE_NAMES, BoxObstacle, CircleObstacle, NavigationConfig

__all__ = ["decode_state", "plot_rollout", "plot_trajectories", "render_frame"]

_MIN_DRAWN_RADIUS = 0.08  # m: e-pucks (3.7 cm) would be invisible at the scale of the arena
_OBSTACLE_COLORS = {"sofa": "#8d6e63", "barrel": "#546e7a", "plant": "#558b2f"}


def _colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(i % 10) for i in range(n)]


def _draw_world(ax, config: NavigationConfig) -> None:
    w, h = config.arena_size
    ax.add_patch(Rectangle((-w / 2, -h / 2), w, h, fill=False, linewidth=2, edgecolor="black"))
    for ob in config.obstacles:
        color = _OBSTACLE_COLORS.get(ob.kind, "gray")
        if isinstance(ob, CircleObstacle):
            ax.add_patch(Circle(ob.center, ob.radius, color=color, alpha=0.8))
        elif isinstance(ob, BoxObstacle):
            corners = ob.corners()
            ax.add_patch(Polygon(corners, closed=True, color=color, alpha=0.8))
    ax.set_xlim(-w / 2 - 0.1, w / 2 + 0.1)
    ax.set_ylim(-h / 2 - 0.1, h / 2 + 0.1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def _draw_targets(ax, targets: np.ndarray, covered: np.ndarray | None = None) -> None:
    covered = np.zeros(len(targets), dtype=bool) if covered is None else covered
    for (x, y), done in zip(targets, covered, strict=True):
        color = "#2e7d32" if done else "#d32f2f"
        ax.plot([x, x], [y, y + 0.25], color="black", linewidth=1)  # the flag's pole
        ax.add_patch(Polygon([(x, y + 0.25), (x + 0.18, y + 0.19), (x, y + 0.13)], color=color))
        ax.add_patch(Circle((x, y), 0.05, color=color))  # the flag's base


def _drawn_radius(type_index: int) -> float:
    return max(ROBOT_TYPES[TYPE_NAMES[type_index]].radius, _MIN_DRAWN_RADIUS)


def _to_rgb(fig: Figure) -> np.ndarray:
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def render_frame(core, env_index: int = 0, size: int = 480) -> np.ndarray:
    """An ``[size, size, 3]`` uint8 picture of world ``env_index`` of a :class:`NavigationCore`:
    walls, obstacles, targets (green once covered), robots with their headings.

    Args:
        core: the simulator core.
        env_index: which world.
        size: picture side, pixels.

    Examples:
        >>> from c3f.envs.navigation.core import NavigationCore
        >>> from c3f.envs.navigation.tasks import TASKS
        >>> render_frame(NavigationCore(TASKS["I"], seed=0), size=200).shape
        (200, 200, 3)
    """
    if not 0 <= env_index < core.num_envs:
        raise ValueError(f"env_index={env_index} is out of range; expected an int in [0, {core.num_envs})")
    fig = Figure(figsize=(size / 100, size / 100), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    _draw_world(ax, core.config)
    _draw_targets(ax, core.targets[env_index], core.covered[env_index])
    for slot, color in enumerate(_colors(core.n_robots)):
        if not core.alive[env_index, slot]:
            continue
        (x, y), th = core.positions[env_index, slot], core.headings[env_index, slot]
        r = _drawn_radius(int(core.types[env_index, slot]))
        ax.add_patch(Circle((x, y), r, color=color))
        ax.plot([x, x + 1.6 * r * np.cos(th)], [y, y + 1.6 * r * np.sin(th)], color="black", linewidth=1)
    return _to_rgb(fig)


def decode_state(state: np.ndarray, config: NavigationConfig) -> dict[str, np.ndarray]:
    """Splits global states ``[..., S]`` into ``alive [..., N]``, ``types [..., N]``,
    ``positions [..., N, 2]``, ``targets [..., T, 2]`` and ``covered [..., T]``.

    Args:
        state: global states (``"state"`` entries).
        config: the task they come from.

    Examples:
        >>> from c3f.envs.navigation.core import NavigationCore
        >>> from c3f.envs.navigation.tasks import TASKS
        >>> core = NavigationCore(TASKS["I"], seed=0)
        >>> parts = decode_state(core.state, core.config)  # float32 state
        >>> bool(abs(parts["positions"] - core.positions).max() < 1e-6), parts["types"][0].tolist()
        (True, [0, 1, 1, 1, 1])
    """
    state = np.asarray(state, dtype=np.float64)
    lay, n, t = config.state_layout(), config.n_robots, config.n_targets
    robots = state[..., lay["robots"]].reshape(*state.shape[:-1], config.max_robots, 9)[..., :n, :]
    targets = state[..., lay["targets"]].reshape(*state.shape[:-1], config.max_targets, 4)[..., :t, :]
    return {
        "alive": robots[..., 0] > 0.5,
        "types": np.argmax(robots[..., 1:3], axis=-1),
        "positions": robots[..., 3:5],
        "targets": targets[..., 0:2],
        "covered": targets[..., 3] > 0.5,
    }


def plot_trajectories(
    config: NavigationConfig,
    positions: np.ndarray,
    targets: np.ndarray,
    *,
    alive: np.ndarray | None = None,
    types: np.ndarray | None = None,
    covered: np.ndarray | None = None,
    title: str | None = None,
    path: str | os.PathLike | None = None,
    ax=None,
) -> Figure:
    """A Fig. 4-style trajectory plot: one colour per robot slot, a solid circle at the start, a
    dotted circle at the end, the path in between, the obstacles and the targets.

    A slot whose robot crashes ends its path with a cross; a substitute starts a new path.

    Args:
        config: the task.
        positions: ``[T + 1, N, 2]`` robot positions over time (m).
        targets: ``[n_targets, 2]`` target positions (m).
        alive: ``[T + 1, N]`` live flags (default: all live).
        types: ``[T + 1, N]`` type indices (default: the task's); a change starts a new path.
        covered: ``[n_targets]`` covered flags at the end (drawn green).
        title: axes title.
        path: if given, the PNG file to write.
        ax: draw into these matplotlib axes (e.g. one panel of a figure) instead of a new figure.

    Examples:
        >>> import numpy as np
        >>> from c3f.envs.navigation.tasks import TASKS
        >>> pos = np.zeros((3, 5, 2)); pos[..., 1] = -2.5; pos[:, :, 0] = np.linspace(-1.2, 1.2, 5)
        >>> fig = plot_trajectories(TASKS["I"], pos, np.zeros((5, 2)), title="Task I")
        >>> fig.axes[0].get_title()
        'Task I'
    """
    positions = np.asarray(positions, dtype=np.float64)
    steps, n = positions.shape[:2]
    alive = np.ones((steps, n), dtype=bool) if alive is None else np.asarray(alive, dtype=bool)
    if types is None:
        types = np.broadcast_to([TYPE_NAMES.index(t) for t in config.robot_types], (steps, n))
    types = np.asarray(types)
    if ax is None:
        fig = Figure(figsize=(6, 6), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
    fig = ax.figure
    _draw_world(ax, config)
    _draw_targets(ax, np.asarray(targets), None if covered is None else np.asarray(covered, dtype=bool))
    for slot, color in enumerate(_colors(n)):
        t = 0
        while t < steps:
            if not alive[t, slot]:
                t += 1
                continue
            # One path: consecutive live steps with the same robot type.
            end = t
            while end + 1 < steps and alive[end + 1, slot] and types[end + 1, slot] == types[t, slot]:
                end += 1
            seg = positions[t : end + 1, slot]
            r = _drawn_radius(int(types[t, slot]))
            ax.plot(seg[:, 0], seg[:, 1], color=color, linewidth=1.5)
            ax.add_patch(Circle(seg[0], r, fill=False, edgecolor=color, linewidth=2, linestyle="-"))
            ax.add_patch(Circle(seg[-1], r, fill=False, edgecolor=color, linewidth=2, linestyle=":"))
            if end + 1 < steps:
                ax.plot(*seg[-1], marker="x", color=color, markersize=10, markeredgewidth=2)
            t = end + 1
    if title is not None:
        ax.set_title(title)
    if path is not None:
        fig.savefig(path, format="png")
    return fig


def plot_rollout(
    rollout,
    config: NavigationConfig,
    *,
    env_index: int = 0,
    title: str | None = None,
    path: str | os.PathLike | None = None,
    ax=None,
) -> Figure:
    """:func:`plot_trajectories` of a :class:`~c3f.envs.navigation.NavigationEnv` rollout
    (``env.rollout(...)``: time is the last batch dim), read from its ``"state"`` entries. Only the
    first episode is drawn if the rollout spans a reset.

    Args:
        rollout: the rollout tensordict, batch ``[T]`` or ``[B, T]``.
        config: the task of the env.
        env_index: which env of a batched rollout.
        title: axes title.
        path: if given, the PNG file to write.
        ax: draw into these matplotlib axes instead of a new figure.

    Examples:
        >>> from c3f.envs.navigation import NavigationEnv
        >>> from c3f.envs.navigation.tasks import TASKS
        >>> env = NavigationEnv(TASKS["I"], batch_size=[2], seed=0)
        >>> fig = plot_rollout(env.rollout(3), env.config, env_index=1, title="Task I")
        >>> fig.axes[0].get_title()
        'Task I'
    """
    states = rollout.get("state")
    nxt = rollout.get(("next", "state"))
    if rollout.ndim == 2:
        states, nxt = states[env_index], nxt[env_index]
    states = np.concatenate([states[:1].cpu().numpy(), nxt.cpu().numpy()], axis=0)
    done = rollout.get(("next", "done"))
    done = (done[env_index] if rollout.ndim == 2 else done).reshape(-1).cpu().numpy()
    if done.any():
        states = states[: int(np.argmax(done)) + 2]
    parts = decode_state(states, config)
    return plot_trajectories(
        config,
        parts["positions"],
        parts["targets"][0],
        alive=parts["alive"],
        types=parts["types"],
        covered=parts["covered"][-1],
        title=title,
        path=path,
        ax=ax,
    )
