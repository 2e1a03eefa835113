"""Independent plain-numpy references of the spec's equations (tests only)."""

import numpy as np

L = 1.0


def depth_ref(params, s):
    s = np.asarray(s, dtype=float)
    smin, smax = params["s_range"]
    dmin, dmax = params["d_range"]
    x = (s - smin) / (smax - smin) * 2 - 1
    z = np.multiply.outer(x, np.asarray(params["w1"])) + np.asarray(params["b1"])
    y = np.tanh(z) @ np.asarray(params["w2"]) + params["b2"]
    return (y + 1) / 2 * (dmax - dmin) + dmin


def fk_ref(params, pre, pc, vc):
    """Spec section 1, written exactly as the paper's chain (p_o, p_proj)."""
    pre = np.asarray(pre, float)
    pc = np.asarray(pc, float)
    vc = np.asarray(vc, float)
    po = pc - L * vc
    coef = ((pre - po) @ vc) / (vc @ (-vc))
    pproj = pre - coef[:, None] * (-vc)
    s = np.linalg.norm(pproj - po, axis=1)
    d = depth_ref(params, s)
    q = pre + d[:, None] * vc
    return q, d, s
