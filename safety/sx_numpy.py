"""A casadi SX function evaluated by numpy, instruction by instruction, over many points at once.

Why: the plan certificate evaluates the 14 Jacobian entries E(v) (:mod:`shieldkit.safety.
lipschitz`) at every node of its search, thousands of calls of 10²–10⁴ points each.  casadi's
mapped SX virtual machine runs the ~180 instructions point by point and its result comes back
through a Python list (``DM.full()``); numpy runs each instruction once over all the points.

The result is the same float64 values as casadi's, bit for bit: the program is casadi's own
instruction list (same operations, same order, same constants), and every operation is either
correctly rounded in both (+, −, ×, ÷, x·x, x + x, −x) or the same libm call (sin, cos; numpy's
float64 sin/cos call libm on CPUs without AVX-512, where a SIMD version could differ in the last
bit — the certificate does not depend on it: the float J entries are stated, FP_FLOOR covers
them).  An instruction outside that set refuses (:class:`NotImplementedError`) at compile time.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

_BINARY = {ca.OP_ADD: np.add, ca.OP_SUB: np.subtract, ca.OP_MUL: np.multiply, ca.OP_DIV: np.divide}
_UNARY = {ca.OP_NEG: np.negative, ca.OP_SIN: np.sin, ca.OP_COS: np.cos}


class SXProgram:
    """``fn`` (one dense vector input of n_in entries, one dense vector output of n_out) as a
    numpy program; ``self(V (N, n_in)) -> (N, n_out)`` equals ``fn.map(N)(V.T).full().T``."""

    def __init__(self, fn: ca.Function):
        if fn.n_in() != 1 or fn.n_out() != 1 or not fn.sparsity_in(0).is_dense() or not fn.sparsity_out(0).is_dense():
            raise NotImplementedError("SXProgram: one dense input and one dense output only")
        self.n_in, self.n_out, self.n_work = fn.nnz_in(0), fn.nnz_out(0), fn.sz_w()
        prog = []
        for k in range(fn.n_instructions()):
            op, o, i = fn.instruction_id(k), fn.instruction_output(k), fn.instruction_input(k)
            if op == ca.OP_INPUT:
                prog.append(("in", o[0], i[1]))
            elif op == ca.OP_OUTPUT:
                prog.append(("out", o[1], i[0]))
            elif op == ca.OP_CONST:
                prog.append(("const", o[0], float(fn.instruction_constant(k))))
            elif op in _BINARY:
                prog.append((_BINARY[op], o[0], i[0], i[1]))
            elif op == ca.OP_SQ:  # casadi: x * x
                prog.append((np.multiply, o[0], i[0], i[0]))
            elif op == ca.OP_TWICE:  # casadi: x + x (exact, as 2 x)
                prog.append((np.add, o[0], i[0], i[0]))
            elif op in _UNARY:
                prog.append((_UNARY[op], o[0], i[0]))
            else:
                raise NotImplementedError(f"SXProgram: casadi operation {op} is not translated")
        self.prog = prog

    def __call__(self, V: np.ndarray) -> np.ndarray:
        A = np.ascontiguousarray(np.asarray(V, float).T)  # (n_in, N): one contiguous row per input
        N = A.shape[1]
        w = np.empty((self.n_work, N))
        out = np.zeros((self.n_out, N))
        for ins in self.prog:
            kind = ins[0]
            if kind == "in":
                w[ins[1]] = A[ins[2]]
            elif kind == "out":
                out[ins[1]] = w[ins[2]]
            elif kind == "const":
                w[ins[1]] = ins[2]
            elif len(ins) == 4:
                kind(w[ins[2]], w[ins[3]], out=w[ins[1]])
            else:
                kind(w[ins[2]], out=w[ins[1]])
        return out.T
