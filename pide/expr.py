"""Safe arithmetic expressions over numpy, for functions written in scenario files.

A scenario writes ``c``, ``f``, ``tau`` and ``x0`` as text such as
``"3 + 0.5*cos(5*arccos(s))"``. The text is parsed with :mod:`ast` and only a
whitelist of node types, names and numpy functions is accepted; it is never
passed to :func:`eval`. The result is a vectorised callable.
"""

from __future__ import annotations

import ast
import operator
from collections.abc import Callable, Sequence
from typing import Any, cast

import numpy as np

from pide.errors import InputError, quote

#: longest expression accepted [characters]; scenario functions are one line of math
MAX_LENGTH = 2000
#: deepest expression tree accepted (nesting of operators and calls)
MAX_DEPTH = 64

#: numpy functions an expression may call, by the name it uses.
FUNCTIONS: dict[str, Callable[..., np.ndarray]] = {
    "sin": np.sin, "cos": np.cos, "tan": np.tan,
    "arcsin": np.arcsin, "arccos": np.arccos, "arctan": np.arctan, "arctan2": np.arctan2,
    "asin": np.arcsin, "acos": np.arccos, "atan": np.arctan,
    "sinh": np.sinh, "cosh": np.cosh, "tanh": np.tanh,
    "exp": np.exp, "log": np.log, "log10": np.log10, "sqrt": np.sqrt,
    "abs": np.abs, "sign": np.sign, "minimum": np.minimum, "maximum": np.maximum,
    "min": np.minimum, "max": np.maximum, "where": np.where, "clip": np.clip,
    "heaviside": np.heaviside,
}
#: (fewest, most) arguments of each function
ARITY: dict[str, tuple[int, int]] = {name: (1, 1) for name in FUNCTIONS}
ARITY.update({"arctan2": (2, 2), "minimum": (2, 2), "maximum": (2, 2), "min": (2, 2), "max": (2, 2),
              "where": (3, 3), "clip": (3, 3), "heaviside": (2, 2)})
#: named constants.
CONSTANTS: dict[str, float] = {"pi": float(np.pi), "e": float(np.e)}

_BINOPS = {
    ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
    ast.Div: operator.truediv, ast.Pow: operator.pow, ast.Mod: operator.mod,
}
_UNARY: dict[type[ast.unaryop], Callable[[Any], Any]] = {ast.UAdd: operator.pos, ast.USub: operator.neg}
_COMPARE = {
    ast.Lt: np.less, ast.LtE: np.less_equal, ast.Gt: np.greater,
    ast.GtE: np.greater_equal, ast.Eq: np.equal, ast.NotEq: np.not_equal,
}


#: what a forbidden syntax element is called in messages (the keyword a user typed, not an AST node name)
_SYNTAX_NAMES = {
    "Lambda": "'lambda'", "IfExp": "'if ... else'", "Attribute": "attribute access ('.')",
    "Subscript": "indexing ('[...]')", "List": "lists", "Tuple": "tuples", "Dict": "dicts", "Set": "sets",
    "ListComp": "comprehensions", "SetComp": "comprehensions", "DictComp": "comprehensions",
    "GeneratorExp": "comprehensions", "Starred": "'*' unpacking", "NamedExpr": "':='", "Await": "'await'",
    "Yield": "'yield'", "YieldFrom": "'yield'", "JoinedStr": "f-strings", "BoolOp": "'and'/'or'",
    "Slice": "slices",
}


class ExpressionError(InputError):
    """An expression is not valid in the scenario language; the message says why and where."""


class Expression:
    """A parsed expression in the variables ``variables``.

    Parameters
    ----------
    text : str
        The expression, e.g. ``"5*cos(2*pi*s) + 5*sin(2*pi*q)"``.
    variables : sequence of str
        Names of the free variables, in call order (``("s",)`` or ``("s", "q")``).
    name : str
        What the expression defines (``"tau"``), used in error messages.

    Calling the object with arrays broadcasts like numpy and always returns a float64
    array of the broadcast shape (a constant expression is broadcast too).
    """

    def __init__(self, text: str, variables: Sequence[str] = ("s",), name: str = "expression"):
        if not isinstance(text, str) or not text.strip():
            raise ExpressionError(f"{name}: expected a non-empty expression string, got {text!r}")
        self.text = text.strip()
        self.variables = tuple(variables)
        self.name = name
        if len(self.text) > MAX_LENGTH:
            raise ExpressionError(f"{name}: expression {quote(self.text)} is longer than the limit of "
                                  f"{MAX_LENGTH} characters")
        try:
            tree = ast.parse(self.text, mode="eval")
        except SyntaxError as exc:
            raise ExpressionError(f"{name}: syntax error in {quote(self.text)} at column {exc.offset}: "
                                  f"{exc.msg}") from None
        except (RecursionError, MemoryError):
            raise ExpressionError(f"{name}: expression {quote(self.text)} is more than {MAX_DEPTH} levels deep "
                                  f"(nested or chained operators and calls; limit {MAX_DEPTH})") from None
        depth = _depth(tree.body)
        if depth > MAX_DEPTH:
            raise ExpressionError(f"{name}: expression {quote(self.text)} is more than {MAX_DEPTH} levels deep "
                                  f"(nested or chained operators and calls; limit {MAX_DEPTH})")
        self._check(tree.body)
        self._tree = tree.body

    def _fail(self, node: ast.AST, why: str) -> ExpressionError:
        col = getattr(node, "col_offset", 0) + 1
        return ExpressionError(f"{self.name}: {why} in {quote(self.text)} at column {col}")

    def _check(self, node: ast.AST) -> None:
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                raise self._fail(node, f"only numbers are allowed as constants, not {quote(repr(node.value), 40)}")
            try:
                float(node.value)
            except OverflowError:
                raise self._fail(node, f"the number {quote(str(node.value), 40)} is too large") from None
        elif isinstance(node, ast.Name):
            if node.id not in self.variables and node.id not in CONSTANTS:
                allowed = ", ".join(self.variables + tuple(CONSTANTS))
                raise self._fail(node, f"unknown name {node.id!r} (allowed: {allowed})")
        elif isinstance(node, ast.BinOp):
            if type(node.op) not in _BINOPS:
                raise self._fail(node, f"operator {type(node.op).__name__} is not allowed")
            self._check(node.left)
            self._check(node.right)
        elif isinstance(node, ast.UnaryOp):
            if type(node.op) not in _UNARY:
                raise self._fail(node, f"operator {type(node.op).__name__} is not allowed")
            self._check(node.operand)
        elif isinstance(node, ast.Compare):
            if len(node.ops) != 1 or type(node.ops[0]) not in _COMPARE:
                raise self._fail(node, "only single comparisons (<, <=, >, >=, ==, !=) are allowed")
            self._check(node.left)
            self._check(node.comparators[0])
        elif isinstance(node, ast.Call):
            if not isinstance(node.func, (ast.Name, ast.Attribute)):
                self._check(node.func)  # e.g. (lambda: 1)(): report the lambda itself
            if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
                fname = node.func.id if isinstance(node.func, ast.Name) else _source(node.func)
                raise self._fail(node, f"function {fname!r} is not allowed (allowed: {', '.join(sorted(FUNCTIONS))})")
            if node.keywords:
                raise self._fail(node, "keyword arguments are not allowed")
            lo, hi = ARITY[node.func.id]
            if not lo <= len(node.args) <= hi:
                want = str(lo) if lo == hi else f"{lo} to {hi}"
                raise self._fail(node, f"{node.func.id}() takes {want} argument(s), got {len(node.args)}")
            for arg in node.args:
                self._check(arg)
        else:
            what = _SYNTAX_NAMES.get(type(node).__name__, f"the syntax {_source(node)!r}")
            raise self._fail(node, f"{what} is not allowed")

    def _eval(self, node: ast.AST, env: dict[str, np.ndarray]):
        if isinstance(node, ast.Constant):
            # numpy scalars: 1/0 gives inf and 9**9**9 overflows to inf (reported by the finiteness checks)
            # instead of raising ZeroDivisionError / OverflowError or computing a huge Python integer
            return np.float64(cast(float, node.value))  # an int or a float: checked at parse time
        if isinstance(node, ast.Name):
            return env[node.id] if node.id in env else CONSTANTS[node.id]
        if isinstance(node, ast.BinOp):
            return _BINOPS[type(node.op)](self._eval(node.left, env), self._eval(node.right, env))
        if isinstance(node, ast.UnaryOp):
            return _UNARY[type(node.op)](self._eval(node.operand, env))
        if isinstance(node, ast.Compare):
            compare = _COMPARE[type(node.ops[0])]
            return compare(self._eval(node.left, env), self._eval(node.comparators[0], env)).astype(float)
        if isinstance(node, ast.Call):
            func = cast(ast.Name, node.func)  # a name in FUNCTIONS: checked at parse time
            return FUNCTIONS[func.id](*(self._eval(a, env) for a in node.args))
        raise AssertionError("unreachable: checked at parse time")  # pragma: no cover

    def __call__(self, *args) -> np.ndarray:
        if len(args) != len(self.variables):
            raise TypeError(f"{self.name} takes {len(self.variables)} argument(s) {self.variables}, got {len(args)}")
        arrays = [np.asarray(a, dtype=float) for a in args]
        env = dict(zip(self.variables, arrays, strict=True))
        with np.errstate(all="ignore"):
            try:
                out = self._eval(self._tree, env)
            except (ArithmeticError, ValueError, TypeError) as exc:
                raise ExpressionError(f"{self.name}: cannot evaluate {quote(self.text)}: {exc}") from None
        shape = np.broadcast_shapes(*(a.shape for a in arrays))
        return np.broadcast_to(np.asarray(out, dtype=float), shape).copy()

    def __repr__(self) -> str:
        return f"Expression({self.text!r}, variables={self.variables!r})"


def _depth(root: ast.AST) -> int:
    """Depth of an expression tree, computed without recursion."""
    deepest, stack = 0, [(root, 1)]
    while stack:
        node, d = stack.pop()
        deepest = max(deepest, d)
        if d <= MAX_DEPTH:
            stack.extend((child, d + 1) for child in ast.iter_child_nodes(node))
    return deepest


def _source(node: ast.AST) -> str:
    """The source text of ``node`` (cut to 40 characters) for a message."""
    try:
        text = ast.unparse(node)
    except Exception:  # pragma: no cover - unparse covers every expression node
        text = type(node).__name__
    return text if len(text) <= 40 else text[:37] + "..."
