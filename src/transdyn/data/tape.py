"""A small compiler for batched arithmetic on per-component arrays.

Two parts, neither of which knows what is computed with them:

* The entry algebra: vectors are 3-tuples and matrices 3x3 nested tuples of
  entries; an entry is a Python float (a constant: folded away here when it is
  0 or +-1, before numpy sees it) or a batched value (a (B,) array, or a
  Symbol while a program is recorded). Batched values are never modified in
  place.
* Recorded programs: walking the algebra costs thousands of Python calls per
  evaluation. Which numpy calls it issues depends only on the constants, so it
  runs once on Symbols, recording the flat list of calls (a Program), which
  each later evaluation replays; ``recorded`` caches one program per distinct
  set of constants.

transdyn.data.robot builds the finger's dynamics on top of this.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


# ---- the entry algebra -------------------------------------------------------------

def is_const(x) -> bool:
    return isinstance(x, float)


def mul(a, b):
    for x, y in ((a, b), (b, a)):
        if is_const(x):
            if x == 0.0:
                return 0.0
            if x == 1.0:
                return y
            if x == -1.0:
                return -y
    return a * b


def add(a, b):
    if is_const(b) and b == 0.0:
        return a
    if is_const(a) and a == 0.0:
        return b
    return a + b


def sub(a, b):
    if is_const(b) and b == 0.0:
        return a
    if is_const(a) and a == 0.0:
        return -b
    return a - b


def add_all(terms):
    """Sum of entries: the constants first (no numpy call), then the rest."""
    const, total = 0.0, None
    for t in terms:
        if is_const(t):
            const += t
        else:
            total = t if total is None else total + t
    return const if total is None else add(total, const)


def dot(a, b):
    return add_all([mul(x, y) for x, y in zip(a, b)])


def scale(v, s):
    return tuple(mul(x, s) for x in v)


def vsum(*vectors):
    return tuple(add_all(parts) for parts in zip(*vectors))


def cross(a, b):
    return (
        sub(mul(a[1], b[2]), mul(a[2], b[1])),
        sub(mul(a[2], b[0]), mul(a[0], b[2])),
        sub(mul(a[0], b[1]), mul(a[1], b[0])),
    )


def mv(r, v):
    """Matrix entries @ vector."""
    return tuple(dot(row, v) for row in r)


def mtv(r, v):
    """transpose(matrix entries) @ vector."""
    return tuple(dot(col, v) for col in zip(*r))


ZERO = (0.0, 0.0, 0.0)



# ---- recorded programs --------------------------------------------------------------
#
# Walking the entry algebra above costs thousands of Python calls per
# evaluation, more than the numpy calls it issues when B is in the tens or
# hundreds. But which calls it issues depends only on the constants (the chain
# and the parameters), so it runs once on `Symbol`s, recording a `Program`:
# the flat list of numpy calls, which each later evaluation just replays.


def _recorded_operator(ufunc, reflected: bool = False):
    """The Symbol method recording ``ufunc(self, other)`` (or, reflected, ``ufunc(other, self)``)."""
    if reflected:
        return lambda self, other: self.tape.record(ufunc, other, self)
    return lambda self, other: self.tape.record(ufunc, self, other)


class Symbol:
    """Stands for a (B,) array while a `Tape` records; arithmetic records."""

    __slots__ = ("tape", "index")
    __array_ufunc__ = None  # a numpy scalar operand defers to the methods below

    def __init__(self, tape: "Tape", index: int):
        self.tape, self.index = tape, index

    __add__, __radd__ = _recorded_operator(np.add), _recorded_operator(np.add, reflected=True)
    __sub__, __rsub__ = _recorded_operator(np.subtract), _recorded_operator(np.subtract, reflected=True)
    __mul__, __rmul__ = _recorded_operator(np.multiply), _recorded_operator(np.multiply, reflected=True)
    __truediv__, __rtruediv__ = _recorded_operator(np.divide), _recorded_operator(np.divide, reflected=True)

    def __neg__(self):
        return self.tape.record(np.multiply, -1.0, self)  # exact, like negation


class Tape:
    """Records binary numpy calls on values numbered in order of creation.

    While recording it reuses a call already recorded (common
    subexpressions) and removes negations where an identity allows; both are
    exact in IEEE arithmetic (+ and * commute, rounding is symmetric under
    negation), so the program computes bit for bit what the algebra asks."""

    def __init__(self):
        self.n_values = 0
        self.inputs: list = []  # value numbers, in argument order
        self.constants: dict = {}  # float.hex -> value number
        self.constant_value: dict = {}  # value number -> float
        self.ops: list = []  # (out, ufunc, a, b), in value numbers
        self.seen: dict = {}  # (ufunc, a, b) -> out
        self.defs: dict = {}  # out -> (ufunc, a, b)

    def _new(self) -> int:
        self.n_values += 1
        return self.n_values - 1

    def input(self, n: int) -> tuple:
        """n new inputs, to be passed to the program in this order."""
        numbers = [self._new() for _ in range(n)]
        self.inputs += numbers
        return tuple(Symbol(self, i) for i in numbers)

    def _number(self, x) -> int:
        if isinstance(x, Symbol):
            return x.index
        x = float(x)
        if x.hex() not in self.constants:
            number = self._new()
            self.constants[x.hex()], self.constant_value[number] = number, x
        return self.constants[x.hex()]

    def _negated(self, number):
        """y when value `number` was recorded as -1.0 * y, else None."""
        op = self.defs.get(number)
        if op and op[0] is np.multiply and self.constant_value.get(op[1]) == -1.0:
            return op[2]
        return None

    def _simplify(self, ufunc, a, b):
        """An equivalent, cheaper call, or the value number it reduces to."""
        neg_a, neg_b = self._negated(a), self._negated(b)
        if ufunc is np.add and neg_b is not None:
            return np.subtract, a, neg_b  # a + (-y) = a - y
        if ufunc is np.add and neg_a is not None:
            return np.subtract, b, neg_a
        if ufunc is np.subtract and neg_b is not None:
            return np.add, a, neg_b  # a - (-y) = a + y
        if ufunc is np.multiply and a in self.constant_value:
            c, inner = self.constant_value[a], self.defs.get(b)
            if neg_b is not None:  # c (-y) = (-c) y
                return neg_b if c == -1.0 else (np.multiply, self._number(-c), neg_b)
            if c == -1.0 and inner and inner[0] is np.subtract:
                return np.subtract, inner[2], inner[1]  # -(x - y) = y - x
            if c == -1.0 and inner and inner[0] is np.multiply and inner[1] in self.constant_value:
                return np.multiply, self._number(-self.constant_value[inner[1]]), inner[2]
        if ufunc is np.multiply and (neg_a is not None or neg_b is not None):
            # x (-y) = -(x y): the negation then usually merges into a sum
            x, y = (neg_a, b) if neg_a is not None else (a, neg_b)
            return (-self.record(np.multiply, Symbol(self, x), Symbol(self, y))).index
        return ufunc, a, b

    def _ordered(self, ufunc, a, b):
        """One order for commuting operands (constants first): finds repeats."""
        if ufunc in (np.add, np.multiply):
            key = lambda x: (x not in self.constant_value, x)  # noqa: E731
            if key(b) < key(a):
                a, b = b, a
        return ufunc, a, b

    def record(self, ufunc, a, b) -> Symbol:
        call = self._ordered(ufunc, self._number(a), self._number(b))
        while (simpler := self._simplify(*call)) != call:
            if not isinstance(simpler, tuple):
                return Symbol(self, simpler)  # reduced to an existing value
            call = self._ordered(*simpler)
        if call not in self.seen:
            out = self._new()
            self.ops.append((out,) + call)
            self.seen[call], self.defs[out] = out, call
        return Symbol(self, self.seen[call])

    def program(self, outputs) -> "Program":
        return Program(self, outputs)


class Program:
    """A recorded tape, ready to replay into caller-given output arrays.

    Calls no output needs are dropped; the call computing an output writes
    straight into its output array (no copy afterwards); and registers are
    reused, so that an array is released (overwritten) after its last use,
    which keeps the working set small at large B.

    Register layout: inputs, outputs, one None (the `out` argument of calls
    that allocate), constants, then temporaries."""

    def __init__(self, tape: Tape, outputs):
        self.n_inputs, self.n_outputs = len(tape.inputs), len(outputs)
        ops = self._live_ops(tape.ops, outputs)
        computed = {op[0] for op in ops}
        self.direct = {}  # value number -> the output it is written into
        for k, o in enumerate(outputs):
            if isinstance(o, Symbol) and o.index in computed and o.index not in self.direct:
                self.direct[o.index] = k
        self.no_out = self.n_inputs + self.n_outputs
        # constants as 0-d arrays: numpy takes those faster than Python floats
        constants = [np.array(v) for v in tape.constant_value.values()]
        self.template = [None] * (self.no_out + 1) + constants
        fixed = tape.inputs + [None] * (self.n_outputs + 1) + list(tape.constant_value)
        register = {number: r for r, number in enumerate(fixed) if number is not None}
        self.ops = self._allocate(ops, register, keep=set(self.direct))
        # outputs not written by a call: inputs, constants, repeated values
        self.copies = [
            (k, (True, register[o.index]) if isinstance(o, Symbol) else (False, o))
            for k, o in enumerate(outputs)
            if not (isinstance(o, Symbol) and self.direct.get(o.index) == k)
        ]

    @staticmethod
    def _live_ops(ops, outputs) -> list:
        """The recorded calls that some output needs, in order."""
        wanted = {o.index for o in outputs if isinstance(o, Symbol)}
        live = []
        for op in reversed(ops):
            if op[0] in wanted:
                wanted.update(op[2:])
                live.append(op)
        return live[::-1]

    def _allocate(self, ops, register: dict, keep: set) -> list:
        """Give each computed value a register, reusing those of temporaries
        past their last use: -> (register, ufunc, a, b, out) per call."""
        last_use = {}
        for step, (_, _, a, b) in enumerate(ops):
            last_use[a] = last_use[b] = step
        first_temp = len(self.template)
        free, program = [], []
        for step, (out, ufunc, a, b) in enumerate(ops):
            args = register[a], register[b]
            for v in {a, b}:
                if last_use[v] == step and v not in keep and register[v] >= first_temp:
                    free.append(register[v])
            if free:
                register[out] = free.pop()
            else:
                register[out] = len(self.template)
                self.template.append(None)
            target = self.n_inputs + self.direct[out] if out in self.direct else self.no_out
            program.append((register[out], ufunc) + args + (target,))
        return program

    def __call__(self, inputs, outputs, zeroed: bool = False) -> None:
        """Evaluate on `inputs` (B,) arrays, writing into `outputs` (B,) arrays
        (already zero where the program's output is a constant 0 if `zeroed`)."""
        assert len(inputs) == self.n_inputs and len(outputs) == self.n_outputs
        regs = self.template.copy()
        regs[: self.n_inputs] = inputs
        regs[self.n_inputs: self.no_out] = outputs
        for r, ufunc, a, b, out in self.ops:
            regs[r] = ufunc(regs[a], regs[b], regs[out])
        for k, (is_register, v) in self.copies:
            if is_register or not (zeroed and v == 0.0):
                outputs[k][...] = regs[v] if is_register else v


@lru_cache(maxsize=32)
def recorded(build, *constants) -> Program:
    """The program `build(tape, *constants)` records, once per distinct
    (hashable) constants: the callers reuse one parameter set for thousands of
    steps, so recording is paid once."""
    tape = Tape()
    return tape.program(build(tape, *constants))
