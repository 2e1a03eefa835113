"""Fitting the depth model d = f(s) to (s, d) tuples (spec section 2, paper "Model fitting for SLP").

The paper fits its one-hidden-layer tansig network with MATLAB's ``fitnet`` and
``trainlm``. This module does the same thing in numpy, step by step:

1. **mapminmax** transforms are taken from the *training* tuples only:
   ``x = (s - s_min)/(s_max - s_min)*2 - 1`` and ``t = (d - d_min)/(d_max - d_min)*2 - 1``.
2. The tuples are split at random (seeded) into training and validation sets
   (``val_fraction`` = 0.2, the paper's 8:2).
3. **Nguyen-Widrow initialisation** of the hidden layer, as MATLAB's ``initnw`` on
   inputs already in [-1, 1] with tansig's active region [-2, 2]: every input
   weight has magnitude ``2 * 0.7 * H`` and a random sign; for H > 1 the biases
   are spread evenly over ``[-|w|, |w|]`` (sign following the weight), for H = 1
   (where ``initnw`` puts 0) the bias is drawn uniformly from that interval so
   that restarts differ. Output weights and bias are uniform in [-1, 1].
4. **Levenberg-Marquardt** (``trainlm``): each epoch solves
   ``(J^T J + mu I) dθ = -J^T e`` with the Jacobian J of the normalised
   residuals e; a step that lowers the training MSE is taken and mu is divided by
   10, otherwise mu is multiplied by 10 and the step is retried (mu up to 1e10).
   Starts at mu = 1e-3.
5. **Validation early stopping**: after every epoch the validation MSE is
   computed; training stops after it has failed to improve ``max_fail`` = 6
   epochs in a row, and the parameters of the best validation epoch are kept.
   Training also stops at ``epochs`` (1000), when the gradient norm of the
   training MSE drops below ``min_grad`` (1e-7), or when mu exceeds ``mu_max``.
6. Several seeded **restarts** (different initialisations, same split); the
   restart with the lowest validation MSE wins.

Everything learned is kept on the returned model's ``fit_info_``.

Slope term (issue 15, not in the paper): given the local incidence cosine of each
tuple's cavity (``cos_theta``), :func:`fit_absorption_length` estimates the
absorption length l of ``d = f(s) + l ln(cos theta)`` (``DepthModel.depth_on_surface``)
from how the depth of the crater core varies with the incidence across cavities, and
:func:`fit_network` then refits f on the depths brought to normal incidence.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ._validate import as_float_array

# Why the network appears here in numpy: training needs the Jacobian of the
# residuals with respect to the *weights*, which the core (built for the
# Jacobian with respect to the laser configuration) does not provide. The fitted
# model is evaluated by the core, and tests check both agree.


@dataclass(frozen=True)
class LMSettings:
    """Levenberg-Marquardt settings; defaults are MATLAB ``trainlm``'s.

    Attributes
    ----------
    epochs : int
        Maximum number of epochs (accepted LM steps or failed mu searches).
    max_fail : int
        Stop after this many consecutive epochs without validation improvement.
    mu, mu_dec, mu_inc, mu_max : float
        Initial damping, its decrease and increase factors and its upper bound.
    min_grad : float
        Stop when the norm of the gradient of the training MSE (normalised units) is below this.
    goal : float
        Stop when the training MSE (normalised units) is at or below this.
    """

    epochs: int = 1000
    max_fail: int = 6
    mu: float = 1e-3
    mu_dec: float = 0.1
    mu_inc: float = 10.0
    mu_max: float = 1e10
    min_grad: float = 1e-7
    goal: float = 0.0

    def __post_init__(self):
        def bad(field, why):
            raise ValueError(f"LMSettings.{field}: {why}, got {getattr(self, field)!r}")

        if not isinstance(self.epochs, (int, np.integer)) or self.epochs < 1:
            bad("epochs", "expected an integer >= 1")
        if not isinstance(self.max_fail, (int, np.integer)) or self.max_fail < 1:
            bad("max_fail", "expected an integer >= 1")
        if not (np.isfinite(self.mu) and self.mu > 0):
            bad("mu", "expected a finite value > 0")
        if not (0 < self.mu_dec < 1):
            bad("mu_dec", "expected a value in (0, 1)")
        if not (self.mu_inc > 1 and np.isfinite(self.mu_inc)):
            bad("mu_inc", "expected a finite value > 1")
        if not (self.mu_max > self.mu):
            bad("mu_max", "expected a value > mu")
        if not (self.min_grad >= 0):
            bad("min_grad", "expected a value >= 0")
        if not (self.goal >= 0):
            bad("goal", "expected a value >= 0")


# ---------------------------------------------------------------- the network in normalised units
# Parameter vector theta = [w1 (H), b1 (H), w2 (H), b2] acting on x in [-1, 1], output y in [-1, 1].


def n_params(hidden: int) -> int:
    """Number of weights and biases of an H-unit network: 3H + 1."""
    return 3 * hidden + 1


def unpack(theta: np.ndarray, hidden: int):
    """Splits theta into (w1, b1, w2, b2)."""
    h = hidden
    return theta[:h], theta[h : 2 * h], theta[2 * h : 3 * h], float(theta[3 * h])


def net_forward(theta: np.ndarray, x: np.ndarray, hidden: int) -> np.ndarray:
    """Normalised network output y(x) = w2 . tanh(w1 x + b1) + b2, shape of x."""
    w1, b1, w2, b2 = unpack(theta, hidden)
    return np.tanh(np.multiply.outer(x, w1) + b1) @ w2 + b2


def net_jacobian(theta: np.ndarray, x: np.ndarray, hidden: int):
    """Output y (N,) and its Jacobian dy/dtheta (N, 3H + 1)."""
    w1, b1, w2, b2 = unpack(theta, hidden)
    a = np.tanh(np.multiply.outer(x, w1) + b1)  # (N, H)
    y = a @ w2 + b2
    da = (1.0 - a * a) * w2  # dy/dz, (N, H)
    jac = np.empty((x.shape[0], n_params(hidden)))
    jac[:, :hidden] = da * x[:, None]
    jac[:, hidden : 2 * hidden] = da
    jac[:, 2 * hidden : 3 * hidden] = a
    jac[:, 3 * hidden] = 1.0
    return y, jac


def nguyen_widrow(hidden: int, rng: np.random.Generator) -> np.ndarray:
    """Initial theta by Nguyen-Widrow for inputs in [-1, 1] (see the module docstring)."""
    mag = 2.0 * 0.7 * hidden  # 0.7 H^(1/R) with R = 1 input, scaled to tansig's active range [-2, 2]
    sign = np.where(rng.random(hidden) < 0.5, -1.0, 1.0)
    w1 = mag * sign
    if hidden == 1:
        b1 = mag * rng.uniform(-1.0, 1.0, 1)
    else:
        b1 = mag * np.linspace(-1.0, 1.0, hidden) * sign
    w2 = rng.uniform(-1.0, 1.0, hidden)
    b2 = rng.uniform(-1.0, 1.0)
    return np.concatenate([w1, b1, w2, [b2]])


# ---------------------------------------------------------------- Levenberg-Marquardt


@dataclass
class LMResult:
    """Outcome of :func:`levenberg_marquardt` (MSEs in normalised output units)."""

    theta: np.ndarray  # parameters of the best epoch (validation, or training without validation)
    best_epoch: int  # epoch those parameters come from (0 = the initialisation)
    epochs: int  # epochs run
    stop_reason: str  # "validation stop", "max epochs", "min gradient", "mu max", "goal"
    train_mse: list  # training MSE after each epoch, index 0 = initialisation
    val_mse: list  # validation MSE after each epoch (empty without validation)
    mu: list  # mu after each epoch


def levenberg_marquardt(
    theta0, x_train, t_train, hidden: int, x_val=None, t_val=None, settings: LMSettings | None = None
) -> LMResult:
    """MATLAB ``trainlm``-style Levenberg-Marquardt with validation early stopping.

    Parameters
    ----------
    theta0 : ndarray, shape (3H + 1,)
        Initial parameters in normalised units.
    x_train, t_train : ndarray, shape (N,)
        Normalised inputs and targets.
    hidden : int
        H.
    x_val, t_val : ndarray, shape (V,), optional
        Validation set. Without it there is no early stopping and the last
        (lowest training MSE) parameters are returned.
    settings : LMSettings, optional

    Returns
    -------
    LMResult
    """
    cfg = settings or LMSettings()
    theta = np.array(theta0, dtype=float)
    use_val = x_val is not None and len(x_val) > 0
    n = x_train.shape[0]
    eye = np.eye(theta.size)

    def val_perf(th):
        r = net_forward(th, x_val, hidden) - t_val
        return float(r @ r) / len(x_val)

    y, jac = net_jacobian(theta, x_train, hidden)
    e = y - t_train
    perf = float(e @ e) / n
    train_curve, val_curve, mu_curve = [perf], [], [cfg.mu]
    mu = cfg.mu
    best_theta, best_epoch = theta.copy(), 0
    if use_val:
        best_vperf = val_perf(theta)
        val_curve.append(best_vperf)
    val_fail = 0
    epoch = 0
    reason = "max epochs"
    while True:
        jj = jac.T @ jac
        je = jac.T @ e
        grad_norm = 2.0 * float(np.linalg.norm(je)) / n
        if perf <= cfg.goal:
            reason = "goal"
            break
        if grad_norm < cfg.min_grad:
            reason = "min gradient"
            break
        if mu > cfg.mu_max:
            reason = "mu max"
            break
        if use_val and val_fail >= cfg.max_fail:
            reason = "validation stop"
            break
        if epoch >= cfg.epochs:
            reason = "max epochs"
            break
        epoch += 1
        while mu <= cfg.mu_max:
            try:
                step = np.linalg.solve(jj + mu * eye, -je)
            except np.linalg.LinAlgError:
                mu *= cfg.mu_inc
                continue
            cand = theta + step
            y2, jac2 = net_jacobian(cand, x_train, hidden)
            e2 = y2 - t_train
            perf2 = float(e2 @ e2) / n
            if np.isfinite(perf2) and perf2 < perf:
                theta, y, jac, e, perf = cand, y2, jac2, e2, perf2
                mu = max(mu * cfg.mu_dec, 1e-20)
                break
            mu *= cfg.mu_inc
        train_curve.append(perf)
        mu_curve.append(mu)
        if use_val:
            vperf = val_perf(theta)
            val_curve.append(vperf)
            if vperf < best_vperf:
                best_vperf, best_theta, best_epoch, val_fail = vperf, theta.copy(), epoch, 0
            else:
                val_fail += 1
        else:
            best_theta, best_epoch = theta.copy(), epoch
    return LMResult(
        theta=best_theta,
        best_epoch=best_epoch,
        epochs=epoch,
        stop_reason=reason,
        train_mse=train_curve,
        val_mse=val_curve,
        mu=mu_curve,
    )


# ---------------------------------------------------------------- DepthModel.fit


def _bounds(name: str, a: np.ndarray) -> tuple[float, float]:
    lo, hi = float(a.min()), float(a.max())
    if not hi > lo:
        raise ValueError(f"{name}: all training values equal ({lo}); mapminmax needs a spread")
    return lo, hi


def fit_network(
    s,
    d,
    hidden: int = 1,
    *,
    make,
    seed: int = 0,
    restarts: int = 5,
    val_fraction: float = 0.2,
    max_fail: int = 6,
    epochs: int = 1000,
    groups=None,
    settings: LMSettings | None = None,
    robust: bool = False,
    trim_k: float = 3.0,
    max_rounds: int = 3,
    cos_theta=None,
    slope_core: float = 0.5,
    slope_refit: bool = True,
):
    """Fits a depth network to (s, d) tuples; see the module docstring.

    The implementation of :meth:`cavityplan.DepthModel.fit` (call that, or
    :func:`cavityplan.fit_depth_model`): this module works on arrays and builds each fitted
    model through ``make``, so it imports no model class (no ``model`` <-> ``fitting`` cycle).

    Parameters
    ----------
    s, d : array_like, shape (N,)
        Distances to the laser centre and depths of cut (mm).
    hidden : int
        Number of hidden units H (1 = the paper's SLP).
    make : callable
        ``make(w1, b1, w2, b2, s_range, d_range, absorption_length_mm=0.0)`` -> the model
        (e.g. :class:`cavityplan.DepthModel`); it must be callable on s and accept ``fit_info_``.
    seed : int
        Seeds the train/validation split and every restart's initialisation.
    restarts : int
        Number of initialisations tried (>= 1); the lowest validation MSE wins.
    val_fraction : float
        Share of the tuples held out for early stopping, in [0, 0.5); 0 trains
        without validation (to convergence).
    max_fail, epochs : int
        Early-stopping patience and epoch cap (override ``settings``). ``epochs`` caps each
        Levenberg-Marquardt run (MATLAB's ``trainParam.epochs``): a fit makes ``restarts``
        runs, again per robust round (at most ``max_rounds``) and for the slope refit, so it
        runs at most ``epochs * restarts`` epochs per fit of f; ``fit_info_["epochs_total"]``
        counts them, and each run's ``stop_reason`` (``fit_info_["restarts"]``) says which
        limit or test ended it.
    groups : array_like, shape (N,), optional
        Cavity index of each tuple; when given at least two distinct cavities are required.
    settings : LMSettings, optional
        Further Levenberg-Marquardt settings.
    robust : bool
        Not in the paper (off by default): after the fit, drop the tuples whose
        residual is more than ``trim_k`` robust sigmas (1.4826 MAD) from the median
        residual and fit again on the rest (new split, new mapminmax), up to
        ``max_rounds`` times or until nothing more is dropped. Guards against a
        training cavity whose reconstruction failed (a band of wrong depths).
    trim_k : float
        Trimming threshold in robust sigmas (> 0).
    max_rounds : int
        Maximum number of refits.
    cos_theta : array_like, shape (N,), optional
        Cosine of the local incidence angle of each tuple's shot (between -v_c and the
        upward normal of its pre-surface; one value per cavity). Needs ``groups`` with at
        least three cavities. Then the absorption length of the slope term is fitted by
        :func:`fit_absorption_length` (on the flat fit), f is refitted on the depths
        brought to normal incidence (``d - l ln(cos theta)`` where d > 0), and the model
        carries ``absorption_length_mm``; ``fit_info_["slope"]`` holds the estimate,
        its standard error and the per-cavity offsets. Without it: l = 0 (the paper's model).
    slope_core : float
        Share of the crater's peak depth above which a tuple counts as crater core in
        that estimate, in (0, 1).
    slope_refit : bool
        Refit f on the depths brought to normal incidence (default). False keeps the flat
        fit's f (the profile at the training cavities' mean incidence) and only attaches l,
        so that flat single-shot predictions stay exactly those of the paper's fit.

    Returns
    -------
    DepthModel
        With ``fit_info_`` holding: hidden, seed, n_train, n_val, the chosen
        restart, its training/validation MSE curves (mm^2, per epoch),
        best (stopping) epoch, stop reason, and a summary of every restart;
        with ``robust``, also ``robust`` (rounds, tuples kept and dropped).

    Raises
    ------
    ValueError
        Non-1-D, mismatched or non-finite s/d, too few tuples (fewer than
        2 (3H + 1)), s or d without spread, fewer than two cavities in
        ``groups``, or bad settings.
    """

    s = as_float_array("s", s, ndim=1)
    d = as_float_array("d", d, ndim=1)
    if s.shape != d.shape:
        raise ValueError(f"d: expected ({s.shape[0]},) to match s, got {d.shape}")
    if not isinstance(hidden, (int, np.integer)) or hidden < 1:
        raise ValueError(f"hidden: expected an integer >= 1, got {hidden!r}")
    if not isinstance(restarts, (int, np.integer)) or restarts < 1:
        raise ValueError(f"restarts: expected an integer >= 1, got {restarts!r}")
    if not (0.0 <= val_fraction < 0.5):
        raise ValueError(f"val_fraction: expected a value in [0, 0.5), got {val_fraction!r}")
    need = 2 * n_params(hidden)
    if s.shape[0] < need:
        raise ValueError(f"s: too few tuples for H = {hidden}: need at least {need}, got {s.shape[0]}")
    if groups is not None:
        g = np.asarray(groups)
        if g.shape != s.shape:
            raise ValueError(f"groups: expected ({s.shape[0]},) to match s, got {g.shape}")
        distinct = np.unique(g)
        if distinct.size < 2:
            raise ValueError(
                f"groups: training data must come from at least two cavities, got {distinct.size} ({distinct.tolist()})"
            )
    if not (np.isfinite(trim_k) and trim_k > 0):
        raise ValueError(f"trim_k: expected a value > 0, got {trim_k!r}")
    if not isinstance(max_rounds, (int, np.integer)) or max_rounds < 1:
        raise ValueError(f"max_rounds: expected an integer >= 1, got {max_rounds!r}")
    if cos_theta is not None:
        cos_theta = as_float_array("cos_theta", cos_theta, ndim=1)
        if cos_theta.shape != s.shape:
            raise ValueError(f"cos_theta: expected ({s.shape[0]},) to match s, got {cos_theta.shape}")
        if groups is None:
            raise ValueError("cos_theta: needs groups (the cavity of each tuple) to fit the slope term")
    kw = dict(hidden=hidden, seed=seed, restarts=restarts, val_fraction=val_fraction, max_fail=max_fail, epochs=epochs, settings=settings, make=make)
    model = _fit_once(s, d, **kw)
    if not robust:
        if cos_theta is not None:
            model = _with_slope(model, s, d, np.asarray(groups), cos_theta, slope_core, kw, slope_refit)
        return model
    keep = np.ones(s.shape[0], bool)
    rounds = []
    for _ in range(max_rounds):
        r = model(s) - d
        med = np.median(r[keep])
        sigma = 1.4826 * np.median(np.abs(r[keep] - med))
        new = np.abs(r - med) <= trim_k * max(sigma, 1e-12)
        if np.array_equal(new, keep) or new.sum() < 2 * n_params(hidden):
            break
        keep = new
        model = _fit_once(s[keep], d[keep], **kw)
        rounds.append({"kept": int(keep.sum()), "dropped": int((~keep).sum()), "sigma_mm": float(sigma)})
    model.fit_info_["robust"] = {"trim_k": float(trim_k), "rounds": rounds, "kept": int(keep.sum()), "dropped": int((~keep).sum())}
    if cos_theta is not None:
        robust_info = model.fit_info_["robust"]
        model = _with_slope(model, s[keep], d[keep], np.asarray(groups)[keep], cos_theta[keep], slope_core, kw, slope_refit)
        model.fit_info_["robust"] = robust_info
    return model


def fit_absorption_length(model, s, d, groups, cos_theta, *, core: float = 0.5) -> dict:
    """Absorption length l of the slope term from cavities shot at different incidences.

    Estimator (two-stage, per-cavity offsets): under ``d = f(s) + l ln(cos theta)`` the
    crater core of a cavity shot at incidence theta_i sits ``l ln(cos theta_i)`` above
    the normal-incidence profile; shot-to-shot variation (energy, spot size) adds a
    cavity-wide offset e_i of its own. So with f fitted to all cavities (``model``):

    1. per cavity i, o_i = mean of (d - f(s)) over its core tuples, those with
       f(s) >= ``core`` x max f (well inside the crater, where the clamp at 0 does
       not act);
    2. ordinary least squares o_i = a + l g_i with g_i = ln(cos theta_i) (the intercept
       a absorbs the mean offset, which the flat fit already put into f);
    3. standard error of l from the residual scatter of the offsets (n - 2 degrees of
       freedom), i.e. the shot-to-shot offsets e_i set the uncertainty: it shrinks
       with the spread of ln(cos theta) across cavities (about 0.05 over the galvo
       tilts of an ordinary set, 0.2 for a calibration set tilted 30-60 degrees).

    The reported ``absorption_length_mm`` is the estimate clipped at 0 (a slope cannot
    add fluence); ``raw_mm`` is the unclipped OLS value.

    Parameters
    ----------
    model : DepthModel
        f fitted on these tuples.
    s, d : ndarray, shape (N,)
        Tuples (mm).
    groups : ndarray, shape (N,)
        Cavity of each tuple.
    cos_theta : ndarray, shape (N,)
        Incidence cosine of each tuple's cavity, in [0.1, 1] (constant per cavity).
    core : float
        Core threshold as a share of the peak depth, in (0, 1).

    Returns
    -------
    dict
        ``absorption_length_mm``, ``raw_mm``, ``se_mm`` (from ``dof`` = cavities - 2
        degrees of freedom: with 3 cavities a rough figure), ``dof``, ``intercept_mm``, ``n_cavities``, ``method``, and per cavity
        ``cavities`` (group, ln_cos, offset_mm, core tuples).

    Raises
    ------
    ValueError
        Fewer than three cavities with core tuples, cos theta outside [0.1, 1] or
        varying within a cavity, no spread of cos theta, or ``core`` outside (0, 1).
    """
    rows, _ = _core_offsets(model, s, d, groups, cos_theta, core)
    if len(rows) < 3:
        raise ValueError(f"groups: the slope term needs at least three cavities with crater-core tuples, got {len(rows)}")
    g = np.array([r["ln_cos"] for r in rows])
    o = np.array([r["offset_mm"] for r in rows])
    gc = g - g.mean()
    sxx = float(gc @ gc)
    if sxx < 1e-12:
        raise ValueError("cos_theta: all cavities were shot at the same incidence; the slope term cannot be fitted")
    slope = float(gc @ (o - o.mean())) / sxx
    intercept = float(o.mean() - slope * g.mean())
    dof = len(rows) - 2
    res = o - intercept - slope * g
    se = float(np.sqrt(float(res @ res) / dof / sxx))
    return {
        "method": "per-cavity core offsets (d - f(s) where f >= core max f) regressed on ln cos(theta), OLS with intercept",
        "absorption_length_mm": max(slope, 0.0),
        "raw_mm": slope,
        "se_mm": se,
        "dof": dof,
        "intercept_mm": intercept,
        "n_cavities": len(rows),
        "ln_cos_spread": float(np.sqrt(sxx / len(rows))),
        "core": float(core),
        "cavities": rows,
    }


def _core_offsets(model, s, d, groups, cos_theta, core, prefix: str = ""):
    """Per-cavity crater-core offsets o_i = mean(d - f(s)) where f >= core max f, and max f."""
    s = as_float_array(prefix + "s", s, ndim=1)
    d = as_float_array(prefix + "d", d, ndim=1)
    c = as_float_array(prefix + "cos_theta", cos_theta, ndim=1)
    g_all = np.asarray(groups)
    if not (s.shape == d.shape == c.shape == g_all.shape):
        raise ValueError(f"{prefix}s, d, groups, cos_theta: expected one shape, got {s.shape}, {d.shape}, {g_all.shape}, {c.shape}")
    if not (0.0 < core < 1.0):
        raise ValueError(f"core: expected a value in (0, 1), got {core!r}")
    if np.any((c < 0.1) | (c > 1.0)):
        bad = c[(c < 0.1) | (c > 1.0)][0]
        raise ValueError(f"{prefix}cos_theta: expected values in [0.1, 1] (incidence up to 84 degrees), got {bad}")
    f = model(s)
    fmax = float(f.max())
    rows = []
    for gid in np.unique(g_all):
        m = g_all == gid
        cg = c[m]
        if np.ptp(cg) > 1e-9:
            raise ValueError(f"{prefix}cos_theta: cavity {gid!r} has varying values ({cg.min()}..{cg.max()}); one value per cavity")
        sel = m & (f >= core * fmax)
        if not np.any(sel):
            continue
        rows.append({"group": gid.item() if hasattr(gid, "item") else gid, "ln_cos": float(np.log(cg[0])), "offset_mm": float(np.mean(d[sel] - f[sel])), "core_tuples": int(sel.sum())})
    return rows, fmax


def fit_absorption_lengths_pooled(sets, *, core: float = 0.5) -> dict:
    """Absorption lengths of several settings of one laser, from their incidences pooled.

    Why: one ordinary dataset's galvo tilts spread ln(cos theta) by only ~0.04, so the
    per-setting estimate of :func:`fit_absorption_length` is mostly shot-to-shot noise.
    Under the blow-off law the crater's central depth is d0_i = l_i ln(F0_i / F_th,i), so
    l_i = Lambda_i d0_i with Lambda_i = 1 / ln(peak fluence / threshold). Assuming Lambda
    common to the settings (one laser, one beam; the settings differ in tissue and energy),
    the normalised core offsets of every cavity of every setting follow one line:

        o_ij / d0_i = a_i + Lambda ln(cos theta_ij) + noise

    (a_i: one intercept per setting, as in the per-setting fit), fitted by OLS on all
    cavities together; then l_i = Lambda d0_i with d0_i the peak depth of setting i's flat
    fit. The standard error of Lambda comes from the pooled residual scatter
    (cavities - settings - 1 degrees of freedom); that of l_i is d0_i times it. The
    assumption costs the spread of ln(F0 / F_th) over the settings (on the simulator
    d0 / l is 2.9-3.5 over its nine settings, i.e. +-9 %, see ``docs/slope-model.md``);
    ``lambda_per_setting`` in the result holds the per-setting slopes so that a user can
    check it on their data.

    Parameters
    ----------
    sets : mapping name -> (model, s, d, groups, cos_theta)
        Per setting: its flat fit f (:class:`~cavityplan.DepthModel`), its tuples (mm), the
        cavity of each tuple and the incidence cosine of each tuple's cavity (as
        :func:`fit_absorption_length`).
    core : float
        Core threshold as a share of each setting's peak depth, in (0, 1).

    Returns
    -------
    dict
        ``lambda`` (1/ln(F0/F_th)), ``lambda_raw``, ``lambda_se``, ``dof``, ``n_cavities``,
        ``n_settings``, ``ln_cos_spread``, ``method`` and ``settings``: per name
        ``absorption_length_mm`` (clipped at 0), ``raw_mm``, ``se_mm``, ``peak_depth_mm``,
        ``lambda_per_setting`` and ``cavities`` (as :func:`fit_absorption_length`).

    Raises
    ------
    ValueError
        No settings, a setting with fewer than two cavities with core tuples (naming it),
        fewer than one degree of freedom, no spread of cos theta within the settings, or
        the errors of :func:`fit_absorption_length` on a setting's inputs (naming it).
    """
    if not hasattr(sets, "items") or len(sets) == 0:
        raise ValueError("sets: expected a non-empty mapping of setting name -> (model, s, d, groups, cos_theta)")
    per = {}
    for name, val in sets.items():
        try:
            model, s, d, groups, cos_theta = val
        except (TypeError, ValueError):
            raise ValueError(f"sets[{name!r}]: expected (model, s, d, groups, cos_theta)") from None
        rows, fmax = _core_offsets(model, s, d, groups, cos_theta, core, prefix=f"sets[{name!r}]: ")
        if len(rows) < 2:
            raise ValueError(f"sets[{name!r}]: needs at least two cavities with crater-core tuples, got {len(rows)}")
        if not fmax > 0:
            raise ValueError(f"sets[{name!r}]: the flat fit cuts nothing (peak depth {fmax})")
        per[name] = (rows, fmax)
    num = den = 0.0
    n = 0
    for rows, fmax in per.values():
        g = np.array([r["ln_cos"] for r in rows])
        y = np.array([r["offset_mm"] for r in rows]) / fmax
        gc = g - g.mean()
        num += float(gc @ (y - y.mean()))
        den += float(gc @ gc)
        n += len(rows)
    if den < 1e-12:
        raise ValueError("cos_theta: no setting has cavities at different incidences; the slope term cannot be fitted")
    lam = num / den
    dof = n - len(per) - 1
    if dof < 1:
        raise ValueError(f"sets: {n} cavities in {len(per)} settings leave no degree of freedom for the pooled fit")
    rss = 0.0
    out = {}
    for name, (rows, fmax) in per.items():
        g = np.array([r["ln_cos"] for r in rows])
        y = np.array([r["offset_mm"] for r in rows]) / fmax
        res = (y - y.mean()) - lam * (g - g.mean())
        rss += float(res @ res)
        gc = g - g.mean()
        own = float(gc @ (y - y.mean())) / float(gc @ gc) if float(gc @ gc) > 1e-12 else None
        out[name] = {"peak_depth_mm": fmax, "lambda_per_setting": own, "cavities": rows}
    se = float(np.sqrt(rss / dof / den))
    for v in out.values():
        v["raw_mm"] = lam * v["peak_depth_mm"]
        v["absorption_length_mm"] = max(v["raw_mm"], 0.0)
        v["se_mm"] = se * v["peak_depth_mm"]
    return {
        "method": "pooled over settings: core offsets / peak depth regressed on ln cos(theta), one intercept per setting, common slope Lambda = 1/ln(F0/F_th); l_i = Lambda d0_i",
        "lambda": max(lam, 0.0),
        "lambda_raw": lam,
        "lambda_se": se,
        "dof": dof,
        "n_cavities": n,
        "n_settings": len(per),
        "ln_cos_spread": float(np.sqrt(den / n)),
        "core": float(core),
        "settings": out,
    }


def _with_slope(model, s, d, groups, cos_theta, core, kw, refit=True):
    """The fitted slope term on ``model``: f refitted on the depths at normal incidence."""
    est = fit_absorption_length(model, s, d, groups, cos_theta, core=core)
    l_abs = est["absorption_length_mm"]
    if l_abs > 0 and refit:
        # Inside the crater (d > 0) the measured depth is f + l ln cos; bring it to normal incidence.
        d_flat = np.where(d > 0, d - l_abs * np.log(cos_theta), d)
        flat = _fit_once(s, d_flat, **kw)
    else:
        flat = model
    out = kw["make"](flat.w1, flat.b1, flat.w2, flat.b2, flat.s_range, flat.d_range, absorption_length_mm=l_abs)
    out.fit_info_ = {**flat.fit_info_, "slope": {**est, "f_refitted_at_normal_incidence": bool(l_abs > 0 and refit)}}
    return out


def _fit_once(s, d, *, hidden, seed, restarts, val_fraction, max_fail, epochs, settings, make):
    """One fit on validated inputs (see :func:`fit_network`)."""
    base = settings or LMSettings()
    cfg = LMSettings(**{**asdict(base), "max_fail": max_fail, "epochs": epochs})

    ss = np.random.SeedSequence(seed)
    split_seq, *init_seqs = ss.spawn(1 + restarts)
    n = s.shape[0]
    n_val = int(round(val_fraction * n))
    perm = np.random.default_rng(split_seq).permutation(n)
    val_idx, train_idx = np.sort(perm[:n_val]), np.sort(perm[n_val:])

    s_range = _bounds("s", s[train_idx])
    d_range = _bounds("d", d[train_idx])
    x = (s - s_range[0]) / (s_range[1] - s_range[0]) * 2 - 1
    t = (d - d_range[0]) / (d_range[1] - d_range[0]) * 2 - 1
    x_tr, t_tr = x[train_idx], t[train_idx]
    x_va, t_va = (x[val_idx], t[val_idx]) if n_val else (None, None)

    scale = ((d_range[1] - d_range[0]) / 2) ** 2  # normalised MSE -> mm^2
    runs = []
    best = None
    for r, seq in enumerate(init_seqs):
        theta0 = nguyen_widrow(hidden, np.random.default_rng(seq))
        res = levenberg_marquardt(theta0, x_tr, t_tr, hidden, x_va, t_va, cfg)
        tr = float(np.mean((net_forward(res.theta, x_tr, hidden) - t_tr) ** 2))
        va = float(np.mean((net_forward(res.theta, x_va, hidden) - t_va) ** 2)) if n_val else float("nan")
        score = va if n_val else tr
        runs.append(
            {
                "restart": r,
                "best_epoch": res.best_epoch,
                "epochs": res.epochs,
                "stop_reason": res.stop_reason,
                "train_mse_mm2": tr * scale,
                "val_mse_mm2": va * scale,
            }
        )
        if not np.isfinite(score):
            continue
        if best is None or score < best[0]:
            best = (score, r, res)
    if best is None:
        raise RuntimeError("fit: every restart ended with a non-finite error")
    _, r_best, res = best
    w1, b1, w2, b2 = unpack(res.theta, hidden)
    model = make(w1, b1, w2, b2, s_range, d_range)
    model.fit_info_ = {
        "method": "levenberg-marquardt (trainlm-style), mapminmax, Nguyen-Widrow init, validation early stopping",
        "hidden": int(hidden),
        "seed": int(seed),
        "n_train": int(train_idx.size),
        "n_val": int(n_val),
        "settings": asdict(cfg),
        "chosen_restart": int(r_best),
        "best_epoch": int(res.best_epoch),
        "epochs": int(res.epochs),
        "epochs_total": int(sum(run["epochs"] for run in runs)),
        "stop_reason": res.stop_reason,
        "train_mse_mm2": [v * scale for v in res.train_mse],
        "val_mse_mm2": [v * scale for v in res.val_mse],
        "restarts": runs,
    }
    return model


def __getattr__(name):
    # The old import path ``cavityplan.fitting.fit_depth_model`` (it moved to ``cavityplan.model``
    # so that this module imports no model class); resolved lazily, on use only.
    if name == "fit_depth_model":
        from .model import fit_depth_model

        return fit_depth_model
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
