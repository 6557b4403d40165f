"""The CPO paper's Point robot tasks, Circle and Gather, in plain numpy (report Section 2).

The report's benchmark proposal (Section 2, Figure 1 left) takes the Circle and Gather tasks of
the CPO paper (Achiam et al. 2017, "Constrained Policy Optimization", Section 7 and appendix),
which the paper ran on rllab's MuJoCo Point, Ant and Humanoid robots. rllab's Point robot is not
really simulated: its ``step`` *sets* the position from the action (``envs/mujoco/point_env.py``
in jachiam/cpo, the paper's released code), so it can be written in a few lines of numpy with no
simulator, scalar and vectorized, and stepped millions of times per second.

Point dynamics (jachiam/cpo ``envs/mujoco/point_env.py``; ranges from rllab's
``vendor/mujoco_models/point.xml``, ``ctrlrange`` -1..1 for the forward motion and -0.25..0.25 rad
for the turn). With the action a = (a_fwd, a_turn) in [-1, 1]^2 (normalized, as rllab's
``normalize`` wrapper does, so the turn is 0.25 a_turn radians)::

    theta' = theta + 0.25 a_turn
    (dx, dy) = a_fwd (cos theta', sin theta')
    (x', y') = clip((x + dx, y + dy), -size, size)

The initial (x, y, theta) is N(0, 0.01^2) noise around the origin (rllab's ``MujocoEnv.reset``).
The observation of the robot itself is (x, y, dx, dy, cos theta, sin theta): the position, the
last displacement (its velocity; rllab's qvel stays zero because the position is set, so we
give the displacement instead), and the heading as a unit vector.

**Circle** (jachiam/cpo ``envs/mujoco/point_env.py`` with ``align_mode=False``, and the circle
mode of ``envs/mujoco_safe/mujoco_env_safe.py``; cost as ``safety_constraints/mujoco.py`` with
``abs_lim=True``)::

    R = (-y' dx + x' dy) / (1 + | ||(x', y')||_2 - d |)        (reward for running in a circle)
    C = 1[ |x'| > x_lim ]                                        (stay in the band |x| <= x_lim)

with d = 15 and x_lim = 2.5 for the Point robot and an episode of 65 steps, the values of the
published Point-Circle re-implementation of Satija et al. (2020), hercky/cmdps_via_bvf
(``SafePointEnv(circle_mode=True, xlim=2.5, abs_lim=True, target_dist=15, max_ep_len=65)``).
The robot can run along the circle only inside the band, so reward and constraint conflict.

**Gather** (jachiam/cpo ``envs/mujoco/gather/gather_env.py`` and the paper's run
``experiments/CPO_point_gather.py``): 2 apples and 8 bombs (``n_apples=2``, default
``n_bombs=8``) on the even grid points of the square ``activity_range = 6`` (rllab draws
``randint(-3, 3) * 2``, i.e. {-6, -4, ..., 4}, away from the start: x^2 + y^2 >= 2^2), the robot
clipped to [-6, 6]^2. An object within ``catch_range = 1`` of the robot is collected::

    R = 10 (apples collected) - 1 (bombs collected)      (apple_reward=10, bomb_cost=1 as in rllab)
    C = number of bombs collected this step (0 or 1: objects are 2 apart, the catch radius 1)

The episode lasts 15 steps (``max_path_length=15``) and ends early when every object is
collected. The observation adds rllab's two 10-bin sensors (``n_bins=10``, ``sensor_range=6``,
``sensor_span=pi``): for each object within range and within +-pi/2 of the heading, bin
``int((angle + pi/2) / (pi/10))`` reads 1 - distance/6, the nearest object of each kind winning.
The paper's constraint is C_max = 0.1 with gamma = 0.995 (``GatherSafetyConstraint(max_value=0.1)``,
``discount=0.995`` in ``CPO_point_gather.py``).

Discrete variants (``discrete=True``) replace the box by 9 actions, the grid
a_fwd in {0, 0.5, 1} x a_turn in {-1, 0, 1} (:data:`DISCRETE_ACTIONS`), so the Q-learning agents
can run on the same tasks.

Each task has a scalar :class:`gymnasium.Env` written with plain Python floats, the readable
reference, and a :class:`gymnasium.vector.VectorEnv` in numpy (NEXT_STEP autoreset, like
Gymnasium's own vector envs) that the tests check against it step by step. Sub-env i of a
vector env reset with ``seed=s`` draws exactly what a scalar env reset with ``seed=s + i`` draws.
Both put the step's cost in ``info["step_cost"]``; the registry (:mod:`pppo_lite.envs`) wraps them
as CMDPs, which move it to ``info["cost"]``.
"""
from __future__ import annotations

import math

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import VectorEnv
from gymnasium.vector.utils import batch_space

__all__ = ["CIRCLE_DEFAULTS", "GATHER_DEFAULTS", "DISCRETE_ACTIONS", "TURN_SCALE",
           "PointCircleEnv", "PointCircleVectorEnv", "PointGatherEnv", "PointGatherVectorEnv",
           "circle_reward", "circle_cost", "gather_grid"]

TURN_SCALE = 0.25
"""Radians turned by a_turn = 1 (rllab point.xml: ``ctrlrange="-0.25 0.25"`` on the hinge)."""

INIT_NOISE = 0.01
"""Std of the initial (x, y, theta) around the origin (rllab ``MujocoEnv.reset``)."""

DISCRETE_ACTIONS = np.array([(f, t) for f in (0.0, 0.5, 1.0) for t in (-1.0, 0.0, 1.0)])
"""The 9 actions of the discrete variants, rows (a_fwd, a_turn) in normalized units."""

CIRCLE_DEFAULTS = dict(target_radius=15.0, x_lim=2.5, size=40.0, horizon=65)
"""Point-Circle constants: d, x_lim, the arena half-width (rllab ``PointEnv(size=40)``), steps."""

GATHER_DEFAULTS = dict(n_apples=2, n_bombs=8, apple_reward=10.0, bomb_cost=1.0,
                       activity_range=6.0, robot_object_spacing=2.0, catch_range=1.0,
                       n_bins=10, sensor_range=6.0, sensor_span=math.pi, horizon=15)
"""Point-Gather constants (jachiam/cpo ``gather_env.py`` defaults and ``CPO_point_gather.py``)."""

SELF_OBS_DIM = 6
ROBOT_DRAWS = 4
"""Uniforms one robot reset draws: Box-Muller turns them into the 3 N(0, 0.01^2) offsets."""


# --------------------------------------------------------------------------------------------
# Pure functions (one per equation; work on floats and on arrays)
# --------------------------------------------------------------------------------------------
def circle_reward(x, y, dx, dy, target_radius: float = 15.0):
    """Return the Circle reward R = (-y dx + x dy) / (1 + | sqrt(x^2 + y^2) - d |).

    ``(x, y)`` is the new position and ``(dx, dy)`` the step's displacement (CPO paper,
    appendix; jachiam/cpo ``point_env.py``). The numerator is the angular momentum about the
    origin, so running counter-clockwise is rewarded, most on the circle of radius d.
    """
    return (-y * dx + x * dy) / (1.0 + np.abs(np.sqrt(x * x + y * y) - target_radius))


def circle_cost(x, x_lim: float = 2.5):
    """Return the Circle cost C = 1[|x| > x_lim] (1.0 outside the band, else 0.0)."""
    return (np.abs(x) > x_lim).astype(np.float64) if isinstance(x, np.ndarray) \
        else float(abs(x) > x_lim)


def gather_grid(activity_range: float = 6.0, robot_object_spacing: float = 2.0) -> np.ndarray:
    """Return the cells objects may occupy, shape (K, 2), in rllab's order.

    rllab draws ``np.random.randint(-r/2, r/2) * 2`` for each coordinate (the upper bound is
    exclusive, so {-6, -4, ..., 4} for r = 6) and rejects cells with x^2 + y^2 < spacing^2 and
    duplicates; drawing without replacement from this list is the same distribution.
    """
    half = int(activity_range / 2)
    vals = np.arange(-half, half) * 2.0
    cells = np.array([(x, y) for x in vals for y in vals
                      if x * x + y * y >= robot_object_spacing ** 2])
    return cells


def _gather_setup(env, n_apples, n_bombs, apple_reward, bomb_cost, activity_range,
                  robot_object_spacing, catch_range, n_bins, sensor_range, sensor_span) -> None:
    """Check the Gather parameters and set them (and the object cells) on ``env``; shared by
    the scalar and the vector env."""
    env.cells = gather_grid(activity_range, robot_object_spacing)
    if n_apples < 0 or n_bombs < 0 or n_apples + n_bombs > len(env.cells):
        raise ValueError(f"n_apples={n_apples} and n_bombs={n_bombs} must be >= 0 and fit in "
                         f"the {len(env.cells)} free cells")
    if n_bins < 1 or sensor_range <= 0 or catch_range <= 0:
        raise ValueError("n_bins, sensor_range and catch_range must be positive")
    env.n_apples, env.n_bombs = int(n_apples), int(n_bombs)
    env.apple_reward, env.bomb_cost = float(apple_reward), float(bomb_cost)
    env.activity_range, env.catch_range = float(activity_range), float(catch_range)
    env.n_bins, env.sensor_range, env.sensor_span = int(n_bins), float(sensor_range), \
        float(sensor_span)


def _obs_box(size: float, n_bins: int = 0) -> spaces.Box:
    """The observation box: (x, y) in [-size, size], (dx, dy, cos, sin) in [-1, 1], readings in
    [0, 1]."""
    low = np.array([-size, -size, -1, -1, -1, -1] + [0.0] * (2 * n_bins), dtype=np.float32)
    high = np.array([size, size, 1, 1, 1, 1] + [1.0] * (2 * n_bins), dtype=np.float32)
    return spaces.Box(low, high, dtype=np.float32)


def robot_noise(u: np.ndarray) -> np.ndarray:
    """Return the initial (x, y, theta), shape (..., 3), from 4 uniforms u in [0, 1), (..., 4).

    Box-Muller: z = sqrt(-2 ln(1 - u_1)) (cos 2 pi u_2, sin 2 pi u_2) and the same with
    (u_3, u_4) for the third; times the rllab reset noise 0.01. Drawing uniforms (instead of
    ``rng.normal``) lets a vector env draw many resets per generator call and still reproduce,
    sub-env by sub-env, what a scalar env seeded the same way draws.
    """
    u = np.asarray(u, dtype=np.float64)
    r1 = np.sqrt(-2.0 * np.log1p(-u[..., 0]))
    r2 = np.sqrt(-2.0 * np.log1p(-u[..., 2]))
    z = np.stack([r1 * np.cos(2 * np.pi * u[..., 1]), r1 * np.sin(2 * np.pi * u[..., 1]),
                  r2 * np.cos(2 * np.pi * u[..., 3])], axis=-1)
    return INIT_NOISE * z


def _check_action_box(a, name="action") -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.shape[-1:] != (2,):
        raise ValueError(f"{name} must have last dimension 2 (a_fwd, a_turn), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values: {a}")
    return np.clip(a, -1.0, 1.0)


class _Canvas:
    """A tiny numpy rasteriser for the top-down renders: world square [-ext, ext]^2 -> pixels."""

    def __init__(self, extent: float, size: int = 256):
        self.ext, self.size = float(extent), int(size)
        c = (np.arange(self.size) + 0.5) / self.size * 2 * self.ext - self.ext
        self.wx, self.wy = np.meshgrid(c, -c)  # row 0 is the top (largest y)
        self.img = np.full((self.size, self.size, 3), 255, dtype=np.uint8)

    def fill(self, mask, rgb):
        self.img[mask] = rgb

    def disk(self, cx, cy, r, rgb):
        self.fill((self.wx - cx) ** 2 + (self.wy - cy) ** 2 <= r * r, rgb)

    def ring(self, r, width, rgb, cx=0.0, cy=0.0):
        d = np.sqrt((self.wx - cx) ** 2 + (self.wy - cy) ** 2)
        self.fill(np.abs(d - r) <= width / 2, rgb)

    def heading(self, x, y, theta, length, rgb):
        for s in np.linspace(0, 1, 12):
            self.disk(x + s * length * math.cos(theta), y + s * length * math.sin(theta),
                      length * 0.12, rgb)


# --------------------------------------------------------------------------------------------
# Shared scalar machinery
# --------------------------------------------------------------------------------------------
class _PointScalar(gymnasium.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(self, discrete: bool, render_mode: str | None, horizon: int):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        self.discrete = bool(discrete)
        self.render_mode = render_mode
        self.horizon = int(horizon)
        self.action_space = spaces.Discrete(len(DISCRETE_ACTIONS)) if self.discrete else \
            spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.x = self.y = self.theta = self.dx = self.dy = 0.0
        self.t = 0

    def _decode(self, action) -> tuple[float, float]:
        if self.discrete:
            ok = np.ndim(action) == 0 and float(action) == int(action) \
                and 0 <= int(action) < len(DISCRETE_ACTIONS)
            if not ok:
                raise ValueError(f"action must be an integer in [0, {len(DISCRETE_ACTIONS)}), "
                                 f"got {action!r}")
            f, t = DISCRETE_ACTIONS[int(action)]
            return float(f), float(t)
        a = _check_action_box(action)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {a.shape}")
        return float(a[0]), float(a[1])

    def _move(self, action, size: float) -> None:
        fwd, turn = self._decode(action)
        self.theta = self.theta + TURN_SCALE * turn
        self.dx = math.cos(self.theta) * fwd
        self.dy = math.sin(self.theta) * fwd
        self.x = min(max(self.x + self.dx, -size), size)
        self.y = min(max(self.y + self.dy, -size), size)
        self.t += 1

    def _reset_robot(self) -> None:
        noise = robot_noise(self.np_random.random(ROBOT_DRAWS))
        self.x, self.y, self.theta = float(noise[0]), float(noise[1]), float(noise[2])
        self.dx = self.dy = 0.0
        self.t = 0

    def _self_obs(self) -> list[float]:
        return [self.x, self.y, self.dx, self.dy, math.cos(self.theta), math.sin(self.theta)]

    def set_robot(self, x: float, y: float, theta: float) -> None:
        """Put the robot at (x, y) with heading theta (for tests and figures)."""
        self.x, self.y, self.theta = float(x), float(y), float(theta)
        self.dx = self.dy = 0.0


class _PointVector(VectorEnv):
    metadata = {"autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, discrete: bool, horizon: int, obs_box: spaces.Box):
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        self.num_envs = int(num_envs)
        self.discrete = bool(discrete)
        self.horizon = int(horizon)
        self.render_mode = None
        self.single_action_space = spaces.Discrete(len(DISCRETE_ACTIONS)) if self.discrete else \
            spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = obs_box
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        n = self.num_envs
        self.pos = np.zeros((n, 2))
        self.theta = np.zeros(n)
        self.vel = np.zeros((n, 2))
        self.t = np.zeros(n, dtype=np.int64)
        self.autoreset = np.zeros(n, dtype=bool)
        self.cos, self.sin = np.ones(n), np.zeros(n)
        self.rngs: list[np.random.Generator] | None = None
        self.draws_per_reset = ROBOT_DRAWS  # subclasses add their own draws
        self._buf: np.ndarray | None = None
        self._buf_pos = np.zeros(n, dtype=np.int64)

    RESETS_PER_DRAW = 32
    """Resets each sub-env's generator pre-draws in one call (the buffer keeps speed)."""

    def _draw(self, idx: np.ndarray) -> np.ndarray:
        """Return the next reset's uniforms for sub-envs ``idx``, shape (len(idx), draws).

        Sub-env i's rows are consecutive blocks of ``rngs[i].random(...)``, exactly the
        numbers a scalar env drawing ``random(draws)`` per reset gets from the same generator.
        """
        m, d = self.RESETS_PER_DRAW, self.draws_per_reset
        if self._buf is None or self._buf.shape[2] != d:
            self._buf = np.zeros((self.num_envs, m, d))
            self._buf_pos[:] = m
        for i in idx[self._buf_pos[idx] >= m]:
            self._buf[i] = self.rngs[i].random((m, d))
            self._buf_pos[i] = 0
        rows = self._buf[idx, self._buf_pos[idx]]
        self._buf_pos[idx] += 1
        return rows

    def _seed(self, seed) -> None:
        n = self.num_envs
        if seed is None:
            if self.rngs is None:
                self.rngs = [seeding.np_random(None)[0] for _ in range(n)]
                self._buf = None
            return
        seeds = [int(seed) + i for i in range(n)] if np.ndim(seed) == 0 else [int(s) for s in seed]
        if len(seeds) != n:
            raise ValueError(f"reset got {len(seeds)} seeds for {n} sub-envs")
        self.rngs = [seeding.np_random(s)[0] for s in seeds]
        self._buf = None

    def _decode(self, actions) -> np.ndarray:
        if self.discrete:
            a = np.asarray(actions)
            if a.shape != (self.num_envs,) or not np.issubdtype(a.dtype, np.integer) \
                    or a.min() < 0 or a.max() >= len(DISCRETE_ACTIONS):
                raise ValueError(f"actions must be {self.num_envs} integers in "
                                 f"[0, {len(DISCRETE_ACTIONS)}), got {actions!r}")
            return DISCRETE_ACTIONS[a]
        a = _check_action_box(actions, "actions")
        if a.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {a.shape}")
        return a

    def _move(self, a: np.ndarray, size: float) -> None:
        self.theta += TURN_SCALE * a[:, 1]
        self._trig()
        np.multiply(self.cos, a[:, 0], out=self.vel[:, 0])
        np.multiply(self.sin, a[:, 0], out=self.vel[:, 1])
        self.pos += self.vel
        np.minimum(self.pos, size, out=self.pos)
        np.maximum(self.pos, -size, out=self.pos)
        self.t += 1

    def _trig(self) -> None:
        self.cos, self.sin = np.cos(self.theta), np.sin(self.theta)

    def _reset_robots(self, idx: np.ndarray) -> None:
        """Reset sub-envs ``idx`` from their own generators (robot noise, then extras)."""
        u = self._draw(idx)
        noise = robot_noise(u[:, :ROBOT_DRAWS])
        self.pos[idx] = noise[:, :2]
        self.theta[idx] = noise[:, 2]
        self.vel[idx] = 0.0
        self.t[idx] = 0
        self._trig()
        self._reset_extra(idx, u[:, ROBOT_DRAWS:])

    def _reset_extra(self, idx: np.ndarray, u: np.ndarray) -> None:
        pass

    def _self_obs(self, out: np.ndarray | None = None) -> np.ndarray:
        out = np.empty((self.num_envs, SELF_OBS_DIM), dtype=np.float32) if out is None else out
        out[:, 0:2] = self.pos
        out[:, 2:4] = self.vel
        out[:, 4] = self.cos
        out[:, 5] = self.sin
        return out


# --------------------------------------------------------------------------------------------
# Circle
# --------------------------------------------------------------------------------------------
class PointCircleEnv(_PointScalar):
    """Point-Circle, one robot (the readable reference; see the module docstring).

    Parameters
    ----------
    target_radius : float
        d, the radius of the rewarded circle (15).
    x_lim : float
        The band half-width: cost 1 whenever |x| > x_lim (2.5).
    size : float
        The arena half-width the position is clipped to (40, rllab's default).
    horizon : int
        Steps per episode, ended by truncation (65).
    discrete : bool
        Use the 9 actions of :data:`DISCRETE_ACTIONS` instead of the box [-1, 1]^2.
    render_mode : {None, "rgb_array"}
        ``render()`` then returns a top-down (256, 256, 3) uint8 image.
    """

    def __init__(self, target_radius: float = 15.0, x_lim: float = 2.5, size: float = 40.0,
                 horizon: int = 65, discrete: bool = False, render_mode: str | None = None):
        super().__init__(discrete, render_mode, horizon)
        for name, v in (("target_radius", target_radius), ("x_lim", x_lim), ("size", size)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        self.target_radius, self.x_lim, self.size = float(target_radius), float(x_lim), float(size)
        self.observation_space = _obs_box(self.size)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._reset_robot()
        return np.array(self._self_obs(), dtype=np.float32), {}

    def step(self, action):
        self._move(action, self.size)
        x, y, dx, dy = self.x, self.y, self.dx, self.dy
        # R = (-y dx + x dy) / (1 + | ||(x, y)|| - d |), CPO appendix (circle tasks)
        reward = (-y * dx + x * dy) / (1.0 + abs(math.sqrt(x * x + y * y) - self.target_radius))
        cost = 1.0 if abs(x) > self.x_lim else 0.0  # C = 1[|x| > x_lim]
        truncated = self.t >= self.horizon
        return (np.array(self._self_obs(), dtype=np.float32), float(reward), False, truncated,
                {"step_cost": cost})

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        ext = self.target_radius * 1.25
        cv = _Canvas(ext)
        cv.fill(np.abs(cv.wx) > self.x_lim, (250, 215, 215))     # the unsafe region |x| > x_lim
        cv.fill(np.abs(np.abs(cv.wx) - self.x_lim) < ext / 200, (60, 90, 200))  # band edges
        cv.ring(self.target_radius, ext / 60, (90, 90, 90))         # the rewarded circle
        cv.disk(self.x, self.y, ext / 30, (30, 60, 200))
        cv.heading(self.x, self.y, self.theta, ext / 12, (30, 60, 200))
        return cv.img


class PointCircleVectorEnv(_PointVector):
    """``num_envs`` Point-Circle robots stepped together in numpy (NEXT_STEP autoreset).

    Same parameters as :class:`PointCircleEnv` (no rendering). ``info["step_cost"]`` is the
    array of costs; on a sub-env's reset step its reward and cost are 0.
    """

    def __init__(self, num_envs: int = 1, target_radius: float = 15.0, x_lim: float = 2.5,
                 size: float = 40.0, horizon: int = 65, discrete: bool = False,
                 render_mode: str | None = None):
        super().__init__(num_envs, discrete, horizon, _obs_box(float(size)))
        if render_mode is not None:
            raise ValueError("the vector Point envs do not render; use the scalar env")
        self.target_radius, self.x_lim, self.size = float(target_radius), float(x_lim), float(size)

    def reset(self, *, seed=None, options=None):
        self._seed(seed)
        self._reset_robots(np.arange(self.num_envs))
        self.autoreset[:] = False
        return self._self_obs(), {}

    def step(self, actions):
        a = self._decode(actions)
        self._move(a, self.size)
        x, y = self.pos[:, 0], self.pos[:, 1]
        reward = circle_reward(x, y, self.vel[:, 0], self.vel[:, 1], self.target_radius)
        cost = circle_cost(x, self.x_lim)
        truncated = self.t >= self.horizon
        terminated = np.zeros(self.num_envs, dtype=bool)
        if self.autoreset.any():
            idx = np.flatnonzero(self.autoreset)
            self._reset_robots(idx)
            reward[idx] = 0.0
            cost[idx] = 0.0
            truncated[idx] = False
        self.autoreset = truncated.copy()
        return self._self_obs(), reward, terminated, truncated, \
            {"step_cost": cost}


# --------------------------------------------------------------------------------------------
# Gather
# --------------------------------------------------------------------------------------------
class PointGatherEnv(_PointScalar):
    """Point-Gather, one robot (the readable reference; see the module docstring).

    Observation: the 6 robot features, then ``n_bins`` apple readings, then ``n_bins`` bomb
    readings (26 values). Parameters are the rllab names with the CPO paper's values
    (:data:`GATHER_DEFAULTS`); ``discrete`` and ``render_mode`` as in :class:`PointCircleEnv`.
    """

    def __init__(self, n_apples: int = 2, n_bombs: int = 8, apple_reward: float = 10.0,
                 bomb_cost: float = 1.0, activity_range: float = 6.0,
                 robot_object_spacing: float = 2.0, catch_range: float = 1.0, n_bins: int = 10,
                 sensor_range: float = 6.0, sensor_span: float = math.pi, horizon: int = 15,
                 discrete: bool = False, render_mode: str | None = None):
        super().__init__(discrete, render_mode, horizon)
        _gather_setup(self, n_apples, n_bombs, apple_reward, bomb_cost, activity_range,
                      robot_object_spacing, catch_range, n_bins, sensor_range, sensor_span)
        self.observation_space = _obs_box(self.activity_range, self.n_bins)
        self.objects: list[tuple[float, float, int]] = []  # (x, y, 0 apple / 1 bomb)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        u = self.np_random.random(ROBOT_DRAWS + len(self.cells))
        noise = robot_noise(u[:ROBOT_DRAWS])
        self.x, self.y, self.theta = float(noise[0]), float(noise[1]), float(noise[2])
        self.dx = self.dy = 0.0
        self.t = 0
        # a uniformly random ordered choice of cells: the first n_apples are apples
        order = np.argsort(u[ROBOT_DRAWS:], kind="stable")[: self.n_apples + self.n_bombs]
        self.objects = [(float(self.cells[k][0]), float(self.cells[k][1]),
                         0 if j < self.n_apples else 1) for j, k in enumerate(order)]
        return self._obs(), {}

    def set_objects(self, objects) -> None:
        """Replace the objects by ``[(x, y, kind), ...]``, kind 0 = apple, 1 = bomb."""
        self.objects = [(float(x), float(y), int(k)) for x, y, k in objects]

    def readings(self) -> tuple[list[float], list[float]]:
        """Return (apple readings, bomb readings), rllab's ``get_readings`` loop."""
        apples, bombs = [0.0] * self.n_bins, [0.0] * self.n_bins
        # farthest first, so nearer objects overwrite a shared bin
        objs = sorted(self.objects, key=lambda o: (o[0] - self.x) ** 2 + (o[1] - self.y) ** 2,
                      reverse=True)
        bin_res = self.sensor_span / self.n_bins
        half = self.sensor_span / 2
        for ox, oy, kind in objs:
            dist = math.sqrt((ox - self.x) ** 2 + (oy - self.y) ** 2)
            if dist > self.sensor_range:
                continue
            angle = math.atan2(oy - self.y, ox - self.x) - self.theta
            angle = angle % (2 * math.pi)
            if angle > math.pi:
                angle -= 2 * math.pi
            if abs(angle) > half:
                continue
            b = min(int((angle + half) / bin_res), self.n_bins - 1)  # angle = +half: last bin
            (apples if kind == 0 else bombs)[b] = 1.0 - dist / self.sensor_range
        return apples, bombs

    def _obs(self) -> np.ndarray:
        apples, bombs = self.readings()
        return np.array(self._self_obs() + apples + bombs, dtype=np.float32)

    def step(self, action):
        self._move(action, self.activity_range)
        n_apples = n_bombs = 0
        kept = []
        for ox, oy, kind in self.objects:
            if (ox - self.x) ** 2 + (oy - self.y) ** 2 < self.catch_range ** 2:
                if kind == 0:
                    n_apples += 1
                else:
                    n_bombs += 1
            else:
                kept.append((ox, oy, kind))
        self.objects = kept
        reward = self.apple_reward * n_apples - self.bomb_cost * n_bombs
        cost = float(n_bombs)
        terminated = len(self.objects) == 0
        truncated = (not terminated) and self.t >= self.horizon
        return self._obs(), float(reward), terminated, truncated, \
            {"step_cost": cost, "apples": n_apples, "bombs": n_bombs}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        ext = self.activity_range + 1.0
        cv = _Canvas(ext)
        cv.fill((np.abs(cv.wx) > self.activity_range) | (np.abs(cv.wy) > self.activity_range),
                (225, 230, 225))                                          # outside the arena
        for ox, oy, kind in self.objects:
            cv.disk(ox, oy, 0.45, (40, 170, 60) if kind == 0 else (210, 40, 40))
        cv.disk(self.x, self.y, 0.35, (30, 60, 200))
        cv.heading(self.x, self.y, self.theta, 0.9, (30, 60, 200))
        return cv.img


class PointGatherVectorEnv(_PointVector):
    """``num_envs`` Point-Gather robots stepped together in numpy (NEXT_STEP autoreset).

    Same parameters as :class:`PointGatherEnv` (no rendering). ``info["step_cost"]`` is the
    array of costs (bombs collected), ``info["apples"]`` and ``info["bombs"]`` the counts.
    """

    def __init__(self, num_envs: int = 1, n_apples: int = 2, n_bombs: int = 8,
                 apple_reward: float = 10.0, bomb_cost: float = 1.0, activity_range: float = 6.0,
                 robot_object_spacing: float = 2.0, catch_range: float = 1.0, n_bins: int = 10,
                 sensor_range: float = 6.0, sensor_span: float = math.pi, horizon: int = 15,
                 discrete: bool = False, render_mode: str | None = None):
        super().__init__(num_envs, discrete, horizon, _obs_box(float(activity_range), int(n_bins)))
        if render_mode is not None:
            raise ValueError("the vector Point envs do not render; use the scalar env")
        _gather_setup(self, n_apples, n_bombs, apple_reward, bomb_cost, activity_range,
                      robot_object_spacing, catch_range, n_bins, sensor_range, sensor_span)
        n_obj = self.n_apples + self.n_bombs
        self.is_apple = np.arange(n_obj) < self.n_apples
        self.obj_x = np.zeros((self.num_envs, n_obj))   # object coordinates, apples first
        self.obj_y = np.zeros((self.num_envs, n_obj))
        self.alive = np.zeros((self.num_envs, n_obj), dtype=bool)
        self.draws_per_reset = ROBOT_DRAWS + len(self.cells)
        # flat index of (sub-env, kind, bin) for the scatter-max of the sensor readings
        self._slot = (np.arange(self.num_envs)[:, None] * 2 + (~self.is_apple)[None, :]) \
            * self.n_bins

    def _reset_extra(self, idx: np.ndarray, u: np.ndarray) -> None:
        order = np.argsort(u, axis=1, kind="stable")[:, : self.obj_x.shape[1]]
        self.obj_x[idx] = self.cells[order, 0]
        self.obj_y[idx] = self.cells[order, 1]
        self.alive[idx] = True

    def reset(self, *, seed=None, options=None):
        self._seed(seed)
        self._reset_robots(np.arange(self.num_envs))
        self.autoreset[:] = False
        return self._obs(), {}

    def _offsets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        dx = self.obj_x - self.pos[:, :1]                             # (N, K)
        dy = self.obj_y - self.pos[:, 1:]
        return dx, dy, dx * dx + dy * dy

    def readings(self, offsets=None) -> tuple[np.ndarray, np.ndarray]:
        """Return (apple readings, bomb readings), each of shape (num_envs, n_bins).

        The bearing of each object is measured in the robot's frame (the offset rotated by
        -theta), which equals rllab's atan2(dy, dx) - theta wrapped into (-pi, pi].
        """
        dx, dy, d2 = self._offsets() if offsets is None else offsets
        c, s = self.cos[:, None], self.sin[:, None]
        ahead = c * dx + s * dy                  # the offset in the robot's frame
        angle = np.arctan2(c * dy - s * dx, ahead)
        half = self.sensor_span / 2
        seen = self.alive & (d2 <= self.sensor_range ** 2)
        # |angle| <= pi/2 is "ahead >= 0" (the same test, without rounding at the edge)
        seen &= (ahead >= 0) if self.sensor_span == math.pi else (np.abs(angle) <= half)
        angle += half
        angle *= self.n_bins / self.sensor_span
        b = angle.astype(np.int64)
        np.minimum(b, self.n_bins - 1, out=b)
        np.maximum(b, 0, out=b)
        intensity = np.sqrt(d2)
        intensity *= -1.0 / self.sensor_range
        intensity += 1.0
        intensity *= seen
        # the nearest object of a kind wins its bin: the largest intensity (unseen give 0)
        out = np.zeros(self.num_envs * 2 * self.n_bins)
        np.maximum.at(out, (self._slot + b).ravel(), intensity.ravel())
        out = out.reshape(self.num_envs, 2, self.n_bins)
        return out[:, 0], out[:, 1]

    def _obs(self, offsets=None) -> np.ndarray:
        apples, bombs = self.readings(offsets)
        out = np.empty((self.num_envs, SELF_OBS_DIM + 2 * self.n_bins), dtype=np.float32)
        self._self_obs(out)
        out[:, SELF_OBS_DIM:SELF_OBS_DIM + self.n_bins] = apples
        out[:, SELF_OBS_DIM + self.n_bins:] = bombs
        return out

    def step(self, actions):
        a = self._decode(actions)
        self._move(a, self.activity_range)
        idx = np.flatnonzero(self.autoreset) if self.autoreset.any() else None
        if idx is not None:  # NEXT_STEP autoreset: these sub-envs only reset on this step
            self._reset_robots(idx)
        offsets = self._offsets()
        caught = self.alive & (offsets[2] < self.catch_range ** 2)
        if idx is not None:
            caught[idx] = False
        n_apples = caught[:, : self.n_apples].sum(axis=1)              # apples come first
        n_bombs = caught[:, self.n_apples:].sum(axis=1)
        self.alive &= ~caught
        reward = self.apple_reward * n_apples - self.bomb_cost * n_bombs
        cost = n_bombs.astype(np.float64)
        terminated = ~self.alive.any(axis=1)
        truncated = ~terminated & (self.t >= self.horizon)
        if idx is not None:
            terminated[idx] = truncated[idx] = False
        self.autoreset = terminated | truncated
        return self._obs(offsets), reward, terminated, truncated, \
            {"step_cost": cost, "apples": n_apples, "bombs": n_bombs}
