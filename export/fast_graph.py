"""The ``single`` estimator's ONNX graph written node by node (230 nodes, an If of 0 / 47 among them; ~570 traced).

:func:`single_graph` builds the per-frame graph of :class:`~facelight_torch.light.fast_single.FastSingleEstimator`
directly with ``onnx.helper`` from the module's precomputed buffers, so that every node is one the estimate
needs: no shape bookkeeping, casts or constant tensors that torch tracing adds for scalars. The PyTorch module
stays the reference: the export command runs both on the same inputs in onnxruntime and PyTorch (two independent
implementations of the same estimate) and refuses to write a file that differs by more than 1e-4.

Per frame: the footprint taps of all points, int32 flat byte indices of their bilinear corners, one
GatherElements of the 48 000 pixel bytes, one weighted sum; validity, the black test and the median (TopK);
``B = (W I)^T T`` for the luminance and the colour rows in one MatMul (the weights and ``1 / scale`` applied to
the rows first, so ``c = y^T W y`` is the ReduceSumSquare of its first row); the missing rows (NonZero) removed
from the all-valid metric by an exact downdate ``G = G_full - T_b^T T_b``; the coarse scores of all directions
from one float32 MatMul ``G Y^T`` and the closed-form 2x2 non-negative solve, ArgMax; the fine grid around the
winner (candidate 0 = the coarse winner) in float64 for the four rows; the confidence (smallest eigenvalue of
G's band-1 block in closed form, as ``sqrt(rel) / J``). The chosen light, its direction and intensity come from
one MatMul ``[[a s] scl; [0 has]] [e0; Y [I | P_d | e0 / Y00]]`` (5, K + 4): the SH rows in image units, the
direction read from band 1 of the chosen SH row, the intensity ``s`` (every row's ``Y_0`` is Y00). Every output
is one Gather of a packed vector (finiteness test by IsNaN of its sum, cast, zeroing, one Split). The sampler
works on the 3 distinct x and 3 distinct y tap coordinates (2, 3, J) and spreads them to the 20 corner-taps
with two Gathers.

Tables: while the SH rows of the 512 coarse and ``fine_factor x 512`` fine directions fit in 1 MiB as float32
(:data:`SH_TABLE_MAX_BYTES`; the default ``fine_factor`` 16: 870 KB) the graph stores them (cast to float64 after
the Gather of the 1 + n candidate rows), band 1 as the directions' own float32 components (scaled by C1 after the
Gather, so the ``direction`` output is bit for bit the module's); above it (``fine_factor`` 64: 3.3 MB) it stores
the directions (float64, (D + F, 3), 800 KB at 64) and computes the candidates' rows transposed (K, 1 + n)
(:func:`_sh_rows`: powers, the (x, y) monomials by two row Gathers, two MatMuls of factors ``A(x, y) B(z)`` read
from :func:`~facelight_torch.light.sh_numpy.sh_columns` run on symbols, one Mul; 11 nodes; band 1 is C1 (y, z, x)
exactly, so the direction stays bit for bit). Until h20a the rows were (1 + n, K) and the monomials two Gathers
along axis 1 of the (1 + n, 15) powers: onnxruntime copies such a Gather element by element (31 us for the two in
a micro graph against 1.3 us along axis 0 of (15, 1 + n)); the (K, n) layout took 42 us off the hot call of the
ff64 ``auto`` graph (558 -> 516 us, ``export.runtime --compare``, load 2.5) with outputs bit for bit the same. The
stored float32 table stays 8-19 us hot and 30-100 us cold cheaper than these rows (synthetic-only, h20a, load ~3.7)
at 2.5 MiB more file (the peak-RSS reason for computing them). The candidate lists are int32, or uint16 when they would exceed
256 KiB. Files (solver auto): ``fine_factor`` 16 1.54 MiB; 64 1.64 MiB (a float32 table: 4.04; float64 rows: 9.3).
Computing the rows costs (``export.runtime --compare``, demo input, load 0.6-0.8): +13-15 us hot at 16 (3.5-4 %,
so the table stays there), +32 us at 64 (473 against 441 us); peak RSS of ``facelight run`` on the studio clip at
64: 296.5-297.9 MB (the 16 file 296.2-298.6, interleaved). Export check with computed rows: sh 7.9e-8 (16, forced)
and 9.8e-8 (64) relative, direction identical. Parity with the float32 table held on both bundled models: export
check cases, and 1050 video frames (200 studio, 150 demo, each also with 15 % of the points NaN and 1.3x brighter)
against the module: default model max 5.6e-7 relative on ``sh``, status and direction identical; the
synthetic-only model has one near-tie direction flip in the 1050 (input 386: 8.6e-2 on ``sh``), the same input
and figure with main's float64-table graph, so not from the table.

The metric's terms (G, ``h = Y G e0``, ``q = diag(Y G Y^T)``, the 2x2 determinants, ``sqrt(rel) / J``) come
from an ``If`` on "every position valid" (:data:`IF_MODE` ``"metric"``): the all-valid branch has no nodes (its
outputs are its own initializers), the other runs the downdate, the float32 ``G Y^T`` and the closed-form
eigenvalue (47 nodes; subgraph outputs are the nodes' own, no Identity). Measured (CPU us, 10th percentile of
1200 interleaved hot calls, load 3-5 from other jobs): on the demo frame (missing positions) ``IF_MODE = "none"``
is ~7 % faster (281 against 303), on the studio frame (all valid) the If is ~9 % faster; kept as shipped. The
floor of any graph of this estimate here: the 48 000-byte GatherElements with given indices, its Cast, weighted
sum and one float64 MatMul take 65-70 us (8 nodes; the gather alone ~35 us), the sampler from ``points`` 104 us
(65 nodes).

With a ``broad`` estimator (solver ``auto``, choice rule ``broad``) the graph adds the rule's step after the single
light, inside an ``If`` on the single light's ambient share (:func:`_broad_step`: the cached inverse of the
all-valid ridge metric, refined for frames with missing positions by Newton-Schulz as 12 squarings of one block
matrix, the two threshold sets as one margin vector); the frames it skips run no node in it (the branch's
outputs are initializers) and the choice between the two lights is one Where on the packed vector (the step
inline for every frame, :data:`BROAD_INLINE`, was measured by h20a: no faster where the step runs, slower where
the gate skips it); outputs
``choice``, ``sh_single`` and ``confidence_single`` (from the same Split). The export check compares it with
numpy's broad step (``export.cli.check_auto``). On the demo recording the gate passes on about 70 % of the frames
(ambient share >= 0.2 in 211 of 300 rows of ``facelight demo``'s ``lighting.jsonl``).

Layout choices that matter in onnxruntime 1.32 (measured, ``python -m export.runtime --floors`` and micro
benchmarks; h20a: each node of the graph timed alone on its real inputs sums to ~290 us of the ~430 us hot call,
the rest is ~0.35 us of dispatch a node; a cold call adds ~1 us a node and ~70 us for the run itself. float64
MatMuls here are not the cost: (25, 25) x (25, 512) 14.9 us against 7.6 in float32, (25, 25) x (25, 320) 10.5
against 6.0, (1, 25) x (25, 512) 6.6 against 3.5, elementwise nodes equal; so a float32 screen of the fine search
with a float64 re-score of its best candidates would save at most ~7 us and add ~20 nodes; not built): every vector lies along the last axis; broadcasting a (512, 1) tensor against a scalar cost 6.5 us a
node against 0.4 for (1, 512), (84, 4) against (84, 1) or (1, 4) 1.25 us against 0.5 for (4, 84) against (4, 1);
mat-vecs are 2-D products (a 1-D MatMul operand was 15x slower); the pixel gather is one GatherElements on the
flat image (Reshape of the input aliases it: no copy; Gather of 3-byte rows was 2x, of single bytes 5x slower);
int32 indices; the tap's flat offset ``3 x0 + 3 W y0`` as Split + Mul + Add (an int32 ReduceSum was about 2x
slower); float64 MatMuls cost 3-7x their float32 form (MLAS), so only the coarse search (a ranking of 512
directions, 4 of the 5 products) is float32: parity held on both bundled models (export check cases, and 1050
video frames with NaN and saturated variants, max 6e-7 relative on ``sh``), while float32 for ``B`` broke it on
the synthetic-only model (3e-4). Also measured: an int32 MatMul (60 x 12 by 12 x 800, to build the flat indices
in one product) took 227 us against 57 for float64 and 30 for float32, so the indices stay elementwise; nodes
inside an If's branch cost more than the same nodes inline (the metric If above); the session options
``enable_cpu_mem_arena``, ``enable_mem_pattern`` and the optimisation level (basic / extended / all) changed
neither the hot nor the cold time beyond the machine's noise; the broad step's refinement without its nested If
(for every frame; tried and removed) was no faster on the demo frame.

Example:
    >>> from facelight_torch.light.fast_single import FastSingleEstimator
    >>> proto = single_graph(FastSingleEstimator.from_model(model))     # an onnx.ModelProto
    >>> len(proto.graph.node) < 240
    True
"""
from __future__ import annotations

import hashlib
import math

from typing import TYPE_CHECKING

import numpy as np

from facelight_torch.camera import PIXEL_CENTRE
from facelight_torch.light.core import C1, STATUS_NUMERICAL, STATUS_OK, STATUS_TOO_DARK, STATUS_TOO_FEW, Y00

if TYPE_CHECKING:
    import onnx

    from facelight_torch.light.estimator import LightEstimator
    from facelight_torch.light.fast_single import FastSingleEstimator

__all__ = ["single_graph"]

#: the candidate directions in the graph: float64 (the numpy estimator's own; float32, 400 KB less at fine_factor
#: 64, put 3e-7 of error on the SH rows against 6e-8 of a float32 SH table); their SH rows are computed in the
#: graph after the Gather of the 1 + n candidates (:func:`_sh_rows`)
DIRS_DTYPE = np.float64


class _Poly:
    """A polynomial in x, y, z as {(i, j, k): coefficient} (float64): enough arithmetic to run
    :func:`~facelight_torch.light.sh_numpy.sh_columns` on symbols and read the basis' coefficients from it."""

    def __init__(self, terms: dict) -> None:
        self.t = {e: v for e, v in terms.items() if v != 0.0}

    def __add__(self, o):
        o = o if isinstance(o, _Poly) else _Poly({(0, 0, 0): float(o)})
        t = dict(self.t)
        for e, v in o.t.items():
            t[e] = t.get(e, 0.0) + v
        return _Poly(t)

    __radd__ = __add__

    def __neg__(self):
        return _Poly({e: -v for e, v in self.t.items()})

    def __sub__(self, o):
        return self + (-o if isinstance(o, _Poly) else -float(o))

    def __mul__(self, o):
        if not isinstance(o, _Poly):
            return _Poly({e: v * float(o) for e, v in self.t.items()})
        t: dict = {}
        for e1, v1 in self.t.items():
            for e2, v2 in o.t.items():
                e = (e1[0] + e2[0], e1[1] + e2[1], e1[2] + e2[2])
                t[e] = t.get(e, 0.0) + v1 * v2
        return _Poly(t)

    __rmul__ = __mul__

    def __truediv__(self, o):
        return _Poly({e: v / float(o) for e, v in self.t.items()})


def _sh_factors(degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Every real SH basis function of :func:`~facelight_torch.light.sh_numpy.sh_columns` (the project's one
    definition, run on symbols) as a product ``A(x, y) B(z)``: returns A ((L + 1)^2, K), the coefficient of
    ``x^a y^b`` (row ``a (L + 1) + b``) in column k, and B (L + 1, K), that of ``z^c``; so that the rows of
    directions (n, 3) are ``(X ⊗ Y) A * Z B`` with X, Y, Z the powers 0..L of the components (n, L + 1).
    Raises ValueError if a column is not such a product."""
    from facelight_torch.light.sh_numpy import sh_columns

    L = degree
    x, y, z = (_Poly({e: 1.0}) for e in ((1, 0, 0), (0, 1, 0), (0, 0, 1)))
    cols = sh_columns(x, y, z, L)
    A = np.zeros(((L + 1) ** 2, len(cols)))
    B = np.zeros((L + 1, len(cols)))
    for k, col in enumerate(cols):
        C = np.zeros(((L + 1) ** 2, L + 1))
        for (a, b, cz), v in col.t.items():
            C[a * (L + 1) + b, cz] = v
        r0, c0 = np.unravel_index(np.abs(C).argmax(), C.shape)
        A[:, k] = C[:, c0]
        B[:, k] = C[r0] / C[r0, c0]
        if np.abs(np.outer(A[:, k], B[:, k]) - C).max() > 1e-12 * np.abs(C).max():
            raise ValueError(f"SH basis column {k} is not a product of a polynomial in (x, y) and one in z")
    return A, B


def _sh_rows(g: "_Builder", DT, n: int, degree: int, npd):
    """The SH rows transposed (K, n) in the graph from gathered unit directions DT (3, n) of dtype ``npd``: the
    powers 0..L of x, y, z as one (3 (L + 1), n) tensor (L - 1 Muls, one Concat with ones; row ``3 p + axis``),
    the (x, y) monomials ``x^a y^b`` (a + b <= L) as the product of two row Gathers, two MatMuls of the constant
    factors of :func:`_sh_factors` and one Mul (10 nodes for L = 4). Every tensor has the candidates along its last
    axis: a Gather along axis 1 of the (n, 15) powers cost 15 us a node against 0.7 along axis 0 of (15, n)."""
    op, c = g.op, g.const
    L = degree
    A, B = _sh_factors(L)
    pw = [c(np.ones((3, n), npd)), DT]
    for p in range(2, L + 1):
        pw.append(op("Mul", pw[p // 2], pw[p - p // 2]))  # D^p = D^(p // 2) D^(p - p // 2)
    Pw = op("Concat", *pw, axis=0)  # (3 (L + 1), n)
    ab = [(a, b) for a in range(L + 1) for b in range(L + 1 - a)]
    XY = op("Mul", op("Gather", Pw, c(np.array([3 * a for a, _ in ab], np.int64)), axis=0),
            op("Gather", Pw, c(np.array([3 * b + 1 for _, b in ab], np.int64)), axis=0))  # (#ab, n)
    Bp = np.zeros((3 * (L + 1), B.shape[1]))
    Bp[2::3] = B  # the z powers' rows
    A_ab = A[[a * (L + 1) + b for a, b in ab]]
    return op("Mul", op("MatMul", c(np.ascontiguousarray(A_ab.T).astype(npd)), XY),
              op("MatMul", c(np.ascontiguousarray(Bp.T).astype(npd)), Pw))


#: the largest float32 SH table of the coarse and fine directions the graph stores (:func:`_sh_table`; 870 KB at
#: ``fine_factor`` 16): above it (3.3 MB at 64) the candidates' SH rows are computed from their directions
#: (:func:`_sh_rows`), which costs 13-15 us a frame (10 nodes; 3.5-4 % of the ff16 graph's hot call, measured)
SH_TABLE_MAX_BYTES = 1 << 20


def _computes_sh(est) -> bool:
    """Whether the graph computes the candidates' SH rows (the table would exceed :data:`SH_TABLE_MAX_BYTES`)."""
    return est.Yall.shape[0] * est.Yall.shape[1] * 4 > SH_TABLE_MAX_BYTES


def _sh_table(est) -> tuple[np.ndarray, np.ndarray]:
    """The SH rows of the coarse and fine directions (N, K) as the graph stores them, and the column scale that
    restores them: float32, band 1 holds the directions' components themselves (float32, as the PyTorch module's
    ``dirs_all``) and the scale is C1 there: the graph's ``direction`` output is then
    bit for bit the module's, and the other columns are the SH values rounded to float32."""
    Y = est.Yall.detach().cpu().numpy().astype(np.float64)
    dirs = est.dirs_all.detach().cpu().numpy().astype(np.float64)
    if np.abs(Y[:, 1:4] - C1 * dirs[:, [1, 2, 0]]).max() > 1e-6:
        raise ValueError("the SH table's band 1 is not C1 (y, z, x) of its directions")
    T = Y.astype(np.float32)
    T[:, 1:4] = est.dirs_all.detach().cpu().numpy()[:, [1, 2, 0]].astype(np.float32)
    scale = np.ones((1, Y.shape[1]))
    scale[0, 1:4] = C1
    return T, scale


def _dirs_table(est) -> np.ndarray:
    """The coarse and fine directions (D + F, 3) as :data:`DIRS_DTYPE`, read from band 1 of the module's float64
    SH rows ``Yall`` ((x, y, z) = (Y_3, Y_1, Y_2) / C1; its float32 ``dirs_all`` are these rounded). Raises
    ValueError if they are not those directions."""
    Y = est.Yall.detach().cpu().numpy().astype(np.float64)
    d = Y[:, [3, 1, 2]] / C1
    if np.abs(d - est.dirs_all.detach().cpu().numpy()).max() > 1e-6 or np.abs(Y[:, 0] - Y00).max() > 1e-12:
        raise ValueError("the estimator's SH rows are not the real SH basis of its directions dirs_all")
    return d.astype(DIRS_DTYPE)


def _cand_table(est) -> np.ndarray:
    """The candidate table (D, 1 + n): row d = [d, D + the fine neighbours of d] as int32 or, when that
    would exceed 256 KiB and the indices fit, uint16 (cast after the row's Gather: :func:`_ci_needs_cast`)."""
    cand = est.cand.detach().cpu().numpy()
    if cand.size * 4 > 256 * 1024 and cand.max() < 65536:
        return cand.astype(np.uint16)
    return cand.astype(np.int32)


def _ci_needs_cast(est) -> bool:
    """Whether :func:`_cand_table` is uint16 (its gathered row is cast to int32 indices)."""
    return _cand_table(est).dtype == np.uint16


#: where the graph's If on "every position valid" sits: around the metric's terms ("metric", shipped: the rest of
#: the solve is shared) or nowhere ("none": the downdate for every frame; ~8 % faster on frames with missing
#: positions, kept for re-measurement). An If around the whole solve was slower on those frames and was removed
IF_MODE = "metric"
#: the same for the ``auto`` graph ("none", shipped; "metric": the If, whose broad step reads G from its outputs:
#: 30 us slower hot on the demo frame (missing positions), 36 faster on the studio frame (all valid))
BROAD_IF_MODE = "none"
#: the broad step inside an If on the gate (False, shipped: the frames it skips run none of its nodes; a nested If
#: skips the Newton-Schulz refinement when every position is valid) or inline for every frame (True: the gate a
#: Where on its outputs, no If). Measured (h20a, 40 interleaved batches, CPU us 10th percentile hot / cold, load
#: 1-3, two runs): demo frame (gate open) inline 465 / 724 and 423 / 715 against 466 / 739 and 431 / 760; studio
#: frame (gate shut) 454 / 707 and 433 / 795 against 419 / 679 and 420 / 786: a wash on the frames that run the
#: step, slower on those that skip it (the real clip's), so the If stays
BROAD_INLINE = False


class _Builder:
    """Nodes and initializers of one graph; every op returns its output name."""

    def __init__(self, onnx_mod, consts: "_Builder | None" = None) -> None:
        self.onnx = onnx_mod
        self.nodes: list = []
        self.inits: list = []
        self._n = 0
        self._consts: dict = {}
        self._owner = consts  # a subgraph's constants live in this (outer) builder: one copy for both branches

    def _name(self, base: str) -> str:
        self._n += 1
        return f"{base}_{self._n}"

    def const(self, value, dtype=None, name: str | None = None) -> str:
        if self._owner is not None:
            return self._owner.const(value, dtype, name)
        a = np.asarray(value, dtype=dtype)
        key = None
        if name is None:  # equal constants are stored once
            key = (a.dtype.str, a.shape, a.tobytes() if a.size <= 16 else hashlib.sha1(a.tobytes()).hexdigest())
            if key in self._consts:
                return self._consts[key]
        nm = name or self._name("c")
        self.inits.append(self.onnx.numpy_helper.from_array(np.array(a, order="C"), nm))  # (ascontiguousarray makes 0-d 1-d)
        if key is not None:
            self._consts[key] = nm
        return nm

    def op(self, op_type: str, *inputs: str, n_out: int = 1, **attrs):
        outs = [self._name(op_type.lower()) for _ in range(n_out)]
        self.nodes.append(self.onnx.helper.make_node(op_type, list(inputs), outs, **attrs))
        return outs[0] if n_out == 1 else outs

    def named(self, name: str, op_type: str, *inputs: str, **attrs) -> str:
        self.nodes.append(self.onnx.helper.make_node(op_type, list(inputs), [name], **attrs))
        return name


def single_graph(est: "FastSingleEstimator", opset: int = 17, broad: "LightEstimator | None" = None
                 ) -> "onnx.ModelProto":
    """The ONNX ModelProto of a :class:`~facelight_torch.light.fast_single.FastSingleEstimator` (inputs ``image``
    uint8 [H, W, 3], ``points`` float32 [J, 2]; outputs as :data:`export.wrapper.ESTIMATOR_OUTPUTS`).

    The metric's terms come from an ``If`` on "every position valid" (:data:`IF_MODE`): constants of the all-valid
    metric (:func:`_metric_terms_full`) in that branch, the downdate for the missing rows (:func:`_metric_terms`)
    in the other; the rest of the solve (:func:`_general_solve`) is shared.

    ``broad``: a :class:`~facelight_torch.light.estimator.LightEstimator` with solver ``auto`` and choice rule
    ``broad`` (same T, weights and settings as ``est`` but the solver): the graph then adds the broad rule's step
    (:func:`_broad_step`) and outputs ``choice`` int32 [1] (1 = the broad light's ``sh``), ``sh_single`` and
    ``confidence_single``; the solve is then the general one for every frame (no all-valid branch).

    Example (``model`` a FaceLightModel):
        >>> from export.wrapper import export_module
        >>> proto = single_graph(export_module(model.with_settings(solver="single", polish=False)))
        >>> [i.name for i in proto.graph.input], proto.graph.output[0].name
        (['image', 'points'], 'sh')
    """
    import onnx
    from onnx import TensorProto as TP

    J, K = est.J, est.K
    st = est.settings
    npd = np.float64 if est.cdtype.is_floating_point and est.cdtype.itemsize == 8 else np.float32
    TD = TP.DOUBLE if npd is np.float64 else TP.FLOAT
    f32 = np.float32
    g = _Builder(onnx)
    op, c = g.op, g.const
    arr = lambda name: getattr(est, name).detach().cpu().numpy()  # noqa: E731
    i64 = lambda *v: c(np.array(v, np.int64))  # noqa: E731
    fD = lambda v: c(np.array(v, npd))  # noqa: E731

    v, inside, wscale = _sampling(g, est)  # (3, J) float32 B, G, R rows; (J,) bool
    # ---------------------------------------------------------------- validity, black test, median
    ok = op("And", inside, op("Less", op("ReduceMax", v, axes=[0], keepdims=0), c(np.array(st.saturation / wscale,
                                                                                              f32))))
    okf = op("Cast", ok, to=TD)
    I4 = op("MatMul", c(arr("mix").astype(npd) * wscale), op("Cast", v, to=TD))  # (4, J) lum, R, G, B
    lum = op("Gather", I4, c(np.array(0, np.int64)), axis=0)  # (J,)
    p98 = op("ReduceMin", op("TopK", op("Where", inside, lum, fD(0.0)), i64(est.k_top), n_out=2)[0], keepdims=0)
    low = op("TopK", op("Where", ok, lum, fD(1e30)), i64(est.k_med), largest=0, n_out=2)[0]
    n = op("ReduceSum", okf, keepdims=1)  # (1,): the scalars that follow (status, scale, rms, ...) are (1,)
    # the two middle positions (n - 1) // 2 and n // 2 (the Cast truncates: the floor of a value >= 0)
    mid = op("Cast", op("Clip", op("Mul", op("Add", n, fD([-1.0, 0.0])), fD(0.5)), fD(0.0), fD(est.k_med - 1)),
             to=TP.INT64)
    med = op("ReduceMean", op("Gather", low, mid), keepdims=0)
    nmax = op("Max", n, fD(1.0))
    mean = op("Div", op("ReduceSum", op("Mul", lum, okf), keepdims=0), nmax)
    scale = op("Where", op("Greater", med, fD(1e-4)), med, mean)
    dark = op("Or", op("Less", p98, fD(st.black_level)), op("LessOrEqual", scale, fD(1e-4)))  # finite samples
    status = op("Where", op("Less", n, fD(est.min_valid)), fD(STATUS_TOO_FEW),
                op("Where", dark, fD(STATUS_TOO_DARK), fD(STATUS_OK)))
    good0 = op("Equal", status, fD(STATUS_OK))
    scl = op("Where", good0, scale, fD(1.0))
    inv = op("Reciprocal", scl)
    V = dict(ok=ok, okf=okf, I4=I4, lum=lum, n=n, nmax=nmax, scl=scl, inv=inv, status=status, good0=good0)

    choice = None
    if broad is None and IF_MODE == "none":  # no If: the general solve (downdate) for every frame
        W = _general_solve(g, est, V, npd, TD)
    elif broad is not None and BROAD_IF_MODE == "none":  # auto: the general solve for every frame, then the broad step
        W = _general_solve(g, est, V, npd, TD)
    else:  # the metric's terms in an If: constants when every position is valid, else the downdate
        vi = onnx.helper.make_tensor_value_info
        keys = ("G", "g00", "h", "q", "det", "relJ")
        types = (TD, TD, TP.FLOAT, TP.FLOAT, TP.FLOAT, TD)
        shapes = ([K, K], [], [1, est.D], [1, est.D], [1, est.D], [])
        # all valid: the branch's outputs are its own initializers (no nodes); missing: the nodes' outputs
        full = _metric_terms_full(est, npd)
        then_init = [onnx.numpy_helper.from_array(np.asarray(full[key]), f"all_valid_{key}") for key in keys]
        then_g = onnx.helper.make_graph([], "all_valid", [], [vi(f"all_valid_{key}", t, sh) for key, t, sh in
                                                              zip(keys, types, shapes)], initializer=then_init)
        b = _Builder(onnx, consts=g)
        b._n = 2_000_000
        Mm = _metric_terms(b, est, ok, npd, TD)
        else_g = onnx.helper.make_graph(b.nodes, "missing", [], [vi(Mm[key], t, sh) for key, t, sh in
                                                                 zip(keys, types, shapes)], initializer=b.inits)
        branches = [then_g, else_g]
        M = dict(zip(keys, op("If", op("Equal", n, fD(float(J))), n_out=len(keys), then_branch=branches[0],
                              else_branch=branches[1])))
        W = _general_solve(g, est, V, npd, TD, M)
    O = W["O"]
    flat = lambda x: op("Reshape", x, i64(-1))  # noqa: E731
    idx = _out_index(K)
    pieces = [flat(O)]
    pieces += [W["conf"], W["rms"]]
    nx = idx["next"]
    want = idx["sh"] + idx["intensity"] + idx["ambient"] + [nx, nx + 1] + idx["direction"]
    alt = None
    if broad is not None:  # the broad step's light, rms and confidence where it replaces the single light
        W["sh"] = op("Slice", O, i64(1, 0), i64(4, K), i64(0, 1))  # (3, K) the single light, image units
        sh, rms, conf, choice = _broad_step(g, broad, est, dict(W, status=status, scl=scl, n=n, inv=inv), npd, TD)
        pieces += [flat(sh), conf, rms]
        nb = nx + 2
        alt = (choice, list(range(nb, nb + 3 * K)) + want[3 * K:3 * K + 2] + [nb + 3 * K, nb + 3 * K + 1]
               + want[3 * K + 4:])
        want, alt = want + idx["sh"] + [nx], (choice, alt[1] + idx["sh"] + [nx])  # + sh_single, conf_single
    status, good = _pack(g, est, pieces, want, status, V["good0"], npd, TD, alt)
    outs_extra = []
    if choice is not None:  # 1 where the broad light replaced the single light (on a usable frame)
        g.named("choice", "Cast", op("And", choice, good), to=TP.INT32)
        vi = onnx.helper.make_tensor_value_info
        outs_extra = [vi("choice", TP.INT32, [1]), vi("sh_single", TP.FLOAT, [3, K]),
                      vi("confidence_single", TP.FLOAT, [1])]

    vi = onnx.helper.make_tensor_value_info
    graph = onnx.helper.make_graph(
        g.nodes, "facelight_single",
        [vi("image", TP.UINT8, ["H", "W", 3]), vi("points", TP.FLOAT, [J, 2])],
        [vi("sh", TP.FLOAT, [3, K]), vi("direction", TP.FLOAT, [3]), vi("intensity", TP.FLOAT, [1]),
         vi("confidence", TP.FLOAT, [1]), vi("status", TP.INT32, [1]), vi("ambient", TP.FLOAT, [1]),
         vi("rms", TP.FLOAT, [1])] + outs_extra,
        initializer=g.inits)
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", opset)])
    model.ir_version = min(model.ir_version, 8)
    return model


def _sampling(g: _Builder, est):
    """The footprint samples: returns (v (3, J) float32 channel rows B, G, R (the tap mean included, times
    ``1 / wscale`` for a linear model), inside (J,) bool, wscale).

    The 5 taps (centre, +-r in x, +-r in y) use 3 distinct x and 3 distinct y coordinates per point: clamping,
    floors, fractions and the inside test run on those (2, 3, J); two Gathers spread them to the 4 corners x 5 taps."""
    from onnx import TensorProto as TP

    J = est.J
    op, c = g.op, g.const
    f32, i32 = np.float32, np.int32
    i64 = lambda *v: c(np.array(v, np.int64))  # noqa: E731
    fF = lambda v: c(np.array(v, f32))  # noqa: E731
    taps = est.taps.detach().cpu().numpy()[:, :, 0]  # (2, 5): x, y offsets per tap
    ux, uy = np.unique(taps[0]), np.unique(taps[1])
    if len(ux) != 3 or len(uy) != 3 or not np.array_equal(ux, uy):
        raise ValueError(f"the graph's sampler expects 3 distinct tap offsets per axis, got {taps.tolist()}")
    ix = np.array([int(np.flatnonzero(ux == t)[0]) for t in taps[0]])  # (5,) tap -> x coordinate slot
    iy = np.array([int(np.flatnonzero(uy == t)[0]) for t in taps[1]])
    P = op("Transpose", op("Unsqueeze", "points", i64(1)), perm=[2, 1, 0])  # (2, 1, J)
    ps = op("ReduceSum", P, i64(0), keepdims=1)  # (1, 1, J): NaN / inf if either coordinate is
    fin = op("Equal", op("Sub", ps, ps), fF(0.0))
    finf = op("Cast", fin, to=TP.FLOAT)
    Pz = op("Where", fin, P, fF(0.0))
    ns = op("Max", op("ReduceSum", finf, keepdims=0), fF(1.0))
    mu = op("Div", op("ReduceSum", Pz, i64(2), keepdims=1), ns)  # (2, 1, 1)
    dd = op("Mul", op("Sub", Pz, mu), finf)  # 0 for one point or none: the spread is then 0
    spread = op("Sqrt", op("Div", op("ReduceSumSquare", dd, keepdims=0), ns))
    # the radius r = clip(k spread, 0, 1e6), k = radius_per_spread, folded into the tap offsets
    k = float(est.radius_per_spread)
    r = op("Clip", spread, fF(0.0), fF(1e6 / k if k > 0 else 1e6))
    offs = op("Sub", op("Mul", r, c((k * ux).reshape(1, 3, 1).astype(f32))), fF(PIXEL_CENTRE))  # (1, 3, 1)
    tp = op("Add", op("Where", fin, P, fF(-1e6)), offs)  # (2, 3, J) x and y of the taps, pixel-index coordinates
    shape = op("Shape", "image")  # [H, W, 3]
    WHm1 = op("Sub", op("Gather", shape, c(np.array([1, 0], np.int64).reshape(2, 1, 1))), i64(1))  # (2, 1, 1)
    lim = op("Cast", WHm1, to=TP.FLOAT)  # W - 1, H - 1
    tc = op("Min", op("Max", tp, fF(0.0)), lim)
    inside = op("Equal", op("ReduceL1", op("Sub", tp, tc), axes=[0, 1], keepdims=0), fF(0.0))  # (J,)
    t0 = op("Min", op("Floor", tc), op("Max", op("Sub", lim, fF(1.0)), fF(0.0)))
    fr = op("Sub", tc, t0)
    gg = op("Reshape", op("Concat", op("Sub", fF(1.0), fr), fr, axis=0), i64(12, J))  # rows (1-fx, 1-fy, fx, fy) x 3
    corners = [(0, 0), (1, 0), (0, 1), (1, 1)]  # x0y0, x1y0, x0y1, x1y1
    wx_rows = np.array([(2 * cx) * 3 + ix[t] for cx, _ in corners for t in range(5)], np.int64)
    wy_rows = np.array([(1 + 2 * cy) * 3 + iy[t] for _, cy in corners for t in range(5)], np.int64)
    w = op("Mul", op("Gather", gg, c(wx_rows), axis=0), op("Gather", gg, c(wy_rows), axis=0))  # (20, J)
    # int32 flat byte indices: 3 x0 and 3 W y0 of every coordinate, the corners and channels as fixed offsets
    stride = op("Cast", op("Mul", op("Gather", shape, c(np.array([2, 1], np.int64).reshape(2, 1, 1))),
                           c(np.array([1, 3], np.int64).reshape(2, 1, 1))), to=TP.INT32)  # (2, 1, 1) [3, 3 W]
    bxy = op("Reshape", op("Mul", op("Cast", t0, to=TP.INT32), stride), i64(6, J))  # rows 3 x0 (3), 3 W y0 (3)
    base = op("Add", op("Gather", bxy, c(ix.astype(np.int64)), axis=0),
              op("Gather", bxy, c(3 + iy.astype(np.int64)), axis=0))  # (5, J)
    dxy = op("Mul", stride, op("Cast", op("Min", WHm1, i64(1)), to=TP.INT32))  # x1 - x0, y1 - y0 in bytes
    cxy = np.array(corners, i32).reshape(4, 2, 1, 1)
    off = op("Add", op("ReduceSum", op("Mul", c(cxy), dxy), i64(1), keepdims=0),
             c(np.arange(3, dtype=i32).reshape(3, 1, 1, 1)))  # (3, 4, 1, 1)
    idx = op("Reshape", op("Add", base, off), i64(-1))  # (3 * 4 * 5 * J,) channel-major
    pix = op("GatherElements", op("Reshape", "image", i64(-1)), idx, axis=0)
    if est.linear:  # the scale 1 / (255 * 5) is applied in the solve's precision below
        vals, wscale = op("Cast", pix, to=TP.FLOAT), est.wscale
    else:
        vals, wscale = op("Gather", c(est.lut.detach().cpu().numpy().astype(f32)), op("Cast", pix, to=TP.INT32),
                          axis=0), 1.0
    v = op("ReduceSum", op("Mul", op("Reshape", vals, i64(3, 20, J)), w), i64(1), keepdims=0)  # (3, J) B, G, R
    return v, inside, wscale


def _solve2(g: _Builder, hh, qq, b0, yb, amplitudes: bool, g00, cst, det=None):
    """-min over a, s >= 0 (the numpy tie rules) for h, q (1, n), b0 (rows, 1) or scalar, yb (rows, n) (objective
    negated: F = -f); ``det`` (1, n): ``q g00 (1 - 1e-12) - h^2`` when it is a constant (else computed). ``cst``
    makes a constant of the working dtype. Returns (F, a, s, a_only)."""
    op = g.op
    if det is None:
        g1 = op("Mul", g00, cst(1.0 - 1e-12))  # det > 1e-12 g00 q  <=>  (1 - 1e-12) g00 q - h^2 > 0
        det = op("Sub", op("Mul", qq, g1), op("Mul", hh, hh))
    anum = op("Sub", op("Mul", qq, b0), op("Mul", hh, yb))
    snum = op("Sub", op("Mul", yb, g00), op("Mul", hh, b0))
    feas = op("GreaterOrEqual", op("Min", anum, snum, det), cst(0.0))
    ryb = op("Relu", yb)
    rb0 = op("Relu", b0)
    if not amplitudes:
        F_int = op("Div", op("Add", op("Mul", anum, b0), op("Mul", snum, yb)), det)
        F_s = op("Div", op("Mul", ryb, ryb), qq)
        F_a = op("Div", op("Mul", rb0, rb0), g00)
        return op("Where", feas, F_int, op("Max", F_s, F_a)), None, None, None
    rdet = op("Reciprocal", det)
    a = op("Mul", anum, rdet)
    s = op("Mul", snum, rdet)
    F_int = op("Add", op("Mul", a, b0), op("Mul", s, yb))
    s_only = op("Div", ryb, qq)
    a_only = op("Div", rb0, g00)
    F_s = op("Mul", s_only, yb)
    F_a = op("Mul", a_only, b0)
    use_s = op("GreaterOrEqual", F_s, F_a)
    F = op("Where", feas, F_int, op("Max", F_s, F_a))
    s = op("Where", feas, s, op("Where", use_s, s_only, cst(0.0)))
    a = op("Where", feas, a, op("Where", use_s, cst(0.0), a_only))
    return F, a, s, a_only


def _pick_fine(g: _Builder, est, B4, Yc, YcT, hc, qc, g00, npd, TD, det=None):
    """The fine grid around the coarse winner (candidate 0 = the winner), all four rows, and the chosen light.
    Returns a dict of graph names: AS (4, 2) the normalised ambient and light amplitude per row [a, s] (rows
    luminance, R, G, B), Y (1, K) the chosen direction's SH row, s0, a0 (the luminance row's), F_i, has,
    hasD."""
    from onnx import TensorProto as TP

    op, c = g.op, g.const
    i64 = lambda *v: c(np.array(v, np.int64))  # noqa: E731
    fD = lambda v: c(np.array(v, npd))  # noqa: E731
    b0col = op("Slice", B4, i64(0), i64(1), i64(1))  # (4, 1)
    Fc, ac, sc, a_only = _solve2(g, hc, qc, b0col, op("MatMul", B4, YcT), True, g00, fD, det)  # (4, 1 + n)
    # the fine candidates only count when the coarse winner (candidate 0) has a directional part (the numpy rule)
    row0 = c(np.array(0, np.int64))
    F0 = op("Gather", Fc, row0, axis=0)  # (1 + n,) luminance
    s_0 = op("Gather", sc, row0, axis=0)
    nolight = op("LessOrEqual", op("Slice", s_0, i64(0), i64(1)), fD(0.0))  # (1,)
    i = op("Where", nolight, i64(0), op("ArgMax", F0, axis=0, keepdims=1))  # (1,)
    AS = op("Concat", op("Gather", ac, i, axis=1), op("Gather", sc, i, axis=1), axis=1)  # (4, 2)
    F_i = op("Gather", F0, i)  # (1,)
    s0 = op("Gather", s_0, i)  # (1,)
    has = op("Greater", s0, fD(0.0))
    AS = op("Where", has, AS, op("Concat", a_only, c(np.zeros((4, 1), npd)), axis=1))  # no light: ambient only
    # the chosen SH row (1, K): a row of Yc, or (computed rows) a column of YcT (K values, 1 apart: no copy cost)
    Y = op("Gather", Yc, i, axis=0) if Yc is not None else op("Reshape", op("Gather", YcT, i, axis=1),
                                                                 i64(1, -1))
    return dict(AS=AS, Y=Y, F_i=F_i, has=has, hasD=op("Cast", has, to=TD))


def _pack(g: _Builder, est, pieces: list, want: list, status, good0, npd, TD, alt=None):
    """Every output from one vector: ``pieces`` (1-D graph names) concatenated, the finiteness test (status 3) on
    their sum, one Gather of the ``want`` entries (flat offsets into the pieces: sh (3 K), intensity, ambient,
    confidence, rms, direction (3), and for ``auto`` sh_single (3 K), confidence_single), ``alt`` = (condition,
    offsets) another selection where the condition holds (the broad light), the cast, the zeroing of unusable
    frames, one Split. Returns (status, good)."""
    from onnx import TensorProto as TP

    op, c = g.op, g.const
    K = est.K
    fD = lambda v: c(np.array(v, npd))  # noqa: E731
    i64 = lambda *v: c(np.array(v, np.int64))  # noqa: E731
    v = op("Concat", *pieces, axis=0)
    tot = op("ReduceSum", v, keepdims=0)
    bad_num = op("And", good0, op("IsNaN", op("Sub", tot, tot)))  # NaN or infinite somewhere
    status = op("Where", bad_num, fD(STATUS_NUMERICAL), status)
    good = op("Equal", status, fD(STATUS_OK))
    allv = op("Gather", v, c(np.asarray(want, np.int64)), axis=0)  # (3 K + 7,) [sh, i, a, conf, rms, dir]
    if alt is not None:  # (condition, offsets): the other selection where the condition holds
        allv = op("Where", alt[0], op("Gather", v, c(np.asarray(alt[1], np.int64)), axis=0), allv)
    if TD != TP.FLOAT:
        allv = op("Cast", allv, to=TP.FLOAT)
    allv = op("Where", good, allv, c(np.array(0.0, np.float32)))
    sh_flat = g._name("sh_flat")
    names, sizes = [sh_flat, "intensity", "ambient", "confidence", "rms", "direction"], [3 * K, 1, 1, 1, 1, 3]
    if len(want) > 3 * K + 7:  # auto: the single light's sh and confidence beside the chosen light's
        names, sizes = names + [g._name("sh_single_flat"), "confidence_single"], sizes + [3 * K, 1]
    g.nodes.append(g.onnx.helper.make_node("Split", [allv, i64(*sizes)], names, axis=0))
    g.named("sh", "Reshape", sh_flat, i64(3, K))
    if len(names) > 6:
        g.named("sh_single", "Reshape", names[6], i64(3, K))
    g.named("status", "Cast", status, to=TP.INT32)
    return status, good


def _light_rows(g: _Builder, est, P: dict, scl, npd):
    """The chosen light in image units, its direction and intensity from one MatMul
    ``[AS scl; 0 has] [e0 | 0; Y [I | Pd | e0 / Y00]]`` (5, K + 4): rows luminance, R, G, B (the SH row, ``s``
    times the direction, ``s``: the intensity, as every row's Y_0 is Y00 and |Y_1| / C1 = 1) and the direction
    row (``has`` times the unit direction, read from the SH row's band 1: (x, y, z) = (Y_3, Y_1, Y_2) / C1).
    Returns O (5, K + 4)."""
    op, c = g.op, g.const
    K = est.K
    e0 = np.zeros((1, K), npd)
    e0[0, 0] = 1.0
    pext = np.zeros((K, K + 4), npd)
    pext[:, :K] = np.eye(K)
    pext[3, K], pext[1, K + 1], pext[2, K + 2] = 1.0 / C1, 1.0 / C1, 1.0 / C1
    pext[0, K + 3] = 1.0 / Y00  # every direction's Y_0 is Y00: the column holds s, the intensity (|Y_1| / C1 = 1)
    e0ext = np.zeros((1, K + 4), npd)
    e0ext[0, 0] = 1.0
    ASs = op("Mul", P["AS"], scl)
    Cm = op("Concat", ASs, op("Mul", c(np.array([[0.0, 1.0]], npd)), P["hasD"]), axis=0)  # (5, 2)
    O = op("MatMul", Cm, op("Concat", c(e0ext), op("MatMul", P["Y"], c(pext)), axis=0))  # (5, K + 4)
    return O


def _out_index(K: int) -> dict:
    """Flat offsets of the outputs in ``[O (5, K + 4) flat, ...]`` (:func:`_light_rows`)."""
    W = K + 4
    return dict(sh=[r * W + k for r in (1, 2, 3) for k in range(K)], ambient=[0], intensity=[K + 3],
                direction=[4 * W + K + j for j in range(3)], next=5 * W)


def _general_solve(g: _Builder, est, V: dict, npd, TD, M: dict | None = None):
    """The solve of any frame: the m missing rows (NonZero) removed from the all-valid metric by an exact
    downdate ``G = G_full - T_b^T T_b`` (or the terms ``M`` of the metric If), the coarse terms from one float32
    MatMul ``G Y^T``, the fine grid in float64, the confidence from the smallest eigenvalue of G's band-1 block
    (closed form). Returns the terms (G, B4, AS, cc, rms (1,), conf (1,), den, relJ, hasD, and O of
    :func:`_light_rows`)."""
    from onnx import TensorProto as TP

    op, c = g.op, g.const
    st = est.settings
    J = est.J
    f32 = np.float32
    arr = lambda name: getattr(est, name).detach().cpu().numpy()  # noqa: E731
    i64 = lambda *v: c(np.array(v, np.int64))  # noqa: E731
    fD = lambda v: c(np.array(v, npd))  # noqa: E731
    fF = lambda v: c(np.array(v, f32))  # noqa: E731
    ok, okf, I4, lum, n, inv, scl = (V[k] for k in ("ok", "okf", "I4", "lum", "n", "inv", "scl"))
    # W^(1/2) I: the prior weights' square roots, 0 where missing; B = (W I)^T T, c = y^T W y of the luminance
    I4w = op("Mul", I4, op("Mul", op("Mul", okf, c(arr("p").astype(npd) ** 0.5)), inv))  # (4, J) normalised
    B4 = op("MatMul", I4w, c(arr("Tw").astype(npd)))  # (4, K)
    cc = op("ReduceSumSquare", op("Gather", I4w, c(np.array(0, np.int64)), axis=0), keepdims=0)
    if M is None:
        M = _metric_terms(g, est, ok, npd, TD)
    G, g00, h, q, det, relJ = (M[k] for k in ("G", "g00", "h", "q", "det", "relJ"))
    YdT = c(arr("YdirsT").astype(f32))
    f32c = (lambda x: op("Cast", x, to=TP.FLOAT)) if TD != TP.FLOAT else (lambda x: x)  # noqa: E731
    b = op("Slice", f32c(B4), i64(0), i64(1), i64(0))  # (1, K) luminance, float32
    b0 = op("Slice", b, i64(0), i64(1), i64(1))  # (1, 1)
    Fco = _solve2(g, h, q, b0, op("MatMul", b, YdT), False, f32c(g00), fF, det)[0]  # (1, D)
    best = op("ArgMax", Fco, axis=1, keepdims=0)  # (1,) the first maximum = the numpy solver's first minimum
    # the fine grid around the winner, in the exact metric G; every vector along the last axis (onnxruntime
    # broadcasts a trailing axis of 1 or 4 several times slower)
    ci = op("Reshape", op("Gather", c(_cand_table(est)), best, axis=0), i64(-1))  # (1 + n,)
    if _ci_needs_cast(est):
        ci = op("Cast", ci, to=TP.INT32)
    if _computes_sh(est):  # the candidates' SH rows from their directions (no per-direction table)
        DcT = op("Transpose", op("Gather", c(_dirs_table(est)), ci, axis=0), perm=[1, 0])  # (3, 1 + n)
        if np.dtype(DIRS_DTYPE) != np.dtype(npd):
            DcT = op("Cast", DcT, to=TD)
        YcT = _sh_rows(g, DcT, est.cand.shape[1], est.degree, npd)  # (K, 1 + n); band 1 = C1 (y, z, x) exactly
        Yc = None
    else:
        table, colscale = _sh_table(est)
        Yc = op("Gather", c(table), ci, axis=0)  # (1 + n, K)
        if table.dtype != np.dtype(npd):
            Yc = op("Cast", Yc, to=TD)
        Yc = op("Mul", Yc, c(colscale.astype(npd)))  # band 1 stored as (x, y, z): (Y_1, Y_2, Y_3) = C1 (y, z, x)
        YcT = op("Transpose", Yc, perm=[1, 0])
    GYc = op("MatMul", G, YcT)  # (K, 1 + n)
    hc = op("Slice", GYc, i64(0), i64(1), i64(0))  # (1, 1 + n)
    qc = op("ReduceSum", op("Mul", GYc, YcT), i64(0), keepdims=1)
    P = _pick_fine(g, est, B4, Yc, YcT, hc, qc, g00, npd, TD)
    # rms^2 (n = 0 is unusable: its outputs are zeroed); conf = n sqrt(rel) / J / (1 + (rms / (2 sigma))^2) has
    # D, in [0, 1] by construction (n <= J, rel <= 1)
    rms2 = op("Div", op("Max", op("Sub", cc, P["F_i"]), fD(0.0)), V["nmax"])
    rms = op("Sqrt", rms2)  # (1,)
    den = op("Add", fD(1.0), op("Mul", rms2, fD((0.5 / st.noise_sigma) ** 2)))
    conf = op("Mul", op("Div", op("Mul", n, relJ), den), P["hasD"])  # (1,)
    O = _light_rows(g, est, P, scl, npd)
    W = dict(G=G, B4=B4, AS=P["AS"], cc=cc, rms=rms, conf=conf, den=den, relJ=relJ, hasD=P["hasD"], O=O)
    return W


def _metric_terms(g: _Builder, est, ok, npd, TD) -> dict:
    """The frame's metric and its search terms: the m missing rows (NonZero) removed from the all-valid metric
    by an exact downdate ``G = G_full - T_b^T T_b``; the coarse terms ``h = Y G e0``, ``q = diag(Y G Y^T)`` from
    one float32 MatMul ``G Y^T`` and the 2x2 determinants; the confidence's information term (smallest
    eigenvalue of G's band-1 block, closed form, as ``sqrt(rel) / J``). Returns graph names G, g00, h, q, det,
    relJ."""
    from onnx import TensorProto as TP

    op, c = g.op, g.const
    f32 = np.float32
    arr = lambda name: getattr(est, name).detach().cpu().numpy()  # noqa: E731
    i64 = lambda *v: c(np.array(v, np.int64))  # noqa: E731
    fD = lambda v: c(np.array(v, npd))  # noqa: E731
    fF = lambda v: c(np.array(v, f32))  # noqa: E731
    bad = op("Reshape", op("NonZero", op("Not", ok)), i64(-1))  # (m,)
    Tb = op("Gather", c(arr("Tw").astype(npd)), bad, axis=0)  # (m, K)
    G = op("Sub", c(arr("G_full").astype(npd)), op("MatMul", op("Transpose", Tb, perm=[1, 0]), Tb))
    g00 = op("Gather", op("Reshape", G, i64(-1)), c(np.array(0, np.int64)))
    # the coarse search in float32 (a ranking; the winner is candidate 0 of the float64 fine search): per
    # direction h = Y G e0 and q = Y G Y^T from the metric, G Y^T (K, D), its first row and column sums
    YdT = c(arr("YdirsT").astype(f32))
    G32 = op("Cast", G, to=TP.FLOAT) if TD != TP.FLOAT else G
    GY = op("MatMul", G32, YdT)
    h = op("Slice", GY, i64(0), i64(1), i64(0))  # (1, D)
    q = op("ReduceSum", op("Mul", GY, YdT), i64(0), keepdims=1)
    g32 = op("Cast", g00, to=TP.FLOAT) if TD != TP.FLOAT else g00
    det = op("Sub", op("Mul", q, op("Mul", g32, fF(1.0 - 1e-12))), op("Mul", h, h))
    # confidence: the smallest eigenvalue of G's band-1 block (closed form; float32 trigonometry)
    A = op("Slice", G, i64(1, 1), i64(4, 4), i64(0, 1))
    if TD != TP.FLOAT:
        A = op("Cast", A, to=TP.FLOAT)
    eye = np.eye(3, dtype=f32)
    qA = op("ReduceSum", op("Mul", A, c(eye / 3)), keepdims=0)
    Bq = op("Sub", A, op("Mul", qA, c(eye)))
    ss = op("ReduceSumSquare", Bq, keepdims=0)  # 6 p^2
    pp = op("Sqrt", op("Mul", ss, fF(1.0 / 6.0)))  # p
    detB = op("ReduceSum", op("Mul", Bq, op("MatMul", Bq, Bq)), keepdims=0)  # 3 det B
    rr = op("Clip", op("Div", detB, op("Max", op("Mul", ss, pp), fF(3e-30))), fF(-1.0), fF(1.0))  # det B / (2 p^3)
    lam = op("Add", qA, op("Mul", op("Mul", pp, fF(2.0)),
                           op("Cos", op("Add", op("Mul", op("Acos", rr), fF(1.0 / 3.0)), fF(2 * math.pi / 3)))))
    info = op("Relu", lam)
    if TD != TP.FLOAT:
        info = op("Cast", info, to=TD)
    # sqrt(rel) / J, rel = min(info / lam_ref, 1)
    relJ = op("Min", op("Mul", op("Sqrt", info), fD(1.0 / (est.J * math.sqrt(max(est.lam_ref, 1e-300))))),
              fD(1.0 / est.J))
    return dict(G=G, g00=g00, h=h, q=q, det=det, relJ=relJ)


def _metric_terms_full(est, npd) -> dict:
    """:func:`_metric_terms` of a frame with every position valid, as arrays (the same float32 and float64
    arithmetic done offline; the information term by the PyTorch module's closed form)."""
    import torch

    from facelight_torch.light.fast_single import _sym3_min_eigenvalue

    f32 = np.float32
    G = est.G_full.detach().cpu().numpy().astype(npd)
    YdT = est.YdirsT.detach().cpu().numpy().astype(f32)
    GY = G.astype(f32) @ YdT
    h, q = GY[:1], (GY * YdT).sum(0, keepdims=True, dtype=f32)
    det = q * (f32(G[0, 0]) * f32(1.0 - 1e-12)) - h * h
    info = max(float(_sym3_min_eigenvalue(torch.from_numpy(G[1:4, 1:4].astype(np.float64)))), 0.0)
    rel = min(float(npd(info) * npd(1.0 / max(est.lam_ref, 1e-300))), 1.0)
    return dict(G=G, g00=np.array(G[0, 0], npd), h=h.astype(f32), q=q.astype(f32), det=det.astype(f32),
                relJ=np.array(math.sqrt(rel) / est.J, npd))


#: Newton-Schulz steps of the broad light's inverse for frames with missing positions (exact to rounding when
#: the downdated metric keeps at least (1 - rho) of the full one's information in every direction, rho^(2^N) < 1e-9)
NS_STEPS = 12
NS_TOL = 1e-9


def _broad_step(g: _Builder, ref, est, V: dict, npd, TD):
    """The broad rule's step of ``auto`` (:meth:`LightEstimator._estimate_broad` and :meth:`_prefer_broad`) on the
    single light's terms ``V`` (``B4`` (4, K) and ``cc`` normalised, ``sh`` (3, K) in image units, ``AS``, ``G`` the
    frame's metric), inside an ``If`` that runs only when the frame is usable and the single light's ambient share
    reaches the rule's lower threshold (on the demo recording about 70 % of the frames pass).

    The broad light ``X = (G + lam tr(G) / K diag(w))^-1 B`` uses the inverse of the all-valid metric (a
    constant, as the numpy solver's cache) refined by Newton-Schulz steps ``X <- X (2 - A X)`` for the frame's own
    metric: the residual ``R = 1 - A X`` squares every step and starts as ``(A_full - A) A_full^-1``, whose
    eigenvalues lie in [0, 1) (the missing rows only remove information), so the steps converge; the graph runs
    them as :data:`NS_STEPS` squarings of ``[[R, 0], [B X0, I]]`` (a nested ``If`` skips them when every position
    is valid); a frame whose residual stays above :data:`NS_TOL` keeps the single light (``choice`` 0).

    Returns the broad light's (sh (3, K), rms (1,), confidence (1,)) and choice (1,) bool as graph names (zeros and
    False where the gate skips the step: the caller keeps the single light's outputs then)."""
    onnx = g.onnx
    from onnx import TensorProto as TP

    from facelight_torch.light.core import C1, LUMA, Y00

    s = ref.settings
    K, J = ref.K, ref.J
    op, c = g.op, g.const
    fD = lambda v: c(np.array(v, npd))  # noqa: E731
    i64 = lambda *v: c(np.array(v, np.int64))  # noqa: E731
    # the gate: usable and the single light's ambient share >= the lower of the two share thresholds
    # (the luminance light's band 0 a + Y00 s, as the numpy estimator's Estimate.ambient and the ``ambient`` output)
    # share1 >= thr  <=>  inten Y00 <= (1 - thr) amb with inten = s0 (|Y_1| / C1 = 1), amb = a0 + Y00 s0 >= 0
    # (amb = 0: share1 is 1 for no light, else 0), i.e. -(1 - thr) a0 + thr Y00 s0 <= 0 on the normalised [a0, s0]
    thr = ref._share_threshold()
    as2 = op("Slice", op("Reshape", V["AS"], i64(-1)), i64(0), i64(2))  # [a0, s0] of the luminance row
    gate = op("And", op("Equal", V["status"], fD(STATUS_OK)),
              op("LessOrEqual", op("ReduceSum", op("Mul", as2, c(np.array([thr - 1.0, thr * Y00], npd))),
                                   keepdims=1), fD(0.0)))

    # ---- then: the broad light, the tests, the replaced outputs (a sub-builder: its own names and constants)
    inline = BROAD_INLINE
    b = g if inline else _Builder(onnx)
    if not inline:
        b._n = 1_000_000
    bo, bc = b.op, b.const
    bD = lambda v: bc(np.array(v, npd))  # noqa: E731
    b64 = lambda *v: bc(np.array(v, np.int64))  # noqa: E731
    lobes = ref._broad_model() == "lobes"
    lam = s.lobe_ridge if lobes else s.smooth_ridge
    wd = ref.lobe_diag if lobes else ref.ridge_diag
    X0 = ref._linear_solve(ref._G_full, np.eye(K), lam, K, True, lobes)  # the numpy solver's cached inverse
    eye = np.eye(K)
    G = V["G"]
    X0n = bc(X0.astype(npd))
    B3 = bo("Slice", V["B4"], b64(1), b64(4), b64(0))  # (3, K) R, G, B
    # frames with every position valid use the constant inverse as it is (a nested If); the others refine it by
    # Newton-Schulz X <- X (2 - A X): with R = I - A X0, X_N = X0 (I + R + ... + R^(2^N - 1)), and the block
    # matrix S = [[R, 0], [B X0, I]] has S^(2^N) = [[R^(2^N), 0], [B X_N, I]]: N squarings of one
    # (K + 3, K + 3) matrix give the broad light B X_N and the residual I - A X_N = R^(2^N)
    ns = g if inline else _Builder(onnx)
    if not inline:
        ns._n = 3_000_000
    trG = ns.op("ReduceSum", ns.op("Mul", G, ns.const(eye.astype(npd))), keepdims=0)
    negA = ns.op("Sub", ns.op("Mul", trG, ns.const((-np.diag(lam * wd + 1e-12) / K).astype(npd))), G)  # -A
    Xp = np.zeros((K, K + 3), npd)
    Xp[:, :K] = X0
    S = ns.op("Add", ns.op("MatMul", ns.op("Concat", negA, B3, axis=0), ns.const(Xp)),
              ns.const(np.eye(K + 3, dtype=npd)))
    for _ in range(NS_STEPS):
        S = ns.op("MatMul", S, S)
    res = ns.op("ReduceMax", ns.op("Abs", ns.op("Slice", S, ns.const(np.array([0, 0], np.int64)),
                                                 ns.const(np.array([K, K], np.int64)))), keepdims=0)
    ns_outs = [ns.op("Slice", S, ns.const(np.array([K, 0], np.int64)), ns.const(np.array([K + 3, K], np.int64))),
               ns.op("Less", res, ns.const(np.array(NS_TOL, npd)))]
    if inline:  # the refinement for every frame (all valid: R is rounding noise, X_N = X0 to rounding)
        XT, conv = ns_outs
    else:
        full = _Builder(onnx)
        full._n = 4_000_000
        full_init = [onnx.numpy_helper.from_array(np.array(True), "broad_full_conv")]
        full_outs = [full.op("MatMul", B3, X0n), "broad_full_conv"]  # (3, K): the broad light (A symmetric)
        vi = onnx.helper.make_tensor_value_info
        XT, conv = bo("If", bo("Equal", V["n"], bD(float(J))), n_out=2,
                      then_branch=onnx.helper.make_graph(full.nodes, "broad_full", [], [vi(full_outs[0], TD, None),
                                                         vi(full_outs[1], TP.BOOL, None)], initializer=full_init),
                      else_branch=onnx.helper.make_graph(ns.nodes, "broad_missing", [], [vi(ns_outs[0], TD, None),
                                                         vi(ns_outs[1], TP.BOOL, None)], initializer=ns.inits))
    luma = LUMA.reshape(1, 3).astype(npd)
    # the single (normalised) and the broad light's luminance rows E = LUMA @ sh, their rss E G E^T - 2 b E + c
    E12 = bo("Concat", bo("Mul", bo("MatMul", bc(luma), V["sh"]), V["inv"]), bo("MatMul", bc(luma), XT), axis=0)
    f = bo("ReduceSum", bo("Mul", E12, bo("Sub", bo("MatMul", E12, G), bo("MatMul", bc(2.0 * luma), B3))),
           b64(1), keepdims=0)
    rss1, rss2 = bo("Split", bo("Max", bo("Add", f, V["cc"]), bD(0.0)), b64(1, 1), n_out=2, axis=0)  # (1,) each
    e10 = bo("Slice", bo("Gather", E12, bc(np.array(0, np.int64)), axis=0), b64(0), b64(1))  # (1,)
    u12 = bo("Slice", E12, b64(1), b64(4), b64(1))  # (2, 3) band 1
    n12 = bo("Sqrt", bo("ReduceSumSquare", u12, axes=[1], keepdims=0))
    n1, n2 = bo("Split", n12, b64(1, 1), n_out=2, axis=0)
    share = bo("Where", bo("Greater", e10, bD(0.0)),
               bo("Sub", bD(1.0), bo("Div", bo("Mul", n1, bD(Y00 / C1)), bo("Max", e10, bD(1e-300)))), bD(0.0))
    cos = bo("Where", bo("Equal", n1, bD(0.0)), bD(1.0),
             bo("Where", bo("Equal", n2, bD(0.0)), bD(-1.0),
                bo("Div", bo("ReduceSum", bo("ReduceProd", u12, axes=[0], keepdims=0), keepdims=1),
                   bo("Max", bo("ReduceProd", n12, keepdims=1), bD(1e-300)))))
    rss1f = bo("Max", rss1, bD(1e-300))
    # the two threshold sets at once: set k passes when share >= s_k, rms <= r_k, rss2 <= q_k rss1 and
    # cos >= c_k, i.e. when the smallest of the four margins (exact signs of IEEE differences) is >= 0
    sets = ((s.choice_broad_share, s.choice_broad_max_rms, s.choice_broad_ratio, s.choice_broad_agree_deg),
            (s.choice_broad2_share, s.choice_broad2_max_rms, s.choice_broad2_ratio, s.choice_broad2_agree_deg))
    col = lambda j, fn=float: bc(np.array([fn(t[j]) for t in sets], npd))  # noqa: E731
    margin = bo("Min", bo("Sub", share, col(0)), bo("Sub", col(1), V["rms"]),
                bo("Sub", bo("Mul", rss1f, col(2)), rss2),
                bo("Sub", cos, col(3, lambda d: math.cos(math.radians(d)))))  # (2,)
    switch = bo("And", bo("GreaterOrEqual", bo("ReduceMax", margin, keepdims=1), bD(0.0)), conv)  # (1,)
    rms2 = bo("Where", bo("Greater", rss1, bD(0.0)),
              bo("Mul", V["rms"], bo("Sqrt", bo("Div", rss2, rss1f))), V["rms"])
    # the confidence with rms2: the single light's times its denominator over the new one (n sqrt(rel) has D)
    conf2 = bo("Mul", V["conf"], bo("Div", V["den"], bo("Add", bD(1.0), bo("Mul", bo("Mul", rms2, rms2),
                                                                           bD((0.5 / s.noise_sigma) ** 2)))))
    if lobes and s.lobe_offset is not None:  # the lobes light's known bias removed
        XT = bo("MatMul", XT, bc(ref.lobe_correction.astype(npd)))  # (LightEstimator._estimate_broad)
    outs = [bo("Mul", XT, V["scl"]), rms2, conf2, switch]  # the broad light (image units), its rms, confidence
    if inline:  # zeros and False where the gate is shut (the values there may be anything, NaN included)
        z = c(np.array(0.0, npd))
        return (op("Where", gate, outs[0], z), op("Where", gate, rms2, z), op("Where", gate, conf2, z),
                op("And", gate, switch))
    types = [TD, TD, TD, TP.BOOL]
    then_g = onnx.helper.make_graph(b.nodes, "broad_then", [], [vi(o, t, None) for o, t in zip(outs, types)],
                                    initializer=b.inits)
    # the frames the gate skips: no nodes, the branch's outputs are its own initializers (choice False)
    skip = [np.zeros((3, K), npd), np.zeros(1, npd), np.zeros(1, npd), np.zeros(1, bool)]
    e_init = [onnx.numpy_helper.from_array(a, f"broad_skip_{k}") for k, a in enumerate(skip)]
    else_g = onnx.helper.make_graph([], "broad_else", [], [vi(f"broad_skip_{k}", t, None) for k, t in enumerate(types)],
                                    initializer=e_init)
    return tuple(op("If", gate, n_out=4, then_branch=then_g, else_branch=else_g))
