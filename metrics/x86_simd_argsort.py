"""The index order of numpy 1.26's ``np.argsort`` for float64 on AVX-512 CPUs, in pure Python.

numpy 1.26.x hands the default (``quicksort``) argsort of 64-bit floats to x86-simd-sort's
``avx512_argsort<double>`` (the copy vendored as a submodule of numpy v1.26.4,
``npysort/x86-simd-sort/src/avx512-64bit-argsort.hpp``) whenever the CPU has numpy's
``AVX512_SKX`` feature group. That sort is not stable: the order it leaves equal keys in follows
from the exact sequence of vector operations. :func:`numpy126_avx512_argsort` replays that
sequence on the index array, so it returns the same indices for any float64 input.

The algorithm replayed
----------------------
* Input with a NaN (``has_nan``): ``std::sort`` of the indices with NaN ordered last.
* Otherwise quicksort on the index array, recursion budget ``2 (int) log2 N``; once it is spent,
  ``std::sort`` of the indices by ``<`` finishes the range. The ``std::sort`` is libstdc++'s
  (GCC builds numpy's Linux wheels): introsort with median of three, partitions of more than 16
  elements, heapsort at depth ``2 floor(log2 n)``, a final insertion sort. A numpy built against
  another C++ library (libc++ on macOS) orders ties otherwise where ``std::sort`` runs.
* Ranges of at most 64: bitonic sorting networks on one, two, four or eight registers of eight
  lanes (as many as the range needs), lanes past the end padded with key +inf and index 0.
* Larger ranges: the pivot is the 5th smallest of 8 keys sampled at ``left + k (right - left) // 8``
  (``k = 1..8``, ``right`` inclusive); the range is partitioned by vector compress-stores (keys
  ``>= pivot`` to the right), 32 lanes at a time above 256 elements and 8 at a time below, after a
  scalar pass that makes the remaining length a multiple of that; the part below the pivot is sorted
  unless the pivot is the range's smallest key, the part from the pivot on unless it is the largest.

Every compare-exchange of the networks swaps two lanes only when their keys are strictly out of
order (equal keys keep their indices, as the intrinsics' ``min``/``max`` + ``eq`` blend does), and
that is all the networks do with keys that hold no NaN, so they are replayed as lists of position
pairs. Signed zeros compare equal everywhere the algorithm compares, so they order as numpy orders them.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np

#: Lanes of one zmm register of 64-bit values.
_LANES = 8
#: Ranges of at most this many elements are sorted by the bitonic networks.
_NETWORK_MAX = 64
#: Vector registers the unrolled partition loads per step.
_UNROLL = 4
#: Ranges longer than this are partitioned ``_UNROLL`` registers a step, shorter ones one.
_UNROLLED_ABOVE = 8 * _UNROLL * _LANES
#: libstdc++'s ``_S_threshold``: introsort leaves partitions this short to the final insertion sort.
_STD_SORT_THRESHOLD = 16

#: One register's sorting network (``sort_zmm_64bit``), a step per ``cmp_merge``: lane ``l``
#: meets lane ``l ^ distance`` (what its shuffle and ``permutexvar`` index vectors amount to, those
#: being given to ``_mm512_set_epi64`` highest lane first) and keeps the larger key where the
#: mask has bit ``l`` set, the smaller elsewhere.
_SORT_REGISTER_STEPS = ((1, 0xAA), (3, 0xCC), (1, 0xAA), (7, 0xF0), (2, 0xCC), (1, 0xAA))
#: Half cleaners of one bitonic register, in the same encoding.
_MERGE_REGISTER_STEPS = ((4, 0xF0), (2, 0xCC), (1, 0xAA))


def _register_steps(register: int, steps: tuple[tuple[int, int], ...]) -> list[tuple[int, int]]:
    """Compare-exchanges (smaller-key position, larger-key position) of in-register steps."""
    base = register * _LANES
    return [
        (base + lane, base + (lane ^ distance))
        for distance, larger in steps
        for lane in range(_LANES)
        if not larger >> lane & 1
    ]


def _lanewise(low: int, high: int) -> list[tuple[int, int]]:
    """Lane ``l`` of register ``low`` against lane ``l`` of register ``high`` (``COEX``)."""
    return [(low * _LANES + lane, high * _LANES + lane) for lane in range(_LANES)]


def _mirrored(low: int, high: int) -> list[tuple[int, int]]:
    """Lane ``l`` of ``low`` against lane ``7 - l`` of ``high``: the min/max of one register with
    the other reversed, whose larger half is reversed back."""
    return [(low * _LANES + lane, high * _LANES + _LANES - 1 - lane) for lane in range(_LANES)]


@cache
def _network(registers: int) -> tuple[tuple[int, int], ...]:
    """The compare-exchanges of ``argsort_{8,16,32,64}_64bit`` for 1, 2, 4 or 8 registers, in order.

    Each register is sorted; then pairs are merged (``bitonic_merge_two_zmm_64bit``), then
    quadruples (``..._four_...``), then all eight (``..._eight_...``); every merge ends in the
    half cleaners of each register it covers.
    """
    pairs = [p for r in range(registers) for p in _register_steps(r, _SORT_REGISTER_STEPS)]
    for width in (2, 4, 8):
        if width > registers:
            break
        for first in range(0, registers, width):
            group = range(first, first + width)
            pairs += [p for i in range(width // 2) for p in _mirrored(group[i], group[-1 - i])]
            stride = width // 4
            while stride:  # register-level half cleaners: (0, 2), (1, 3) ... then (0, 1), (2, 3) ...
                pairs += [p for r in group if (r - first) % (2 * stride) < stride for p in _lanewise(r, r + stride)]
                stride //= 2
            pairs += [p for r in group for p in _register_steps(r, _MERGE_REGISTER_STEPS)]
    return tuple(pairs)


def _network_sort(keys: list[float], arg: list[int], start: int, size: int) -> None:
    """``argsort_64_64bit`` of ``arg[start : start + size]`` (size 1 to 64), in place."""
    registers = 1
    while registers * _LANES < size:
        registers *= 2
    lanes = registers * _LANES
    index = arg[start : start + size] + [0] * (lanes - size)  # masked loads: index 0 ...
    key = [keys[i] for i in index[:size]] + [math.inf] * (lanes - size)  # ... gathered as +inf
    for low, high in _network(registers):
        if key[low] > key[high]:
            key[low], key[high] = key[high], key[low]
            index[low], index[high] = index[high], index[low]
    arg[start : start + size] = index[:size]  # masked store: padding lanes never written back


def _pivot(keys: list[float], arg: list[int], left: int, right: int) -> float:
    """``get_pivot_64bit``: the 5th smallest of 8 evenly spaced keys of ``arg[left : right + 1]``."""
    step = (right - left) // _LANES
    return sorted(keys[arg[left + k * step]] for k in range(1, _LANES + 1))[4]


def _partition_register(
    keys: list[float], arg: list[int], lanes: list[int], pivot: float, left: int, right: int
) -> int:
    """``partition_vec``: compress-store one register's indices, keys below ``pivot`` from
    ``left`` on and the others ending at ``right``, each in lane order; return how many went right."""
    below = [i for i in lanes if keys[i] < pivot]
    above = [i for i in lanes if not keys[i] < pivot]
    arg[left : left + len(below)] = below
    arg[right - len(above) : right] = above
    return len(above)


def _partition(keys: list[float], arg: list[int], left: int, right: int, pivot: float, unroll: int) -> int:
    """``partition_avx512`` (``unroll`` 1) or ``partition_avx512_unrolled`` of ``arg[left:right]``.

    Returns the first position of the part whose keys are ``>= pivot``.
    """
    block = unroll * _LANES
    for _ in range((right - left) % block):  # scalar pass down to a whole number of blocks
        if keys[arg[left]] < pivot:
            left += 1
        else:
            right -= 1
            arg[left], arg[right] = arg[right], arg[left]
    if left == right:
        return left
    if unroll == 1 and right - left == _LANES:
        return left + _LANES - _partition_register(keys, arg, arg[left:right], pivot, left, right)
    # The first and last blocks stay in registers, which frees the room that the stores fill.
    first = [arg[left + _LANES * i : left + _LANES * (i + 1)] for i in range(unroll)]
    last = [arg[right - _LANES * (unroll - i) : right - _LANES * (unroll - i - 1)] for i in range(unroll)]
    l_store, r_store = left, right - _LANES
    left, right = left + block, right - block
    while right != left:
        if (r_store + _LANES) - right < left - l_store:  # load from the side with less room left
            right -= block
            start = right
        else:
            start = left
            left += block
        loaded = [arg[start + _LANES * i : start + _LANES * (i + 1)] for i in range(unroll)]
        for lanes in loaded:
            above = _partition_register(keys, arg, lanes, pivot, l_store, r_store + _LANES)
            l_store += _LANES - above
            r_store -= above
    for lanes in first + last:
        above = _partition_register(keys, arg, lanes, pivot, l_store, r_store + _LANES)
        l_store += _LANES - above
        r_store -= above
    return l_store


def _quicksort(keys: list[float], arg: list[int], left: int, right: int, budget: int) -> None:
    """``argsort_64bit_`` of ``arg[left : right + 1]`` (``right`` inclusive, as upstream)."""
    if budget <= 0:
        _std_sort(keys, arg, left, right + 1)
        return
    if right + 1 - left <= _NETWORK_MAX:
        _network_sort(keys, arg, left, right + 1 - left)
        return
    pivot = _pivot(keys, arg, left, right)
    span = [keys[i] for i in arg[left : right + 1]]
    smallest, biggest = min(span), max(span)  # what the partition's min/max registers end with
    unroll = _UNROLL if right + 1 - left > _UNROLLED_ABOVE else 1
    split = _partition(keys, arg, left, right + 1, pivot, unroll)
    if pivot != smallest:
        _quicksort(keys, arg, left, split - 1, budget - 1)
    if pivot != biggest:
        _quicksort(keys, arg, split, right, budget - 1)


def _std_sort(keys: list[float], arg: list[int], first: int, last: int) -> None:
    """libstdc++'s ``std::sort`` of ``arg[first:last]`` by ``keys[i] < keys[j]``, in place."""
    if last - first > 1:
        _introsort_loop(keys, arg, first, last, 2 * ((last - first).bit_length() - 1))
        _final_insertion_sort(keys, arg, first, last)


def _introsort_loop(keys: list[float], arg: list[int], first: int, last: int, depth: int) -> None:
    """libstdc++'s ``__introsort_loop``: recurse on the right part, loop on the left one."""
    while last - first > _STD_SORT_THRESHOLD:
        if depth == 0:
            _heap_sort(keys, arg, first, last)
            return
        depth -= 1
        # median of (first + 1, middle, last - 1) moved to first, then an unguarded partition
        a, b, c = first + 1, first + (last - first) // 2, last - 1
        ka, kb, kc = keys[arg[a]], keys[arg[b]], keys[arg[c]]
        if ka < kb:
            median = b if kb < kc else (c if ka < kc else a)
        else:
            median = a if ka < kc else (c if kb < kc else b)
        arg[first], arg[median] = arg[median], arg[first]
        pivot = keys[arg[first]]
        lo, hi = first + 1, last
        while True:
            while keys[arg[lo]] < pivot:
                lo += 1
            hi -= 1
            while pivot < keys[arg[hi]]:
                hi -= 1
            if lo >= hi:
                break
            arg[lo], arg[hi] = arg[hi], arg[lo]
            lo += 1
        _introsort_loop(keys, arg, lo, last, depth)
        last = lo


def _final_insertion_sort(keys: list[float], arg: list[int], first: int, last: int) -> None:
    """libstdc++'s ``__final_insertion_sort``: guarded insertion over the first 16, unguarded after."""
    for i in range(first + 1, last):
        moving = arg[i]
        key = keys[moving]
        if i < first + _STD_SORT_THRESHOLD and key < keys[arg[first]]:
            arg[first + 1 : i + 1] = arg[first:i]  # guarded: a new minimum of the first 16 goes first
            arg[first] = moving
            continue
        j = i  # unguarded: past the first 16 a smaller key always lies further left
        while key < keys[arg[j - 1]]:
            arg[j] = arg[j - 1]
            j -= 1
        arg[j] = moving


def _heap_sort(keys: list[float], arg: list[int], first: int, last: int) -> None:
    """libstdc++'s ``__partial_sort(first, last, last)``: ``__make_heap`` then ``__sort_heap``."""
    n = last - first
    for parent in range((n - 2) // 2, -1, -1):
        _adjust_heap(keys, arg, first, parent, n, arg[first + parent])
    while n > 1:
        n -= 1
        moving = arg[first + n]
        arg[first + n] = arg[first]
        _adjust_heap(keys, arg, first, 0, n, moving)


def _adjust_heap(keys: list[float], arg: list[int], first: int, hole: int, n: int, moving: int) -> None:
    """libstdc++'s ``__adjust_heap``: sift the hole to a leaf along larger children, then push ``moving`` up."""
    top, child = hole, hole
    while child < (n - 1) // 2:
        child = 2 * (child + 1)
        if keys[arg[first + child]] < keys[arg[first + child - 1]]:
            child -= 1
        arg[first + hole] = arg[first + child]
        hole = child
    if n % 2 == 0 and child == (n - 2) // 2:
        child = 2 * (child + 1)
        arg[first + hole] = arg[first + child - 1]
        hole = child - 1
    parent = (hole - 1) // 2
    while hole > top and keys[arg[first + parent]] < keys[moving]:
        arg[first + hole] = arg[first + parent]
        hole = parent
        parent = (hole - 1) // 2
    arg[first + hole] = moving


def numpy126_avx512_argsort(keys: np.ndarray) -> np.ndarray:
    """The indices (N,) that numpy 1.26's ``np.argsort(keys)`` gives on a CPU with AVX512_SKX.

    Parameters
    ----------
    keys
        (N,) values, compared as float64.

    Returns
    -------
    np.ndarray
        (N,) int64 indices: ``keys[result]`` is sorted, equal keys in numpy 1.26's order there.

    Examples
    --------
    >>> numpy126_avx512_argsort(np.array([0.5, -1.0, 0.5, 0.25])).tolist()
    [1, 3, 0, 2]
    """
    values = np.asarray(keys, dtype=np.float64).ravel()
    n = len(values)
    arg = list(range(n))
    if n > 1:
        nan = np.isnan(values)
        if nan.any():
            # NaN sorts last; dense ranks keep every other comparison and make NaNs the largest.
            distinct = np.unique(values[~nan])
            ranks = np.where(nan, len(distinct), np.searchsorted(distinct, values))
            _std_sort(ranks.tolist(), arg, 0, n)
        else:
            _quicksort(values.tolist(), arg, 0, n - 1, 2 * int(math.log2(n)))
    return np.array(arg, dtype=np.int64)
