"""The ``single`` estimator's ONNX graph written node by node (about 250 nodes instead of ~450 traced ones).

:func:`single_graph` builds the per-frame graph of :class:`~facelight_torch.light.fast_single.FastSingleEstimator`
directly with ``onnx.helper`` from the module's precomputed buffers, so that every node is one the estimate
needs: no shape bookkeeping, casts or constant tensors that torch tracing adds for scalars. The PyTorch module
stays the reference: the export command runs both on the same inputs in onnxruntime and PyTorch (two independent
implementations of the same estimate) and refuses to write a file that differs by more than 1e-4.

Layout choices that matter in onnxruntime (measured): every broadcast runs over leading axes (a trailing
broadcast was 20x slower), mat-vecs are written as 2-D products (a 1-D MatMul operand was 15x slower), the pixel
gather is one GatherElements on the flat image (3x faster than Gather), row gathers instead of column gathers.

Example:
    >>> from facelight_torch.light.fast_single import FastSingleEstimator
    >>> proto = single_graph(FastSingleEstimator.from_model(model))     # an onnx.ModelProto
    >>> len(proto.graph.node) < 400
    True
"""
from __future__ import annotations

import math

import numpy as np

from facelight_torch.camera import PIXEL_CENTRE
from facelight_torch.light.core import C1, STATUS_NUMERICAL, STATUS_OK, STATUS_TOO_DARK, STATUS_TOO_FEW

__all__ = ["single_graph"]


class _Builder:
    """Nodes and initializers of one graph; every op returns its output name."""

    def __init__(self, onnx_mod) -> None:
        self.onnx = onnx_mod
        self.nodes: list = []
        self.inits: list = []
        self._n = 0
        self._consts: dict = {}

    def _name(self, base: str) -> str:
        self._n += 1
        return f"{base}_{self._n}"

    def const(self, value, dtype=None, name: str | None = None) -> str:
        a = np.asarray(value, dtype=dtype)
        key = None
        if a.size <= 16 and name is None:
            key = (a.dtype.str, a.shape, a.tobytes())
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


def single_graph(est, opset: int = 17):
    """The ONNX ModelProto of a :class:`~facelight_torch.light.fast_single.FastSingleEstimator` (inputs ``image``
    uint8 [H, W, 3], ``points`` float32 [J, 2]; outputs as :data:`export.wrapper.ESTIMATOR_OUTPUTS`)."""
    import onnx
    from onnx import TensorProto as TP

    J, K = est.J, est.K
    st = est.settings
    npd = np.float64 if est.cdtype.is_floating_point and est.cdtype.itemsize == 8 else np.float32
    TD = TP.DOUBLE if npd is np.float64 else TP.FLOAT
    f32 = np.float32
    g = _Builder(onnx)
    op, c = g.op, g.const
    buf = lambda name, dt=None: c(getattr(est, name).detach().cpu().numpy().astype(dt or npd), name=name)  # noqa: E731
    i64 = lambda *v: c(np.array(v, np.int64))  # noqa: E731
    fD = lambda v: c(np.array(v, npd))  # noqa: E731
    fF = lambda v: c(np.array(v, f32))  # noqa: E731

    # ---------------------------------------------------------------- sampling
    P = op("Transpose", "points", perm=[1, 0])  # (2, J)
    ps = op("ReduceSum", P, i64(0), keepdims=1)  # (1, J): NaN / inf if either coordinate is
    fin = op("Equal", op("Sub", ps, ps), fF(0.0))
    finf = op("Cast", fin, to=TP.FLOAT)
    Pz = op("Where", fin, P, fF(0.0))
    n_pts = op("ReduceSum", finf, keepdims=0)
    ns = op("Max", n_pts, fF(1.0))
    mu = op("Div", op("ReduceSum", Pz, i64(1), keepdims=1), ns)
    dd = op("Mul", op("Sub", Pz, mu), finf)
    spread = op("Sqrt", op("Div", op("ReduceSumSquare", dd, keepdims=0), ns))
    spread = op("Where", op("GreaterOrEqual", n_pts, fF(2.0)), spread, fF(0.0))
    r = op("Min", op("Max", op("Mul", spread, fF(est.radius_per_spread)), fF(0.0)), fF(1e6))
    Pf = op("Where", fin, P, fF(-1e6))
    taps = op("Sub", op("Mul", r, buf("taps", f32)), fF(PIXEL_CENTRE))  # pixel-index coordinates
    tp = op("Add", op("Unsqueeze", Pf, i64(1)), taps)  # (2, 5, J)
    shape = op("Shape", "image")
    WH = op("Gather", shape, i64(1, 0))  # (2,) int64 W, H
    WHm1 = op("Sub", WH, i64(1))
    lim = op("Reshape", op("Cast", WHm1, to=TP.FLOAT), i64(2, 1, 1))
    lim1 = op("Max", op("Sub", lim, fF(1.0)), fF(0.0))
    inside = op("And", op("GreaterOrEqual", tp, fF(0.0)), op("LessOrEqual", tp, lim))
    insf = op("ReduceMin", op("Cast", inside, to=TP.FLOAT), axes=[0, 1], keepdims=0)  # (J,) 1 / 0
    tc = op("Min", op("Max", tp, fF(0.0)), lim)
    t0 = op("Min", op("Floor", tc), lim1)
    fr = op("Sub", tc, t0)
    gg = op("Concat", op("Sub", fF(1.0), fr), fr, axis=0)  # (4, 5, J): 1 - fx, 1 - fy, fx, fy
    w = op("Mul", op("Gather", gg, i64(0, 2, 0, 2), axis=0), op("Gather", gg, i64(1, 1, 3, 3), axis=0))
    w = op("Reshape", w, i64(20, J))
    stride = op("Concat", i64(3), op("Mul", op("Gather", WH, i64(0)), i64(3)), axis=0)  # (2,) [3, 3 W]
    base = op("ReduceSum", op("Mul", op("Cast", t0, to=TP.INT64), op("Reshape", stride, i64(2, 1, 1))), i64(0),
              keepdims=0)  # (5, J) flat byte index of (x0, y0), channel 0
    dxy = op("Mul", op("Min", WHm1, i64(1)), stride)  # x1 - x0 and y1 - y0 in bytes
    corners = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], np.int64)
    off4 = op("ReduceSum", op("Mul", c(corners), dxy), i64(1), keepdims=0)  # (4,)
    off = op("Add", op("Reshape", off4, i64(1, 4, 1, 1)), c(np.arange(3, dtype=np.int64).reshape(3, 1, 1, 1)))
    idx = op("Reshape", op("Add", base, off), i64(-1))  # (3 * 4 * 5 * J,) channel-major
    pix = op("GatherElements", op("Reshape", "image", i64(-1)), idx, axis=0)
    if est.linear:
        vals, wscale = op("Cast", pix, to=TP.FLOAT), est.wscale
    else:
        vals, wscale = op("GatherElements", buf("lut", f32), op("Cast", pix, to=TP.INT64), axis=0), 1.0
    v = op("ReduceSum", op("Mul", op("Reshape", vals, i64(3, 20, J)), w), i64(1), keepdims=0)  # (3, J) B, G, R
    if wscale != 1.0:
        v = op("Mul", v, fF(wscale))

    # ---------------------------------------------------------------- validity, black test, median
    ok = op("And", op("Greater", insf, fF(0.0)), op("Less", op("ReduceMax", v, axes=[0], keepdims=0),
                                                       fF(st.saturation)))
    okf = op("Cast", ok, to=TD)
    I4 = op("MatMul", buf("mix"), op("Cast", v, to=TD) if TD != TP.FLOAT else v)  # (4, J) lum, R, G, B
    lum = op("Gather", I4, c(np.array(0, np.int64)), axis=0)  # (J,)
    top = op("TopK", op("Mul", lum, op("Cast", insf, to=TD)), i64(est.k_top), n_out=2)[0]
    p98 = op("ReduceMin", top, keepdims=0)
    low = op("TopK", op("Where", ok, lum, fD(1e30)), i64(est.k_med), largest=0, n_out=2)[0]
    n = op("ReduceSum", okf, keepdims=0)
    ni = op("Cast", n, to=TP.INT64)
    mid = op("Clip", op("Div", op("Add", ni, i64(-1, 0)), i64(2)), i64(0), i64(est.k_med - 1))
    med = op("ReduceMean", op("Gather", low, mid), keepdims=0)
    I4ok = op("Mul", I4, okf)
    lum_ok = op("Gather", I4ok, c(np.array(0, np.int64)), axis=0)
    mean = op("Div", op("ReduceSum", lum_ok, keepdims=0), op("Max", n, fD(1.0)))
    scale = op("Where", op("Greater", med, fD(1e-4)), med, mean)
    dark = op("Or", op("Less", p98, fD(st.black_level)), op("Not", op("Greater", scale, fD(1e-4))))
    status = op("Where", op("Less", n, fD(est.min_valid)), fD(STATUS_TOO_FEW),
                op("Where", dark, fD(STATUS_TOO_DARK), fD(STATUS_OK)))
    scl = op("Where", op("Equal", status, fD(STATUS_OK)), scale, fD(1.0))
    inv = op("Reciprocal", scl)
    B4 = op("Mul", op("MatMul", I4ok, buf("Tp")), inv)  # (4, K)
    cc = op("Mul", op("ReduceSum", op("Mul", op("Mul", lum_ok, lum), buf("p")), keepdims=0), op("Mul", inv, inv))

    # ---------------------------------------------------------------- missing rows: exact downdate
    bad = op("Reshape", op("NonZero", op("Not", ok)), i64(-1))  # (m,)
    Tb = op("Gather", buf("Tw"), bad, axis=0)  # (m, K)
    TbT = op("Transpose", Tb, perm=[1, 0])
    G = op("Sub", buf("G_full"), op("MatMul", TbT, Tb))
    Tb0 = op("Slice", Tb, i64(0), i64(1), i64(1))  # (m, 1)
    g00 = op("Sub", fD(float(est.G_full[0, 0])), op("ReduceSumSquare", Tb0, keepdims=0))
    Pb = op("Gather", buf("TY"), bad, axis=0)  # (m, D)
    YG0 = op("Sub", op("Reshape", buf("YG0_coarse"), i64(1, -1)), op("MatMul", op("Transpose", Tb0, perm=[1, 0]), Pb))
    yGy = op("Sub", op("Reshape", buf("yGy_coarse"), i64(1, -1)), op("ReduceSumSquare", Pb, axes=[0], keepdims=1))

    # ---------------------------------------------------------------- the 2x2 solves
    def solve2(g0y, yy, b0, yb, need_a: bool):
        gy = op("Mul", g00, yy)
        det = op("Sub", gy, op("Mul", g0y, g0y))
        det_ok = op("Greater", det, op("Mul", gy, fD(1e-12)))
        invd = op("Reciprocal", op("Where", det_ok, det, fD(1.0)))
        a = op("Mul", op("Sub", op("Mul", yy, b0), op("Mul", g0y, yb)), invd)
        s = op("Mul", op("Sub", op("Mul", g00, yb), op("Mul", g0y, b0)), invd)
        f_int = op("Neg", op("Add", op("Mul", a, b0), op("Mul", s, yb)))
        a_only = op("Div", op("Relu", b0), g00)
        s_only = op("Div", op("Relu", yb), yy)
        f_a = op("Neg", op("Mul", a_only, b0))
        f_s = op("Neg", op("Mul", s_only, yb))
        feas = op("And", det_ok, op("And", op("GreaterOrEqual", a, fD(0.0)), op("GreaterOrEqual", s, fD(0.0))))
        use_s = op("LessOrEqual", f_s, f_a)
        f = op("Where", feas, f_int, op("Min", f_s, f_a))
        s_out = op("Where", feas, s, op("Where", use_s, s_only, fD(0.0)))
        a_out = op("Where", feas, a, op("Where", use_s, fD(0.0), a_only)) if need_a else None
        return f, a_out, s_out, a_only

    b = op("Slice", B4, i64(0), i64(1), i64(0))  # (1, K) luminance
    B4T = op("Transpose", B4, perm=[1, 0])  # (K, 4)
    b0row = op("Slice", B4T, i64(0), i64(1), i64(0))  # (1, 4)
    b0 = op("Slice", b0row, i64(0), i64(1), i64(1))  # (1, 1)
    fco, _, sco, _ = solve2(YG0, yGy, b0, op("MatMul", b, buf("YdirsT")), False)  # (1, D)
    best = op("ArgMin", fco, axis=1, keepdims=0)  # (1,)
    s_best = op("Gather", op("Reshape", sco, i64(-1)), best)
    ci = op("Reshape", op("Gather", buf("cand", np.int64), best, axis=0), i64(-1))  # (1 + n,)
    Yc = op("Gather", buf("Yall"), ci, axis=0)  # (1 + n, K)
    Pc = op("MatMul", Yc, TbT)  # (1 + n, m)
    YG0c = op("Sub", op("Gather", op("Reshape", buf("YG0_all"), i64(-1, 1)), ci, axis=0), op("MatMul", Pc, Tb0))
    yGyc = op("Sub", op("Gather", op("Reshape", buf("yGy_all"), i64(-1, 1)), ci, axis=0),
              op("ReduceSumSquare", Pc, axes=[1], keepdims=1))
    fc, ac, sc, a_only = solve2(YG0c, yGyc, b0row, op("MatMul", Yc, B4T), True)  # (1 + n, 4)
    pen = op("Mul", buf("pen_fine"), op("Cast", op("LessOrEqual", s_best, fD(0.0)), to=TD))
    fc0 = op("Add", op("Reshape", op("Slice", fc, i64(0), i64(1), i64(1)), i64(-1)), op("Mul", pen, fD(1e30)))
    i = op("ArgMin", fc0, axis=0, keepdims=1)  # (1,)
    a4 = op("Reshape", op("Gather", ac, i, axis=0), i64(-1))  # (4,)
    s4 = op("Reshape", op("Gather", sc, i, axis=0), i64(-1))
    Y = op("Reshape", op("Gather", Yc, i, axis=0), i64(-1))  # (K,)
    f_i = op("Reshape", op("Gather", fc0, i), i64())
    s0 = op("Reshape", op("Slice", s4, i64(0), i64(1)), i64())
    has = op("Greater", s0, fD(0.0))
    hasD = op("Cast", has, to=TD)
    a4 = op("Where", has, a4, op("Reshape", a_only, i64(-1)))
    s4 = op("Mul", s4, hasD)
    a3 = op("Reshape", op("Slice", a4, i64(1), i64(4)), i64(3, 1))
    s3 = op("Reshape", op("Slice", s4, i64(1), i64(4)), i64(3, 1))
    e0 = np.zeros((1, K), npd)
    e0[0, 0] = 1.0
    sh = op("Mul", op("Add", op("Mul", a3, c(e0)), op("Mul", s3, op("Reshape", Y, i64(1, K)))), scl)  # (3, K)
    direction = op("Mul", op("Reshape", op("Gather", buf("dirs_all", f32), op("Gather", ci, i), axis=0), i64(-1)),
                   op("Cast", has, to=TP.FLOAT))
    intensity = op("Mul", op("Mul", s0, op("ReduceL2", op("Slice", Y, i64(1), i64(4)), keepdims=0)),
                   op("Mul", scl, fD(1.0 / C1)))
    ambient = op("Mul", op("Reshape", op("Slice", a4, i64(0), i64(1)), i64()), scl)
    rms = op("Sqrt", op("Div", op("Max", op("Add", f_i, cc), fD(0.0)), op("Max", n, fD(1e-12))))
    # confidence: the smallest eigenvalue of G's band-1 block (closed form; float32 trigonometry)
    A = op("Slice", G, i64(1, 1), i64(4, 4), i64(0, 1))
    if TD != TP.FLOAT:
        A = op("Cast", A, to=TP.FLOAT)
    eye = np.eye(3, dtype=f32)
    q = op("Div", op("ReduceSum", op("Mul", A, c(eye)), keepdims=0), fF(3.0))
    Bq = op("Sub", A, op("Mul", q, c(eye)))
    p2 = op("Div", op("ReduceSumSquare", Bq, keepdims=0), fF(6.0))
    pp = op("Sqrt", p2)
    detB = op("Div", op("ReduceSum", op("Mul", Bq, op("MatMul", Bq, Bq)), keepdims=0), fF(3.0))
    rr = op("Clip", op("Div", detB, op("Max", op("Mul", op("Mul", p2, pp), fF(2.0)), fF(1e-30))), fF(-1.0), fF(1.0))
    lam = op("Add", q, op("Mul", op("Mul", pp, fF(2.0)),
                          op("Cos", op("Add", op("Div", op("Acos", rr), fF(3.0)), fF(2 * math.pi / 3)))))
    info = op("Max", lam, fF(0.0))
    if TD != TP.FLOAT:
        info = op("Cast", info, to=TD)
    rel = op("Min", op("Mul", info, fD(1.0 / max(est.lam_ref, 1e-300))), fD(1.0))
    den = op("Add", fD(1.0), op("Mul", *[op("Mul", rms, fD(0.5 / st.noise_sigma))] * 2))
    conf = op("Mul", op("Div", op("Mul", op("Mul", n, fD(1.0 / J)), op("Sqrt", rel)), den), hasD)
    conf = op("Clip", conf, fD(0.0), fD(1.0))
    tot = op("Add", op("Add", op("ReduceSum", sh, keepdims=0), conf), rms)
    bad_num = op("And", op("Equal", status, fD(STATUS_OK)), op("Not", op("Equal", op("Sub", tot, tot), fD(0.0))))
    status = op("Where", bad_num, fD(STATUS_NUMERICAL), status)
    good = op("Equal", status, fD(STATUS_OK))
    g.named("sh", "Where", good, op("Cast", sh, to=TP.FLOAT) if TD != TP.FLOAT else sh, fF(0.0))
    g.named("direction", "Where", good, direction, fF(0.0))
    scal = op("Concat", *[op("Reshape", x, i64(1)) for x in (intensity, conf, ambient, rms)], axis=0)
    if TD != TP.FLOAT:
        scal = op("Cast", scal, to=TP.FLOAT)
    scal = op("Where", good, scal, fF(0.0))
    g.nodes.append(onnx.helper.make_node("Split", [scal, i64(1, 1, 1, 1)], ["intensity", "confidence", "ambient",
                                                                            "rms"], axis=0))
    g.named("status", "Reshape", op("Cast", status, to=TP.INT32), i64(1))

    vi = onnx.helper.make_tensor_value_info
    graph = onnx.helper.make_graph(
        g.nodes, "facelight_single",
        [vi("image", TP.UINT8, ["H", "W", 3]), vi("points", TP.FLOAT, [J, 2])],
        [vi("sh", TP.FLOAT, [3, K]), vi("direction", TP.FLOAT, [3]), vi("intensity", TP.FLOAT, [1]),
         vi("confidence", TP.FLOAT, [1]), vi("status", TP.INT32, [1]), vi("ambient", TP.FLOAT, [1]),
         vi("rms", TP.FLOAT, [1])],
        initializer=g.inits)
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", opset)])
    model.ir_version = min(model.ir_version, 8)
    return model
