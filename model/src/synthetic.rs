//! A deterministic street-like cloud (ground points plus seven box-like clusters) for the
//! model's tests, examples and benches: the same input everywhere, so their figures compare.
//! Training and evaluation data come from rcp-sim, not from here.

use rand::{Rng, SeedableRng};

/// `n` points: every third on the ground plane y = -1.5 (x in ±10 m, z in 2..30 m), the others
/// in one of seven 1.6 m wide clusters along the diagonal x = z - 8.
pub fn street_scene(n: usize, seed: u64) -> Vec<[f32; 3]> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| {
            if i % 3 == 0 {
                [r.random_range(-10.0..10.0), -1.5, r.random_range(2.0..30.0)]
            } else {
                let c = (i % 7) as f32 * 2.5 - 7.0;
                [
                    c + r.random_range(-0.8..0.8),
                    r.random_range(-1.5..1.0),
                    8.0 + c + r.random_range(-0.8..0.8),
                ]
            }
        })
        .collect()
}
