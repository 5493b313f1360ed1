//! Phase-screen statistics against the von Kármán structure function,
//! computed independently from the PSD (sim::theory).

use sim::screen::{Edge, ExtrusionOperator, InfiniteScreen};
use sim::theory::structure_function;
use sim::turbulence::NM_PER_RAD;
use std::sync::Arc;

/// Structure function measured along and across the extrusion direction of
/// a long screen (rows extruded one by one, as the wind makes them).
#[test]
fn structure_function_of_a_long_screen_matches_von_karman() {
    let (n, dx, r0, l0) = (128usize, 0.0703125, 0.2, 20.0);
    let op = Arc::new(ExtrusionOperator::new(n, dx, l0));
    let mut screen = InfiniteScreen::new(op, r0, 7);
    let seps = [2usize, 16, 64];
    let mut sums = [0.0f64; 3];
    let mut counts = [0usize; 3];
    let rows = 6000;
    // Keep a history of the last 64 rows to measure along the flow.
    let mut history: Vec<Vec<f32>> = Vec::new();
    for _ in 0..rows {
        screen.extrude(Edge::Bottom);
        let row = screen.data[(n - 1) * n..].to_vec();
        for (k, &s) in seps.iter().enumerate() {
            // Across the flow, within the new row.
            for x in (0..n - s).step_by(3) {
                let d = (row[x] - row[x + s]) as f64;
                sums[k] += d * d;
                counts[k] += 1;
            }
            // Along the flow, against a row s earlier.
            if history.len() >= s {
                let old = &history[history.len() - s];
                for x in (0..n).step_by(3) {
                    let d = (row[x] - old[x]) as f64;
                    sums[k] += d * d;
                    counts[k] += 1;
                }
            }
        }
        history.push(row);
        if history.len() > 64 {
            history.remove(0);
        }
    }
    for (k, &s) in seps.iter().enumerate() {
        let measured = sums[k] / counts[k] as f64 / (NM_PER_RAD * NM_PER_RAD);
        let theory = structure_function(s as f64 * dx, r0, l0);
        let ratio = measured / theory;
        println!(
            "r = {:.3} m: D = {measured:.3} rad², von Kármán {theory:.3} rad², ratio {ratio:.3}",
            s as f64 * dx
        );
        assert!((ratio - 1.0).abs() < 0.10, "separation {s}: ratio {ratio}");
    }
}

/// Two minutes of 29 m/s wind: 49 500 new rows of 7 cm. No stretch of the
/// screen may correlate with any earlier one (a periodic screen would repeat
/// every 0.7 s at this speed).
#[test]
fn screen_never_repeats_over_two_minutes_of_fast_wind() {
    let (n, dx, r0, l0) = (64usize, 0.0703125, 0.2, 20.0);
    let op = Arc::new(ExtrusionOperator::new(n, dx, l0));
    let mut screen = InfiniteScreen::new(op, r0, 11);
    let rows = (120.0 * 29.0 / dx) as usize;
    // A stretch = 64 consecutive rows (4.5 m of flow). Correlate their second
    // Laplacians: the raw phase is dominated by a few large
    // modes that correlate by chance; the Laplacian is nearly white,
    // so chance correlations are ~1/√(samples) (0.016) and a repeat would give ~1.
    let stretch = 64;
    let mut current: Vec<f64> = Vec::new();
    let mut stretches: Vec<Vec<f64>> = Vec::new();
    let (mut before, mut last_row): (Option<Vec<f32>>, Option<Vec<f32>>) = (None, None);
    for _ in 0..rows {
        screen.extrude(Edge::Bottom);
        let row = screen.data[(n - 1) * n..].to_vec();
        if let (Some(a), Some(b)) = (&before, &last_row) {
            // 2-D Laplacian at the middle row: nearly white for this spectrum.
            current.extend(
                (1..n - 1).map(|x| (a[x] + row[x] + b[x - 1] + b[x + 1] - 4.0 * b[x]) as f64),
            );
        }
        before = last_row.take();
        last_row = Some(row);
        if current.len() == stretch * (n - 2) {
            let mean = current.iter().sum::<f64>() / current.len() as f64;
            let mut v: Vec<f64> = current.iter().map(|x| x - mean).collect();
            let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            v.iter_mut().for_each(|x| *x /= norm);
            stretches.push(v);
            current.clear();
        }
    }
    // Compare the last stretches with every earlier stretch not adjacent to them.
    let mut worst: f64 = 0.0;
    let last = stretches.len();
    for probe in (last - 16)..last {
        for earlier in 0..probe.saturating_sub(2) {
            let c: f64 = stretches[probe]
                .iter()
                .zip(&stretches[earlier])
                .map(|(a, b)| a * b)
                .sum();
            worst = worst.max(c.abs());
        }
    }
    println!(
        "{} stretches, worst correlation with an earlier one {worst:.3}",
        stretches.len()
    );
    assert!(worst < 0.1, "the screen repeats: correlation {worst}");
}
