//! Adaptive Gauss-Kronrod (G7/K15) quadrature of the five metric integrands.
//!
//! Two drivers share the rule:
//!
//! * [`line`]: a 1-D integral of the five quantities of a pair of depth
//!   values `(D_pred, D_truth)` along a segment, with a weight. Pieces are
//!   split where `D_pred`, `D_truth` or `D_pred - D_truth` changes sign between
//!   two of the 17 points a piece samples (its endpoints and 15 Kronrod nodes),
//!   at the root refined to ~1e-12 of the piece length: there the integrands
//!   have their kinks (clamping at 0, min/max). Pieces without a sign change are
//!   refined globally (largest error first) until the summed |K15 - G7|
//!   estimates meet the tolerance.
//! * [`outer`]: a 1-D integral of a vector-valued function (the line integrals
//!   of the 2-D path), adaptive the same way, whose pieces also carry the
//!   inner integrals' own error estimates.
//!
//! The error estimate |K15 - G7| per piece is conservative on smooth pieces
//! (K15's own error is far smaller); it is summed per quantity.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// The five integrands, in this order: D_pred+, D_truth+, min, (D_truth+ - D_pred+)+,
/// (D_pred+ - D_truth+)+, where x+ = max(x, 0).
pub type Q = [f64; 5];

pub const ZERO: Q = [0.0; 5];

// QUADPACK's digits, kept as published.
#[allow(clippy::excessive_precision)]
/// Kronrod nodes of the 15-point rule on [-1, 1] (positive half, descending; QUADPACK qk15).
const XGK: [f64; 8] = [
    0.991_455_371_120_812_639_206_854_697_526_329,
    0.949_107_912_342_758_524_526_189_684_047_851,
    0.864_864_423_359_769_072_789_712_788_640_926,
    0.741_531_185_599_394_439_863_864_773_280_788,
    0.586_087_235_467_691_130_294_144_845_693_013,
    0.405_845_151_377_397_166_906_606_412_076_961,
    0.207_784_955_007_898_467_600_689_403_773_245,
    0.0,
];
#[allow(clippy::excessive_precision)]
/// Kronrod weights matching [`XGK`].
const WGK: [f64; 8] = [
    0.022_935_322_010_529_224_963_732_008_058_970,
    0.063_092_092_629_978_553_290_700_663_189_204,
    0.104_790_010_322_250_183_839_876_322_541_518,
    0.140_653_259_715_525_918_745_189_590_510_238,
    0.169_004_726_639_267_902_826_583_426_598_550,
    0.190_350_578_064_785_409_913_256_402_421_014,
    0.204_432_940_075_298_892_414_161_999_234_649,
    0.209_482_141_084_727_828_012_999_174_891_714,
];
#[allow(clippy::excessive_precision)]
/// Gauss 7-point weights of the Kronrod nodes XGK[1], XGK[3], XGK[5], XGK[7].
const WG: [f64; 4] = [
    0.129_484_966_168_869_693_270_611_432_679_082,
    0.279_705_391_489_276_667_901_467_771_423_780,
    0.381_830_050_505_118_944_950_369_775_488_975,
    0.417_959_183_673_469_387_755_102_040_816_327,
];

#[allow(clippy::excessive_precision)]
/// Kronrod nodes of the 7-point rule (positive half, descending; QUADPACK qk7 digits).
const XGK7: [f64; 4] = [
    0.960_491_268_708_020_283_423_507_092_629_080,
    0.774_596_669_241_483_377_035_853_079_956_480,
    0.434_243_749_346_802_558_002_071_502_844_628,
    0.0,
];
#[allow(clippy::excessive_precision)]
const WGK7: [f64; 4] = [
    0.104_656_226_026_467_265_193_823_857_192_073,
    0.268_488_089_868_333_440_728_569_280_666_710,
    0.401_397_414_775_962_222_905_051_818_618_432,
    0.450_916_538_658_474_142_345_110_087_045_571,
];
/// Gauss 3-point weights of XGK7[1] and XGK7[3].
#[allow(clippy::excessive_precision)]
const WG3: [f64; 2] = [
    0.555_555_555_555_555_555_555_555_555_555_556,
    0.888_888_888_888_888_888_888_888_888_888_889,
];

#[allow(clippy::excessive_precision)]
/// Kronrod nodes of the 21-point rule (positive half, descending; QUADPACK qk21 digits).
const XGK21: [f64; 11] = [
    0.995_657_163_025_808_080_735_527_280_689_003,
    0.973_906_528_517_171_720_077_964_012_084_452,
    0.930_157_491_355_708_226_001_207_180_059_508,
    0.865_063_366_688_984_510_732_096_688_423_493,
    0.780_817_726_586_416_897_063_717_578_345_042,
    0.679_409_568_299_024_406_234_327_365_114_874,
    0.562_757_134_668_604_683_339_000_099_272_694,
    0.433_395_394_129_247_190_799_265_943_165_784,
    0.294_392_862_701_460_198_131_126_603_103_866,
    0.148_874_338_981_631_210_884_826_001_129_720,
    0.0,
];
#[allow(clippy::excessive_precision)]
/// Kronrod weights matching [`XGK21`].
const WGK21: [f64; 11] = [
    0.011_694_638_867_371_874_278_064_396_062_192,
    0.032_558_162_307_964_727_478_818_972_459_390,
    0.054_755_896_574_351_996_031_381_300_244_580,
    0.075_039_674_810_919_952_767_043_140_916_190,
    0.093_125_454_583_697_605_535_065_465_083_366,
    0.109_387_158_802_297_641_899_210_590_325_805,
    0.123_491_976_262_065_851_077_958_109_831_074,
    0.134_709_217_311_473_325_928_054_001_771_707,
    0.142_775_938_577_060_080_797_094_273_138_717,
    0.147_739_104_901_338_491_374_841_515_972_068,
    0.149_445_554_002_916_905_664_936_468_389_821,
];
#[allow(clippy::excessive_precision)]
/// Gauss 10-point weights of the Kronrod nodes XGK21[1], XGK21[3], ..., XGK21[9].
const WG10: [f64; 5] = [
    0.066_671_344_308_688_137_593_568_809_893_332,
    0.149_451_349_150_580_593_145_776_339_657_697,
    0.219_086_362_515_982_043_995_534_934_228_163,
    0.269_266_719_309_996_355_091_226_921_569_469,
    0.295_524_224_714_752_870_173_892_994_651_338,
];

/// A Gauss-Kronrod pair: K15/G7 (default), K7/G3 (for the many short pieces between
/// the lines of a grid, where the fields are nearly polynomial) or K21/G10 (for an outer
/// integrand that is smooth piece by piece, where the higher degree saves bisections).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rule {
    K15,
    K7,
    K21,
}

/// The most nodes of a [`Rule`].
pub const MAX_NODES: usize = 21;

/// The rule on [-1, 1] in increasing order from the positive half of its Kronrod nodes
/// (descending, 0 last) and their weights; the Gauss weights `wg` belong to the odd entries.
const fn build<const N: usize, const H: usize>(
    x: &[f64; H],
    wk: &[f64; H],
    wg: &[f64],
) -> [(f64, f64, f64); N] {
    assert!(N == 2 * H - 1 && wg.len() == H / 2);
    let mut r = [(0.0, 0.0, 0.0); N];
    let mut i = 0;
    while i < H {
        let g = if i % 2 == 1 { wg[i / 2] } else { 0.0 };
        r[i] = (-x[i], wk[i], g);
        r[N - 1 - i] = (x[i], wk[i], g);
        i += 1;
    }
    r
}

const R15: [(f64, f64, f64); 15] = build(&XGK, &WGK, &WG);
const R21: [(f64, f64, f64); 21] = build(&XGK21, &WGK21, &WG10);
const R7: [(f64, f64, f64); 7] = build(&XGK7, &WGK7, &WG3);

impl Rule {
    /// Nodes on [-1, 1] in increasing order with (Kronrod, Gauss) weights, 0 off-Gauss.
    pub fn nodes(self) -> &'static [(f64, f64, f64)] {
        match self {
            Rule::K15 => &R15,
            Rule::K7 => &R7,
            Rule::K21 => &R21,
        }
    }
    /// K15 for a few long pieces, K7 when the structure already cuts the range finely.
    pub fn for_pieces(n: usize) -> Rule {
        if n > 8 {
            Rule::K7
        } else {
            Rule::K15
        }
    }
}

/// The five integrands at one point.
#[inline]
pub fn quantities(dp: f64, dt: f64) -> Q {
    let a = dp.max(0.0);
    let b = dt.max(0.0);
    let m = a.min(b);
    [a, b, m, b - m, a - m]
}

/// Shared work limit (evaluations of the pair of fields). A hard limit: [`Budget::take`]
/// refuses a request that would pass `max` and marks the budget `out`, after which every
/// driver stops at once, so `used <= max` always holds. A field value that is NaN marks the
/// budget `nan` and stops the work the same way (the caller reports it as an error).
#[derive(Debug, Clone, Copy)]
pub struct Budget {
    pub used: usize,
    pub max: usize,
    /// A request was refused: the work in progress is incomplete and was rolled back.
    pub out: bool,
    /// A field evaluated to NaN: "pred" or "truth".
    pub nan: Option<&'static str>,
    /// Refinement stops here (a first pass may go on to `max`): lets a caller cap the share
    /// one inner line may spend, so that one hard line cannot starve the outer first pass.
    pub soft: usize,
}

impl Budget {
    pub fn new(max: usize) -> Self {
        Budget {
            used: 0,
            max,
            out: false,
            nan: None,
            soft: usize::MAX,
        }
    }
    pub fn exhausted(&self) -> bool {
        self.used >= self.max.min(self.soft) || self.stopped()
    }
    /// Charges `n` evaluations if they fit; otherwise marks the budget out and refuses.
    pub fn take(&mut self, n: usize) -> bool {
        if self.stopped() || self.used + n > self.max {
            self.out |= self.nan.is_none();
            return false;
        }
        self.used += n;
        true
    }
    /// Stopped: out of budget or NaN seen.
    pub fn stopped(&self) -> bool {
        self.out || self.nan.is_some()
    }
}

/// An evaluated piece, ordered by its scalar error for the max-heap.
#[derive(Debug, Clone, Copy)]
struct Piece {
    a: f64,
    b: f64,
    k: Q,
    err: Q,
    key: f64,
}

/// Value, error and piece count re-summed from the pieces: the running sums drift by
/// rounding after many add/subtract steps.
fn resum(heap: &BinaryHeap<Piece>, done: &[Piece]) -> (Q, Q, usize) {
    let mut value = ZERO;
    let mut err = ZERO;
    for p in heap.iter().chain(done.iter()) {
        add(&mut value, &p.k, 1.0);
        add(&mut err, &p.err, 1.0);
    }
    (value, err, heap.len() + done.len())
}

impl PartialEq for Piece {
    fn eq(&self, o: &Self) -> bool {
        self.key.total_cmp(&o.key) == Ordering::Equal
    }
}
impl Eq for Piece {}
impl PartialOrd for Piece {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Piece {
    fn cmp(&self, o: &Self) -> Ordering {
        self.key.total_cmp(&o.key)
    }
}

fn max5(q: &Q) -> f64 {
    q.iter().fold(0.0_f64, |m, v| m.max(*v))
}

fn add(acc: &mut Q, q: &Q, s: f64) {
    for i in 0..5 {
        acc[i] += s * q[i];
    }
}

/// Result of a 1-D adaptive integral of the five quantities.
#[derive(Debug, Clone, Copy, Default)]
pub struct LineResult {
    pub value: Q,
    pub err: Q,
    /// Accepted pieces.
    pub pieces: usize,
    /// Whether the tolerance was met (false: budget exhausted or pieces too short to split).
    pub converged: bool,
    /// Sign-change roots split at (the line's crossing structure; see [`outer`]).
    pub roots: usize,
    /// The first few of those roots where D_pred - D_truth changes sign (unordered).
    pub gap_roots: [f64; 4],
    pub n_gap: usize,
    /// Every piece between the breaks was evaluated at least once (false: the budget ran out,
    /// or a field gave NaN, during the first pass: `value` covers part of the range only).
    pub complete: bool,
}

/// Where the three sign-tracked functions change sign between two samples.
enum Scan {
    None,
    /// |g| has a sampled local minimum whose parabola dips through 0: probably two close
    /// roots between samples; split at the parabola's vertex so both become visible.
    Touch(f64),
    Bracket {
        comp: usize,
        x0: f64,
        f0: f64,
        x1: f64,
        f1: f64,
    },
}

#[inline]
fn comp(c: usize, dp: f64, dt: f64) -> f64 {
    match c {
        0 => dp,
        1 => dt,
        _ => dp - dt,
    }
}

/// First sign change of D_pred, D_truth or D_pred - D_truth along the ordered samples.
fn scan(xs: &[f64], vals: &[(f64, f64)]) -> Scan {
    let n = xs.len();
    let mut g = [[0.0f64; 17]; 3];
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for i in 0..n {
        let (a, b) = vals[i];
        let v = [a, b, a - b];
        for c in 0..3 {
            g[c][i] = v[c];
            lo[c] = lo[c].min(v[c]);
            hi[c] = hi[c].max(v[c]);
        }
    }
    for c in 0..3 {
        // Both signs present: find the first change (zeros skipped).
        if lo[c] < 0.0 && hi[c] > 0.0 {
            let mut last: Option<(f64, f64)> = None;
            for i in 0..n {
                let v = g[c][i];
                if v == 0.0 {
                    continue;
                }
                if let Some((xl, vl)) = last {
                    if (vl < 0.0) != (v < 0.0) {
                        return Scan::Bracket {
                            comp: c,
                            x0: xl,
                            f0: vl,
                            x1: xs[i],
                            f1: v,
                        };
                    }
                }
                last = Some((xs[i], v));
            }
        }
    }
    for c in 0..3 {
        let gc = &g[c][..n];
        let scale = hi[c].abs().max(lo[c].abs());
        for i in 1..n - 1 {
            let (g0, g1, g2) = (gc[i - 1], gc[i], gc[i + 1]);
            let s = g1.signum();
            // Only at a local minimum of |g| between samples of its sign (no zeros).
            if s * g1 > s * g0 || s * g1 > s * g2 || g0 == 0.0 || g1 == 0.0 || g2 == 0.0 {
                continue;
            }
            // Parabola through the three samples (divided differences), its vertex value.
            let (x0, x1, x2) = (xs[i - 1], xs[i], xs[i + 1]);
            let d01 = (g1 - g0) / (x1 - x0);
            let d12 = (g2 - g1) / (x2 - x1);
            let a = (d12 - d01) / (x2 - x0);
            if s * a <= 0.0 {
                continue;
            }
            let b = d01 - a * (x0 + x1);
            let xv = -b / (2.0 * a);
            let gv = g1 + (xv - x1) * (d01 + a * (xv - x0));
            if s * gv < -1e-12 * scale && xv > x0 && xv < x2 {
                return Scan::Touch(xv);
            }
        }
    }
    Scan::None
}

/// Illinois (modified regula falsi) refinement of a bracketed root of component `c`.
fn refine<F: FnMut(f64) -> (f64, f64)>(
    f: &mut F,
    c: usize,
    lo: (f64, f64),
    hi: (f64, f64),
    xtol: f64,
    budget: &mut Budget,
) -> f64 {
    let (mut a, mut b) = (lo, hi);
    for it in 0..100 {
        if (b.0 - a.0).abs() <= xtol {
            break;
        }
        // Bisection every 8th step as well as when the secant leaves the bracket.
        let x = secant_step(a, b, it % 8 == 7);
        if !budget.take(1) {
            break;
        }
        let (dp, dt) = f(x);
        let fx = comp(c, dp, dt);
        if dp.is_nan() || dt.is_nan() {
            budget.nan = Some(if dp.is_nan() { "pred" } else { "truth" });
            break;
        }
        if fx == 0.0 {
            return x;
        }
        illinois_update(&mut a, &mut b, x, fx);
    }
    if a.1.abs() < b.1.abs() {
        a.0
    } else {
        b.0
    }
}

/// One step of a bracketed secant (regula falsi) search between `a` and `b`, each (x, f(x))
/// with f of opposite signs: the secant's root, or the midpoint when the root leaves the
/// bracket (or is NaN) or `bisect` asks for it.
#[inline]
pub(super) fn secant_step(a: (f64, f64), b: (f64, f64), bisect: bool) -> f64 {
    let x = b.0 - b.1 * (b.0 - a.0) / (b.1 - a.1);
    let (lo, hi) = if a.0 < b.0 { (a.0, b.0) } else { (b.0, a.0) };
    if !(x > lo && x < hi) || bisect {
        0.5 * (a.0 + b.0)
    } else {
        x
    }
}

/// The Illinois update of the bracket (`a`, `b`) with the new point (x, fx), fx != 0: `b`
/// becomes the new point; `a` becomes the old `b` if the sign changed between them, else
/// keeps its x with its f halved (so a stale end cannot stall the secant).
#[inline]
pub(super) fn illinois_update(a: &mut (f64, f64), b: &mut (f64, f64), x: f64, fx: f64) {
    if (fx < 0.0) != (b.1 < 0.0) {
        *a = *b;
    } else {
        a.1 *= 0.5;
    }
    *b = (x, fx);
}

enum Eval {
    Done(Piece),
    /// Split there; `true` when it is a root (not a near-touch).
    Split(f64, Option<usize>),
    /// Out of budget (or a NaN value): the piece was not evaluated.
    Stop,
}

/// Evaluates the rule on [a, b], or asks for a split at an interior kink.
fn eval_line_piece<F, W>(
    f: &mut F,
    weight: &W,
    rule: Rule,
    a: f64,
    b: f64,
    budget: &mut Budget,
    qp: bool,
) -> Eval
where
    F: FnMut(f64) -> (f64, f64),
    W: Fn(f64) -> f64,
{
    let hl = 0.5 * (b - a);
    let mid = 0.5 * (a + b);
    let r = rule.nodes();
    let n = r.len() + 2;
    let mut xs = [0.0; 17];
    let mut vals = [(0.0, 0.0); 17];
    xs[0] = a;
    xs[n - 1] = b;
    for i in 0..r.len() {
        xs[i + 1] = mid + hl * r[i].0;
    }
    if !budget.take(n) {
        return Eval::Stop;
    }
    for i in 0..n {
        vals[i] = f(xs[i]);
    }
    if let Some(v) = vals[..n].iter().find(|v| v.0.is_nan() || v.1.is_nan()) {
        budget.nan = Some(if v.0.is_nan() { "pred" } else { "truth" });
        return Eval::Stop;
    }
    let len = b - a;
    let margin = 1e-9 * len;
    match scan(&xs[..n], &vals[..n]) {
        Scan::Bracket {
            comp,
            x0,
            f0,
            x1,
            f1,
        } => {
            let root = refine(
                f,
                comp,
                (x0, f0),
                (x1, f1),
                1e-13 * len.max(f64::MIN_POSITIVE),
                budget,
            );
            if budget.stopped() {
                return Eval::Stop;
            }
            if root > a + margin && root < b - margin {
                return Eval::Split(root, Some(comp));
            }
        }
        Scan::Touch(x) if x > a + margin && x < b - margin => return Eval::Split(x, None),
        _ => {}
    }
    let mut k = ZERO;
    let mut g = ZERO;
    let mut fq = [ZERO; 15];
    for i in 0..r.len() {
        let q = quantities(vals[i + 1].0, vals[i + 1].1);
        let wt = weight(xs[i + 1]);
        for j in 0..5 {
            fq[i][j] = q[j] * wt;
        }
        add(&mut k, &fq[i], hl * r[i].1);
        if r[i].2 != 0.0 {
            add(&mut g, &fq[i], hl * r[i].2);
        }
    }
    let mut err = ZERO;
    for i in 0..5 {
        err[i] = (k[i] - g[i]).abs();
    }
    if qp {
        let mut asc = ZERO;
        for j in 0..5 {
            let mean = k[j] / (2.0 * hl);
            asc[j] = (0..r.len())
                .map(|i| r[i].1 * (fq[i][j] - mean).abs())
                .sum::<f64>()
                * hl;
        }
        err = rescaled(&err, &asc);
    }
    Eval::Done(Piece {
        a,
        b,
        k,
        err,
        key: max5(&err),
    })
}

/// QUADPACK's error estimate of a Kronrod result from |K - G| and the Kronrod integral of
/// |f - mean f| over the piece (`asc`): asc min(1, (200 |K - G| / asc)^1.5), and never below
/// 50 epsilon of the piece's scale. On smooth pieces |K - G| is about the Gauss rule's error,
/// far above the Kronrod rule's, which this rescaling reflects (qk15 in QUADPACK, scipy's quad).
pub fn rescaled(kg: &Q, asc: &Q) -> Q {
    let mut e = *kg;
    for j in 0..5 {
        if asc[j] > 0.0 && kg[j] > 0.0 {
            e[j] = asc[j] * (200.0 * kg[j] / asc[j]).powf(1.5).min(1.0);
        }
        e[j] = e[j].max(50.0 * f64::EPSILON * asc[j]);
    }
    e
}

/// [`line`] with QUADPACK's rescaled error estimate per piece ([`rescaled`]) instead of the
/// plain |K - G| (for the smooth pieces of the polar method's rays).
pub fn line_qp<F, W>(
    f: &mut F,
    weight: &W,
    breaks: &[f64],
    eps_abs: f64,
    tol_rel: f64,
    min_len: f64,
    budget: &mut Budget,
) -> LineResult
where
    F: FnMut(f64) -> (f64, f64),
    W: Fn(f64) -> f64,
{
    line_impl(f, weight, breaks, eps_abs, tol_rel, min_len, budget, true)
}

/// Adaptive integral of the five quantities of `f(x) = (D_pred, D_truth)` times `weight(x)`
/// over the pieces between consecutive `breaks` (sorted). Stops when every quantity's summed
/// error is at most `max(eps_abs, tol_rel * max(V_pred, V_truth))`, or the budget runs out.
pub fn line<F, W>(
    f: &mut F,
    weight: &W,
    breaks: &[f64],
    eps_abs: f64,
    tol_rel: f64,
    min_len: f64,
    budget: &mut Budget,
) -> LineResult
where
    F: FnMut(f64) -> (f64, f64),
    W: Fn(f64) -> f64,
{
    line_impl(f, weight, breaks, eps_abs, tol_rel, min_len, budget, false)
}

#[allow(clippy::too_many_arguments)]
fn line_impl<F, W>(
    f: &mut F,
    weight: &W,
    breaks: &[f64],
    eps_abs: f64,
    tol_rel: f64,
    min_len: f64,
    budget: &mut Budget,
    qp: bool,
) -> LineResult
where
    F: FnMut(f64) -> (f64, f64),
    W: Fn(f64) -> f64,
{
    let rule = Rule::for_pieces(breaks.len().saturating_sub(1));
    let mut heap: BinaryHeap<Piece> = BinaryHeap::new();
    let mut done: Vec<Piece> = Vec::new(); // too short to split further
    let mut pending: Vec<(f64, f64)> = Vec::new();
    for ab in breaks.windows(2) {
        if ab[1] > ab[0] {
            pending.push((ab[0], ab[1]));
        }
    }
    let mut total = ZERO;
    let mut total_err = ZERO;
    let mut roots = 0usize;
    let mut gap = [0.0f64; 4];
    let mut n_gap = 0usize;
    // Evaluates the pending ranges into `fresh` (splitting at kinks); false when the budget
    // stopped the work, in which case `fresh` is incomplete and the caller discards it.
    let process = |pending: &mut Vec<(f64, f64)>,
                   fresh: &mut Vec<Piece>,
                   budget: &mut Budget,
                   roots: &mut usize,
                   gap: &mut [f64; 4],
                   n_gap: &mut usize,
                   f: &mut F|
     -> bool {
        while let Some((a, b)) = pending.pop() {
            match eval_line_piece(f, weight, rule, a, b, budget, qp) {
                Eval::Split(x, comp) => {
                    *roots += usize::from(comp.is_some());
                    if comp == Some(2) && *n_gap < 4 {
                        gap[*n_gap] = x;
                        *n_gap += 1;
                    }
                    pending.push((a, x));
                    pending.push((x, b));
                }
                Eval::Done(p) => fresh.push(p),
                Eval::Stop => return false,
            }
        }
        true
    };
    let commit = |fresh: &mut Vec<Piece>,
                  heap: &mut BinaryHeap<Piece>,
                  done: &mut Vec<Piece>,
                  total: &mut Q,
                  total_err: &mut Q| {
        for p in fresh.drain(..) {
            add(total, &p.k, 1.0);
            add(total_err, &p.err, 1.0);
            if p.b - p.a <= min_len {
                done.push(p);
            } else {
                heap.push(p);
            }
        }
    };
    let mut fresh: Vec<Piece> = Vec::new();
    if !process(
        &mut pending,
        &mut fresh,
        budget,
        &mut roots,
        &mut gap,
        &mut n_gap,
        f,
    ) {
        // The first pass did not cover the range: no estimate of the integral exists.
        commit(&mut fresh, &mut heap, &mut done, &mut total, &mut total_err);
        let (value, err, pieces) = resum(&heap, &done);
        return LineResult {
            value,
            err,
            pieces,
            converged: false,
            roots,
            gap_roots: gap,
            n_gap,
            complete: false,
        };
    }
    commit(&mut fresh, &mut heap, &mut done, &mut total, &mut total_err);
    let converged = loop {
        let target = eps_abs.max(tol_rel * total[0].max(total[1]));
        if max5(&total_err) <= target {
            break true;
        }
        if budget.exhausted() {
            break false;
        }
        let Some(p) = heap.pop() else {
            break false;
        };
        let m = 0.5 * (p.a + p.b);
        pending.clear();
        pending.push((p.a, m));
        pending.push((m, p.b));
        if !process(
            &mut pending,
            &mut fresh,
            budget,
            &mut roots,
            &mut gap,
            &mut n_gap,
            f,
        ) {
            // Out of budget mid-split: keep the piece as it was (the estimate stays whole).
            fresh.clear();
            heap.push(p);
            break false;
        }
        add(&mut total, &p.k, -1.0);
        add(&mut total_err, &p.err, -1.0);
        commit(&mut fresh, &mut heap, &mut done, &mut total, &mut total_err);
    };
    let (value, err, pieces) = resum(&heap, &done);
    LineResult {
        value,
        err,
        pieces,
        converged,
        roots,
        gap_roots: gap,
        n_gap,
        complete: true,
    }
}

/// Adaptive integral of a vector function `g(x) -> (value, inner error, signature)` over
/// the pieces between consecutive `breaks`. A piece's error is |K - G| plus the
/// Kronrod-weighted inner errors. Stops as [`line`] does; `g` charges its own work.
///
/// The signature is the number of crossings the inner line found. Where it changes between
/// two nodes of a piece, a crossing curve is tangent to the lines somewhere in between: the
/// line integral has a (w - w0)^(3/2) singularity there that both rules of the pair can
/// miss alike (same error, small |K - G|). The change is located by bisection on the
/// signature (to 1e-7 of the piece) and the piece is split there, so the singularity sits
/// at a piece end, where the adaptive refinement sees it. Only with `topology`: a grid
/// field crosses a near-equal field along a maze of tiny curves, far too many to locate.
pub fn outer<G>(
    g: &mut G,
    breaks: &[f64],
    tol_rel: f64,
    eps_abs: f64,
    min_len: f64,
    topology: bool,
    budget: &mut Budget,
) -> (LineResult, usize)
where
    G: FnMut(f64, &mut Budget) -> Option<(Q, Q, usize)>,
{
    let r = Rule::for_pieces(breaks.len().saturating_sub(1)).nodes();
    let span = breaks.last().copied().unwrap_or(0.0) - breaks.first().copied().unwrap_or(0.0);
    let min_topo = 1e-7 * span;
    let mut calls = 0usize;
    let mut eval = |a: f64, b: f64, budget: &mut Budget, calls: &mut usize| -> Eval {
        let hl = 0.5 * (b - a);
        let mid = 0.5 * (a + b);
        let mut k = ZERO;
        let mut gs = ZERO;
        let mut inner = ZERO;
        let mut sig = [0usize; 15];
        for i in 0..r.len() {
            let Some((v, e, s)) = g(mid + hl * r[i].0, budget) else {
                return Eval::Stop;
            };
            sig[i] = s;
            *calls += 1;
            add(&mut k, &v, hl * r[i].1);
            add(&mut inner, &e, hl * r[i].1);
            if r[i].2 != 0.0 {
                add(&mut gs, &v, hl * r[i].2);
            }
        }
        if topology && b - a > min_topo {
            if let Some(i) = (0..r.len() - 1).find(|&i| sig[i] != sig[i + 1]) {
                let (mut lo, mut hi) = (mid + hl * r[i].0, mid + hl * r[i + 1].0);
                let s_lo = sig[i];
                for _ in 0..40 {
                    if hi - lo <= 1e-7 * (b - a) {
                        break;
                    }
                    let m = 0.5 * (lo + hi);
                    let Some((_, _, s)) = g(m, budget) else {
                        return Eval::Stop;
                    };
                    *calls += 1;
                    if s == s_lo {
                        lo = m;
                    } else {
                        hi = m;
                    }
                }
                let x = 0.5 * (lo + hi);
                let margin = 1e-9 * (b - a);
                if x > a + margin && x < b - margin {
                    return Eval::Split(x, Some(2));
                }
            }
        }
        let mut err = ZERO;
        for i in 0..5 {
            err[i] = (k[i] - gs[i]).abs() + inner[i];
        }
        Eval::Done(Piece {
            a,
            b,
            k,
            err,
            key: max5(&err),
        })
    };
    let mut heap: BinaryHeap<Piece> = BinaryHeap::new();
    let mut done: Vec<Piece> = Vec::new();
    let mut total = ZERO;
    let mut total_err = ZERO;
    let mut tangencies = 0usize;
    let mut pending: Vec<(f64, f64)> = breaks
        .windows(2)
        .filter(|ab| ab[1] > ab[0])
        .map(|ab| (ab[0], ab[1]))
        .collect();
    let mut fresh: Vec<Piece> = Vec::new();
    let mut first = true;
    let mut split: Option<Piece> = None;
    let mut complete = true;
    let converged = loop {
        let mut stopped = false;
        while let Some((a, b)) = pending.pop() {
            match eval(a, b, budget, &mut calls) {
                Eval::Split(x, _) => {
                    tangencies += 1;
                    pending.push((a, x));
                    pending.push((x, b));
                }
                Eval::Done(p) => fresh.push(p),
                Eval::Stop => {
                    stopped = true;
                    break;
                }
            }
        }
        if stopped {
            if first {
                complete = false; // no estimate over the whole range exists
                for p in fresh.drain(..) {
                    heap.push(p);
                }
            } else if let Some(p) = split.take() {
                // Out of budget mid-split: keep the piece as it was.
                fresh.clear();
                heap.push(p);
            }
            break false;
        }
        first = false;
        if let Some(p) = split.take() {
            add(&mut total, &p.k, -1.0);
            add(&mut total_err, &p.err, -1.0);
        }
        for p in fresh.drain(..) {
            add(&mut total, &p.k, 1.0);
            add(&mut total_err, &p.err, 1.0);
            heap.push(p);
        }
        let target = eps_abs.max(tol_rel * total[0].max(total[1]));
        if max5(&total_err) <= target {
            break true;
        }
        if budget.exhausted() {
            break false;
        }
        let Some(p) = heap.pop() else {
            break false;
        };
        if p.b - p.a <= min_len {
            done.push(p);
            continue;
        }
        let m = 0.5 * (p.a + p.b);
        pending.push((p.a, m));
        pending.push((m, p.b));
        split = Some(p);
    };
    let (value, err, pieces) = resum(&heap, &done);
    (
        LineResult {
            value,
            err,
            pieces,
            converged,
            roots: tangencies,
            complete,
            ..Default::default()
        },
        calls,
    )
}

/// The integrand of [`outer_mapped`]: line integrals, and a cheap locator of the angle where
/// the crossing structure of the lines changes.
pub trait Lines {
    /// The line integral at `x`: (value, its error estimate, signature); `None` when the
    /// budget stopped the work.
    fn line(&mut self, x: f64, budget: &mut Budget) -> Option<(Q, Q, usize)>;
    /// Where in (lo, hi) a crossing curve is tangent to the lines (the signatures at lo and
    /// hi differ), located without line integrals; `None`: not found (the driver then bisects
    /// on the signature with line integrals, as [`outer`] does).
    fn locate(&mut self, _lo: f64, _hi: f64, _budget: &mut Budget) -> Option<f64> {
        None
    }
}

/// A piece of [`outer_mapped`] in its own variable t in [0, 1]: x(t) = a + (b - a) t, or,
/// with a (x - x0)^(3/2) singularity at one end x0, x = x0 +- (b - a) (t or 1 - t)^2, which
/// makes the integrand smooth in t (J = c0 + c1 s + c2 s^(3/2) + ... becomes a polynomial
/// in t when s = t^2).
#[derive(Debug, Clone, Copy)]
struct Base {
    a: f64,
    b: f64,
    sing_a: bool,
    sing_b: bool,
}

impl Base {
    #[inline]
    fn x(&self, t: f64) -> (f64, f64) {
        let h = self.b - self.a;
        if self.sing_a {
            (self.a + h * t * t, 2.0 * h * t)
        } else if self.sing_b {
            let u = 1.0 - t;
            (self.b - h * u * u, 2.0 * h * u)
        } else {
            (self.a + h * t, h)
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct MPiece {
    base: usize,
    t0: f64,
    t1: f64,
    k: Q,
    err: Q,
    key: f64,
}

impl PartialEq for MPiece {
    fn eq(&self, o: &Self) -> bool {
        self.key.total_cmp(&o.key) == Ordering::Equal
    }
}
impl Eq for MPiece {}
impl PartialOrd for MPiece {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for MPiece {
    fn cmp(&self, o: &Self) -> Ordering {
        self.key.total_cmp(&o.key)
    }
}

/// Adds the base piece [a, b] (singular ends flagged); one singular at both ends is cut in
/// two at its midpoint, so every base has at most one.
fn push_base(
    bases: &mut Vec<Base>,
    pending: &mut Vec<(usize, f64, f64)>,
    a: f64,
    b: f64,
    sa: bool,
    sb: bool,
) {
    if b <= a || b.is_nan() || a.is_nan() {
        return;
    }
    if sa && sb {
        let m = 0.5 * (a + b);
        push_base(bases, pending, a, m, true, false);
        push_base(bases, pending, m, b, false, true);
        return;
    }
    bases.push(Base {
        a,
        b,
        sing_a: sa,
        sing_b: sb,
    });
    pending.push((bases.len() - 1, 0.0, 1.0));
}

/// [`outer`] with singular ends mapped out: `breaks` are sorted (x, singular) pairs; a
/// piece next to a singular break (a tangency of a crossing curve or of a kink circle to
/// the lines, where the line integral goes like |x - x0|^(3/2)) is integrated in t with
/// x - x0 ~ t^2, so Gauss-Kronrod converges at its smooth rate there instead of by
/// geometric refinement. Where the signatures of two neighbouring nodes differ, the
/// integrand's [`Lines::locate`] finds the tangency (falling back to bisection on the
/// signature to 1e-7 of the piece); the piece is split there and both sides are mapped.
/// Returns the result and the number of line integrals.
pub fn outer_mapped<L: Lines>(
    g: &mut L,
    breaks: &[(f64, bool)],
    tol_rel: f64,
    eps_abs: f64,
    min_len: f64,
    rule: Rule,
    budget: &mut Budget,
) -> (LineResult, usize) {
    let r = rule.nodes();
    let span = breaks.last().map_or(0.0, |b| b.0) - breaks.first().map_or(0.0, |b| b.0);
    let min_topo = 1e-9 * span;
    let mut calls = 0usize;
    let mut bases: Vec<Base> = Vec::new();
    let mut pending: Vec<(usize, f64, f64)> = Vec::new();
    for ab in breaks.windows(2) {
        push_base(&mut bases, &mut pending, ab[0].0, ab[1].0, ab[0].1, ab[1].1);
    }
    enum E {
        Done(MPiece),
        Split(f64),
        Stop,
    }
    const MAX_FALLBACKS: usize = 4;
    let mut fallbacks = 0usize;
    let eval = |g: &mut L,
                bases: &[Base],
                bi: usize,
                t0: f64,
                t1: f64,
                budget: &mut Budget,
                calls: &mut usize,
                fallbacks: &mut usize|
     -> E {
        let base = bases[bi];
        let hl = 0.5 * (t1 - t0);
        let mid = 0.5 * (t0 + t1);
        let mut k = ZERO;
        let mut gs = ZERO;
        let mut inner = ZERO;
        let mut sig = [0usize; MAX_NODES];
        let mut xs = [0.0f64; MAX_NODES];
        let mut fv = [ZERO; MAX_NODES];
        for i in 0..r.len() {
            let (x, dx) = base.x(mid + hl * r[i].0);
            let Some((v, e, s)) = g.line(x, budget) else {
                return E::Stop;
            };
            sig[i] = s;
            xs[i] = x;
            *calls += 1;
            let w = hl * dx;
            for j in 0..5 {
                fv[i][j] = v[j] * dx;
            }
            add(&mut k, &v, w * r[i].1);
            add(&mut inner, &e, (w * r[i].1).abs());
            if r[i].2 != 0.0 {
                add(&mut gs, &v, w * r[i].2);
            }
        }
        let (xa, xb) = (base.x(t0).0, base.x(t1).0);
        if xb - xa > min_topo {
            if let Some(i) = (0..r.len() - 1).find(|&i| sig[i] != sig[i + 1]) {
                let (lo, hi) = (xs[i], xs[i + 1]);
                let x = match g.locate(lo, hi, budget) {
                    Some(x) if x > lo && x < hi => x,
                    _ if budget.stopped() => return E::Stop,
                    // A change the locator cannot explain (a root counted on one ray and
                    // not the next where it sits on a break): bisect a few, then leave
                    // the rest to the adaptive refinement, so such flicker costs little.
                    _ if *fallbacks >= MAX_FALLBACKS => f64::NAN,
                    _ => {
                        *fallbacks += 1;
                        // Bisection on the signature, with line integrals.
                        let (mut lo, mut hi) = (lo, hi);
                        let s_lo = sig[i];
                        for _ in 0..40 {
                            if hi - lo <= 1e-7 * (xb - xa) {
                                break;
                            }
                            let m = 0.5 * (lo + hi);
                            let Some((_, _, s)) = g.line(m, budget) else {
                                return E::Stop;
                            };
                            *calls += 1;
                            if s == s_lo {
                                lo = m;
                            } else {
                                hi = m;
                            }
                        }
                        0.5 * (lo + hi)
                    }
                };
                let margin = 1e-9 * (xb - xa);
                if x > xa + margin && x < xb - margin {
                    return E::Split(x);
                }
            }
        }
        let mut kg = ZERO;
        let mut asc = ZERO;
        for j in 0..5 {
            kg[j] = (k[j] - gs[j]).abs();
            let mean = k[j] / (2.0 * hl);
            asc[j] = (0..r.len())
                .map(|i| r[i].1 * (fv[i][j] - mean).abs())
                .sum::<f64>()
                * hl;
        }
        let kg = rescaled(&kg, &asc);
        let mut err = ZERO;
        for i in 0..5 {
            err[i] = kg[i] + inner[i];
        }
        E::Done(MPiece {
            base: bi,
            t0,
            t1,
            k,
            err,
            key: max5(&err),
        })
    };
    let mut heap: BinaryHeap<MPiece> = BinaryHeap::new();
    let mut done: Vec<MPiece> = Vec::new();
    let mut total = ZERO;
    let mut total_err = ZERO;
    let mut tangencies = 0usize;
    let mut fresh: Vec<MPiece> = Vec::new();
    let mut first = true;
    let mut split: Option<MPiece> = None;
    let mut complete = true;
    let converged = loop {
        let mut stopped = false;
        while let Some((bi, t0, t1)) = pending.pop() {
            match eval(g, &bases, bi, t0, t1, budget, &mut calls, &mut fallbacks) {
                E::Split(x) => {
                    tangencies += 1;
                    let b = bases[bi];
                    let (xa, xb) = (b.x(t0).0, b.x(t1).0);
                    // The new pieces' outer ends keep a singular flag only if they are the base's.
                    let sa = b.sing_a && t0 == 0.0;
                    let sb = b.sing_b && t1 == 1.0;
                    push_base(&mut bases, &mut pending, xa, x, sa, true);
                    push_base(&mut bases, &mut pending, x, xb, true, sb);
                }
                E::Done(p) => fresh.push(p),
                E::Stop => {
                    stopped = true;
                    break;
                }
            }
        }
        if stopped {
            if first {
                complete = false;
                for p in fresh.drain(..) {
                    heap.push(p);
                }
            } else if let Some(p) = split.take() {
                fresh.clear();
                heap.push(p);
            }
            break false;
        }
        first = false;
        if let Some(p) = split.take() {
            add(&mut total, &p.k, -1.0);
            add(&mut total_err, &p.err, -1.0);
        }
        for p in fresh.drain(..) {
            add(&mut total, &p.k, 1.0);
            add(&mut total_err, &p.err, 1.0);
            heap.push(p);
        }
        let target = eps_abs.max(tol_rel * total[0].max(total[1]));
        if max5(&total_err) <= target {
            break true;
        }
        if budget.exhausted() {
            break false;
        }
        let Some(p) = heap.pop() else {
            break false;
        };
        let b = bases[p.base];
        if b.x(p.t1).0 - b.x(p.t0).0 <= min_len * span.max(f64::MIN_POSITIVE) {
            done.push(p);
            continue;
        }
        let m = 0.5 * (p.t0 + p.t1);
        pending.push((p.base, p.t0, m));
        pending.push((p.base, m, p.t1));
        split = Some(p);
    };
    let mut value = ZERO;
    let mut err = ZERO;
    for p in heap.iter().chain(done.iter()) {
        add(&mut value, &p.k, 1.0);
        add(&mut err, &p.err, 1.0);
    }
    (
        LineResult {
            value,
            err,
            pieces: heap.len() + done.len(),
            converged,
            roots: tangencies,
            complete,
            ..Default::default()
        },
        calls,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rules_are_exact_on_polynomials() {
        for (rule, kdeg, gdeg) in [(Rule::K15, 22, 13), (Rule::K7, 11, 5), (Rule::K21, 31, 19)] {
            check_rule(rule.nodes(), kdeg, gdeg);
        }
    }

    fn check_rule(r: &[(f64, f64, f64)], kdeg: i32, gdeg: i32) {
        for deg in 0..=kdeg {
            let exact = if deg % 2 == 0 {
                2.0 / (deg as f64 + 1.0)
            } else {
                0.0
            };
            let k: f64 = r.iter().map(|(x, wk, _)| wk * x.powi(deg)).sum();
            assert!(
                (k - exact).abs() < 1e-14,
                "Kronrod degree {deg}: {k} vs {exact}"
            );
            if deg <= gdeg {
                let g: f64 = r.iter().map(|(x, _, wg)| wg * x.powi(deg)).sum();
                assert!(
                    (g - exact).abs() < 1e-14,
                    "Gauss degree {deg}: {g} vs {exact}"
                );
            }
        }
    }

    #[test]
    fn line_finds_two_roots_between_samples() {
        // max((x - c)^2 - d^2, 0): both kinks fall between two Kronrod nodes, no sign change
        // among the samples; the near-touch test must split there.
        let (c, d) = (0.4321, 1e-3);
        let mut f = |x: f64| ((x - c) * (x - c) - d * d, 1.0);
        let exact = ((1.0 - c).powi(3) + c.powi(3)) / 3.0 - d * d + 4.0 / 3.0 * d.powi(3);
        let mut b = Budget::new(100_000);
        let r = line(&mut f, &|_| 1.0, &[0.0, 1.0], 0.0, 1e-14, 1e-14, &mut b);
        assert!(r.converged);
        assert!(
            (r.value[0] - exact).abs() < 1e-14,
            "{} vs {exact}",
            r.value[0]
        );
        assert_eq!(r.roots, 2);
    }

    #[test]
    fn budget_is_a_hard_limit_and_nan_stops_the_work() {
        // A kinky integrand at a tight tolerance: the limit stops the refinement exactly.
        let mut f = |x: f64| ((10.0 * x).sin(), (7.0 * x).cos());
        for max in [17usize, 100, 1000, 5000] {
            let mut b = Budget::new(max);
            let r = line(&mut f, &|_| 1.0, &[0.0, 3.0], 0.0, 1e-14, 1e-14, &mut b);
            assert!(b.used <= max, "{} > {max}", b.used);
            assert!(r.complete || !r.converged);
            if r.complete {
                assert!(r.value.iter().all(|v| v.is_finite()));
            }
        }
        let mut g = |x: f64| (if x > 0.5 { f64::NAN } else { x }, 1.0);
        let mut b = Budget::new(100_000);
        let r = line(&mut g, &|_| 1.0, &[0.0, 1.0], 0.0, 1e-10, 1e-14, &mut b);
        assert_eq!(b.nan, Some("pred"));
        assert!(!r.converged && b.used < 1000);
    }

    #[test]
    fn line_splits_at_the_crossing() {
        // D_pred = x, D_truth = 1 - x on [0, 1]: crossing at 1/2, overlap = 1/4.
        let mut f = |x: f64| (x, 1.0 - x);
        let mut b = Budget::new(100_000);
        let r = line(&mut f, &|_| 1.0, &[0.0, 1.0], 0.0, 1e-13, 1e-14, &mut b);
        assert!(r.converged);
        assert!((r.value[0] - 0.5).abs() < 1e-14);
        assert!((r.value[2] - 0.25).abs() < 1e-14);
        assert!((r.value[3] - 0.25).abs() < 1e-14);
        assert!((r.value[4] - 0.25).abs() < 1e-14);
    }
}
