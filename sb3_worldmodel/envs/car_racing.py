"""A fast CarRacing-v3 with bit-identical observations (the env factory is :mod:`sb3_worldmodel.envs.factory`).

Stock ``CarRacing-v3`` spends ~97% of a step rendering: every road and grass polygon is rotated and culled
in Python, a 1000x800 background polygon is scan-converted every frame, the score font is loaded from disk
every frame and two 3 MB surfaces are allocated per frame. :class:`FastCarRacing` makes the same pixel-producing
pygame calls with the same arguments wherever they can change a pixel of the frame, but:

* rotates, scales and culls all polygons at once with numpy (the same float64 operations, in the same order,
  as ``pygame.math.Vector2.rotate_rad``) and skips the polygons that cannot touch a visible pixel;
* fills the canvas with the background colour when the playfield polygon covers it with margin (which is what
  ``gfxdraw.filled_polygon`` would write) and with numpy rather than SDL, whose streaming stores evict the
  canvas from the cache just before all the drawing reads it back;
* skips the canvas rows that the HUD's black bar overwrites, and flips into a persistent surface;
* shares that surface and the canvas among the envs of a thread (every frame redraws both whole), so that many
  envs in one process (lock-step CMA-ES, a DummyVecEnv) keep one 6 MB working set in cache, not 6 MB each;
* caches the font, the rendered score text per value, the grass geometry and the road geometry.

Gymnasium makes it as ``"sb3_worldmodel/CarRacingFast-v3"`` (:mod:`sb3_worldmodel.envs.registration`).
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import threading
import warnings

import gymnasium as gym
import numpy as np
import pygame
from gymnasium.envs.box2d import car_racing as _cr
from gymnasium.envs.box2d.car_racing import CarRacing, FrictionDetector
from pygame import gfxdraw

from sb3_worldmodel.envs.registration import FAST_ENV_ID, STOCK_ENV_ID

# Gymnasium releases whose CarRacing FastCarRacing was checked against (pixel-identity tests).
# 1.3 and older differ in the HUD score format, so they are not covered by the fast path.
VERIFIED_GYMNASIUM = ">=1.4,<1.5"
# sha256 of the CarRacing code and constants the fast renderer reproduces (see car_racing_source_hash()).
# Verified with gymnasium 1.4.0 and pygame-ce 2.5.8.
CAR_RACING_SOURCE_SHA256 = "81a0b6c98e0b050a3964da2ceb862a55f86b2c298965d0a8d93100db17ba609f"

# Methods and constants whose behaviour the fast renderer reproduces or relies on.
_HASHED_METHODS = (
    "__init__",
    "_init_colors",
    "_reinit_colors",
    "_create_track",
    "reset",
    "step",
    "_render",
    "_render_road",
    "_render_indicators",
    "_draw_colored_polygon",
    "_create_image_array",
)
_HASHED_CONSTANTS = (
    "STATE_W",
    "STATE_H",
    "VIDEO_W",
    "VIDEO_H",
    "WINDOW_W",
    "WINDOW_H",
    "SCALE",
    "PLAYFIELD",
    "FPS",
    "ZOOM",
    "GRASS_DIM",
    "MAX_SHAPE_DIM",
)

_WINDOW_W = _cr.WINDOW_W
_WINDOW_H = _cr.WINDOW_H
# The HUD's black bar (drawn after the vertical flip) overwrites rows [H - 5h, H) of the flipped surface,
# i.e. rows [0, 5h) of the canvas, so what lands only there needs no drawing. h = H / 40. (A clip rect would
# not do: SDL_gfx clips antialiased lines before rasterizing them, which changes the pixels they produce.)
_CANVAS_TOP = int(5 * _WINDOW_H / 40.0)
_THREAD_SURFACES = threading.local()  # FastCarRacing._surfaces
# A polygon whose float bounding box stays this many pixels away from the drawable area cannot touch it:
# gfxdraw truncates coordinates (< 1 px) and its antialiased edges reach 1 px beyond the edge.
_CULL_MARGIN = 4.0
# Margin by which the playfield polygon must contain the canvas for a plain fill to be exact.
_COVER_MARGIN = 4.0
_SCORE_CACHE_SIZE = 4096

_warned: set[str] = set()


# --------------------------------------------------------------------------------------------------------------
# Version guard
# --------------------------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def car_racing_source_hash() -> str:
    """
    Hash the installed CarRacing code that :class:`FastCarRacing` reproduces.

    :return: hex sha256 of the source of the relevant ``CarRacing`` / ``FrictionDetector`` methods and the
        module constants that shape the rendering.
    """
    digest = hashlib.sha256()
    for name in _HASHED_METHODS:
        digest.update(inspect.getsource(getattr(CarRacing, name)).encode())
    digest.update(inspect.getsource(FrictionDetector._contact).encode())
    for name in _HASHED_CONSTANTS:
        digest.update(f"{name}={getattr(_cr, name)!r};".encode())
    return digest.hexdigest()


def fast_env_supported(source_hash: str | None = None, expected: str | None = None) -> bool:
    """
    Whether the installed CarRacing is the one :class:`FastCarRacing` was verified against.

    :param source_hash: hash to check; defaults to :func:`car_racing_source_hash` of the installed gymnasium.
    :param expected: the verified hash; defaults to :data:`CAR_RACING_SOURCE_SHA256`.
    :return: True when the hashes match.
    """
    if source_hash is None:
        source_hash = car_racing_source_hash()
    if expected is None:
        expected = CAR_RACING_SOURCE_SHA256
    return source_hash == expected


@functools.lru_cache(maxsize=1)
def _rotation_matches_pygame() -> bool:
    """Whether numpy reproduces ``Vector2.rotate_rad`` bit for bit here (it does unless pygame uses FMA)."""
    rng = np.random.default_rng(0)
    angles = np.concatenate([rng.uniform(-20.0, 20.0, 64), np.arange(-8, 9) * (np.pi / 2), [1e-7, -1e-7]])
    xy = rng.uniform(-3000.0, 3000.0, (angles.size, 2))
    for angle, (x, y) in zip(angles.tolist(), xy.tolist(), strict=True):
        unit = pygame.math.Vector2(1.0, 0.0).rotate_rad(angle)
        cos_a, sin_a = np.float64(unit[0]), np.float64(unit[1])
        ref = pygame.math.Vector2(x, y).rotate_rad(angle)
        if cos_a * x - sin_a * y != ref[0] or sin_a * x + cos_a * y != ref[1]:
            return False
    return True


def _warn_once(message: str) -> None:
    if message not in _warned:
        _warned.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def _source_mismatch_message() -> str:
    return (
        f"sb3_worldmodel: gymnasium {gym.__version__}'s CarRacing differs from the one FastCarRacing was verified "
        f"against (gymnasium{VERIFIED_GYMNASIUM}); using stock {STOCK_ENV_ID} rendering (slower, same frames)."
    )


def resolve_env_id(fast: bool, *, source_hash: str | None = None, expected: str | None = None) -> str:
    """
    Pick the CarRacing env id to use.

    :param fast: ask for :class:`FastCarRacing`. Falls back to stock ``CarRacing-v3`` (with a warning, once per
        process) when the installed CarRacing does not match the verified one.
    :param source_hash: override for the installed source hash (for tests).
    :param expected: override for the verified source hash (for tests).
    :return: ``FAST_ENV_ID`` or ``STOCK_ENV_ID``.
    """
    if not fast:
        return STOCK_ENV_ID
    if fast_env_supported(source_hash, expected):
        return FAST_ENV_ID
    _warn_once(_source_mismatch_message())
    return STOCK_ENV_ID


# --------------------------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------------------------
_FIELD = (
    (_cr.PLAYFIELD, _cr.PLAYFIELD),
    (_cr.PLAYFIELD, -_cr.PLAYFIELD),
    (-_cr.PLAYFIELD, -_cr.PLAYFIELD),
    (-_cr.PLAYFIELD, _cr.PLAYFIELD),
)


def _grass_polygons() -> list[list[tuple[float, float]]]:
    """The grass patches, with the same float arithmetic and order as ``CarRacing._render_road``."""
    dim = _cr.GRASS_DIM
    return [
        [
            (dim * x + dim, dim * y + 0),
            (dim * x + 0, dim * y + 0),
            (dim * x + 0, dim * y + dim),
            (dim * x + dim, dim * y + dim),
        ]
        for x in range(-20, 20, 2)
        for y in range(-20, 20, 2)
    ]


class _Geometry:
    """Quads in world coordinates as contiguous arrays, plus bounding discs for a cheap conservative cull."""

    def __init__(self, polys: np.ndarray):
        self.wx = np.ascontiguousarray(polys[..., 0])
        self.wy = np.ascontiguousarray(polys[..., 1])
        self.cx = self.wx.mean(axis=1)
        self.cy = self.wy.mean(axis=1)
        self.radius = np.sqrt((self.wx - self.cx[:, None]) ** 2 + (self.wy - self.cy[:, None]) ** 2).max(axis=1)


_GRASS = np.array(_grass_polygons(), dtype=np.float64)
_N_GRASS = len(_GRASS)


def _quad_covers_rect(quad: list[tuple[float, float]], x0: float, y0: float, x1: float, y1: float) -> bool:
    """Whether the convex quad contains the rectangle [x0, x1] x [y0, y1] (strictly)."""
    area2 = 0.0
    for i in range(4):
        (ax, ay), (bx, by) = quad[i], quad[(i + 1) % 4]
        area2 += ax * by - bx * ay
    if area2 == 0.0:
        return False
    sign = 1.0 if area2 > 0 else -1.0
    corners = ((x0, y0), (x1, y0), (x1, y1), (x0, y1))
    for i in range(4):
        (ax, ay), (bx, by) = quad[i], quad[(i + 1) % 4]
        ex, ey = bx - ax, by - ay
        for cx, cy in corners:
            if sign * (ex * (cy - ay) - ey * (cx - ax)) <= 0.0:
                return False
    return True


# --------------------------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------------------------
class FastCarRacing(CarRacing):
    """
    ``CarRacing`` with a faster renderer whose frames are bit-identical to stock ``CarRacing-v3``.

    Same constructor, spaces, dynamics, rewards and render modes as :class:`gymnasium.envs.box2d.CarRacing`.
    When the installed gymnasium's CarRacing is not the verified one, it warns and renders with the stock code.

    :param render_mode: ``None``, ``"rgb_array"``, ``"state_pixels"`` or ``"human"``.
    :param verbose: print track-generation messages.
    :param lap_complete_percent: fraction of tiles to visit for a lap to count.
    :param domain_randomize: randomize background and track colours.
    :param continuous: continuous (Box) or discrete (5 actions) action space.
    """

    def __init__(
        self,
        render_mode: str | None = None,
        verbose: bool = False,
        lap_complete_percent: float = 0.95,
        domain_randomize: bool = False,
        continuous: bool = True,
    ):
        super().__init__(
            render_mode=render_mode,
            verbose=verbose,
            lap_complete_percent=lap_complete_percent,
            domain_randomize=domain_randomize,
            continuous=continuous,
        )
        # Without a verified CarRacing (or exact rotation arithmetic) render with the stock code: slow but right.
        self._fast_render = fast_env_supported() and _rotation_matches_pygame()
        if not fast_env_supported():
            _warn_once(_source_mismatch_message())
        elif not self._fast_render:
            _warn_once(
                f"sb3_worldmodel: numpy does not reproduce pygame-ce {pygame.version.ver}'s Vector2 rotation "
                "bit for bit; FastCarRacing falls back to stock CarRacing rendering (slower, same frames)."
            )
        self._font: pygame.font.Font | None = None
        self._score_cache: dict[str, tuple[pygame.Surface, pygame.Rect]] = {}
        self._bg_key: bytes | None = None
        self._bg_pixel = 0
        self._road_src: list | None = None
        self._road_len = -1
        self._geometry = _Geometry(_GRASS)
        self._road_colors: list = []

    # ---- caches ------------------------------------------------------------------------------------------------
    def _world_geometry(self) -> _Geometry:
        """Grass then road polygons (drawing order), rebuilt when a new track is generated."""
        road_poly = self.road_poly
        if road_poly is not self._road_src or len(road_poly) != self._road_len:
            self._road_src = road_poly
            self._road_len = len(road_poly)
            polys = _GRASS
            if road_poly:
                road = np.array([[(p[0], p[1]) for p in poly] for poly, _ in road_poly], dtype=np.float64)
                polys = np.concatenate([_GRASS, road])
            self._geometry = _Geometry(polys)
            # Tile colours are arrays that FrictionDetector recolours in place, so keep references.
            self._road_colors = [color for _, color in road_poly]
        return self._geometry

    def _background_pixel(self, canvas: pygame.Surface) -> int:
        """The mapped pixel gfxdraw writes for ``bg_color`` (which may be a float array with domain_randomize)."""
        key = np.asarray(self.bg_color).tobytes()
        if key != self._bg_key:
            probe = pygame.Surface((4, 4), 0, canvas)
            gfxdraw.filled_polygon(probe, [(0, 0), (3, 0), (3, 3), (0, 3)], self.bg_color)
            self._bg_pixel = int(pygame.surfarray.pixels2d(probe)[1, 1])
            self._bg_key = key
        return self._bg_pixel

    def _score_text(self, text: str) -> tuple[pygame.Surface, pygame.Rect]:
        cached = self._score_cache.get(text)
        if cached is None:
            if self._font is None:
                self._font = pygame.font.Font(pygame.font.get_default_font(), 42)
            surface = self._font.render(text, True, (255, 255, 255), (0, 0, 0))
            rect = surface.get_rect()
            rect.center = (60, _WINDOW_H - _WINDOW_H * 2.5 / 40.0)
            if len(self._score_cache) >= _SCORE_CACHE_SIZE:
                self._score_cache.clear()
            cached = self._score_cache[text] = (surface, rect)
        return cached

    # ---- rendering ---------------------------------------------------------------------------------------------
    @staticmethod
    def _surfaces() -> tuple[pygame.Surface, pygame.Surface]:
        """This thread's canvas and flipped frame, shared by its envs: a frame never reads the previous one."""
        pair = getattr(_THREAD_SURFACES, "pair", None)
        if pair is None:
            canvas = pygame.Surface((_WINDOW_W, _WINDOW_H))
            pair = _THREAD_SURFACES.pair = (canvas, pygame.Surface((_WINDOW_W, _WINDOW_H), 0, canvas))
        return pair

    def _render(self, mode: str):
        if not self._fast_render:
            return super()._render(mode)
        assert mode in self.metadata["render_modes"]

        if not pygame.font.get_init():
            pygame.font.init()
            self._font = None
            self._score_cache.clear()
        if self.screen is None and mode == "human":
            pygame.display.init()
            self.screen = pygame.display.set_mode((_WINDOW_W, _WINDOW_H))
        if self.clock is None:
            self.clock = pygame.time.Clock()

        if "t" not in self.__dict__:
            return  # reset() not called yet

        canvas, frame = self._surfaces()

        assert self.car is not None
        angle = -self.car.hull.angle
        zoom = 0.1 * _cr.SCALE * max(1 - self.t, 0) + _cr.ZOOM * _cr.SCALE * min(self.t, 1)
        scroll_x = -(self.car.hull.position[0]) * zoom
        scroll_y = -(self.car.hull.position[1]) * zoom
        trans = pygame.math.Vector2((scroll_x, scroll_y)).rotate_rad(angle)
        trans = (_WINDOW_W / 2 + trans[0], _WINDOW_H / 4 + trans[1])

        self._fast_render_road(canvas, zoom, trans, angle)
        self.car.draw(canvas, zoom, trans, angle, mode not in ["state_pixels_list", "state_pixels"])

        # Same pixels as pygame.transform.flip(canvas, False, True), without allocating 3 MB per frame; the
        # bottom rows are left out as the HUD's black bar covers them.
        src = pygame.surfarray.pixels2d(canvas)
        dst = pygame.surfarray.pixels2d(frame)
        dst[:, : _WINDOW_H - _CANVAS_TOP] = src[:, _WINDOW_H - 1 : _CANVAS_TOP - 1 : -1]
        del src, dst  # unlock the surfaces
        self.surf = frame

        self._render_indicators(_WINDOW_W, _WINDOW_H)
        text, text_rect = self._score_text(f"{self.reward:04.0f}")
        self.surf.blit(text, text_rect)

        if mode == "human":
            pygame.event.pump()
            self.clock.tick(self.metadata["render_fps"])
            assert self.screen is not None
            self.screen.fill(0)
            self.screen.blit(self.surf, (0, 0))
            pygame.display.flip()
        elif mode == "rgb_array":
            return self._create_image_array(self.surf, (_cr.VIDEO_W, _cr.VIDEO_H))
        elif mode == "state_pixels":
            return self._create_image_array(self.surf, (_cr.STATE_W, _cr.STATE_H))
        else:
            return self.isopen

    def _fast_render_road(
        self, canvas: pygame.Surface, zoom: float, translation: tuple[float, float], angle: float
    ) -> None:
        """Draw playfield, grass and road exactly like ``CarRacing._render_road`` does."""
        geo = self._world_geometry()
        # Vector2(1, 0).rotate_rad gives pygame's own cos/sin (including its exact 0/90/180/270 degree cases);
        # the products and sums below are then the same float64 operations Vector2.rotate_rad performs.
        unit = pygame.math.Vector2(1.0, 0.0).rotate_rad(angle)
        cos_a, sin_a = unit[0], unit[1]
        tx, ty = translation

        field = [((cos_a * x - sin_a * y) * zoom + tx, (sin_a * x + cos_a * y) * zoom + ty) for x, y in _FIELD]
        mc = _COVER_MARGIN
        # Scan-converting the playfield would set every visible canvas pixel to bg_color when it covers the
        # canvas with margin (its AA edges then fall outside), so a fill writes the same pixels.
        covered = _quad_covers_rect(field, -mc, _CANVAS_TOP - mc, _WINDOW_W + mc, _WINDOW_H + mc)
        # numpy's fill rather than Surface.fill (SDL's streaming stores evict the canvas from the cache; the
        # gfxdraw calls below then run ~2x slower).
        pixels = pygame.surfarray.pixels2d(canvas)
        pixels[:, _CANVAS_TOP:].fill(self._background_pixel(canvas) if covered else 0)  # a new Surface is zeros
        del pixels  # unlock the surface
        if not covered:
            gfxdraw.aapolygon(canvas, field, self.bg_color)
            gfxdraw.filled_polygon(canvas, field, self.bg_color)

        # Conservative pre-cull on bounding discs (rotation and uniform scaling keep distances), so the exact
        # per-vertex tests below only run on the few polygons near the screen.
        m = _CULL_MARGIN
        ccx = (cos_a * geo.cx - sin_a * geo.cy) * zoom + tx
        ccy = (sin_a * geo.cx + cos_a * geo.cy) * zoom + ty
        reach = geo.radius * zoom + (m + 1.0)
        near_x = np.abs(ccx - _WINDOW_W / 2) < _WINDOW_W / 2 + reach
        near_y = np.abs(ccy - (_WINDOW_H + _CANVAS_TOP) / 2) < (_WINDOW_H - _CANVAS_TOP) / 2 + reach
        cand = np.flatnonzero(near_x & near_y)
        if cand.size == 0:
            return
        wx = geo.wx[cand]
        wy = geo.wy[cand]
        sx = (cos_a * wx - sin_a * wy) * zoom + tx
        sy = (sin_a * wx + cos_a * wy) * zoom + ty

        # CarRacing's own culling: a vertex within the screen enlarged by MAX_SHAPE_DIM ...
        lim = _cr.MAX_SHAPE_DIM
        keep = ((-lim <= sx) & (sx <= _WINDOW_W + lim) & (-lim <= sy) & (sy <= _WINDOW_H + lim)).any(axis=1)
        # ... and skip what cannot change a visible canvas pixel (gfxdraw truncates coordinates by < 1 px and its
        # antialiased edges reach 1 px beyond them).
        keep &= sx.max(axis=1) > -m
        keep &= sx.min(axis=1) < _WINDOW_W + m
        keep &= sy.max(axis=1) > _CANVAS_TOP - m
        keep &= sy.min(axis=1) < _WINDOW_H + m
        if not keep.any():
            return
        points = np.stack((sx[keep], sy[keep]), axis=-1).tolist()

        grass_color = self.grass_color
        road_colors = self._road_colors
        aapolygon = gfxdraw.aapolygon
        filled_polygon = gfxdraw.filled_polygon
        for i, poly in zip(cand[keep].tolist(), points, strict=True):
            color = grass_color if i < _N_GRASS else [int(c) for c in road_colors[i - _N_GRASS]]
            aapolygon(canvas, poly, color)
            filled_polygon(canvas, poly, color)
