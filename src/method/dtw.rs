//! Dynamic Time Warping between action chunks: the uncertainty score `U_t` of the
//! cognitive clutch (paper Sec. 4.1, Algorithm 1 line 3) and the `MEDOID` selector.
//!
//! Owns: the DTW recurrence exactly as the paper states it, and the medoid built on it.
//!
//! Invariant: for sequences `a` (n poses) and `b` (m poses) of `dim`-dimensional poses,
//! [`dtw`] returns `Gamma(n, m)` where `Gamma(0,0) = 0`, `Gamma(i,0) = Gamma(0,j) = inf`
//! for `i, j > 0`, and
//! `Gamma(i,j) = ||a_i - b_j||_2 + min(Gamma(i-1,j), Gamma(i,j-1), Gamma(i-1,j-1))`.
//! With `n = m = H` this is the paper's `U = Gamma(H, H)`. The result is exactly
//! symmetric (`dtw(a,b) == dtw(b,a)` bit for bit) and exactly 0 for equal inputs.
//!
//! Precision: each local cost's sum of squares is formed in f32 (the inputs are f32, and
//! this keeps the cost loop wide-SIMD), its square root and the whole cumulative matrix
//! are carried in f64. A path sums up to `n + m - 1` local costs; carrying them in f64
//! makes the accumulated rounding error negligible next to the f32 inputs, so the score
//! does not drift with the horizon's length, at no measurable cost (the recurrence is
//! `O(n*m)` scalar ops against `O(n*m*dim)` for the local costs). The final value is
//! rounded once to f32.
//!
//! Hot path: [`dtw`] allocates nothing once its [`DtwScratch`] has grown to the longest
//! `b` seen. For each row `i` it first computes all local costs `d(a_i, b_j)` into a
//! cost row (vectorised across `j` over a transposed, zero-padded copy of `b`, with the
//! accumulators in registers, so it is fast for any `dim`, including 7), then runs the
//! recurrence over one rolling row of `Gamma` overwritten in place. Rows are processed
//! in pairs whose recurrences are interleaved column by column, so two independent
//! `min + add` dependency chains are in flight. Memory is `O(m * dim)`. Safe Rust only,
//! no runtime CPU dispatch: compiled for baseline x86-64 the cost loop uses SSE; a build
//! with `-C target-cpu=native` widens it automatically.

/// Column padding granularity of the local-cost kernel (the smallest block it runs).
const PAD: usize = 8;

/// Sums of squares `out[l] = sum_k (pa[k] - bt[k*mp + j0 + l])^2` for `B` consecutive
/// columns starting at `j0`, summed over `k` in order, accumulators held in registers
/// (the compiler keeps `B / 4` SSE registers, independent add chains).
#[inline(always)]
fn sq_block<const B: usize>(pa: &[f32], bt: &[f32], mp: usize, j0: usize, out: &mut [f32]) {
    let mut acc = [0.0f32; B];
    for (&x, col) in pa.iter().zip(bt.chunks_exact(mp)) {
        let col: &[f32; B] = col[j0..j0 + B].try_into().expect("block in bounds");
        for l in 0..B {
            let d = x - col[l];
            acc[l] += d * d;
        }
    }
    out[j0..j0 + B].copy_from_slice(&acc);
}

/// Local costs `cost[j] = ||pa - b_j||_2` for `j < cost.len()`, from the transposed,
/// column-padded `bt` (`mp` columns): sums of squares in column blocks of 32, then 16,
/// then 8 into `sq` (f32, summed over `k` in order: the same order whichever argument
/// comes first, hence exact symmetry), square roots in f64.
#[inline(always)]
fn cost_row(pa: &[f32], bt: &[f32], mp: usize, sq: &mut [f32], cost: &mut [f64]) {
    let mut j0 = 0;
    while j0 + 32 <= mp {
        sq_block::<32>(pa, bt, mp, j0, sq);
        j0 += 32;
    }
    if j0 + 16 <= mp {
        sq_block::<16>(pa, bt, mp, j0, sq);
        j0 += 16;
    }
    if j0 + 8 <= mp {
        sq_block::<8>(pa, bt, mp, j0, sq);
    }
    for (c, &s) in cost.iter_mut().zip(sq.iter()) {
        *c = f64::from(s).sqrt();
    }
}

/// `min` of two values without NaN handling (a plain `minsd`); the DTW inputs are
/// finite, and with a NaN the result is merely unspecified.
#[inline(always)]
fn min2(x: f64, y: f64) -> f64 {
    if y < x {
        y
    } else {
        x
    }
}

/// Reusable working memory for [`dtw`]: the rolling `Gamma` row, the local-cost row and a
/// transposed copy of the second sequence.
///
/// Create one per thread (or per worker) and pass it to every call; it grows to the
/// largest second sequence seen and never shrinks.
#[derive(Debug, Clone, Default)]
pub struct DtwScratch {
    /// `Gamma(i, 0..=m)`, rolling.
    row: Vec<f64>,
    /// `d(a_i, b_j)` for the current `i` (padded to a multiple of `PAD`).
    cost: Vec<f64>,
    /// Sums of squares for the current `i` (padded like `cost`).
    sq: Vec<f32>,
    /// `b` transposed to `[dim, m]` (columns padded to a multiple of `PAD`).
    bt: Vec<f32>,
}

impl DtwScratch {
    /// An empty scratch; the first [`dtw`] call sizes it.
    pub fn new() -> Self {
        Self::default()
    }

    /// A scratch already sized for second sequences of up to `max_poses` poses of `dim`
    /// values, so that no call with such inputs ever allocates.
    pub fn with_capacity(max_poses: usize, dim: usize) -> Self {
        Self {
            row: Vec::with_capacity(max_poses + 1),
            cost: Vec::with_capacity(max_poses.div_ceil(PAD) * PAD),
            sq: Vec::with_capacity(max_poses.div_ceil(PAD) * PAD),
            bt: Vec::with_capacity(max_poses.div_ceil(PAD) * PAD * dim),
        }
    }
}

/// DTW distance between pose sequences `a` and `b` (row-major, `dim` values per pose),
/// using `scratch` as working memory; see the module docs for the exact recurrence.
///
/// The sequences may have different lengths (`a.len()/dim` and `b.len()/dim` poses).
/// Two empty sequences give 0; one empty and one non-empty give `f32::INFINITY` (no
/// alignment exists). Inputs are expected finite (the API validates them); a NaN input
/// gives an unspecified result, never a panic.
///
/// # Panics
/// If `dim == 0` or either length is not a multiple of `dim` (a caller bug: chunk shapes
/// are validated before this point).
pub fn dtw(a: &[f32], b: &[f32], dim: usize, scratch: &mut DtwScratch) -> f32 {
    assert!(dim > 0, "dtw: pose dimension must be positive");
    assert!(
        a.len() % dim == 0 && b.len() % dim == 0,
        "dtw: sequence lengths {} and {} are not multiples of the pose dimension {dim}",
        a.len(),
        b.len()
    );
    let n = a.len() / dim;
    let m = b.len() / dim;
    if n == 0 || m == 0 {
        return if n == m { 0.0 } else { f32::INFINITY };
    }

    let DtwScratch { row, cost, sq, bt } = scratch;

    // bt[k*mp + j] = b[j*dim + k], with the columns padded with zeros to a multiple of
    // the block width (padded costs are computed and ignored).
    let mp = m.div_ceil(PAD) * PAD;
    bt.clear();
    bt.resize(mp * dim, 0.0);
    for (j, pb) in b.chunks_exact(dim).enumerate() {
        for (k, &x) in pb.iter().enumerate() {
            bt[k * mp + j] = x;
        }
    }
    cost.clear();
    cost.resize(2 * mp, 0.0);
    sq.clear();
    sq.resize(mp, 0.0);
    let (c1, c2) = cost.split_at_mut(mp);
    let (c1, c2) = (&mut c1[..m], &mut c2[..m]);

    // row[j] holds Gamma(i-1, j) before row i is processed and Gamma(i, j) after.
    row.clear();
    row.resize(m + 1, f64::INFINITY);
    row[0] = 0.0; // Gamma(0, 0)

    // Rows in pairs (i, i+1): the two recurrences are interleaved column by column, so
    // two independent `min + add` chains are in flight instead of one.
    let pairs = a.chunks_exact(2 * dim);
    let last = pairs.remainder();
    for pp in pairs {
        let (pa1, pa2) = pp.split_at(dim);
        cost_row(pa1, bt, mp, sq, c1);
        cost_row(pa2, bt, mp, sq, c2);
        let mut d1 = row[0]; // Gamma(i-1, j-1)
        let mut l1 = f64::INFINITY; // Gamma(i, j-1)
        let mut l2 = f64::INFINITY; // Gamma(i+1, j-1)
        row[0] = f64::INFINITY;
        for ((cell, &x1), &x2) in row[1..].iter_mut().zip(c1.iter()).zip(c2.iter()) {
            // up = Gamma(i-1, j); Gamma(i, j) = v1.
            let up1 = *cell;
            let v1 = x1 + min2(min2(up1, d1), l1);
            // Gamma(i+1, j): up = Gamma(i, j) = v1, diag = Gamma(i, j-1) = l1, left = l2.
            let v2 = x2 + min2(min2(l2, l1), v1);
            *cell = v2;
            d1 = up1;
            l1 = v1;
            l2 = v2;
        }
    }
    if !last.is_empty() {
        cost_row(last, bt, mp, sq, c1);
        let mut diag = row[0]; // Gamma(i-1, 0)
        row[0] = f64::INFINITY; // Gamma(i, 0), i > 0
        let mut left = f64::INFINITY; // Gamma(i, j-1)
        for (cell, &c) in row[1..].iter_mut().zip(c1.iter()) {
            let up = *cell; // Gamma(i-1, j)
            let v = c + min2(min2(up, diag), left);
            *cell = v;
            diag = up;
            left = v;
        }
    }
    row[m] as f32
}

/// Convenience form of [`dtw`] that allocates its own scratch; prefer [`dtw`] with a
/// reused [`DtwScratch`] in loops.
///
/// # Panics
/// As [`dtw`].
pub fn dtw_distance(a: &[f32], b: &[f32], dim: usize) -> f32 {
    dtw(a, b, dim, &mut DtwScratch::new())
}

/// Index of the medoid of `chunks`: the chunk with the least summed DTW distance to all
/// the others (the `MEDOID` selector). Ties go to the lowest index. Each unordered pair is
/// computed once (DTW is exactly symmetric); sums are carried in f64.
///
/// # Panics
/// If `chunks` is empty, or on the shape errors of [`dtw`].
pub fn medoid(chunks: &[&[f32]], dim: usize) -> usize {
    assert!(!chunks.is_empty(), "medoid: no candidates");
    let n = chunks.len();
    let mut sums = vec![0.0f64; n];
    let mut scratch = DtwScratch::new();
    for i in 0..n {
        for j in (i + 1)..n {
            let d = f64::from(dtw(chunks[i], chunks[j], dim, &mut scratch));
            sums[i] += d;
            sums[j] += d;
        }
    }
    let mut best = 0;
    for (i, &s) in sums.iter().enumerate().skip(1) {
        if s < sums[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Literal transcription of the paper's recurrence, recursive, in f64, no memo.
    /// Exponential, so only for small sequences.
    fn gamma_recursive(a: &[f32], b: &[f32], dim: usize, i: usize, j: usize) -> f64 {
        if i == 0 && j == 0 {
            return 0.0;
        }
        if i == 0 || j == 0 {
            return f64::INFINITY;
        }
        let pa = &a[(i - 1) * dim..i * dim];
        let pb = &b[(j - 1) * dim..j * dim];
        let cost = pa
            .iter()
            .zip(pb)
            .map(|(x, y)| {
                let d = f64::from(*x) - f64::from(*y);
                d * d
            })
            .sum::<f64>()
            .sqrt();
        let m = gamma_recursive(a, b, dim, i - 1, j)
            .min(gamma_recursive(a, b, dim, i, j - 1))
            .min(gamma_recursive(a, b, dim, i - 1, j - 1));
        cost + m
    }

    fn reference_recursive(a: &[f32], b: &[f32], dim: usize) -> f64 {
        gamma_recursive(a, b, dim, a.len() / dim, b.len() / dim)
    }

    /// Full (n+1)x(m+1) matrix reference in f64, for larger sequences.
    fn reference_matrix(a: &[f32], b: &[f32], dim: usize) -> f64 {
        let (n, m) = (a.len() / dim, b.len() / dim);
        let mut g = vec![vec![f64::INFINITY; m + 1]; n + 1];
        g[0][0] = 0.0;
        for i in 1..=n {
            for j in 1..=m {
                let cost = (0..dim)
                    .map(|k| {
                        let d = f64::from(a[(i - 1) * dim + k]) - f64::from(b[(j - 1) * dim + k]);
                        d * d
                    })
                    .sum::<f64>()
                    .sqrt();
                g[i][j] = cost + g[i - 1][j].min(g[i][j - 1]).min(g[i - 1][j - 1]);
            }
        }
        g[n][m]
    }

    fn random_seq(rng: &mut ChaCha8Rng, poses: usize, dim: usize) -> Vec<f32> {
        (0..poses * dim)
            .map(|_| rng.random_range(-2.0f32..2.0))
            .collect()
    }

    fn close(got: f32, want: f64) -> bool {
        (f64::from(got) - want).abs() <= 1e-5 * want.abs().max(1.0)
    }

    #[test]
    fn hand_computed_3x3_one_dimensional() {
        // a = [0, 1, 2], b = [0, 2, 2], D = 1. Local costs |a_i - b_j|:
        //            b1=0 b2=2 b3=2
        //   a1=0  :   0    2    2
        //   a2=1  :   1    1    1
        //   a3=2  :   2    0    0
        // Gamma (row i, column j), borders infinite, Gamma(0,0) = 0:
        //   G(1,1) = 0 + G(0,0)                        = 0
        //   G(1,2) = 2 + min(G(0,2)=inf, G(1,1)=0, G(0,1)=inf) = 2
        //   G(1,3) = 2 + G(1,2)                        = 4
        //   G(2,1) = 1 + G(1,1)                        = 1
        //   G(2,2) = 1 + min(G(1,2)=2, G(2,1)=1, G(1,1)=0) = 1
        //   G(2,3) = 1 + min(G(1,3)=4, G(2,2)=1, G(1,2)=2) = 2
        //   G(3,1) = 2 + G(2,1)                        = 3
        //   G(3,2) = 0 + min(G(2,2)=1, G(3,1)=3, G(2,1)=1) = 1
        //   G(3,3) = 0 + min(G(2,3)=2, G(3,2)=1, G(2,2)=1) = 1
        // U = G(3,3) = 1.
        let a = [0.0, 1.0, 2.0];
        let b = [0.0, 2.0, 2.0];
        assert_eq!(dtw_distance(&a, &b, 1), 1.0);
        assert_eq!(dtw_distance(&b, &a, 1), 1.0);
    }

    #[test]
    fn hand_computed_two_dimensional_euclidean_cost() {
        // Single poses (0,0) vs (3,4): Gamma(1,1) = ||(3,4)|| = 5.
        assert_eq!(dtw_distance(&[0.0, 0.0], &[3.0, 4.0], 2), 5.0);
        // Two poses each: a = (0,0),(3,4); b = (3,4),(3,4). Costs: [[5,5],[0,0]].
        // G(1,1)=5, G(1,2)=10, G(2,1)=5, G(2,2)=0+min(10,5,5)=5.
        let a = [0.0, 0.0, 3.0, 4.0];
        let b = [3.0, 4.0, 3.0, 4.0];
        assert_eq!(dtw_distance(&a, &b, 2), 5.0);
    }

    #[test]
    fn different_lengths_are_supported() {
        // a = (0,0),(3,4) (2 poses); b = (0,0),(0,0),(3,4) (3 poses).
        // Costs: [[0,0,5],[5,5,0]]; G(1,·) = 0,0,5; G(2,1)=5, G(2,2)=5+0=5, G(2,3)=0+min(5,5,0)=0.
        let a = [0.0, 0.0, 3.0, 4.0];
        let b = [0.0, 0.0, 0.0, 0.0, 3.0, 4.0];
        assert_eq!(dtw_distance(&a, &b, 2), 0.0);
        assert_eq!(dtw_distance(&b, &a, 2), 0.0);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for (n, m) in [(1, 5), (4, 2), (6, 3)] {
            let a = random_seq(&mut rng, n, 3);
            let b = random_seq(&mut rng, m, 3);
            assert!(close(
                dtw_distance(&a, &b, 3),
                reference_recursive(&a, &b, 3)
            ));
        }
    }

    #[test]
    fn empty_sequences() {
        assert_eq!(dtw_distance(&[], &[], 7), 0.0);
        assert_eq!(dtw_distance(&[], &[1.0; 7], 7), f32::INFINITY);
        assert_eq!(dtw_distance(&[1.0; 14], &[], 7), f32::INFINITY);
    }

    #[test]
    fn equal_sequences_give_zero() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for (h, d) in [(1, 1), (10, 7), (50, 14), (50, 32)] {
            let a = random_seq(&mut rng, h, d);
            assert_eq!(dtw_distance(&a, &a, d), 0.0);
        }
    }

    #[test]
    fn symmetric_bit_for_bit() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut s = DtwScratch::new();
        for (n, m, d) in [
            (3, 3, 1),
            (17, 17, 7),
            (50, 50, 32),
            (7, 12, 5),
            (50, 33, 14),
        ] {
            let a = random_seq(&mut rng, n, d);
            let b = random_seq(&mut rng, m, d);
            let ab = dtw(&a, &b, d, &mut s);
            let ba = dtw(&b, &a, d, &mut s);
            assert_eq!(ab.to_bits(), ba.to_bits());
            assert!(ab > 0.0);
        }
    }

    #[test]
    fn time_shift_scores_lower_than_perturbation_of_same_magnitude() {
        let (h, d) = (50, 7);
        // Smooth trajectory.
        let a: Vec<f32> = (0..h)
            .flat_map(|k| (0..d).map(move |j| ((k as f32) * 0.15 + j as f32).sin()))
            .collect();
        // Time-shifted copy: b_k = a_{k+1}, last pose held.
        let mut shifted = a[d..].to_vec();
        shifted.extend_from_slice(&a[(h - 1) * d..]);
        let shift_norm: f32 = a
            .iter()
            .zip(&shifted)
            .map(|(x, y)| (x - y) * (x - y))
            .sum::<f32>()
            .sqrt();
        // Perturbed copy with the same Frobenius norm of the difference.
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let delta: Vec<f32> = (0..h * d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let delta_norm: f32 = delta.iter().map(|x| x * x).sum::<f32>().sqrt();
        let perturbed: Vec<f32> = a
            .iter()
            .zip(&delta)
            .map(|(x, e)| x + e * shift_norm / delta_norm)
            .collect();
        let u_shift = dtw_distance(&a, &shifted, d);
        let u_pert = dtw_distance(&a, &perturbed, d);
        assert!(
            u_shift < u_pert,
            "shifted {u_shift} should score below perturbed {u_pert}"
        );
    }

    #[test]
    fn agrees_with_recursive_reference_on_random_inputs() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut s = DtwScratch::new();
        for h in 1..=7 {
            for d in [1, 2, 3, 7, 9, 16, 32] {
                let a = random_seq(&mut rng, h, d);
                let b = random_seq(&mut rng, h, d);
                let got = dtw(&a, &b, d, &mut s);
                let want = reference_recursive(&a, &b, d);
                assert!(close(got, want), "H={h} D={d}: got {got}, want {want}");
            }
        }
    }

    #[test]
    fn agrees_with_matrix_reference_on_long_inputs() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut s = DtwScratch::with_capacity(50, 32);
        for (n, m, d) in [
            (50, 50, 7),
            (50, 50, 14),
            (50, 50, 32),
            (20, 35, 6),
            (64, 9, 33),
        ] {
            let a = random_seq(&mut rng, n, d);
            let b = random_seq(&mut rng, m, d);
            let got = dtw(&a, &b, d, &mut s);
            let want = reference_matrix(&a, &b, d);
            assert!(
                close(got, want),
                "n={n} m={m} D={d}: got {got}, want {want}"
            );
        }
    }

    #[test]
    fn scratch_reuse_across_sizes_does_not_leak_state() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut s = DtwScratch::new();
        let big_a = random_seq(&mut rng, 30, 4);
        let big_b = random_seq(&mut rng, 30, 4);
        let small_a = random_seq(&mut rng, 3, 4);
        let small_b = random_seq(&mut rng, 5, 4);
        let fresh = dtw_distance(&small_a, &small_b, 4);
        let _ = dtw(&big_a, &big_b, 4, &mut s);
        assert_eq!(dtw(&small_a, &small_b, 4, &mut s), fresh);
    }

    #[test]
    #[should_panic(expected = "not multiples")]
    fn ragged_input_panics_with_message() {
        let _ = dtw_distance(&[1.0, 2.0, 3.0], &[1.0, 2.0], 2);
    }

    #[test]
    fn medoid_picks_least_summed_distance() {
        // 1-D single poses: 0, 1, 2, 10 -> sums 13, 11, 11, 27; tie 1/2 goes to 1.
        let c: Vec<Vec<f32>> = [0.0, 1.0, 2.0, 10.0].iter().map(|&v| vec![v]).collect();
        let refs: Vec<&[f32]> = c.iter().map(|v| v.as_slice()).collect();
        assert_eq!(medoid(&refs, 1), 1);
        // Median of the values (5.25, index 4) minimises the summed distance.
        let c: Vec<Vec<f32>> = [5.2, -3.0, 5.3, 9.0, 5.25]
            .iter()
            .map(|&v| vec![v; 6])
            .collect();
        let refs: Vec<&[f32]> = c.iter().map(|v| v.as_slice()).collect();
        assert_eq!(medoid(&refs, 2), 4);
        // One candidate, and all-equal candidates -> lowest index.
        assert_eq!(medoid(&refs[..1], 2), 0);
        let same = [[1.0f32; 4]; 3];
        let refs: Vec<&[f32]> = same.iter().map(|v| v.as_slice()).collect();
        assert_eq!(medoid(&refs, 2), 0);
    }

    #[test]
    fn medoid_matches_brute_force_sums() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let c: Vec<Vec<f32>> = (0..9).map(|_| random_seq(&mut rng, 10, 7)).collect();
        let refs: Vec<&[f32]> = c.iter().map(|v| v.as_slice()).collect();
        let sums: Vec<f64> = (0..9)
            .map(|i| (0..9).map(|j| reference_matrix(&c[i], &c[j], 7)).sum())
            .collect();
        let want = (0..9)
            .min_by(|&x, &y| sums[x].partial_cmp(&sums[y]).unwrap())
            .unwrap();
        assert_eq!(medoid(&refs, 7), want);
    }
}
