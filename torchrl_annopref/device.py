"""Devices: checking a ``device`` argument and moving data to where a module computes.

Every component that mixes stored data with the reward ensemble moves the data with
:func:`to_device`, to the device :func:`module_device` reports, so a CPU store and a GPU model
work together and nothing is copied when both are on one device (docs/device.md).
"""

from __future__ import annotations

from typing import TypeVar

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data.utils import DEVICE_TYPING

__all__ = ["DEVICE_TYPING", "checked_device", "module_device", "to_device"]

T = TypeVar("T", torch.Tensor, TensorDictBase)


def checked_device(device: DEVICE_TYPING | None, name: str = "device") -> torch.device | None:
    """``device`` as a :class:`torch.device` with its index (``"cuda"`` -> ``cuda:0``), ``None`` kept.

    Raises a :class:`TypeError` or :class:`ValueError` naming the argument ``name`` for
    anything but a device this machine has.

    Examples:
        >>> checked_device("cpu")
        device(type='cpu')
        >>> checked_device(None) is None
        True
        >>> checked_device(1.5, "storage_device")
        Traceback (most recent call last):
        ...
        TypeError: storage_device must be a torch.device, a str or an int (or None), got 1.5.
    """
    if device is None:
        return None
    if isinstance(device, bool) or not isinstance(device, (torch.device, str, int)):
        raise TypeError(f"{name} must be a torch.device, a str or an int (or None), got {device!r}.")
    try:
        # An empty tensor resolves the index and fails here, not at the first batch, for a device this build lacks.
        return torch.empty(0, device=device).device
    except (RuntimeError, AssertionError) as e:
        raise ValueError(f"{name}={device!r} is not a device this machine can use: {e}") from None


def module_device(module: nn.Module) -> torch.device:
    """Where ``module`` computes: the device of its first parameter (else buffer); CPU if it has neither.

    Examples:
        >>> module_device(torch.nn.Linear(2, 1))
        device(type='cpu')
        >>> module_device(torch.nn.ReLU())  # no parameters or buffers
        device(type='cpu')
    """
    for tensor in module.parameters():
        return tensor.device
    for buffer in module.buffers():
        return buffer.device
    return torch.device("cpu")


def to_device(data: T, device: torch.device) -> T:
    """``data`` (a tensor or a TensorDict) on ``device``; ``data`` itself when it is there already.

    Leaves already on ``device`` are never copied.

    Examples:
        >>> x = torch.zeros(3)
        >>> to_device(x, torch.device("cpu")) is x
        True
        >>> to_device(x, torch.device("meta")).device
        device(type='meta')
    """
    if data.device == device:
        return data
    return data.to(device)
