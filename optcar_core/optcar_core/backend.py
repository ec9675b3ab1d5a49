"""One code path for numpy arrays and torch tensors.

The dynamics and geometry functions accept either kind of array and return the same kind. They
call ``xp = namespace(x)`` and then use the functions that numpy 2 and torch share by name
(``sin``, ``atan2``, ``clip``, ``stack``, ``where``...). ``like`` turns a constant (a float, a
numpy array or a tensor) into the array type, dtype and device of a reference array, so that
parameters broadcast against a batch without host round trips.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any, TypedDict, TypeGuard

import numpy as np
import torch

__all__ = ["Array", "FloatOrArray", "Generator", "DType", "TensorOptions", "namespace", "like", "is_torch",
           "as_floating", "clip"]

# A numpy array or a torch tensor, spelled as the dynamic type on purpose: the functions written
# once for both return the kind they were given, which the union ``np.ndarray | torch.Tensor``
# cannot say (every numpy-only or torch-only caller would need a cast); the name says what is meant.
Array = Any
# A coefficient or parameter that is a Python float (cheapest in both backends) or an array of
# either kind broadcasting against the batch.
FloatOrArray = float | Array
# The random source of process and odometry noise and of the drivers: numpy's or torch's.
Generator = np.random.Generator | torch.Generator
# A dtype of either kind: numpy's (a dtype or a scalar type such as ``np.float64``) or torch's.
DType = np.dtype | type[np.generic] | torch.dtype


class TensorOptions(TypedDict):
    """The ``device`` and ``dtype`` keywords of torch's factory functions, passed on as ``**options``."""

    device: torch.device
    dtype: torch.dtype


def is_torch(x: object) -> TypeGuard[torch.Tensor]:
    return isinstance(x, torch.Tensor)


def namespace(*arrays: object) -> ModuleType:
    """``torch`` if any argument is a tensor, else ``numpy``."""
    return torch if any(isinstance(a, torch.Tensor) for a in arrays) else np


def like(value: object, ref: Array) -> Array:
    """``value`` as an array of ``ref``'s kind, floating dtype and device."""
    if isinstance(ref, torch.Tensor):
        if isinstance(value, torch.Tensor):
            return value.to(dtype=ref.dtype, device=ref.device)
        return torch.as_tensor(np.asarray(value), dtype=ref.dtype, device=ref.device)
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    ref_dtype = ref.dtype if np.issubdtype(np.asarray(ref).dtype, np.floating) else np.float64
    return np.asarray(value, dtype=ref_dtype)


def as_floating(x: object) -> Array:
    """``x`` as a floating array: tensors and floating arrays pass through, the rest become float64."""
    if isinstance(x, torch.Tensor):
        return x if x.is_floating_point() else x.double()
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def clip(x: Array, lo: float | Array | None, hi: float | Array | None) -> Array:
    """``clip`` whose bounds may each be a float, an array or ``None`` (torch's own takes two numbers
    or two tensors, not one of each)."""
    if isinstance(x, torch.Tensor):
        x = x if lo is None else torch.clamp(x, min=lo)
        return x if hi is None else torch.clamp(x, max=hi)
    return np.clip(x, lo, hi)
