"""A Gymnasium environment of the delayed PIDE: ``pide/DelayPIDE-v0``.

Importing this module registers the environment, so that::

    import gymnasium
    env = gymnasium.make("plant_sim.gym_env:pide/DelayPIDE-v0", scenario="paper-d2")

works without a prior import. The agent is the controller: it sees the published state
(what the plant node puts on ``pide/<run>/state``) and returns the boundary value U, held
over one control period (sample and hold, as in :func:`plant_sim.closed_loop.simulate`).
The plant is the real one (:func:`plant_sim.make_plant`, upwind or characteristics per
scenario); fed the exact backstepping law's U, an episode reproduces ``simulate`` bit for bit.

Spaces
------
observation : Dict
    ``"tau"``: Box(0, inf, (n+1,), float64), the delay tau(s_i) on the published grid
    ``s_i = i/n`` [time units]; ``"x"``: Box(-inf, inf, (n+1,), float64), ``x(s_i, t_k)``
    (``x[0]`` is the boundary value held over the previous period); ``"u"``:
    Box(-inf, inf, (n+1, n+1), float64), the delay state ``u(s_i, r_j, t_k) =
    x(1, t_k - tau(s_i)(1 - r_j))``, ``r_j = j/n``, with the grid delay state; with the outlet history
    (``delay_state="history"``, the default of the exact-transport plant) ``"history"`` instead:
    Box(-inf, inf, (H,), float64), ``y(t_k - (H-1-j) dt)`` oldest first at the plant's step ``dt``
    (:attr:`DelayPIDEEnv.history_dt`), H long enough for the longest delay the scenario (or the family)
    can have, zeros before t = 0. :meth:`DelayPIDEEnv.delay_state` turns it into what a backend takes.
    Dimensionless state units.
action : Box(-U_max, U_max, (1,), float64)
    U, the boundary value ``x(0, t)`` over ``(t_k, t_{k+1}]``; ``U_max = action_bound``
    (default 200, above the largest |U| of the exact law on the paper's families, ~50).
    Actions outside the box are clipped to it; a non-finite action raises ``ValueError``
    and is never applied.

Reward (per control period Δ)
-----------------------------
``r_k = -(||x(t_{k+1})||^2 + control_weight * U_k^2) * Δ`` with the L2 norm on [0, 1]
(:func:`pide.norms.l2_norm`), so the return approximates ``-∫ (||x||^2 + ρ U^2) dt``.

Episode end
-----------
terminated
    on divergence: ``x`` not finite or ``||x|| > divergence_bound`` (default 100; the
    paper's families start at ``||x0|| <= 8``). That last step's reward is
    ``-(B^2 (T - t_k) + ρ U_k^2 Δ)``: the state cost of sitting at the bound for the rest
    of the horizon, so that diverging early never pays more than staying below the bound.
truncated
    at ``t = T`` (after ``scenario.steps`` periods).

``reset(seed=...)`` draws ``(tau, x0)`` from the paper's families (:mod:`pide.families`;
``family="D1"``, ``"D2"`` or ``"both"``: D1 or D2 with probability 1/2 each, with that
domain's preset control period) or, with ``family=None``, restarts the fixed scenario
(preset name or TOML path). ``render_mode="rgb_array"`` returns the paper's Fig. 4 layout
of the episode so far: x(s, t) as a heat map, U(t) and log10 ||x(t)||, as an (H, W, 3) uint8
array (matplotlib's Agg backend, imported on the first render).
"""

from __future__ import annotations

import math
from enum import Enum
from pathlib import Path

import numpy as np

try:
    import gymnasium
    from gymnasium import spaces
    from gymnasium.envs.registration import register, registry
except ImportError as exc:  # pragma: no cover - depends on the installation
    raise ImportError("plant_sim.gym_env needs gymnasium: pip install 'pide[gym]'") from exc

from pide.delay_state import DelayStateKind, OutletHistory, history_length
from pide.families import random_scenario
from pide.norms import l2_norm
from pide.scenario import Scenario, load_scenario
from plant_sim import make_plant
from plant_sim.characteristics import CharacteristicsPlant
from plant_sim.upwind import UpwindPlant

ENV_ID = "pide/DelayPIDE-v0"

#: default |U| bound (action space)
ACTION_BOUND = 200.0
#: default ||x|| past which an episode is terminated as diverged
DIVERGENCE_BOUND = 100.0
#: default weight rho of U^2 in the cost
CONTROL_WEIGHT = 0.01
#: the longest delay of each family (D1: 3 + A2 cos(...), |A2| <= 1; D2: A3 e^{-G3 s}, A3 <= 0.8) [time units]
FAMILY_TAU_MAX = {"D1": 4.0, "D2": 0.8, "both": 4.0}


class Family(str, Enum):
    """Which of the paper's families ``reset`` draws (tau, x0) from."""

    D1 = "D1"
    D2 = "D2"
    BOTH = "both"


class DelayPIDEEnv(gymnasium.Env):
    """The delayed PIDE under boundary control U (see the module docstring for spaces and reward).

    Parameters
    ----------
    scenario : str or Path or Scenario
        Preset name or TOML path (or a Scenario) of the fixed scenario; with ``family`` set,
        only the source of the defaults of ``n``, ``T`` and ``scheme``.
    family : {"D1", "D2", "both"} or None
        Draw (tau, x0) from the paper's families at every reset; None: the fixed scenario.
    n, T, scheme : optional
        Overrides of the published grid cells, the horizon [time units] and the plant scheme.
    delay_state : {"grid", "history"} or None
        The delay state observed (default: the plant's own: history on the exact-transport plant).
    control_weight : float
        rho in the cost ``||x||^2 + rho U^2``.
    action_bound : float
        U_max: the action space is ``[-U_max, U_max]``.
    divergence_bound : float
        B: terminate when ``||x|| > B`` (or x is not finite).
    render_mode : {"rgb_array"} or None
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, scenario: str | Path | Scenario = "paper-d2", *, family: str | None = None,
                 n: int | None = None, T: float | None = None, scheme: str | None = None,
                 delay_state: str | None = None,
                 control_weight: float = CONTROL_WEIGHT, action_bound: float = ACTION_BOUND,
                 divergence_bound: float = DIVERGENCE_BOUND, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        for name, v in (("control_weight", control_weight), ("action_bound", action_bound),
                        ("divergence_bound", divergence_bound)):
            if not (math.isfinite(v) and v >= 0) or (name != "control_weight" and v == 0):
                raise ValueError(f"{name} must be a finite number {'>= 0' if name == 'control_weight' else '> 0'}, "
                                 f"got {v!r}")
        try:
            self.family = None if family is None else Family(family)
        except ValueError:
            raise ValueError(f"family must be one of {[f.value for f in Family]} or None, got {family!r}") from None
        if isinstance(scenario, Scenario):
            base = scenario.with_overrides(n=n, T=T, scheme=scheme, delay_state=delay_state)
        else:
            base = load_scenario(scenario, n=n, T=T, scheme=scheme, delay_state=delay_state)
        self.base = base
        self.delay_state_kind = base.delay_state_kind
        self.n = base.n
        self.T = base.T
        self.scheme = base.scheme
        self.control_weight = float(control_weight)
        self.action_bound = float(action_bound)
        self.divergence_bound = float(divergence_bound)
        self.render_mode = render_mode
        m = self.n + 1
        delay_space = {"u": spaces.Box(-np.inf, np.inf, (m, m), np.float64)}
        self.history_dt: float = 0       # [time units]; set for the history delay state
        self.history_len = 0
        if self.delay_state_kind is DelayStateKind.HISTORY:
            self.history_dt = base.plant_dt()
            tau_max = (base.problem.profile.tau_max if self.family is None else FAMILY_TAU_MAX[self.family.value])
            self.history_len = history_length(tau_max, self.history_dt)
            delay_space = {"history": spaces.Box(-np.inf, np.inf, (self.history_len,), np.float64)}
        self.observation_space = spaces.Dict({
            "tau": spaces.Box(0.0, np.inf, (m,), np.float64),
            "x": spaces.Box(-np.inf, np.inf, (m,), np.float64),
            **delay_space,
        })
        self.action_space = spaces.Box(-self.action_bound, self.action_bound, (1,), np.float64)
        self.scenario: Scenario | None = None
        self.plant: UpwindPlant | CharacteristicsPlant | None = None
        self.k = 0
        self._history: dict[str, list] = {}
        self._fixed_plant: UpwindPlant | CharacteristicsPlant | None = None

    # ------------------------------------------------------------------ episode
    def _draw_scenario(self) -> tuple[Scenario, dict]:
        if self.family is None:
            return self.base, {}
        if self.family is Family.BOTH:
            domain = "D1" if self.np_random.random() < 0.5 else "D2"
        else:
            domain = self.family.value
        sc, params = random_scenario(self.np_random, domain, T=self.T, n=self.n, scheme=self.scheme)
        if sc.delay_state_kind is not self.delay_state_kind:
            sc = sc.with_overrides(delay_state=self.delay_state_kind.value)
        return sc, params

    def _observation(self, obs) -> dict:
        if obs.history is None:
            return {"tau": obs.tau, "x": obs.x, "u": obs.u}
        y = obs.history.y
        if y.size < self.history_len:        # a shorter delay than the longest one of the family: older samples 0
            y = np.concatenate([np.zeros(self.history_len - y.size), y])
        return {"tau": obs.tau, "x": obs.x, "history": y}

    def delay_state(self, observation: dict, t: float):
        """The delay state of an observation as a backend takes it: the grid ``u``, or the outlet history at time
        ``t`` (``info["t"]`` of the same step)."""
        if "u" in observation:
            return observation["u"]
        return OutletHistory(np.asarray(observation["history"]), self.history_dt, t=t)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode at t = 0 (a new draw of (tau, x0) when ``family`` is set).

        Returns
        -------
        observation : dict
        info : dict
            ``t``, ``x_norm``, ``domain``, ``scenario`` (its ``to_dict()``) and ``params`` (the draw).
        """
        super().reset(seed=seed)
        if options:
            raise ValueError(f"DelayPIDE-v0 takes no reset options, got {sorted(options)}")
        sc, params = self._draw_scenario()
        if self.family is None:
            if self._fixed_plant is None:
                self._fixed_plant = make_plant(sc)
            self.plant = self._fixed_plant
            self.plant.reset()
        else:
            self.plant = make_plant(sc)
        self.scenario = sc
        self.k = 0
        obs = self.plant.observe()
        xn = l2_norm(obs.x)
        if self.render_mode is not None:
            self._history = {"t": [obs.t], "x": [obs.x.copy()], "U": [], "x_norm": [xn]}
        info = {"t": obs.t, "x_norm": xn, "domain": sc.domain, "scenario": sc.to_dict(), "params": params}
        return self._observation(obs), info

    def step(self, action):
        """Hold U = ``action[0]`` (clipped to the bound) for one control period.

        Returns
        -------
        observation, reward, terminated, truncated, info
            ``info``: ``t``, ``x_norm``, ``U`` (the value applied) and ``diverged``.

        Raises
        ------
        ValueError
            Wrong action shape or a non-finite action (never applied).
        RuntimeError
            ``step`` before ``reset`` or after the episode ended.
        """
        if self.plant is None or self.scenario is None:
            raise RuntimeError("call reset() before step()")
        if self.k >= self.scenario.steps:
            raise RuntimeError("the episode has ended (t = T); call reset()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (1,):
            raise ValueError(f"action must hold exactly one value U, got shape {np.shape(action)}")
        if not math.isfinite(a[0]):
            raise ValueError(f"action U must be finite, got {a[0]}; a non-finite U is never applied")
        U = min(max(float(a[0]), -self.action_bound), self.action_bound)
        sc = self.scenario
        dt = sc.control_period
        t_k = self.k * dt
        self.plant.step(U)
        self.k += 1
        obs = self.plant.observe()
        xn = l2_norm(obs.x)
        diverged = not math.isfinite(xn) or xn > self.divergence_bound
        if diverged:
            reward = -(self.divergence_bound ** 2 * (self.T - t_k) + self.control_weight * U * U * dt)
        else:
            reward = -(xn * xn + self.control_weight * U * U) * dt
        truncated = not diverged and self.k >= sc.steps
        if self.render_mode is not None:
            self._history["t"].append(obs.t)
            self._history["x"].append(obs.x.copy())
            self._history["U"].append(U)
            self._history["x_norm"].append(xn)
        info = {"t": obs.t, "x_norm": xn, "U": U, "diverged": diverged}
        if diverged:
            self.k = sc.steps  # no step after the end
        return self._observation(obs), float(reward), diverged, truncated, info

    # ------------------------------------------------------------------ rendering
    def render(self):
        """The Fig. 4-style frame of the episode so far, shape (H, W, 3) uint8 (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without render_mode; pass render_mode='rgb_array'")
            return None
        if self.scenario is None:
            raise RuntimeError("call reset() before render()")
        return render_frame(np.asarray(self._history["t"]), np.asarray(self._history["x"]),
                            np.asarray(self._history["U"]), np.asarray(self._history["x_norm"]),
                            title=f"{self.scenario.name} [{self.scenario.domain}], t = {self._history['t'][-1]:.3f}")


def render_frame(t: np.ndarray, x: np.ndarray, U: np.ndarray, x_norm: np.ndarray, *, title: str = "",
                 size_px: tuple[int, int] = (640, 480)) -> np.ndarray:
    """Draw x(s, t), U(t) and log10 ||x(t)|| into an RGB array.

    Parameters
    ----------
    t : ndarray, shape (K+1,)
        Sample times [time units].
    x : ndarray, shape (K+1, n+1)
        x on the published grid at those times.
    U : ndarray, shape (K,)
        Controls applied over ``(t_k, t_{k+1}]``.
    x_norm : ndarray, shape (K+1,)
        L2 norm of x.
    size_px : (int, int)
        Width and height [pixels].

    Returns
    -------
    ndarray, shape (H, W, 3), uint8
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = size_px
    dpi = 80
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax_x, ax_u, ax_n = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1, 1]})
    finite = np.where(np.isfinite(x), x, np.nan)
    t_end = t[-1] if t[-1] > t[0] else t[0] + 1e-9
    lim = np.nanmax(np.abs(finite)) if np.isfinite(finite).any() else 1.0
    ax_x.imshow(finite.T, origin="lower", aspect="auto", cmap="RdBu_r", vmin=-lim, vmax=lim,
                extent=(t[0], t_end, 0.0, 1.0), interpolation="nearest")
    ax_x.set_ylabel("s")
    ax_x.set_title(title or "x(s, t)", fontsize=9)
    if U.size:
        ax_u.step(t[:-1], U, where="post", lw=1.0)
    ax_u.set_ylabel("U(t)")
    with np.errstate(divide="ignore", invalid="ignore"):
        ax_n.plot(t, np.log10(x_norm), lw=1.0)
    ax_n.set_ylabel("log10 ||x||")
    ax_n.set_xlabel("t")
    ax_n.set_xlim(t[0], t_end)
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="plant_sim.gym_env:DelayPIDEEnv")
