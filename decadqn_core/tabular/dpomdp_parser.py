"""Reader for MADP `.dpomdp` files (the grammar is documented in the shipped
problems/example.dpomdp).

Header entries come first, once each, in a fixed order (agents, discount, values, states,
start, actions, observations); then any number of `T:`, `O:` and `R:` entries, applied in
file order so that a later entry overrides what an earlier one set.

`strict=True` (the default) rejects references to undeclared indices and any distribution
that is not a probability vector. The format's own demonstration file, example.dpomdp,
does both on purpose (it shows syntax, not a model); `strict=False` reads it, skipping the
out-of-range entries and listing them in `DecPOMDP.warnings`.
"""
from __future__ import annotations

from dataclasses import dataclass
import itertools
import math
from pathlib import Path
import re

import numpy as np

from .errors import DpomdpProbabilityError, DpomdpSyntaxError
from .model import DecPOMDP

PROBABILITY_TOLERANCE = 1e-6

_IDENT = re.compile(r"[A-Za-z][A-Za-z0-9_\-]*\Z")
_INT = re.compile(r"\d+\Z")
_ENTRY = re.compile(r"([TOR])\s*:(.*)\Z")
_HEADER = re.compile(r"(agents|discount|values|states|start|actions|observations)\s*:(.*)\Z")
_START_SUBSET = re.compile(r"start\s+(include|exclude)\s*:(.*)\Z")


class _OutOfRange(Exception):
    """An index past the declared size: fatal when strict, a skipped entry otherwise."""


@dataclass
class _Line:
    number: int
    text: str


class _Lines:
    """Non-blank lines with comments removed, each keeping its 1-based number in the file."""

    def __init__(self, text: str, source: str | None):
        self.source = source
        self.items: list[_Line] = []
        for number, raw in enumerate(text.splitlines(), start=1):
            body = raw.split("#", 1)[0].strip()
            if body:
                self.items.append(_Line(number, body))
        self.pos = 0
        self.last_number = len(text.splitlines())

    def peek(self) -> _Line | None:
        return self.items[self.pos] if self.pos < len(self.items) else None

    def next(self, expected: str) -> _Line:
        line = self.peek()
        if line is None:
            raise DpomdpSyntaxError(f"unexpected end of file, expected {expected}",
                                    self.last_number + 1, self.source)
        self.pos += 1
        return line

    def error(self, line: _Line | int, message: str) -> DpomdpSyntaxError:
        number = line.number if isinstance(line, _Line) else line
        return DpomdpSyntaxError(message, number, self.source)


def read_dpomdp(path: str | Path, *, strict: bool = True) -> DecPOMDP:
    path = Path(path)
    return parse_dpomdp(path.read_text(), strict=strict, source=str(path))


def parse_dpomdp(text: str, *, strict: bool = True, source: str | None = None) -> DecPOMDP:
    return _Parser(_Lines(text, source), strict).parse()


class _Parser:
    def __init__(self, lines: _Lines, strict: bool):
        self.lines = lines
        self.strict = strict
        self.warnings: list[str] = []

    # ----------------------------------------------------------------- header
    def header(self, key: str) -> tuple[_Line, str]:
        line = self.lines.next(f"'{key}:'")
        match = _HEADER.match(line.text)
        if match is None or match.group(1) != key:
            found = f", found '{match.group(1)}:'" if match else ""
            raise self.lines.error(line, f"expected '{key}:'{found} (header entries come once each, in the "
                                         "order agents, discount, values, states, start, actions, observations)")
        return line, match.group(2).strip()

    def names_or_count(self, line: _Line, rest: str, what: str) -> tuple[str, ...]:
        tokens = rest.split()
        if not tokens:
            raise self.lines.error(line, f"expected a number of {what} or a list of {what[:-1]} names")
        if len(tokens) == 1 and _INT.match(tokens[0]):
            count = int(tokens[0])
            if count < 1:
                raise self.lines.error(line, f"expected at least one {what[:-1]}, got {count}")
            return tuple(str(k) for k in range(count))
        for token in tokens:
            if not _IDENT.match(token):
                raise self.lines.error(line, f"expected a {what[:-1]} name (a letter, then letters, "
                                             f"digits, '-' or '_'), got {token!r}")
        if len(set(tokens)) != len(tokens):
            raise self.lines.error(line, f"duplicate {what[:-1]} name in {tokens}")
        return tuple(tokens)

    def per_agent_lists(self, key: str, n_agents: int) -> tuple[tuple[str, ...], ...]:
        line, rest = self.header(key)
        out = []
        if rest:
            out.append(self.names_or_count(line, rest, key))
        while len(out) < n_agents:
            agent_line = self.lines.next(f"the {key} of agent {len(out) + 1} (a count or names)")
            if _ENTRY.match(agent_line.text) or _HEADER.match(agent_line.text):
                raise self.lines.error(agent_line, f"expected the {key} of agent {len(out) + 1} "
                                                   f"({n_agents} lines, one per agent)")
            out.append(self.names_or_count(agent_line, agent_line.text, key))
        return tuple(out)

    def parse(self) -> DecPOMDP:
        line, rest = self.header("agents")
        agents = self.names_or_count(line, rest, "agents")

        line, rest = self.header("discount")
        discount = self.number(line, rest, "the discount factor")
        if not 0.0 <= discount <= 1.0:
            raise self.lines.error(line, f"expected a discount factor in [0, 1], got {discount}")

        line, rest = self.header("values")
        if rest not in ("reward", "cost"):
            raise self.lines.error(line, f"expected 'values: reward' or 'values: cost', got {rest!r}")
        values = rest

        line, rest = self.header("states")
        self.states = self.names_or_count(line, rest, "states")
        initial = self.start()

        self.actions = self.per_agent_lists("actions", len(agents))
        self.observations = self.per_agent_lists("observations", len(agents))
        self.n = len(agents)
        self.n_states = len(self.states)
        self.joint_actions = list(itertools.product(*(range(len(a)) for a in self.actions)))
        self.joint_observations = list(itertools.product(*(range(len(o)) for o in self.observations)))
        n_ja, n_jo, n_s = len(self.joint_actions), len(self.joint_observations), self.n_states

        self.T = np.zeros((n_ja, n_s, n_s))
        self.O = np.zeros((n_ja, n_s, n_jo))
        self.R = np.zeros((n_ja, n_s, n_s, n_jo))
        # last line that wrote each distribution, so a bad sum can point somewhere useful
        self.T_line = np.zeros((n_ja, n_s), dtype=int)
        self.O_line = np.zeros((n_ja, n_s), dtype=int)

        while (line := self.lines.peek()) is not None:
            self.lines.next("an entry")
            match = _ENTRY.match(line.text)
            if match is None:
                raise self.lines.error(line, "expected a 'T:', 'O:' or 'R:' entry")
            kind, rest = match.groups()
            {"T": self.transition, "O": self.observation, "R": self.reward}[kind](line, rest)

        rewards = -self.R if values == "cost" else self.R
        model = DecPOMDP(
            agent_names=tuple(agents), state_names=self.states, action_names=self.actions,
            observation_names=self.observations, discount=float(discount), initial=initial,
            transitions=self.T, observations=self.O, rewards=rewards, values=values,
            warnings=tuple(self.warnings),
        )
        if self.strict:
            self.check_distributions(model)
        return model

    # ------------------------------------------------------------------ start
    def start(self) -> np.ndarray:
        try:
            return self._start()
        except _OutOfRange as exc:  # a start distribution cannot be skipped, even when lenient
            raise self.lines.error(self.lines.items[self.lines.pos - 1], str(exc)) from None

    def _start(self) -> np.ndarray:
        line = self.lines.peek()
        n_s = len(self.states)
        subset = _START_SUBSET.match(line.text) if line is not None else None
        if subset is not None:
            self.lines.next("'start include:' or 'start exclude:'")
            mode, rest = subset.groups()
            if not rest.strip():
                raise self.lines.error(line, f"expected a list of states after 'start {mode}:'")
            chosen = set()
            for token in rest.split():
                chosen.update(self.resolve(line, token, self.states, "state", allow_star=False))
            keep = sorted(chosen) if mode == "include" else [s for s in range(n_s) if s not in chosen]
            if not keep:
                raise self.lines.error(line, "'start exclude:' leaves no state to start in")
            vec = np.zeros(n_s)
            vec[keep] = 1.0 / len(keep)
            return vec

        line, rest = self.header("start")
        tokens = rest.split()
        if not tokens:
            row_line = self.lines.next("the start distribution ('uniform' or one probability per state)")
            return self.vector(row_line, n_s, "start probabilities (one per state)")
        if tokens == ["uniform"]:
            return np.full(n_s, 1.0 / n_s)
        if len(tokens) == 1 and (_IDENT.match(tokens[0]) or _INT.match(tokens[0])):
            (state,) = self.resolve(line, tokens[0], self.states, "state", allow_star=False)
            vec = np.zeros(n_s)
            vec[state] = 1.0
            return vec
        return self.vector(_Line(line.number, rest), n_s, "start probabilities (one per state)")

    # ---------------------------------------------------------------- entries
    def split(self, line: _Line, rest: str, n_fields: int, usage: str):
        """Colon-separated fields of an entry; returns (fields, value token or None). Fewer fields than
        n_fields followed by a trailing colon (or, for the matrix form, nothing) means the
        numbers come on the following lines."""
        parts = [p.strip() for p in rest.split(":")]
        if len(parts) == n_fields + 1 and parts[-1] != "":
            return parts[:-1], parts[-1]
        if parts[-1] == "":
            parts = parts[:-1]
        if not parts or any(p == "" for p in parts) or len(parts) > n_fields:
            raise self.lines.error(line, f"expected {usage}")
        return parts, None

    def transition(self, line: _Line, rest: str):
        usage = ("'T: <joint action> : <start state> : <end state> : <probability>', "
                 "'T: <joint action> : <start state> :' with a row of probabilities on the next line, "
                 "or 'T: <joint action> :' with a matrix, 'uniform' or 'identity' on the next lines")
        fields, value = self.split(line, rest, 3, usage)
        n_s = self.n_states
        if value is not None:
            data = np.array(self.probability(line, value))
        elif len(fields) == 3:
            value_line = self.lines.next("a probability")
            data = np.array(self.probability(value_line, value_line.text))
        elif len(fields) == 2:
            data = self.row_or_uniform(n_s, "transition probabilities (one per end state)")
        else:
            data = self.matrix(n_s, n_s, "transition matrix rows (one probability per end state)",
                               allow_identity=True)
        try:
            ja = self.joint(line, fields[0], self.actions, "action")
            s = self.resolve(line, fields[1], self.states, "state") if len(fields) > 1 else slice(None)
            s2 = self.resolve(line, fields[2], self.states, "state") if len(fields) > 2 else slice(None)
        except _OutOfRange as exc:
            return self.skip(line, exc)
        self.T[np.ix_(*_index_lists(ja, s, s2, n_s, n_s))] = data
        self.T_line[np.ix_(*_index_lists(ja, s, None, n_s, n_s)[:2])] = line.number

    def observation(self, line: _Line, rest: str):
        usage = ("'O: <joint action> : <end state> : <joint observation> : <probability>', "
                 "'O: <joint action> : <end state> :' with a row of probabilities on the next line, "
                 "or 'O: <joint action> :' with a matrix or 'uniform' on the next lines")
        fields, value = self.split(line, rest, 3, usage)
        n_s, n_jo = self.n_states, len(self.joint_observations)
        if value is not None:
            data = np.array(self.probability(line, value))
        elif len(fields) == 3:
            value_line = self.lines.next("a probability")
            data = np.array(self.probability(value_line, value_line.text))
        elif len(fields) == 2:
            data = self.row_or_uniform(n_jo, "observation probabilities (one per joint observation)")
        else:
            data = self.matrix(n_s, n_jo, "observation matrix rows (one probability per joint observation)",
                               allow_identity=n_s == n_jo)
        try:
            ja = self.joint(line, fields[0], self.actions, "action")
            s2 = self.resolve(line, fields[1], self.states, "state") if len(fields) > 1 else slice(None)
            jo = self.joint(line, fields[2], self.observations, "observation") if len(fields) > 2 else slice(None)
        except _OutOfRange as exc:
            return self.skip(line, exc)
        self.O[np.ix_(*_index_lists(ja, s2, jo, n_s, n_jo))] = data
        self.O_line[np.ix_(*_index_lists(ja, s2, None, n_s, n_jo)[:2])] = line.number

    def reward(self, line: _Line, rest: str):
        usage = ("'R: <joint action> : <start state> : <end state> : <joint observation> : <value>', "
                 "'R: <joint action> : <start state> : <end state> :' with a row (one value per joint "
                 "observation) on the next line, or 'R: <joint action> : <start state> :' with a matrix "
                 "(one row per end state) on the next lines")
        fields, value = self.split(line, rest, 4, usage)
        n_s, n_jo = self.n_states, len(self.joint_observations)
        if value is not None:
            data = np.array(self.number(line, value, "a reward value after the last colon"))
        elif len(fields) == 4:
            value_line = self.lines.next("a reward value")
            data = np.array(self.number(value_line, value_line.text, "a reward value"))
        elif len(fields) == 3:
            row_line = self.lines.next("a row of rewards (one per joint observation)")
            data = self.vector(row_line, n_jo, "rewards (one per joint observation)", probabilities=False)
        elif len(fields) == 2:
            data = self.matrix(n_s, n_jo, "reward matrix rows (one value per joint observation)",
                               probabilities=False)
        else:
            raise self.lines.error(line, f"expected {usage}")
        try:
            ja = self.joint(line, fields[0], self.actions, "action")
            s = self.resolve(line, fields[1], self.states, "state")
            s2 = self.resolve(line, fields[2], self.states, "state") if len(fields) > 2 else slice(None)
            jo = self.joint(line, fields[3], self.observations, "observation") if len(fields) > 3 else slice(None)
        except _OutOfRange as exc:
            return self.skip(line, exc)
        idx = [ja, _as_list(s, n_s), _as_list(s2, n_s), _as_list(jo, n_jo)]
        self.R[np.ix_(*idx)] = data

    def skip(self, line: _Line, exc: _OutOfRange):
        if self.strict:
            raise self.lines.error(line, str(exc))
        self.warnings.append(f"line {line.number}: {exc}; entry ignored")

    # ------------------------------------------------------------ references
    def resolve(self, line: _Line, token: str, names: tuple[str, ...], what: str,
                allow_star: bool = True, agent: int | None = None) -> list[int]:
        if token == "*" and allow_star:
            return list(range(len(names)))
        owner = f" of agent {agent}" if agent is not None else ""
        if _INT.match(token):
            index = int(token)
            if index >= len(names):
                count = f"agent {agent} has {len(names)} {what}s" if agent else f"there are {len(names)} {what}s"
                raise _OutOfRange(f"{what} index {index}{owner} is out of range ({count})")
            return [index]
        if token in names:
            return [names.index(token)]
        options = ", ".join(names) if len(names) <= 12 else f"{len(names)} {what}s"
        expected = f"a {what}{owner} name or index ({options})" + (" or '*'" if allow_star else "")
        raise self.lines.error(line, f"unknown {what}{owner} {token!r}: expected {expected}")

    def joint(self, line: _Line, spec: str, per_agent: tuple[tuple[str, ...], ...], what: str) -> list[int]:
        """Joint actions/observations as flat indices: '*', one flat index, or one component per
        agent (name, index or '*')."""
        tokens = spec.split()
        sizes = [len(names) for names in per_agent]
        total = int(np.prod(sizes))
        if tokens == ["*"]:
            return list(range(total))
        if len(tokens) == 1 and len(per_agent) > 1:
            if not _INT.match(tokens[0]):
                raise self.lines.error(line, f"expected {len(per_agent)} {what}s (one per agent), '*' "
                                             f"or a joint {what} index, got {spec!r}")
            index = int(tokens[0])
            if index >= total:
                raise _OutOfRange(f"joint {what} index {index} is out of range (there are {total})")
            return [index]
        if len(tokens) != len(per_agent):
            raise self.lines.error(line, f"expected {len(per_agent)} {what}s (one per agent), '*' or a "
                                         f"joint {what} index, got {len(tokens)} in {spec!r}")
        components = []
        for agent, (token, names) in enumerate(zip(tokens, per_agent), start=1):
            components.append(self.resolve(line, token, names, what, agent=agent))
        strides = np.cumprod([1] + sizes[::-1])[:-1][::-1]
        return [int(np.dot(combo, strides)) for combo in itertools.product(*components)]

    # --------------------------------------------------------------- numbers
    def number(self, line: _Line, token: str, what: str) -> float:
        try:
            value = float(token)
        except ValueError:
            raise self.lines.error(line, f"expected {what}, got {token!r}") from None
        if not math.isfinite(value):
            raise self.lines.error(line, f"expected {what} (a finite number), got {token!r}")
        return value

    def probability(self, line: _Line, token: str) -> float:
        value = self.number(line, token.strip(), "a probability")
        if self.strict and not 0.0 <= value <= 1.0:
            raise DpomdpProbabilityError(f"probability {value} is outside [0, 1]", line.number,
                                         self.lines.source)
        return value

    def vector(self, line: _Line, size: int, what: str, probabilities: bool = True) -> np.ndarray:
        tokens = line.text.split()
        if tokens == ["uniform"] and probabilities:
            return np.full(size, 1.0 / size)
        if len(tokens) != size:
            raise self.lines.error(line, f"expected {size} {what}, got {len(tokens)} values")
        if probabilities:
            return np.array([self.probability(line, t) for t in tokens])
        return np.array([self.number(line, t, "a number") for t in tokens])

    def row_or_uniform(self, size: int, what: str) -> np.ndarray:
        return self.vector(self.lines.next(f"a row of {what}"), size, what)

    def matrix(self, rows: int, cols: int, what: str, *, allow_identity: bool = False,
               probabilities: bool = True) -> np.ndarray:
        first = self.lines.next(f"{rows} lines of {what}")
        if probabilities and first.text == "uniform":
            return np.full((rows, cols), 1.0 / cols)
        if first.text == "identity":
            if not (probabilities and allow_identity):
                raise self.lines.error(first, f"'identity' needs a square matrix; expected {rows} lines of {what}")
            return np.eye(rows)
        out = [self.vector(first, cols, what, probabilities)]
        while len(out) < rows:
            row = self.lines.next(f"{rows} lines of {what} (got {len(out)})")
            if _ENTRY.match(row.text):
                raise self.lines.error(row, f"expected {rows} lines of {what}, got {len(out)} before this entry")
            out.append(self.vector(row, cols, what, probabilities))
        return np.stack(out)

    # ---------------------------------------------------------- validation
    def check_distributions(self, model: DecPOMDP):
        source = self.lines.source
        total = model.initial.sum()
        if abs(total - 1.0) > PROBABILITY_TOLERANCE:
            raise DpomdpProbabilityError(f"start probabilities sum to {total:.9g}, expected 1 "
                                         f"(tolerance {PROBABILITY_TOLERANCE:g})", None, source)
        for name, table, lines, given in (("transition", model.transitions, self.T_line, "start state"),
                                          ("observation", model.observations, self.O_line, "end state")):
            sums = table.sum(axis=-1)
            bad = np.argwhere(np.abs(sums - 1.0) > PROBABILITY_TOLERANCE)
            if len(bad):
                ja, s = (int(x) for x in bad[0])
                acts = " ".join(model.action_names[i][a] for i, a in enumerate(model.action_components(ja)))
                last = int(lines[ja, s])
                where = f"last written on line {last}" if last else "never written"
                raise DpomdpProbabilityError(
                    f"{name} probabilities for joint action ({acts}) and {given} "
                    f"{model.state_names[s]} sum to {sums[ja, s]:.9g}, expected 1 "
                    f"(tolerance {PROBABILITY_TOLERANCE:g}); {where}"
                    + (f"; {len(bad) - 1} more such rows" if len(bad) > 1 else ""),
                    last or None, source)


def _as_list(index, size: int) -> list[int]:
    return list(range(size)) if isinstance(index, slice) else index


def _index_lists(first, second, third, n_second: int, n_third: int):
    return [first, _as_list(second, n_second), _as_list(third, n_third)]
