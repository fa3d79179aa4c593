"""Which parts of a live frame's world rows can be trusted: the monitor's input rule.

A safety monitor must not turn an observation it cannot read into "no risk". :func:`screen_frame` decides,
for every env of a batch, whether the ego row can be trusted and, for every object slot, whether it holds an
observed object and whether that object's row and id can be trusted.
:class:`~torchrl_riskworld.rl.RiskMonitor` scores only trusted objects and reports every other observed one as
*unknown* (docs/rl.md, "What the monitor does with inputs it cannot trust").

A value is untrusted when it is not finite or lies outside the physical range of :data:`EGO_LIMITS` /
:data:`OBJECT_LIMITS` (wide: a road vehicle of any kind, world coordinates up to 10^7 m, the impulses of a
simulated crash). Ids must be an integer tensor; a slot is observed unless its id is -1, an id below -1 or
shared by two slots of one frame is untrusted, and a non-integer id tensor makes every slot whose value is not
-1 observed and untrusted. An untrusted ego row makes every observed object of its env untrusted: the
ego-relative geometry the model reads is built from it.

Examples:
    >>> import torch
    >>> ego = torch.tensor([[0.0, 0, 0, 20, 0, 0, 4.5, 2]])  # keys.WORLD_EGO_FIELDS, one env
    >>> objects = torch.tensor([[[30.0, 0, 0, 15, 0, 4.5, 2, 0], [float("nan"), 0, 0, 15, 0, 4.5, 2, 0]]])
    >>> screen = screen_frame(ego, objects, torch.tensor([[7, 8]]))
    >>> screen.observed.tolist(), screen.trusted.tolist(), screen.ids.tolist(), screen.faults.tolist()
    ([[True, True]], [[True, False]], [[7, -1]], [1])
    >>> screen.reasons
    [(0, 'env 0 slot 1 (id 8): non-finite or out-of-range x')]
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from torchrl_riskworld import keys

_SPEED = 150.0  # [m/s], 540 km/h
#: (low, high) of every ``keys.WORLD_EGO_FIELDS`` entry; a value outside (or NaN/inf) is untrusted.
EGO_LIMITS: dict[str, tuple[float, float]] = {
    "x": (-1e7, 1e7),  # [m]
    "y": (-1e7, 1e7),
    "heading": (-100.0, 100.0),  # [rad]; angles are not wrapped, but 1e30 rad is no heading
    "speed": (-_SPEED, _SPEED),  # [m/s]; reversing is negative
    "acceleration": (-200.0, 200.0),  # [m/s²]; a simulated crash reaches ~30
    "yaw_rate": (-50.0, 50.0),  # [rad/s]
    "length": (1e-3, 100.0),  # [m]
    "width": (1e-3, 20.0),
}
#: (low, high) of every ``keys.WORLD_OBJECT_FIELDS`` entry; ``category`` must also be an integer.
OBJECT_LIMITS: dict[str, tuple[float, float]] = {
    "x": (-1e7, 1e7),
    "y": (-1e7, 1e7),
    "heading": (-100.0, 100.0),
    "vx": (-_SPEED, _SPEED),
    "vy": (-_SPEED, _SPEED),
    "length": (1e-3, 100.0),
    "width": (1e-3, 20.0),
    "category": (0.0, float(len(keys.OBJECT_CATEGORIES) - 1)),
}
_CATEGORY = keys.WORLD_OBJECT_FIELDS.index("category")


def _bounds(
    limits: dict[str, tuple[float, float]], fields: tuple[str, ...], like: Tensor
) -> tuple[Tensor, Tensor]:
    low = torch.tensor([limits[name][0] for name in fields], dtype=like.dtype, device=like.device)
    high = torch.tensor([limits[name][1] for name in fields], dtype=like.dtype, device=like.device)
    return low, high


def _in_range(rows: Tensor, limits: dict[str, tuple[float, float]], fields: tuple[str, ...]) -> Tensor:
    """[..., F] -> [..., F] bool: finite and inside the limits (NaN compares False)."""
    low, high = _bounds(limits, fields, rows)
    return (rows >= low) & (rows <= high)


@dataclass
class FrameScreen:
    """What :func:`screen_frame` found in one frame of B envs with N object slots.

    Attributes:
        ego_trusted: [B] bool, the ego row is finite and in range.
        observed: [B, N] bool, the slot holds an object (its id is not -1).
        trusted: [B, N] bool, observed, and its row, its id and its env's ego row can be trusted.
        ids: [B, N] int64, the ids where trusted, -1 elsewhere: what a history may keep.
        faults: [B] int64, untrusted items: 1 for an untrusted ego row, plus each observed untrusted slot.
        reasons: ``(env, line)`` per fault, the line naming the env, slot, id and what is wrong.
    """

    ego_trusted: Tensor
    observed: Tensor
    trusted: Tensor
    ids: Tensor
    faults: Tensor
    reasons: list[tuple[int, str]]


def screen_frame(ego: Tensor, objects: Tensor, ids: Tensor) -> FrameScreen:
    """Screen one frame of world rows (``keys.WORLD_EGO`` [B, 8], ``keys.WORLD_OBJECTS`` [B, N, 8],
    ``keys.OBJECT_ID`` [B, N]); the shapes must already agree (a wrong shape is a wiring error, raised by
    the caller)."""
    B, N = ids.shape
    ego_fields = _in_range(ego.float(), EGO_LIMITS, keys.WORLD_EGO_FIELDS)  # [B, 8]
    object_fields = _in_range(objects.float(), OBJECT_LIMITS, keys.WORLD_OBJECT_FIELDS)  # [B, N, 8]
    category = objects[..., _CATEGORY].float()
    object_fields[..., _CATEGORY] &= category == category.round()
    ego_trusted = ego_fields.all(-1)
    integer_ids = not (ids.dtype.is_floating_point or ids.dtype.is_complex or ids.dtype == torch.bool)
    if not integer_ids:
        observed = ids != -1  # NaN != -1: a NaN id is observed, and untrusted
        well_typed = torch.zeros_like(observed)
        clean = torch.full((B, N), -1, dtype=torch.int64, device=ids.device)
    else:
        clean = ids.to(torch.int64)
        observed = clean != -1
        same = (clean.unsqueeze(-1) == clean.unsqueeze(-2)) & observed.unsqueeze(-1)  # [B, N, N]
        unique = same.sum(-1) == 1
        well_typed = (clean >= 0) & unique
    trusted = observed & well_typed & object_fields.all(-1) & ego_trusted.unsqueeze(-1)
    faults = (~ego_trusted).long() + (observed & ~trusted).sum(-1)
    reasons = []
    if bool(faults.any()):  # the one host sync of a clean frame; the messages only when something is wrong
        reasons = _reasons(
            ego_trusted, ego_fields, observed, trusted, well_typed, object_fields, ids, integer_ids
        )
    return FrameScreen(
        ego_trusted=ego_trusted,
        observed=observed,
        trusted=trusted,
        ids=torch.where(trusted, clean, torch.full_like(clean, -1)),
        faults=faults,
        reasons=reasons,
    )


def _reasons(
    ego_trusted, ego_fields, observed, trusted, well_typed, object_fields, ids, integer_ids
) -> list[tuple[int, str]]:
    lines = []
    for env in (~ego_trusted).nonzero().flatten().tolist():
        bad = [keys.WORLD_EGO_FIELDS[f] for f in (~ego_fields[env]).nonzero().flatten().tolist()]
        lines.append((env, f"env {env}: ego row non-finite or out-of-range {', '.join(bad)}"))
    for env, slot in (observed & ~trusted).nonzero().tolist():
        name = f"env {env} slot {slot} (id {ids[env, slot].item()})"
        if not bool(well_typed[env, slot]):
            what = "id is not a unique integer >= 0" if integer_ids else f"ids are {ids.dtype}, not integers"
            lines.append((env, f"{name}: {what}"))
        elif not bool(object_fields[env, slot].all()):
            fields = (~object_fields[env, slot]).nonzero().flatten().tolist()
            bad = ", ".join(keys.WORLD_OBJECT_FIELDS[f] for f in fields)
            lines.append((env, f"{name}: non-finite or out-of-range {bad}"))
        else:
            lines.append((env, f"{name}: its env's ego row is untrusted"))
    return lines
