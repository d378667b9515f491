"""A nonlinear plant x' = f(x, u) given by equations of the safe expression language.

:class:`Equations` holds the n checked trees of f (in the declared state and input names,
the parameters folded in as numbers) and the trees of their exact partial derivatives
(:mod:`mmctl.core.symbolic`): f, the Jacobians A = df/dx and B = df/du at a point, and the
equilibrium state for a given input (a root of f(., u), scipy's MINPACK ``hybr`` with the exact
Jacobian). The simulated plant that integrates f in the fine-step kernel is
:class:`mmctl.core.plants.EquationsPlant`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mmctl.core.disturbance import Node, Scope, compile_program, parse_expression
from mmctl.core.symbolic import evaluate, evaluate_matrix, jacobian_trees
from mmctl.errors import ExpressionError


@dataclass(frozen=True)
class Equations:
    """f(x, u) of n states and m inputs, its exact Jacobian, with one set of parameters.

    Attributes
    ----------
    states, inputs
        The declared names (the variables of the trees are the states, then the inputs).
    trees
        The n folded trees of f (``("x", k)``: state k for k < n, input k - n after).
    jac
        The n x (n + m) trees of the partial derivatives of f.
    """

    states: tuple[str, ...]
    inputs: tuple[str, ...]
    trees: tuple[Node, ...]
    jac: tuple[tuple[Node, ...], ...]

    @classmethod
    def parse(cls, texts: Sequence[str], states: Sequence[str], inputs: Sequence[str],
              params: Mapping[str, float]) -> Equations:
        """Check the n expressions ``texts`` in the names ``states``, ``inputs`` and
        ``params`` and differentiate them.

        Raises
        ------
        ExpressionError
            Naming the expression (``f[i]: ...``) that uses a name outside the table, or
            anything outside the grammar (no t, no norm(x): f is time-invariant).
        """
        scope = Scope(tuple(states) + tuple(inputs), dict(params))
        trees = []
        for i, text in enumerate(texts):
            try:
                trees.append(parse_expression(text, scope=scope).tree)
            except ExpressionError as exc:
                raise ExpressionError(f"f[{i}]: {exc}") from None
        size = len(states) + len(inputs)
        jac = tuple(tuple(row) for row in jacobian_trees(trees, size))
        return cls(tuple(states), tuple(inputs), tuple(trees), jac)

    @property
    def n(self) -> int:
        return len(self.states)

    @property
    def m(self) -> int:
        return len(self.inputs)

    def _z(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(x, dtype=float), np.asarray(u, dtype=float)])

    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """f(x, u), (n,)."""
        return evaluate(self.trees, self._z(x, u))

    def jacobian(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A = df/dx (n, n) and B = df/du (n, m) at (x, u): the linearisation in deviation
        variables x - x_op, u - u_op (NaN where a derivative is undefined at the point)."""
        J = evaluate_matrix(self.jac, self._z(x, u))
        return J[:, :self.n], J[:, self.n:]

    def equilibrium(self, u: np.ndarray, x_guess: np.ndarray) -> tuple[np.ndarray, bool, str]:
        """The state x with f(x, u) = 0 nearest (by Powell's hybrid method from) ``x_guess``.

        Returns
        -------
        x : ndarray
            The solver's last iterate.
        ok : bool
            Whether it converged to a finite root.
        message : str
            The solver's message.
        """
        from scipy.optimize import root  # lazy: scipy.optimize is heavy to import

        u = np.asarray(u, dtype=float)

        def fun(x: np.ndarray) -> np.ndarray:
            return self.f(x, u)

        def jac(x: np.ndarray) -> np.ndarray:
            return self.jacobian(x, u)[0]

        with np.errstate(all="ignore"):
            sol = root(fun, np.asarray(x_guess, dtype=float), jac=jac, method="hybr",
                       options={"xtol": 1e-13})
        x = np.asarray(sol.x, dtype=float)
        ok = bool(sol.success) and bool(np.all(np.isfinite(x))) and \
            bool(np.all(np.isfinite(self.f(x, u))))
        return x, ok, str(sol.message)

    def program(self):
        """The stack-machine code of f (:class:`~mmctl.core.disturbance.Program`; its
        variables are the states, then the inputs)."""
        return compile_program(list(self.trees))
