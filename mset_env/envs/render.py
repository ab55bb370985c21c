"""Rendering: RGB frames drawn with Pillow (headless), a pygame-ce window, GIF/MP4 export.

Frames show the cells (shade = requirement, green fill from the bottom = sensing progress, capped
at the cell's top; over-sensed cells get a red frame), the bases, each drone with its risk radius
(red when another drone is inside it), recent trails, and optionally potential-field arrows.
Below the map a heads-up display (:class:`Hud`) gives the mission and the method, the simulated
time, the mismatch and risk events so far, and each drone's battery and state, with the colour
legend of the map.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ..files import atomic_output
from ..missions import Mission

__all__ = ["Renderer", "EnvRenderer", "BatchRenderer", "Frames", "tile_frames", "save_animation", "Hud", "Recording",
           "PLAYBACK_FPS", "PLAYBACK_SPEED"]

_BACKGROUND = np.array([245, 245, 240], np.uint8)
_WALL = np.array([60, 60, 60], np.uint8)
_CELL_LOW = np.array([235, 230, 215], np.float64)
_CELL_HIGH = np.array([250, 190, 120], np.float64)
_SENSED = np.array([120, 190, 120], np.uint8)
_OVER = np.array([200, 60, 60], np.uint8)
_BASE = np.array([70, 70, 160], np.uint8)
_OBSTACLE = np.array([110, 110, 110], np.uint8)
_RISK = np.array([220, 40, 40], np.uint8)
_RING = np.array([150, 150, 150], np.uint8)
_ARROW = np.array([40, 40, 200], np.uint8)
_PALETTE = np.array([
    [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
    [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207],
], np.uint8)


@dataclass(frozen=True)
class Hud:
    """What the heads-up display shows beside the world's own state: the label (the method, or
    what flies) and the risk events so far (``None``: not shown)."""

    label: str = ""
    risk_events: int | None = None


_HUD_LINE_PX = 16
_HUD_DRONES_PER_ROW = 4
_HUD_TEXT = (30, 30, 30)


def _rgb(colour) -> tuple[int, int, int]:
    return tuple(int(v) for v in colour)


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def _drone_state(world, i: int) -> str:
    if world.landed[i]:
        return "landed" if not world.depleted[i] else "battery out"
    return "sensing" if world.cell_of[i] >= 0 and world.hovering[i] else ("hovering" if world.hovering[i] else "flying")


class Renderer:
    """Draws frames of a world on a fixed canvas (``width`` pixels wide, aspect from the arena),
    with Pillow's ``ImageDraw``.

    Frames are drawn only when recording, never in training's steps: a 640-pixel map of the
    testbed with 4 drones takes 2.3 ms (as the NumPy-mask drawing it replaced), of a 10x10 grid
    with 16 drones 4.6 ms (2.2 ms with the masks; Pillow's copy and array export of the canvas are
    most of the difference); the heads-up display's text adds about 5 ms either way."""

    def __init__(self, mission: Mission, width: int = 640, risk_radius_m: float = 0.25) -> None:
        self.mission = mission
        xmin, ymin, xmax, ymax = mission.arena
        self.scale = width / (xmax - xmin)
        self.width = int(width)
        self.height = int(round((ymax - ymin) * self.scale))
        self.origin = (xmin, ymax)
        self.risk_radius_m = risk_radius_m
        self._cells = np.asarray(mission.cell_bounds(), np.float64).reshape(-1, 4)  # x0, y0, x1, y1
        self._background = self._draw_background()
        self._window = None
        self._clock = None

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(xy[..., 0] - self.origin[0]) * self.scale,
                         (self.origin[1] - xy[..., 1]) * self.scale], axis=-1)

    def _boxes(self, lo, hi) -> np.ndarray:
        """The pixel boxes ``(..., 4)`` (left, top, right, bottom) of the world rectangles ``lo``..``hi``."""
        lo_px, hi_px = self.to_px(lo), self.to_px(hi)
        return np.stack([lo_px[..., 0], hi_px[..., 1], hi_px[..., 0] - 1, lo_px[..., 1] - 1], axis=-1)

    def _circle(self, draw, centre_px, radius_px: float, **style) -> None:
        cx, cy = centre_px
        draw.ellipse((cx - radius_px, cy - radius_px, cx + radius_px, cy + radius_px), **style)

    def _draw_background(self):
        from PIL import Image, ImageDraw

        img = Image.new("RGB", (self.width, self.height), _rgb(_BACKGROUND))
        draw = ImageDraw.Draw(img)
        m = self.mission
        req = m.requirements
        level = req / req.max() if req.max() > 0 else np.zeros_like(req)
        for box, lv in zip(self._boxes(self._cells[:, :2], self._cells[:, 2:]).tolist(), level):
            draw.rectangle(box, fill=_rgb(_CELL_LOW + (_CELL_HIGH - _CELL_LOW) * lv), outline=_rgb(_RING))
        for poly in m.obstacles:
            draw.polygon([tuple(p) for p in self.to_px(np.asarray(poly))], fill=_rgb(_OBSTACLE))
        half = 0.04
        for b in m.bases:
            draw.rectangle(self._boxes(b - half, b + half).tolist(), outline=_rgb(_BASE), width=2)
        draw.rectangle((0, 0, self.width - 1, self.height - 1), outline=_rgb(_WALL), width=2)
        return img

    def frame(self, world, trails: Sequence[Sequence[tuple[float, float]]] = (),
              priorities: np.ndarray | None = None,
              arrows: Iterable[tuple[np.ndarray, np.ndarray]] = (), hud: Hud | None = None) -> np.ndarray:
        """An ``(H, W, 3)`` uint8 frame of the world's current state.

        Args:
            trails: per drone, recent ``(x, y)`` positions.
            arrows: optional ``(points (K, 2), vectors (K, 2))`` pairs, e.g. a potential-field grid;
                vectors are drawn as short segments scaled to 0.05 m per unit.
            hud: with a :class:`Hud`, the heads-up display is drawn below the map (the frame is
                :meth:`hud_height` pixels taller).
        """
        img = self._map(world, trails, arrows)
        return img if hud is None else np.concatenate([img, self._hud(world, hud)], axis=0)

    def hud_height(self, n_drones: int) -> int:
        """The heads-up display's height in pixels for ``n_drones`` drones."""
        return _HUD_LINE_PX * (2 + -(-n_drones // _HUD_DRONES_PER_ROW)) + 8

    def _hud(self, world, hud: Hud) -> np.ndarray:
        from PIL import Image, ImageDraw

        n = world.n
        panel = Image.new("RGB", (self.width, self.hud_height(n)), _rgb(_BACKGROUND))
        draw = ImageDraw.Draw(panel)
        font = _font(12)
        m = self.mission
        sensed = world.sensing_s / m.seconds_per_unit
        total = float(m.requirements.sum())
        mismatch = float(np.abs(sensed - m.requirements).sum()) / total * 100 if total > 0 else 0.0
        title = f"{m.name}" + (f"  |  {hud.label}" if hud.label else "")
        facts = f"t = {world.time_s:6.1f} s   mismatch {mismatch:5.1f} %"
        if hud.risk_events is not None:
            facts += f"   risk events {hud.risk_events}"
        draw.text((6, 4), title, fill=_HUD_TEXT, font=font)
        draw.text((6, 4 + _HUD_LINE_PX), facts + "   (red ring: a drone within D_min)", fill=_HUD_TEXT, font=font)
        battery = world.battery_fraction
        column = self.width // _HUD_DRONES_PER_ROW
        for i in range(n):
            row, col = divmod(i, _HUD_DRONES_PER_ROW)
            x, y = 6 + col * column, 4 + (2 + row) * _HUD_LINE_PX
            colour = _rgb(_PALETTE[i % len(_PALETTE)])
            draw.rectangle((x, y + 2, x + 9, y + 11), fill=colour)
            draw.text((x + 14, y), f"{i}: {battery[i] * 100:3.0f} % {_drone_state(world, i)}", fill=_HUD_TEXT,
                      font=font)
        return np.asarray(panel, np.uint8)

    def _map(self, world, trails, arrows) -> np.ndarray:
        from PIL import ImageDraw

        img = self._background.copy()
        draw = ImageDraw.Draw(img)
        m = self.mission
        sensed = world.sensing_s / m.seconds_per_unit
        req = m.requirements
        shown = np.flatnonzero(sensed > 0)
        if shown.size:
            x0, y0, x1, y1 = self._cells[shown].T
            frac = np.where(req[shown] > 0, np.minimum(sensed[shown] / np.where(req[shown] > 0, req[shown], 1), 1), 1)
            lo = np.column_stack([x0 + 0.01, y0 + 0.01])
            hi = np.column_stack([x1 - 0.01, y0 + 0.01 + (y1 - y0 - 0.02) * frac])
            for box in self._boxes(lo, hi).tolist():
                draw.rectangle(box, fill=_rgb(_SENSED))
            over = (req[shown] > 0) & (sensed[shown] > req[shown] * 1.0001)
            for box in self._boxes(self._cells[shown[over], :2], self._cells[shown[over], 2:]).tolist():
                draw.rectangle(box, outline=_rgb(_OVER), width=2)
        for k, trail in enumerate(trails):
            if len(trail) > 1:
                draw.line(self.to_px(np.asarray(trail)).ravel().tolist(),
                          fill=_rgb(_PALETTE[k % len(_PALETTE)] // 2 + 100), width=1)
        for pts, vecs in arrows:
            pts = np.asarray(pts, np.float64)
            ends = np.concatenate([self.to_px(pts), self.to_px(pts + np.asarray(vecs, np.float64) * 0.05)], axis=1)
            for segment in ends.tolist():
                draw.line(segment, fill=_rgb(_ARROW), width=1)
        at_risk = np.zeros(world.n, bool)
        ri, rj, _ = world.pairs_within(world.config.risk_radius_m)
        at_risk[ri] = True
        at_risk[rj] = True
        radius_px = max(world.preset.radius_m * self.scale, 2.0)
        risk_px = self.risk_radius_m * self.scale
        for i, p in enumerate(self.to_px(world.pos).tolist()):
            if not world.landed[i]:
                self._circle(draw, p, risk_px, outline=_rgb(_RISK if at_risk[i] else _RING), width=1)
            colour = _PALETTE[i % len(_PALETTE)]
            if world.landed[i]:
                colour = colour // 2 + 90
            self._circle(draw, p, radius_px, fill=_rgb(colour))
        return np.asarray(img, np.uint8)

    def show(self, frame: np.ndarray, fps: int = 10) -> None:
        """Show a frame in a pygame-ce window (the ``render`` extra)."""
        try:
            import pygame
        except ImportError as exc:
            raise ImportError("render_mode='human' needs pygame-ce: pip install 'mset-env[render]'") from exc
        if self._window is None:
            pygame.init()
            pygame.display.init()
            self._window = pygame.display.set_mode((frame.shape[1], frame.shape[0]))  # the map and its display
            pygame.display.set_caption(f"mset-env: {self.mission.name}")
            self._clock = pygame.time.Clock()
        pygame.event.pump()
        surface = pygame.surfarray.make_surface(np.ascontiguousarray(frame.swapaxes(0, 1)))
        self._window.blit(surface, (0, 0))
        pygame.display.flip()
        self._clock.tick(fps)

    def close(self) -> None:
        if self._window is not None:
            import pygame

            pygame.display.quit()
            pygame.quit()
            self._window = None


class EnvRenderer:
    """An environment's rendering of one world of its core: the trails of the last 200 positions,
    a :class:`Renderer` built on first use (again when the mission changes, e.g. resampled maps),
    and the pygame window in ``human`` mode."""

    def __init__(self, render_mode: str | None, fps: int = 10) -> None:
        self.render_mode, self.fps = render_mode, fps
        self.trails: list[list[tuple[float, float]]] = []
        self._renderer: Renderer | None = None
        self.hud: Hud | None = Hud()

    def reset(self, world, mission: Mission, priorities=None) -> None:
        """A new episode of ``world`` (a world view) on ``mission`` (its requirements)."""
        if self.render_mode is not None:
            self.trails = [[tuple(p)] for p in world.pos.tolist()]
            if self.render_mode == "human":
                self.render(world, mission, priorities)

    def step(self, world, mission: Mission, priorities=None) -> None:
        if self.render_mode is None:
            return
        for trail, p in zip(self.trails, world.pos.tolist()):
            trail.append(tuple(p))
            del trail[:-200]
        if self.render_mode == "human":
            self.render(world, mission, priorities)

    def render(self, world, mission: Mission, priorities=None) -> np.ndarray | None:
        """The frame (``rgb_array``) or None after showing it (``human``); with the heads-up
        display unless :attr:`hud` is None."""
        if self._renderer is None or self._renderer.mission is not mission:
            self.close()
            self._renderer = Renderer(mission, risk_radius_m=world.config.risk_radius_m)
        frame = self._renderer.frame(world, self.trails, priorities, hud=self.hud)
        if self.render_mode == "human":
            self._renderer.show(frame, fps=self.fps)
            return None
        return frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_renderer"] = None  # windows and surfaces are recreated on demand
        return state


TRAIL_LENGTH = 200  # positions kept per drone for the trails


class Frames(Sequence):
    """One ``(H, W, 3)`` frame per world of a vector env, drawn when indexed (Gymnasium's vector
    convention, without drawing worlds nobody looks at). The frames show the state at the time
    of ``render()``: indexing after the env has stepped again raises ``RuntimeError``."""

    def __init__(self, draw: Callable[[int], np.ndarray], count: int, is_current: Callable[[], bool]) -> None:
        self._draw, self._count, self._is_current = draw, count, is_current

    def __len__(self) -> int:
        return self._count

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(self._count))]
        if not -self._count <= index < self._count:
            raise IndexError(f"frame {index} of {self._count}")
        if not self._is_current():
            raise RuntimeError("these frames are of an earlier step: call render() again")
        return self._draw(index % self._count)


def tile_frames(frames: Sequence[np.ndarray], cols: int | None = None) -> np.ndarray:
    """Frames of one size as one grid frame, ``cols`` wide (default: as square as possible),
    row by row; the grid's unused places are black."""
    frames = [np.asarray(f) for f in frames]
    if not frames:
        raise ValueError("no frames to tile")
    n = len(frames)
    cols = int(cols) if cols else int(np.ceil(np.sqrt(n)))
    rows = -(-n // cols)
    h, w, c = frames[0].shape
    grid = np.zeros((rows * h, cols * w, c), np.uint8)
    for k, f in enumerate(frames):
        r, q = divmod(k, cols)
        grid[r * h:(r + 1) * h, q * w:(q + 1) * w] = f
    return grid


class BatchRenderer:
    """The rendering of the ``B`` worlds of a core: every world's last :data:`TRAIL_LENGTH`
    positions in one ring buffer (one array copy per step), frames drawn on demand."""

    def __init__(self, core, width: int = 640) -> None:
        self.core, self.width = core, width
        self.label = ""  # the heads-up display's label
        b, n = core.b, core.n
        self._ring = np.zeros((TRAIL_LENGTH, b, n, 2))
        self._start = np.zeros(b, np.int64)  # the tick of each world's first position
        self.tick = -1
        self._renderers: dict[int, Renderer] = {}

    def record(self, new_episode: np.ndarray | None = None) -> None:
        """Keep the worlds' positions now; ``new_episode`` (``(B,)``) marks worlds that just
        started an episode (their trails start afresh)."""
        self.tick += 1
        self._ring[self.tick % TRAIL_LENGTH] = self.core.world.pos
        if new_episode is not None:
            self._start[new_episode] = self.tick

    def trails(self, b: int) -> np.ndarray:
        """``(N, T, 2)`` world ``b``'s trail positions, oldest first."""
        first = max(int(self._start[b]), self.tick - TRAIL_LENGTH + 1)
        ticks = np.arange(first, self.tick + 1) % TRAIL_LENGTH
        return self._ring[ticks, b].transpose(1, 0, 2)

    def frame(self, b: int) -> np.ndarray:
        core = self.core
        mission = core.missions[b]
        renderer = self._renderers.get(id(mission))
        if renderer is None or renderer.mission is not mission:
            if len(self._renderers) > 16:  # resampled maps: keep a few
                self._renderers.clear()
            renderer = self._renderers[id(mission)] = Renderer(mission, self.width,
                                                                core.settings.world.risk_radius_m)
        hud = Hud(self.label, int(core.metrics.risk_events[b].sum()))
        return renderer.frame(core.world.view(b), self.trails(b), core.priorities[b], hud=hud)


PLAYBACK_FPS = 20  # frames per second of playback, at most
PLAYBACK_SPEED = 2.0  # simulated seconds per second of playback


class Recording:
    """Frames timed by simulated time: :meth:`add` keeps a frame when at least ``speed / fps``
    simulated seconds have passed since the last one kept, and :meth:`save` shows each for the
    simulated time until the next over ``speed`` (so playback runs ``speed`` times faster than the
    mission, whatever the decision period: a model deciding once a second gets one frame a second,
    shown for ``1 / speed`` s)."""

    def __init__(self, speed: float = PLAYBACK_SPEED, fps: int = PLAYBACK_FPS) -> None:
        if not (isinstance(speed, (int, float)) and np.isfinite(speed) and speed > 0):
            raise ValueError(f"the playback speed must be a positive number of simulated seconds per second, "
                             f"got {speed!r}")
        self.speed, self.fps = float(speed), int(fps)
        self.frames: list[np.ndarray] = []
        self.times: list[float] = []

    def add(self, frame: np.ndarray, time_s: float) -> None:
        if not self.times or time_s - self.times[-1] >= self.speed / self.fps - 1e-9:
            self.frames.append(frame)
            self.times.append(float(time_s))

    def durations_s(self) -> list[float]:
        """Each frame's playback time (the last one's: one frame interval)."""
        gaps = np.diff(self.times, append=self.times[-1] + self.speed / self.fps) if self.times else []
        return [float(g) / self.speed for g in gaps]

    @property
    def playback_s(self) -> float:
        return float(sum(self.durations_s()))

    def save(self, path: str | os.PathLike) -> Path:
        return save_animation(self.frames, path, fps=self.fps, durations_s=self.durations_s())


def save_animation(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: int = 10,
                   durations_s: Sequence[float] | None = None) -> Path:
    """Write frames as a GIF (Pillow, always available) or MP4 (needs imageio with ffmpeg), each
    frame shown ``1 / fps`` s or its own ``durations_s`` (an MP4 repeats a frame to last as long).
    The file is written whole beside ``path`` and renamed over it: a link or special file planted
    at the name is replaced, its target untouched."""
    path = Path(path)
    if not frames:
        raise ValueError("no frames to save")
    if durations_s is not None and len(durations_s) != len(frames):
        raise ValueError(f"{len(durations_s)} durations for {len(frames)} frames")
    suffix = path.suffix.lower()
    if suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
        ms = [max(int(round(1000 * d)), 20) for d in durations_s] if durations_s is not None \
            else max(int(1000 / fps), 20)
        with atomic_output(path) as tmp:  # the temporary name keeps the suffix the writers go by
            images[0].save(tmp, save_all=True, append_images=images[1:], duration=ms, loop=0, optimize=False)
        return path
    if suffix == ".mp4":
        try:
            import imageio.v2 as imageio
        except ImportError as exc:
            raise ImportError("MP4 export needs imageio and imageio-ffmpeg; use a .gif path "
                              "or pip install imageio imageio-ffmpeg") from exc
        repeats = [max(1, int(round(d * fps))) for d in durations_s] if durations_s is not None else [1] * len(frames)
        with atomic_output(path) as tmp:
            imageio.mimsave(tmp, [np.asarray(f, np.uint8) for f, k in zip(frames, repeats) for _ in range(k)], fps=fps)
        return path
    raise ValueError(f"unsupported animation format {suffix!r}; use .gif or .mp4")
