//! What the examples share: command-line values (`--name VALUE`, or the
//! default) and the median of their timings.
// Each example uses some of these.
#![allow(dead_code)]

/// The value after `name` in `args`, parsed, or `default` when absent; a
/// value that does not parse ends the example with an error naming it.
pub fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    args.iter()
        .position(|a| a == name)
        .map(|i| {
            args.get(i + 1)
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| {
                    eprintln!("{name} takes a number");
                    std::process::exit(2)
                })
        })
        .unwrap_or(default)
}

/// The median of `runs`; the mean of the middle two when even.
pub fn median(runs: &[f64]) -> f64 {
    let mut v = runs.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}
