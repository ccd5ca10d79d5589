//! What the load clients send: synthetic pairs of a given size, or real pair folders.

use std::path::Path;

/// One source/target pair a client can send.
pub struct Pair {
    pub source: Vec<[f32; 3]>,
    pub target: Vec<[f32; 3]>,
}

/// Loads every sample folder under `root` (HPLFlowNet `pc1.npy`/`pc2.npy` or registration
/// `src.npy`/`tgt.npy`, see `rcp_io::list_sample_dirs`).
pub fn from_dir(root: &Path) -> Result<Vec<Pair>, String> {
    let dirs = rcp_io::list_sample_dirs(root).map_err(|e| e.to_string())?;
    if dirs.is_empty() {
        return Err(format!(
            "{} holds no sample folder (a folder with pc1.npy+pc2.npy or src.npy+tgt.npy)",
            root.display()
        ));
    }
    dirs.iter()
        .map(|dir| {
            if dir.join("pc1.npy").is_file() {
                let s = rcp_io::read_flow_sample(dir).map_err(|e| e.to_string())?;
                Ok(Pair {
                    source: s.pc1,
                    target: s.pc2,
                })
            } else {
                let p = rcp_io::read_pose_pair(dir).map_err(|e| e.to_string())?;
                Ok(Pair {
                    source: p.src,
                    target: p.tgt,
                })
            }
        })
        .collect()
}

/// A deterministic synthetic pair of `n` + `n` points: a cloud filling a 20 m x 4 m x 30 m
/// street-sized box, and the same cloud moved rigidly (a small yaw and 0.3 m forward) with a
/// little noise, so the estimator has a real motion to find.
pub fn synthetic(n: usize, seed: u64) -> Pair {
    let mut rng = SplitMix64(seed ^ 0x5EED_F10AD);
    let source: Vec<[f32; 3]> = (0..n)
        .map(|_| {
            [
                rng.uniform(-10.0, 10.0),
                rng.uniform(-1.5, 2.5),
                rng.uniform(2.0, 32.0),
            ]
        })
        .collect();
    let (s, c) = (0.02f32).sin_cos();
    let target = source
        .iter()
        .map(|p| {
            [
                c * p[0] + s * p[2] + 0.05 + rng.uniform(-0.01, 0.01),
                p[1] + rng.uniform(-0.01, 0.01),
                -s * p[0] + c * p[2] + 0.3 + rng.uniform(-0.01, 0.01),
            ]
        })
        .collect();
    Pair { source, target }
}

/// SplitMix64: tiny, seedable, good enough for test geometry.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let unit = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * unit
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_pairs_are_deterministic_and_finite() {
        let a = synthetic(100, 3);
        let b = synthetic(100, 3);
        assert_eq!(a.source, b.source);
        assert_eq!(a.target, b.target);
        assert_eq!(a.target.len(), 100);
        assert!(a.source.iter().flatten().all(|v| v.is_finite()));
        assert_ne!(synthetic(100, 4).source, a.source);
    }

    #[test]
    fn empty_input_dir_is_an_error_naming_it() {
        let dir = std::env::temp_dir().join(format!("rcp-load-empty-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let err = from_dir(&dir).err().unwrap();
        assert!(err.contains("no sample folder"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
