//! Multi-objective evaluation helpers, pure functions: Pareto filter, exact 2D hypervolume, deterministic
//! K-means, least-squares line with a 95 % confidence band of the mean, Spearman's ρ.
//!
//! Objective points are `(efficiency, emission)`, **both maximised** (emission is a negated CO₂ rate).

use serde::{Deserialize, Serialize};

/// One objective point: `(efficiency, emission)`, both maximised.
pub type Point = (f64, f64);

/// `a` dominates `b`: at least as good in both objectives and strictly better in one.
pub fn dominates(a: Point, b: Point) -> bool {
    a.0 >= b.0 && a.1 >= b.1 && (a.0 > b.0 || a.1 > b.1)
}

/// Indices of the non-dominated points, sorted by efficiency descending (then emission descending, then index).
///
/// Ties: exact duplicates do not dominate each other, so all copies of a non-dominated point are kept (the
/// reference code's sweep keeps only the first; the hypervolume is the same either way). Points with a NaN
/// coordinate are never on the front.
pub fn pareto_front(points: &[Point]) -> Vec<usize> {
    let finite = |p: Point| !p.0.is_nan() && !p.1.is_nan();
    let mut front: Vec<usize> = (0..points.len())
        .filter(|&i| finite(points[i]))
        .filter(|&i| !points.iter().any(|&q| finite(q) && dominates(q, points[i])))
        .collect();
    front.sort_by(|&a, &b| {
        let (pa, pb) = (points[a], points[b]);
        pb.0.total_cmp(&pa.0).then(pb.1.total_cmp(&pa.1)).then(a.cmp(&b))
    });
    front
}

/// Exact 2D hypervolume of `points` (any set; dominated points add nothing) with respect to `reference`:
/// the area dominated by the points and dominating the reference. Points that do not strictly dominate the
/// reference in both coordinates are ignored.
///
/// Sweep (the reference's §13.3): by efficiency descending, each point adds `(x − r_x)·(y − y_prev)` when its
/// emission `y` exceeds the best emission seen so far (`y_prev`, initially `r_y`).
pub fn hypervolume_2d(points: &[Point], reference: Point) -> f64 {
    let mut kept: Vec<Point> = points.iter().copied().filter(|p| p.0 > reference.0 && p.1 > reference.1).collect();
    kept.sort_by(|a, b| b.0.total_cmp(&a.0).then(b.1.total_cmp(&a.1)));
    let mut best_y = reference.1;
    let mut volume = 0.0;
    for (x, y) in kept {
        if y > best_y {
            volume += (x - reference.0) * (y - best_y);
            best_y = y;
        }
    }
    volume
}

/// Names of the clusters in order of mean efficiency, for `k` = 1, 2, 3.
pub fn cluster_names(k: usize) -> &'static [&'static str] {
    match k {
        0 => &[],
        1 => &["balanced"],
        2 => &["emission saving", "performance"],
        _ => &["emission saving", "balanced", "performance"],
    }
}

/// K-means result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Clustering {
    /// Cluster of each input point: 0 = lowest mean efficiency.
    pub labels: Vec<usize>,
    /// Name of each cluster (see [`cluster_names`]; beyond 3 clusters, `cluster <i>`).
    pub names: Vec<String>,
    /// Cluster centres in the original (not normalised) units, in label order.
    pub centres: Vec<Point>,
    /// Lloyd iterations until the assignment stopped changing.
    pub iterations: usize,
}

/// SplitMix64, the deterministic generator of the K-means++ seeding.
struct SplitMix(u64);

impl SplitMix {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

fn dist2(a: Point, b: Point) -> f64 {
    (a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)
}

/// Deterministic K-means with `min(k, n)` clusters.
///
/// Each axis is first min–max normalised to [0, 1] (a constant axis becomes 0). Seeding is K-means++ from a
/// SplitMix64 stream of `seed` (the first centre uniformly, each further one with probability ∝ D²; when every
/// D² is 0, the first point not yet a centre). Then Lloyd iterations (nearest centre, ties to the lower index;
/// an empty cluster keeps its centre) until the assignment no longer changes (at most 1000). Clusters are
/// relabelled by mean efficiency ascending: `emission saving` < `balanced` < `performance` for k = 3.
pub fn kmeans(points: &[Point], k: usize, seed: u64) -> Clustering {
    let n = points.len();
    let k = k.min(n);
    if k == 0 {
        return Clustering { labels: Vec::new(), names: Vec::new(), centres: Vec::new(), iterations: 0 };
    }
    let normalise = |values: Vec<f64>| {
        let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let range = hi - lo;
        values.into_iter().map(|v| if range > 0.0 { (v - lo) / range } else { 0.0 }).collect::<Vec<f64>>()
    };
    let xs = normalise(points.iter().map(|p| p.0).collect());
    let ys = normalise(points.iter().map(|p| p.1).collect());
    let norm: Vec<Point> = xs.into_iter().zip(ys).collect();

    let mut rng = SplitMix(seed);
    let mut chosen: Vec<usize> = vec![(rng.next_u64() % n as u64) as usize];
    while chosen.len() < k {
        let d2: Vec<f64> =
            norm.iter().map(|&p| chosen.iter().map(|&c| dist2(p, norm[c])).fold(f64::INFINITY, f64::min)).collect();
        let total: f64 = d2.iter().sum();
        let next = if total > 0.0 {
            let target = rng.uniform() * total;
            let mut acc = 0.0;
            let mut pick = None;
            for (i, &d) in d2.iter().enumerate() {
                acc += d;
                if d > 0.0 && acc > target {
                    pick = Some(i);
                    break;
                }
            }
            // Rounding can leave `acc` just short of `target`: take the last point with D² > 0.
            pick.unwrap_or_else(|| d2.iter().rposition(|&d| d > 0.0).unwrap_or(0))
        } else {
            (0..n).find(|i| !chosen.contains(i)).unwrap_or(0)
        };
        chosen.push(next);
    }
    let mut centres: Vec<Point> = chosen.iter().map(|&i| norm[i]).collect();
    let assign = |centres: &[Point]| -> Vec<usize> {
        norm.iter()
            .map(|&p| {
                let mut best = 0;
                for c in 1..centres.len() {
                    if dist2(p, centres[c]) < dist2(p, centres[best]) {
                        best = c;
                    }
                }
                best
            })
            .collect()
    };
    let mut labels = assign(&centres);
    let mut iterations = 0;
    for _ in 0..1000 {
        iterations += 1;
        for (c, centre) in centres.iter_mut().enumerate() {
            let members: Vec<Point> = norm.iter().zip(&labels).filter(|(_, l)| **l == c).map(|(p, _)| *p).collect();
            if !members.is_empty() {
                let m = members.len() as f64;
                *centre = (members.iter().map(|p| p.0).sum::<f64>() / m, members.iter().map(|p| p.1).sum::<f64>() / m);
            }
        }
        let next = assign(&centres);
        if next == labels {
            break;
        }
        labels = next;
    }
    // Relabel by mean efficiency (original units) ascending; empty clusters last.
    let mean_of = |c: usize, axis: fn(&Point) -> f64| {
        let v: Vec<f64> = points.iter().zip(&labels).filter(|(_, l)| **l == c).map(|(p, _)| axis(p)).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let mut order: Vec<usize> = (0..k).collect();
    order.sort_by(|&a, &b| {
        let (ma, mb) = (mean_of(a, |p| p.0).unwrap_or(f64::INFINITY), mean_of(b, |p| p.0).unwrap_or(f64::INFINITY));
        ma.total_cmp(&mb).then(a.cmp(&b))
    });
    let mut rank = vec![0; k];
    for (r, &c) in order.iter().enumerate() {
        rank[c] = r;
    }
    let names = cluster_names(k);
    Clustering {
        labels: labels.iter().map(|&l| rank[l]).collect(),
        names: (0..k).map(|i| names.get(i).map_or_else(|| format!("cluster {i}"), |s| s.to_string())).collect(),
        centres: order
            .iter()
            .map(|&c| (mean_of(c, |p| p.0).unwrap_or(f64::NAN), mean_of(c, |p| p.1).unwrap_or(f64::NAN)))
            .collect(),
        iterations,
    }
}

/// Two-sided 97.5 % quantile of Student's t for `dof` degrees of freedom: a table (4 decimals) up to 30, then
/// the Cornish–Fisher expansion around z = 1.959964 to the ν⁻³ term (error < 10⁻⁴ beyond 30). NaN for 0.
pub fn t_quantile_975(dof: usize) -> f64 {
    const TABLE: [f64; 30] = [
        12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281, 2.2010, 2.1788, 2.1604,
        2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860, 2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518,
        2.0484, 2.0452, 2.0423,
    ];
    match dof {
        0 => f64::NAN,
        1..=30 => TABLE[dof - 1],
        _ => {
            let z: f64 = 1.959_963_985;
            let v = dof as f64;
            z + (z.powi(3) + z) / (4.0 * v)
                + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * v * v)
                + (3.0 * z.powi(7) + 19.0 * z.powi(5) + 17.0 * z.powi(3) - 15.0 * z) / (384.0 * v.powi(3))
        }
    }
}

/// For `#[serde(deserialize_with)]` on an `f64` that may be NaN: serde_json writes NaN as `null`, and this
/// reads `null` back as NaN (a report with a two-point fit must read back like any other).
pub fn f64_or_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Ordinary least-squares line with what its 95 % confidence band of the mean needs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LinearFit {
    /// Slope.
    pub slope: f64,
    /// Intercept.
    pub intercept: f64,
    /// Points fitted.
    pub n: usize,
    /// Mean of the xs.
    pub x_mean: f64,
    /// Σ (x − x̄)².
    pub sxx: f64,
    /// Residual standard deviation, √(SSE / (n − 2)); NaN for n = 2.
    #[serde(deserialize_with = "f64_or_nan")]
    pub residual_sd: f64,
    /// t quantile (0.975, n − 2 dof) of the band; NaN for n = 2.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t: f64,
}

impl LinearFit {
    /// The line at `x`.
    pub fn at(&self, x: f64) -> f64 {
        self.intercept + self.slope * x
    }

    /// Half-width of the 95 % confidence band of the mean at `x`: `t · s · √(1/n + (x − x̄)² / Sxx)`.
    pub fn band(&self, x: f64) -> f64 {
        self.t * self.residual_sd * (1.0 / self.n as f64 + (x - self.x_mean).powi(2) / self.sxx).sqrt()
    }
}

/// Least-squares line through `(xs, ys)` (NaN pairs dropped); `None` with fewer than 2 points or all xs equal.
/// The returned fit gives slope, intercept and the band half-width ([`LinearFit::band`]) at any x.
pub fn linear_fit_with_band(xs: &[f64], ys: &[f64]) -> Option<LinearFit> {
    let pairs: Vec<(f64, f64)> =
        xs.iter().zip(ys).filter(|(x, y)| x.is_finite() && y.is_finite()).map(|(x, y)| (*x, *y)).collect();
    let n = pairs.len();
    if n < 2 {
        return None;
    }
    let x_mean = pairs.iter().map(|p| p.0).sum::<f64>() / n as f64;
    let y_mean = pairs.iter().map(|p| p.1).sum::<f64>() / n as f64;
    let sxx: f64 = pairs.iter().map(|p| (p.0 - x_mean).powi(2)).sum();
    if sxx <= 0.0 {
        return None;
    }
    let sxy: f64 = pairs.iter().map(|p| (p.0 - x_mean) * (p.1 - y_mean)).sum();
    let slope = sxy / sxx;
    let intercept = y_mean - slope * x_mean;
    let sse: f64 = pairs.iter().map(|p| (p.1 - intercept - slope * p.0).powi(2)).sum();
    let (residual_sd, t) =
        if n > 2 { ((sse / (n - 2) as f64).sqrt(), t_quantile_975(n - 2)) } else { (f64::NAN, f64::NAN) };
    Some(LinearFit { slope, intercept, n, x_mean, sxx, residual_sd, t })
}

/// Ranks from 1, ties sharing their average rank.
fn ranks(values: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let mut ranks = vec![0.0; values.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && values[order[j + 1]] == values[order[i]] {
            j += 1;
        }
        let rank = (i + j) as f64 / 2.0 + 1.0;
        for &o in &order[i..=j] {
            ranks[o] = rank;
        }
        i = j + 1;
    }
    ranks
}

/// Spearman's ρ (Pearson correlation of the average ranks; NaN pairs dropped); `None` with fewer than 2 points
/// or a constant variable.
pub fn spearman(xs: &[f64], ys: &[f64]) -> Option<f64> {
    let pairs: Vec<(f64, f64)> =
        xs.iter().zip(ys).filter(|(x, y)| !x.is_nan() && !y.is_nan()).map(|(x, y)| (*x, *y)).collect();
    if pairs.len() < 2 {
        return None;
    }
    let rx = ranks(&pairs.iter().map(|p| p.0).collect::<Vec<_>>());
    let ry = ranks(&pairs.iter().map(|p| p.1).collect::<Vec<_>>());
    let n = rx.len() as f64;
    let (mx, my) = (rx.iter().sum::<f64>() / n, ry.iter().sum::<f64>() / n);
    let cov: f64 = rx.iter().zip(&ry).map(|(a, b)| (a - mx) * (b - my)).sum();
    let vx: f64 = rx.iter().map(|a| (a - mx).powi(2)).sum();
    let vy: f64 = ry.iter().map(|b| (b - my).powi(2)).sum();
    (vx > 0.0 && vy > 0.0).then(|| cov / (vx * vy).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn front_by_hand() {
        // (1,5) (2,4) (3,1) non-dominated; (1.5,3) dominated by (2,4); (2,4) duplicated; (0,0) dominated.
        let pts = [(1.0, 5.0), (2.0, 4.0), (1.5, 3.0), (3.0, 1.0), (2.0, 4.0), (0.0, 0.0)];
        assert_eq!(pareto_front(&pts), vec![3, 1, 4, 0]);
        // Same efficiency, different emission: only the better one.
        assert_eq!(pareto_front(&[(1.0, 1.0), (1.0, 2.0)]), vec![1]);
        assert_eq!(pareto_front(&[]), Vec::<usize>::new());
        assert_eq!(pareto_front(&[(f64::NAN, 1.0), (0.0, 0.0)]), vec![1]);
    }

    #[test]
    fn hypervolume_by_hand() {
        let r = (0.0, 0.0);
        // Staircase of (3,1), (2,4), (1,5): 3·1 + 2·3 + 1·1 = 10.
        assert!((hypervolume_2d(&[(1.0, 5.0), (2.0, 4.0), (3.0, 1.0)], r) - 10.0).abs() < 1e-12);
        // A dominated point and a duplicate change nothing; a point not dominating the reference is ignored.
        let with_extra = [(1.0, 5.0), (2.0, 4.0), (3.0, 1.0), (1.5, 3.0), (2.0, 4.0), (10.0, -1.0)];
        assert!((hypervolume_2d(&with_extra, r) - 10.0).abs() < 1e-12);
        assert_eq!(hypervolume_2d(&[], r), 0.0);
        // The reference point of the reference code.
        let hv = hypervolume_2d(&[(10.0, -0.03)], (0.0, -1.03));
        assert!((hv - 10.0).abs() < 1e-12);
    }

    #[test]
    fn kmeans_three_obvious_groups() {
        let pts =
            [(1.0, -1.0), (1.1, -1.05), (0.9, -0.95), (5.0, -3.0), (5.1, -3.1), (9.0, -6.0), (9.2, -6.1), (8.9, -5.9)];
        for seed in [0, 1, 42, 12345] {
            let c = kmeans(&pts, 3, seed);
            assert_eq!(c.labels, vec![0, 0, 0, 1, 1, 2, 2, 2], "seed {seed}");
            assert_eq!(c.names, vec!["emission saving", "balanced", "performance"]);
            assert!((c.centres[1].0 - 5.05).abs() < 1e-12);
        }
        assert_eq!(kmeans(&pts, 3, 7), kmeans(&pts, 3, 7));
        let two = kmeans(&pts[..2], 3, 0);
        assert_eq!(two.labels, vec![0, 1]);
        assert_eq!(kmeans(&[(1.0, 1.0); 4], 3, 0).labels.len(), 4);
    }

    /// A two-point fit has no band (NaN, written `null`) and reads back from JSON all the same.
    #[test]
    fn a_two_point_fit_round_trips_through_json() {
        let f = linear_fit_with_band(&[0.0, 1.0], &[1.0, 3.0]).unwrap();
        assert!(f.residual_sd.is_nan() && f.t.is_nan() && f.band(0.5).is_nan());
        let text = serde_json::to_string(&f).unwrap();
        assert!(text.contains("\"residual_sd\":null"), "{text}");
        let back: LinearFit = serde_json::from_str(&text).unwrap();
        assert_eq!((back.slope, back.n), (2.0, 2));
        assert!(back.residual_sd.is_nan() && back.t.is_nan());
    }

    #[test]
    fn linear_fit_by_hand() {
        // y = 2x + 1 plus residuals +1, −1, −1, +1 at x = 0..3: slope stays 2 − (0 from symmetric)… by hand:
        // x̄ = 1.5, ȳ = 4, Sxx = 5, Sxy = (−1.5)(−2)+(−0.5)(−2)+(0.5)(0)+(1.5)(4)… computed below.
        let xs = [0.0, 1.0, 2.0, 3.0];
        let ys = [2.0, 2.0, 4.0, 8.0];
        let f = linear_fit_with_band(&xs, &ys).unwrap();
        // Sxy = (−1.5)(−2) + (−0.5)(−2) + 0.5·0 + 1.5·4 = 10 → slope 2, intercept 4 − 3 = 1.
        assert!((f.slope - 2.0).abs() < 1e-12 && (f.intercept - 1.0).abs() < 1e-12);
        // Residuals 1, −1, −1, 1 → SSE 4, s = √2; t(2) = 4.3027; band at x̄ = t·s/2.
        assert!((f.residual_sd - 2f64.sqrt()).abs() < 1e-12);
        assert!((f.band(1.5) - 4.3027 * 2f64.sqrt() / 2.0).abs() < 1e-9);
        assert!((f.band(0.0) - 4.3027 * 2f64.sqrt() * (0.25f64 + 2.25 / 5.0).sqrt()).abs() < 1e-9);
        assert!(linear_fit_with_band(&[1.0], &[1.0]).is_none());
        assert!(linear_fit_with_band(&[1.0, 1.0], &[1.0, 2.0]).is_none());
        assert!(linear_fit_with_band(&[0.0, 1.0], &[1.0, 2.0]).unwrap().band(0.5).is_nan());
    }

    #[test]
    fn t_quantiles() {
        assert_eq!(t_quantile_975(1), 12.7062);
        assert!((t_quantile_975(31) - 2.0395).abs() < 2e-4);
        assert!((t_quantile_975(60) - 2.0003).abs() < 2e-4);
        assert!((t_quantile_975(120) - 1.9799).abs() < 2e-4);
        assert!((t_quantile_975(1_000_000) - 1.96).abs() < 1e-3);
    }

    #[test]
    fn spearman_by_hand() {
        assert_eq!(spearman(&[1.0, 2.0, 3.0], &[10.0, 20.0, 30.0]), Some(1.0));
        assert_eq!(spearman(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]), Some(-1.0));
        // Monotone but non-linear is still 1.
        assert!((spearman(&[1.0, 2.0, 3.0, 4.0], &[1.0, 8.0, 27.0, 64.0]).unwrap() - 1.0).abs() < 1e-12);
        // Ties: ranks x = 1, 2.5, 2.5, 4; y = 1, 2, 3, 4 → ρ = 4.5 / √(4.5·5).
        let rho = spearman(&[1.0, 2.0, 2.0, 3.0], &[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert!((rho - 4.5 / (4.5f64 * 5.0).sqrt()).abs() < 1e-12);
        assert_eq!(spearman(&[1.0, 1.0], &[1.0, 2.0]), None);
    }
}
