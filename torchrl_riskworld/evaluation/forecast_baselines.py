"""Kinematic forecasters of ego-relative tracks: the baselines a world model's rollout is measured against.

Each gives future positions at k = 1..H from what the model sees at t (the detected state, the observed
history) or from the ego's logged future (one baseline, named so): constant velocity, a constant-velocity or
constant-acceleration Kalman filter over the history, zero motion, the train split's mean target. Their
parameters and how they are chosen: ``docs/metrics.md``, "Forecasting".

Examples:
    >>> import torch
    >>> xy = torch.tensor([[0.0, 0.0], [1.0, 0.5], [2.0, 1.0]])  # an exactly constant-velocity track
    >>> track = kalman_track(xy, torch.ones(3, dtype=torch.bool), horizon=2, dt=0.5, settings=CV_KALMAN)
    >>> [[round(v, 3) for v in p] for p in track.tolist()]
    [[3.0, 1.5], [4.0, 2.0]]
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from torchrl_riskworld.data.perception import DEFAULT_CAMERA
from torchrl_riskworld.geometry import constant_velocity_track, relative_kinematic_track

__all__ = [
    "CA_KALMAN",
    "CA_KALMAN_GRID",
    "CV_KALMAN",
    "CV_KALMAN_GRID",
    "KalmanSettings",
    "constant_velocity",
    "constant_velocity_given_ego_future",
    "kalman_track",
    "kalman_tracks",
    "mean_track",
    "zero_motion",
]


@dataclass(frozen=True)
class KalmanSettings:
    """A kinematic Kalman filter of one order, the same for both axes of a track.

    The state per axis is position, velocity (``order=2``, constant velocity) and acceleration
    (``order=3``, constant acceleration); the highest derivative is driven by continuous white noise of
    spectral density ``process_noise`` ([m²/s³] for velocity, [m²/s⁵] for acceleration). Positions are
    the only measurements, with a standard deviation of ``a + b · distance`` [m] per axis,
    ``measurement_noise = (a, b)`` (the camera's detection noise, ``data.perception.CameraConfig``).
    The filter starts at a track's first observed frame: the position measured, the higher derivatives
    zero with standard deviations ``initial_std`` (velocity [m/s], then acceleration [m/s²]).
    """

    order: int = 2
    process_noise: float = 1.0
    initial_std: tuple[float, ...] = (20.0,)
    measurement_noise: tuple[float, float] = DEFAULT_CAMERA.position_noise

    def __post_init__(self):
        if self.order not in (2, 3):
            raise ValueError(
                f"order must be 2 (constant velocity) or 3 (constant acceleration), got {self.order}"
            )
        if len(self.initial_std) != self.order - 1:
            raise ValueError(
                f"initial_std needs {self.order - 1} values for order {self.order}, got {self.initial_std}"
            )
        if self.process_noise < 0 or min(self.initial_std) <= 0:
            raise ValueError(f"process_noise must be >= 0 and initial_std > 0, got {self}")

    def to_dict(self) -> dict:
        """Plain values, for JSON."""
        return {name: list(v) if isinstance(v, tuple) else v for name, v in asdict(self).items()}


#: The constant-velocity filter's defaults (the command chooses ``process_noise`` on the train split).
CV_KALMAN = KalmanSettings(order=2, process_noise=1.0, initial_std=(20.0,))
#: The constant-acceleration filter's defaults (same: its two noises are chosen on the train split).
CA_KALMAN = KalmanSettings(order=3, process_noise=1.0, initial_std=(20.0, 1.0))
#: The settings searched on the train split: white-acceleration densities [m²/s³] for CV, white-jerk
#: densities [m²/s⁵] times initial acceleration stds [m/s²] for CA.
CV_KALMAN_GRID = tuple(KalmanSettings(2, q, (20.0,)) for q in (0.01, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0))
CA_KALMAN_GRID = tuple(
    KalmanSettings(3, q, (20.0, a)) for q in (0.01, 0.1, 1.0, 10.0, 100.0) for a in (0.25, 0.5, 1.0, 2.0, 4.0)
)


def _transition(order: int, dt: float) -> tuple[Tensor, Tensor]:
    # F and the process covariance of unit density for a chain of `order` integrators, driven by white
    # noise on the last derivative (the discretised continuous model: Q_ij = dt^p / (p (m-1-i)! (m-1-j)!),
    # p = 2m - 1 - i - j).
    m = order
    F = torch.zeros(m, m, dtype=torch.float64)
    Q = torch.zeros(m, m, dtype=torch.float64)
    for i in range(m):
        for j in range(m):
            if j >= i:
                F[i, j] = dt ** (j - i) / math.factorial(j - i)
            p = 2 * m - 1 - i - j
            Q[i, j] = dt**p / (p * math.factorial(m - 1 - i) * math.factorial(m - 1 - j))
    return F, Q


def kalman_track(
    history_xy: Tensor, history_mask: Tensor, *, horizon: int, dt: float, settings: KalmanSettings
) -> Tensor:
    """A kinematic Kalman filter over each observed history, extrapolated over the next H steps.

    Both axes share one covariance (the measurement noise is isotropic), so the filter runs one scalar
    update per axis. The filter starts at each track's first observed frame; unobserved frames are
    predictions only; the track is extrapolated from the last history frame (t) at its filtered velocity
    (and acceleration). Computed in float64.

    Args:
        history_xy: positions over the K frames up to t (ego frame at t) [m].
        history_mask: which frames were observed.
        horizon: H.
        dt: Δt between frames and steps [s].
        settings: the filter (:class:`KalmanSettings`).

    Shapes:
        history_xy: [*P, K, 2]; history_mask: [*P, K] bool. Returns [*P, H, 2] [m] in history_xy's dtype;
        NaN for a track with no observed frame.
    """
    return kalman_tracks(history_xy, history_mask, horizon=horizon, dt=dt, grid=[settings])[0]


def kalman_tracks(
    history_xy: Tensor, history_mask: Tensor, *, horizon: int, dt: float, grid: Sequence[KalmanSettings]
) -> Tensor:
    """:func:`kalman_track` for each settings of ``grid`` at once (one order and measurement noise).

    Shapes:
        history_xy: [*P, K, 2]; history_mask: [*P, K] bool. Returns [G, *P, H, 2] [m], G = len(grid).
    """
    *rows, K, two = history_xy.shape
    assert two == 2 and tuple(history_mask.shape) == (*rows, K), (history_xy.shape, history_mask.shape)
    if not grid or len({(g.order, g.measurement_noise) for g in grid}) != 1:
        raise ValueError("a Kalman grid needs settings of one order and one measurement noise")
    m, (a, b) = grid[0].order, grid[0].measurement_noise
    F, unit_q = _transition(m, dt)
    Q = (
        torch.tensor([g.process_noise for g in grid], dtype=torch.float64).view(-1, 1, 1, 1) * unit_q
    )  # [G,1,m,m]
    start_var = torch.tensor(
        [[s * s for s in g.initial_std] for g in grid], dtype=torch.float64
    )  # [G, m - 1]
    xy = history_xy.reshape(-1, K, 2).to(torch.float64)  # [R, K, 2]
    seen_all = history_mask.reshape(-1, K)  # [R, K]
    G, R = len(grid), xy.shape[0]
    mean = xy.new_zeros(G, R, 2, m)  # per axis: position, velocity(, acceleration)
    cov = xy.new_zeros(G, R, m, m)  # shared by both axes
    started = torch.zeros(R, dtype=torch.bool, device=xy.device)
    for j in range(K):
        z, seen = xy[:, j], seen_all[:, j]  # [R, 2], [R]
        r = (a + b * z.norm(dim=-1)).square()  # [R] measurement variance [m²]
        mean_p, cov_p = mean @ F.T, F @ cov @ F.T + Q  # [G, R, 2, m], [G, R, m, m]
        s = cov_p[..., 0, 0] + r  # [G, R] innovation variance
        gain = cov_p[..., :, 0] / s.unsqueeze(-1)  # [G, R, m]
        mean_u = mean_p + (z - mean_p[..., 0]).unsqueeze(-1) * gain.unsqueeze(-2)  # [G, R, 2, m]
        cov_u = cov_p - s[..., None, None] * gain.unsqueeze(-1) * gain.unsqueeze(-2)  # [G, R, m, m]
        mean_0 = torch.cat((z.unsqueeze(-1), xy.new_zeros(R, 2, m - 1)), dim=-1)  # [R, 2, m]
        start = torch.cat((r.expand(G, R).unsqueeze(-1), start_var.unsqueeze(1).expand(G, R, m - 1)), dim=-1)
        cov_0 = torch.diag_embed(start)  # [G, R, m, m]
        # a started track moves on (updated where observed), a fresh one starts, the others wait
        fresh, going, seen4 = (v.view(1, R, 1, 1) for v in (seen & ~started, started, seen))
        mean = torch.where(fresh, mean_0, torch.where(going, torch.where(seen4, mean_u, mean_p), mean))
        cov = torch.where(fresh, cov_0, torch.where(going, torch.where(seen4, cov_u, cov_p), cov))
        started = started | seen
    tau = torch.arange(1, horizon + 1, dtype=torch.float64, device=xy.device) * dt  # [H] [s]
    powers = torch.stack([tau**i / math.factorial(i) for i in range(m)], dim=-1)  # [H, m]
    track = torch.einsum("gram,hm->grha", mean, powers)  # [G, R, H, 2]
    track = track.masked_fill(~started.view(1, R, 1, 1), math.nan)
    return track.to(history_xy.dtype).reshape(G, *rows, horizon, 2)


def constant_velocity(xy: Tensor, velocity: Tensor, *, horizon: int, dt: float) -> Tensor:
    """x_t + k·Δt·v_t from the detected state (``geometry.constant_velocity_track``).

    Shapes:
        xy, velocity: [*P, 2] [m], [m/s]. Returns [*P, H, 2] [m].
    """
    assert xy.shape == velocity.shape and xy.shape[-1] == 2, (xy.shape, velocity.shape)
    return constant_velocity_track(xy, velocity, horizon, dt)


def constant_velocity_given_ego_future(
    xy: Tensor, velocity: Tensor, ego_speed: Tensor, ego_action: Tensor, *, dt: float
) -> Tensor:
    """The actor keeps its own velocity, the ego drives its logged future actions
    (``geometry.relative_kinematic_track``): the fair baseline of a model that reads those actions.

    Shapes:
        xy, velocity: [P, 2]; ego_speed: [P] [m/s]; ego_action: [P, H, 2]. Returns [P, H, 2] [m].
    """
    P, H, _ = ego_action.shape
    assert xy.shape == (P, 2) and velocity.shape == (P, 2) and ego_speed.shape == (P,), (
        xy.shape,
        velocity.shape,
        ego_speed.shape,
        ego_action.shape,
    )
    track = relative_kinematic_track(
        xy.unsqueeze(1), velocity.unsqueeze(1), ego_speed, dt, horizon=H, ego_action=ego_action
    )  # [P, 1, H, 2]: each row its own batch entry with one candidate
    return track[:, 0]


def zero_motion(xy: Tensor, *, horizon: int) -> Tensor:
    """The present position held: x_{t+k} = x_t.

    Shapes:
        xy: [*P, 2]. Returns [*P, H, 2] (an expanded view).
    """
    return xy.unsqueeze(-2).expand(*xy.shape[:-1], horizon, 2)


def mean_track(mean_xy: Tensor, rows: int) -> Tensor:
    """The same track for every row (the train split's mean target per step; it reads no input).

    Shapes:
        mean_xy: [H, 2]. Returns [rows, H, 2] (an expanded view).
    """
    assert mean_xy.dim() == 2 and mean_xy.shape[-1] == 2, mean_xy.shape
    return mean_xy.unsqueeze(0).expand(rows, *mean_xy.shape)
