"""Headless pictures of a skirmish battle: an RGB array drawn with numpy (no display, no extra deps).

Allies are red and enemies blue (as in the paper's Fig. 5); stalkers are drawn as filled discs,
zealots as discs with a light core; dead units are small grey crosses. Above every live unit a
green bar shows its hit points and a cyan bar its shield; a line from a unit to its target marks
every attack of the last step (yellow from allies, orange from enemies).

Examples:
    >>> from c3f.envs.skirmish.core import SkirmishCore
    >>> from c3f.envs.skirmish.scenario import SkirmishScenario
    >>> img = render_battle(SkirmishCore(SkirmishScenario.from_name("2s3z_vs_2s3z")), 0)
    >>> img.shape, img.dtype
    ((512, 512, 3), dtype('uint8'))
"""

from __future__ import annotations

import numpy as np

from c3f.envs.skirmish.core import SkirmishCore

__all__ = ["render_battle"]

_BACKGROUND = (34, 48, 38)
_UNWALKABLE = (18, 20, 22)
_TEAM = ((214, 60, 52), (52, 104, 214))  # allies, enemies
_CORE = ((250, 190, 180), (180, 205, 250))  # the light core that marks zealots
_DEAD = (120, 120, 120)
_HP, _SHIELD, _BAR_BACK = (70, 200, 80), (80, 220, 230), (25, 25, 25)
_ATTACK = ((250, 225, 60), (250, 150, 40))


def render_battle(core: SkirmishCore, index: int = 0, *, pixels_per_unit: int = 16) -> np.ndarray:
    """Draws battle ``index`` of ``core`` as it is now.

    Args:
        core: the battles.
        index: which battle of the batch.

    Keyword Args:
        pixels_per_unit: image scale (the 32 x 32 map gives 512 x 512 pixels at 16).

    Returns:
        uint8 ``[H, W, 3]``.

    Examples:
        >>> from c3f.envs.skirmish.core import SkirmishCore
        >>> from c3f.envs.skirmish.scenario import SkirmishScenario
        >>> render_battle(SkirmishCore(SkirmishScenario.from_name("1s4z_vs_1s4z")), pixels_per_unit=8).shape
        (256, 256, 3)
    """
    if not isinstance(index, int) or not 0 <= index < core.batch_size:
        raise ValueError(f"index={index!r}; expected an int in [0, {core.batch_size})")
    if not isinstance(pixels_per_unit, int) or pixels_per_unit < 2:
        raise ValueError(f"pixels_per_unit={pixels_per_unit!r}; expected an int >= 2")
    ppu = pixels_per_unit
    w, h = core.scenario.map_size
    height, width = round(h * ppu), round(w * ppu)
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[:] = _BACKGROUND
    pos = core.pos[index].cpu().numpy()
    hp = core.hp[index].cpu().numpy()
    shield = core.shield[index].cpu().numpy()
    fired_at = core.fired_at[index].cpu().numpy()
    present = core._present.cpu().numpy()
    radius = core._radius.cpu().numpy()
    hp_max, sh_max = core._hp_max.cpu().numpy(), core._sh_max.cpu().numpy()
    unit_type = core.unit_type.cpu().numpy()
    n = core.n_allies
    rows, cols = np.mgrid[0:height, 0:width]

    def to_px(p: np.ndarray) -> tuple[float, float]:
        return p[0] * ppu, (h - p[1]) * ppu  # image rows grow downward, map y upward

    def disc(p: np.ndarray, r_px: float, colour: tuple[int, int, int]) -> None:
        cx, cy = to_px(p)
        img[(cols + 0.5 - cx) ** 2 + (rows + 0.5 - cy) ** 2 <= r_px**2] = colour

    def rect(x0: float, y0: float, x1: float, y1: float, colour: tuple[int, int, int]) -> None:
        r0, r1 = max(int(y0), 0), min(int(np.ceil(y1)), height)
        c0, c1 = max(int(x0), 0), min(int(np.ceil(x1)), width)
        if r0 < r1 and c0 < c1:
            img[r0:r1, c0:c1] = colour

    def line(p: np.ndarray, q: np.ndarray, colour: tuple[int, int, int]) -> None:
        (x0, y0), (x1, y1) = to_px(p), to_px(q)
        steps = int(max(abs(x1 - x0), abs(y1 - y0))) + 1
        t = np.linspace(0.0, 1.0, steps + 1)
        xs = np.clip((x0 + t * (x1 - x0)).astype(int), 0, width - 1)
        ys = np.clip((y0 + t * (y1 - y0)).astype(int), 0, height - 1)
        img[ys, xs] = colour

    (x0, x1), (y0, y1) = core.scenario.walkable
    walkable = np.zeros((height, width), dtype=bool)
    walkable[round((h - y1) * ppu) : round((h - y0) * ppu), round(x0 * ppu) : round(x1 * ppu)] = True
    img[~walkable] = _UNWALKABLE
    for i in np.flatnonzero((fired_at >= 0) & present)[::-1]:  # enemies first: allies' lines on top
        line(pos[i], pos[fired_at[i]], _ATTACK[int(i >= n)])
    for i in np.flatnonzero(present):
        team = int(i >= n)
        cx, cy = to_px(pos[i])
        if hp[i] <= 0:
            arm = radius[i] * ppu * 0.6
            line(pos[i] + np.array([-1, -1]) * arm / ppu, pos[i] + np.array([1, 1]) * arm / ppu, _DEAD)
            line(pos[i] + np.array([-1, 1]) * arm / ppu, pos[i] + np.array([1, -1]) * arm / ppu, _DEAD)
            continue
        disc(pos[i], radius[i] * ppu, _TEAM[team])
        if unit_type[i] == 1:  # zealot
            disc(pos[i], radius[i] * ppu * 0.45, _CORE[team])
        bar_w, bar_h = 2 * radius[i] * ppu, max(ppu // 8, 2)
        top = cy - radius[i] * ppu - 2 * bar_h - 2
        for k, (value, full, colour) in enumerate(((hp[i], hp_max[i], _HP), (shield[i], sh_max[i], _SHIELD))):
            if full <= 0:
                continue
            y0 = top + k * bar_h
            rect(cx - bar_w / 2, y0, cx + bar_w / 2, y0 + bar_h, _BAR_BACK)
            rect(cx - bar_w / 2, y0, cx - bar_w / 2 + bar_w * value / full, y0 + bar_h, colour)
    return img
