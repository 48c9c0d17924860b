"""One comparison protocol for the three controllers: the same search on the same criterion.

Each controller exposes a few scalar gains (IBVS its one lambda; the decoupled law its four loop
gains; VBT-MPC the four gains of Q, relative to its fixed R, and the weight of w_z's change). The
search draws candidates log-uniformly in the same range of gains, from the same seed, in the same
number, and scores each on the same tuning trials (seeds apart from the evaluation runs) with
`tuning_cost`; a second stage perturbs the best of the first. The defaults (all gains 1 relative
to each controller's nominal values) are always candidate 0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from shared.controllers.base import FEATURE_SCALES
from shared.controllers.vbt_mpc import VbtMpcConfig
from shared.sim.metrics import TrialMetrics
from shared.tactile_model import FEATURE_NAMES

# The paper's RMSE on the printed S (section V.C), the yardstick of the feature errors.
PAPER_RMSE = {"r": 0.48e-3, "beta": 0.046, "alpha": 0.030, "delta": 0.20e-3}
GAIN_RANGE = (0.1, 1000.0)  # multipliers of each controller's nominal gains, log-uniform
# The tuning trials: (scenario, trial numbers); seeds are TUNING_SEED, apart from evaluation seeds.
TUNING_TRIALS = (("straight-edge", (1,)), ("s-shape", (1, 2)), ("corner", (1,)))
TUNING_SEED = 1000
SETTLING_CAP_S = 2.0  # beyond this (or never), settling says little: the RMSE terms speak then
REFINE_FRACTION = 0.5  # the second stage's share of the candidates
REFINE_SPREAD = 0.35  # log-normal spread of the second stage's perturbations around the best


def tuning_cost(metrics: TrialMetrics, vmax: float, max_duration_s: float) -> float:
    """Lower is better. Losing the contour dominates; then feature errors, settling and speed.

    Terms: 10 per unit of contour not covered, 10 for a lost contact, the mean over features of
    RMSE / the paper's RMSE, the settling time in seconds (capped at SETTLING_CAP_S, also when it
    never settled), and the shortfall of the settled forward speed from v_max.
    """
    cost = 10.0 * (1.0 - metrics.completion) + (10.0 if metrics.contact_lost else 0.0)
    rmse = [metrics.rmse[name] / PAPER_RMSE[name] for name in FEATURE_NAMES]
    cost += float(np.mean(rmse)) if np.all(np.isfinite(rmse)) else 10.0
    settle = metrics.settling_time_s if metrics.settling_time_s is not None else max_duration_s
    cost += min(settle, SETTLING_CAP_S)
    speed = metrics.mean_forward_speed if metrics.mean_forward_speed is not None else 0.0
    cost += max(0.0, 1.0 - speed / vmax) if vmax > 0 else 0.0
    return cost


@dataclass(frozen=True)
class TuningSpace:
    """A controller's tunable gains and how they become config overrides."""

    controller: str
    names: tuple[str, ...]
    to_overrides: Callable[[np.ndarray], dict]


def _mpc_overrides(gains: np.ndarray) -> dict:
    """Q's four gains (relative to 1 / scale^2), then the weight of w_z's change (nominal 400)."""
    q = tuple(float(g) / s**2 for g, s in zip(gains[:4], FEATURE_SCALES, strict=True))
    nominal = VbtMpcConfig().R_delta
    r_delta = (*nominal[:5], nominal[5] * float(gains[4]))
    return {"Q": q, "Q_terminal": tuple(10.0 * v for v in q), "R_delta": r_delta}


def _decoupled_overrides(gains: np.ndarray) -> dict:
    nominal = 2.0  # the decoupled law's default loop gain [1/s]
    return {f"k_{name}": nominal * float(g) for name, g in zip(FEATURE_NAMES, gains, strict=True)}


def _ibvs_overrides(gains: np.ndarray) -> dict:
    return {"gain": 2.0 * float(gains[0])}


TUNING_SPACES = {
    "vbt-mpc": TuningSpace("vbt-mpc", (*(f"q_{n}" for n in FEATURE_NAMES), "rd_wz"), _mpc_overrides),
    "decoupled": TuningSpace("decoupled", tuple(f"k_{n}" for n in FEATURE_NAMES), _decoupled_overrides),
    "ibvs": TuningSpace("ibvs", ("gain",), _ibvs_overrides),
}


def candidates(space: TuningSpace, n: int, seed: int) -> np.ndarray:
    """n candidate gain vectors (n x dims): the nominal one first, then log-uniform draws."""
    if n < 1:
        raise ValueError(f"need at least one candidate, got {n}")
    rng = np.random.default_rng(seed)
    lo, hi = np.log(GAIN_RANGE[0]), np.log(GAIN_RANGE[1])
    draws = np.exp(rng.uniform(lo, hi, size=(n - 1, len(space.names))))
    return np.vstack([np.ones((1, len(space.names))), draws])


def refinements(best: np.ndarray, n: int, seed: int) -> np.ndarray:
    """The second stage: n log-normal perturbations of the best gains, kept in GAIN_RANGE."""
    rng = np.random.default_rng([seed, 1])
    steps = np.exp(rng.normal(0.0, REFINE_SPREAD, size=(n, len(best))))
    return np.clip(best * steps, *GAIN_RANGE)
