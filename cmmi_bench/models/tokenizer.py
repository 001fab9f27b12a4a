"""The numeric waypoint tokenizer: metres <-> the ids of evenly spaced number tokens.

WAM-Flow (and CMMI after it) extends the language model's vocabulary by one token per value
``low, low + resolution, ..., high`` (default -100 m to 100 m at 0.01 m: 20,001 tokens, the
strings ``f"{v:.2f}"``); a waypoint coordinate is the token of its nearest value. This module
only maps values to *local* ids ``0 .. num_tokens - 1``; the offset of the first number token
in a language model's vocabulary is the caller's business.

Exactness: the grid is held as integers. With ``resolution = num / den`` as a reduced fraction
(0.01 = 1/100), token ``i`` has the value ``(i + first_step) * num / den``, computed as one
correctly rounded float64 division of exact integers, so ``decode`` returns the float64 nearest
to the decimal value (``decode(i)`` equals ``float(f"{v:.2f}")`` of the WAM-Flow token string)
and ``encode(decode(i)) == i`` for every id, in float64 and in float32.
"""

from __future__ import annotations

from fractions import Fraction

import torch
from torch import Tensor


def _exact_fraction(value: float, what: str) -> Fraction:
    """The short decimal a float was written as (0.01 -> 1/100, not the binary 0.01000000000000000020...)."""
    fraction = Fraction(repr(float(value))).limit_denominator(10**9)
    if abs(float(fraction) - float(value)) > 1e-12 * max(1.0, abs(float(value))):
        raise ValueError(f"{what} = {value!r} is not a decimal with at most 9 digits after the point")
    return fraction


class WaypointTokenizer:
    """Evenly spaced number tokens from ``low`` to ``high`` (both included), metres.

    Parameters
    ----------
    low, high
        The first and last token values, metres; both multiples of ``resolution``.
    resolution
        The spacing of the tokens, metres (> 0).

    Examples
    --------
    >>> tok = WaypointTokenizer()
    >>> tok.num_tokens
    20001
    >>> ids = tok.encode(torch.tensor([3.884, -0.061, 250.0]))
    >>> ids.tolist(), tok.decode(ids).tolist()
    ([10388, 9994, 20000], [3.880000114440918, -0.05999999865889549, 100.0])
    >>> probs = torch.zeros(2, tok.num_tokens); probs[0, [10000, 10100]] = 0.5; probs[1, 0] = 1.0
    >>> tok.soft_decode(probs).tolist()
    [0.5, -100.0]
    """

    def __init__(self, low: float = -100.0, high: float = 100.0, resolution: float = 0.01) -> None:
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0, got {resolution!r}")
        step = _exact_fraction(resolution, "resolution")
        first = _exact_fraction(low, "low") / step
        last = _exact_fraction(high, "high") / step
        if first.denominator != 1 or last.denominator != 1:
            raise ValueError(f"low = {low!r} and high = {high!r} must be multiples of resolution = {resolution!r}")
        if last < first:
            raise ValueError(f"high = {high!r} must be >= low = {low!r}")
        self.low = float(low)
        self.high = float(high)
        self.resolution = float(resolution)
        self._num = step.numerator  # resolution = num / den exactly
        self._den = step.denominator
        self._first_step = int(first)  # low = first_step * resolution
        self.num_tokens: int = int(last) - int(first) + 1

    def __repr__(self) -> str:
        return f"WaypointTokenizer(low={self.low!r}, high={self.high!r}, resolution={self.resolution!r})"

    def values(self, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> Tensor:
        """(V,) the value of every token, metres, ascending."""
        return self.decode(torch.arange(self.num_tokens, device=device), dtype=dtype)

    def encode(self, x: Tensor) -> Tensor:
        """Values (any shape, metres) to the ids (long, same shape) of the nearest tokens.

        Values beyond ``[low, high]`` clamp to the end tokens; a value exactly half-way between
        two tokens goes to the even grid step (``torch.round``). NaN has no token: its id is
        unspecified.
        """
        steps = torch.round(x.to(torch.float64) * self._den / self._num)
        return (steps - self._first_step).clamp(0, self.num_tokens - 1).to(torch.long)

    def decode(self, ids: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
        """Ids (long, any shape) to token values (metres, ``dtype``, same shape).

        Ids outside ``[0, num_tokens)`` are an error of the caller and are not checked (no
        device synchronisation in the hot path).
        """
        steps = ids.to(torch.int64) + self._first_step
        return ((steps * self._num).to(torch.float64) / self._den).to(dtype)

    def soft_decode(self, probs: Tensor) -> Tensor:
        """(..., V) probabilities over the tokens to (...) expected values, metres.

        The expectation is differentiable in ``probs`` (WAM-Flow/CMMI's soft decode of the
        posterior); rows need not be normalised exactly, they are used as given.
        """
        if probs.shape[-1] != self.num_tokens:
            raise ValueError(
                f"probs must have {self.num_tokens} entries in the last dimension, got shape {tuple(probs.shape)}"
            )
        return probs @ self.values(probs.device, probs.dtype)
