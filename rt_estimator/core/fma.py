"""The batched readout Y = X · W_out: one chain of fused multiply-adds per output, in tiles.

Every output is one chain of ``llvm.fma`` over the features in their order, from +0,
whatever the tile that computes it: so a pouch's outputs do not depend on the batch it is
in, bit for bit. That rules out BLAS (its blocking depends on the batch) and LLVM's
reassociation (its partial sums depend on the loop), which is why the tiles are written as
explicit vector IR: Numba has no SIMD types, and its loop vectoriser keeps such
accumulators in memory (measured here, float64: 18 GFLOP/s at best in plain Numba, 37
with the register tiles). A tile is a few pouches × a few output vectors, so each block of
W_out is loaded once per tile of pouches, not once per pouch.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils, errors
from numba.extending import intrinsic

from .simd import LANES

__all__ = [
    "LANE_COLUMNS",
    "TILE_ROWS",
    "lane_readout",
    "readout_rows",
    "readout_rows_parallel",
    "tile_width",
]

_VECTOR_BYTES = 32  # one AVX2 register


_TILES = {8: (4, 3), 4: (6, 2)}
"""(pouches, output vectors) per register tile, by the arithmetic's itemsize: 12
accumulators, plus the W_out vectors and one broadcast, fill the 16 AVX2 registers."""


_MR64, _NV64 = _TILES[8]


_MR32, _NV32 = _TILES[4]


_ROW_VECTORS = 15
"""Vectors per pass for one row: 15 accumulators and the broadcast fill the registers (each
FMA reads W_out from memory); so many chains hide the FMA latency, and 4 horizons × 15
outputs in float64 take one pass over W_out."""


_ROW_VECTORS_MIXED = 12
"""The same when float32 W_out is converted first ("mixed"): the conversions take registers
too (measured here: 15 in one pass spill, and take 1.8× as long as two passes of 8 and 7)."""


def _check_arrays(x, w, y) -> None:
    for a in (x, w, y):
        if not (isinstance(a, types.Array) and a.ndim == 2 and a.layout == "C"):
            raise errors.TypingError(f"the readout takes C-contiguous 2-D arrays, got {a}")
    if x.dtype not in (types.float32, types.float64) or y.dtype != x.dtype:
        raise errors.TypingError("x and y must both be float32 or both float64")
    if w.dtype not in (types.float32, x.dtype):
        raise errors.TypingError("w must be float32 or the dtype of x")


def _emit_tile(context, builder, arg_types, args, rows: int, vecs: int) -> None:
    """The IR of one tile: ``rows`` rows × ``vecs`` vectors of accumulators (see _fma_tile)."""
    xt, wt, yt = arg_types[:3]
    xa, wa, ya = (context.make_array(t)(context, builder, a) for t, a in zip(
        (xt, wt, yt), args[:3], strict=True))  # fmt: skip
    r0, c0 = args[3], args[4]
    at, st = context.get_value_type(xt.dtype), context.get_value_type(wt.dtype)
    lanes = _VECTOR_BYTES // context.get_abi_sizeof(at)
    vty, wvty = ir.VectorType(at, lanes), ir.VectorType(st, lanes)
    suffix = f"v{lanes}{'f64' if xt.dtype == types.float64 else 'f32'}"
    fma = cgutils.get_or_insert_function(
        builder.module, ir.FunctionType(vty, [vty, vty, vty]), f"llvm.fma.{suffix}"
    )
    intp = context.get_value_type(types.intp)
    n_feat = builder.extract_value(xa.shape, 1)
    w_cols = builder.extract_value(wa.shape, 1)
    y_cols = builder.extract_value(ya.shape, 1)
    w_align, a_align = context.get_abi_sizeof(st), context.get_abi_sizeof(at)

    def const(v):
        return ir.Constant(intp, v)

    x_rows = [
        builder.gep(xa.data, [builder.mul(builder.add(r0, const(i)), n_feat)]) for i in range(rows)
    ]
    w_col = builder.gep(wa.data, [c0])
    accs = [[cgutils.alloca_once(builder, vty) for _ in range(vecs)] for _ in range(rows)]
    for row in accs:
        for acc in row:
            builder.store(ir.Constant(vty, None), acc)  # +0.0 in every lane
    i32 = ir.IntType(32)
    splat = ir.Constant(ir.VectorType(i32, lanes), None)
    undef = ir.Constant(vty, ir.Undefined)
    with cgutils.for_range(builder, n_feat) as loop:
        j = loop.index
        w_row = builder.gep(w_col, [builder.mul(j, w_cols)])
        ws = []
        for v in range(vecs):
            ptr = builder.bitcast(builder.gep(w_row, [const(v * lanes)]), wvty.as_pointer())
            wv = builder.load(ptr, align=w_align)
            ws.append(wv if st == at else builder.fpext(wv, vty))
        for i in range(rows):
            xj = builder.load(builder.gep(x_rows[i], [j]))
            xv = builder.shuffle_vector(
                builder.insert_element(undef, xj, ir.Constant(i32, 0)), undef, splat
            )
            for v in range(vecs):
                acc = accs[i][v]
                builder.store(builder.call(fma, [xv, ws[v], builder.load(acc)]), acc)
    for i in range(rows):
        y_row = builder.gep(
            ya.data, [builder.add(builder.mul(builder.add(r0, const(i)), y_cols), c0)]
        )
        for v in range(vecs):
            ptr = builder.bitcast(builder.gep(y_row, [const(v * lanes)]), vty.as_pointer())
            builder.store(builder.load(accs[i][v]), ptr, align=a_align)


@intrinsic(prefer_literal=True)
def _fma_tile(typingctx, x, w, y, r0, c0, mr, nv):
    """y[r0 + i, c0 : c0 + nv·L] ← x[r0 + i] · w[:, c0 : c0 + nv·L] for i < mr, L lanes.

    x (rows, F) and y (rows, K) in the arithmetic's dtype, w (F, K) in it or float32;
    all C-contiguous, and the caller keeps every index in range (nothing is checked).
    Each output is the chain acc ← fma(x[j], w[j, k], acc) for j = 0 … F − 1 from +0,
    so it does not depend on mr, nv or the other rows.
    """
    if not (isinstance(mr, types.IntegerLiteral) and isinstance(nv, types.IntegerLiteral)):
        raise errors.RequireLiteralValue("mr and nv must be literal ints")
    _check_arrays(x, w, y)
    rows, vecs = mr.literal_value, nv.literal_value

    def codegen(context, builder, signature, args):
        _emit_tile(context, builder, signature.args, args, rows, vecs)
        return context.get_dummy_value()

    return types.void(x, w, y, types.intp, types.intp, mr, nv), codegen


@intrinsic
def _fma_row(typingctx, x, w, y, r0, c0, nv):
    """:func:`_fma_tile` for the one row r0 and nv = 1 … ``_ROW_VECTORS`` known at run time
    (a switch over the tiles; any other nv does nothing)."""
    _check_arrays(x, w, y)

    def codegen(context, builder, signature, args):
        end = builder.append_basic_block("row.end")
        switch = builder.switch(args[5], end)
        for vecs in range(1, _ROW_VECTORS + 1):
            block = builder.append_basic_block(f"row.{vecs}")
            switch.add_case(ir.Constant(args[5].type, vecs), block)
            builder.position_at_end(block)
            _emit_tile(context, builder, signature.args, args, 1, vecs)
            builder.branch(end)
        builder.position_at_end(end)
        return context.get_dummy_value()

    return types.void(x, w, y, types.intp, types.intp, types.intp), codegen


@nb.njit(cache=True)
def _tile(x, w, y, p, c):
    """The register tile of x's dtype (:data:`_TILES`) at rows p…, outputs c…."""
    if x.itemsize == 8:
        _fma_tile(x, w, y, p, c, _MR64, _NV64)
    else:
        _fma_tile(x, w, y, p, c, _MR32, _NV32)


@nb.njit(cache=True)
def _tile_shape(x):
    """(rows, outputs) of x's register tile."""
    mr, nv = (_MR64, _NV64) if x.itemsize == 8 else (_MR32, _NV32)
    return mr, nv * _VECTOR_BYTES // x.itemsize


@nb.njit(cache=True)
def _readout_rest(x, w, y, start, n):
    """Rows start … n − 1 (fewer than a tile), one at a time, in as few passes over W_out as
    the registers allow, of even widths (a narrow last pass would wait on FMA latency)."""
    lanes = _VECTOR_BYTES // x.itemsize
    widest = _ROW_VECTORS if w.itemsize == x.itemsize else _ROW_VECTORS_MIXED
    for p in range(start, n):
        left, c = w.shape[1] // lanes, 0
        passes = -(-left // widest)
        while left > 0:
            nv = -(-left // passes)
            _fma_row(x, w, y, p, c, nv)
            c, left, passes = c + nv * lanes, left - nv, passes - 1


@nb.njit(cache=True)
def readout_rows(x, w, y, n):
    """y[:n] ← x[:n] · w: one block of outputs for every tile of rows, then the next block
    (the block of w stays in L2); then the rows left. w's columns: a multiple of the tile's.
    """
    mr, width = _tile_shape(x)
    full = n - n % mr
    for c in range(0, w.shape[1], width):
        for p in range(0, full, mr):
            _tile(x, w, y, p, c)
    _readout_rest(x, w, y, full, n)


@nb.njit(cache=True, parallel=True)
def readout_rows_parallel(x, w, y, n):
    """:func:`readout_rows` with the (block, tile) pairs shared out among the threads."""
    mr, width = _tile_shape(x)
    tiles = n // mr
    for task in nb.prange(w.shape[1] // width * tiles):
        _tile(x, w, y, task % tiles * mr, task // tiles * width)
    _readout_rest(x, w, y, tiles * mr, n)


def tile_width(dtype: np.dtype | type) -> int:
    """Outputs per register tile for readout arithmetic in ``dtype``: W_out is padded to it."""
    size = np.dtype(dtype).itemsize
    return _TILES[size][1] * _VECTOR_BYTES // size


TILE_ROWS = max(_MR64, _MR32)
"""The most pouches a register tile takes: a batch one larger fills a tile and leaves a rest."""


# --- the readout of a tile of pouches held in lanes: x (rows, LANES), one pouch per lane

LANE_COLUMNS = 12
"""Outputs per pass of :func:`lane_readout`: 12 accumulators of float32 (one register each)
fill the 16 AVX2 registers with the features' vector and a broadcast; float64 takes two
passes of 6. W_out's columns are padded to a multiple of it."""


_LANE_COLUMNS64 = LANE_COLUMNS // 2


def _emit_lanes(context, builder, arg_types, args, cols: int) -> None:
    """The IR of :func:`_lane_tile` for ``cols`` outputs."""
    xt, wt, yt = arg_types[:3]
    xa, wa, ya = (context.make_array(t)(context, builder, a) for t, a in zip(
        (xt, wt, yt), args[:3], strict=True))  # fmt: skip
    n_rows, w0, c0, fresh = args[3:7]
    at, st = context.get_value_type(xt.dtype), context.get_value_type(wt.dtype)
    vty = ir.VectorType(at, LANES)
    suffix = f"v{LANES}{'f64' if xt.dtype == types.float64 else 'f32'}"
    fma = cgutils.get_or_insert_function(
        builder.module, ir.FunctionType(vty, [vty, vty, vty]), f"llvm.fma.{suffix}"
    )
    intp = context.get_value_type(types.intp)
    w_cols = builder.extract_value(wa.shape, 1)
    a_align = context.get_abi_sizeof(at)
    i32 = ir.IntType(32)
    splat = ir.Constant(ir.VectorType(i32, LANES), None)
    undef = ir.Constant(vty, ir.Undefined)

    def const(v):
        return ir.Constant(intp, v)

    def y_ptr(k):
        ptr = builder.gep(ya.data, [builder.mul(builder.add(c0, const(k)), const(LANES))])
        return builder.bitcast(ptr, vty.as_pointer())

    start = builder.icmp_unsigned("!=", fresh, ir.Constant(fresh.type, 0))
    accs = []
    for k in range(cols):
        acc = cgutils.alloca_once(builder, vty)
        old = builder.load(y_ptr(k), align=a_align)
        builder.store(builder.select(start, ir.Constant(vty, None), old), acc)  # +0.0 or y
        accs.append(acc)
    with cgutils.for_range(builder, n_rows) as loop:
        j = loop.index
        xp = builder.bitcast(builder.gep(xa.data, [builder.mul(j, const(LANES))]), vty.as_pointer())
        xv = builder.load(xp, align=a_align)
        w_row = builder.gep(wa.data, [builder.add(builder.mul(builder.add(w0, j), w_cols), c0)])
        for k in range(cols):
            w = builder.load(builder.gep(w_row, [const(k)]))
            if st != at:
                w = builder.fpext(w, at)
            wv = builder.shuffle_vector(builder.insert_element(undef, w, ir.Constant(i32, 0)),
                                        undef, splat)  # fmt: skip
            builder.store(builder.call(fma, [xv, wv, builder.load(accs[k])]), accs[k])
    for k in range(cols):
        builder.store(builder.load(accs[k]), y_ptr(k), align=a_align)


@intrinsic(prefer_literal=True)
def _lane_tile(typingctx, x, w, y, n_rows, w0, c0, fresh, cols):
    """y[c0 + k] (+)= Σ_{j < n_rows} x[j] · w[w0 + j, c0 + k] for k < cols, lane by lane.

    x (rows, LANES) and y (K, LANES) in the arithmetic's dtype, w (F, K) in it or float32;
    all C-contiguous, indices not checked. Each output lane is the chain acc ← fma(x[j],
    w[w0 + j, k], acc) for j = 0 … n_rows − 1, from +0 when ``fresh`` (else from y): the
    chain of :func:`_fma_tile` for the same features, whatever the other lanes hold.
    """
    if not isinstance(cols, types.IntegerLiteral):
        raise errors.RequireLiteralValue("cols must be a literal int")
    _check_arrays(x, w, y)

    def codegen(context, builder, signature, args):
        _emit_lanes(context, builder, signature.args, args, cols.literal_value)
        return context.get_dummy_value()

    sig = types.void(x, w, y, types.intp, types.intp, types.intp, types.boolean, cols)
    return sig, codegen


@nb.njit(cache=True)
def lane_readout(x, n_rows, w, w0, y, fresh):
    """y (+)= x[:n_rows]ᵀ-by-lane · w[w0 : w0 + n_rows]: every output of every lane (w's
    columns a multiple of :data:`LANE_COLUMNS`), from +0 when ``fresh``."""
    step = LANE_COLUMNS if x.itemsize == 4 else _LANE_COLUMNS64
    for c in range(0, w.shape[1], step):
        if x.itemsize == 4:
            _lane_tile(x, w, y, n_rows, w0, c, fresh, LANE_COLUMNS)
        else:
            _lane_tile(x, w, y, n_rows, w0, c, fresh, _LANE_COLUMNS64)
