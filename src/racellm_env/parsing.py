"""Reading what an LLM wrote: the MPC parameter dict, the decision verdict and the answer format.

Nothing is ever evaluated. :func:`parse_params` finds ``new_mpc_params = {`` (or ``:``) with a regex and
reads the dict after it with a small literal parser: strings, numbers, ``nan``/``inf``, ``True``/
``False``/``None`` (and JSON's spellings), nested dicts/lists/tuples and ``#`` comments. Anything else in
a value's place (``2 * 5``, ``float('nan')``, ``__import__('os')``) is skipped as an expression and the
entry is dropped with a reason. The first dict with at least one entry wins. Time is bounded for any
input: at most :data:`MAX_CANDIDATES` dicts are tried, :data:`MAX_TOKENS` tokens read in all and
nesting deeper than :data:`MAX_DEPTH` is refused, so a 10 MB answer costs one regex scan.

Names: the exact names of :mod:`racellm_env.params` count fully; aliases (``q_v``, ``weight_qv``,
``max_speed``, ...) are mapped to them and count half in :func:`check_params`; unknown names are dropped.
A name given twice keeps its last value (as in Python); values out of bounds are clipped, not rejected.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass

from racellm_env import params as param_table
from racellm_env.prompts import PARAMS_NAME, VERDICT, answer_tags

MAX_CANDIDATES = 64
"""``new_mpc_params = {`` occurrences tried before giving up."""
MAX_TOKENS = 20_000
"""Tokens the literal parser reads per answer, over all candidates."""
MAX_DEPTH = 16
"""Deepest nesting of brackets accepted inside the dict."""
SHOWN = 40
"""Characters of a bad key or value quoted in a reason."""

_START = re.compile(rf"{PARAMS_NAME}\s*[=:]\s*\{{", re.IGNORECASE)
_TOKEN = re.compile(
    r"""(?P<skip>(?:\s+|\#[^\n]*)+)
      | (?P<string>'[^'\\\n]*+(?:\\.[^'\\\n]*+)*+'|"[^"\\\n]*+(?:\\.[^"\\\n]*+)*+")
      | (?P<number>[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)
      | (?P<name>[A-Za-z_][A-Za-z0-9_]*)
      | (?P<punct>[{}\[\](),:])
      | (?P<other>.)""",
    re.VERBOSE | re.DOTALL,
)
_VERDICT = re.compile(rf"{VERDICT}\s*:\s*\**\s*(true|false)\b", re.IGNORECASE)
_CLOSE = {"{": "}", "[": "]", "(": ")"}
_CONSTANTS = {"true": True, "false": False, "none": None, "null": None}
_NON_FINITE = {"nan": math.nan, "inf": math.inf, "infinity": math.inf}


def _normal(key: str) -> str:
    return re.sub(r"[^a-z0-9]", "", key.lower())


def _aliases() -> dict[str, str]:
    table = {_normal(name): name for name in param_table.NAMES}
    for weight in ("qv", "qn", "qalpha", "qac", "qddelta"):
        table[f"weight{weight}"] = table[f"{weight}weight"] = weight
    groups = {
        "track_safety_margin": ("safety_margin", "margin", "track_margin", "boundary_margin"),
        "v_max": ("max_speed", "speed_max", "max_velocity", "velocity_max"),
        "v_min": ("min_speed", "speed_min", "min_velocity", "velocity_min"),
        "alat_max": ("max_lateral_acceleration", "lateral_acceleration_max", "max_lat_acc", "a_lat_max"),
        "a_max": ("max_acceleration", "acceleration_max", "accel_max", "acc_max"),
        "a_min": ("min_acceleration", "acceleration_min", "accel_min", "acc_min"),
    }
    for name, aliases in groups.items():
        table.update({_normal(alias): name for alias in aliases})
    return table


ALIASES: Mapping[str, str] = _aliases()
"""Normalised spelling (lower case, letters and digits only) -> parameter name."""


@dataclass(frozen=True)
class Entry:
    """One ``key: value`` of the dict, as read.

    ``name`` is the parameter it sets (``None`` if none; ``alias`` tells whether the key was an alias),
    ``value`` the number (``None`` unless a finite number) and ``issue`` why the entry sets nothing.
    """

    key: str
    name: str | None
    value: float | None
    alias: bool
    issue: str | None


@dataclass(frozen=True)
class ParsedParams:
    """The dict found in an answer: its entries, or the ``reason`` none was found."""

    entries: tuple[Entry, ...]
    reason: str | None

    @property
    def found(self) -> bool:
        """Whether a non-empty ``new_mpc_params`` dict was found."""
        return bool(self.entries)

    @property
    def values(self) -> dict[str, float]:
        """Parameter name -> number for every usable entry (the last one of a name wins)."""
        return {e.name: e.value for e in self.entries if e.name is not None and e.value is not None}


@dataclass(frozen=True)
class Validity:
    """How valid the parsed parameters are, and what will be applied.

    ``score`` is the mean over entries of 1 (exact name, finite number in bounds), 0.5 (the same with an
    alias) or 0 (anything else, including a name's repeats), and 0 when no dict was found. ``applied`` holds the parameter changes
    after clipping, ``clipped`` maps a clipped name to ``(value, low, high)`` and ``issues`` lists every
    problem in words.
    """

    score: float
    applied: dict[str, float]
    clipped: dict[str, tuple[float, float, float]]
    issues: tuple[str, ...]


class _Malformed(Exception):
    """The dict cannot be read; the message says why."""


class _Budget(Exception):
    """The parser's token budget is spent."""


class _Reader:
    """A recursive-descent reader of one dict over a token stream, sharing one token budget."""

    def __init__(self, text: str, budget: list[int], pos: int):
        self.text, self.budget, self.pos = text, budget, pos
        self.next: tuple[int, str, str] | None = None
        """The token at ``pos`` once peeked: (pos, kind, text)."""

    def peek(self) -> tuple[str, str]:
        """The next token's (kind, text) without consuming it; ``("end", "")`` at the end of the text."""
        if self.next is not None and self.next[0] == self.pos:
            return self.next[1], self.next[2]
        while True:
            if self.pos >= len(self.text):
                return "end", ""
            match = _TOKEN.match(self.text, self.pos)
            kind = match.lastgroup
            if kind != "skip":
                if kind == "other" and match.group() in "'\"":
                    raise _Malformed(f"unterminated string at character {self.pos}")
                self.next = (self.pos, kind, match.group())
                return kind, match.group()
            self.pos = match.end()

    def take(self) -> tuple[str, str]:
        kind, token = self.peek()
        if kind == "end":
            raise _Malformed("the dict is not closed with '}'")
        self.budget[0] -= 1
        if self.budget[0] < 0:
            raise _Budget
        self.pos += len(token)
        return kind, token

    def expect(self, token: str, after: str) -> None:
        _, got = self.take()
        if got != token:
            raise _Malformed(f"expected {token!r} after {after}, got {_quote(got)}")

    def value(self, depth: int) -> tuple[object, str]:
        """A value and its source text; non-literal expressions come back as ``_Expression``."""
        if depth > MAX_DEPTH:
            raise _Malformed(f"brackets nest deeper than {MAX_DEPTH} levels")
        start = self.pos_of_next()
        kind, token = self.take()
        if kind == "punct" and token in _CLOSE:
            self.container(token, depth + 1)
            item = _Container()
        elif kind == "string":
            item = token[1:-1]
        elif kind == "number":
            item = float(token)
        elif kind == "name" and token.lower() in _CONSTANTS:
            item = _CONSTANTS[token.lower()]
        elif kind == "name" and token.lower() in _NON_FINITE:
            item = _NON_FINITE[token.lower()]
        elif (
            kind == "other"
            and token in "+-"
            and self.peek()[0] == "name"
            and self.peek()[1].lower() in _NON_FINITE
        ):
            item = _NON_FINITE[self.take()[1].lower()] * (-1 if token == "-" else 1)
        elif kind == "punct":
            raise _Malformed(f"unexpected {token!r} where a value should be")
        else:
            item = _Expression(token if kind == "name" else None)
        if self.peek()[1] not in (",", ":", "}", "]", ")"):
            self.skip_expression(depth)
            item = _Expression()
        return item, self.text[start : self.pos].strip()

    def pos_of_next(self) -> int:
        self.peek()
        return self.pos

    def skip_expression(self, depth: int) -> None:
        """Consume tokens up to the next ``,`` or closing bracket at this level, never evaluating them."""
        opened: list[str] = []
        while True:
            kind, token = self.peek()
            if kind == "end":
                raise _Malformed("the dict is not closed with '}'")
            if kind == "punct" and not opened and token in ",:}])":
                return
            self.take()
            if kind == "punct" and token in _CLOSE:
                if depth + len(opened) >= MAX_DEPTH:
                    raise _Malformed(f"brackets nest deeper than {MAX_DEPTH} levels")
                opened.append(_CLOSE[token])
            elif kind == "punct" and token in "}])" and token != opened.pop():
                raise _Malformed(f"mismatched {token!r} in a value")

    def container(self, opener: str, depth: int) -> list:
        """The items of a dict (``(key, key_text, value, value_text)``), list or tuple whose opening
        bracket was just read."""
        close = _CLOSE[opener]
        items: list = []
        while True:
            if self.peek()[1] == close:
                self.take()
                return items
            if opener == "{":
                key, key_text = self.value(depth)
                self.expect(":", f"the key {_quote(key_text)}")
                item, item_text = self.value(depth)
                items.append((key, key_text, item, item_text))
            else:
                items.append(self.value(depth))
            _, token = self.take()
            if token == close:
                return items
            if token != ",":
                raise _Malformed(f"expected ',' or {close!r} between entries, got {_quote(token)}")


@dataclass(frozen=True)
class _Expression:
    """A value that is not a literal (never evaluated); ``name`` if it is a bare name (a key's spelling)."""

    name: str | None = None


class _Container:
    """A dict, list or tuple in a value's place."""


def parse_params(text: str) -> ParsedParams:
    """The first non-empty ``new_mpc_params`` dict in ``text``; never raises (for a ``str``), bounded time."""
    if not isinstance(text, str):
        return ParsedParams((), f"the answer must be text, got {type(text).__name__}")
    budget = [MAX_TOKENS]
    reasons = []
    for number, match in enumerate(_START.finditer(text)):
        if number == MAX_CANDIDATES:
            reasons.insert(0, f"gave up after {MAX_CANDIDATES} '{PARAMS_NAME} = {{' occurrences")
            break
        reader = _Reader(text, budget, match.end())
        try:
            items = reader.container("{", 0)
        except _Malformed as error:
            reasons.append(f"the dict at character {match.start()} is malformed: {error}")
            continue
        except _Budget:
            reasons.insert(0, f"gave up: the answer's dicts are longer than {MAX_TOKENS} tokens")
            break
        if items:
            return ParsedParams(_entries(items), None)
        reasons.append(f"the dict at character {match.start()} is empty")
    if not reasons:
        return ParsedParams((), f"no '{PARAMS_NAME} = {{...}}' dict in the answer")
    return ParsedParams((), "; ".join(reasons[:3]) + ("; ..." if len(reasons) > 3 else ""))


def _entries(items: list) -> tuple[Entry, ...]:
    entries = []
    for key, key_text, item, item_text in items:
        if isinstance(key, _Expression) and key.name is not None:
            key = key.name
        name, issue = None, None
        if not isinstance(key, str):
            issue = f"key {_quote(key_text)} is not a string"
        elif key in param_table.BY_NAME:
            name = key
        elif _normal(key) in ALIASES:
            name = ALIASES[_normal(key)]
        else:
            issue = f"unknown parameter {_quote(key)}; known: {', '.join(param_table.NAMES)}"
        value = item if isinstance(item, float) and math.isfinite(item) else None
        if name is not None and value is None:
            issue = f"{name}: {_describe(item, item_text)}"
        label = key if isinstance(key, str) else key_text
        entries.append(Entry(label, name, value, name is not None and label != name, issue))
    return tuple(entries)


def _describe(item: object, text: str) -> str:
    text = _shorten(text)
    if isinstance(item, float):
        return f"{text} is not a finite number"
    if isinstance(item, str):
        return f"{text} is a string, not a number"
    if isinstance(item, bool) or item is None:
        return f"{text} is not a number"
    if isinstance(item, _Expression):
        return f"{text} is an expression, not a number (it is never evaluated)"
    return f"{text} is a container, not a number"


def _shorten(text: object) -> str:
    text = str(text)
    return text if len(text) <= SHOWN else text[:SHOWN] + "..."


def _quote(text: object) -> str:
    return repr(_shorten(text))


def check_params(parsed: ParsedParams) -> Validity:
    """Score the parsed entries and clip their values into the parameters' bounds."""
    if not parsed.found:
        return Validity(0.0, {}, {}, (parsed.reason or "no parameters",))
    applied, clipped, issues, scores, seen = {}, {}, [], [], set()
    for entry in parsed.entries:
        scores.append(0.0)
        if entry.issue is not None:
            issues.append(entry.issue)
        if entry.name is None or entry.value is None:
            continue
        p = param_table.BY_NAME[entry.name]
        inside = p.low <= entry.value <= p.high
        applied[p.name] = min(max(entry.value, p.low), p.high)
        clipped.pop(p.name, None)
        if not inside:
            clipped[p.name] = (entry.value, p.low, p.high)
            issues.append(f"{p.name} = {entry.value!r} is outside [{p.low:g}, {p.high:g}] and was clipped")
        if entry.alias:
            issues.append(f"{entry.key!r} is an alias of {p.name!r}; use the exact name")
        if p.name in seen:
            issues.append(f"{p.name} is given twice; the last value is used")
        elif inside:
            scores[-1] = 0.5 if entry.alias else 1.0
        seen.add(p.name)
    return Validity(sum(scores) / len(scores), applied, clipped, tuple(issues))


def check_format(text: str, answer_style: str = "reasoned") -> str | None:
    """``None`` if ``text`` is exactly one reasoning block then one answer block (the answer block alone for
    a ``bare`` answer; whitespace around them allowed), else the reason it is not."""
    tags = answer_tags(answer_style)
    if not isinstance(text, str):
        return f"the answer must be text, got {type(text).__name__}"
    for tag in tags:
        count = text.count(tag)
        if count != 1:
            return f"{tag} appears {count} times, expected exactly once"
    where = [text.index(tag) for tag in tags]
    if where != sorted(where):
        return f"the tags must come in the order {' ... '.join(tags)}"
    blocks = [(where[i], where[i + 1] + len(tags[i + 1])) for i in range(0, len(tags), 2)]
    bounds = [0, *(x for block in blocks for x in block), len(text)]  # outside: every other stretch
    outside = "".join(text[bounds[i] : bounds[i + 1]] for i in range(0, len(bounds), 2))
    if outside.strip():
        return f"text outside the blocks: {_quote(outside.strip())}"
    return None


def format_credit(text: str, answer_style: str = "reasoned") -> float:
    """Partial credit for the answer format, 1.0 exactly when :func:`check_format` passes: the share of the
    checks met (each tag of ``answer_style`` appears exactly once; they come in order; no text outside the
    blocks, both counted only once every tag appears exactly once)."""
    tags = answer_tags(answer_style)
    if not isinstance(text, str):
        return 0.0
    once = [text.count(tag) == 1 for tag in tags]
    ordered = all(once) and [text.index(t) for t in tags] == sorted(text.index(t) for t in tags)
    return (sum(once) + ordered + (ordered and check_format(text, answer_style) is None)) / (len(tags) + 2)


def extraction_credit(text: str, parsed: ParsedParams) -> float:
    """Partial credit for extraction: 1 for a non-empty dict, 0.5 when a ``new_mpc_params = {`` is written
    but no non-empty dict can be read from it, else 0."""
    if parsed.found:
        return 1.0
    return 0.5 if isinstance(text, str) and _START.search(text) else 0.0


def names_credit(text: str) -> float:
    """Partial validity credit for an answer without a dict: 0.5 if it quotes an exact parameter name
    (``'v_max'``), else 0."""
    if not isinstance(text, str):
        return 0.0
    return 0.5 if any(f"'{name}'" in text or f'"{name}"' in text for name in param_table.NAMES) else 0.0


def parse_verdict(text: str) -> tuple[bool | None, str | None]:
    """The last ``Adhering to Human: True|False`` in ``text`` (case-insensitive), or ``None`` and why."""
    if not isinstance(text, str):
        return None, f"the answer must be text, got {type(text).__name__}"
    verdict = None
    for match in _VERDICT.finditer(text):
        verdict = match.group(1).lower() == "true"
    if verdict is None:
        return None, f"no '{VERDICT}: True' or '{VERDICT}: False' in the answer"
    return verdict, None
