//! Command-line values for the examples: `--name VALUE`, or the default.

/// The value after `name` in `args`, parsed, or `default` when absent;
/// panics with the name when the value does not parse.
pub fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    args.iter()
        .position(|a| a == name)
        .map(|i| {
            args.get(i + 1)
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| panic!("{name} takes a number"))
        })
        .unwrap_or(default)
}
