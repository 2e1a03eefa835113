//! Minimum-cost surface paths through OCT cost images (dynamic programming).
//!
//! Graph-search layer segmentation (Chiu et al. 2010) reduced to its 1-D
//! core: in each B-scan, one row per column, chosen to minimise
//!
//! ```text
//!   sum_c cost[row_c, c] + pull(row_c, c) + jump(|row_c - row_{c-1}|)
//! ```
//!
//! where `jump(0) = 0`, `jump(d) = jump_costs[d]` for `1 <= d <= J` and
//! larger moves are forbidden, and `pull(row, c) = w * min(|row - prior_c| /
//! s, 1)` draws the path towards a prior surface (the median of the
//! neighbouring B-scans) where one is given. Exact by dynamic programming in
//! O(rows * cols * (2J + 1)) per B-scan; B-scans run in parallel.

use crate::error::{CoreError, Result};
use rayon::prelude::*;

/// Optional pull towards a prior row per column.
#[derive(Debug, Clone, Copy)]
pub struct Prior<'a> {
    /// Prior row per (B-scan, column), row-major (n_bscans, cols); NaN = no prior there.
    pub rows: &'a [f32],
    /// Cost at saturation (w).
    pub weight: f32,
    /// Distance in rows at which the pull saturates (s > 0).
    pub saturation_rows: f32,
}

/// Minimum-cost path of every B-scan of `cost`, a row-major (n, rows, cols) array.
///
/// `jump_costs[d]` is the cost of moving by `d` rows between neighbouring
/// columns (`jump_costs[0]` is ignored and taken as 0); its length - 1 is the
/// largest allowed move. Returns the row of each (B-scan, column), row-major
/// (n, cols).
///
/// # Errors
/// `InvalidArgument` when a size is zero or does not match, a cost or jump
/// cost is NaN, a jump cost is negative or the prior's settings are not positive.
pub fn min_cost_paths(
    cost: &[f32],
    shape: [usize; 3],
    jump_costs: &[f32],
    prior: Option<Prior<'_>>,
    parallel: bool,
) -> Result<Vec<i64>> {
    let [n, rows, cols] = shape;
    if n == 0 || rows == 0 || cols == 0 {
        return Err(CoreError::arg(
            "cost",
            format!("expected a non-empty (n, rows, cols) array, got ({n}, {rows}, {cols})"),
        ));
    }
    if cost.len() != n * rows * cols {
        return Err(CoreError::arg(
            "cost",
            format!(
                "holds {} values, shape needs {}",
                cost.len(),
                n * rows * cols
            ),
        ));
    }
    if let Some(i) = cost.iter().position(|v| v.is_nan()) {
        return Err(CoreError::arg("cost", format!("NaN at flat index {i}")));
    }
    if jump_costs.len() < 2 {
        return Err(CoreError::arg(
            "jump_costs",
            "expected at least 2 entries (no move, one-row move)",
        ));
    }
    if let Some(d) = jump_costs
        .iter()
        .position(|v| !(v.is_finite() && *v >= 0.0))
    {
        return Err(CoreError::arg(
            "jump_costs",
            format!("entry {d} must be finite and >= 0, got {}", jump_costs[d]),
        ));
    }
    if let Some(p) = prior {
        if p.rows.len() != n * cols {
            return Err(CoreError::arg(
                "prior",
                format!("expected ({n}, {cols}) rows, got {} values", p.rows.len()),
            ));
        }
        if !(p.weight.is_finite() && p.weight >= 0.0) {
            return Err(CoreError::arg(
                "prior_weight",
                format!("must be finite and >= 0, got {}", p.weight),
            ));
        }
        if !(p.saturation_rows.is_finite() && p.saturation_rows > 0.0) {
            return Err(CoreError::arg(
                "prior_rows",
                format!("must be finite and > 0, got {}", p.saturation_rows),
            ));
        }
    }
    let mut out = vec![0i64; n * cols];
    let one = |(b, path): (usize, &mut [i64])| {
        let img = &cost[b * rows * cols..(b + 1) * rows * cols];
        let pr = prior.map(|p| {
            (
                &p.rows[b * cols..(b + 1) * cols],
                p.weight,
                p.saturation_rows,
            )
        });
        path_one(img, rows, cols, jump_costs, pr, path);
    };
    if parallel && n > 1 {
        out.par_chunks_mut(cols).enumerate().for_each(one);
    } else {
        out.chunks_mut(cols).enumerate().for_each(one);
    }
    Ok(out)
}

/// best = min(best, prev + pen), recording `tag` where prev won (branch-free, vectorises).
#[inline]
fn relax(best: &mut [f32], arg: &mut [u32], prev: &[f32], pen: f32, tag: u32) {
    for ((b, a), &p) in best.iter_mut().zip(arg.iter_mut()).zip(prev) {
        let v = p + pen;
        let mask = ((v < *b) as u32).wrapping_neg();
        *a = (*a & !mask) | (tag & mask);
        *b = b.min(v);
    }
}

fn path_one(
    img: &[f32],
    rows: usize,
    cols: usize,
    jump: &[f32],
    prior: Option<(&[f32], f32, f32)>,
    path: &mut [i64],
) {
    let jmax = jump.len() - 1;
    // Column-major accumulated cost and the chosen predecessor offset (+jmax) per cell.
    let mut acc = vec![0f32; rows * cols];
    let mut back = vec![0u32; rows * cols];
    // The cost of each column, contiguous (one strided gather per B-scan instead of per step).
    let mut colmaj = vec![0f32; rows * cols];
    for row in 0..rows {
        for c in 0..cols {
            colmaj[c * rows + row] = img[row * cols + c];
        }
    }
    if let Some((pr, w, s)) = prior {
        for c in 0..cols {
            let p = pr[c];
            if p.is_finite() {
                for row in 0..rows {
                    colmaj[c * rows + row] += w * ((row as f32 - p).abs() / s).min(1.0);
                }
            }
        }
    }
    acc[..rows].copy_from_slice(&colmaj[..rows]);
    let mut best = vec![0f32; rows];
    let mut arg = vec![0u32; rows];
    for c in 1..cols {
        let prev = &acc[(c - 1) * rows..c * rows];
        best.copy_from_slice(prev);
        arg.fill(jmax as u32);
        // One pass per move size over all rows: branch-free selects that vectorise.
        for d in 1..=jmax.min(rows - 1) {
            let pen = jump[d];
            let (up, down) = ((jmax - d) as u32, (jmax + d) as u32);
            relax(&mut best[d..], &mut arg[d..], &prev[..rows - d], pen, up);
            relax(
                &mut best[..rows - d],
                &mut arg[..rows - d],
                &prev[d..],
                pen,
                down,
            );
        }
        for ((a, b), l) in acc[c * rows..(c + 1) * rows]
            .iter_mut()
            .zip(&best)
            .zip(&colmaj[c * rows..(c + 1) * rows])
        {
            *a = b + l;
        }
        back[c * rows..(c + 1) * rows].copy_from_slice(&arg);
    }
    let last = &acc[(cols - 1) * rows..];
    let mut row = 0;
    for r2 in 1..rows {
        if last[r2] < last[row] {
            row = r2;
        }
    }
    path[cols - 1] = row as i64;
    for c in (1..cols).rev() {
        let off = back[c * rows + row] as usize;
        row = row + off - jmax;
        path[c - 1] = row as i64;
    }
}

/// Settings of [`surface_cost`] (rows unless stated; see `cavityplan.oct.RobustOptions`).
#[derive(Debug, Clone, Copy)]
pub struct CostSettings {
    /// Share of the coarse step contrast in the edge term (0..=1).
    pub step_weight: f32,
    /// Rows averaged below and above a candidate for the step contrast (>= 1).
    pub step_window: usize,
    /// Cost for tissue-bright pixels above a candidate, at saturation (>= 0).
    pub above_weight: f32,
    /// Bright pixels above at which that cost saturates (> 0).
    pub above_pixels: f32,
    /// Rows just above a candidate not counted as above it.
    pub above_margin: usize,
}

/// Per-image inputs of [`surface_cost`].
#[derive(Debug, Clone, Copy)]
pub struct CostImage<'a> {
    /// Smoothed B-scan, row-major (rows, cols).
    pub img: &'a [f32],
    /// Rows of device padding at the top.
    pub pad: usize,
    /// Tissue-bright threshold (Otsu) in image units.
    pub bright_threshold: f32,
    /// Lower bound of the per-column normalisers (a multiple of the gradient noise), > 0.
    pub floor: f32,
}

/// The robust detector's cost image of one smoothed B-scan (row-major (rows, cols)):
///
/// ```text
///   cost = -(1 - w) g / max_col(g) - w t / max_col(t) + a min(n_above / N, 1) + pad
/// ```
///
/// with g the positive axial gradient, t the positive step contrast (mean of the
/// `step_window` rows below minus the mean of as many above, fewer at the image's
/// edges, 0 on the top and bottom rows), n_above the
/// tissue-bright pixels above the candidate (beyond `above_margin` rows, below the
/// padding) and `pad` = 1 on the padding rows and `above_margin` rows below them.
pub fn surface_cost(
    images: &[CostImage<'_>],
    rows: usize,
    cols: usize,
    s: &CostSettings,
    parallel: bool,
) -> Result<Vec<f32>> {
    if rows < 3 || cols == 0 {
        return Err(CoreError::arg(
            "images",
            format!("expected at least 3 rows and 1 column, got ({rows}, {cols})"),
        ));
    }
    for (i, im) in images.iter().enumerate() {
        if im.img.len() != rows * cols {
            return Err(CoreError::arg(
                "images",
                format!(
                    "image {i} holds {} values, expected {}",
                    im.img.len(),
                    rows * cols
                ),
            ));
        }
        if !(im.floor.is_finite() && im.floor > 0.0) {
            return Err(CoreError::arg(
                "floor",
                format!("image {i}: must be finite and > 0, got {}", im.floor),
            ));
        }
    }
    if !(0.0..=1.0).contains(&s.step_weight)
        || s.step_window == 0
        || s.above_weight.is_nan()
        || s.above_weight < 0.0
        || s.above_pixels.is_nan()
        || s.above_pixels <= 0.0
    {
        return Err(CoreError::arg(
            "settings",
            format!("need 0 <= step_weight <= 1, step_window >= 1, above_weight >= 0, above_pixels > 0; got {s:?}"),
        ));
    }
    let mut out = vec![0f32; images.len() * rows * cols];
    let one = |(b, dst): (usize, &mut [f32])| cost_one(&images[b], rows, cols, s, dst);
    if parallel && images.len() > 1 {
        out.par_chunks_mut(rows * cols).enumerate().for_each(one);
    } else {
        out.chunks_mut(rows * cols).enumerate().for_each(one);
    }
    Ok(out)
}

fn cost_one(im: &CostImage<'_>, rows: usize, cols: usize, s: &CostSettings, dst: &mut [f32]) {
    let img = im.img;
    // Column sums of rows 0..r (exclusive), f64 so long 16-bit columns stay exact enough.
    let mut cs = vec![0f64; (rows + 1) * cols];
    for r in 0..rows {
        for c in 0..cols {
            cs[(r + 1) * cols + c] = cs[r * cols + c] + img[r * cols + c] as f64;
        }
    }
    let mut gmax = vec![0f32; cols];
    let mut tmax = vec![0f32; cols];
    let w = s.step_window;
    let step = |r: usize, c: usize| -> f32 {
        // No rows above the top row (or below the bottom one): no contrast to measure there.
        // (Taking the missing side as 0 made the top row's contrast the image's black level.)
        if r == 0 || r + 1 >= rows {
            return 0.0;
        }
        let hi = (r + 1 + w).min(rows);
        let lo = r.saturating_sub(w);
        let nb = (hi - (r + 1).min(rows)).max(1) as f64;
        let na = (r - lo).max(1) as f64;
        let below = (cs[hi * cols + c] - cs[(r + 1).min(rows) * cols + c]) / nb;
        let above = (cs[r * cols + c] - cs[lo * cols + c]) / na;
        ((below - above).max(0.0)) as f32
    };
    // Pass 1: edge terms and their per-column maxima (dst holds g, the step goes to tbuf).
    let mut tbuf = vec![0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let g = if r == 0 || r == rows - 1 {
                0.0
            } else {
                (0.5 * (img[(r + 1) * cols + c] - img[(r - 1) * cols + c])).max(0.0)
            };
            dst[r * cols + c] = g;
            gmax[c] = gmax[c].max(g);
            if s.step_weight > 0.0 {
                let t = step(r, c);
                tbuf[r * cols + c] = t;
                tmax[c] = tmax[c].max(t);
            }
        }
    }
    let gn: Vec<f32> = gmax.iter().map(|g| 1.0 / g.max(im.floor)).collect();
    let tn: Vec<f32> = tmax.iter().map(|t| 1.0 / t.max(im.floor)).collect();
    // Pass 2: combine, with the bright-above count running down each column.
    let mut bright_cum = vec![0f32; cols]; // bright pixels in rows pad..(r - margin - 1)
    let m = s.above_margin;
    let pad_rows = if im.pad > 0 { im.pad + m } else { 0 };
    for r in 0..rows {
        if r > m {
            let rr = r - m - 1;
            if rr >= im.pad {
                for c in 0..cols {
                    if img[rr * cols + c] > im.bright_threshold {
                        bright_cum[c] += 1.0;
                    }
                }
            }
        }
        for c in 0..cols {
            let i = r * cols + c;
            let mut v = -(1.0 - s.step_weight) * dst[i] * gn[c] - s.step_weight * tbuf[i] * tn[c];
            if s.above_weight > 0.0 {
                v += s.above_weight * (bright_cum[c] / s.above_pixels).min(1.0);
            }
            if r < pad_rows {
                v += 1.0;
            }
            dst[i] = v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exhaustive minimum over all paths (tiny sizes): the independent peer.
    fn brute(img: &[f32], rows: usize, cols: usize, jump: &[f32]) -> (f32, Vec<i64>) {
        let jmax = jump.len() - 1;
        let mut best = (f32::INFINITY, vec![]);
        let total = rows.pow(cols as u32);
        for code in 0..total {
            let mut p = vec![0usize; cols];
            let mut k = code;
            for c in 0..cols {
                p[c] = k % rows;
                k /= rows;
            }
            let mut v = 0.0;
            let mut ok = true;
            for c in 0..cols {
                v += img[p[c] * cols + c];
                if c > 0 {
                    let d = p[c].abs_diff(p[c - 1]);
                    if d > jmax {
                        ok = false;
                        break;
                    }
                    if d > 0 {
                        v += jump[d];
                    }
                }
            }
            if ok && v < best.0 {
                best = (v, p.iter().map(|&x| x as i64).collect());
            }
        }
        best
    }

    fn path_cost(img: &[f32], cols: usize, jump: &[f32], p: &[i64]) -> f32 {
        let mut v = 0.0;
        for c in 0..cols {
            v += img[p[c] as usize * cols + c];
            if c > 0 {
                let d = (p[c] - p[c - 1]).unsigned_abs() as usize;
                assert!(d < jump.len(), "move {d} beyond the limit");
                if d > 0 {
                    v += jump[d];
                }
            }
        }
        v
    }

    #[test]
    fn matches_exhaustive_search() {
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 33) as f32) / (1u64 << 31) as f32
        };
        for &(rows, cols) in &[(4usize, 5usize), (5, 4), (6, 4), (3, 6)] {
            for jump in [
                vec![0.0, 0.1],
                vec![0.0, 0.05, 0.3],
                vec![0.0, 0.2, 0.2, 0.9],
            ] {
                let img: Vec<f32> = (0..rows * cols).map(|_| rnd()).collect();
                let got = min_cost_paths(&img, [1, rows, cols], &jump, None, false).unwrap();
                let (want, _) = brute(&img, rows, cols, &jump);
                let have = path_cost(&img, cols, &jump, &got);
                assert!(
                    (have - want).abs() < 1e-5,
                    "{rows}x{cols} {jump:?}: {have} vs {want}"
                );
            }
        }
    }

    #[test]
    fn follows_a_planted_ridge_and_prior_pulls() {
        let (rows, cols) = (30, 40);
        let truth: Vec<usize> = (0..cols).map(|c| 10 + (c / 4)).collect();
        let mut img = vec![0f32; rows * cols];
        for c in 0..cols {
            img[truth[c] * cols + c] = -1.0;
        }
        let jump = [0.0, 0.01, 0.05];
        let got = min_cost_paths(&img, [1, rows, cols], &jump, None, false).unwrap();
        assert!(got.iter().zip(&truth).all(|(a, b)| *a == *b as i64));
        // Two B-scans in parallel give the same answer as one at a time.
        let two: Vec<f32> = img.iter().chain(img.iter()).copied().collect();
        let got2 = min_cost_paths(&two, [2, rows, cols], &jump, None, true).unwrap();
        assert_eq!(&got2[..cols], &got[..]);
        assert_eq!(&got2[cols..], &got[..]);
        // A flat cost image: a strong prior decides.
        let flat = vec![0f32; rows * cols];
        let pr = vec![7.0f32; cols];
        let p = Prior {
            rows: &pr,
            weight: 1.0,
            saturation_rows: 5.0,
        };
        let got = min_cost_paths(&flat, [1, rows, cols], &jump, Some(p), false).unwrap();
        assert!(got.iter().all(|&r| r == 7));
    }

    #[test]
    fn rejects_bad_input() {
        let img = vec![0f32; 12];
        assert!(min_cost_paths(&img, [1, 3, 5], &[0.0, 1.0], None, false).is_err());
        assert!(min_cost_paths(&img, [1, 3, 4], &[0.0], None, false).is_err());
        assert!(min_cost_paths(&img, [1, 3, 4], &[0.0, -1.0], None, false).is_err());
        let mut bad = img.clone();
        bad[3] = f32::NAN;
        assert!(min_cost_paths(&bad, [1, 3, 4], &[0.0, 1.0], None, false).is_err());
        let pr = vec![1.0f32; 3];
        let p = Prior {
            rows: &pr,
            weight: 1.0,
            saturation_rows: 1.0,
        };
        assert!(min_cost_paths(&img, [1, 3, 4], &[0.0, 1.0], Some(p), false).is_err());
        assert!(min_cost_paths(&img, [0, 3, 4], &[0.0, 1.0], None, false).is_err());
    }
}
