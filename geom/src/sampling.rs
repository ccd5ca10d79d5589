use crate::squared_distance;

/// Farthest-point sampling: `m` indices into `points`, the first being `start`, each next one the
/// point farthest from all chosen so far (ties go to the lowest index, so the order is
/// deterministic). Returns all indices in FPS order when `m >= points.len()`.
pub fn farthest_point_sampling(points: &[[f32; 3]], m: usize, start: usize) -> Vec<u32> {
    let n = points.len();
    if n == 0 || m == 0 {
        return Vec::new();
    }
    let m = m.min(n);
    let mut chosen = Vec::with_capacity(m);
    let mut nearest = vec![f32::INFINITY; n];
    let mut current = start.min(n - 1);
    for _ in 0..m {
        chosen.push(current as u32);
        let c = points[current];
        let mut best = 0usize;
        let mut best_d = -1.0f32;
        for (i, (p, d)) in points.iter().zip(nearest.iter_mut()).enumerate() {
            let dist = squared_distance(*p, c);
            if dist < *d {
                *d = dist;
            }
            if *d > best_d {
                best_d = *d;
                best = i;
            }
        }
        current = best;
    }
    chosen
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn picks_extremes_in_order() {
        // On a line 0,1,2,...,10 starting at 0: farthest is 10, then 5, then 2 (ties -> lowest).
        let pts: Vec<[f32; 3]> = (0..=10).map(|i| [i as f32, 0.0, 0.0]).collect();
        let idx = farthest_point_sampling(&pts, 4, 0);
        assert_eq!(idx, vec![0, 10, 5, 2]);
    }

    #[test]
    fn clamps_to_cloud_size_and_visits_every_point_once() {
        let pts: Vec<[f32; 3]> = (0..7).map(|i| [i as f32, (i * i) as f32, 0.0]).collect();
        let mut idx = farthest_point_sampling(&pts, 100, 3);
        assert_eq!(idx[0], 3);
        idx.sort();
        assert_eq!(idx, (0..7).collect::<Vec<u32>>());
        assert!(farthest_point_sampling(&[], 5, 0).is_empty());
    }
}
