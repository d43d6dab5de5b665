"""Regressors and targets of the predictive filters (van Kooten et al. 2022, Sec. 3.2.2).

Conventions shared by :mod:`e2e.control.eof` and :mod:`e2e.control.rlmmse`:

* A POL time series ``w`` has shape ``(n_frames, m)``: **axis 0 is time** (frames), axis 1 the
  ``m`` controlled actuators; values in volts. It is converted to float64.
* The history vector of temporal order ``n`` (Eq. 3) is
  ``h(t) = [w(t), w(t-1), ..., w(t-(n-1))]``, the ``m`` actuators of the most recent frame first.
  A *history array* handed to ``predict`` is the latest ``n`` frames in time order, shape
  ``(n, m)``, most recent LAST; :func:`history_vector` turns it into ``h(t)``.
* The target of a prediction made at frame ``t`` is ``w(t + lag)`` with a float ``lag >= 0``
  (frames). A fractional lag interpolates linearly between frames ``t + floor(lag)`` and
  ``t + ceil(lag)``; a training pair therefore needs ``ceil(lag)`` frames after ``t``.
* Training pairs use every ``t`` with a full history and an available target:
  ``t = n-1, ..., n_frames-1-ceil(lag)``, i.e. ``l = n_frames - n + 1 - ceil(lag)`` pairs.
* Per-actuator (spatial order ``s``, odd) regressors: the ``s x s`` grid neighbourhood of the
  actuator, offsets ``(di, dj)`` in row-major order (the actuator itself in the centre), at the
  ``n`` frames of ``h(t)``: the regressor vector of actuator ``i`` has length ``n s^2``, ordered
  ``[neighbours at t, neighbours at t-1, ...]`` as in Eq. 3. **Edge scheme:** a neighbour that is
  not a controlled actuator is a *padded regressor*, identically zero. Its row and column of the
  covariance are then empty; the solvers hold its diagonal at a fixed positive value (EOF: 1;
  RLMMSE: the prior ``1/delta`` of ``C_hh^+``), so every per-actuator system keeps the same size,
  stays well posed, and the padded coefficient is exactly 0.
"""
from __future__ import annotations

import math

import numpy as np

PADDED = -1  # neighbour index of a padded (missing) regressor


# --------------------------------------------------------------------------- validation
def check_order(order) -> int:
    """Temporal order ``n`` (frames of history, Eq. 3): an integer >= 1."""
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise ValueError(f"The temporal order must be an integer >= 1, got {order!r}.")
    return int(order)


def check_number(value, name: str, low: float, high: float = math.inf, low_open: bool = False) -> float:
    """``value`` as a finite float in [low, high] ((low, high] if ``low_open``); else a ValueError
    of one sentence naming ``name``."""
    bound = f"in {'(' if low_open else '['}{low:g}, {high:g}]" if math.isfinite(high) \
        else f"{'>' if low_open else '>='} {low:g}"
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"The {name} must be a number {bound}, got {value!r}.") from None
    if not math.isfinite(number) or number < low or (low_open and number == low) or number > high:
        raise ValueError(f"The {name} must be a finite number {bound}, got {value!r}.")
    return number


def check_lag(lag) -> float:
    """Prediction horizon in frames: a finite float >= 0 (Keck uses 1 or 2, the true delay is 1.7)."""
    return check_number(lag, "prediction lag (frames)", 0.0)


def check_alpha(alpha) -> float:
    """Regulariser ``alpha`` of Eq. 4 (V^2): a finite float >= 0."""
    return check_number(alpha, "regulariser alpha", 0.0)


def check_spatial_order(spatial_order, allow_all: bool) -> int:
    """Spatial order ``s``: odd and >= 1 (an ``s x s`` neighbourhood), or 0 (all actuators) if allowed."""
    ok_type = isinstance(spatial_order, (int, np.integer)) and not isinstance(spatial_order, bool)
    if ok_type and spatial_order == 0 and allow_all:
        return 0
    if not ok_type or spatial_order < 1 or spatial_order % 2 == 0:
        allowed = "0 (all actuators) or an odd integer >= 1" if allow_all else "an odd integer >= 1"
        raise ValueError(f"The spatial order must be {allowed}, got {spatial_order!r}.")
    return int(spatial_order)


def check_actuator_ij(actuator_ij, n_actuators: int | None = None) -> np.ndarray:
    """Integer grid coordinates of the actuators, shape ``(m, 2)``, distinct rows."""
    ij = np.asarray(actuator_ij)
    if ij.ndim != 2 or ij.shape[1] != 2 or len(ij) == 0:
        raise ValueError(f"actuator_ij must have shape (m, 2), got {ij.shape}.")
    if not np.all(np.isfinite(ij)) or not np.array_equal(ij, np.round(ij)):
        raise ValueError("actuator_ij must hold integer grid coordinates.")
    ij = ij.astype(np.int64)
    if len(np.unique(ij, axis=0)) != len(ij):
        raise ValueError("actuator_ij must not list the same grid point twice.")
    if n_actuators is not None and len(ij) != n_actuators:
        raise ValueError(f"actuator_ij lists {len(ij)} actuators but the data have {n_actuators}.")
    return ij


# --------------------------------------------------------------------------- lags and series
def split_lag(lag: float) -> tuple[int, float]:
    """``(floor(lag), lag - floor(lag))``: the integer frames and the interpolation fraction."""
    k0 = int(math.floor(lag))
    return k0, lag - k0


def lag_frames(lag: float) -> int:
    """``ceil(lag)``: frames after ``t`` that a target ``w(t + lag)`` needs."""
    k0, frac = split_lag(lag)
    return k0 + (frac > 0)


def n_training_pairs(n_frames: int, order: int, lag: float) -> int:
    """Number ``l`` of (history, target) pairs in a series of ``n_frames``: ``n_frames - order + 1 - ceil(lag)``."""
    return n_frames - order + 1 - lag_frames(lag)


def check_series(w, order: int, lag: float) -> np.ndarray:
    """The POL series as a float64 ``(n_frames, m)`` array with at least one training pair."""
    w = np.asarray(w, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] == 0:
        raise ValueError(f"The POL series must have shape (n_frames, m), got {w.shape}.")
    if not np.all(np.isfinite(w)):
        raise ValueError("The POL series contains NaN or infinite values.")
    if n_training_pairs(len(w), order, lag) < 1:
        raise ValueError(
            f"The training series of {len(w)} frames is too short for order {order} and lag {lag:g}: "
            f"it needs at least {order + lag_frames(lag)} frames."
        )
    return w


def interpolate(w_floor: np.ndarray, w_ceil: np.ndarray, frac: float) -> np.ndarray:
    """Linear interpolation ``(1 - frac) w_floor + frac w_ceil`` (exactly ``w_floor`` for ``frac = 0``)."""
    if frac == 0:
        return w_floor
    return (1.0 - frac) * w_floor + frac * w_ceil


def targets(w: np.ndarray, lag: float) -> np.ndarray:
    """Targets aligned on the prediction time: ``out[t] = w(t + lag)``, NaN where beyond the series.

    Parameters
    ----------
    w : array, shape (n_frames, m)
        POL series (V), time on axis 0.
    lag : float
        Horizon (frames), interpolated linearly when fractional.

    Returns
    -------
    array, shape (n_frames, m)
    """
    w = np.asarray(w, dtype=np.float64)
    k0, frac = split_lag(lag)
    out = np.full_like(w, np.nan)
    n_valid = len(w) - lag_frames(lag)
    if n_valid > 0:
        out[:n_valid] = interpolate(w[k0:k0 + n_valid], w[k0 + 1:k0 + 1 + n_valid] if frac else None, frac)
    return out


def target_matrix(w: np.ndarray, order: int, lag: float) -> np.ndarray:
    """Targets of the ``l`` training pairs, rows ``w(t + lag)`` for ``t = order-1, ...``: ``P^T`` of Eq. 4, shape (l, m)."""
    t0 = order - 1
    l = n_training_pairs(len(w), order, lag)
    return targets(w, lag)[t0:t0 + l]


def history_vector(history: np.ndarray) -> np.ndarray:
    """Eq. 3: ``h(t)`` of shape ``(n m,)`` from the latest ``n`` frames ``(n, m)`` in time order (most recent last)."""
    history = np.asarray(history, dtype=np.float64)
    return history[::-1].reshape(-1)


def history_matrix(w: np.ndarray, order: int, lag: float) -> np.ndarray:
    """History vectors of the ``l`` training pairs as rows: ``D^T`` of Eq. 4, shape ``(l, order m)``.

    Row ``j`` is ``h(t)`` (Eq. 3) for ``t = order - 1 + j``. This is the direct (memory-hungry)
    construction, used as the reference for the fast path of :mod:`e2e.control.eof`.
    """
    t0 = order - 1
    l = n_training_pairs(len(w), order, lag)
    return np.concatenate([w[t0 - k:t0 - k + l] for k in range(order)], axis=1)


# --------------------------------------------------------------------------- neighbourhoods
def neighbourhoods(actuator_ij, spatial_order: int) -> np.ndarray:
    """Indices of the ``s x s`` grid neighbours of every actuator, shape ``(m, s^2)``.

    Offsets ``(di, dj)`` with ``|di|, |dj| <= s // 2`` in row-major order, so column ``s^2 // 2``
    is the actuator itself. A neighbour that is not a controlled actuator is :data:`PADDED` (-1).
    """
    ij = check_actuator_ij(actuator_ij)
    s = check_spatial_order(spatial_order, allow_all=False)
    half = s // 2
    lo = ij.min(axis=0) - half
    shape = ij.max(axis=0) + half - lo + 1
    lookup = np.full(shape, PADDED, dtype=np.int64)
    lookup[ij[:, 0] - lo[0], ij[:, 1] - lo[1]] = np.arange(len(ij))
    di, dj = np.meshgrid(np.arange(-half, half + 1), np.arange(-half, half + 1), indexing="ij")
    rows = ij[:, 0, None] - lo[0] + di.ravel()[None, :]
    cols = ij[:, 1, None] - lo[1] + dj.ravel()[None, :]
    return lookup[rows, cols]


def padded_index(neighbours: np.ndarray, n_actuators: int) -> np.ndarray:
    """Neighbour indices with :data:`PADDED` replaced by ``n_actuators``, the index of an appended zero column."""
    return np.where(neighbours == PADDED, n_actuators, neighbours)


def local_histories(history_rev: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """Per-actuator regressor vectors from frames in history order (most recent FIRST).

    Parameters
    ----------
    history_rev : array, shape (..., n, m)
        ``[w(t), w(t-1), ..., w(t-n+1)]`` (V).
    neighbours : int array, shape (m, s^2)
        From :func:`neighbourhoods`.

    Returns
    -------
    array, shape (..., m, n s^2)
        Regressors of each actuator ordered ``[neighbours at t, at t-1, ...]``; padded entries 0.
    """
    history_rev = np.asarray(history_rev, dtype=np.float64)
    *lead, n, m = history_rev.shape
    padded = np.concatenate([history_rev, np.zeros((*lead, n, 1))], axis=-1)
    local = padded[..., padded_index(neighbours, m)]  # (..., n, m, s^2)
    local = np.moveaxis(local, -3, -2)  # (..., m, n, s^2)
    return local.reshape(*lead, m, n * neighbours.shape[1])


def local_to_dense(filters: np.ndarray, neighbours: np.ndarray, order: int) -> np.ndarray:
    """Per-actuator filters ``(m, n s^2)`` as one dense filter ``(m, n m)`` acting on ``h(t)`` (Eq. 3)."""
    m, n_nb = neighbours.shape
    dense = np.zeros((m, order, m + 1))
    local = filters.reshape(m, order, n_nb)
    rows = np.arange(m)[:, None, None]
    lags = np.arange(order)[None, :, None]
    np.add.at(dense, (rows, lags, padded_index(neighbours, m)[:, None, :]), local)
    return dense[:, :, :m].reshape(m, order * m)
