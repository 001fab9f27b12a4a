"""The fuzz harness: seeded mutants, a per-case timeout, and the verdict on each outcome.

A *mutant* is a change to a component's input made in a temporary folder, with a *kind* that
says what a correct toolkit must do with it:

* ``NEUTRAL``: the change means nothing (keys reordered, trailing whitespace, records shuffled
  where order carries no meaning): the result must equal the unmutated result.
* ``INVALID``: the input is broken (truncated file, NaN pose, dangling token, unknown category,
  missing samples): the toolkit must raise :class:`~cmmi_bench.core.errors.InputError` naming the
  file, or (adapters) skip the bad scene and count it in the manifest; a result is accepted
  only when it equals the unmutated one (the broken record is never read: ``unread``).
* ``VALID``: the input is unusual but well formed (a 500-box sample): a result must come back
  and pass the component's check.
* ``ANY``: the change may or may not matter (a flipped byte, a deleted optional key): any
  clear error, counted skip, or result that passes the component's check (``cmmi-bench
  validate`` for a dataset, finite-or-null metrics for an evaluator).

Besides the weighted random draw, each component names *value-range* mutants (huge and negative
integers, NaN, extreme and out-of-order timestamps, absurd sizes: :func:`extreme_number`,
:func:`extreme_leaf`, :func:`out_of_order`) that run every time, :data:`VALUE_RANGE_ROUNDS` each.

Whatever the kind, another exception is a *crash* and running past the timeout a *hang*.
Mutants are drawn from ``random.Random(f"{component}:{index}")``, so a failure names its
mutant by index and reproduces alone. ``CMMI_FUZZ_PROFILE=long`` runs at least 200 mutants per
component; the default quick profile runs QUICK_MUTANTS (20) per component (the CI budget). With
``CMMI_FUZZ_REPORT=FILE`` every component's tally is written there as JSON.
"""

from __future__ import annotations

import copy
import json
import math
import os
import random
import shutil
import signal
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from cmmi_bench.core.errors import InputError

PROFILE = os.environ.get("CMMI_FUZZ_PROFILE", "quick")
LONG_MUTANTS = 200
QUICK_MUTANTS = 20  # per component in the quick (CI) profile
CASE_TIMEOUT_S = float(os.environ.get("CMMI_FUZZ_TIMEOUT_S", "30"))
NEUTRAL_RTOL = 1e-9  # a neutral mutation may reorder float sums; nothing else may change
VALUE_RANGE_ROUNDS = 10 if PROFILE == "long" else 1  # runs of each value-range mutant factory per component


def mutant_count(quick: int) -> int:
    """How many mutants a component runs under the current profile."""
    return LONG_MUTANTS if PROFILE == "long" else quick


class Kind(str, Enum):
    NEUTRAL = "neutral"
    INVALID = "invalid"
    VALID = "valid"
    ANY = "any"


@dataclass(frozen=True)
class Mutant:
    """One named mutation: ``apply(folder)`` changes the input copy inside ``folder``."""

    name: str
    kind: Kind
    apply: Callable[[Path], Any]


class Hang(BaseException):
    """Raised by the timer; a BaseException so that ``except Exception`` in the code under test cannot swallow it."""


@dataclass(frozen=True)
class Outcome:
    """What one call did: ``error`` (an InputError), ``result``, ``crash`` or ``hang``."""

    status: str
    value: Any = None
    detail: str = ""


def run_with_timeout(fn: Callable[[], Any], timeout_s: float = CASE_TIMEOUT_S) -> Outcome:
    """Call ``fn`` under a wall-clock timer (main thread only); classify how it ended."""

    def alarm(signum: int, frame: Any) -> None:
        raise Hang()

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    try:
        return Outcome("result", fn())
    except Hang:
        return Outcome("hang", detail=f"no answer within {timeout_s} s")
    except InputError as exc:
        return Outcome("error", exc, str(exc))
    except Exception:  # noqa: BLE001 - every other exception is exactly what the fuzzer hunts
        return Outcome("crash", detail=traceback.format_exc(limit=12))
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@dataclass
class Tally:
    """Counts for one component; ``failures`` holds one line per crash, hang, wrong number or lost output."""

    component: str
    tried: int = 0
    by_status: dict[str, int] = field(default_factory=dict)
    crashes: int = 0
    wrong_numbers: int = 0
    outputs_lost: int = 0
    failures: list[str] = field(default_factory=list)
    by_mutation: dict[str, dict[str, int]] = field(default_factory=dict)

    def add(self, verdict: str, mutant: str, index: int, detail: str = "") -> None:
        self.tried += 1
        self.by_status[verdict] = self.by_status.get(verdict, 0) + 1
        kind = self.by_mutation.setdefault(mutant.split(" in ")[0][:60], {})
        kind[verdict] = kind.get(verdict, 0) + 1
        if verdict in ("crash", "hang"):
            self.crashes += 1
        elif verdict == "wrong":
            self.wrong_numbers += 1
        elif verdict == "lost":
            self.outputs_lost += 1
        else:
            return
        self.failures.append(f"{self.component}[{index}] {mutant}: {verdict}: {detail.strip()[-1500:]}")

    def to_json(self) -> dict[str, Any]:
        return {
            "component": self.component,
            "profile": PROFILE,
            "tried": self.tried,
            "outcomes": dict(sorted(self.by_status.items())),
            "crashes": self.crashes,
            "wrong_numbers": self.wrong_numbers,
            "outputs_lost": self.outputs_lost,
        }

    def check(self) -> None:
        """Record the tally (``CMMI_FUZZ_REPORT``) and fail with every failure listed."""
        report = os.environ.get("CMMI_FUZZ_REPORT")
        if report:
            with open(report, "a", encoding="utf-8") as fh:
                fh.write(
                    json.dumps(self.to_json() | {"by_mutation": self.by_mutation, "failures": self.failures}) + "\n"
                )
        assert not self.failures, f"{len(self.failures)} of {self.tried} mutants failed:\n" + "\n\n".join(
            self.failures[:8]
        )


def error_names_file(exc: InputError) -> str | None:
    """Why ``exc`` is not a clear error (None when it is): it must name the file."""
    if not exc.path:
        return "InputError without a path"
    return None  # field None means the whole file is at fault (missing, truncated, not the format)


def judge(
    kind: Kind,
    outcome: Outcome,
    *,
    baseline: Any,
    equal: Callable[[Any, Any], bool],
    check: Callable[[Any], str | None],
    skipped: Callable[[Any], bool] = lambda value: False,
) -> tuple[str, str]:
    """The verdict on one outcome: ``error``, ``skip``, ``equal``, ``result`` (passed the check), or a failure
    (``crash``, ``hang``, ``wrong``) with its detail."""
    if outcome.status in ("crash", "hang"):
        return outcome.status, outcome.detail
    if outcome.status == "error":
        problem = error_names_file(outcome.value)
        if problem:
            return "wrong", f"{problem}: {outcome.detail}"
        if kind in (Kind.NEUTRAL, Kind.VALID):
            return "wrong", f"a {kind.value} mutation was refused: {outcome.detail}"
        return "error", ""
    value = outcome.value
    if skipped(value):
        if kind in (Kind.NEUTRAL, Kind.VALID):
            return "wrong", "a well-formed input was skipped"
        return "skip", ""
    if kind is Kind.INVALID:
        if equal(value, baseline):  # the broken record is one the component never reads (a non-key sweep's pose, say)
            return "unread", ""
        return "wrong", "broken input changed the result without an error or a counted skip"
    if kind is Kind.NEUTRAL:
        return ("equal", "") if equal(value, baseline) else ("wrong", "a neutral mutation changed the result")
    problem = check(value)
    return ("wrong", problem) if problem else ("result", "")


def close(a: Any, b: Any, rtol: float = NEUTRAL_RTOL) -> bool:
    """Nested equality of JSON-like values, floats to ``rtol`` (NaN equals NaN)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(close(a[k], b[k], rtol) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(close(x, y, rtol) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        if a is None or b is None:
            return a is b
        if math.isnan(a) and math.isnan(b):
            return True
        return math.isclose(a, b, rel_tol=rtol, abs_tol=1e-12)
    return a == b


def finite_or_null(summary: Any, where: str = "summary") -> str | None:
    """None when every number in ``summary`` is finite (or null); otherwise which one is not."""
    if isinstance(summary, dict):
        for key, value in summary.items():
            problem = finite_or_null(value, f"{where}.{key}")
            if problem:
                return problem
    elif isinstance(summary, float) and not math.isfinite(summary):
        return f"{where} = {summary}"
    return None


# ----------------------------------------------------------------------------------------------
# generic mutations of bytes and of JSON-like objects
# ----------------------------------------------------------------------------------------------


def truncate_bytes(data: bytes, rng: random.Random, *, keep_max: int | None = None) -> bytes:
    """``data`` cut somewhere before ``keep_max`` (default: before its last non-blank byte)."""
    end = len(data.rstrip()) if keep_max is None else keep_max
    return data[: rng.randrange(0, max(end, 1))]


def flip_bytes(data: bytes, rng: random.Random) -> bytes:
    """``data`` with 1-8 random bytes overwritten."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        if out:
            out[rng.randrange(len(out))] = rng.randrange(256)
    return bytes(out)


def leaf_paths(obj: Any, prefix: tuple = ()) -> Iterator[tuple[tuple, Any]]:
    """Every (path, value) in a nested dict/list structure, containers included."""
    yield prefix, obj
    if isinstance(obj, dict):
        for key, value in obj.items():
            yield from leaf_paths(value, (*prefix, key))
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            yield from leaf_paths(value, (*prefix, i))


def get_at(obj: Any, path: tuple) -> Any:
    for key in path:
        obj = obj[key]
    return obj


def set_at(obj: Any, path: tuple, value: Any) -> Any:
    """A copy of ``obj`` with ``path`` set to ``value`` (tuples become lists on the way)."""
    obj = copy.deepcopy(obj)
    if not path:
        return value
    parent = obj
    for key in path[:-1]:
        if isinstance(parent[key], tuple):
            parent[key] = list(parent[key])
        parent = parent[key]
    parent[path[-1]] = value
    return obj


def delete_at(obj: Any, path: tuple) -> Any:
    obj = copy.deepcopy(obj)
    parent = get_at(obj, path[:-1])
    if isinstance(parent, tuple):
        parent = list(parent)
        del parent[path[-1]]
        return set_at(obj, path[:-1], parent)
    del parent[path[-1]]
    return obj


def numeric_paths(obj: Any) -> list[tuple]:
    return [p for p, v in leaf_paths(obj) if isinstance(v, (int, float)) and not isinstance(v, bool)]


def random_structural(obj: Any, rng: random.Random) -> tuple[str, Any]:
    """One random structural change of a JSON-like object: a value replaced by NaN, inf, a string,
    null, an empty container or a huge number, or a key deleted. Its meaning is unknown (``ANY``)."""
    paths = [p for p, _ in leaf_paths(obj) if p]
    if not paths:
        return "nothing to mutate", obj
    path = rng.choice(paths)
    op = rng.choice(["nan", "inf", "string", "null", "empty", "huge", "negative", "delete", "type"])
    label = f"{op} at {'/'.join(map(str, path))[:120]}"
    if op == "delete":
        return label, delete_at(obj, path)
    value = {
        "nan": float("nan"),
        "inf": float("inf"),
        "string": "x!",
        "null": None,
        "empty": [],
        "huge": 1e300,
        "negative": -1,
        "type": {"unexpected": [1, 2]},
    }[op]
    return label, set_at(obj, path, value)


#: Integers no count, size or index holds: past int32 and int64's edges, and negative.
HUGE_INTEGERS = (2**31, 2**40, 2**63 - 1, 2**64)
NEGATIVE_INTEGERS = (-1, -(2**31) - 1)
#: Floats no pose, size or score holds: not finite, and absurd magnitudes (1e12 m is past the Sun).
EXTREME_FLOATS = (float("nan"), float("inf"), float("-inf"), 1e12, -1e12, 1e300)


def extreme_number(like: Any, rng: random.Random) -> int | float:
    """A value-range replacement for the number ``like``: a huge or negative integer for an
    integer, a non-finite or absurd float for a float."""
    if isinstance(like, (int, np.integer)) and not isinstance(like, (bool, np.bool_)):
        return rng.choice(HUGE_INTEGERS + NEGATIVE_INTEGERS)
    return rng.choice(EXTREME_FLOATS)


def extreme_leaf(obj: Any, rng: random.Random) -> tuple[str, Any]:
    """``obj`` with one numeric leaf (a number in a nested dict/list) set to :func:`extreme_number` of it."""
    paths = numeric_paths(obj)
    if not paths:
        return "no number to mutate", obj
    path = rng.choice(paths)
    value = extreme_number(get_at(obj, path), rng)
    return f"{value} at {'/'.join(map(str, path))[:120]}", set_at(obj, path, value)


def out_of_order(items: list, rng: random.Random) -> list:
    """``items`` with two of them (not equal) swapped: out-of-order timestamps or frames."""
    if len(items) < 2:
        return items
    i, j = rng.sample(range(len(items)), 2)
    items = list(items)
    items[i], items[j] = items[j], items[i]
    return items


def reorder_keys(obj: Any, rng: random.Random) -> Any:
    """The same JSON value with the keys of every object shuffled (a neutral change)."""
    if isinstance(obj, dict):
        items = list(obj.items())
        rng.shuffle(items)
        return {k: reorder_keys(v, rng) for k, v in items}
    if isinstance(obj, list):
        return [reorder_keys(v, rng) for v in obj]
    return obj


def write_json(path: Path, obj: Any, **kwargs: Any) -> None:
    path.write_text(json.dumps(obj, allow_nan=True, **kwargs))


def draw(component: str, index: int, mutators: Sequence[tuple[float, Callable[[random.Random], Mutant]]]) -> Mutant:
    """Mutant ``index`` of ``component``: a weighted, seeded choice among ``mutators``."""
    rng = random.Random(f"{component}:{index}")
    weights = [w for w, _ in mutators]
    factory = rng.choices([m for _, m in mutators], weights=weights)[0]
    return factory(rng)


# ----------------------------------------------------------------------------------------------
# mutant factories over the files of an input folder, and the driver
# ----------------------------------------------------------------------------------------------


def file_bytes_mutant(
    name: str, op: str, rng: random.Random, *, kind: Kind | None = None, record_size: int | None = None
) -> Mutant:
    """``truncate`` (INVALID), ``flip`` (ANY) or ``empty`` (INVALID) the file ``name`` of the folder.

    With ``record_size`` (fixed-size binary records, a ``.pcd.bin``), a cut on a record boundary
    is a valid shorter file (``ANY``); a cut inside a record is INVALID.
    """
    seed = rng.randrange(1 << 30)
    mutant_kind = kind or (Kind.ANY if op == "flip" else Kind.INVALID)
    if op == "truncate" and record_size:
        mutant_kind = Kind.INVALID if seed % 2 else Kind.ANY

    def apply(folder: Path) -> None:
        path = folder / name
        data = path.read_bytes()
        local = random.Random(seed)
        if op == "empty":
            out = b""
        elif op == "flip":
            out = flip_bytes(data, local)
        elif record_size:
            records = local.randrange(0, max(len(data) // record_size, 1))
            out = data[
                : records * record_size + (local.randrange(1, record_size) if mutant_kind is Kind.INVALID else 0)
            ]
        else:
            out = truncate_bytes(data, local)
        path.unlink()
        path.write_bytes(out)

    return Mutant(f"{op} {name}", mutant_kind, apply)


def json_mutant(
    name: str,
    label: str,
    kind: Kind,
    edit: Callable[[Any, random.Random], Any],
    rng: random.Random,
    *,
    loads: Callable[[bytes], Any] = json.loads,
    dumps: Callable[[Any], bytes] | None = None,
) -> Mutant:
    """Load ``name`` (JSON by default), ``edit(obj, rng)`` it, write it back."""
    seed = rng.randrange(1 << 30)

    def apply(folder: Path) -> None:
        path = folder / name
        obj = edit(loads(path.read_bytes()), random.Random(seed))
        path.unlink()
        if dumps is None:
            path.write_text(json.dumps(obj, allow_nan=True))
        else:
            path.write_bytes(dumps(obj))

    return Mutant(f"{label} in {name}", kind, apply)


def fuzz(
    component: str,
    base: Path,
    evaluate: Callable[[Path], Any],
    mutators: Sequence[tuple[float, Callable[[random.Random], Mutant]]],
    workdir: Path,
    *,
    quick: int,
    check: Callable[[Any], str | None] = lambda value: None,
    equal: Callable[[Any, Any], bool] = close,
    skipped: Callable[[Any], bool] = lambda value: False,
    lost: Callable[[Path, Any], str | None] = lambda folder, value: None,
    count: int | None = None,
    value_ranges: Sequence[Callable[[random.Random], Mutant]] = (),
) -> Tally:
    """Run ``count`` (profile default) seeded mutants of the input folder ``base`` through ``evaluate``.

    ``evaluate(folder)`` returns a JSON-like result; ``lost(folder, value)`` says which output
    went missing, if any (a scene neither written nor counted as skipped). Each of the
    ``value_ranges`` factories (huge and negative integers, NaN and out-of-order timestamps,
    absurd sizes) runs too, :data:`VALUE_RANGE_ROUNDS` times, after the random mutants: a bounded
    number of cases that every run covers, whatever the weighted draw picked.
    """
    baseline = run_with_timeout(lambda: evaluate(base))
    assert baseline.status == "result", f"{component}: the unmutated input does not evaluate: {baseline.detail}"
    assert check(baseline.value) is None, f"{component}: the unmutated result fails its check: {check(baseline.value)}"
    tally = Tally(component)
    drawn = [draw(component, index, mutators) for index in range(mutant_count(quick) if count is None else count)]
    ranged = [
        factory(random.Random(f"{component}:range:{k}:{r}"))
        for k, factory in enumerate(value_ranges)
        for r in range(VALUE_RANGE_ROUNDS)
    ]
    for index, mutant in enumerate(drawn + ranged):
        folder = workdir / f"{component}-{index}"
        shutil.copytree(base, folder, symlinks=True)
        mutant.apply(folder)
        outcome = run_with_timeout(lambda: evaluate(folder))
        verdict, detail = judge(
            mutant.kind, outcome, baseline=baseline.value, equal=equal, check=check, skipped=skipped
        )
        if verdict in ("result", "equal", "skip"):
            missing = lost(folder, outcome.value)
            if missing:
                verdict, detail = "lost", missing
        tally.add(verdict, mutant.name, index, detail)
        shutil.rmtree(folder, ignore_errors=True)
    return tally
