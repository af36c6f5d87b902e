//! Host-side initial noise for the flow-matching action head (`docs/CLUTCH.md#noise`): standard
//! normal f32 drawn from the request seed, so runs are reproducible across devices.
//!
//! Owns: the mapping seed -> noise values and their layout.
//!
//! Invariant: for a seed, the values form one fixed infinite sequence
//! `ChaCha8Rng::seed_from_u64(seed)` sampled with `rand_distr::StandardNormal` (as f32),
//! one sample at a time; chunks are consecutive slices of it in row-major `[N, H, D]`
//! order (chunk, then pose, then dimension). A [`NoiseStream`] never buffers or skips, so
//! drawing `k` chunks and then `N - k` more yields exactly the same values as drawing `N`
//! at once. This is what lets the two clutch samples be the first two of the N
//! deliberation candidates, with only `N - 2` drawn later.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// A resumable stream of standard-normal f32 values for one seed.
#[derive(Debug, Clone)]
pub struct NoiseStream {
    rng: ChaCha8Rng,
    drawn: u64,
}

impl NoiseStream {
    /// The stream for `seed`, positioned at its first value.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            drawn: 0,
        }
    }

    /// Draws the next `count` chunks of `horizon` poses of `dim` values each, row-major
    /// `[count, horizon, dim]`.
    ///
    /// # Panics
    /// If `count * horizon * dim` overflows `usize`.
    pub fn next_chunks(&mut self, count: usize, horizon: usize, dim: usize) -> Vec<f32> {
        let len = count
            .checked_mul(horizon)
            .and_then(|x| x.checked_mul(dim))
            .expect("NoiseStream::next_chunks: size overflows usize");
        let mut out = vec![0.0f32; len];
        self.fill(&mut out);
        out
    }

    /// Fills `out` with the next `out.len()` values of the stream.
    pub fn fill(&mut self, out: &mut [f32]) {
        for v in out.iter_mut() {
            *v = self.rng.sample(StandardNormal);
        }
        self.drawn += out.len() as u64;
    }

    /// How many values this stream has produced so far.
    pub fn values_drawn(&self) -> u64 {
        self.drawn
    }
}

/// `n` chunks of `[h, d]` standard-normal noise for `seed`, row-major `[n, h, d]`; equal to
/// `NoiseStream::new(seed).next_chunks(n, h, d)`.
pub fn seeded_noise(seed: u64, n: usize, h: usize, d: usize) -> Vec<f32> {
    NoiseStream::new(seed).next_chunks(n, h, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: usize = 50;
    const D: usize = 32;

    #[test]
    fn two_then_rest_equals_all_at_once() {
        for n in [2usize, 3, 16, 64] {
            let all = seeded_noise(42, n, H, D);
            let mut s = NoiseStream::new(42);
            let mut split = s.next_chunks(2, H, D);
            split.extend(s.next_chunks(n - 2, H, D));
            assert_eq!(all, split, "n={n}");
            assert_eq!(s.values_drawn(), (n * H * D) as u64);
        }
    }

    #[test]
    fn arbitrary_splits_and_fill_agree() {
        let all = seeded_noise(7, 5, 10, 7);
        let mut s = NoiseStream::new(7);
        let mut parts = s.next_chunks(1, 10, 7);
        let mut buf = vec![0.0; 13];
        s.fill(&mut buf);
        parts.extend_from_slice(&buf);
        parts.extend(s.next_chunks(0, 10, 7));
        parts.extend(s.next_chunks(1, 1, 350 - 70 - 13));
        assert_eq!(all, parts);
    }

    #[test]
    fn same_seed_same_values() {
        assert_eq!(seeded_noise(123, 4, H, D), seeded_noise(123, 4, H, D));
    }

    #[test]
    fn different_seeds_differ() {
        let a = seeded_noise(1, 2, H, D);
        let b = seeded_noise(2, 2, H, D);
        assert_ne!(a, b);
        let same = a.iter().zip(&b).filter(|(x, y)| x == y).count();
        assert!(same < 5, "{same} coincident values");
    }

    #[test]
    fn layout_is_row_major_chunk_pose_dim() {
        // Chunk k of [n, h, d] is the k-th consecutive block of h*d values of the stream.
        let all = seeded_noise(9, 3, 4, 5);
        let mut s = NoiseStream::new(9);
        for k in 0..3 {
            assert_eq!(
                &all[k * 20..(k + 1) * 20],
                s.next_chunks(1, 4, 5).as_slice()
            );
        }
    }

    #[test]
    fn roughly_standard_normal() {
        let v = seeded_noise(2024, 64, H, D); // 102_400 values
        let n = v.len() as f64;
        let mean = v.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
        let var = v
            .iter()
            .map(|&x| (f64::from(x) - mean).powi(2))
            .sum::<f64>()
            / n;
        assert!(mean.abs() < 0.02, "mean {mean}");
        assert!((var - 1.0).abs() < 0.03, "var {var}");
        assert!(v.iter().all(|x| x.is_finite()));
        let within_1sd = v.iter().filter(|x| x.abs() < 1.0).count() as f64 / n;
        assert!(
            (within_1sd - 0.6827).abs() < 0.01,
            "P(|z|<1) = {within_1sd}"
        );
    }
}
