//! Timestamped streams onto one uniform clock: the step every recording at its own rates (ROS
//! topics, several sensors) takes before it is a LeRobot episode.
//!
//! - The grid runs at `fps` from the latest first message to the earliest last message over the
//!   streams, both ends included, so every tick lies inside every stream.
//! - Numbers are interpolated linearly between the two messages around a tick; pictures take the
//!   message nearest in time (the earlier one on a tie).
//! - A tick with no message of a stream within `max_gap` is a dropped frame of that stream: it is
//!   still filled (as the interpolation gives it) and reported.
//!
//! Times are integer nanoseconds and each stream's must be sorted.

/// The ticks (ns) of the grid over streams spanning `(first, last)` each, or None when they do
/// not overlap.
pub fn grid(spans: &[(i64, i64)], fps: f64) -> Option<Vec<i64>> {
    let start = spans.iter().map(|s| s.0).max()?;
    let end = spans.iter().map(|s| s.1).min()?;
    if end < start || fps.is_nan() || fps <= 0.0 {
        return None;
    }
    let period = 1e9 / fps;
    // A tick within a nanosecond of the end is the end: both ends are included.
    let n = (((end - start) as f64 + 1.0) / period).floor() as usize + 1;
    Some(
        (0..n)
            .map(|k| start + (k as f64 * period).round() as i64)
            .filter(|&t| t <= end)
            .collect(),
    )
}

/// For each tick, the index of the last time at or before it (`times` sorted, ticks sorted and
/// not before `times[0]`).
fn before(times: &[i64], ticks: &[i64]) -> Vec<usize> {
    let mut j = 0;
    ticks
        .iter()
        .map(|&t| {
            while j + 1 < times.len() && times[j + 1] <= t {
                j += 1;
            }
            j
        })
        .collect()
}

/// `values` (`times.len()` rows of `dim`) linearly interpolated at each tick.
pub fn interpolate(times: &[i64], values: &[f64], dim: usize, ticks: &[i64]) -> Vec<f32> {
    let mut out = Vec::with_capacity(ticks.len() * dim);
    for (&t, j) in ticks.iter().zip(before(times, ticks)) {
        let a = &values[j * dim..(j + 1) * dim];
        if j + 1 >= times.len() || times[j] == t {
            out.extend(a.iter().map(|&v| v as f32));
            continue;
        }
        let b = &values[(j + 1) * dim..(j + 2) * dim];
        let w = (t - times[j]) as f64 / (times[j + 1] - times[j]) as f64;
        out.extend(a.iter().zip(b).map(|(&x, &y)| (x + (y - x) * w) as f32));
    }
    out
}

/// For each tick, the index of the message nearest in time (the earlier on a tie).
pub fn nearest(times: &[i64], ticks: &[i64]) -> Vec<usize> {
    ticks
        .iter()
        .zip(before(times, ticks))
        .map(|(&t, j)| {
            if j + 1 < times.len() && times[j + 1] - t < t - times[j] {
                j + 1
            } else {
                j
            }
        })
        .collect()
}

/// The ticks with no message within `max_gap` ns.
pub fn dropped(times: &[i64], ticks: &[i64], max_gap: i64) -> Vec<usize> {
    ticks
        .iter()
        .zip(nearest(times, ticks))
        .enumerate()
        .filter(|(_, (t, j))| (times[*j] - **t).abs() > max_gap)
        .map(|(k, _)| k)
        .collect()
}

/// `[a, b]` runs of consecutive indices, for reports: `[3, 4, 5, 9]` -> `[(3, 5), (9, 9)]`.
pub fn runs(ticks: &[usize]) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    for &t in ticks {
        match out.last_mut() {
            Some(r) if r.1 + 1 == t => r.1 = t,
            _ => out.push((t, t)),
        }
    }
    out
}

/// `3-5, 9` for `[3, 4, 5, 9]`.
pub fn runs_text(ticks: &[usize]) -> String {
    runs(ticks)
        .iter()
        .map(|(a, b)| {
            if a == b {
                format!("{a}")
            } else {
                format!("{a}-{b}")
            }
        })
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: i64 = 1_000_000;

    #[test]
    fn grid_includes_both_ends_of_the_overlap() {
        let g = grid(&[(0, 100 * MS), (10 * MS, 200 * MS)], 50.0).unwrap();
        assert_eq!(g, vec![10 * MS, 30 * MS, 50 * MS, 70 * MS, 90 * MS]);
        let g = grid(&[(0, 100 * MS)], 50.0).unwrap();
        assert_eq!(g.len(), 6);
        assert_eq!(*g.last().unwrap(), 100 * MS);
        assert!(grid(&[(0, 10 * MS), (20 * MS, 30 * MS)], 50.0).is_none());
    }

    #[test]
    fn numbers_interpolate_and_pictures_take_the_nearest() {
        let times = [0, 40 * MS, 80 * MS];
        let values = [0.0, 10.0, 4.0, 14.0, 8.0, 18.0];
        let ticks = [0, 20 * MS, 40 * MS, 70 * MS, 80 * MS];
        let v = interpolate(&times, &values, 2, &ticks);
        assert_eq!(
            v,
            vec![0.0, 10.0, 2.0, 12.0, 4.0, 14.0, 7.0, 17.0, 8.0, 18.0]
        );
        assert_eq!(nearest(&times, &ticks), vec![0, 0, 1, 2, 2]);
    }

    #[test]
    fn a_hole_longer_than_the_gap_is_dropped_frames() {
        let times = [0, 20 * MS, 140 * MS, 160 * MS];
        let ticks: Vec<i64> = (0..9).map(|k| k * 20 * MS).collect();
        assert_eq!(dropped(&times, &ticks, 40 * MS), vec![4]);
        assert_eq!(dropped(&times, &ticks, 30 * MS), vec![3, 4, 5]);
        assert_eq!(runs(&[3, 4, 5, 9]), vec![(3, 5), (9, 9)]);
    }
}
