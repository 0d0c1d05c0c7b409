"""Explicit SIMD vectors for the Numba kernels: one vector type and the operations they use.

Numba has no vector types, and its loop vectoriser leaves short loops across pouches as
scalar code (measured here: a sparse ESN step across 8 pouches ran at scalar speed). So
the kernels say what each vector instruction is: a :class:`Vector` is LLVM's
``<LANES x float|double>``, and the operations below are single IR instructions with
IEEE semantics and no fast-math flags. Every lane therefore gets exactly the arithmetic a
scalar would: a pouch's bits do not depend on the lane it runs in, nor on its neighbours.

Each operation also takes plain scalars (``fma``, ``splat``, ``select_lt``, ``vmin``,
``vmax``), so a kernel's arithmetic can be written once and used for vectors and for the
scalar tail of a loop alike.
"""

from __future__ import annotations

import operator

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.core.datamodel import models
from numba.extending import intrinsic, overload, register_model

__all__ = [
    "LANES",
    "Vector",
    "fma",
    "gather",
    "hmax",
    "hmin",
    "lane",
    "load",
    "load_as",
    "select_lt",
    "shift_exponent",
    "splat",
    "store",
    "vmax",
    "vmin",
]

LANES = 8
"""Lanes of a vector: one AVX2 register of float32, two of float64."""


_FLOATS = (types.float32, types.float64)


class Vector(types.Type):
    """LANES floats of one dtype, held in registers."""

    def __init__(self, dtype: types.Float) -> None:
        self.dtype = dtype
        super().__init__(name=f"Vector({dtype} x {LANES})")


@register_model(Vector)
class _VectorModel(models.PrimitiveModel):
    def __init__(self, dmm, fe_type):
        element = dmm.lookup(fe_type.dtype).get_value_type()
        super().__init__(dmm, fe_type, ir.VectorType(element, LANES))


_I32 = ir.IntType(32)


def _vector_of(t) -> Vector | None:
    """The vector type of an array's, a vector's or a float's dtype (None for anything else)."""
    dtype = getattr(t, "dtype", t)
    return Vector(dtype) if dtype in _FLOATS else None


def _is_float(t) -> bool:
    return t in _FLOATS


def _address(context, builder, array_type, array, index):
    a = context.make_array(array_type)(context, builder, array)
    return builder.gep(a.data, [index])


def _align(context, dtype) -> int:
    return context.get_abi_sizeof(context.get_value_type(dtype))


@intrinsic
def load(typingctx, array, index):
    """``array.flat[index : index + LANES]`` (a C-contiguous float array; not bounds-checked)."""
    if not (isinstance(array, types.Array) and array.layout == "C" and _is_float(array.dtype)):
        return None
    vt = Vector(array.dtype)

    def codegen(context, builder, sig, args):
        ptr = _address(context, builder, sig.args[0], args[0], args[1])
        ptr = builder.bitcast(ptr, context.get_value_type(vt).as_pointer())
        return builder.load(ptr, align=_align(context, vt.dtype))

    return vt(array, types.intp), codegen


@intrinsic
def load_as(typingctx, array, index, like):
    """:func:`load`, converted to the dtype of ``like`` (a vector or an array): exactly, from
    float32 to float64 (the other way rounds)."""
    vt = _vector_of(like)
    if not (isinstance(array, types.Array) and array.layout == "C" and _is_float(array.dtype)
            and vt is not None):  # fmt: skip
        return None
    src = Vector(array.dtype)

    def codegen(context, builder, sig, args):
        ptr = _address(context, builder, sig.args[0], args[0], args[1])
        ptr = builder.bitcast(ptr, context.get_value_type(src).as_pointer())
        v = builder.load(ptr, align=_align(context, src.dtype))
        if src.dtype == vt.dtype:
            return v
        to = context.get_value_type(vt)
        return builder.fpext(v, to) if src.dtype == types.float32 else builder.fptrunc(v, to)

    return vt(array, types.intp, like), codegen


@intrinsic
def store(typingctx, array, index, v):
    """``array.flat[index : index + LANES] = v`` (not bounds-checked)."""
    if not (isinstance(v, Vector) and isinstance(array, types.Array) and array.layout == "C"
            and array.dtype == v.dtype):  # fmt: skip
        return None

    def codegen(context, builder, sig, args):
        ptr = _address(context, builder, sig.args[0], args[0], args[1])
        ptr = builder.bitcast(ptr, context.get_value_type(sig.args[2]).as_pointer())
        builder.store(args[2], ptr, align=_align(context, v.dtype))
        return context.get_dummy_value()

    return types.void(array, types.intp, v), codegen


@intrinsic
def gather(typingctx, array, indices, offset):
    """The vector ``array.flat[indices[offset + j]]`` for j < LANES (not bounds-checked)."""
    if not (isinstance(array, types.Array) and _is_float(array.dtype)
            and isinstance(indices, types.Array)
            and isinstance(indices.dtype, types.Integer)):  # fmt: skip
        return None
    vt = Vector(array.dtype)

    def codegen(context, builder, sig, args):
        a = context.make_array(sig.args[0])(context, builder, args[0])
        idx = context.make_array(sig.args[1])(context, builder, args[1])
        intp = context.get_value_type(types.intp)
        v = ir.Constant(context.get_value_type(vt), ir.Undefined)
        for j in range(LANES):
            k = builder.load(builder.gep(idx.data, [builder.add(args[2], ir.Constant(intp, j))]))
            k = builder.sext(k, intp) if k.type.width < intp.width else k
            x = builder.load(builder.gep(a.data, [k]))
            v = builder.insert_element(v, x, ir.Constant(_I32, j))
        return v

    return vt(array, indices, types.intp), codegen


@intrinsic
def splat(typingctx, x, like):
    """x in ``like``'s type: every lane of a vector (``like`` a vector or an array: its dtype's
    vector), or a scalar of ``like``'s float type."""
    if not isinstance(x, (types.Float, types.Integer)):
        return None
    if isinstance(like, (Vector, types.Array)):
        vt = _vector_of(like)
        if vt is None:
            return None

        def codegen(context, builder, sig, args):
            value = context.cast(builder, args[0], sig.args[0], vt.dtype)
            ll = context.get_value_type(vt)
            v = builder.insert_element(ir.Constant(ll, ir.Undefined), value, ir.Constant(_I32, 0))
            zeros = ir.Constant(ir.VectorType(_I32, LANES), None)
            return builder.shuffle_vector(v, ir.Constant(ll, ir.Undefined), zeros)

        return vt(x, like), codegen
    if _is_float(like):

        def codegen(context, builder, sig, args):
            return context.cast(builder, args[0], sig.args[0], like)

        return like(x, like), codegen
    return None


@intrinsic
def lane(typingctx, v, i):
    """Lane i of a vector, as a scalar."""
    if not isinstance(v, Vector):
        return None

    def codegen(context, builder, sig, args):
        return builder.extract_element(args[0], builder.trunc(args[1], _I32))

    return v.dtype(v, types.intp), codegen


def _same(*ts) -> bool:
    return all(t == ts[0] for t in ts) and (isinstance(ts[0], Vector) or _is_float(ts[0]))


@intrinsic
def fma(typingctx, a, b, c):
    """a · b + c rounded once (``llvm.fma``), for vectors or scalars of one float type."""
    if not _same(a, b, c):
        return None

    def codegen(context, builder, sig, args):
        ll = context.get_value_type(a)
        dtype = a.dtype if isinstance(a, Vector) else a
        name = "f32" if dtype == types.float32 else "f64"
        if isinstance(a, Vector):
            name = f"v{LANES}{name}"
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ll, [ll] * 3), f"llvm.fma.{name}"
        )
        return builder.call(fn, args)

    return a(a, b, c), codegen


@intrinsic
def select_lt(typingctx, a, b, x, y):
    """x where a < b, else y, lane by lane (vectors or scalars of one float type)."""
    if not _same(a, b, x, y):
        return None

    def codegen(context, builder, sig, args):
        return builder.select(builder.fcmp_ordered("<", args[0], args[1]), args[2], args[3])

    return a(a, b, x, y), codegen


@intrinsic
def shift_exponent(typingctx, t):
    """The float whose bits are t's shifted left by the mantissa's width (23 or 52): for
    t = k + bias + 2^width, an integer k + bias in t's mantissa, that is 2^k."""
    if not (isinstance(t, Vector) or _is_float(t)):
        return None

    def codegen(context, builder, sig, args):
        dtype = t.dtype if isinstance(t, Vector) else t
        width = 23 if dtype == types.float32 else 52
        bits = ir.IntType(32 if dtype == types.float32 else 64)
        ity = ir.VectorType(bits, LANES) if isinstance(t, Vector) else bits
        shift = ir.Constant(ity, [ir.Constant(bits, width)] * LANES if isinstance(t, Vector)
                            else width)  # fmt: skip
        shifted = builder.shl(builder.bitcast(args[0], ity), shift)
        return builder.bitcast(shifted, args[0].type)

    return t(t), codegen


def _pick(pred: str):
    @intrinsic
    def pick(typingctx, a, b):
        if not _same(a, b):
            return None

        def codegen(context, builder, sig, args):
            return builder.select(builder.fcmp_ordered(pred, args[0], args[1]), args[0], args[1])

        return a(a, b), codegen

    return pick


vmin = _pick("<")
"""The smaller of a and b, lane by lane (exact; the kernels never hold NaN)."""
vmax = _pick(">")
"""The larger of a and b, lane by lane."""


def _horizontal(pred: str):
    @intrinsic
    def reduce(typingctx, v):
        if not isinstance(v, Vector):
            return None

        def codegen(context, builder, sig, args):
            best = builder.extract_element(args[0], ir.Constant(_I32, 0))
            for j in range(1, LANES):
                x = builder.extract_element(args[0], ir.Constant(_I32, j))
                best = builder.select(builder.fcmp_ordered(pred, x, best), x, best)
            return best

        return v.dtype(v), codegen

    return reduce


hmin = _horizontal("<")
"""The smallest lane of a vector."""
hmax = _horizontal(">")
"""The largest lane of a vector."""


def _arithmetic(op, instruction: str) -> None:
    @intrinsic
    def apply(typingctx, a, b):
        if not (isinstance(a, Vector) and a == b):
            return None

        def codegen(context, builder, sig, args):
            return getattr(builder, instruction)(*args)

        return a(a, b), codegen

    @overload(op)
    def _vector_op(a, b):
        if isinstance(a, Vector) and a == b:
            return lambda a, b: apply(a, b)
        return None


for _op, _instruction in ((operator.add, "fadd"), (operator.sub, "fsub"),
                          (operator.mul, "fmul"), (operator.truediv, "fdiv")):  # fmt: skip
    _arithmetic(_op, _instruction)
