"""Input validation for a RiskWorld model: shapes bound across keys, dtypes, N ≤ max, finiteness.

Floating inputs must have the dtype the model computes in (its parameters' dtype, float32 unless
converted with ``model.double()`` / ``.half()``): a float64 or float16 input is refused with the key
named, rather than cast silently (a float64 batch would be halved in precision without a word) or
failing deep inside a matmul. Cast the batch (``td.float()``) or the model (``model.double()``).
Under ``torch.autocast`` inputs stay float32, as the parameters do.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

#: A symbolic shape: ``"*B"`` (any leading dims, first entry only), a letter bound across keys, or an int.
ShapeSpec = Sequence[str | int]


class NonFiniteInputError(ValueError):
    """A model input holds NaN/inf where it counts (the message names the key)."""


class InputCheck(TensorDictModuleBase):
    """Raise a clear error when the inputs do not fit the schema; writes nothing.

    Letters are bound on first sight and must agree on every other key: a tensordict whose
    ``("objects", "history")`` has 9 candidates while ``("objects", "state")`` has 8 is refused
    with both keys named.

    Args:
        shapes: key -> symbolic shape, e.g. ``{("objects", "state"): ("*B", "N", 12)}``.
        bool_keys: keys that must hold booleans (masks).
        limits: letter -> largest value allowed, e.g. ``{"N": 64}``.
        finite_where: key -> list of mask keys; the key's entries must be finite where all the
            masks (each broadcast over the trailing dims) are True. An empty list: everywhere.
        check_finite: run the finiteness checks (one pass over the inputs).
        float_keys: keys that must be floating point of the module's dtype (that of the non-persistent
            buffer ``dtype_probe``, which ``.to()``, ``.double()`` and ``.half()`` convert with the model).
        enabled: run the checks at all (the attribute :attr:`enabled` may be switched later).

    Traced by ``torch.compile``, the key, shape, limit and dtype checks cost nothing in the graph (they
    read static metadata: evaluated once while tracing, then guarded) and the finiteness checks are
    skipped: they read the data, a host sync and a data-dependent branch that ``fullgraph=True``
    refuses. :meth:`RiskWorldModel.compile <torchrl_riskworld.modules.world_model.RiskWorldModel.compile>`
    therefore runs the whole check eagerly before its compiled graph.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> check = InputCheck(shapes={"a": ("*B", "N", 2), "b": ("*B", "N")})
        >>> check(TensorDict(a=torch.zeros(3, 4, 2), b=torch.zeros(3, 5), batch_size=[3]))
        Traceback (most recent call last):
        ...
        ValueError: 'b' has shape (3, 5) but N=4 from 'a' (expected ('*B', 'N'))
    """

    def __init__(
        self,
        *,
        shapes: Mapping[NestedKey, ShapeSpec],
        bool_keys: Sequence[NestedKey] = (),
        limits: Mapping[str, int] | None = None,
        finite_where: Mapping[NestedKey, Sequence[NestedKey]] | None = None,
        check_finite: bool = True,
        float_keys: Sequence[NestedKey] = (),
        enabled: bool = True,
    ):
        super().__init__()
        self.shapes = dict(shapes)
        self.bool_keys = tuple(bool_keys)
        self.limits = dict(limits or {})
        self.finite_where = {key: list(masks) for key, masks in (finite_where or {}).items()}
        self.check_finite = check_finite
        self.float_keys = tuple(float_keys)
        self.enabled = enabled
        self.register_buffer("dtype_probe", torch.zeros(0), persistent=False)  # not in the state dict
        self.in_keys = list(self.shapes)
        self.out_keys = []

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self.enabled:
            return tensordict
        missing = [key for key in self.in_keys if key not in tensordict.keys(include_nested=True)]
        if missing:
            raise KeyError(f"RiskWorld input is missing keys {missing}")
        bound: dict[str, tuple[int | tuple[int, ...], NestedKey]] = {}
        for key, spec in self.shapes.items():
            self._check_shape(key, tuple(tensordict.get(key).shape), tuple(spec), bound)
        for letter, limit in self.limits.items():
            if letter in bound and bound[letter][0] > limit:
                value, key = bound[letter]
                raise ValueError(f"{letter}={value} (from {key!r}) exceeds the configured maximum {limit}")
        for key in self.bool_keys:
            if tensordict.get(key).dtype != torch.bool:
                raise TypeError(f"{key!r} must be a bool mask, got {tensordict.get(key).dtype}")
        dtype = self.dtype_probe.dtype
        for key in self.float_keys:
            if tensordict.get(key).dtype != dtype:
                got = tensordict.get(key).dtype
                raise TypeError(
                    f"{key!r} is {got} but the model computes in {dtype}: cast the floating inputs to "
                    f"{dtype} (the masks stay bool), or the model (model.to({got}))"
                )
        if self.check_finite and not torch.compiler.is_compiling():
            for key, mask_keys in self.finite_where.items():
                self._check_finite(tensordict, key, mask_keys)
        return tensordict

    @staticmethod
    def _check_shape(key: NestedKey, shape: tuple[int, ...], spec: tuple, bound: dict) -> None:
        lead = spec[0] == "*B"
        tail = spec[1:] if lead else spec
        if len(shape) < len(tail) or (not lead and len(shape) != len(tail)):
            raise ValueError(f"{key!r} has shape {shape}, expected {spec}")
        values: list[tuple[str | int, int | tuple[int, ...]]] = []
        if lead:
            values.append(("*B", shape[: len(shape) - len(tail)]))
        values += list(zip(tail, shape[len(shape) - len(tail) :], strict=True))
        for symbol, size in values:
            if isinstance(symbol, int):
                if size != symbol:
                    raise ValueError(f"{key!r} has shape {shape}, expected {spec}")
            elif symbol in bound and bound[symbol][0] != size:
                first_value, first_key = bound[symbol]
                raise ValueError(
                    f"{key!r} has shape {shape} but {symbol}={first_value} from {first_key!r} (expected "
                    f"{spec})"
                )
            else:
                bound.setdefault(symbol, (size, key))

    @staticmethod
    def _check_finite(tensordict: TensorDictBase, key: NestedKey, mask_keys: list[NestedKey]) -> None:
        value = tensordict.get(key)
        if not value.is_floating_point():
            return
        bad = ~torch.isfinite(value)
        for mask_key in mask_keys:
            mask = tensordict.get(mask_key)
            bad = bad & mask.reshape(*mask.shape, *([1] * (value.ndim - mask.ndim)))
        if bad.any():
            where = f" at entries where {' and '.join(map(repr, mask_keys))} hold" if mask_keys else ""
            raise NonFiniteInputError(
                f"{key!r} holds {int(bad.sum())} NaN/inf values{where} "
                "(set RiskWorldConfig(check_finite=False) to skip this check)"
            )
